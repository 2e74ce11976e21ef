"""Points-to-ellipse likelihood: checked against independent facts (projective geometry, the
camera's own projection), not against the implementation's own output."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrasp_env import geometry as G
from regrasp_env.camera import StereoCamera
from trackers import likelihood as L
from trackers.poses import axes_to_matrices, grasp_axes, matrices_to_axes, transform_axes

RADIUS = 5.4e-3
CAM = StereoCamera()


def _pose(rng, tilt=0.6, distance=0.1):
    R = (Rotation.from_rotvec([np.pi, 0, 0])
         * Rotation.from_rotvec(np.append(rng.normal(0, tilt, 2), 0.0))
         * Rotation.from_rotvec([0, 0, rng.uniform(0, 2 * np.pi)])).as_matrix()
    t = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), distance])
    return G.make_transform(R, t)


def _circle_pixels(H, cam_index, g):
    pts = G.needle_points(g, RADIUS) @ H[:3, :3].T + H[:3, 3]
    return CAM.project(pts)[:, cam_index]


def _keypoints(H, n=5):
    pts = G.Needle(RADIUS).keypoints(n) @ H[:3, :3].T + H[:3, 3]
    uv, vis = CAM.project_with_visibility(pts)
    return np.transpose(uv, (1, 0, 2)), vis.T.copy()


def _normalised(C):
    C = C / np.linalg.norm(C)
    return C * np.sign(C[2, 2])


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("cam_index", [0, 1])
def test_closed_form_conic_equals_svd_fit(seed, cam_index):
    rng = np.random.default_rng(seed)
    H = _pose(rng)
    uv = _circle_pixels(H, cam_index, rng.uniform(0, 2 * np.pi, 12))
    u, v = uv[:, 0], uv[:, 1]
    A = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=1)
    a, b, c, d, e, f = np.linalg.svd(A)[2][-1]
    C_fit = np.array([[a, b / 2, d / 2], [b / 2, c, e / 2], [d / 2, e / 2, f]])
    C = L.projected_circle_conic(H, RADIUS, CAM, cam_index)
    np.testing.assert_allclose(_normalised(C), _normalised(C_fit), atol=1e-6)


@pytest.mark.parametrize("cam_index", [0, 1])
def test_projected_circle_points_lie_on_the_conic(cam_index):
    rng = np.random.default_rng(3)
    Hs = np.stack([_pose(rng) for _ in range(10)])
    C = L.projected_circle_conic(Hs, RADIUS, CAM, cam_index)  # batched (10, 3, 3)
    g = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    for H, Ci in zip(Hs, C, strict=True):
        uv = _circle_pixels(H, cam_index, g)
        x = np.concatenate([uv, np.ones((len(g), 1))], axis=1)
        val = np.einsum("ki,ij,kj->k", x, Ci / np.linalg.norm(Ci), x)
        assert np.abs(val).max() < 1e-9
        assert np.abs(L.conic_residuals(Ci, uv)).max() < 1e-6  # px


@pytest.mark.parametrize("delta", [0.25, 1.0, 2.0, -1.0])
def test_residual_approximates_pixel_distance_along_the_normal(delta):
    rng = np.random.default_rng(7)
    H = _pose(rng, tilt=0.8)
    C = L.projected_circle_conic(H, RADIUS, CAM, 0)
    g = rng.uniform(0, 2 * np.pi, 20)
    uv = _circle_pixels(H, 0, g)
    # image normal from the projected curve itself (finite differences), not from the conic
    tangent = _circle_pixels(H, 0, g + 1e-6) - _circle_pixels(H, 0, g - 1e-6)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    moved = uv + delta * normal
    # true distance to the ellipse: dense sampling of the projected circle
    dense = _circle_pixels(H, 0, np.linspace(0, 2 * np.pi, 200_000, endpoint=False))
    true = np.min(np.linalg.norm(moved[:, None] - dense[None], axis=-1), axis=1)
    res = np.abs(L.conic_residuals(C, moved))
    np.testing.assert_allclose(true, abs(delta), atol=1e-3)
    np.testing.assert_allclose(res, true, rtol=0.1, atol=0.02)


def test_fast_likelihood_equals_reference_formula():
    """The vectorised kernel equals the textbook formula: Gaussian pixel error of the projected
    tail/tip (camera.project) plus the conic residuals of the body points, per image."""
    rng = np.random.default_rng(11)
    H_true = _pose(rng)
    kp, vis = _keypoints(H_true)
    kp = kp + rng.normal(0, 2.0, kp.shape)
    Hs = np.stack([H_true @ G.make_transform(
        Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix(), rng.normal(0, 2e-3, 3))
        for _ in range(200)])
    sigma = 2.5
    for mask_seed in range(6):
        v = vis & (np.random.default_rng(mask_seed).random(vis.shape) > 0.3 * (mask_seed > 0))
        ll = L.log_likelihood(Hs, kp, v, CAM, RADIUS, sigma)
        if ll is None:
            assert v.sum() < 2
            continue
        ref = np.zeros(len(Hs))
        for c in range(2):
            C = L.projected_circle_conic(Hs, RADIUS, CAM, c)
            for k in range(5):
                if not v[c, k]:
                    continue
                if k in (0, 4):
                    end = Hs[:, :3, 3] + (1 if k == 4 else -1) * RADIUS * Hs[:, :3, 1]
                    d = CAM.project(end)[:, c] - kp[c, k]
                    ref += -0.5 * (d * d).sum(axis=1) / sigma**2
                else:
                    ref += -0.5 * L.conic_residuals(C, kp[c, k][None]) ** 2 / sigma**2
        np.testing.assert_allclose(ll, ref, rtol=1e-7, atol=1e-7)


def test_likelihood_is_maximal_at_the_true_grasp_state():
    rng = np.random.default_rng(5)
    box = G.DEFAULT_BOX
    s_true = box.sample(rng)
    H_c_n = _pose(rng)
    H_c_e = H_c_n @ G.state_to_pose(s_true, RADIUS)
    kp, vis = _keypoints(H_c_n)
    states = np.vstack([box.sample(rng, 1999), s_true])
    F = transform_axes(H_c_e, grasp_axes(states, RADIUS))
    obs = L.prepare_keypoints(kp, vis, CAM)
    ll = L.log_likelihood_axes(F, obs, CAM, RADIUS, 3.0)
    assert np.argmax(ll) == len(states) - 1
    assert ll[-1] == pytest.approx(0.0, abs=1e-12)
    assert np.all(ll[:-1] < ll[-1])


def test_likelihood_is_maximal_at_the_true_pose():
    rng = np.random.default_rng(6)
    H_true = _pose(rng)
    kp, vis = _keypoints(H_true)
    perturbed = [H_true @ G.make_transform(Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_matrix(),
                                           rng.normal(0, 1e-3, 3)) for _ in range(999)]
    Hs = np.stack(perturbed + [H_true])
    ll = L.log_likelihood(Hs, kp, vis, CAM, RADIUS, 3.0)
    assert np.argmax(ll) == 999 and ll[-1] == pytest.approx(0.0, abs=1e-12)


def test_fewer_than_two_points_skip_the_update():
    rng = np.random.default_rng(1)
    kp, vis = _keypoints(_pose(rng))
    one = np.zeros_like(vis)
    one[0, 2] = True
    assert L.prepare_keypoints(kp, one, CAM) is None
    assert L.log_likelihood(np.eye(4)[None], kp, one, CAM, RADIUS, 3.0) is None
    two = one.copy()
    two[1, 4] = True
    assert L.prepare_keypoints(kp, two, CAM).n_points == 2
    # visible but not finite does not count
    kp_nan = kp.copy()
    kp_nan[1, 4] = np.nan
    assert L.prepare_keypoints(kp_nan, two, CAM) is None


def test_non_finite_keypoints_are_treated_as_missing():
    rng = np.random.default_rng(2)
    H = _pose(rng)
    kp, vis = _keypoints(H)
    Hs = np.stack([H @ G.make_transform(t=rng.normal(0, 1e-3, 3)) for _ in range(50)])
    kp_bad = kp.copy()
    kp_bad[0, 1] = [np.nan, 3.0]
    kp_bad[1, 0] = [np.inf, -np.inf]
    hidden = vis.copy()
    hidden[0, 1] = hidden[1, 0] = False
    a = L.log_likelihood(Hs, kp_bad, vis, CAM, RADIUS, 3.0)
    b = L.log_likelihood(Hs, kp, hidden, CAM, RADIUS, 3.0)
    assert np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)


def test_needle_behind_the_camera_gets_a_finite_penalty():
    rng = np.random.default_rng(4)
    H = _pose(rng)
    kp, vis = _keypoints(H)
    behind = H.copy()
    behind[2, 3] = -0.05
    grazing = H.copy()
    grazing[2, 3] = 0.5 * RADIUS  # part of the circle behind the near plane
    edge_on = G.make_transform(Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix(),
                               [0.0, 0.0, 0.1])  # camera in the needle plane
    ll = L.log_likelihood(np.stack([H, behind, grazing, edge_on]), kp, vis, CAM, RADIUS, 3.0)
    assert np.all(np.isfinite(ll))
    assert ll[1] == L.LOG_LIK_PENALTY and ll[2] == L.LOG_LIK_PENALTY
    assert L.LOG_LIK_PENALTY < ll[3] < ll[0]


def test_axes_layout_round_trip_and_grasp_axes_match_geometry():
    rng = np.random.default_rng(8)
    states = G.DEFAULT_BOX.sample(rng, 500)
    H_e_n = G.invert_transform(G.state_to_pose(states, RADIUS))
    np.testing.assert_allclose(axes_to_matrices(grasp_axes(states, RADIUS)), H_e_n, atol=1e-15)
    np.testing.assert_array_equal(axes_to_matrices(matrices_to_axes(H_e_n)), H_e_n)
    H_c_e = _pose(rng)
    np.testing.assert_allclose(axes_to_matrices(transform_axes(H_c_e, matrices_to_axes(H_e_n))),
                               G.state_to_camera_pose(states, H_c_e, RADIUS), atol=1e-15)
