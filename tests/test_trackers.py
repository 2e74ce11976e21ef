"""The five trackers on synthetic sequences built from the foundation modules."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrasp_env import geometry as G
from regrasp_env.camera import StereoCamera
from regrasp_env.noise import NoiseModel
from regrasp_env.observation import ESTIMATE_FIELDS, ESTIMATE_SIZE, estimate_block
from regrasp_env.perception import Measurement
from trackers import TRACKERS, make_tracker
from trackers.feasibility import grasp_feasibility
from trackers.pf import refine_reprojection, stereo_reconstruction
from trackers.poses import axes_to_matrices, kabsch, rotate_body, rotation_from_6d
from trackers.rejection import collect_feasible_poses, feasible_mask
from trackers.synthetic import make_sequence, observe, run_tracker, tracking_errors

RADIUS = G.DEFAULT_NEEDLE_RADIUS
BOX = G.DEFAULT_BOX
CAM = StereoCamera()
SMALL = 300  # particles for the tests that only check behaviour, not accuracy


def _seq(seed=0, n_steps=12, noise=None, **kw):
    return make_sequence(np.random.default_rng(seed), n_steps=n_steps,
                         noise=NoiseModel(1.0) if noise is None else noise, **kw)


def _assert_estimate_ok(est):
    for H in (est.H_c_n, est.H_e_n):
        assert H.shape == (4, 4) and np.all(np.isfinite(H))
        np.testing.assert_allclose(H[:3, :3] @ H[:3, :3].T, np.eye(3), atol=1e-9)
    v = estimate_block(est)
    assert v.shape == (ESTIMATE_SIZE,) and np.all(np.isfinite(v))
    assert np.isfinite(est.pos_std) and np.isfinite(est.rot_std)
    assert 1.0 - 1e-9 <= est.ess <= est.n_particles + 1e-6


# --------------------------------------------------------------------------------------------
# building blocks
# --------------------------------------------------------------------------------------------
def test_rotate_body_is_right_multiplication_by_the_exponential():
    rng = np.random.default_rng(0)
    R0 = Rotation.random(100, random_state=rng).as_matrix()
    F = np.zeros((3, 4, 100))
    F[:, :3] = np.moveaxis(R0, 0, -1)
    omega = rng.normal(0, 0.5, (3, 100))
    omega[:, :5] *= 1e-9  # series branch
    rotate_body(F, omega)
    np.testing.assert_allclose(axes_to_matrices(F)[:, :3, :3],
                               R0 @ Rotation.from_rotvec(omega.T).as_matrix(), atol=1e-12)


def test_kabsch_and_rotation_6d():
    rng = np.random.default_rng(1)
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.normal(size=3)
    P = rng.normal(size=(6, 3))
    R_fit, t_fit = kabsch(P, P @ R.T + t)
    np.testing.assert_allclose(R_fit, R, atol=1e-12)
    np.testing.assert_allclose(t_fit, t, atol=1e-12)
    np.testing.assert_allclose(rotation_from_6d(np.concatenate([R[:, 0], R[:, 1]])), R,
                               atol=1e-12)


def test_stereo_reconstruction_recovers_the_needle_frame():
    """Zero noise: the triangulated keypoints fix the needle frame as defined (tip at +r y_n,
    middle keypoint at -r x_n), so the fit returns the true pose."""
    seq = _seq(3, n_steps=2, noise=NoiseModel(0.0))
    H = stereo_reconstruction(seq.measurements[0], CAM, RADIUS)
    np.testing.assert_allclose(H, seq.H_c_n[0], atol=1e-9)
    kp = seq.measurements[0].keypoints.copy()
    vis = np.zeros((2, 5), bool)
    vis[:, :2] = True  # only 2 matched points: no reconstruction
    assert stereo_reconstruction(Measurement(seq.H_c_e[0], kp, vis), CAM, RADIUS) is None
    for fit in ("reprojection", "kabsch"):
        np.testing.assert_allclose(stereo_reconstruction(seq.measurements[0], CAM, RADIUS, fit),
                                   seq.H_c_n[0], atol=1e-9)
    with pytest.raises(ValueError, match="fit must be one of reprojection, kabsch, got 'pnp'"):
        stereo_reconstruction(seq.measurements[0], CAM, RADIUS, "pnp")


def _pixel_cost(H, m):
    uv = np.transpose(CAM.project(G.Needle(RADIUS).keypoints(5) @ H[:3, :3].T + H[:3, 3]),
                      (1, 0, 2))
    return float(np.sum((uv - m.keypoints)[m.visible] ** 2))


def test_the_reprojection_fit_removes_most_of_the_triangulations_depth_error():
    """At 3 px the rigid fit to triangulated keypoints divides by noisy disparities (about 22 px
    at the working distance): it lies behind the needle and scatters along the line of sight.
    The pose fitted to the pixels themselves has a smaller pixel residual in every frame (it is
    started there and only takes steps that lower it) and, against the true pose, a much
    smaller error along the line of sight and across it."""
    along, across = {"kabsch": [], "reprojection": []}, {"kabsch": [], "reprojection": []}
    for seed in range(120):
        seq = _seq(seed, n_steps=1, noise=NoiseModel(3.0))
        m, truth = seq.measurements[0], seq.H_c_n[0]
        sight = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
        fits = {fit: stereo_reconstruction(m, CAM, RADIUS, fit) for fit in along}
        if fits["kabsch"] is None:
            continue
        assert _pixel_cost(fits["reprojection"], m) <= _pixel_cost(fits["kabsch"], m) + 1e-9
        for fit, H in fits.items():
            d = H[:3, 3] - truth[:3, 3]
            along[fit].append(d @ sight)
            across[fit].append(np.linalg.norm(d - (d @ sight) * sight))
    assert len(along["kabsch"]) >= 100

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x))))

    assert rms(along["reprojection"]) < 0.6 * rms(along["kabsch"])
    assert rms(across["reprojection"]) < 0.5 * rms(across["kabsch"])


def test_the_reprojection_fit_does_not_run_away_from_a_far_start():
    """At 5 px a disparity near zero puts the rigid fit up to metres off; the fit to the pixels,
    from the better of its two starts, stays within centimetres of the needle."""
    worst = {"kabsch": 0.0, "reprojection": 0.0}
    for seed in range(150):
        seq = _seq(seed, n_steps=1, noise=NoiseModel(5.0))
        m, truth = seq.measurements[0], seq.H_c_n[0]
        for fit in worst:
            H = stereo_reconstruction(m, CAM, RADIUS, fit)
            if H is not None:
                worst[fit] = max(worst[fit], float(np.linalg.norm(H[:3, 3] - truth[:3, 3])))
    assert worst["kabsch"] > 0.05            # the triangulation's outliers are there
    assert worst["reprojection"] < 0.03


def test_the_reprojection_fit_keeps_the_start_without_enough_pixels():
    seq = _seq(4, n_steps=1, noise=NoiseModel(3.0))
    m = seq.measurements[0]
    H = stereo_reconstruction(m, CAM, RADIUS, "kabsch")
    vis = np.zeros((2, 5), bool)
    vis[0, :2] = True
    few = Measurement(seq.H_c_e[0], m.keypoints, vis)
    np.testing.assert_array_equal(
        refine_reprojection(H, few, CAM, G.Needle(RADIUS).keypoints(5)), H)


def test_feasibility_of_exact_and_perturbed_grasps():
    rng = np.random.default_rng(2)
    s = BOX.sample(rng, 200)
    H_n_e = G.state_to_pose(s, RADIUS)
    fz = grasp_feasibility(H_n_e, RADIUS, BOX, 5e-4, 0.0873)
    assert fz.feasible.all()
    np.testing.assert_allclose(fz.states, s, rtol=1e-9, atol=1e-15)
    assert fz.pos_err.max() < 1e-12 and fz.rot_err.max() < 1e-7
    # move the jaw pivot radially in the needle plane: the jaw axis misses the wire by 1 mm
    radial = np.concatenate([np.stack([np.cos(s[:, 0]), np.sin(s[:, 0])], 1),
                             np.zeros((200, 1))], axis=1)
    miss = H_n_e.copy()
    miss[:, :3, 3] += 1e-3 * radial
    fz = grasp_feasibility(miss, RADIUS, BOX, 5e-4, 0.0873)
    np.testing.assert_allclose(fz.pos_err[fz.in_box], 1e-3, rtol=1e-6)
    assert not fz.feasible.any()
    # twist the jaws about their own axis by 10 deg: off the wire by 10 deg
    twist = H_n_e @ G.make_transform(G.rot_y(np.radians(10.0)))
    fz = grasp_feasibility(twist, RADIUS, BOX, 5e-4, 0.0873)
    np.testing.assert_allclose(fz.rot_err, np.radians(10.0), rtol=1e-6)
    assert not fz.feasible.any()
    # degenerate poses (jaw axis parallel to the needle plane) are undefined, never an error
    flat = G.make_transform(t=[0.0, 0.0, 1e-3])  # y_e = [0, 1, 0] lies in the plane
    fz = grasp_feasibility(np.stack([flat, H_n_e[0]]), RADIUS, BOX, 5e-4, 0.0873)
    assert list(fz.defined) == [False, True] and list(fz.feasible) == [False, True]


# --------------------------------------------------------------------------------------------
# interface
# --------------------------------------------------------------------------------------------
def test_measurement_validation_and_defaults():
    kp = np.zeros((2, 5, 2))
    kp[0, 3] = np.nan
    m = Measurement(np.eye(4), kp)
    assert m.visible.shape == (2, 5) and not m.visible[0, 3] and m.n_visible == 9
    m = Measurement(np.eye(4), kp, np.ones((2, 5), bool))
    assert not m.visible[0, 3]  # non-finite never counts as visible
    with pytest.raises(ValueError, match="ee_poses"):
        Measurement(np.eye(3), kp)
    with pytest.raises(ValueError, match="ee_poses"):
        Measurement(np.full((4, 4), np.nan), kp)
    with pytest.raises(ValueError, match="keypoints"):
        Measurement(np.eye(4), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="visible"):
        Measurement(np.eye(4), kp, np.ones((2, 4), bool))
    # both arms: the holder's pose is the tracker's reference
    H2 = np.eye(4)
    H2[:3, 3] = [0.01, 0.0, 0.1]
    m = Measurement(np.stack([np.eye(4), H2]), kp, holder=1)
    np.testing.assert_array_equal(m.H_c_e, H2)
    assert m.ee_poses.shape == (2, 4, 4) and not m.ee_poses.flags.writeable
    with pytest.raises(ValueError, match="holder"):
        Measurement(np.stack([np.eye(4), H2]), kp, holder=2)
    with pytest.raises(ValueError, match="holder"):
        Measurement(np.eye(4), kp, holder=True)


@pytest.mark.parametrize("name", TRACKERS)
def test_every_tracker_runs_and_reports_a_complete_estimate(name):
    seq = _seq(1, n_steps=6, noise=NoiseModel(2.0, 1e-3, math.radians(5)))
    tracker = make_tracker(name, n_particles=SMALL)
    with pytest.raises(RuntimeError, match="before reset"):
        tracker.update(seq.measurements[0])
    for est in run_tracker(tracker, seq, np.random.default_rng(0)):
        _assert_estimate_ok(est)
        assert est.updated and not est.recovered
        if name != "pf":  # every constrained tracker reports the spread of its grasp states
            assert est.state_std.shape == (4,)
            assert np.all(np.isfinite(est.state_std))
        v = estimate_block(est)
        np.testing.assert_array_equal(v[0:3], est.H_e_n[:3, 3])
        np.testing.assert_array_equal(v[3:9], np.concatenate([est.H_e_n[:3, 0], est.H_e_n[:3, 1]]))
        np.testing.assert_allclose(rotation_from_6d(v[3:9]), est.H_e_n[:3, :3], atol=1e-12)
        assert np.all((v[9:13] >= 0) & (v[9:13] <= 1))
        assert v[13] == pytest.approx(min(est.pos_std, 0.1))
        assert v[15] == pytest.approx(est.ess / est.n_particles)
        assert v[16] == 1.0  # a tracker filled the block
    assert len(ESTIMATE_FIELDS) == 7 and ESTIMATE_SIZE == 17


@pytest.mark.parametrize("name", TRACKERS)
def test_estimate_relative_pose_is_relative_to_the_detected_ee(name):
    seq = _seq(2, n_steps=3, noise=NoiseModel(1.0, 1e-3, math.radians(5)))
    tracker = make_tracker(name, n_particles=SMALL)
    ests = run_tracker(tracker, seq, np.random.default_rng(1))
    for m, est in zip(seq.measurements, ests, strict=True):
        np.testing.assert_allclose(m.H_c_e @ est.H_e_n, est.H_c_n, atol=1e-12)


@pytest.mark.parametrize("name", TRACKERS)
def test_same_seed_gives_identical_estimates(name):
    seq = _seq(4, n_steps=6, noise=NoiseModel(2.0, 1e-3, math.radians(5)))
    runs = [run_tracker(make_tracker(name, n_particles=SMALL), seq, np.random.default_rng(42))
            for _ in range(2)]
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(estimate_block(a), estimate_block(b))
        np.testing.assert_array_equal(a.H_c_n, b.H_c_n)
    other = run_tracker(make_tracker(name, n_particles=SMALL), seq, np.random.default_rng(43))
    if name != "chfrj":  # cHFrj's grid is fixed by its config; its filter is deterministic
        assert not np.array_equal(estimate_block(other[-1]), estimate_block(runs[0][-1]))


def test_no_global_numpy_rng_is_used():
    seq = _seq(5, n_steps=4)
    state = np.random.get_state()[1].copy()  # noqa: NPY002 (the legacy global RNG on purpose)
    for name in TRACKERS:
        run_tracker(make_tracker(name, n_particles=SMALL), seq, np.random.default_rng(0))
    np.testing.assert_array_equal(np.random.get_state()[1], state)  # noqa: NPY002


# --------------------------------------------------------------------------------------------
# constraints
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["cpfrp", "chfrp"])
def test_reparameterised_outputs_and_particles_always_lie_in_G(name):
    seq = _seq(6, n_steps=25, noise=NoiseModel(3.0, 2e-3, math.radians(10)))
    tracker = make_tracker(name, n_particles=1000)
    rng = np.random.default_rng(3)
    for k, m in enumerate(seq.measurements):
        est = tracker.reset(m, rng) if k == 0 else tracker.update(m)
        assert BOX.contains(est.state) and est.feasible
        assert BOX.contains(tracker.states).all()
        # the output pose is exactly the grasp of the output state (a contact grasp)
        np.testing.assert_allclose(est.H_e_n, G.invert_transform(G.state_to_pose(est.state)),
                                   atol=1e-12)
        assert est.state_std.shape == (4,)


def test_weighted_mean_of_cpfrp_states_is_feasible():
    rng = np.random.default_rng(7)
    states = BOX.sample(rng, 2000)
    w = rng.dirichlet(np.full(2000, 0.05))  # very uneven weights
    mean = w @ states
    assert BOX.contains(mean)
    fz = grasp_feasibility(G.state_to_pose(mean), RADIUS, BOX, 5e-4, 0.0873)
    assert fz.feasible[0]


def test_pf_output_need_not_be_feasible():
    """Keypoints of a needle 4 mm off the grasp manifold of the detected EE: the PF follows the
    keypoints and reports an infeasible estimate, cPFrp stays feasible."""
    seq = _seq(8, n_steps=8, noise=NoiseModel(0.5))
    offset = G.make_transform(t=[4e-3, -3e-3, 0.0])
    shifted = [Measurement(offset @ m.H_c_e, m.keypoints, m.visible) for m in seq.measurements]
    pf = make_tracker("pf", n_particles=1000)
    rng = np.random.default_rng(0)
    ests = [pf.reset(shifted[0], rng)] + [pf.update(m) for m in shifted[1:]]
    assert not ests[-1].feasible
    assert np.linalg.norm(ests[-1].H_c_n[:3, 3] - seq.H_c_n[-1][:3, 3]) < 3e-3
    cp = make_tracker("cpfrp", n_particles=1000)
    est = run_tracker(cp, type(seq)(shifted, seq.state, seq.H_c_e, seq.H_c_n, seq.H_e_n), rng)[-1]
    assert est.feasible


def test_cpfrj_particles_stay_feasible_and_proposals_are_counted():
    seq = _seq(9, n_steps=6, noise=NoiseModel(1.0))
    tracker = make_tracker("cpfrj", n_particles=SMALL)
    rng = np.random.default_rng(4)
    est = tracker.reset(seq.measurements[0], rng)
    assert est.info["init_accepted"] > 0 and est.info["init_proposals"] >= SMALL
    for m in seq.measurements[1:]:
        est = tracker.update(m)
        assert est.info["proposals"] >= SMALL
        assert 1 <= est.info["rejection_rounds"] <= tracker.config.max_rounds
        cfg = tracker.config
        ok = feasible_mask(tracker.poses, m.H_c_e, RADIUS, BOX, cfg.feasible_pos_tol,
                           cfg.feasible_rot_tol)
        assert ok.all()


def test_chfrj_grid_is_feasible_cached_and_column_stochastic():
    t1 = make_tracker("chfrj", n_particles=SMALL)
    t2 = make_tracker("chfrj", n_particles=SMALL)
    grid = t1.grid
    assert grid is t2.grid  # cached per config
    assert grid.size == SMALL and grid.proposals >= SMALL
    H_n_e = G.invert_transform(axes_to_matrices(grid.F_e))
    assert grasp_feasibility(H_n_e, RADIUS, BOX, t1.config.feasible_pos_tol,
                             t1.config.feasible_rot_tol).feasible.all()
    np.testing.assert_allclose(np.asarray(grid.T.sum(axis=0)).ravel(), 1.0, rtol=1e-12)
    assert collect_feasible_poses(t1.config.replace(collection_seed=1), RADIUS, BOX) is not grid


def test_chfrp_kernel_is_column_stochastic_and_local():
    seq = _seq(10, n_steps=2)
    tracker = make_tracker("chfrp", n_particles=SMALL, kernel_std=0.2)
    tracker.reset(seq.measurements[0], np.random.default_rng(0))
    T = tracker.transition_matrix
    np.testing.assert_allclose(np.asarray(T.sum(axis=0)).ravel(), 1.0, rtol=1e-12)
    U = BOX.normalize(tracker.states)
    i, j = T.nonzero()
    assert np.linalg.norm(U[i] - U[j], axis=1).max() <= 3.0 * 0.2 + 1e-12


# --------------------------------------------------------------------------------------------
# convergence
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cpfrp_converges_on_a_synthetic_sequence(seed):
    seq = _seq(seed, n_steps=40, noise=NoiseModel(1.0))
    tracker = make_tracker("cpfrp")
    err = tracking_errors(run_tracker(tracker, seq, np.random.default_rng(100 + seed)), seq)
    assert err["pos"][-1] < 2e-3  # camera-frame needle position (m)
    assert err["rel_pos"][-1] < 1e-3  # needle position relative to the EE (m)
    assert err["rel_rot"][-1] < 0.15  # rad
    assert err["pos"][-10:].mean() < err["pos"][:3].mean() + 1e-3


def test_pf_runs_on_a_synthetic_sequence():
    seq = _seq(0, n_steps=30, noise=NoiseModel(1.0))
    err = tracking_errors(run_tracker(make_tracker("pf"), seq, np.random.default_rng(0)), seq)
    assert np.all(np.isfinite(err["pos"])) and err["pos"][-1] < 1e-2


# --------------------------------------------------------------------------------------------
# robustness
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", TRACKERS)
def test_non_finite_keypoints_are_missing(name):
    seq = _seq(11, n_steps=4)
    bad, hidden = [], []
    for m in seq.measurements:
        kp = m.keypoints.copy()
        kp[0, 1] = [np.nan, np.nan]
        kp[1, 3] = [np.inf, 0.0]
        vis = m.visible.copy()
        bad.append(Measurement(m.H_c_e, kp, np.ones((2, 5), bool)))
        vis[0, 1] = vis[1, 3] = False
        hidden.append(Measurement(m.H_c_e, m.keypoints, vis))
    a = run_tracker(make_tracker(name, n_particles=SMALL),
                    type(seq)(bad, seq.state, seq.H_c_e, seq.H_c_n, seq.H_e_n),
                    np.random.default_rng(0))
    b = run_tracker(make_tracker(name, n_particles=SMALL),
                    type(seq)(hidden, seq.state, seq.H_c_e, seq.H_c_n, seq.H_e_n),
                    np.random.default_rng(0))
    for ea, eb in zip(a, b, strict=True):
        _assert_estimate_ok(ea)
        np.testing.assert_array_equal(estimate_block(ea), estimate_block(eb))


@pytest.mark.parametrize("name", TRACKERS)
def test_too_few_points_skip_the_update_but_keep_predicting(name):
    seq = _seq(12, n_steps=6)
    tracker = make_tracker(name, n_particles=SMALL)
    tracker.reset(seq.measurements[0], np.random.default_rng(0))
    tracker.update(seq.measurements[1])
    before = tracker.log_weights
    m = seq.measurements[2]
    one = np.zeros((2, 5), bool)
    one[0, 0] = True
    est = tracker.update(Measurement(m.H_c_e, m.keypoints, one))
    _assert_estimate_ok(est)
    assert not est.updated and not est.recovered
    if name in ("cpfrp", "pf", "cpfrj"):  # particles moved, weights unchanged
        np.testing.assert_array_equal(tracker.log_weights, before)
    else:  # histogram filters: the prediction spreads the weights, no likelihood applied
        assert not np.array_equal(tracker.log_weights, before)
    est = tracker.update(seq.measurements[3])
    assert est.updated
    est = tracker.update(Measurement(m.H_c_e, np.full((2, 5, 2), np.nan)))
    _assert_estimate_ok(est)
    assert not est.updated


@pytest.mark.parametrize("name", TRACKERS)
def test_recovery_when_every_likelihood_underflows(name):
    seq = _seq(13, n_steps=4)
    tracker = make_tracker(name, n_particles=SMALL)
    rng = np.random.default_rng(0)
    tracker.reset(seq.measurements[0], rng)
    tracker.update(seq.measurements[1])
    m = seq.measurements[2]
    # detections 60 px away from the needle: no particle explains them
    far = Measurement(m.H_c_e, m.keypoints + np.array([60.0, -60.0]), m.visible)
    est = tracker.update(far)
    _assert_estimate_ok(est)
    assert est.recovered
    # the EE (and so every constrained hypothesis) behind the camera: penalties everywhere
    behind = m.H_c_e.copy()
    behind[2, 3] = -0.1
    est = tracker.update(Measurement(behind, m.keypoints, m.visible))
    _assert_estimate_ok(est)
    assert est.recovered and not est.updated
    est = tracker.update(seq.measurements[3])
    _assert_estimate_ok(est)


def test_recovery_flag_and_fallbacks_at_reset():
    """A first frame with nothing usable: the trackers still initialise (no update)."""
    seq = _seq(14, n_steps=2)
    m = seq.measurements[0]
    empty = Measurement(m.H_c_e, np.full((2, 5, 2), np.nan))
    for name in TRACKERS:
        tracker = make_tracker(name, n_particles=SMALL)
        est = tracker.reset(empty, np.random.default_rng(0))
        _assert_estimate_ok(est)
        assert not est.updated
        est = tracker.update(seq.measurements[1])
        _assert_estimate_ok(est)
        assert est.updated


def test_observe_matches_the_camera_projection():
    rng = np.random.default_rng(15)
    H = G.make_transform(Rotation.random(random_state=rng).as_matrix(), [0.0, 0.0, 0.1])
    kp, vis = observe(H, CAM, RADIUS, 5, NoiseModel(0.0), rng)
    pts = G.Needle(RADIUS).keypoints(5) @ H[:3, :3].T + H[:3, 3]
    np.testing.assert_array_equal(kp[0], CAM.project(pts)[:, 0])
    np.testing.assert_array_equal(kp[1], CAM.project(pts)[:, 1])
    assert vis.shape == (2, 5)


def test_benchmark_function_runs():
    from trackers.benchmark import benchmark_trackers

    out = benchmark_trackers(n_frames=2, n_particles=50, names=("cpfrp", "pf"))
    assert set(out) == {"cpfrp", "pf"} and all(v > 0 for v in out.values())


def test_fused_feasibility_matches_general_projection():
    """cPFrj's fused rejection test equals grasp_feasibility on poses around the boundary."""
    from scipy.spatial.transform import Rotation

    from regrasp_env import geometry as geo
    from trackers.pf import perturb_poses
    from trackers.poses import grasp_axes, transform_axes
    from trackers.rejection import feasible_mask, feasible_mask_reference

    rng = np.random.default_rng(0)
    box = geo.DEFAULT_BOX
    for k in range(3):
        H_c_e = geo.make_transform(Rotation.random(random_state=k).as_matrix(), [0.01, 0, 0.1])
        F = transform_axes(H_c_e, grasp_axes(box.sample(rng, 5000), 5.4e-3))
        cand = perturb_poses(F, 0.5e-3, 0.03, rng)
        fast = feasible_mask(cand, H_c_e, 5.4e-3, box, 0.5e-3, 0.0873)
        ref = feasible_mask_reference(cand, H_c_e, 5.4e-3, box, 0.5e-3, 0.0873)
        np.testing.assert_array_equal(fast, ref)
        assert 0.05 < fast.mean() < 0.95  # the test set straddles the boundary


