"""Each option beyond the paper does what it says (and the faithful defaults do what they did)."""

import math

import numpy as np
import pytest
from scipy import stats

from regrasp_env import geometry as G
from regrasp_env.camera import StereoCamera
from regrasp_env.noise import NoiseModel
from regrasp_env.perception import Measurement
from trackers import make_tracker
from trackers.config import CPFrpConfig
from trackers.constrained import duplicates, keep_in_box
from trackers.filtering import _RunningMedian
from trackers.registry import load_config
from trackers.synthetic import make_sequence, run_tracker, tracking_errors

BOX = G.DEFAULT_BOX
CAM = StereoCamera()


def _seq(seed, n_steps=30, px=1.0, **kw):
    return make_sequence(np.random.default_rng(seed), n_steps=n_steps, noise=NoiseModel(px), **kw)


def _blind(m: Measurement) -> Measurement:
    """The same frame with every keypoint missing (the filter only predicts)."""
    return Measurement(m.ee_poses, m.keypoints, np.zeros_like(m.visible), m.holder)


# ------------------------------------------------------------------------------ boundary
def test_reflection_keeps_a_uniform_density_uniform_and_clipping_piles_it_on_the_faces():
    rng = np.random.default_rng(0)
    lo, hi = BOX.s_min, BOX.s_max
    X = BOX.sample(rng, 20000)
    step = rng.normal(size=X.shape) * 0.2 * (hi - lo)
    clipped = keep_in_box(X + step, lo, hi, "clip")
    reflected = keep_in_box(X + step, lo, hi, "reflect")
    on_faces = lambda Y: np.mean((Y == lo) | (Y == hi))  # noqa: E731
    assert on_faces(clipped) > 0.05          # a few percent of the mass sits on the faces
    assert on_faces(reflected) == 0.0
    assert np.all((reflected >= lo) & (reflected <= hi))
    # the uniform density is invariant under a reflected symmetric random walk
    for d in range(4):
        u = (reflected[:, d] - lo[d]) / (hi[d] - lo[d])
        assert stats.kstest(u, "uniform").pvalue > 1e-3
    # overshoots of several box widths fold back inside, and inside points are untouched
    far = keep_in_box(lo + np.array([[3.7, -2.2, 5.5, -0.4]]) * (hi - lo), lo, hi, "reflect")
    np.testing.assert_allclose((far - lo) / (hi - lo), [[0.3, 0.2, 0.5, 0.4]], atol=1e-9)
    inside = BOX.sample(rng, 10)
    np.testing.assert_array_equal(keep_in_box(inside, lo, hi, "reflect"), inside)


def test_cpfrp_with_reflection_keeps_particles_off_the_faces():
    seq = _seq(1, n_steps=15)
    big = (0.3, 1e-7, 0.05, 0.03)  # large steps, so many would leave G
    for boundary, expect_faces in (("clip", True), ("reflect", False)):
        t = make_tracker("cpfrp", n_particles=1000, motion_std=big, boundary=boundary)
        t.reset(seq.measurements[0], np.random.default_rng(2))
        for m in seq.measurements[1:]:
            t.update(_blind(m))
        S = t.states
        assert np.all(BOX.contains(S))
        faces = np.mean((S == BOX.s_min) | (S == BOX.s_max))
        assert (faces > 0.01) == expect_faces, (boundary, faces)


