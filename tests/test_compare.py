"""Paired comparison of two grid runs (experiments.compare, scripts/compare.py): counts and
McNemar's test worked out by hand on crafted runs, and the refusals."""

import json

import pytest

from experiments.cli.compare import main
from experiments.compare import CompareError, compare, load_run
from experiments.grid import Grid


def _scene(seed):
    return {"grasp_state": [0.1 * seed, 1e-7, 0.5, 0.5], "alpha_goal": 1.0 + seed}


def _run(tmp_path, name, success, planner=None, scene=_scene):
    """A run directory of a 2-tracker x 1 noise x 1 keypoint-noise grid, 4 trials, oracle row;
    ``success(task) -> bool``; failures are 'collision'."""
    grid = Grid(trackers=("pf", "cpfrp"), ee_noise=[[2, 10]], keypoint_noise_px=[3], trials=4,
                seed=10, name=name, policy="scripted", planner=planner or {})
    out = tmp_path / name
    out.mkdir()
    (out / "grid.json").write_text(json.dumps(grid.to_dict()), encoding="utf-8")
    with open(out / "episodes.jsonl", "w", encoding="utf-8") as f:
        for t in grid.tasks():
            ok = bool(success(t))
            f.write(json.dumps({**t, "success": ok, "failure_reason": None if ok else "collision",
                                "steps": 10, "ms_per_step": 1.0, "scene": scene(t["seed"])})
                    + "\n")
    return out


def test_counts_and_test_are_those_worked_out_by_hand(tmp_path, capsys):
    # cpfrp: A succeeds in trials 0-3, B in trial 0 only -> 4 vs 1, only A 3, p = 2 x 1/8
    # pf: A in trial 0, B in trials 0-1 -> only B 1, p = 1; oracle: both always
    a = _run(tmp_path, "a", lambda t: t["tracker"] != "pf" or t["trial"] == 0)
    b = _run(tmp_path, "b", lambda t: t["trial"] == 0 or (t["tracker"] == "pf" and t["trial"] == 1)
             or t["tracker"] == "oracle", planner={"max_settle_steps": 60})
    result = compare(load_run(a)[1], load_run(b)[1], ("on", "off"))
    assert result["cells"][("cpfrp", 2.0, 10.0, 3.0)] == (4, 1, 4)
    row = result["rows"][("cpfrp", 2.0, 10.0)]
    assert (row["only_first"], row["only_second"]) == (3, 0)
    assert row["p_value"] == pytest.approx(0.25)
    assert row["failures_b"] == {"collision": 3} and row["failures_a"] == {}
    pf = result["rows"][("pf", 2.0, 10.0)]
    assert (pf["a"], pf["b"], pf["only_first"], pf["only_second"]) == (1, 2, 0, 1)
    assert pf["p_value"] == 1.0
    assert sorted(result["scenes"]) == [10, 11, 12, 13]

    assert main([str(a), str(b), "--names", "on,off", "--out", str(tmp_path / "cmp")]) == 0
    md = (tmp_path / "cmp" / "compare.md").read_text()
    assert md == capsys.readouterr().out
    assert "| cpfrp | 1.00 / 0.25 | 4/4 | 1/4 | 3 | 0 | 0.25 |" in md
    assert "| oracle (any sigma_n) | 1.00 / 1.00 | 4/4 | 4/4 | 0 | 0 | 1 |" in md
    assert "- **off**: grid b, policy scripted, max_settle_steps=60" in md
    assert "Initial scenes (seeds 10..13, needle radius 5.4 mm)" in md
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 1000


def test_episodes_from_other_scenes_are_not_paired(tmp_path):
    a = _run(tmp_path, "a", lambda t: True)
    moved = _run(tmp_path, "b", lambda t: True,
                 scene=lambda s: {**_scene(s), "alpha_goal": _scene(s)["alpha_goal"] + 1e-3})
    with pytest.raises(CompareError, match="seed 10 started from different scenes"):
        compare(load_run(a)[1], load_run(moved)[1])


def test_refusals_are_one_line_and_write_nothing(tmp_path, capsys):
    a = _run(tmp_path, "a", lambda t: True)
    cases = [
        ([str(a), str(tmp_path)], "is not a run directory (no grid.json"),
        ([str(a), str(a), "--names", "x"], "--names must be two different"),
    ]
    empty = _run(tmp_path, "empty", lambda t: True)
    (empty / "episodes.jsonl").write_text("")
    cases.append(([str(a), str(empty)], "holds no finished episode"))
    other = tmp_path / "other"
    other.mkdir()
    g = Grid(trackers=("cpfrp",), ee_noise=[[0, 0]], keypoint_noise_px=[1], trials=1, seed=500,
             oracle_row=False, name="other")
    (other / "grid.json").write_text(json.dumps(g.to_dict()))
    t = g.tasks()[0]
    (other / "episodes.jsonl").write_text(json.dumps({**t, "success": True,
                                                      "failure_reason": None, "steps": 1,
                                                      "ms_per_step": 1.0}) + "\n")
    cases.append(([str(a), str(other)], "share no episode"))
    for argv, message in cases:
        assert main(argv + ["--out", str(tmp_path / "cmp")]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "cmp").exists()


def test_a_torn_last_line_is_skipped_with_a_warning_and_left_in_the_file(tmp_path, capsys):
    # a run interrupted mid-write: the comparison reads it, and changes nothing in it
    a = _run(tmp_path, "a", lambda t: True)
    b = _run(tmp_path, "b", lambda t: True)
    path = a / "episodes.jsonl"
    torn = path.read_bytes()[:-30]
    path.write_bytes(torn)
    before = sorted(p.name for p in a.iterdir())
    assert main([str(a), str(b), "--names", "x,y"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "left in the file as it is" in err[0], err
    assert path.read_bytes() == torn and sorted(p.name for p in a.iterdir()) == before
    assert len(load_run(a)[1]) == len(load_run(b)[1]) - 1


def test_a_run_of_a_users_tracker_is_read_without_its_module(tmp_path, monkeypatch):
    """The comparison reads finished results: the run's tracker module need not be importable
    where it is read (a relative .py path from another directory was refused)."""
    grid = Grid.recorded({"name": "mine", "policy": "scripted", "trackers": ["pf", "mine"],
                          "tracker_modules": ["my_tracker.py"], "ee_noise": [[0, 0]],
                          "keypoint_noise_px": [1], "trials": 2, "oracle_row": False})
    out = tmp_path / "run"
    out.mkdir()
    (out / "grid.json").write_text(json.dumps(grid.to_dict()), encoding="utf-8")
    with open(out / "episodes.jsonl", "w", encoding="utf-8") as f:
        for t in grid.tasks():
            f.write(json.dumps({**t, "success": True, "failure_reason": None, "steps": 10,
                                "ms_per_step": 1.0, "scene": _scene(t["seed"])}) + "\n")
    monkeypatch.chdir(tmp_path)          # no my_tracker.py here, and 'mine' is not registered
    with pytest.raises(ValueError, match="my_tracker.py"):
        Grid.from_dict(grid.to_dict())   # a grid to run needs its modules
    loaded, runs = load_run(out)
    assert loaded == grid and len(runs) == 4 and {k[0] for k in runs} == {"pf", "mine"}
