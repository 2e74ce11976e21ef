"""The shared config mechanism (regrasp_env.config): validation, YAML strictness, messages."""

import math
from dataclasses import dataclass

import pytest

from regrasp_env import config as C


@dataclass(frozen=True, kw_only=True)
class Demo(C.Config):
    n: int = C.param(3, C.integer(min=1), "count")
    tol: float = C.param(1e-3, C.positive, "tolerance (m)")
    frac: float = C.param(0.5, C.fraction, "a fraction")
    mode: str = C.param("fast", C.choice("fast", "slow"), "mode")
    levels: tuple[float, ...] = C.param((1.0, 2.0), C.sequence(C.nonneg, min_length=1), "levels")
    seed: int | None = C.param(None, C.optional(C.integer(min=0)), "seed or null")
    flag: bool = C.param(False, C.boolean, "a flag")
    extra: dict = C.param(C.frozen(), C.mapping, "free mapping")


def test_defaults_validate_and_coerce():
    d = Demo()
    assert d.n == 3 and d.levels == (1.0, 2.0) and d.seed is None
    d = Demo(n=4.0, tol=2, mode="SLOW", levels=[0, 3])
    assert isinstance(d.n, int) and isinstance(d.tol, float) and d.mode == "slow"
    assert d.levels == (0.0, 3.0)


@pytest.mark.parametrize("key, value", [
    ("n", 0), ("n", 2.5), ("n", "3"), ("n", True), ("tol", 0.0), ("tol", -1.0),
    ("tol", math.nan), ("tol", "1e-3"), ("tol", 1j), ("frac", 0.0), ("frac", 1.5),
    ("mode", "medium"), ("levels", []), ("levels", [1, -1]), ("levels", "12"),
    ("seed", -1), ("flag", 1), ("flag", "yes"), ("extra", [1, 2]),
])
def test_invalid_values_are_named(key, value):
    with pytest.raises(C.ConfigError, match=key):
        Demo(**{key: value})


def test_unknown_keys_are_named_with_the_source():
    with pytest.raises(C.ConfigError, match=r"my\.yaml: unknown key\(s\) \['nn'\]"):
        Demo.from_dict({"nn": 3}, source="my.yaml")
    with pytest.raises(C.ConfigError, match="bogus"):
        Demo().replace(bogus=1)


def test_yaml_round_trip(tmp_path):
    d = Demo(n=7, levels=(0.5,), seed=3, extra={"a": 1})
    path = tmp_path / "d.yaml"
    d.save_yaml(path)
    assert Demo.from_yaml(path) == d


def test_exponent_floats_are_numbers(tmp_path):
    path = tmp_path / "d.yaml"
    path.write_text("tol: 1e-9\nlevels: [1E3, 2.5e+1, .5, -0]\n")
    d = Demo.from_yaml(path)
    assert d.tol == 1e-9 and d.levels == (1000.0, 25.0, 0.5, 0.0)
    assert C.parse_yaml("a: 1_000\nb: '1e-9'\nc: .inf\nd: 12") == {
        "a": 1000, "b": "1e-9", "c": math.inf, "d": 12}


def test_duplicate_keys_are_refused_naming_file_and_line(tmp_path):
    path = tmp_path / "dup.yaml"
    path.write_text("n: 3\ntol: 0.1\nn: 4\n")
    with pytest.raises(C.ConfigError, match=r"dup\.yaml: line 3: duplicate key 'n'"):
        Demo.from_yaml(path)


def test_malformed_yaml_names_file_line_and_column(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("n: [1, 2\ntol: 3\n")
    with pytest.raises(C.ConfigError, match=r"bad\.yaml:\d+:\d+: not valid YAML"):
        Demo.from_yaml(path)


def test_missing_file_and_wrong_top_level(tmp_path):
    with pytest.raises(C.ConfigError, match="no such file"):
        Demo.from_yaml(tmp_path / "nope.yaml")
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(C.ConfigError, match=r"list\.yaml: Demo must be a mapping"):
        Demo.from_yaml(path)


def test_values_are_immutable():
    d = Demo(extra={"a": 1})
    with pytest.raises(TypeError):
        d.extra["b"] = 2
    with pytest.raises(AttributeError):
        d.n = 5  # type: ignore[misc]
    assert hash(d) == hash(Demo(extra={"a": 1}))
    with pytest.raises(TypeError, match="immutable"):
        C.param([1], None, "mutable default")


def test_configs_pickle_with_their_read_only_mappings():
    """A config passes to a worker process: pickled and loaded it is equal, and its (nested)
    mappings are still read-only."""
    import pickle

    d = Demo(extra={"a": 1, "inner": {"b": [1, 2]}})
    back = pickle.loads(pickle.dumps(d))
    assert back == d and back.extra == {"a": 1, "inner": {"b": [1, 2]}}
    assert isinstance(back.extra, C.FrozenDict)
    with pytest.raises(TypeError):
        back.extra["c"] = 3
