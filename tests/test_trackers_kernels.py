"""The compiled kernels against the numpy forms, and whole tracking runs with and without them.

The faithful trackers must decide exactly as the numpy code does (same resampling, same
recoveries, estimates equal to 1e-9) on recorded sequences, and reproduce the tracking figures
of the code before the kernels existed.
"""

import math
import pathlib
import sys

import numpy as np
import pytest

from regrasp_env import geometry as G
from regrasp_env.camera import StereoCamera
from regrasp_env.noise import NoiseModel
from trackers import TRACKERS, kernels, make_tracker
from trackers.likelihood import (
    LOG_LIK_PENALTY,
    log_likelihood_axes,
    log_likelihood_axes_numpy,
    log_likelihood_relative,
    prepare_keypoints,
)
from trackers.poses import grasp_axes, grasp_axes_numpy, matrices_to_axes, transform_axes
from trackers.synthetic import make_sequence

ROOT = pathlib.Path(__file__).resolve().parent.parent
CAM = StereoCamera()
RADIUS = G.DEFAULT_NEEDLE_RADIUS

needs_numba = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba not installed")


@pytest.fixture
def numpy_only():
    old = kernels.use_numba(False)
    yield
    kernels.use_numba(old)


def _with_kernels(flag, fn):
    old = kernels.use_numba(flag)
    try:
        return fn()
    finally:
        kernels.use_numba(old)


def test_single_pose_feasibility_equals_the_batched_form_to_the_bit():
    from scipy.spatial.transform import Rotation

    from trackers.feasibility import grasp_feasibility, pose_feasibility

    rng = np.random.default_rng(7)
    H = G.state_to_pose(G.DEFAULT_BOX.sample(rng, 600), RADIUS)
    H[200:, :3, 3] += rng.normal(0.0, 3e-4, (400, 3))  # off the grasp manifold
    H[400:, :3, :3] = H[400:, :3, :3] @ Rotation.from_rotvec(
        rng.normal(0.0, 0.1, (200, 3))).as_matrix()
    H[580:, :3, :3] = Rotation.random(20, random_state=8).as_matrix()  # undefined, outside G
    H[590, 2, 3] = 0.0
    for h in H:
        a = grasp_feasibility(h, RADIUS, G.DEFAULT_BOX, 5e-4, 0.0873)
        b = pose_feasibility(h, RADIUS, G.DEFAULT_BOX, 5e-4, 0.0873)
        for name in ("states", "defined", "in_box", "pos_err", "rot_err", "feasible"):
            np.testing.assert_array_equal(getattr(b, name), getattr(a, name))


@needs_numba
def test_motion_kernels_equal_numpy_to_the_bit():
    from trackers.poses import rotate_body

    rng = np.random.default_rng(11)
    F = rng.normal(size=(3, 4, 500))
    for scale in (0.03, 0.8):  # the series and the closed form of Rodrigues' formula
        omega = rng.normal(0.0, scale, (3, 500))
        omega[:, :3] *= 1e-9
        fast = _with_kernels(True, lambda omega=omega: rotate_body(F.copy(), omega))
        ref = _with_kernels(False, lambda omega=omega: rotate_body(F.copy(), omega))
        np.testing.assert_array_equal(fast, ref)


