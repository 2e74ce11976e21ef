"""The one configuration mechanism of the project: frozen, validated dataclasses, from YAML.

Every configurable part (the trackers, the scene layout, the grasp judge, the evaluation grids,
training) declares its tunables as a frozen dataclass derived from :class:`Config`, each field
made by :func:`param` with a default, a validator and a one-line doc::

    @dataclass(frozen=True, kw_only=True)
    class MyConfig(Config):
        n: int = param(10, integer(min=1), "number of things")
        tol: float = param(1e-3, positive, "tolerance (m)")

    cfg = MyConfig.from_yaml("my.yaml")          # or MyConfig.from_dict({...}), MyConfig(n=3)

Validation runs in ``__post_init__`` (so every construction path is checked); values are coerced
to their canonical type (``2`` -> ``2.0`` for floats, lists -> tuples). Errors are
:class:`ConfigError` (a ``ValueError``) naming the key, and, for files, the file. Unknown keys are
rejected by name. YAML is read by :func:`read_yaml`: malformed files and duplicate keys are errors
naming the file and line, and exponent floats without a dot (``1e-9``, which PyYAML's YAML 1.1
resolver reads as a string) are numbers.

A test per committed YAML file checks that it equals its dataclass's defaults, so the files and
the code cannot drift.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import yaml

Check = Callable[[str, Any], Any]
"""A validator: ``check(where, value)`` returns the canonical value or raises ConfigError."""


class ConfigError(ValueError):
    """An invalid configuration value, key or file (the message names it)."""


def param(default: Any, check: Check | None, doc: str) -> Any:
    """A config field: default, validator (``None``: any value) and a one-line doc."""
    if isinstance(default, (list, dict, set)) and not isinstance(default, FrozenDict):
        raise TypeError("config defaults must be immutable (use tuples, or frozen(dict))")
    return field(default=default, metadata={"check": check, "doc": doc})


# ------------------------------------------------------------------------------ validators
def _number(where: str, value: Any) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer,
                                                                      np.floating)):
        raise ConfigError(f"{where} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{where} must be finite, got {value}")
    return value


def number(where: str, value: Any) -> float:
    """Any finite real number (not a bool or a string)."""
    return _number(where, value)


def positive(where: str, value: Any) -> float:
    """A finite number > 0."""
    v = _number(where, value)
    if not v > 0.0:
        raise ConfigError(f"{where} must be > 0, got {v}")
    return v


def nonneg(where: str, value: Any) -> float:
    """A finite number >= 0."""
    v = _number(where, value)
    if not v >= 0.0:
        raise ConfigError(f"{where} must be >= 0, got {v}")
    return v


def negative(where: str, value: Any) -> float:
    """A finite number < 0."""
    v = _number(where, value)
    if not v < 0.0:
        raise ConfigError(f"{where} must be < 0, got {v}")
    return v


def fraction(where: str, value: Any) -> float:
    """A finite number in (0, 1]."""
    v = _number(where, value)
    if not 0.0 < v <= 1.0:
        raise ConfigError(f"{where} must lie in (0, 1], got {v}")
    return v


def unit_interval(where: str, value: Any) -> float:
    """A finite number in [0, 1]."""
    v = _number(where, value)
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{where} must lie in [0, 1], got {v}")
    return v


def in_range(lo: float, hi: float) -> Check:
    """A finite number in ``[lo, hi]``."""

    def check(where: str, value: Any) -> float:
        v = _number(where, value)
        if not lo <= v <= hi:
            raise ConfigError(f"{where} must lie in [{lo:g}, {hi:g}], got {v:g}")
        return v

    return check


def at_most(inner: Check, top: float, why: str) -> Check:
    """``inner``'s number, at most ``top`` (``why`` says why, in the message: most often the
    unit a value past it was given in)."""

    def check(where: str, value: Any) -> float:
        v = inner(where, value)
        if v > top:
            raise ConfigError(f"{where} must be <= {top:g} ({why}), got {v:g}")
        return v

    return check


def integer(min: int | None = None,  # noqa: A002 (reads well at the call site)
            max: int | None = None, why_max: str = "") -> Check:  # noqa: A002
    """An integer (an integral float is accepted), at least ``min`` and at most ``max``
    (``why_max`` says why, in the message)."""

    def check(where: str, value: Any) -> int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(
                value, (int, float, np.integer, np.floating)):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        if isinstance(value, (float, np.floating)):
            value = float(value)
            if not value.is_integer():
                raise ConfigError(f"{where} must be an integer, got {value!r}")
            value = int(value)
        if min is not None and value < min:
            raise ConfigError(f"{where} must be >= {min}, got {value}")
        if max is not None and value > max:
            raise ConfigError(f"{where} must be <= {max:,}{f' ({why_max})' if why_max else ''}"
                              f", got {value:,}")
        return int(value)

    return check


def boolean(where: str, value: Any) -> bool:
    """``true`` or ``false`` (not 0/1, not a string)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ConfigError(f"{where} must be true or false, got {value!r}")
    return bool(value)


