"""The tracking experiment (experiments.tracking, and its command line behind scripts/track.py)
end to end on a tiny run, its helpers, and bad input."""

import csv
import math

import numpy as np
import pytest

from experiments import tracking
from experiments.cli.track import main, parse_args
from experiments.metrics import DISPLAY_ERROR_KEYS
from experiments.tracking import (
    EE_LEVELS,
    KEYPOINT_LEVELS,
    MEAN_ERROR_KEYS,
    TrackingConfig,
    build_tracker,
    mean_pose,
    reacquisition_steps,
    record_sequence,
    run_experiment,
    run_reference,
    run_tracker,
    smooth_trajectory,
    summarize,
    tracker_spec,
)
from regrasp_env import geometry as geo
from regrasp_env.camera import StereoCamera
from regrasp_env.config import ConfigError
from trackers import load_config, make_tracker
from trackers.reference import reference_errors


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
    assert list(rows[0]) == ["step", *DISPLAY_ERROR_KEYS, *MEAN_ERROR_KEYS, "feasible",
                             "recovered", "ms"]
    # errors of a tracked needle are a fraction of its 5.4 mm radius in mm, and degrees
    assert all(0.0 <= r["rel_pos_mm"] < 20.0 and 0.0 <= r["rel_rot_deg"] <= 180.0 for r in rows)


def _pose(R, t):
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = R, t
    return H


def test_mean_pose_cancels_symmetric_errors_and_keeps_a_shared_offset():
    R = geo.exp_so3(np.array([0.3, -0.8, 0.5]))
    t = np.array([1e-3, -4e-3, 6e-3])
    # errors of opposite sign, in position and as rotations about one axis, cancel exactly:
    # the chordal mean of R Rot_y(+a) and R Rot_y(-a) is R (diag(cos a, 1, cos a) projects to I)
    d = np.array([2e-3, -1e-3, 0.5e-3])
    poses = [_pose(R @ geo.rot_y(a), t + s * d) for a, s in ((0.6, 1.0), (-0.6, -1.0))]
    np.testing.assert_allclose(mean_pose(poses), _pose(R, t), atol=1e-12)
    # an offset every estimate shares stays whole in the mean
    shared = [_pose(R @ geo.rot_y(0.2), t + d + s * np.array([0.0, 0.0, 1e-3]))
              for s in (1.0, -1.0, 0.5, -0.5)]
    H = mean_pose(shared)
    np.testing.assert_allclose(H[:3, 3], t + d, atol=1e-15)
    assert geo.rotation_angle(H[:3, :3], R) == pytest.approx(0.2, abs=1e-12)
    with pytest.raises(ValueError, match=r"\(n, 4, 4\)"):
        mean_pose(np.zeros((0, 4, 4)))
    # the running mean the rows use: reset, it forgets what it was given
    running = tracking.running_mean(10)
    running(_pose(R, t + 5 * d))
    running.reset()
    for H in poses:
        out = running(H)
    np.testing.assert_allclose(out, _pose(R, t), atol=1e-12)


def test_the_mean_estimate_is_no_farther_than_the_estimates_on_average():
    """The rows' error of the mean of the relative estimates (frames 1..k) against the rows'
    own per-frame errors: |mean of e_i| <= mean of |e_i| (the triangle inequality) for the
    position, and equality at frames 0 and 1 (the mean of one estimate; frame 0 is left out of
    the means from frame 1 on)."""
    rec = record_sequence(2, 30, 2.0, 2.0, 10.0)
    rows = run_tracker("cpfrp", rec, 2, 300)
    assert rows[0]["mean_rel_pos_mm"] == pytest.approx(rows[0]["rel_pos_mm"], rel=1e-9)
    assert rows[0]["mean_rel_rot_deg"] == pytest.approx(rows[0]["rel_rot_deg"], rel=1e-6)
    for k in range(1, len(rows)):
        per_frame = np.mean([r["rel_pos_mm"] for r in rows[1:k + 1]])
        assert rows[k]["mean_rel_pos_mm"] <= per_frame + 1e-9
    assert rows[1]["mean_rel_pos_mm"] == pytest.approx(rows[1]["rel_pos_mm"], rel=1e-9)