@needs_numba
def test_kernels_that_draw_consume_the_generator_as_numpy_does():
    """The kernels that draw from the tracker's generator (cPFrp's motion, stratified
    resampling, the PF's pose noise) take the same numbers from it as the numpy code and leave
    it in the same state."""
    from trackers import pf
    from trackers.resampling import stratified

    box = G.DEFAULT_BOX
    std = np.array([0.0314, 7.21e-9, 0.005, 0.00233]) * 30.0  # many leave G and are clipped
    for seed in range(5):
        S = box.sample(np.random.default_rng(seed), 700)
        r_fast, r_ref = np.random.default_rng(seed + 50), np.random.default_rng(seed + 50)
        fast = S.copy()
        kernels.gaussian_move_and_clip(r_fast, fast, std, box.s_min, box.s_max)
        ref = np.minimum(np.maximum(S + r_ref.standard_normal(S.shape) * std, box.s_min),
                         box.s_max)
        np.testing.assert_array_equal(fast, ref)
        assert (fast == box.s_min).any() and (fast == box.s_max).any()
        assert r_fast.random() == r_ref.random()

        w = np.random.default_rng(seed).random(700) ** 8
        w[::7] = 0.0  # ties in the cumulative sum
        w /= w.sum()
        for n in (700, 250):
            fast_idx = _with_kernels(True, lambda w=w, n=n, r=r_fast: stratified(w, r, n))
            ref_idx = _with_kernels(False, lambda w=w, n=n, r=r_ref: stratified(w, r, n))
            np.testing.assert_array_equal(fast_idx, ref_idx)
            assert r_fast.random() == r_ref.random()

        F = matrices_to_axes(G.state_to_pose(box.sample(np.random.default_rng(seed), 700),
                                             RADIUS))
        for rot_std in (0.05, 0.9):  # Rodrigues' series and its closed form
            fast_F = _with_kernels(True, lambda F=F, s=rot_std, r=r_fast: pf.perturb_poses(
                F.copy(), 1e-3, s, r))
            ref_F = _with_kernels(False, lambda F=F, s=rot_std, r=r_ref: pf.perturb_poses(
                F.copy(), 1e-3, s, r))
            np.testing.assert_array_equal(fast_F, ref_F)
            assert r_fast.random() == r_ref.random()


def test_penalty_constant_is_shared():
    assert kernels.LOG_LIK_PENALTY == LOG_LIK_PENALTY


@needs_numba
def test_kernel_sincos_is_within_an_ulp_of_the_library():
    x = np.random.default_rng(4).uniform(-40.0, 40.0, 200_000)
    x[:8] = [np.pi, np.pi / 2, 1.5 * np.pi, np.pi + 1e-9, 0.0, -np.pi, 2 * np.pi, 1e-300]
    s, c = kernels.sincos(x)
    for ours, ref in ((s, np.sin(x)), (c, np.cos(x))):
        err = np.abs(ours - ref)
        assert err.max() <= 2.3e-16  # one unit in the last place of values up to 1
        assert (err <= np.spacing(np.abs(ref))).mean() > 0.999  # within an ulp, relatively
        assert (ours == ref).mean() > 0.6


@needs_numba
def test_grasp_axes_kernel_equals_numpy_to_rounding():
    S = G.DEFAULT_BOX.sample(np.random.default_rng(0), 3000)
    fast = _with_kernels(True, lambda: grasp_axes(S, RADIUS))
    ref = grasp_axes_numpy(S, RADIUS, np.empty((3, 4, 3000)))
    # the kernel's sin and cos are within an ulp of the library's (numpy's): the poses agree to
    # a few ulps (rotations are unit vectors, translations centimetres)
    np.testing.assert_allclose(fast[:, :3], ref[:, :3], rtol=0, atol=1e-15)
    np.testing.assert_allclose(fast[:, 3], ref[:, 3], rtol=0, atol=1e-17)
    # and both are the geometry module's pose (an independent formula)
    H = G.invert_transform(G.state_to_pose(S[:50], RADIUS))
    np.testing.assert_allclose(np.moveaxis(fast[:, :, :50], -1, 0), H[:, :3, :], atol=1e-12)


@needs_numba
@pytest.mark.parametrize("drop", [(), ((0, 0),), ((0, 4), (1, 0), (1, 2)),
                                  ((0, 1), (0, 2), (0, 3))])
def test_likelihood_kernel_equals_numpy(drop):
    rng = np.random.default_rng(1)
    seq = make_sequence(rng, n_steps=3, noise=NoiseModel(2.0))
    m = seq.measurements[1]
    vis = np.array(m.visible)
    for c, k in drop:  # missing tail/tip/body points in either image
        vis[c, k] = False
    obs = prepare_keypoints(m.keypoints, vis, CAM)
    S = G.DEFAULT_BOX.sample(rng, 2500)
    F_e = grasp_axes(S, RADIUS)
    H = np.array(m.H_c_e)
    H[2, 3] = 0.004  # some needles reach behind the near plane: the penalty
    F_c = transform_axes(H, F_e)
    ref = log_likelihood_axes_numpy(F_c, obs, CAM, RADIUS, 2.5)
    fast = _with_kernels(True, lambda: log_likelihood_axes(F_c, obs, CAM, RADIUS, 2.5))
    rel = _with_kernels(True, lambda: log_likelihood_relative(F_e, H, obs, CAM, RADIUS, 2.5))
    assert (ref == LOG_LIK_PENALTY).any() and (ref > LOG_LIK_PENALTY).any()
    for got in (fast, rel):
        assert np.array_equal(got == LOG_LIK_PENALTY, ref == LOG_LIK_PENALTY)
        # to the bit: the kernel rounds numpy's BLAS products as FMA chains, which is how the
        # BLAS of this project's machines accumulates them (the regression runs rely on it)
        np.testing.assert_array_equal(got, ref)


