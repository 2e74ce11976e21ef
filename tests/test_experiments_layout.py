"""Layout of the experiments package: importable, documented, packaged; no changes of the import
path in scripts/ or tests/ (the packages are imported as installed)."""

import importlib
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
MODULES = sorted(".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
                 for p in (ROOT / "experiments").rglob("*.py"))
PY_FILES = sorted([*(ROOT / "scripts").glob("*.py"), *(ROOT / "tests").glob("*.py")])


@pytest.mark.parametrize("name", MODULES)
def test_every_module_imports_and_teaches(name):
    module = importlib.import_module(name)
    assert module.__doc__ and len(module.__doc__.split()) >= 10, name


def test_packaged():
    text = (ROOT / "pyproject.toml").read_text()
    packages = re.search(r"(?ms)^\[tool\.setuptools\]\s*packages = \[(.*?)\]", text).group(1)
    names = [n.strip().strip('"') for n in packages.split(",")]
    assert "experiments" in names and "experiments.cli" in names


@pytest.mark.parametrize("path", PY_FILES, ids=[p.name for p in PY_FILES])
def test_no_import_path_manipulation(path):
    assert "sys." + "path" not in path.read_text()


CLI_FILES = sorted((ROOT / "experiments" / "cli").glob("*.py"))


@pytest.mark.parametrize("path", CLI_FILES, ids=[p.name for p in CLI_FILES])
def test_json_output_goes_through_print_json(path):
    """A command line's ``--json`` output is printed by ``cli.print_json`` (standard JSON), never
    by ``json.dumps`` of its own, which writes ``NaN`` for a metric with nothing to measure."""
    if path.name != "__init__.py":
        assert "json.dumps(" not in path.read_text(), path.name


def test_print_json_is_one_line_of_standard_json(capsys):
    import json

    import numpy as np

    from experiments import cli

    cli.print_json({"rate": float("nan"), "p": np.float64(0.5), "n": np.int64(3),
                    "errors": np.array([1.0, np.inf]), "runs": (1, -float("inf")), "name": "x"})
    out = capsys.readouterr().out
    assert out.count("\n") == 1

    def refuse(name):
        raise AssertionError(f"{name} is not JSON")

    assert json.loads(out, parse_constant=refuse) == {
        "rate": None, "p": 0.5, "n": 3, "errors": [1.0, None], "runs": [1, None], "name": "x"}