def test_summary_and_report_of_the_mean_estimate():
    """Per cell, mean and std over trials of the last frame's mean-estimate error; the
    reference row (poses not kept) has none; the tables are left out with a slip."""
    def rows(trial, last):
        return [{"tracker": "cpfrp", "trial": trial, "ee_pos_noise_mm": 0.0,
                 "ee_rot_noise_deg": 0.0, "keypoint_noise_px": 1.0, "step": k, "ms": 1.0,
                 "feasible": True, **dict.fromkeys(DISPLAY_ERROR_KEYS, 1.0),
                 "mean_rel_pos_mm": 9.0 if k < 2 else last, "mean_rel_rot_deg": 2 * last}
                for k in range(3)]
    ref = [{**r, "tracker": "reference"} for r in rows(0, 1.0)]
    for r in ref:
        del r["mean_rel_pos_mm"], r["mean_rel_rot_deg"]
    all_rows = rows(0, 1.0) + rows(1, 3.0) + ref
    summary = summarize(all_rows, ("cpfrp", "reference"), [(0.0, 0.0, 1.0)])
    assert summary[("cpfrp", 0.0, 0.0, 1.0)]["mean_rel_pos_mm"] == (2.0, 1.0)
    assert summary[("cpfrp", 0.0, 0.0, 1.0)]["mean_rel_rot_deg"] == (4.0, 2.0)
    assert "mean_rel_pos_mm" not in summary[("reference", 0.0, 0.0, 1.0)]
    cfg = TrackingConfig(trackers=("cpfrp",), trials=2, steps=2, keypoint_noise_px=(1.0,),
                         reference=True)
    text = tracking.markdown(summary, cfg)
    assert "relative to the EE of the trial's mean estimate (mm), frames 1-2 averaged" in text
    assert "| cpfrp | 2.00 +- 1.00 |" in text and "| reference | - |" in text
    slip = TrackingConfig(trackers=("cpfrp",), trials=2, steps=8, keypoint_noise_px=(1.0,),
                          slip_step=4)
    assert "mean estimate" not in tracking.markdown(summary, slip)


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
    (["--trackers", "cpfrp_tunned"], ["--trackers", "unknown tracker", "cpfrp_tuned"]),
    (["--trackers", "cpfrp_tuned:maybe"], ["--trackers", ":untold"]),
    (["--trackers", "cpfrp,reference"], ["--trackers", "--reference"]),
    (["--trackers", "cpfrp,CPFrp"], ["--trackers", "twice"]),
    (["--reference", "--ee-noise"], ["--reference", "--ee-noise", "EE noise"]),
    (["--reference", "--slip", "5"], ["--reference", "--slip", "static grasp"]),
    (["--reference", "--keypoint-noise-px", "0,1"], ["--reference", "--keypoint-noise-px"]),
    (["--camera-fov-deg", "0"], ["--camera-fov-deg", "between 0 and 180"]),
    (["--camera-fov-deg", "180"], ["--camera-fov-deg", "between 0 and 180"]),
    (["--camera-fov-deg", "wide"], ["--camera-fov-deg"]),
    (["--camera-fov-deg", "3"], ["--camera-fov-deg", "in view"]),
    # a level twice would write its rows twice (a short run if it were accepted)
    (["--quick", "--trials", "1", "--steps", "2", "--trackers", "pf", "--keypoint-noise-px",
      "1,1"], ["--keypoint-noise-px", "twice", "'1,1'"]),
    (["--quick", "--trials", "1", "--steps", "2", "--trackers", "pf", "--keypoint-noise-px",
      "2,1,2.0"], ["--keypoint-noise-px", "twice"]),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, cli_fails, argv, words):
    out = tmp_path / "t"
    cli_fails(main, [*argv, "--out", str(out), "--no-progress"], *words)
    assert not out.exists()


def test_unwritable_out(tmp_path, cli_fails):
    (tmp_path / "f").write_text("")
    cli_fails(main, ["--quick", "--out", str(tmp_path / "f" / "t"), "--no-progress"],
              "not a directory")


# --------------------------------------------------- named configurations, reference, camera
def test_row_labels_say_what_is_told():
    assert tracker_spec("cpfrp") == ("cpfrp", False)
    assert tracker_spec("cpfrp_tuned") == ("cpfrp_tuned", True)
    assert tracker_spec("cpfrp_tuned:untold") == ("cpfrp_tuned", False)
    assert tracker_spec("chfrp:told") == ("chfrp", True)
    for bad in ("kalman", "cpfrp_tuned:", "cpfrp:maybe", "reference"):
        with pytest.raises(ConfigError, match="unknown tracker"):
            tracker_spec(bad)