def _recorded(seed, kp, ee=(0.0, 0.0), n_steps=25):
    from experiments.tracking import record_sequence

    rec = record_sequence(seed, n_steps, kp, ee[0], ee[1])
    return rec.frames, rec.truth


def _run(name, frames, seed, **overrides):
    tracker = make_tracker(name, camera=CAM, **overrides)
    rng = np.random.default_rng([seed, 11])
    return [tracker.reset(m, rng) if k == 0 else tracker.update(m) for k, m in enumerate(frames)]


@needs_numba
@pytest.mark.slow
@pytest.mark.parametrize("name", TRACKERS + ("cpfrp_tuned",))
def test_trackers_decide_the_same_with_and_without_kernels_on_recorded_sequences(name):
    frames, _ = _recorded(2, 2.0, ee=(1.0, 5.0))
    kw = {"n_particles": 300}
    if name == "cpfrp_tuned":
        kw["init_particles"] = 3000
    fast = _with_kernels(True, lambda: _run(name, frames, 2, **kw))
    ref = _with_kernels(False, lambda: _run(name, frames, 2, **kw))
    for a, b in zip(fast, ref, strict=True):
        assert (a.updated, a.recovered, a.feasible) == (b.updated, b.recovered, b.feasible)
        assert a.info.get("lost") == b.info.get("lost")
        np.testing.assert_allclose(a.H_e_n, b.H_e_n, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.H_c_n, b.H_c_n, rtol=0, atol=1e-9)
        assert a.ess == pytest.approx(b.ess, rel=1e-9)  # same resampling history
        assert a.pos_std == pytest.approx(b.pos_std, rel=1e-7, abs=1e-9)
        assert a.rot_std == pytest.approx(b.rot_std, rel=1e-7, abs=1e-8)


# mean camera-frame position (mm) / orientation (deg) errors over frames 1..24 of two recorded
# sequences (scripts/track.py, seeds 0 at 1 px and 1 at 3 px, 300 particles), computed by the
# trackers as they were before the kernels and options existed (PF and cPFrj then started from
# the rigid fit alone: init_fit "kabsch")
BEFORE = {
    (0, "pf"): (2.850952236270932, 14.892625715544876),
    (0, "cpfrp"): (0.5307012186803909, 5.667117861167566),
    (0, "chfrp"): (0.884544908002804, 8.093316094785024),
    (0, "cpfrj"): (1.032018742660103, 14.072157242729372),
    (0, "chfrj"): (3.154757748617099, 27.68594531284258),
    (1, "pf"): (0.5718066908192715, 6.439919307265259),
    (1, "cpfrp"): (0.3642536716244526, 6.825357341160178),
    (1, "chfrp"): (0.560060961330769, 15.846800762720495),
    (1, "cpfrj"): (0.34797881839365324, 5.643322086183656),
    (1, "chfrj"): (1.1953656629226044, 18.027631422453258),
}


@pytest.mark.slow
@pytest.mark.parametrize("seed, kp", [(0, 1.0), (1, 3.0)])
def test_faithful_configurations_reproduce_the_figures_from_before(seed, kp):
    frames, truth = _recorded(seed, kp)
    for name in TRACKERS:
        earlier = {"init_fit": "kabsch"} if name in ("pf", "cpfrj") else {}
        est = _run(name, frames, seed, n_particles=300, **earlier)
        pos = [1e3 * np.linalg.norm(e.H_c_n[:3, 3] - t[0][:3, 3])
               for e, t in zip(est, truth, strict=True)]
        rot = [math.degrees(G.rotation_angle(e.H_c_n[:3, :3], t[0][:3, :3]))
               for e, t in zip(est, truth, strict=True)]
        assert np.mean(pos[1:]) == pytest.approx(BEFORE[seed, name][0], rel=1e-9), name
        assert np.mean(rot[1:]) == pytest.approx(BEFORE[seed, name][1], rel=1e-9), name


