"""The pipeline end to end through its command line (experiments.cli.train, scripts/train.py): bad
input is one line and exit code 2 with nothing written; a tiny training run saves, reloads and acts;
Ctrl-C saves what exists."""

import csv
import dataclasses
import json
import pathlib
import shutil
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import regrasp_env  # noqa: F401
from experiments.cli import train as train_cli
from policies import load_policy
from policies.learned import LearnedPolicy
from policies.training import load_train_config, pipeline, rollout
from policies.training.config import CONFIG_DIR, config_file

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "train.py"


def train_main(argv):
    """The command line's ``main``, run in this process."""
    return train_cli.main(argv)


@pytest.fixture(scope="module")
def env():
    e = gym.make("NeedleRegrasp-v0", tracker="oracle", max_episode_steps=10)
    yield e
    e.close()


def _actions(env, checkpoint, seed=11):
    """The actions of a checkpoint's policy in one (short) episode, recorded by rollout."""
    data, _ = rollout(env, [seed], LearnedPolicy(checkpoint, env), 0.0, 0.0,
                      np.random.default_rng(0))
    return data.episodes[0]["action"]


# ------------------------------------------------------------------------------ bad input
def _bad_inputs(tmp_path):
    malformed = tmp_path / "malformed.yaml"
    malformed.write_text("default:\n  bc_epochs: [1, 2\n")
    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("default:\n  bc_epoch: 3\n")
    return {
        "malformed": (["--config", str(malformed)], [str(malformed), "not valid YAML"]),
        "unknown_key": (["--config", str(unknown)], [str(unknown), "'bc_epoch'"]),
        "missing_file": (["--config", str(tmp_path / "nope.yaml")], ["nope.yaml: no such file"]),
        "unknown_name": (["--config", "nosuch"], ["--config nosuch: no such file",
                                                  "built-in configs: residual, residual_noisy"]),
        "bad_set": (["--set", "batch_size=0"], ["--set batch_size", "'batch_size'"]),
        "unknown_set": (["--set", "bogus=1"], ["--set bogus", "'bogus'"]),
        "bad_flag": (["--seed", "-1"], ["--seed", "'seed'"]),
        "env_refuses": (["--set", "env_kwargs.bogus=1"], ["training environment", "bogus"]),
        "nothing": (["--set", "demo_episodes=0", "--total-timesteps", "0"], ["nothing to train"]),
        "bad_jobs": (["--jobs", "0"], ["--jobs must be at least 1"]),
        "stale_check": (["--set", "confirm_seed=500050"], ["confirm_seed", "eval seeds"]),
        "unknown_env": (["--env-id", "Foo-v0"], ["--env-id Foo-v0", "NeedleRegrasp-v0"]),
    }


