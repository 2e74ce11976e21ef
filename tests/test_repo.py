"""Repository hygiene: the README's commands, CI, packaging."""

import os
import pathlib
import shutil
import subprocess
import sys
import zipfile

import pytest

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


@pytest.mark.slow
def test_a_built_wheel_holds_the_data_and_finds_the_named_grids(tmp_path):
    """The wheel of the tracked sources holds every named grid, tracker and training config,
    committed checkpoint and the PSM model; unpacked away from any checkout, ``load_grid`` finds
    the named grids in it and the trainer its configs (the package data, not the source tree's
    ``configs/``), the command lines' default output directory is the working directory's
    ``runs/``, a run's record names the command as a module, and the trainer runs as one."""
    src = tmp_path / "src"
    tracked = [p for p in _tracked_files() if p.is_file()]
    for path in tracked:
        dest = src / path.relative_to(ROOT)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, dest)
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w",
                          str(tmp_path / "dist"), str(src)], capture_output=True, text=True,
                         timeout=600)
    if res.returncode != 0 and "No matching distribution" in res.stderr:
        pytest.skip("no package index to build the wheel with")
    assert res.returncode == 0, res.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    rel = [p.relative_to(ROOT) for p in tracked]
    expected = {f"experiments/configs/{p.name}" for p in rel
                if p.parts[:2] == ("configs", "experiments") and p.suffix == ".yaml"}
    expected |= {f"trackers/configs/{p.name}" for p in rel
                 if p.parts[:2] == ("configs", "trackers") and p.suffix == ".yaml"}
    expected |= {f"policies/training/configs/{p.name}" for p in rel
                 if p.parts[:2] == ("configs", "train") and p.suffix == ".yaml"}
    assert len(expected) >= 10 and "policies/training/configs/tiny.yaml" in expected
    expected |= {"policies/checkpoints/residual_noisy/model.zip",
                 "regrasp_env/checkpoints/detector/model.pt", "regrasp_env/urdf/psm.urdf"}
    assert expected <= names, sorted(expected - names)
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = ("import experiments.grid as g; from experiments import cli; "
            "import policies.training.config as tc; "
            "print(tc.config_file('configs/train/tiny.yaml')); print(cli.command_line('train', "
            "['--config', 'tiny'])); print(g.default_runs_dir()); print(g.GRID_DIR); "
            "print(len(g.load_grid('quick').tasks()), g.load_grid('paper').name)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(site)},
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.strip().splitlines()
    assert lines[-2] == str(site / "experiments" / "configs") and lines[-1] == "30 paper"
    assert lines[-3] == "runs"       # the working directory's, not inside the installation
    assert lines[-4] == "python -m experiments.cli.train --config tiny"   # no scripts/ here
    assert lines[-5] == str(site / "policies" / "training" / "configs" / "tiny.yaml")
    # the trainer's command line runs from the installation and reads the packaged config (a
    # run with nothing to train: refused in one line once the config has loaded)
    out = subprocess.run([sys.executable, "-m", "experiments.cli.train", "--config", "tiny",
                          "--set", "demo_episodes=0", "--total-timesteps", "0", "--out", "o"],
                         capture_output=True, text=True, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(site)}, timeout=300)
    assert out.returncode == 2 and "nothing to train" in out.stderr, out.stderr[-2000:]
    assert len(out.stderr.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


def test_the_readmes_python_imports_import():
    """Every import line of the README's Python examples runs (one imported a name from a
    package that does not have it)."""
    import re

    text = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = [line.split("#")[0].strip() for block in re.findall(r"```python\n(.*?)```", text, re.S)
             for line in block.splitlines()
             if re.match(r"\s*(from \S+ import |import )", line)]
    assert len(lines) >= 10
    for line in lines:
        exec(line, {})  # noqa: S102 (the README's own lines)