def test_numpy_fallback_runs_every_tracker(numpy_only):
    assert not kernels.ENABLED
    seq = make_sequence(np.random.default_rng(3), n_steps=4, noise=NoiseModel(1.0))
    for name in TRACKERS:
        est = _run(name, seq.measurements, 3, n_particles=100)
        assert np.all(np.isfinite(est[-1].H_c_n))
    # the single-pose path of the likelihood
    F = matrices_to_axes(seq.H_c_n[0])
    obs = prepare_keypoints(seq.measurements[0].keypoints, seq.measurements[0].visible, CAM)
    assert log_likelihood_axes(F, obs, CAM, RADIUS, 1.0)[0] > -50.0


def test_environment_variable_disables_the_kernels():
    import subprocess

    code = "from trackers import kernels; print(kernels.ENABLED)"
    env = {"NEEDLE_REGRASP_NUMBA": "0", "PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


@needs_numba
def test_merge_search_equals_searchsorted_for_sorted_uniforms():
    rng = np.random.default_rng(5)
    for _ in range(50):
        w = rng.random(300) ** 8
        w[rng.random(300) < 0.3] = 0.0  # ties in the cumulative sum
        cum = np.cumsum(w / w.sum())
        u = np.sort(np.concatenate([rng.random(300), cum[:5], [0.0, 1.0 - 1e-17]]))
        np.testing.assert_array_equal(kernels.sorted_search(cum, u),
                                      np.searchsorted(cum, u, side="right"))


@needs_numba
def test_bookkeeping_kernels_equal_the_numpy_forms():
    """Keypoint terms exactly; log-sum-exp, weights and ESS to rounding (the C library's exp and
    log instead of numpy's)."""
    from trackers.resampling import normalize_log_weights, weights_from_log

    rng = np.random.default_rng(12)
    for trial in range(400):
        K = int(rng.integers(2, 8))
        kp = rng.uniform(-10.0, 300.0, (2, K, 2))
        vis = rng.random((2, K)) < 0.7
        if trial % 3 == 0:
            kp[rng.integers(2), rng.integers(K), rng.integers(2)] = np.nan
        fast = _with_kernels(True, lambda kp=kp, vis=vis: prepare_keypoints(kp, vis, CAM))
        ref = _with_kernels(False, lambda kp=kp, vis=vis: prepare_keypoints(kp, vis, CAM))
        assert (fast is None) == (ref is None)
        if ref is not None:
            assert fast.n_points == ref.n_points and fast.ends == ref.ends
            np.testing.assert_array_equal(fast.ends_array, ref.ends_array)
            for a, b in zip(fast.body_rows, ref.body_rows, strict=True):
                assert a.shape == b.shape
                np.testing.assert_array_equal(a, b)
    for post in (rng.normal(-50.0, 30.0, 1000), np.r_[rng.normal(0, 1, 99), -np.inf],
                 np.full(10, -np.inf), np.r_[np.ones(5), np.nan]):
        log_w = np.log(rng.random(post.size))
        summed, ll_max, post_max = kernels.add_log_weights(log_w, post)
        np.testing.assert_array_equal(summed, log_w + post)
        assert ll_max == pytest.approx(np.max(post), nan_ok=True)
        assert post_max == pytest.approx(np.max(log_w + post), nan_ok=True)
        lw, w, ess = kernels.normalize_weights(post)
        ref_lw, _ = normalize_log_weights(post)
        ref_w = weights_from_log(ref_lw)
        np.testing.assert_allclose(lw, ref_lw, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(w, ref_w, rtol=1e-12, atol=1e-300)
        assert ess == pytest.approx(1.0 / np.dot(ref_w, ref_w), rel=1e-12)


@needs_numba
def test_output_kernels_equal_the_numpy_forms_to_rounding():
    from scipy.spatial.transform import Rotation

    from trackers.feasibility import pose_feasibility
    from trackers.filtering import weighted_state_mean
    from trackers.poses import pose_spread, weighted_mean_pose

    rng = np.random.default_rng(13)
    box = G.DEFAULT_BOX
    H = G.state_to_pose(box.sample(rng, 600), RADIUS)
    H[200:, :3, 3] += rng.normal(0.0, 3e-4, (400, 3))  # off the grasp manifold
    H[400:, :3, :3] = H[400:, :3, :3] @ Rotation.from_rotvec(
        rng.normal(0.0, 0.1, (200, 3))).as_matrix()
    H[580:, :3, :3] = Rotation.random(20, random_state=8).as_matrix()  # undefined, outside G
    H[590, 2, 3] = 0.0
    H[591, 0, 0] = np.nan
    for h in H:
        ref = pose_feasibility(h, RADIUS, box, 5e-4, 0.0873)
        state, defined, in_box, pos_err, rot_err, feasible = kernels.pose_feasibility_kernel(
            h, RADIUS, box, 5e-4, 0.0873)
        assert (defined, in_box, feasible) == (ref.defined[0], ref.in_box[0], ref.feasible[0])
        np.testing.assert_allclose(state, ref.states[0], rtol=1e-14, atol=1e-20)
        assert pos_err == pytest.approx(ref.pos_err[0], rel=1e-12, abs=1e-17)
        assert rot_err == pytest.approx(ref.rot_err[0], rel=1e-10, abs=1e-14)  # 0 to rounding
    # spreads and means, with particles up to half a turn away (both branches of the asin)
    F = np.ascontiguousarray(matrices_to_axes(H[:580]))
    w = rng.random(580)
    w /= w.sum()
    R, t = _with_kernels(False, lambda: weighted_mean_pose(F, w))
    for ref_pose in ((R, t), (np.eye(3), np.zeros(3))):
        fast = _with_kernels(True, lambda ref_pose=ref_pose: pose_spread(F, w, *ref_pose))
        slow = _with_kernels(False, lambda ref_pose=ref_pose: pose_spread(F, w, *ref_pose))
        np.testing.assert_allclose(fast, slow, rtol=1e-13)
    H_c_e = G.make_transform(Rotation.random(random_state=3).as_matrix(), [0.01, 0.0, 0.1])
    H_e_n, H_c_n, state, feasible, pos_std, rot_std, _, _ = kernels.pf_estimate_kernel(
        F, w, H_c_e, RADIUS, box, 5e-4, 0.0873)
    np.testing.assert_allclose(H_c_n[:3, :3], R, atol=1e-14)
    np.testing.assert_allclose(H_c_n[:3, 3], t, atol=1e-17)
    np.testing.assert_allclose(H_e_n, G.invert_transform(H_c_e) @ G.make_transform(R, t),
                               atol=1e-14)
    assert (pos_std, rot_std) == pytest.approx(pose_spread(F, w, R, t), rel=1e-13)
    S = box.sample(rng, 700)
    F_e = grasp_axes(S, RADIUS)
    mean, std, unit, H_mean, pos, rot, finite = kernels.reparam_output_kernel(
        S, np.full(700, 1 / 700), F_e, box.s_min, box.s_max, box.s_range, RADIUS)
    ref_mean, ref_std = weighted_state_mean(S, np.full(700, 1 / 700), box)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-14)
    np.testing.assert_allclose(std, ref_std, rtol=1e-12)
    np.testing.assert_allclose(unit, np.clip(box.normalize(ref_mean), 0, 1), rtol=1e-13)
    np.testing.assert_allclose(H_mean, G.invert_transform(G.state_to_pose(ref_mean, RADIUS)),
                               atol=1e-13)
    assert finite


def test_rotation_spread_is_exact_for_known_angles():
    """A set of rotations all at angle a from the reference has RMS spread a, down to angles
    where the trace formula loses everything to rounding (an independent fact)."""
    from scipy.spatial.transform import Rotation

    from trackers.poses import pose_spread

    R0 = Rotation.random(random_state=2).as_matrix()
    axes = Rotation.random(50, random_state=3).apply([1.0, 0.0, 0.0])
    for angle in (1e-9, 1e-5, 0.3, 1.2, 2.9):
        H = np.tile(np.eye(4), (50, 1, 1))
        H[:, :3, :3] = R0 @ Rotation.from_rotvec(angle * axes).as_matrix()
        F = np.ascontiguousarray(matrices_to_axes(H))
        w = np.full(50, 1 / 50)
        for flag in (True, False):
            rot = _with_kernels(flag, lambda F=F, w=w: pose_spread(F, w, R0, np.zeros(3))[1])
            assert rot == pytest.approx(angle, rel=1e-7), (angle, flag)