def test_tuned_row_is_built_with_the_recordings_noise():
    rec = record_sequence(1, 3, 2.0, 1.0, 5.0)
    assert rec.level == (1.0, 5.0, 2.0)
    tuned = load_config("cpfrp_tuned")
    told = build_tracker("cpfrp_tuned", rec, 100).config
    assert told == tuned.replace(n_particles=100, keypoint_noise_px=2.0, ee_pos_noise_m=1e-3,
                                 ee_rot_noise_rad=math.radians(5.0))
    untold = build_tracker("cpfrp_tuned:untold", rec, None).config
    assert untold == tuned and untold.keypoint_noise_px is None and untold.ee_pos_noise_m == 0
    # the paper's methods are not told unless asked
    assert build_tracker("cpfrp", rec, None).config == load_config("cpfrp")
    assert build_tracker("chfrp:told", rec, None).config.ee_rot_noise_rad == math.radians(5.0)
    # at 0 px the told noise is the config's floor (what a told sigma_o is clipped to anyway)
    rec0 = record_sequence(1, 2, 0.0, 0.0, 0.0)
    assert build_tracker("cpfrp_tuned", rec0, None).config.keypoint_noise_px == tuned.sigma_o_min


def test_tuned_rows_replay_the_told_tracker():
    rec = record_sequence(4, 5, 2.0, 1.0, 5.0)
    rows = run_tracker("cpfrp_tuned", rec, 4, 200)
    t = make_tracker("cpfrp_tuned", camera=rec.camera, radius=rec.needle_radius, box=rec.box,
                     n_particles=200, keypoint_noise_px=2.0, ee_pos_noise_m=1e-3,
                     ee_rot_noise_rad=math.radians(5.0))
    rng = np.random.default_rng([4, 11])
    ests = [t.reset(f, rng) if k == 0 else t.update(f) for k, f in enumerate(rec.frames)]
    np.testing.assert_allclose([r["rel_rot_deg"] for r in rows],
                               [np.degrees(geo.rotation_angle(e.H_e_n[:3, :3], te[:3, :3]))
                                for e, (_, te) in zip(ests, rec.truth, strict=True)], atol=1e-9)
    untold = run_tracker("cpfrp_tuned:untold", rec, 4, 200)
    assert [r["rel_rot_deg"] for r in untold] != [r["rel_rot_deg"] for r in rows]


def test_reference_row_is_the_batch_posterior_summarised_like_the_trackers():
    cfg = TrackingConfig(trackers=("cpfrp",), trials=2, steps=4, keypoint_noise_px=(2.0,),
                         n_particles=50, seed=5, reference=True)
    assert cfg.rows() == ("cpfrp", "reference")
    result = run_experiment(cfg)
    ref = [r for r in result.rows if r["tracker"] == "reference"]
    assert len(ref) == 2 * 5 and all(r["feasible"] and not r["recovered"] for r in ref)
    summary = summarize(result.rows, cfg.rows(), cfg.levels())[("reference", 0.0, 0.0, 2.0)]
    direct = []
    for trial in range(2):
        rec = record_sequence(5 + trial, 4, 2.0, 0.0, 0.0)
        direct.append(reference_errors(rec.frames, rec.truth, sigma_o=2.0, camera=rec.camera))
    for key, si, scale in (("pos_mm", "pos_m", 1e3), ("rot_deg", "rot_rad", 180 / np.pi),
                           ("rel_pos_mm", "rel_pos_m", 1e3),
                           ("rel_rot_deg", "rel_rot_rad", 180 / np.pi)):
        per_trial = [scale * np.mean(d[si][1:]) for d in direct]  # frames 1 onwards
        assert summary[key][0] == pytest.approx(np.mean(per_trial), rel=1e-9)
        assert summary[key][1] == pytest.approx(np.std(per_trial), rel=1e-9, abs=1e-12)
    rows = run_reference(rec)
    assert [r["rot_deg"] for r in rows] == pytest.approx(np.degrees(direct[1]["rot_rad"]))


