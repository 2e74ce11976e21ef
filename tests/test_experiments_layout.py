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