def test_rodrigues_series_and_closed_form_match_the_exponential():
    """The series branch (all angles < 0.5 rad) and the closed form (larger angles, with
    near-zero ones) both equal scipy's rotation-vector exponential."""
    from trackers.poses import rodrigues

    rng = np.random.default_rng(4)
    for std in (1e-9, 0.03, 0.2, 1.5):
        omega = rng.normal(0, std, (3, 2000))
        E = np.stack(rodrigues(omega)).reshape(3, 3, -1).transpose(2, 0, 1)
        np.testing.assert_allclose(E, Rotation.from_rotvec(omega.T).as_matrix(), atol=1e-14)


def test_cpfrj_proposals_are_tested_in_the_needle_frame_exactly():
    """The rejection sampler tests a proposal (t + R dt, R exp(omega)) without building it,
    from the EE seen in the particle's needle frame; that equals feasible_mask of the built
    pose."""
    from regrasp_env import geometry as geo
    from trackers.poses import grasp_axes, rodrigues, transform_axes
    from trackers.rejection import (
        ee_in_needle_frames,
        feasible_in_needle_frame,
        feasible_mask,
    )

    rng = np.random.default_rng(5)
    box = geo.DEFAULT_BOX
    for k in range(3):
        H_c_e = geo.make_transform(Rotation.random(random_state=k).as_matrix(), [0.01, 0, 0.1])
        F = transform_axes(H_c_e, grasp_axes(box.sample(rng, 5000), 5.4e-3))
        dt = rng.normal(0, 0.5e-3, (3, 5000))
        omega = rng.normal(0, 0.03, (3, 5000))
        built = F.copy()
        built[:, 3] += np.einsum("ijn,jn->in", F[:, :3], dt)            # t + R dt
        rotate_body(built, omega)                                        # R exp(omega)
        ref = feasible_mask(built, H_c_e, 5.4e-3, box, 0.5e-3, 0.0873)
        b, y, x = ee_in_needle_frames(F, H_c_e)
        fast = feasible_in_needle_frame(b - dt, y, x, 5.4e-3, box, 0.5e-3, 0.0873,
                                        E=rodrigues(omega))
        np.testing.assert_array_equal(fast, ref)
        assert 0.05 < fast.mean() < 0.95


