"""scripts/evaluate.py grid mode: pairing, resumption after a kill, corrupt lines, grid changes,
config validation, parallel and Ray backends."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
import evaluate as ev  # noqa: E402

SMALL = ["--tracker", "oracle", "--policy", "scripted", "--keypoint-noise-px", "1",
         "--ee-pos-noise-mm", "0", "--no-progress"]


def _run(*args, check=True, timeout=300):
    return subprocess.run([sys.executable, "scripts/evaluate.py", *args], capture_output=True,
                          text=True, cwd=ROOT, check=check, timeout=timeout)


def _lines(out):
    return [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]


def _grid_yaml(tmp_path, **kw):
    import yaml

    data = {"name": "t", "policy": "scripted", "trackers": ["oracle", "none"],
            "ee_noise": [[0, 0]], "keypoint_noise_px": [1], "trials": 3, "seed": 5,
            "n_particles": None, "max_steps": 150}
    data.update(kw)
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_trials_are_paired_across_trackers(tmp_path):
    grid = _grid_yaml(tmp_path)
    out = tmp_path / "out"
    _run("--grid", str(grid), "--out", str(out), "--no-progress")
    recs = _lines(out)
    assert len(recs) == 6
    by = {(r["tracker"], r["trial"]): r for r in recs}
    for trial in range(3):
        a, b = by[("oracle", trial)], by[("none", trial)]
        assert a["seed"] == b["seed"] == 5 + trial
        assert a["scene"] == b["scene"]  # the same initial scene
    assert by[("oracle", 0)]["scene"] != by[("oracle", 1)]["scene"]
    table = (out / "table.md").read_text()
    assert "McNemar" in table and "oracle" in table
    assert (out / "success.png").stat().st_size > 1000
    assert (out / "results.csv").read_text().count("\n") == 3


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
    res = _run("--out", str(out), "--episodes", "25", *SMALL)
    recs = _lines(out)
    keys = [(r["tracker"], r["trial"]) for r in recs]
    assert len(keys) == 25 and len(set(keys)) == 25
    assert sorted(r["trial"] for r in recs) == list(range(25))
    assert "McNemar" not in res.stdout  # a single tracker: no paired test


def test_truncated_last_line_is_reported_and_rerun(tmp_path):
    out = tmp_path / "out"
    _run("--out", str(out), "--episodes", "3", *SMALL)
    path = out / "episodes.jsonl"
    text = path.read_text()
    last = text.splitlines()[-1]
    path.write_text(text[: len(text) - len(last) // 2 - 1])  # cut the last line mid-record
    res = _run("--out", str(out), "--episodes", "3", *SMALL)
    assert "incomplete or corrupt" in res.stderr
    assert (out / "episodes.jsonl.corrupt").exists()
    recs = _lines(out)
    assert sorted(r["trial"] for r in recs) == [0, 1, 2]


def test_corrupt_middle_line_is_refused(tmp_path):
    out = tmp_path / "out"
    _run("--out", str(out), "--episodes", "3", *SMALL)
    path = out / "episodes.jsonl"
    lines = path.read_text().splitlines()
    lines[1] = lines[1][:20]
    path.write_text("\n".join(lines) + "\n")
    res = _run("--out", str(out), "--episodes", "3", *SMALL, check=False)
    assert res.returncode != 0 and "line 2" in res.stderr


def test_grid_change_is_refused(tmp_path):
    out = tmp_path / "out"
    _run("--out", str(out), "--episodes", "2", *SMALL)
    res = _run("--out", str(out), "--episodes", "3", *SMALL, check=False)
    assert res.returncode != 0
    assert "another grid" in res.stderr and "trials" in res.stderr
    assert len(_lines(out)) == 2  # nothing lost


def test_grid_config_validation(tmp_path):
    with pytest.raises(ValueError, match="unknown key"):
        ev.Grid.from_mapping({"trackers": ["pf"], "particles": 3})
    with pytest.raises(ValueError, match="trials"):
        ev.Grid.from_mapping({"trials": 0})
    with pytest.raises(ValueError, match="keypoint_noise_px"):
        ev.Grid.from_mapping({"keypoint_noise_px": [-1]})
    bad = _grid_yaml(tmp_path, colour="red")
    res = _run("--grid", str(bad), "--out", str(tmp_path / "o"), check=False)
    assert res.returncode != 0 and "colour" in res.stderr
    res = _run("--grid", "no_such_grid", "--out", str(tmp_path / "o2"), check=False)
    assert res.returncode != 0 and "not found" in res.stderr


def test_builtin_grids_load():
    paper = ev.load_grid("paper")
    assert len(paper.tasks()) == 2 * 3 * 5 * 30
    assert paper.n_particles == 2000 and paper.trackers == ("pf", "cpfrp")
    quick = ev.load_grid("quick")
    assert len(quick.tasks()) < 50


def test_mcnemar_exact_known_value():
    # 6 discordant pairs all one way: p = 2 * 0.5**6
    a = [True] * 6 + [False] * 4
    b = [False] * 6 + [False] * 4
    r = ev.mcnemar_exact(a, b)
    assert r["only_first"] == 6 and r["only_second"] == 0
    assert r["p_value"] == pytest.approx(2 * 0.5**6)
    assert ev.mcnemar_exact(a, a)["p_value"] == 1.0


def test_parallel_and_ray_match_serial(tmp_path):
    pytest.importorskip("ray")
    grid = _grid_yaml(tmp_path, trials=2)
    outs = {}
    for name, extra in (("serial", []), ("jobs", ["--jobs", "2"]),
                        ("ray", ["--backend", "ray", "--jobs", "1"])):
        out = tmp_path / name
        _run("--grid", str(grid), "--out", str(out), "--no-progress", *extra)
        outs[name] = sorted((r["tracker"], r["trial"], r["success"], r["steps"],
                             r["scene"]["alpha_goal"]) for r in _lines(out))
    assert outs["serial"] == outs["jobs"] == outs["ray"]


def test_every_experiment_config_loads():
    for path in sorted((ROOT / "configs" / "experiments").glob("*.yaml")):
        grid = ev.load_grid(str(path))
        assert grid.tasks(), path
