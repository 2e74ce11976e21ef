"""The package graph points one way, as the README's Layout states: ``regrasp_env`` <- ``trackers``
<- ``policies`` <- ``experiments`` <- ``scripts``. Read from the code's own import statements
(module level and inside functions alike), so a new upward import fails here, naming the file."""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
LAYERS = ("regrasp_env", "trackers", "policies", "experiments", "scripts")
ALLOWED_UPWARD = {("regrasp_env/registration.py", "trackers.wrapper")}
"""The one documented exception: ``gym.make(..., tracker=...)`` builds the tracker, importing
``trackers`` only then (inside :func:`regrasp_env.registration.make_env`)."""
FILES = sorted(p for layer in LAYERS for p in (ROOT / layer).rglob("*.py"))


def imported_modules(path: pathlib.Path) -> list[str]:
    """Every absolute module name a file imports (``import a.b``, ``from a.b import c``)."""
    names = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


def test_the_reader_sees_imports_at_every_depth(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import a.b\nfrom c import d\ndef f():\n    from e.f import g\n"
                   "    import h\nfrom . import i\n")
    assert imported_modules(src) == ["a.b", "c", "e.f", "h"]


@pytest.mark.parametrize("path", FILES, ids=[str(p.relative_to(ROOT)) for p in FILES])
def test_dependencies_point_one_way(path):
    rel = path.relative_to(ROOT).as_posix()
    own = LAYERS.index(rel.split("/")[0])
    upward = [name for name in imported_modules(path)
              if name.split(".")[0] in LAYERS[own + 1:] and (rel, name) not in ALLOWED_UPWARD]
    assert not upward, f"{rel} imports {upward}, a layer above its own ({LAYERS[own]})"


def test_the_exception_is_still_needed():
    """The allowed upward import is still in its file (else the exception should go)."""
    for rel, name in ALLOWED_UPWARD:
        assert name in imported_modules(ROOT / rel), (rel, name)