def test_measurement_refuses_poses_that_are_not_rigid_and_visibility_that_is_not_boolean():
    """A transposed (column-major) pose has its translation in the last row: refused by the
    measurement, naming the pose (it reached the trackers, and PF reported updated=True)."""
    kp = np.zeros((2, 5, 2))
    H = np.eye(4)
    H[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    H[:3, 3] = [0.004, -0.001, 0.104]
    Measurement(H, kp)                                    # rigid: accepted
    with pytest.raises(ValueError, match=r"ee_poses\[0\] is not a rigid transform"):
        Measurement(H.T, kp)
    scaled = H.copy()
    scaled[:3, :3] *= 2.0
    with pytest.raises(ValueError, match=r"ee_poses\[1\] is not a rigid transform"):
        Measurement(np.stack([H, scaled]), kp)
    mirrored = H.copy()
    mirrored[:3, 0] *= -1.0                               # orthonormal, determinant -1
    with pytest.raises(ValueError, match="rigid"):
        Measurement(mirrored, kp)
    assert Measurement(H, kp, np.ones((2, 5), int)).n_visible == 10   # 0 / 1 are flags
    with pytest.raises(ValueError, match="visible must be booleans"):
        Measurement(H, kp, np.full((2, 5), 0.3))          # a confidence is not a flag
    with pytest.raises(ValueError, match="visible must be booleans"):
        Measurement(H, kp, np.full((2, 5), np.nan))


@pytest.mark.parametrize("name", ["cpfrp", "chfrp", "pf"])
def test_an_estimate_is_its_own_read_only_copy(name):
    """Editing a returned estimate in place (say, converting it to mm) is refused: cPFrp and
    cHFrp told the EE noise linearise their likelihood at the array they returned, so an edit
    changed their later estimates (2.6 mm of error became 3.7 mm)."""
    seq = _seq(1, n_steps=4, noise=NoiseModel(2.0, 1e-3, 0.087))
    told = {} if name == "pf" else {"ee_pos_noise_m": 1e-3, "ee_rot_noise_rad": 0.087}
    tracker = make_tracker(name, n_particles=SMALL, **told)
    est = tracker.reset(seq.measurements[0], np.random.default_rng(0))
    for H in (est.H_e_n, est.H_c_n):
        with pytest.raises(ValueError, match="read-only"):
            H[:3, 3] *= 1e3
    kept = est.H_e_n.copy()
    nxt = tracker.update(seq.measurements[1])
    np.testing.assert_array_equal(est.H_e_n, kept)       # the next update leaves it as it was
    assert not np.shares_memory(nxt.H_e_n, est.H_e_n)
