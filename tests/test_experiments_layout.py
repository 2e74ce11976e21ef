"""Layout of the experiments package: importable, documented, packaged; no path hacks."""

import importlib
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
MODULES = sorted(".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
                 for p in (ROOT / "experiments").rglob("*.py"))
# the experiments' scripts and tests (scripts/train.py, make_psm_urdf.py and test_learned.py
# belong to the training work and are not covered here)
OURS = [ROOT / "scripts" / f"{n}.py" for n in ("evaluate", "track", "reconstruct", "bench")] + [
    ROOT / "tests" / f"test_{n}.py" for n in ("evaluate", "track", "scripts", "trackers_slip",
                                               "render")] + sorted(
    (ROOT / "tests").glob("test_experiments_*.py"))


@pytest.mark.parametrize("name", MODULES)
def test_every_module_imports_and_teaches(name):
    module = importlib.import_module(name)
    assert module.__doc__ and len(module.__doc__.split()) >= 10, name


def test_packaged():
    text = (ROOT / "pyproject.toml").read_text()
    packages = re.search(r"(?ms)^\[tool\.setuptools\]\s*packages = \[(.*?)\]", text).group(1)
    names = [n.strip().strip('"') for n in packages.split(",")]
    assert "experiments" in names and "experiments.cli" in names


@pytest.mark.parametrize("path", OURS, ids=[p.name for p in OURS])
def test_no_import_path_manipulation(path):
    assert "sys." + "path" not in path.read_text()
