"""The evaluation command line (experiments.cli.evaluate, behind scripts/evaluate.py) on small
grids: pairing, resumption after a kill, bad input, parallel and Ray backends."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest
import yaml

from experiments.cli.evaluate import main
from experiments.runner import make_env_and_policy
from policies.scripted import PHASES

ROOT = pathlib.Path(__file__).resolve().parent.parent

SMALL = ["--tracker", "oracle", "--policy", "scripted", "--keypoint-noise-px", "1",
         "--ee-pos-noise-mm", "0", "--no-progress"]


def _lines(out):
    return [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]


def _grid_yaml(tmp_path, **kw):
    data = {"name": "t", "policy": "scripted", "trackers": ["oracle", "none"],
            "ee_noise": [[0, 0]], "keypoint_noise_px": [1], "trials": 3, "seed": 5,
            "n_particles": None, "max_steps": 150}
    data.update(kw)
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_trials_are_paired_across_trackers(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["--grid", str(_grid_yaml(tmp_path)), "--out", str(out), "--no-progress"]) == 0
    recs = _lines(out)
    assert len(recs) == 6
    by = {(r["tracker"], r["trial"]): r for r in recs}
    for trial in range(3):
        a, b = by[("oracle", trial)], by[("none", trial)]
        assert a["seed"] == b["seed"] == 5 + trial
        assert a["scene"] == b["scene"]  # the same initial scene
        assert a["needle_radius_mm"] == 5.4
        assert "error_at_grasp" not in b  # no tracker, no errors
    assert by[("oracle", 0)]["scene"] != by[("oracle", 1)]["scene"]
    table = (out / "table.md").read_text()
    assert "McNemar" in table and "oracle" in table
    assert (out / "success.png").stat().st_size > 1000
    assert (out / "results.csv").read_text().count("\n") == 3
    assert "McNemar" in capsys.readouterr().out
    # where the episodes ended: the planner's phase in every record, the oracle row in failures.md
    assert all(r["policy_phase"] in PHASES and r["failed_clamps"] >= 0 for r in recs)
    assert "| oracle | " in (out / "failures.md").read_text()


def test_records_carry_tracking_errors_in_display_units(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["--out", str(out), "--tracker", "pf", "--n-particles", "100", "--episodes",
                 "1", "--max-steps", "10", "--policy", "scripted", "--no-progress"]) == 0
    rec = _lines(out)[0]
    assert set(rec["error_at_grasp"]) == {"pos_mm", "rot_deg", "rel_pos_mm", "rel_rot_deg",
                                          "grasped"}
    assert set(rec["mean_error"]) == {"pos_mm", "rel_pos_mm"}
    # a 2-D needle estimate off by less than a needle, in mm (not m): 0.05 < error < 20
    assert 0.05 < rec["mean_error"]["pos_mm"] < 20.0
    assert 0.0 <= rec["error_at_grasp"]["rot_deg"] <= 180.0


@pytest.mark.slow
def test_resume_after_kill_loses_nothing_and_duplicates_nothing(tmp_path):
    out = tmp_path / "out"
    args = [sys.executable, "scripts/evaluate.py", "--out", str(out), "--episodes", "25",
            *SMALL]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    path = out / "episodes.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline:
        if path.exists() and path.read_text().count("\n") >= 3:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = path.read_text().count("\n")
    assert 3 <= done_before < 25
    res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300, check=True)
    recs = _lines(out)
    keys = [(r["tracker"], r["trial"]) for r in recs]
    assert len(keys) == 25 and len(set(keys)) == 25
    assert sorted(r["trial"] for r in recs) == list(range(25))
    assert "McNemar" not in res.stdout  # a single tracker: no paired test


@pytest.mark.parametrize("newline", [False, True], ids=["cut", "cut_with_newline"])
def test_interrupted_last_line_is_reported_and_rerun(tmp_path, capsys, newline):
    out = tmp_path / "out"
    assert main(["--out", str(out), "--episodes", "3", *SMALL]) == 0
    path = out / "episodes.jsonl"
    text = path.read_text()
    last = text.splitlines()[-1]
    path.write_text(text[: len(text) - len(last) // 2 - 1] + ("\n" if newline else ""))
    capsys.readouterr()
    assert main(["--out", str(out), "--episodes", "3", *SMALL]) == 0
    assert "incomplete or corrupt" in capsys.readouterr().err
    assert (out / "episodes.jsonl.corrupt").exists()
    assert sorted(r["trial"] for r in _lines(out)) == [0, 1, 2]


def test_blank_line_is_harmless(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["--out", str(out), "--episodes", "2", *SMALL]) == 0
    path = out / "episodes.jsonl"
    path.write_text(path.read_text().replace("\n", "\n\n", 1))
    assert main(["--out", str(out), "--episodes", "2", *SMALL]) == 0
    assert "2 episodes in" in capsys.readouterr().out


def test_corrupt_middle_line_is_refused(tmp_path, capsys, cli_fails):
    out = tmp_path / "out"
    main(["--out", str(out), "--episodes", "3", *SMALL])
    path = out / "episodes.jsonl"
    lines = path.read_text().splitlines()
    lines[1] = lines[1][:20]
    path.write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    cli_fails(main, ["--out", str(out), "--episodes", "3", *SMALL], "line 2", str(path))


def test_episode_outside_the_grid_is_refused_not_counted(tmp_path, capsys, cli_fails):
    out = tmp_path / "out"
    main(["--out", str(out), "--episodes", "2", *SMALL])
    path = out / "episodes.jsonl"
    rec = json.loads(path.read_text().splitlines()[0])
    rec.update(trial=99, seed=99)
    path.write_text(path.read_text() + json.dumps(rec) + "\n")
    text = path.read_text()
    capsys.readouterr()
    cli_fails(main, ["--out", str(out), "--episodes", "2", *SMALL], "99", "not part of the grid")
    assert path.read_text() == text


def test_grid_change_is_refused(tmp_path, capsys, cli_fails):
    out = tmp_path / "out"
    main(["--out", str(out), "--episodes", "2", *SMALL])
    capsys.readouterr()
    cli_fails(main, ["--out", str(out), "--episodes", "3", *SMALL], "another grid", "trials")
    assert len(_lines(out)) == 2  # nothing lost


def test_corrupt_grid_json_is_a_clear_error(tmp_path, cli_fails):
    out = tmp_path / "out"
    out.mkdir()
    (out / "grid.json").write_text("{not json")
    cli_fails(main, ["--out", str(out), "--episodes", "2", *SMALL], str(out / "grid.json"))
    assert sorted(p.name for p in out.iterdir()) == ["grid.json"]


@pytest.mark.parametrize("target", ["file", "under_file"])
def test_unwritable_out_is_found_before_any_episode(tmp_path, cli_fails, target):
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    out = blocker if target == "file" else blocker / "out"
    cli_fails(main, ["--out", str(out), "--episodes", "2", *SMALL], str(out), "not a directory")


def test_negative_seed_is_refused_before_anything_is_written(tmp_path, cli_fails):
    out = tmp_path / "out"
    cli_fails(main, ["--out", str(out), "--seed", "-1", *SMALL], "--seed", ">= 0")
    assert not out.exists()
    cli_fails(main, ["--grid", str(_grid_yaml(tmp_path, seed=-1)), "--out", str(out)],
              "grid.yaml", "seed")
    assert not out.exists()
    # the corrected command then runs
    assert main(["--out", str(out), "--seed", "0", "--episodes", "1", *SMALL]) == 0


@pytest.mark.parametrize("text, words", [
    ("trials: 3\ntrackers: [pf\n", ["not valid YAML"]),
    ("trials: 3\ntrials: 4\n", ["duplicate key 'trials'"]),
    ("colour: red\n", ["colour"]),
    ("needle_radius_mm: 100\n", ["needle_radius_mm", "100 mm"]),
])
def test_bad_grid_file_is_one_line(tmp_path, cli_fails, text, words):
    path = tmp_path / "g.yaml"
    path.write_text(text)
    out = tmp_path / "out"
    argv = ["--grid", str(path), "--out", str(out), "--policy", "scripted", "--tracker", "oracle"]
    cli_fails(main, argv, str(path), *words)
    assert not out.exists()


def test_grid_file_numbers_like_1e_minus_1_are_numbers(tmp_path, capsys):
    path = _grid_yaml(tmp_path, trials=1, trackers=["oracle"])
    path.write_text(path.read_text().replace("- 1\n", "- 1e-1\n", 1))
    out = tmp_path / "out"
    assert main(["--grid", str(path), "--out", str(out), "--no-progress"]) == 0
    assert _lines(out)[0]["keypoint_noise_px"] == 0.1


def test_unknown_grid_name(tmp_path, cli_fails):
    cli_fails(main, ["--grid", "no_such_grid", "--out", str(tmp_path / "o")], "not found",
              "paper")


@pytest.mark.parametrize("text, words", [
    ("method: cpfrp\nn_particles: [500\n", ["not valid YAML"]),
    ("method: cpfrp\nn_particles: 500\nn_particles: 600\n", ["duplicate key"]),
    ("method: cpfrp\nparticles: 500\n", ["particles"]),
])
def test_bad_tracker_config_is_one_line(tmp_path, cli_fails, text, words):
    path = tmp_path / "my_cpfrp.yaml"
    path.write_text(text)
    out = tmp_path / "out"
    argv = ["--tracker-config", str(path), "--out", str(out), "--policy", "scripted",
            "--episodes", "1", "--no-progress"]
    cli_fails(main, argv, *words)
    assert not out.exists()


def test_tracker_config_exponent_floats_are_numbers(tmp_path, capsys):
    path = tmp_path / "my_cpfrp.yaml"
    path.write_text("method: cpfrp\nn_particles: 50\nfeasible_pos_tol: 5e-4\n")
    out = tmp_path / "out"
    assert main(["--tracker-config", str(path), "--out", str(out), "--policy", "scripted",
                 "--episodes", "1", "--keypoint-noise-px", "1", "--ee-pos-noise-mm", "0",
                 "--max-steps", "5", "--no-progress"]) == 0
    assert [r["tracker"] for r in _lines(out)] == ["my_cpfrp", "oracle"]   # + the oracle row


@pytest.mark.parametrize("flag", [["--episodes", "0"], ["--ee-pos-noise-mm", "-1"],
                                  ["--n-particles", "0"], ["--max-steps", "0"],
                                  ["--jobs", "0"], ["--needle-radius", "-2"],
                                  ["--needle-radius", "nan"], ["--seed", "x"]])
def test_bad_flags_are_named(cli_fails, flag):
    cli_fails(main, [*flag, "--no-progress"], flag[0])


@pytest.mark.parametrize("flag, words", [
    (["--tracker", "nonsense"], ["nonsense"]), (["--policy", "nonsense"], ["nonsense"]),
    (["--needle-radius", "100"], ["--needle-radius", "100 mm"]),
    (["--needle-radius", "0.5"], ["--needle-radius", "0.5 mm"]),
])
def test_bad_values_are_one_line(cli_fails, flag, words):
    cli_fails(main, [*flag, "--episodes", "1", "--no-progress"], *words)


def test_needle_radius_reaches_the_environment(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["--out", str(out), "--episodes", "2", "--needle-radius", "7", *SMALL]) == 0
    recs = _lines(out)
    assert [r["needle_radius_mm"] for r in recs] == [7.0, 7.0]
    env, _ = make_env_and_policy(recs[0])
    assert env.unwrapped.needle_radius == pytest.approx(7e-3)
    assert json.loads((out / "grid.json").read_text())["needle_radius_mm"] == 7.0


@pytest.mark.slow
def test_parallel_and_ray_match_serial(tmp_path):
    pytest.importorskip("ray")
    grid = _grid_yaml(tmp_path, trials=2)
    outs = {}
    for name, extra in (("serial", []), ("jobs", ["--jobs", "2"]),
                        ("ray", ["--backend", "ray", "--jobs", "1"])):
        out = tmp_path / name
        subprocess.run([sys.executable, "scripts/evaluate.py", "--grid", str(grid), "--out",
                        str(out), "--no-progress", *extra], capture_output=True, text=True,
                       cwd=ROOT, check=True, timeout=300)
        outs[name] = sorted((r["tracker"], r["trial"], r["success"], r["steps"],
                             r["scene"]["alpha_goal"]) for r in _lines(out))
    assert outs["serial"] == outs["jobs"] == outs["ray"]


def test_resume_with_an_environment_that_resets_differently_is_refused(tmp_path, capsys,
                                                                       cli_fails):
    # a run recorded before the environment's reset changed: the same seed now starts another
    # scene, so resuming would mix two versions of the environment in one table
    out = tmp_path / "out"
    assert main(["--out", str(out), "--episodes", "3", *SMALL]) == 0
    path = out / "episodes.jsonl"
    recs = _lines(out)
    path.write_text("".join(json.dumps(r) + "\n" for r in recs[:2]))  # as if interrupted
    assert main(["--out", str(out), "--episodes", "3", *SMALL]) == 0  # same env: resumes
    assert _lines(out)[:2] == recs[:2] and len(_lines(out)) == 3
    recs = _lines(out)[:2]
    recs[0]["scene"]["grasp_state"][0] += 0.01
    path.write_text("".join(json.dumps(r) + "\n" for r in recs))
    text = path.read_text()
    capsys.readouterr()
    cli_fails(main, ["--out", str(out), "--episodes", "3", *SMALL], str(path), "seed 0",
              "another scene", "new --out")
    assert path.read_text() == text  # nothing run, nothing changed
    # a complete run is only reported again (nothing would be mixed), with a warning
    recs = _lines(out)
    path.write_text(text + json.dumps({**recs[1], "trial": 2, "seed": 2}) + "\n")
    assert main(["--out", str(out), "--episodes", "3", *SMALL]) == 0
    assert "warning" in capsys.readouterr().err


def test_grid_planner_options_reach_the_planner_and_the_records(tmp_path, capsys):
    from experiments.grid import load_grid

    options = {"max_settle_steps": 100, "phase_budget": [50, 20, 12]}
    path = _grid_yaml(tmp_path, trackers=["oracle"], trials=1, oracle_row=False,
                      planner=options)
    task = load_grid(str(path)).tasks()[0]
    _, planner = make_env_and_policy(task)
    assert planner.max_settle_steps == 100
    assert planner.phase_budget == {"approach_far": 50, "approach": 20, "insert": 12}
    _, default = make_env_and_policy({k: v for k, v in task.items() if k != "planner"})
    assert default.max_settle_steps == 30 and default is not planner
    out = tmp_path / "out"
    assert main(["--grid", str(path), "--out", str(out), "--no-progress"]) == 0
    rec = _lines(out)[0]
    assert rec["planner"] == options and rec["success"]
    assert "max_settle_steps=100" in (out / "table.md").read_text()
    assert main(["--grid", str(path), "--out", str(out), "--no-progress"]) == 0  # reopens
    # a grid without options writes records without the field, as before
    out2 = tmp_path / "out2"
    assert main(["--grid", str(_grid_yaml(tmp_path, trackers=["oracle"], trials=1,
                                          oracle_row=False)), "--out", str(out2),
                 "--no-progress"]) == 0
    assert "planner" not in _lines(out2)[0]


@pytest.mark.parametrize("planner, words", [
    ({"max_settle": 60}, ["unknown scripted-planner option", "max_settle", "max_settle_steps"]),
    ({"max_attempts": 0}, ["max_attempts must be >= 1"]),
    ({"ee_noise": [0.001, 0.1]}, ["ee_noise", "come from the environment"]),
    ({"ee_filter": "kinematic"}, ["ee_filter", "come from the environment"]),
    ({"filter_fraction": -1}, ["filter_fraction must be > 0"]),
    # each reached the first episode before (a traceback there) or ran silently
    ({"clearance_gain": float("nan")}, ["clearance_gain must be finite"]),
    ({"phase_budget": [-1, -1, -1]}, ["phase_budget[0] must be >= 1"]),
    ({"verify_fraction": -1}, ["verify_fraction must be > 0"]),
    ({"max_settle_steps": -5}, ["max_settle_steps must be >= 0"]),
    ({"max_settle_steps": 1.5}, ["max_settle_steps must be an integer"]),
    ({"approach_jaw": -100}, ["approach_jaw must lie in [0, 1.39626]"]),
    ({"approach_jaw": float("inf")}, ["approach_jaw must be finite"]),
    ({"pos_tol": -1}, ["pos_tol must be > 0"]),
])
def test_bad_grid_planner_options_are_one_line_naming_them(tmp_path, cli_fails, planner, words):
    grid = _grid_yaml(tmp_path, planner=planner)
    cli_fails(main, ["--grid", str(grid), "--out", str(tmp_path / "o"), "--no-progress"],
              str(grid), *words)


def test_grid_planner_options_need_the_scripted_planner(tmp_path, cli_fails):
    grid = _grid_yaml(tmp_path, policy="learned", planner={"max_settle_steps": 60})
    cli_fails(main, ["--grid", str(grid), "--out", str(tmp_path / "o"), "--no-progress"],
              str(grid), "policy: scripted")


def test_a_jitter_grid_resumes(tmp_path, capsys):
    """The rig drawn anew at every reset (base_jitter) is part of the record, so a resumed run
    resets its episodes' environment as they ran (it was refused as 'another scene')."""
    grid = _grid_yaml(tmp_path, trackers=["oracle"], trials=2, max_steps=5, base_jitter=[5, 5],
                      oracle_row=False)
    out = tmp_path / "out"
    argv = ["--grid", str(grid), "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    assert all(r["base_jitter"] == [5.0, 5.0] for r in _lines(out))
    path = out / "episodes.jsonl"
    path.write_text(path.read_text().splitlines(keepends=True)[0])   # as if interrupted
    capsys.readouterr()
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "1 episodes done, 1 to run" in err and "another scene" not in err
    assert sorted(r["trial"] for r in _lines(out)) == [0, 1]


@pytest.mark.parametrize("key, value, words", [
    ("keypoint_noise_px", [5, 5], ["keypoint_noise_px", "lists 5.0 twice"]),
    ("ee_noise", [[1, 5], [2, 10], [1, 5]], ["ee_noise", "lists (1.0, 5.0) twice"]),
])
def test_a_noise_level_given_twice_is_refused(tmp_path, cli_fails, key, value, words):
    """A repeated level made two identical columns and a table that counted each pair twice
    (McNemar over 4 'paired' episodes of 2)."""
    grid = _grid_yaml(tmp_path, **{key: value})
    cli_fails(main, ["--grid", str(grid), "--out", str(tmp_path / "o"), "--no-progress"],
              str(grid), *words)


def test_a_tracker_config_keeps_its_own_particles(tmp_path):
    """The grid's n_particles is for trackers given by name: the README's ablation with a
    500-particle config ran 2000 particles in the row labelled with the config's name."""
    from experiments.grid import Grid

    cfg = yaml.safe_load((ROOT / "configs" / "trackers" / "cpfrp.yaml").read_text())
    cfg["n_particles"] = 50
    mine = tmp_path / "my_cpfrp_50.yaml"
    mine.write_text(yaml.safe_dump(cfg))
    grid = Grid.from_yaml(_grid_yaml(tmp_path, trackers=[str(mine), "pf"], n_particles=123,
                                     oracle_row=False))
    made = {}
    for task in grid.tasks()[::3]:                    # one per tracker (3 trials each)
        env, _ = make_env_and_policy(task)
        made[task["tracker"]] = (task["n_particles"], env.unwrapped.estimator.config.n_particles)
    assert made == {"my_cpfrp_50": (None, 50), "pf": (123, 123)}


@pytest.mark.parametrize("name, words", [
    ("oracle.yaml", ["oracle.yaml", "labelled 'oracle'", "rename the file"]),
    ("None.yaml", ["None.yaml", "labelled 'None'", "without a tracker"]),
    ("mine.toml", ["mine.toml", "not TOML"]),
])
def test_tracker_config_names_the_table_cannot_take(tmp_path, cli_fails, name, words):
    path = tmp_path / name
    path.write_text((ROOT / "configs" / "trackers" / "pf.yaml").read_text())
    cli_fails(main, ["--grid", "quick", "--tracker-config", str(path), "--out",
                     str(tmp_path / "o"), "--no-progress"], *words)


@pytest.mark.parametrize("flags, words", [
    (["--quick", "--grid", "paper"], ["--quick and --grid paper"]),
    (["--tracker", "pf", "--tracker-config", "configs/trackers/cpfrp.yaml"],
     ["--tracker and --tracker-config"]),
    (["--grid", "quick", "--json"], ["--json prints the result of one cell"]),
    (["--ray-address", "auto"], ["--ray-address auto needs --backend ray"]),
])
def test_flags_that_contradict_each_other_are_refused(tmp_path, cli_fails, flags, words):
    cli_fails(main, [*flags, "--out", str(tmp_path / "o"), "--no-progress"], *words)
    assert not (tmp_path / "o").exists()


def test_ctrl_c_while_setting_up_is_one_line(tmp_path, capsys, monkeypatch):
    import experiments.cli.evaluate as ev

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ev, "check_setup", interrupt)
    assert main(["--out", str(tmp_path / "o"), "--episodes", "2", *SMALL]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "interrupted before the first episode ran; rerun the same command"


def test_ctrl_c_while_writing_the_reports_keeps_the_episodes_and_no_half_report(
        tmp_path, capsys, monkeypatch):
    import experiments.cli.evaluate as ev

    out = tmp_path / "o"
    assert main(["--out", str(out), "--episodes", "2", *SMALL]) == 0
    assert (out / "table.md").exists()

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ev, "write_failures", interrupt)   # after table.md was rewritten
    capsys.readouterr()
    assert main(["--out", str(out), "--episodes", "2", *SMALL]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[1].startswith("interrupted while writing the reports: the 2 "
                                               "episodes are saved")
    assert len(_lines(out)) == 2
    assert not any((out / name).exists() for name in ("table.md", "results.csv", "success.png",
                                                      "failures.md"))
    monkeypatch.undo()
    assert main(["--out", str(out), "--episodes", "2", *SMALL]) == 0   # the rerun writes them
    assert (out / "table.md").exists() and (out / "failures.md").exists()
