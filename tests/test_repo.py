"""Repository hygiene: the README's commands, CI, packaging."""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _readme_command(name):
    out = subprocess.run([sys.executable, str(ROOT / ".ci" / "readme_command.py"), name],
                         capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_ci_runs_the_readme_test_command():
    cmd = _readme_command("test-command")
    assert "pytest" in cmd and "pip install" in cmd
    ci = (ROOT / ".ci" / "run").read_text()
    assert "readme_command.py test-command" in ci


def test_readme_has_main_command():
    assert _readme_command("main-command").startswith("pip install")


def test_no_machine_paths_in_tracked_sources():
    paths = list(ROOT.glob("**/*.py")) + list(ROOT.glob("*.md")) + list(ROOT.glob("configs/**/*"))
    for path in paths:
        if ".git" in path.parts or not path.is_file():
            continue
        text = path.read_text(errors="ignore")
        for bad in (str(ROOT), "/" + "work" + "/", "/" + "root" + "/"):
            assert bad not in text, f"{path} names a machine path {bad!r}"