def test_reference_is_refused_where_it_is_no_limit():
    with pytest.raises(ConfigError, match="reference.*EE noise"):
        TrackingConfig(reference=True, ee_noise=EE_LEVELS)
    with pytest.raises(ConfigError, match="reference.*static grasp"):
        TrackingConfig(reference=True, slip_step=10)
    with pytest.raises(ConfigError, match="camera_fov_deg"):
        TrackingConfig(camera_fov_deg=180)
    with pytest.raises(ConfigError, match="trackers.*unknown tracker"):
        TrackingConfig(trackers=("cpfrp", "kalman"))


def test_camera_fov_reaches_the_recording_every_tracker_and_the_reference(monkeypatch):
    wide = StereoCamera.from_fov(65.0)
    rec = record_sequence(2, 3, 0.0, 0.0, 0.0, camera=wide)
    assert rec.camera.focal_px == pytest.approx(wide.focal_px) and wide.focal_px < 250
    # the environment projected the needle with the wide camera
    H = rec.truth[2][0]
    kp = geo.Needle().keypoints(5) @ H[:3, :3].T + H[:3, 3]
    np.testing.assert_allclose(np.swapaxes(wide.project(kp), 0, 1), rec.frames[2].keypoints,
                               atol=1e-9)
    seen = []
    real_build, real_reference = tracking.build_tracker, reference_errors

    def spy_build(label, recording, n_particles):
        tracker = real_build(label, recording, n_particles)
        seen.append((label, tracker.camera.focal_px))
        return tracker

    def spy_reference(*args, **kwargs):
        seen.append(("reference", kwargs["camera"].focal_px))
        return real_reference(*args, **kwargs)

    monkeypatch.setattr(tracking, "build_tracker", spy_build)
    monkeypatch.setattr("trackers.reference.reference_errors", spy_reference)
    cfg = TrackingConfig(trackers=("pf", "cpfrp_tuned"), trials=1, steps=2, n_particles=30,
                         keypoint_noise_px=(1.0,), reference=True, camera_fov_deg=65.0)
    run_experiment(cfg)
    assert [name for name, _ in seen] == ["pf", "cpfrp_tuned", "reference"]
    assert [f for _, f in seen] == pytest.approx([wide.focal_px] * 3)


