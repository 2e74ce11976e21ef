"""``keypoints="detector"``: the sensor mode in the environment, its errors at construction, the
committed checkpoint (small, recorded, accurate enough) and its benchmark."""

import json
import pathlib
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import regrasp_env  # (registers NeedleRegrasp-v0)
from regrasp_env import detector as det
from regrasp_env.detector_training import DetectorTrainConfig
from regrasp_env.env import NeedleRegraspEnv

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_env_fails_at_construction_on_a_bad_checkpoint_or_without_torch(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        NeedleRegraspEnv(keypoints="detector", detector=tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="only with keypoints='detector'"):
        NeedleRegraspEnv(detector=tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="detector must be"):
        NeedleRegraspEnv(keypoints="detector", detector=3)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint\n" * 8)
    with pytest.raises(ValueError, match=r"corrupt\.pt: not a readable detector checkpoint") as e:
        gym.make("NeedleRegrasp-v0", keypoints="detector", detector=str(corrupt))
    assert "\n" not in str(e.value)
    with pytest.raises(FileNotFoundError, match=r"detector checkpoint not found: .*missing\.pt"):
        gym.make("NeedleRegrasp-v0", keypoints="detector", detector=str(tmp_path / "missing.pt"))
    monkeypatch.setitem(sys.modules, "torch", None)  # torch not installed
    monkeypatch.delitem(sys.modules, "regrasp_env.detector", raising=False)
    monkeypatch.delattr(regrasp_env, "detector", raising=False)
    with pytest.raises(ImportError, match="keypoints='detector' needs torch"):
        NeedleRegraspEnv(keypoints="detector")


# ------------------------------------------------------------------ the committed checkpoint
def test_committed_checkpoint_is_small_and_recorded():
    d = det.load_detector()
    assert det.DEFAULT_CHECKPOINT.stat().st_size < 5_000_000
    meta = json.loads((det.CHECKPOINT_DIR / "meta.json").read_text())
    assert meta["command"].startswith("python scripts/train_detector.py")
    assert {"torch", "numpy", "python"} <= set(meta["versions"])
    assert meta["threshold"] == d.threshold
    for name in ("config.yaml", "curve.png", "examples.png", "log.csv"):
        assert (det.CHECKPOINT_DIR / name).is_file(), name


def test_committed_checkpoint_meets_an_accuracy_floor():
    """A loose floor on a few held-out frames of the environment's look (the full figures are in
    docs/results/detector.md)."""
    from regrasp_env.detector_data import render_frames
    from regrasp_env.detector_eval import accuracy, detect_frames

    frames = render_frames(range(900_000, 900_012))
    m = accuracy(detect_frames(det.load_detector(), frames), frames)
    assert m["median_px"] < 1.2
    assert m["p95_px"] < 4.5
    assert m["frac_over_5px"] < 0.1
    assert m["miss_rate"] < 0.35
    assert m["swap_rate"] < 0.1
    # the arc fit moves only the body points, and brings them nearer the truth
    unchecked = accuracy(detect_frames(det.load_detector(max_along_std_px=None), frames), frames)
    raw = accuracy(detect_frames(det.load_detector(arc_fit=False), frames), frames)
    assert raw["detected"] == unchecked["detected"]
    assert raw["median_px_ends"] == unchecked["median_px_ends"] == m["median_px_ends"]
    assert unchecked["median_px_body"] < raw["median_px_body"]
    # withholding the body points the fit cannot place along the wire withholds only body
    # points, and the worst placed ones: the error's tail shrinks
    assert unchecked["detected"] > m["detected"]
    assert m["p95_px"] < unchecked["p95_px"]


def test_detector_mode_in_the_environment():
    env = NeedleRegraspEnv(keypoints="detector", render_mode="rgb_array", tracker="oracle")
    obs, _ = env.reset(seed=5)
    m = env.measurement
    assert env.keypoints_mode == "detector"
    # the arc fit knows this environment's needle and stereo baseline
    assert env.sensor.detector.config.arc_radius_over_baseline == pytest.approx(
        env.needle_radius / env.camera.baseline)
    assert m.keypoints.shape == (2, 5, 2) and m.visible.shape == (2, 5)
    assert np.isnan(m.keypoints[~m.visible]).all()
    uv, vis, conf = env.sensor.last_detection
    np.testing.assert_array_equal(vis, m.visible)
    assert np.all((conf >= 0) & (conf <= 1))
    assert env.observation_space.contains(obs)
    # the detections are near the analytic keypoints where they are found
    truth, _ = env.sensor.project(env.H_c_n)
    err = np.linalg.norm(m.keypoints - truth, axis=-1)[m.visible]
    assert m.visible.sum() >= 2 and np.median(err) < 3.0
    # render() shows the very images the detector saw (no second render)
    img = env.render()
    assert img.shape == (256, 512, 3)
    np.testing.assert_array_equal(img[:, :256], env.scene.images(env.H_c_n, env.sensor.frames)[0])
    obs, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert np.all(np.isfinite(obs["observation"]))
    env.close()


def test_benchmark_times_the_detector():
    from experiments.benchmark import bench_detector

    assert 0.0 < bench_detector(3) < 1000.0


def test_committed_checkpoint_config_is_its_training_config():
    cfg = DetectorTrainConfig.from_yaml(det.CHECKPOINT_DIR / "config.yaml")
    d = det.load_detector()
    assert d.config == cfg.net.replace(threshold=d.threshold)


def _run(*args):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT,
                          check=True, timeout=600)