# --------------------------------------------------------------------------- noise space
def test_physical_noise_moves_d_and_phi_evenly_across_G():
    std = np.array([0.0, 2e-4, 0.0, 0.01])  # 0.2 mm in d, 0.01 rad in phi
    steps = {}
    for space in ("state", "physical"):
        t = make_tracker("cpfrp", n_particles=10, noise_space=space, move="gaussian",
                         motion_std_params=tuple(std),
                         motion_std=(0.0, 1e-9, 0.0, 0.003))
        t._rng = np.random.default_rng(3)
        out = []
        for d, phi in ((2.5e-3, math.radians(20)), (8.5e-3, math.radians(55))):
            S = np.tile(G.params_to_state([[math.pi, d, math.pi, phi]]), (4000, 1))
            P = G.state_to_params(t._perturb(S, t._std if space == "state" else t._std_params))
            out.append((np.std(P[:, 1] - d), np.std(P[:, 3] - phi)))
        steps[space] = out
    (dd_small, dphi_small), (dd_large, dphi_large) = steps["physical"]
    assert dd_small == pytest.approx(2e-4, rel=0.05) and dd_large == pytest.approx(2e-4, rel=0.05)
    assert dphi_small == pytest.approx(0.01, rel=0.05) and dphi_large == pytest.approx(0.01,
                                                                                       rel=0.05)
    # the paper's state noise: a step in w = d^3 is ~(8.5 / 2.5)^2 = 11.6x larger in d at 2.5 mm
    (ds_small, ps_small), (ds_large, ps_large) = steps["state"]
    assert 8.0 < ds_small / ds_large < 15.0
    # ... and a step in v = (cos phi + 1) / 2 larger in phi at 20 deg than at 55 deg
    assert ps_small / ps_large == pytest.approx(math.sin(math.radians(55))
                                                / math.sin(math.radians(20)), rel=0.1)


# ------------------------------------------------------------------------- resample-move
def test_duplicates_marks_every_copy_after_the_first():
    idx = np.array([0, 0, 3, 3, 3, 7, 9, 9])
    np.testing.assert_array_equal(duplicates(idx), [0, 1, 0, 1, 1, 0, 0, 1])
    np.testing.assert_array_equal(duplicates(np.array([5, 2, 5, 2])), [0, 0, 1, 1])


def test_a_static_grasp_is_not_forgotten_with_resample_move():
    seq = _seq(4, n_steps=25)
    sets = {}
    for move in ("gaussian", "resample_move"):
        t = make_tracker("cpfrp", n_particles=500, move=move)
        t.reset(seq.measurements[0], np.random.default_rng(5))
        before = t.states
        for m in seq.measurements[1:]:
            t.update(_blind(m))  # no information: a static grasp must stay as it was
        sets[move] = (before, t.states)
    before, after = sets["resample_move"]
    np.testing.assert_array_equal(before, after)
    before, after = sets["gaussian"]  # the paper's model diffuses the set every frame
    assert np.abs(after - before).max(axis=0)[0] > 0.05


def test_resample_move_keeps_the_spread_of_a_static_grasp():
    seq = _seq(6, n_steps=60, px=1.0)
    t = make_tracker("cpfrp", n_particles=1000, move="resample_move", noise_space="physical",
                     boundary="reflect", init_particles=20000, sigma_o_mode="keypoint_noise",
                     keypoint_noise_px=1.0)
    est = run_tracker(t, seq, np.random.default_rng(7))
    err = tracking_errors(est, seq)
    assert err["rel_rot"][-10:].mean() < math.radians(3.0)
    # the set neither collapses onto a few states nor spreads out
    S = t.states
    assert np.unique(S, axis=0).shape[0] > 300
    spread = est[-1].state_std
    assert np.all(spread > 1e-4) and np.all(spread < 0.05)


# ------------------------------------------------------------------------------- re-seeding
def _slip_sequence(seed, slip=10, n_steps=45):
    """Frames of grasp s1, then (same needle motion) of a far grasp s2 from ``slip`` on."""
    s1 = G.params_to_state([2.0, 4e-3, 2.2, math.radians(30)])
    s2 = G.params_to_state([4.0, 7e-3, 4.0, math.radians(50)])
    a = make_sequence(np.random.default_rng(seed), n_steps=n_steps, state=s1,
                      noise=NoiseModel(1.0))
    b = make_sequence(np.random.default_rng(seed), n_steps=n_steps, state=s2,
                      noise=NoiseModel(1.0))
    return a.measurements[:slip] + b.measurements[slip:], b


def test_reseeding_leaves_a_wrong_mode_after_a_slip():
    frames, after = _slip_sequence(8, n_steps=80)
    final = {}
    for reseed in (0.0, 0.05):
        # neither the lost detector nor the recovery re-initialises: only re-seeding can help
        t = make_tracker("cpfrp", n_particles=1000, lost_patience=0, reseed_fraction=reseed,
                         recovery_loglik=-1e7, move="resample_move", sigma_o_mode="keypoint_noise",
                         keypoint_noise_px=3.0)
        rng = np.random.default_rng(9)
        est = [t.reset(frames[0], rng)] + [t.update(m) for m in frames[1:]]
        H = est[-1].H_e_n
        final[reseed] = (math.degrees(G.rotation_angle(H[:3, :3], after.H_e_n[:3, :3])),
                         [e.info.get("reseeded", 0) for e in est[1:]])
    assert final[0.0][0] > 20.0           # without: stuck with the grasp from before the slip
    assert final[0.05][0] < 3.0           # with: found the new grasp
    assert np.mean(final[0.05][1]) == pytest.approx(50, rel=0.3)  # ~5 % of 1000 per frame
    assert sum(final[0.0][1]) == 0


