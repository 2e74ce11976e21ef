"""The command-line scripts run end to end on small inputs."""

import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _run(*args, check=True):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT,
                          check=check, timeout=300)


def test_evaluate_json_single_cell():
    out = _run("scripts/evaluate.py", "--policy", "scripted", "--tracker", "oracle",
               "--episodes", "5", "--seed", "0", "--json", "--no-progress")
    res = json.loads(out.stdout)
    assert res["episodes"] == 5
    assert 0.0 <= res["success_rate"] <= 1.0
    assert set(res["failure_reasons"]) == {"missed", "collision", "dropped", "timeout",
                                           "unreachable"}
    assert res["successes"] + sum(res["failure_reasons"].values()) == 5
    lo, hi = res["wilson95"]
    assert lo <= res["success_rate"] <= hi


def test_evaluate_readable_and_noise_flags():
    out = _run("scripts/evaluate.py", "--episodes", "2", "--keypoint-noise-px", "2",
               "--ee-pos-noise-mm", "1", "--ee-rot-noise-deg", "5", "--no-progress")
    assert "success rate" in out.stdout


@pytest.mark.parametrize("flag", [["--episodes", "0"], ["--ee-pos-noise-mm", "-1"],
                                  ["--tracker", "nonsense"], ["--policy", "nonsense"]])
def test_evaluate_bad_input_is_a_clear_error(flag):
    out = _run("scripts/evaluate.py", *flag, "--no-progress", check=False)
    assert out.returncode != 0
    assert "error" in out.stderr.lower()


def test_bench_json():
    out = _run("scripts/bench.py", "--json", "--steps", "50", "--resets", "5",
               "--tracker-frames", "2")
    res = json.loads(out.stdout)
    for key in ("env_reset_ms", "env_steps_per_s", "env_steps_per_s_oracle"):
        assert res[key] > 0
