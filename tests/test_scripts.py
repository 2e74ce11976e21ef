"""The command-line scripts are thin front ends that run end to end on small inputs."""

import json
import pathlib
import subprocess
import sys

import pytest

from regrasp_env.task import FAILURE_REASONS

ROOT = pathlib.Path(__file__).resolve().parent.parent
FRONT_ENDS = ("evaluate", "track", "reconstruct", "bench", "compare", "rig", "tolerance",
              "rollout", "plain_sb3", "train", "compare_checkpoints", "train_detector",
              "eval_detector")
CLI_MODULES = sorted(p.stem for p in (ROOT / "experiments" / "cli").glob("*.py")
                     if p.stem not in ("__init__", "__main__"))


def _run(*args, check=True):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT,
                          check=check, timeout=300)


@pytest.mark.parametrize("name", FRONT_ENDS)
def test_front_ends_are_thin_and_have_help(name):
    path = ROOT / "scripts" / f"{name}.py"
    assert len(path.read_text().splitlines()) <= 250
    out = _run(f"scripts/{name}.py", "--help")
    assert out.stdout.startswith("usage:")


def test_every_command_line_has_a_front_end_and_runs_as_a_module(tmp_path):
    """Each ``experiments.cli`` module has its ``scripts/`` front end (and the front ends are
    exactly these), and runs as ``python -m experiments.cli.NAME`` (what an installed package
    has): ``--help`` prints its usage and exits 0. One interpreter runs them all, as ``-m``
    does (``runpy.run_module`` as ``__main__``), from a directory outside the checkout."""
    assert sorted(FRONT_ENDS) == CLI_MODULES
    scripts = sorted(p.stem for p in (ROOT / "scripts").glob("*.py"))
    assert sorted([*CLI_MODULES, "make_psm_urdf"]) == scripts
    code = (
        "import contextlib, io, json, runpy, sys\n"
        "res = {}\n"
        f"for name in {CLI_MODULES!r}:\n"
        "    sys.argv = [name + '.py', '--help']\n"
        "    buf = io.StringIO()\n"
        "    try:\n"
        "        with contextlib.redirect_stdout(buf):\n"
        "            runpy.run_module('experiments.cli.' + name, run_name='__main__')\n"
        "        res[name] = ('no exit', buf.getvalue())\n"
        "    except SystemExit as exc:\n"
        "        res[name] = (exc.code, buf.getvalue())\n"
        "print(json.dumps(res))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=tmp_path, check=True, timeout=300)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    for name in CLI_MODULES:
        code_, text = res[name]
        assert code_ in (0, None) and text.startswith("usage:"), (name, res[name])


def test_the_package_lists_its_command_lines(tmp_path):
    """``python -m experiments.cli`` lists every command line (its list cannot drift from the
    modules); an argument is one line and exit code 2."""
    from experiments.cli.__main__ import COMMANDS

    assert sorted(COMMANDS) == CLI_MODULES
    out = subprocess.run([sys.executable, "-m", "experiments.cli"], capture_output=True,
                         text=True, cwd=tmp_path, check=True, timeout=120)
    assert out.stdout.startswith("usage: python -m experiments.cli.NAME")
    listed = [line.split()[0] for line in out.stdout.splitlines() if line.startswith("  ")]
    assert sorted(listed) == CLI_MODULES
    bad = subprocess.run([sys.executable, "-m", "experiments.cli", "train"], capture_output=True,
                         text=True, cwd=tmp_path, timeout=120)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "run python -m experiments.cli.train" in bad.stderr


CTRL_C_WHILE_LOADING = """
import contextlib, io, json, runpy, sys
class CtrlC:  # a Ctrl-C arriving while the command line's module is imported
    def find_spec(self, name, path=None, target=None):
        if name == "experiments.cli." + sys.argv[2]:
            raise KeyboardInterrupt
sys.meta_path.insert(0, CtrlC())
out = {}
for name in sys.argv[1].split(","):
    sys.argv[2:] = [name]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            runpy.run_path(f"scripts/{name}.py", run_name="__main__")
            code = None
        except SystemExit as e:
            code = e.code
    out[name] = [code, err.getvalue()]
print(json.dumps(out))
"""


def test_ctrl_c_while_a_front_end_loads_is_one_line_and_130():
    """The libraries take seconds to import; a Ctrl-C then was a traceback through them."""
    out = _run("-c", CTRL_C_WHILE_LOADING, ",".join(FRONT_ENDS), "")
    got = json.loads(out.stdout.strip().splitlines()[-1])
    for name in FRONT_ENDS:
        assert got[name] == [130, "interrupted while loading: nothing run\n"], name


def test_evaluate_json_single_cell():
    out = _run("scripts/evaluate.py", "--policy", "scripted", "--tracker", "oracle",
               "--episodes", "5", "--seed", "0", "--json", "--no-progress")
    res = json.loads(out.stdout)
    assert res["episodes"] == 5
    assert 0.0 <= res["success_rate"] <= 1.0
    assert set(res["failure_reasons"]) == set(FAILURE_REASONS)
    assert res["successes"] + sum(res["failure_reasons"].values()) == 5
    lo, hi = res["wilson95"]
    assert lo <= res["success_rate"] <= hi


def test_evaluate_readable_and_noise_flags():
    out = _run("scripts/evaluate.py", "--episodes", "2", "--keypoint-noise-px", "2",
               "--ee-pos-noise-mm", "1", "--ee-rot-noise-deg", "5", "--no-progress")
    assert "success rate" in out.stdout


def test_bad_input_through_the_script_is_one_line():
    out = _run("scripts/track.py", "--n-particles", "0", check=False)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "track.py: error: argument --n-particles: must be an integer >= 1, got '0' "
        "(see --help)"]