@pytest.mark.slow
def test_eval_script_writes_the_report(tmp_path):
    out = _run("scripts/eval_detector.py", "--frames", "3", "--episodes", "1", "--every", "20",
               "--out", str(tmp_path), "--json")
    res = json.loads(out.stdout, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert {"tools in view", "reset frames", "scripted episodes",
            "tools out of view"} <= set(res["results"])
    assert res["timing"]["median_ms"] > 0
    text = (tmp_path / "detector.md").read_text()
    assert "| tools in view |" in text and "detector.png" in text
    assert (tmp_path / "detector.png").stat().st_size > 10_000


def test_keypoint_noise_adds_on_top_of_the_detections():
    env = NeedleRegraspEnv(keypoints="detector", keypoint_noise_px=2.0)
    env.reset(seed=5)
    m = env.measurement
    uv, vis, _ = env.sensor.last_detection
    np.testing.assert_array_equal(m.visible, vis)
    diff = np.linalg.norm(m.keypoints[vis] - uv[vis], axis=-1)
    assert vis.sum() >= 2 and 0.0 < np.median(diff) < 8.0
    env.close()
    env = NeedleRegraspEnv(keypoints="detector")  # default: no noise added in this mode
    env.reset(seed=5)
    uv, vis, _ = env.sensor.last_detection
    np.testing.assert_array_equal(env.measurement.keypoints[vis], uv[vis])
    env.close()


def test_middle_detector_grid_and_tracking_cli_take_detector_keypoints(tmp_path):
    from experiments.cli.track import main, parse_args
    from experiments.grid import load_grid
    from experiments.runner import env_kwargs

    grid = load_grid(str(ROOT / "configs" / "experiments" / "middle_detector.yaml"))
    assert grid.keypoints == "detector" and grid.ee_noise == ((1.0, 5.0),)
    assert {"pf", "cpfrp", "cpfrp_robust:untold"} == set(grid.trackers)
    assert env_kwargs(grid.tasks()[0])["keypoints"] == "detector"
    assert parse_args(["--keypoints", "detector"]).config.keypoint_noise_px == (0.0,)
    out = tmp_path / "track"
    assert main(["--keypoints", "detector", "--trackers", "cpfrp,cpfrp_robust", "--trials", "1",
                 "--steps", "4", "--n-particles", "200", "--out", str(out),
                 "--no-progress"]) == 0
    text = (out / "summary.md").read_text()
    assert "cpfrp_robust" in text