def test_track_with_the_new_rows_end_to_end(tmp_path, capsys):
    out = tmp_path / "t"
    assert main(["--quick", "--trials", "1", "--steps", "4", "--keypoint-noise-px", "2",
                 "--trackers", "cpfrp_tuned,cpfrp_tuned:untold,pf", "--reference",
                 "--camera-fov-deg", "65", "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    text = (out / "summary.md").read_text()
    assert "camera field of view 65 deg (f = 201 px)" in text
    # stamped with the scenes of its seeds and its camera (tests/test_results_current.py)
    assert text.rstrip().splitlines()[-1].startswith(
        "Initial scenes (seeds 0..0, needle radius 5.4 mm, camera field of view 65 deg): "
        "fingerprint `")
    assert "told the recording's noise" in text.lower()
    told_line = next(line for line in text.splitlines() if line.startswith("Told"))
    assert "): cpfrp_tuned." in told_line and "Not told the noise: cpfrp_tuned:untold, pf" in \
        told_line
    assert all(f"| {r} |" in text for r in ("cpfrp_tuned", "cpfrp_tuned:untold", "pf",
                                            "reference"))
    with open(out / "steps.csv") as fh:
        trackers = [r["tracker"] for r in csv.DictReader(fh)]
    assert trackers.count("reference") == trackers.count("cpfrp_tuned:untold") == 5


# ------------------------------------------- slips, particles, help, Ctrl-C while writing
def test_a_slip_too_late_to_be_reacquired_is_refused(capsys):
    # re-acquisition is REACQUIRED_STEPS steps within tolerance, the slip's step the first
    n = tracking.REACQUIRED_STEPS
    ok = [{"rel_pos_mm": 0.1, "rel_rot_deg": 0.1}]
    steps = tracking.min_steps_for_slip(27)
    assert steps == 27 + n - 1 == 31
    assert reacquisition_steps(ok * (steps + 1), 27, 1.0, 5.0) == 0   # frames 0..steps
    assert reacquisition_steps(ok * steps, 27, 1.0, 5.0) is None
    for argv, cap in ((["--steps", "30", "--slip", "27"], ""),
                      (["--quick", "--slip", "27"], "--quick runs at most 30")):
        with pytest.raises(SystemExit) as exc:
            parse_args(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1, err
        assert all(w in err[0] for w in ("--slip", "--steps >= 31", "got --steps 30", cap)), err
    assert parse_args(["--steps", "31", "--slip", "27"]).config.slip_step == 27
    with pytest.raises(ConfigError, match="slip_step.*steps >= 31"):
        TrackingConfig(steps=30, slip_step=27)


def test_duplicate_levels_are_refused_by_the_config():
    with pytest.raises(ConfigError, match="keypoint_noise_px.*twice"):
        TrackingConfig(keypoint_noise_px=(1.0, 1.0))
    with pytest.raises(ConfigError, match="ee_noise.*twice"):
        TrackingConfig(ee_noise=((1.0, 5.0), (1, 5)))


SMALL_TRACKER = """
from dataclasses import dataclass

from trackers.config import CPFrpConfig
from trackers.constrained import CPFrp
from trackers.registry import register_tracker


@dataclass(frozen=True, kw_only=True)
class Small300Config(CPFrpConfig):
    method: str = "track_small300"
    n_particles: int = 300


@register_tracker
class Small300(CPFrp):
    name = "track_small300"
    config_class = Small300Config
"""


def test_the_summary_names_the_particles_each_tracker_ran_with(tmp_path):
    path = tmp_path / "small300.py"
    path.write_text(SMALL_TRACKER)
    cfg = TrackingConfig(trackers=("cpfrp", "track_small300"), tracker_modules=(str(path),),
                         trials=1, steps=2)
    assert tracking.particles(cfg) == {"cpfrp": 2000, "track_small300": 300}
    assert [make_tracker(t).n_particles for t in cfg.trackers] == [2000, 300]
    title = tracking.markdown({}, cfg).splitlines()[0]
    assert "particles: cpfrp 2000 / track_small300 300" in title and "2000 particles" not in title
    one = tracking.markdown({}, cfg.replace(trackers=("track_small300",))).splitlines()[0]
    assert "300 particles" in one
    told = tracking.markdown({}, cfg.replace(n_particles=50)).splitlines()[0]
    assert "50 particles" in told


def test_help_gives_the_quick_runs_default_out(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "default runs/track; with --quick runs/track_quick" in text


TINY = ["--quick", "--trials", "1", "--steps", "2", "--trackers", "pf", "--keypoint-noise-px",
        "1", "--no-progress"]


@pytest.mark.parametrize("real_sigint", [False, True], ids=["interrupt", "sigint"])
def test_ctrl_c_while_writing_the_reports_leaves_none_of_them(tmp_path, capsys, monkeypatch,
                                                              real_sigint):
    import os
    import signal

    out = tmp_path / "t"
    assert main([*TINY, "--out", str(out)]) == 0
    capsys.readouterr()
    earlier = {p.name: p.read_bytes() for p in out.iterdir()}

    def plot(path, *args):   # steps.csv and summary.md are written by then
        path.write_bytes(b"half")
        if real_sigint:
            os.kill(os.getpid(), signal.SIGINT)
        raise KeyboardInterrupt

    monkeypatch.setattr(tracking, "plot", plot)
    for where in (out, tmp_path / "new"):
        try:
            code = main([*TINY, "--seed", "3", "--out", str(where)])
        except KeyboardInterrupt:
            pytest.fail("Ctrl-C left the command line as a KeyboardInterrupt (a traceback)")
        err = capsys.readouterr().err
        assert code == 130 and err.strip() == "interrupted: nothing written", err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == earlier
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t"]


def test_a_rerun_without_a_slip_leaves_no_slip_report_of_before(tmp_path, capsys):
    out = tmp_path / "t"
    base = ["--quick", "--trials", "1", "--steps", "12", "--trackers", "pf",
            "--keypoint-noise-px", "1", "--no-progress", "--out", str(out)]
    assert main([*base, "--slip", "6"]) == 0 and (out / "slip.md").exists()
    assert main(base) == 0
    assert not (out / "slip.md").exists()          # it was the earlier run's
    assert {p.name for p in out.iterdir()} == {"steps.csv", "summary.md", "errors.png"}
