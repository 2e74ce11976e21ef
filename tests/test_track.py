"""The tracking experiment (experiments.tracking, and its command line behind scripts/track.py)
end to end on a tiny run, its helpers, and bad input."""

import csv

import numpy as np
import pytest

from experiments.cli.track import main, parse_args
from experiments.metrics import DISPLAY_ERROR_KEYS
from experiments.tracking import (
    EE_LEVELS,
    KEYPOINT_LEVELS,
    TrackingConfig,
    reacquisition_steps,
    record_sequence,
    run_tracker,
    smooth_trajectory,
)
from regrasp_env import geometry as geo
from regrasp_env.camera import StereoCamera


def test_smooth_trajectory_is_bounded_and_smooth():
    traj = smooth_trajectory(np.random.default_rng(0), 200)
    np.testing.assert_allclose(traj[0], np.eye(4), atol=1e-12)
    pos = traj[:, :3, 3]
    assert np.abs(pos).max() <= 2 * 3e-3 + 1e-12
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert steps.max() < 1e-3  # within one action's translation


@pytest.mark.parametrize("radius_mm", [5.4, 7.0])
def test_recorded_sequence_follows_needle_truth(radius_mm):
    rec = record_sequence(3, 10, 0.0, 0.0, 0.0, needle_radius_mm=radius_mm)
    assert len(rec.frames) == len(rec.truth) == 11
    assert rec.needle_radius == pytest.approx(radius_mm * 1e-3)
    # with zero noise the keypoints are the exact projections of the true needle
    H = rec.truth[5][0]
    kp = geo.Needle(radius=radius_mm * 1e-3).keypoints(5) @ H[:3, :3].T + H[:3, 3]
    np.testing.assert_allclose(np.swapaxes(StereoCamera().project(kp), 0, 1),
                               rec.frames[5].keypoints, atol=1e-9)
    # the needle moved: the trajectory is not static
    assert np.linalg.norm(rec.truth[10][0][:3, 3] - rec.truth[0][0][:3, 3]) > 1e-4


def test_tracker_rows_carry_the_display_unit_errors():
    rec = record_sequence(1, 3, 1.0, 0.0, 0.0)
    rows = run_tracker("cpfrp", rec, 1, 100)
    assert len(rows) == 4
    assert list(rows[0]) == ["step", *DISPLAY_ERROR_KEYS, "feasible", "recovered", "ms"]
    # errors of a tracked needle are a fraction of its 5.4 mm radius in mm, and degrees
    assert all(0.0 <= r["rel_pos_mm"] < 20.0 and 0.0 <= r["rel_rot_deg"] <= 180.0 for r in rows)


def test_reacquisition_steps():
    rows = [{"rel_pos_mm": 0.5, "rel_rot_deg": 1.0}] * 10
    rows += [{"rel_pos_mm": 9.0, "rel_rot_deg": 40.0}] * 4
    rows += [{"rel_pos_mm": 0.5, "rel_rot_deg": 1.0}] * 10
    assert reacquisition_steps(rows, 10, 1.0, 5.0) == 4
    assert reacquisition_steps(rows[:14], 10, 1.0, 5.0) is None


def test_levels_are_the_papers():
    # the paper's Fig. 4 / Table I levels (Sec. III)
    assert KEYPOINT_LEVELS == (1.0, 2.0, 3.0, 4.0, 5.0)
    assert EE_LEVELS == ((0.0, 0.0), (1.0, 5.0), (2.0, 10.0))
    cfg = parse_args(["--ee-noise"]).config
    assert cfg.ee_noise == EE_LEVELS and cfg.keypoint_noise_px == KEYPOINT_LEVELS
    quick = parse_args(["--quick"]).config
    assert (quick.trials, quick.steps, quick.n_particles) == (2, 30, 500)
    assert quick.keypoint_noise_px == (1.0, 3.0, 5.0) and quick.ee_noise == ((0.0, 0.0),)
    assert parse_args(["--quick", "--n-particles", "7"]).config.n_particles == 7
    assert TrackingConfig().levels()[:2] == [(0.0, 0.0, 1.0), (0.0, 0.0, 2.0)]


def test_track_quick_end_to_end(tmp_path, capsys):
    out = tmp_path / "t"
    assert main(["--quick", "--trials", "1", "--steps", "8", "--trackers", "pf,cpfrp",
                 "--keypoint-noise-px", "2", "--out", str(out), "--no-progress",
                 "--slip", "4"]) == 0
    assert "cpfrp" in capsys.readouterr().out
    with open(out / "steps.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 9
    assert all(float(r[k]) >= 0 for r in rows for k in DISPLAY_ERROR_KEYS)
    assert (out / "errors.png").stat().st_size > 1000
    assert (out / "slip.md").exists() and (out / "summary.md").exists()


@pytest.mark.parametrize("argv, words", [
    (["--trackers", "kalman"], ["--trackers", "unknown tracker"]),
    (["--n-particles", "0"], ["--n-particles", ">= 1"]),
    (["--n-particles", "-5"], ["--n-particles", ">= 1"]),
    (["--quick", "--n-particles", "0"], ["--n-particles"]),
    (["--seed", "-1"], ["--seed", ">= 0"]),
    (["--trials", "0"], ["--trials"]),
    (["--steps", "1"], ["--steps"]),
    (["--slip", "100", "--steps", "50"], ["--slip"]),
    (["--keypoint-noise-px", "1,x"], ["--keypoint-noise-px"]),
    (["--keypoint-noise-px", "1,-2"], ["--keypoint-noise-px"]),
    (["--needle-radius", "0"], ["--needle-radius"]),
    (["--needle-radius", "0.5"], ["--needle-radius", "0.5 mm"]),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, cli_fails, argv, words):
    out = tmp_path / "t"
    cli_fails(main, [*argv, "--out", str(out), "--no-progress"], *words)
    assert not out.exists()


def test_unwritable_out(tmp_path, cli_fails):
    (tmp_path / "f").write_text("")
    cli_fails(main, ["--quick", "--out", str(tmp_path / "f" / "t"), "--no-progress"],
              "not a directory")