def string(where: str, value: Any) -> str:
    """A non-empty string."""
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{where} must be a non-empty string, got {value!r}")
    return value


def choice(*options: str) -> Check:
    """One of ``options`` (case-insensitive; the canonical spelling is returned)."""
    lowered = {o.lower(): o for o in options}

    def check(where: str, value: Any) -> str:
        if not isinstance(value, str) or value.lower() not in lowered:
            raise ConfigError(f"{where} must be one of {options}, got {value!r}")
        return lowered[value.lower()]

    return check


def optional(inner: Check) -> Check:
    """``None`` (YAML ``null``) or a value that passes ``inner``."""

    def check(where: str, value: Any) -> Any:
        return None if value is None else inner(where, value)

    return check


def sequence(inner: Check, length: int | None = None, min_length: int = 0,
             unique: bool = False) -> Check:
    """A list (stored as a tuple) whose items pass ``inner`` (with ``unique``, none twice)."""

    def check(where: str, value: Any) -> tuple:
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        if length is not None and len(value) != length:
            raise ConfigError(f"{where} must be a list of {length} values, got {value!r}")
        if len(value) < min_length:
            raise ConfigError(f"{where} must have at least {min_length} entries, got {value!r}")
        items = tuple(inner(f"{where}[{i}]", v) for i, v in enumerate(value))
        if unique:
            twice = [v for i, v in enumerate(items) if v in items[:i]]
            if twice:
                raise ConfigError(f"{where} lists {twice[0]!r} twice (each value once), got "
                                  f"{value!r}")
        return items

    return check


def mapping(where: str, value: Any) -> Mapping[str, Any]:
    """A mapping with string keys (stored as a read-only copy)."""
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise ConfigError(f"{where} must be a mapping with string keys, got {value!r}")
    return FrozenDict(value)


def frozen(value: Mapping[str, Any] | None = None) -> FrozenDict:
    """A read-only mapping (for mapping-valued defaults)."""
    return FrozenDict(value or {})


class FrozenDict(dict):
    """A dict that refuses mutation (config values stay immutable) and hashes by content."""

    def _refuse(self, *args: Any, **kwargs: Any) -> None:
        raise TypeError("config mappings are read-only; use Config.replace")

    __setitem__ = __delitem__ = clear = pop = popitem = setdefault = update = _refuse  # type: ignore[assignment]

    def __hash__(self) -> int:  # type: ignore[override]
        return hash(yaml.safe_dump(plain(self), sort_keys=True))

    def __deepcopy__(self, memo: dict) -> FrozenDict:
        return self

    def __reduce__(self) -> tuple[type[FrozenDict], tuple[dict[str, Any]]]:
        """Pickled as its items, rebuilt by the constructor (pickle's default for a dict
        subclass sets the items one by one, which the mapping refuses): configs pass to worker
        processes."""
        return (FrozenDict, (dict(self),))


def plain(value: Any) -> Any:
    """``value`` with tuples as lists and read-only mappings as dicts (YAML/JSON-serialisable)."""
    if isinstance(value, Config):
        return value.to_dict()
    if isinstance(value, Mapping):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def json_ready(obj: Any) -> Any:
    """``obj`` with every number that is not finite (a metric with nothing to measure: the median
    error of a detector that found no point, the loss of a training stage that made no update)
    as ``None``, so that the JSON written is standard (``null``; ``NaN`` is not JSON, and strict
    readers refuse it). Lists, tuples and mappings are copied (mappings as dicts); NumPy scalars
    and arrays become Python numbers and lists; anything else is returned as it is."""
    if isinstance(obj, Mapping):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# ------------------------------------------------------------------------------ the base class
