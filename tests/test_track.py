"""scripts/track.py: the tracking experiment end to end on a tiny run, and its helpers."""

import csv
import pathlib
import subprocess
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
import track  # noqa: E402


def test_smooth_trajectory_is_bounded_and_smooth():
    traj = track.smooth_trajectory(np.random.default_rng(0), 200)
    np.testing.assert_allclose(traj[0], np.eye(4), atol=1e-12)
    pos = traj[:, :3, 3]
    assert np.abs(pos).max() <= 2 * 3e-3 + 1e-12
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert steps.max() < 1e-3  # within one action's translation


def test_recorded_sequence_follows_needle_truth():
    frames, truth = track.record_sequence(3, 10, 0.0, 0.0, 0.0)
    assert len(frames) == len(truth) == 11
    # with zero noise the keypoints are the exact projections of the true needle
    from regrasp_env import geometry as geo
    from regrasp_env.camera import StereoCamera

    cam = StereoCamera()
    H = truth[5][0]
    kp = geo.Needle().keypoints(5) @ H[:3, :3].T + H[:3, 3]
    np.testing.assert_allclose(np.swapaxes(cam.project(kp), 0, 1), frames[5].keypoints,
                               atol=1e-9)
    # the needle moved: the trajectory is not static
    assert np.linalg.norm(truth[10][0][:3, 3] - truth[0][0][:3, 3]) > 1e-4


def test_reacquisition_steps():
    rows = [{"rel_pos_err_mm": 0.5, "rel_rot_err_deg": 1.0}] * 10
    rows += [{"rel_pos_err_mm": 9.0, "rel_rot_err_deg": 40.0}] * 4
    rows += [{"rel_pos_err_mm": 0.5, "rel_rot_err_deg": 1.0}] * 10
    assert track.reacquisition_steps(rows, 10, 1.0, 5.0) == 4
    assert track.reacquisition_steps(rows[:14], 10, 1.0, 5.0) is None


def test_track_quick_end_to_end(tmp_path):
    out = tmp_path / "t"
    res = subprocess.run([sys.executable, "scripts/track.py", "--quick", "--trials", "1",
                          "--steps", "8", "--trackers", "pf,cpfrp", "--keypoint-noise-px", "2",
                          "--out", str(out), "--no-progress", "--slip", "4"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300, check=True)
    assert "cpfrp" in res.stdout
    with open(out / "steps.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 9
    assert all(float(r["pos_err_mm"]) >= 0 for r in rows)
    assert (out / "errors.png").stat().st_size > 1000
    assert (out / "slip.md").exists() and (out / "summary.md").exists()


def test_bad_arguments_fail_clearly():
    res = subprocess.run([sys.executable, "scripts/track.py", "--trackers", "kalman"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode != 0 and "unknown tracker" in res.stderr