@pytest.mark.parametrize("case", ["malformed", "unknown_key", "missing_file", "unknown_name",
                                  "bad_set",
                                  "unknown_set", "bad_flag", "env_refuses", "nothing",
                                  "bad_jobs", "stale_check", "unknown_env"])
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, capsys, case):
    argv, needles = _bad_inputs(tmp_path)[case]
    out = tmp_path / "out"
    assert train_main([*argv, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    for needle in needles:
        assert needle in err[0]
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.parametrize("how", [[str(SCRIPT)], ["-m", "experiments.cli.train"]],
                         ids=["script", "module"])
def test_bad_input_from_the_shell_has_no_traceback(tmp_path, how):
    argv, _ = _bad_inputs(tmp_path)["unknown_key"]
    res = subprocess.run([sys.executable, *how, *argv, "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert res.returncode == 2 and res.stdout == ""
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr


def test_default_config_is_found_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = train_cli.resolve(train_cli.parse_args(["--seed", "5"]))
    assert cfg.seed == 5 and cfg.bc_epochs == 3


def test_built_in_configs_by_name_and_by_checkout_path(tmp_path, monkeypatch):
    """``--config tiny``, ``tiny.yaml`` and ``configs/train/tiny.yaml`` from another directory
    all mean the built-in file; a file of the user's of the same name wins; an unknown name is
    one line listing the built-in configs, with nothing written."""
    monkeypatch.chdir(tmp_path)
    tiny = CONFIG_DIR / "tiny.yaml"
    assert tiny == ROOT / "configs" / "train" / "tiny.yaml" and tiny.is_file()
    for arg in ("tiny", "tiny.yaml", "configs/train/tiny.yaml"):
        assert config_file(arg) == tiny
        assert train_cli.resolve(train_cli.parse_args(["--config", arg])).demo_episodes == 6
    (tmp_path / "tiny.yaml").write_text("default:\n  demo_episodes: 2\n")
    assert config_file("tiny.yaml") == pathlib.Path("tiny.yaml")
    assert train_cli.resolve(train_cli.parse_args(["--config", "tiny.yaml"])).demo_episodes == 2
    assert config_file("elsewhere/tiny.yaml") == pathlib.Path("elsewhere/tiny.yaml")


# --------------------------------------------------------------------- tiny training run
TINY = ["demo_episodes=3", "bc_epochs=2", "net_arch=[16, 16]", "buffer_size=4000", "batch_size=32",
        "eval_freq=100", "eval_episodes=1", "critic_pretrain_steps=20",
        "critic_warmup_steps=20", "max_episode_steps=60", "confirm_episodes=2"]


def _tiny_argv(out, timesteps, seed=None):
    argv = ["--total-timesteps", str(timesteps), "--out", str(out), "--no-progress"]
    if seed is not None:
        argv += ["--seed", str(seed)]
    for item in TINY:
        argv += ["--set", item]
    return argv


def test_an_earlier_run_in_out_is_refused_and_left_as_it_was(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "model.zip").write_bytes(b"earlier model")
    (out / "notes.txt").write_text("the user's")
    assert train_main(_tiny_argv(out, 100)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --out ")
    for needle in (str(out), "model.zip", "--overwrite"):
        assert needle in err[0]
    assert sorted(p.name for p in out.iterdir()) == ["model.zip", "notes.txt"]
    assert (out / "model.zip").read_bytes() == b"earlier model"
    # a file where the directory should be
    assert train_main(_tiny_argv(out / "notes.txt", 100)) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: output directory {out / 'notes.txt'}: {out / 'notes.txt'} exists and is not "
        f"a directory"]
    assert (out / "notes.txt").read_text() == "the user's"


@pytest.mark.slow
def test_overwrite_leaves_no_file_of_the_earlier_run(tmp_path, monkeypatch, capsys):
    """With --overwrite, an earlier run's outputs are deleted before this run writes: a run
    interrupted before its first evaluation does not pass the earlier model.zip off as its own,
    and the earlier fresh check's files do not stay beside a run that made none. Files that are
    not the trainer's are kept."""
    out = tmp_path / "run"
    out.mkdir()
    earlier = {"model.zip": b"earlier", "rl_model.zip": b"earlier", "confirm.md": b"BC ships",
               "confirm.csv": b"seed", "meta.json": b"{}"}
    for name, data in earlier.items():
        (out / name).write_bytes(data)
    (out / "notes.txt").write_text("the user's")

    def interrupt(run):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "demonstrations", interrupt)
    assert train_main([*_tiny_argv(out, 100), "--overwrite"]) == 130
    err = capsys.readouterr().err
    assert "replaced an earlier run's outputs" in err
    meta = json.loads((out / "meta.json").read_text())
    assert meta["interrupted_in"] == "demos"
    assert sorted(meta["replaced"]) == sorted(earlier)
    for name in ("rl_model.zip", "confirm.md", "confirm.csv"):
        assert not (out / name).exists(), name
    assert (out / "notes.txt").read_text() == "the user's"
    assert (out / "model.zip").read_bytes() != b"earlier"
    LearnedPolicy(out / "model.zip")       # this run's (untrained) network, a real checkpoint


@pytest.mark.slow
def test_a_stage_without_updates_is_recorded_as_null_in_standard_json(tmp_path, capsys):
    """With ``bc_epochs=0`` behaviour cloning has no loss: ``meta.json`` records ``null`` (it
    wrote ``NaN``, which is not JSON; strict readers such as ``jq`` refuse it)."""
    out = tmp_path / "run"
    argv = [a if a != "bc_epochs=2" else "bc_epochs=0" for a in _tiny_argv(out, 20)]
    assert train_main(argv) == 0
    capsys.readouterr()

    def refuse(name):
        raise AssertionError(f"meta.json holds {name}, which is not JSON")

    meta = json.loads((out / "meta.json").read_text(), parse_constant=refuse)
    assert meta["stages"]["bc"]["epochs"] == 0 and meta["stages"]["bc"]["loss"] is None
    assert meta["evaluations"][0]["stage"] == "bc" and meta["evaluations"][0]["bc_loss"] is None


def test_tiny_training_run_saves_reloads_and_acts(tmp_path, env, capsys):
    out = tmp_path / "run"
    assert train_main(_tiny_argv(out, 200, seed=3)) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["rl_timesteps"] == 200 and not summary["interrupted"]
    for name in ("model.zip", "last_model.zip", "bc_model.zip", "config.yaml", "meta.json",
                 "log.csv", "curve.png"):
        assert (out / name).is_file(), name
    meta = json.loads((out / "meta.json").read_text())
    assert meta["seed"] == 3 and "--total-timesteps 200" in meta["command"]
    assert meta["config"]["net_arch"] == [16, 16]
    assert meta["stages"]["rl_setup"]["prefilled_transitions"] > 0
    # the record reproduces the run's config
    cfg = load_train_config(out / "config.yaml")
    assert cfg.seed == 3 and cfg.total_timesteps == 200 and cfg.net_arch == (16, 16)
    assert cfg.to_dict() == meta["config"]
    with open(out / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["stage"] for r in rows] == ["bc", "rl", "rl"]
    # one critic update after each RL step (train_freq 1, learning_starts 0: the evaluation at
    # step t comes before that step's update), none before RL; losses where there were updates
    assert [int(r["gradient_steps"]) for r in rows] == [0, 99, 199]
    assert [r["rl_steps"] for r in rows] == ["", "100", "200"]
    assert meta["gradient_steps"] == 200 and meta["stages"]["rl"]["gradient_steps"] == 200
    assert rows[0]["critic_loss"] == "" and rows[0]["bc_loss"] != ""
    assert all(float(r["critic_loss"]) > 0 and r["actor_loss"] != "" for r in rows[1:])
    # the paired comparison with the first (bc) row: none in it; in the others, counts of the
    # one evaluation episode that add up with the success counts
    assert rows[0]["gained"] == rows[0]["lost"] == rows[0]["mcnemar_p"] == ""
    for r in rows[1:]:
        gained, lost = int(r["gained"]), int(r["lost"])
        assert int(r["successes"]) - int(rows[0]["successes"]) == gained - lost
        assert 0.0 < float(r["mcnemar_p"]) <= 1.0
    steps = [int(r["env_steps"]) for r in rows]
    assert steps[0] == meta["stages"]["demos"]["transitions"]
    assert steps[2] - steps[1] == 100 and steps[1] - steps[0] == 100
    assert isinstance(load_policy(str(out / "model.zip"), env), LearnedPolicy)
    # two fresh episodes cannot make any gain significant (p >= 0.5), so model.zip is behaviour
    # cloning's whether the check ran (an RL evaluation was the best) or not (bc's was)
    conf = meta["confirmation"]
    assert meta["ships"] == "bc"
    if conf["ran"]:
        assert conf["episodes"] == 2 and conf["ships"] == "bc" and conf["mcnemar_p"] >= 0.5
        for name in ("rl_model.zip", "confirm.md", "confirm.csv"):
            assert (out / name).is_file(), name
    else:
        assert meta["best"]["stage"] == "bc" and "bc's" in conf["why"]
    np.testing.assert_array_equal(_actions(env, out / "model.zip"),
                                  _actions(env, out / "bc_model.zip"))
    acts = _actions(env, out / "model.zip")
    assert len(acts) and np.all(np.isfinite(acts)) and np.all(np.abs(acts) <= 1.0)
    # the saved policy is the trained one: a copy acts identically
    shutil.copy(out / "last_model.zip", tmp_path / "copy.zip")
    np.testing.assert_array_equal(_actions(env, out / "last_model.zip"),
                                  _actions(env, tmp_path / "copy.zip"))
    assert (out / "model.zip").stat().st_size < 1e6


class _Recorder:
    """What :meth:`pipeline.Run.record` reads of a run, with ``evaluate`` replaced by the given
    per-episode outcomes, one list per call."""

    def __init__(self, monkeypatch, tmp_path, outcomes):
        calls = iter(outcomes)

        def fake_evaluate(policy, env, seeds):
            o = next(calls)
            return {"success_rate": sum(o) / len(o), "successes": sum(o), "episodes": len(o),
                    "mean_steps": 50.0, "outcomes": list(o)}

        monkeypatch.setattr(pipeline, "evaluate", fake_evaluate)
        monkeypatch.setattr(pipeline, "save_model", lambda model, path: None)
        model = type("M", (), {"policy": None, "n_updates": 0})()
        self.run = pipeline.Run(
            cfg=load_train_config(ROOT / "configs" / "train" / "tiny.yaml"), env_id="x",
            out=tmp_path, raw_env=None, eval_env=None, venv=None, model=model, rng=None,
            meta={"evaluations": []}, log=pipeline.CsvLog(tmp_path / "log.csv"), t_start=0.0)


def test_each_evaluation_is_paired_with_the_first(monkeypatch, tmp_path):
    """gained / lost / McNemar p against the first evaluation's episodes: 6 episodes only the
    second succeeds in and none the reverse give p = 2 * 0.5**6; a third evaluation that swaps
    two of each gives 2 / 2 and p = 1; the first row has none."""
    ref = [False] * 6 + [True] * 4
    third = [True, True] + [False] * 4 + [False, False, True, True]
    rec = _Recorder(monkeypatch, tmp_path, [ref, [True] * 10, third])
    for stage in ("bc", "rl", "rl"):
        rec.run.record(stage)
    with open(tmp_path / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["gained"], r["lost"]) for r in rows] == [("", ""), ("6", "0"), ("2", "2")]
    assert rows[0]["mcnemar_p"] == ""
    assert float(rows[1]["mcnemar_p"]) == pytest.approx(2 * 0.5 ** 6)
    assert float(rows[2]["mcnemar_p"]) == 1.0
    # the reference stays the first evaluation, not the previous one
    assert rec.run.reference == ref


@pytest.mark.parametrize("gained, lost, ships", [
    (6, 0, "rl"),   # p = 2 * 0.5**6 = 0.031 < 0.05
    (5, 0, "bc"),   # p = 0.0625: not significant
    (16, 4, "rl"),  # p = 0.012
    (0, 6, "bc"),   # significant, the wrong way
    (3, 3, "bc"),
])
def test_the_fresh_check_ships_rl_only_on_a_significant_gain(gained, lost, ships):
    bc = [False] * gained + [True] * lost + [True] * 10 + [False] * 5
    rl = [True] * gained + [False] * lost + [True] * 10 + [False] * 5
    d = pipeline.confirm_decision(rl, bc, 0.05)
    assert (d["ships"], d["gained"], d["lost"]) == (ships, gained, lost)
    if (gained, lost) == (6, 0):
        assert d["mcnemar_p"] == pytest.approx(2 * 0.5 ** 6)


def _fake_episodes(bc, rl):
    from policies.training.compare import Episode

    return [Episode(seed=700000 + i, variant=0, success=(b, r), reason=("" if b else "missed",
                    "" if r else "collision"), steps=(50, 50)) for i, (b, r) in
            enumerate(zip(bc, rl, strict=True))]


@pytest.mark.parametrize("rl_wins", [True, False])
def test_the_fresh_check_replaces_model_zip_unless_rl_passes(monkeypatch, tmp_path, rl_wins):
    """The stage on files standing for the checkpoints: an RL best evaluation is kept as
    rl_model.zip; model.zip stays it after 8 gained / 0 lost and becomes bc_model.zip after
    4 / 2; the report and episodes are written; the fresh seeds are the config's."""
    bc = [False] * 8 + [True] * 20 if rl_wins else [False] * 4 + [True] * 2 + [True] * 22
    rl = [True] * 28 if rl_wins else [True] * 4 + [False] * 2 + [True] * 22
    seen = {}

    def fake_run_paired(checkpoints, cfg, seeds, jobs=1, env_id="", on_episode=None):
        seen.update(checkpoints=[pathlib.Path(c).name for c in checkpoints], seeds=seeds,
                    jobs=jobs)
        return _fake_episodes(bc, rl)

    monkeypatch.setattr(pipeline, "run_paired", fake_run_paired)
    rec = _Recorder(monkeypatch, tmp_path, [])
    run = rec.run
    run.cfg = dataclasses.replace(run.cfg, confirm_episodes=28, confirm_seed=700000)
    run.jobs = 2
    run.progress = False
    (tmp_path / "bc_model.zip").write_bytes(b"bc")
    (tmp_path / "model.zip").write_bytes(b"rl")
    run.meta["best"] = {"stage": "rl", "rl_steps": 20000}
    run.meta["stages"] = {"bc": {}}
    pipeline.confirmation(run)
    assert seen == {"checkpoints": ["bc_model.zip", "rl_model.zip"],
                    "seeds": range(700000, 700028), "jobs": 2}
    assert (tmp_path / "rl_model.zip").read_bytes() == b"rl"
    assert (tmp_path / "model.zip").read_bytes() == (b"rl" if rl_wins else b"bc")
    conf = run.meta["confirmation"]
    assert conf["ran"] and conf["ships"] == ("rl" if rl_wins else "bc")
    assert (conf["gained"], conf["lost"]) == ((8, 0) if rl_wins else (4, 2))
    assert conf["bc_successes"] == sum(bc) and conf["rl_successes"] == sum(rl)
    assert ("RL ships" if rl_wins else "BC ships") in (tmp_path / "confirm.md").read_text()
    note = pipeline.confirmation_note(conf)
    assert ("+8 /\n-0" if rl_wins else "+4 /\n-2") in note
    assert note.endswith("model.zip = RL" if rl_wins else "model.zip = BC")
    with open(tmp_path / "confirm.csv") as f:
        assert len(list(csv.DictReader(f))) == 28


def test_an_interrupted_fresh_check_leaves_the_best_evaluation(monkeypatch, tmp_path):
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_paired", interrupt)
    rec = _Recorder(monkeypatch, tmp_path, [])
    rec.run.progress = False
    (tmp_path / "bc_model.zip").write_bytes(b"bc")
    (tmp_path / "model.zip").write_bytes(b"rl")
    rec.run.meta["best"] = {"stage": "rl"}
    rec.run.meta["stages"] = {"bc": {}}
    with pytest.raises(KeyboardInterrupt):
        pipeline.confirmation(rec.run)
    conf = rec.run.meta["confirmation"]
    assert not conf["ran"] and conf["why"].startswith("interrupted")
    assert (tmp_path / "model.zip").read_bytes() == b"rl"
    assert not (tmp_path / "confirm.md").exists()


def test_the_fresh_check_runs_only_for_an_rl_best(monkeypatch, tmp_path):
    def fail(*args, **kwargs):
        raise AssertionError("no check expected")

    monkeypatch.setattr(pipeline, "run_paired", fail)
    rec = _Recorder(monkeypatch, tmp_path, [])
    (tmp_path / "bc_model.zip").write_bytes(b"bc")
    (tmp_path / "model.zip").write_bytes(b"bc")
    rec.run.meta["best"] = {"stage": "bc"}
    rec.run.meta["stages"] = {"bc": {}}
    pipeline.confirmation(rec.run)
    assert not rec.run.meta["confirmation"]["ran"]
    assert not (tmp_path / "rl_model.zip").exists()
    # an RL best without this run's behaviour cloning (bc_model.zip left by an earlier run)
    rec.run.meta["best"] = {"stage": "rl"}
    rec.run.meta["stages"] = {}
    pipeline.confirmation(rec.run)
    assert "no behaviour-cloned policy" in rec.run.meta["confirmation"]["why"]
    rec.run.meta["stages"] = {"bc": {}}
    rec.run.meta["best"] = {"stage": "rl"}
    rec.run.cfg = dataclasses.replace(rec.run.cfg, confirm_episodes=0)
    pipeline.confirmation(rec.run)
    assert rec.run.meta["confirmation"]["why"] == "confirm_episodes is 0"
    assert (tmp_path / "model.zip").read_bytes() == b"bc"


@pytest.mark.slow
def test_interrupt_saves_what_exists(tmp_path, monkeypatch):
    """Ctrl-C as RL starts: the stage is named, the behaviour-cloned policy (evaluated) is
    saved and loads."""
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "prefill", interrupt)
    out = tmp_path / "run"
    assert train_main(_tiny_argv(out, 100)) == 130
    meta = json.loads((out / "meta.json").read_text())
    assert meta["interrupted"] and meta["interrupted_in"] == "rl"
    assert meta["rl_timesteps"] == 0 and "bc" in meta["stages"]
    assert (out / "model.zip").is_file() and (out / "log.csv").is_file()
    with open(out / "log.csv") as f:
        assert [r["stage"] for r in csv.DictReader(f)] == ["bc"]
    LearnedPolicy(out / "model.zip")


def test_an_rl_network_interrupted_before_the_check_does_not_ship(monkeypatch, tmp_path):
    """An RL best evaluation becomes model.zip only by passing the fresh check: a run
    interrupted in RL (or in the check) shipped it unchecked ("ships": "rl")."""
    rec = _Recorder(monkeypatch, tmp_path, [])
    run = rec.run
    run.model = type("M", (), {"policy": None, "n_updates": 3, "num_timesteps": 7})()
    run.close = lambda: None
    monkeypatch.setattr(pipeline, "plot_curve", lambda *args, **kwargs: None)
    (tmp_path / "bc_model.zip").write_bytes(b"bc")
    (tmp_path / "model.zip").write_bytes(b"rl")          # the best evaluation was RL's
    run.meta.update(best={"stage": "rl"}, stages={"bc": {}}, interrupted=True,
                    interrupted_in="rl")
    pipeline.finish(run)
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert (tmp_path / "model.zip").read_bytes() == b"bc"
    assert (tmp_path / "rl_model.zip").read_bytes() == b"rl"
    assert meta["ships"] == "bc" and meta["confirmation"]["why"].startswith("interrupted")
    # with the check switched off (confirm_episodes 0) the best evaluation ships, as configured
    (tmp_path / "model.zip").write_bytes(b"rl")
    (tmp_path / "rl_model.zip").unlink()
    run.cfg = dataclasses.replace(run.cfg, confirm_episodes=0)
    run.meta.pop("confirmation")
    pipeline.finish(run)
    assert (tmp_path / "model.zip").read_bytes() == b"rl"