# ------------------------------------------------------------------------ initialisation
def test_oversampled_initialisation_counts_the_first_frame_once():
    seq = _seq(10, n_steps=2)
    t = make_tracker("cpfrp", n_particles=500, init_particles=20000)
    est = t.reset(seq.measurements[0], np.random.default_rng(11))
    assert est.info["init_particles"] == 20000 and t.states.shape == (500, 4)
    # the set was drawn from the first frame's posterior, so the weights after it are uniform
    assert est.ess == pytest.approx(500.0)
    assert np.all(BOX.contains(t.states))


def test_oversampled_initialisation_finds_the_first_frame_mode_more_often():
    better = 0
    for seed in range(6):
        seq = _seq(20 + seed, n_steps=2)
        errs = []
        for n0 in (0, 50000):
            t = make_tracker("cpfrp", n_particles=500, init_particles=n0)
            est = t.reset(seq.measurements[0], np.random.default_rng(seed))
            errs.append(G.rotation_angle(est.H_c_n[:3, :3], seq.H_c_n[0][:3, :3]))
        better += errs[1] < errs[0]
    assert better >= 5


# ------------------------------------------------------------------------ observation std
def test_sigma_o_modes():
    seq = _seq(12, n_steps=3)
    assert make_tracker("cpfrp").config.sigma_o_mode == "fixed"
    t = make_tracker("chfrp", n_particles=200, sigma_o_mode="keypoint_noise",
                     keypoint_noise_px=2.0)
    t.reset(seq.measurements[0], np.random.default_rng(0))
    assert t.sigma_o == 2.0
    t = make_tracker("pf", sigma_o_mode="keypoint_noise", keypoint_noise_px=0.1, sigma_o_min=0.4)
    t.reset(seq.measurements[0], np.random.default_rng(0))
    assert t.sigma_o == 0.4
    with pytest.raises(ValueError, match="keypoint_noise_px"):
        load_config({"method": "cpfrp", "sigma_o_mode": "keypoint_noise"})
    # auto: told if told, else estimated online
    for told, expect in ((2.5, 2.5), (None, None)):
        t = make_tracker("cpfrp", n_particles=200, sigma_o_mode="auto", keypoint_noise_px=told)
        t.reset(seq.measurements[0], np.random.default_rng(0))
        for m in seq.measurements[1:]:
            t.update(m)
        assert (t.sigma_o == expect) if expect else (t.sigma_o != 3.0)


@pytest.mark.parametrize("px", [1.0, 3.0])
def test_online_sigma_o_finds_the_keypoint_noise(px):
    seq = _seq(13, n_steps=60, px=px)
    t = make_tracker("cpfrp", n_particles=1000, sigma_o_mode="online", move="resample_move",
                     init_particles=20000, noise_space="physical", boundary="reflect")
    run_tracker(t, seq, np.random.default_rng(14))
    # the estimate's residuals are the keypoint noise (a little more: its own error)
    assert px * 0.8 < t.sigma_o < px * 1.35


def test_running_median_equals_numpy_median_of_the_window():
    rng = np.random.default_rng(15)
    med = _RunningMedian(7)
    values = list(rng.normal(size=40)) + [1.0, 1.0, 1.0]
    for k, v in enumerate(values):
        med.push(v)
        window = values[max(0, k - 6):k + 1]
        assert len(med) == len(window) and med.median() == float(np.median(window))
    med.clear()
    assert len(med) == 0