@pytest.mark.slow
def test_bench_json():
    out = _run("scripts/bench.py", "--json", "--steps", "50", "--resets", "5",
               "--tracker-frames", "2", "--policy-episodes", "1")
    res = json.loads(out.stdout)
    for key in ("env_reset_ms", "env_steps_per_s", "env_steps_per_s_oracle",
                "policy_ms_scripted", "policy_ms_learned"):
        assert res[key] > 0
    # one episode each, on the same seed, ends within the episode length
    assert 1 <= res["policy_steps_scripted"] <= 150 and 1 <= res["policy_steps_learned"] <= 150


def test_rig_check_writes_its_table_and_refuses_bad_flags(tmp_path):
    out = _run("scripts/rig.py", "--episodes", "10", "--steps", "2", "--epochs", "50",
               "--out", str(tmp_path), "--no-progress")
    assert "fixed:" in out.stdout and "jittered 10 mm / 10 deg:" in out.stdout
    table = (tmp_path / "rig.md").read_text()
    assert table.count("\n| fixed |") == 1 and "| jittered 10 mm / 10 deg |" in table
    bad = _run("scripts/rig.py", "--jitter-deg", "60", check=False)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "--jitter-deg" in bad.stderr


def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("name", ["track", "reconstruct", "bench", "eval_detector", "rollout",
                                  "plain_sb3"])
def test_ctrl_c_in_a_run_that_writes_at_the_end_is_one_line_and_130(name, tmp_path,
                                                                      monkeypatch, capsys):
    """Ctrl-C while the work runs (its entry point made to raise): exit code 130, one line on
    stderr, and nothing in the output directory."""
    import runpy

    import experiments.benchmark
    import experiments.cli.track
    import experiments.reconstruction
    import regrasp_env.detector_data

    out = tmp_path / "out"
    if name == "track":
        monkeypatch.setattr(experiments.cli.track, "run_experiment", _interrupt)
        main, argv = experiments.cli.track.main, ["--quick", "--out", str(out), "--no-progress"]
    elif name == "reconstruct":
        from experiments.cli import reconstruct

        monkeypatch.setattr(experiments.reconstruction, "run_reconstruction", _interrupt)
        main, argv = reconstruct.main, ["--out", str(out)]
    elif name == "rollout":
        import experiments.rollout
        from experiments.cli import rollout

        monkeypatch.setattr(experiments.rollout, "record_rollout", _interrupt)
        main, argv = rollout.main, ["--tracker", "oracle", "--out", str(out / "r.gif")]
    elif name == "plain_sb3":
        import experiments.plain_sb3
        from experiments.cli import plain_sb3

        monkeypatch.setattr(experiments.plain_sb3, "run", _interrupt)
        main, argv = plain_sb3.main, ["--steps", "10", "--no-progress"]
    elif name == "bench":
        from experiments.cli import bench

        monkeypatch.setattr(experiments.benchmark, "run_benchmarks", _interrupt)
        main, argv = bench.main, []
    else:
        monkeypatch.setattr(regrasp_env.detector_data, "render_frames", _interrupt)
        main = runpy.run_path(str(ROOT / "scripts" / "eval_detector.py"), run_name="cli")["main"]
        argv = ["--out", str(out), "--no-progress"]
    try:
        code = main(argv)
    except KeyboardInterrupt:
        pytest.fail(f"Ctrl-C in {name} escaped as a traceback")
    assert code == 130
    assert capsys.readouterr().err.strip().splitlines() == ["interrupted: nothing written"]
    assert not out.exists() or list(out.iterdir()) == []


def test_a_runs_record_names_the_command_as_it_was_run(monkeypatch):
    """``experiments.cli.command_line``: run as a module, the record says ``python -m``; run as
    the checkout's script, or called with its arguments, it names the script (in a checkout);
    arguments are quoted for the shell."""
    from experiments import cli

    module_file = ROOT / "experiments" / "cli" / "train.py"
    monkeypatch.setattr(sys, "argv", [str(module_file), "--out", "runs/a b"])
    assert cli.command_line("train", None) == "python -m experiments.cli.train --out 'runs/a b'"
    monkeypatch.setattr(sys, "argv", ["scripts/train.py", "--out", "x"])
    assert cli.command_line("train", None) == "python scripts/train.py --out x"
    monkeypatch.setattr(sys, "argv", [str(module_file)])
    assert cli.command_line("train", ["--seed", "3"]) == "python scripts/train.py --seed 3"


@pytest.mark.parametrize("script, flag", [("train", "--seed"), ("compare_checkpoints",
                                                                 "--episodes")])
def test_a_bad_flag_value_of_the_trainer_and_the_comparison_is_one_line(script, flag):
    """The policy trainer and the checkpoint comparison parse their flags with ``cli.Parser`` as
    the other command lines do: a value that is not a number is one line naming the flag, exit 2
    (they printed argparse's usage block and the error, five lines)."""
    args = [flag, "x"] if script == "train" else ["learned", flag, "x"]
    out = _run(f"scripts/{script}.py", *args, check=False)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and f"argument {flag}: invalid int value: 'x'" in lines[0], lines