C = TypeVar("C", bound="Config")


@dataclass(frozen=True, kw_only=True)
class Config:
    """Base of every config: validated on construction, loadable from a mapping or YAML."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        for f in dataclasses.fields(self):
            check = f.metadata.get("check")
            if check is not None:
                value = check(f"{name}.{f.name} ('{f.name}')", getattr(self, f.name))
                object.__setattr__(self, f.name, value)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def field_docs(cls) -> dict[str, str]:
        """One-line doc of every field (for ``--help`` texts and docs)."""
        return {f.name: f.metadata.get("doc", "") for f in dataclasses.fields(cls)}

    @classmethod
    def reject_unknown(cls, data: Mapping[str, Any], source: str | None = None) -> None:
        known = set(cls.field_names())
        unknown = sorted(str(k) for k in set(data) - known)
        if unknown:
            where = f"{source}: " if source else ""
            raise ConfigError(f"{where}unknown key(s) {unknown} for {cls.__name__}; "
                              f"valid keys: {sorted(known)}")

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any], source: str | None = None) -> C:
        """Build from a mapping holding any subset of the fields; ``source`` (a file name)
        prefixes every error message."""
        if not isinstance(data, Mapping):
            where = f"{source}: " if source else ""
            raise ConfigError(f"{where}{cls.__name__} must be a mapping of keys, "
                              f"got {type(data).__name__}")
        cls.reject_unknown(data, source)
        try:
            return cls(**dict(data))
        except ConfigError as exc:
            if source:
                raise ConfigError(f"{source}: {exc}") from None
            raise

    @classmethod
    def from_yaml(cls: type[C], path: str | os.PathLike) -> C:
        """Load from a YAML file (errors name the file)."""
        data = read_yaml(path)
        if data is None:
            data = {}
        return cls.from_dict(data, source=os.fspath(path))

    def to_dict(self) -> dict[str, Any]:
        """Plain, YAML-serialisable dict of every field."""
        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def replace(self: C, **changes: Any) -> C:
        """A validated copy with some fields changed (unknown keys rejected)."""
        type(self).reject_unknown(changes)
        return dataclasses.replace(self, **changes)

    def save_yaml(self, path: str | os.PathLike) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            yaml.safe_dump(self.to_dict(), fh, sort_keys=False)


# ------------------------------------------------------------------------------ YAML
_FLOAT = re.compile(r"""^[-+]?(?:(?:[0-9][0-9_]*)(?:\.[0-9_]*)?|\.[0-9_]+)(?:[eE][-+]?[0-9]+)?$
                        |^[-+]?\.(?:inf|Inf|INF)$|^\.(?:nan|NaN|NAN)$""", re.X)


class _StrictLoader(yaml.SafeLoader):
    """Safe YAML with duplicate keys refused and YAML 1.2 floats (``1e-9`` is a number)."""


_StrictLoader.yaml_implicit_resolvers = {
    k: [(tag, rx) for tag, rx in v if tag != "tag:yaml.org,2002:float"]
    for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT,
                                    list("-+0123456789."))


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False):
    loader.flatten_mapping(node)
    out = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in out:
            mark = key_node.start_mark
            raise ConfigError(f"line {mark.line + 1}: duplicate key {key!r}")
        out[key] = loader.construct_object(value_node, deep=deep)
    return out


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def parse_yaml(text: str, source: str = "<string>") -> Any:
    """Parse YAML text strictly (see :class:`_StrictLoader`); errors name ``source``."""
    try:
        return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 (a SafeLoader subclass)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark is not None else source
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{where}: not valid YAML ({problem})") from None


def read_yaml(path: str | os.PathLike) -> Any:
    """Read and parse a YAML file strictly; a missing or unreadable file is a ConfigError."""
    p = os.fspath(path)
    try:
        with open(p, encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read ({exc})") from None
    return parse_yaml(text, p)