# -------------------------------------------------------------------------- named config
def test_tuned_configuration_is_named_and_differs_from_the_paper_in_the_options_only():
    tuned = load_config("cpfrp_tuned")
    paper = CPFrpConfig()
    assert isinstance(tuned, CPFrpConfig)
    changed = {k for k in paper.field_names() if getattr(tuned, k) != getattr(paper, k)}
    options = {"move", "move_scale", "move_min_std", "noise_space", "motion_std_params",
               "boundary", "reseed_fraction", "init_particles", "sigma_o_mode",
               "keypoint_noise_px", "sigma_o_min", "sigma_o_window", "lost_drop", "lost_patience"}
    assert changed and changed <= options
    assert tuned.move == "resample_move" and tuned.init_particles > tuned.n_particles
    t = make_tracker("CPFRP_TUNED", n_particles=50)
    assert t.name == "cpfrp" and t.config.move == "resample_move" and t.n_particles == 50


def test_tuned_configuration_runs_in_the_environment():
    import gymnasium as gym

    import regrasp_env  # noqa: F401

    env = gym.make("NeedleRegrasp-v0", tracker="cpfrp_tuned",
                   tracker_overrides={"n_particles": 100, "init_particles": 1000},
                   info_level="full")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(14, dtype=np.float32))
    assert info["estimate"].n_particles == 100
    assert info["tracker"] == env.unwrapped.tracker_name == "cpfrp_tuned"
    env.close()


# ------------------------------------------------------------------------ EE-detection noise
def test_ee_noise_likelihood_is_the_gaussian_with_the_full_covariance():
    from trackers import kernels
    from trackers.likelihood import (
        ee_noise_jacobian,
        log_likelihood_ee_noise,
        prepare_keypoints,
        residual_matrix,
    )
    from trackers.poses import grasp_axes, transform_axes

    seq = make_sequence(np.random.default_rng(30), n_steps=3,
                        noise=NoiseModel(1.0, 1e-3, math.radians(5.0)))
    m = seq.measurements[1]
    obs = prepare_keypoints(m.keypoints, m.visible, CAM)
    F_e = grasp_axes(BOX.sample(np.random.default_rng(31), 200), G.DEFAULT_NEEDLE_RADIUS)
    JP = ee_noise_jacobian(m.H_c_e, seq.H_e_n, obs, CAM, G.DEFAULT_NEEDLE_RADIUS, 1e-3,
                           math.radians(5.0))
    assert JP.shape == (14, 4)
    sigma = 2.0
    R, ok = residual_matrix(transform_axes(m.H_c_e, F_e), obs, CAM, G.DEFAULT_NEEDLE_RADIUS)
    cov = sigma ** 2 * np.eye(14) + JP @ JP.T
    direct = -0.5 * np.einsum("rn,rn->n", R, np.linalg.solve(cov, R))
    for flag in (True, False):
        old = kernels.use_numba(flag)
        try:
            ll = log_likelihood_ee_noise(F_e, m.H_c_e, obs, CAM, G.DEFAULT_NEEDLE_RADIUS, sigma,
                                         JP)
        finally:
            kernels.use_numba(old)
        np.testing.assert_allclose(ll[ok], direct[ok], rtol=1e-9)
    # no EE noise: the plain likelihood
    from trackers.likelihood import log_likelihood_relative

    np.testing.assert_allclose(
        log_likelihood_ee_noise(F_e, m.H_c_e, obs, CAM, G.DEFAULT_NEEDLE_RADIUS, sigma,
                                np.zeros((14, 0))),
        log_likelihood_relative(F_e, m.H_c_e, obs, CAM, G.DEFAULT_NEEDLE_RADIUS, sigma),
        rtol=1e-9)


def test_told_ee_noise_averages_a_static_grasp_over_frames():
    told, untold = [], []
    for seed in range(4):
        seq = make_sequence(np.random.default_rng(40 + seed), n_steps=40,
                            noise=NoiseModel(1.0, 2e-3, math.radians(10.0)))
        for out, kw in ((untold, {}), (told, {"ee_pos_noise_m": 2e-3,
                                               "ee_rot_noise_rad": math.radians(10.0)})):
            t = make_tracker("cpfrp_tuned", n_particles=1000, init_particles=20000,
                             keypoint_noise_px=1.0, **kw)
            err = tracking_errors(run_tracker(t, seq, np.random.default_rng(seed)), seq)
            out.append(err["rel_pos"][-20:].mean())
    assert np.mean(told) < 0.7 * np.mean(untold)
