"""A tracker of the user's own: registered by a module the evaluation imports (a grid's
``tracker_modules``, ``--tracker-module``) in this process and in every worker, refused in one
line when the module cannot be imported."""

import importlib
import json
import os
import sys

import pytest

from experiments.cli.evaluate import main
from experiments.grid import Grid
from regrasp_env.config import ConfigError
from trackers.registry import load_tracker_modules, tracker_class

USER_MODULE = '''
import os
from dataclasses import dataclass

from trackers.config import CPFrpConfig
from trackers.constrained import CPFrp
from trackers.registry import register_tracker

LOG = {log!r}


def _note(what):
    with open(LOG, "a") as f:
        f.write(f"{{what}} {{os.getpid()}}\\n")


_note("import")


@dataclass(frozen=True, kw_only=True)
class UsersConfig(CPFrpConfig):
    method: str = "users_cpfrp"


@register_tracker
class UsersTracker(CPFrp):
    name = "users_cpfrp"
    config_class = UsersConfig

    def reset(self, measurement, rng):
        _note("reset")
        return super().reset(measurement, rng)
'''


@pytest.fixture(scope="module")
def user_module(tmp_path_factory):
    """The user's module file and the log it writes; imported here by name, as a user's script
    would (its tracker is registered once per test process)."""
    root = tmp_path_factory.mktemp("users")
    log = root / "log.txt"
    path = root / "users_tracker.py"
    path.write_text(USER_MODULE.format(log=str(log)))
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(root))
        importlib.import_module("users_tracker")
        yield path, log


def _events(log):
    return [line.split() for line in log.read_text().splitlines()] if log.exists() else []


def test_the_module_is_imported_once_under_any_spelling(user_module, monkeypatch):
    path, log = user_module
    monkeypatch.chdir(path.parent)
    (first,) = load_tracker_modules([str(path)])     # the file of a module imported by name
    again = load_tracker_modules(["users_tracker.py", str(path), "users_tracker"])
    assert first is sys.modules["users_tracker"] and again == [first, first, first]
    assert tracker_class("users_cpfrp").__name__ == "UsersTracker"
    assert _events(log).count(["import", str(os.getpid())]) == 1


@pytest.mark.slow
def test_a_users_tracker_runs_in_the_grid_and_its_workers(user_module, tmp_path, capsys):
    path, log = user_module
    out = tmp_path / "out"
    before = len(_events(log))
    argv = ["--tracker", "users_cpfrp", "--tracker-module", str(path), "--policy", "scripted",
            "--episodes", "2", "--keypoint-noise-px", "1", "--ee-pos-noise-mm", "0",
            "--no-oracle-row", "--max-steps", "5", "--out", str(out), "--jobs", "2",
            "--no-progress"]
    assert main(argv) == 0
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in records) == [0, 1]
    assert all(r["tracker"] == "users_cpfrp" and r["tracker_modules"] == [str(path)]
               for r in records)
    # the user's class ran, in worker processes that imported the module themselves
    new = _events(log)[before:]
    resets = {pid for what, pid in new if what == "reset"}
    imports = {pid for what, pid in new if what == "import"}
    assert resets and str(os.getpid()) not in resets and resets <= imports
    # the grid (with its modules) is recorded: the same command resumes, nothing to run
    assert main(argv) == 0
    assert "0 to run" in capsys.readouterr().err


def test_a_module_that_cannot_be_imported_is_one_line(tmp_path, capsys):
    broken = tmp_path / "broken.py"
    broken.write_text("x = (\n")
    cases = {str(tmp_path / "missing.py"): "FileNotFoundError",
             str(broken): "SyntaxError", "no_such_module_here": "ModuleNotFoundError"}
    for module, why in cases.items():
        out = tmp_path / "out"
        assert main(["--tracker", "cpfrp", "--tracker-module", module, "--out", str(out),
                     "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and module in err[0] and why in err[0] and "tracker_modules" in err[0]
        assert not out.exists()
    with pytest.raises(ConfigError, match="no_such_module_here"):
        Grid(trackers=("cpfrp",), tracker_modules=("no_such_module_here",))


@pytest.mark.slow
def test_a_users_tracker_is_a_row_of_the_tracking_experiment(user_module, tmp_path, capsys):
    from experiments.cli import track

    path, _ = user_module
    out = tmp_path / "track"
    assert track.main(["--quick", "--trackers", "cpfrp,users_cpfrp", "--tracker-module",
                       str(path), "--out", str(out), "--no-progress"]) == 0
    summary = (out / "summary.md").read_text()
    assert "| users_cpfrp |" in summary and "| cpfrp |" in summary
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        track.main(["--quick", "--trackers", "users_cpfrp", "--tracker-module",
                    str(tmp_path / "missing.py"), "--no-progress"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--tracker-module" in err[0] and "missing.py" in err[0]


EDITED_MODULE = """
from dataclasses import dataclass

from trackers.config import CPFrpConfig
from trackers.constrained import CPFrp
from trackers.registry import register_tracker


@dataclass(frozen=True, kw_only=True)
class EditedConfig(CPFrpConfig):
    method: str = "edited_cpfrp"


@register_tracker
class Edited(CPFrp):
    name = "edited_cpfrp"
    config_class = EditedConfig
"""


def test_an_edited_module_is_not_resumed_on_its_old_episodes(tmp_path, cli_fails):
    path = tmp_path / "edited_tracker.py"
    path.write_text(EDITED_MODULE)
    out = tmp_path / "out"
    argv = ["--tracker", "edited_cpfrp", "--tracker-module", str(path), "--policy", "scripted",
            "--episodes", "1", "--keypoint-noise-px", "1", "--ee-pos-noise-mm", "0",
            "--no-oracle-row", "--max-steps", "5", "--n-particles", "100", "--out", str(out),
            "--no-progress"]
    assert main(argv) == 0
    path.write_text(EDITED_MODULE + "# the user's next idea\n")
    line = cli_fails(main, argv, "tracker module", str(path), "has changed", "new --out")
    assert "0 to run" not in line
