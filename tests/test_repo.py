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


TEXT_SUFFIXES = {".py", ".md", ".json", ".yaml", ".yml", ".csv", ".txt", ".toml", ".cfg", ".urdf",
                 ".jsonl", ""}
"""The tracked files read as text for machine paths (images, archives and checkpoints are not)."""


def _tracked_files():
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.split()
        return [ROOT / f for f in out]
    except (OSError, subprocess.CalledProcessError):     # not a git checkout: every file
        return [p for p in ROOT.glob("**/*") if ".git" not in p.parts]


def test_no_machine_paths_in_tracked_sources():
    """Every tracked text file (code, docs, results, configs, a checkpoint's meta.json) is free
    of this machine's paths."""
    paths = [p for p in _tracked_files() if p.suffix in TEXT_SUFFIXES]
    assert any(p.name == "meta.json" for p in paths) and any(p.suffix == ".py" for p in paths)
    for path in paths:
        if not path.is_file():
            continue
        text = path.read_text(errors="ignore")
        for bad in (str(ROOT), "/" + "work" + "/", "/" + "root" + "/"):
            assert bad not in text, f"{path} names a machine path {bad!r}"
