"""Grasp geometry: facts that follow from the definitions, not from the code's own output."""

import numpy as np
import pytest

from regrasp_env import geometry as G

RNG_SEED = 1234


@pytest.fixture
def states():
    return G.DEFAULT_BOX.sample(np.random.default_rng(RNG_SEED), 10_000)


def test_needle_points_known_values():
    r = 5.4e-3
    np.testing.assert_allclose(G.needle_points(np.pi / 2, r), [0.0, r, 0.0], atol=1e-15)
    np.testing.assert_allclose(G.needle_points(np.pi, r), [-r, 0.0, 0.0], atol=1e-15)
    needle = G.Needle(r)
    np.testing.assert_allclose(needle.tip, [0.0, r, 0.0], atol=1e-15)
    np.testing.assert_allclose(needle.tail, [0.0, -r, 0.0], atol=1e-15)
    kp = needle.keypoints(5)
    np.testing.assert_allclose(kp[0], needle.tail, atol=1e-15)
    np.testing.assert_allclose(kp[-1], needle.tip, atol=1e-15)
    np.testing.assert_allclose(kp[2], [-r, 0.0, 0.0], atol=1e-15)
    # every keypoint on the circle, evenly spaced chords
    np.testing.assert_allclose(np.linalg.norm(kp, axis=1), r, rtol=1e-12)
    chords = np.linalg.norm(np.diff(kp, axis=0), axis=1)
    np.testing.assert_allclose(chords, 2 * r * np.sin(np.pi / 8), rtol=1e-12)  # steps of pi/4


def test_tangent_is_derivative_of_points():
    g = np.linspace(np.pi / 2, 3 * np.pi / 2, 50)
    h = 1e-6
    r = 7e-3
    fd = (G.needle_points(g + h, r) - G.needle_points(g - h, r)) / (2 * h) / r
    np.testing.assert_allclose(G.needle_tangents(g), fd, atol=1e-8)


def test_reparameterization_formulas():
    params = np.array([np.pi, 4e-3, np.pi, np.pi / 3])
    s = G.params_to_state(params)
    np.testing.assert_allclose(s, [np.pi, 64e-9, 0.5, 0.75], rtol=1e-12)
    np.testing.assert_allclose(G.state_to_params(s), params, rtol=1e-12)


def test_box_bounds_match_paper_form():
    box = G.GraspBox()
    np.testing.assert_allclose(box.s_min, [np.pi / 2, box.d_min**3, box.theta_min / (2 * np.pi),
                                           (np.cos(box.phi_max) + 1) / 2])
    np.testing.assert_allclose(box.s_max, [3 * np.pi / 2, box.d_max**3, box.theta_max / (2 * np.pi),
                                           (np.cos(box.phi_min) + 1) / 2])


def test_round_trip_state_pose_state(states):
    H = G.state_to_pose(states)
    back = G.pose_to_state(H)
    # w = d^3 is ~1e-7: compare in the intermediate parameters and in normalised state units
    np.testing.assert_allclose(G.DEFAULT_BOX.normalize(back), G.DEFAULT_BOX.normalize(states),
                               atol=1e-9)
    np.testing.assert_allclose(G.state_to_params(back), G.state_to_params(states), atol=1e-9)


def test_jaw_axis_passes_through_grasped_point(states):
    r = 5.4e-3
    params = G.state_to_params(states)
    H = G.state_to_pose(states, r)
    b_e, y_e = H[:, :3, 3], H[:, :3, 1]
    g = G.needle_points(params[:, 0], r)
    # the grasped point is d along +y_e from the pivot
    np.testing.assert_allclose(b_e + params[:, 1:2] * y_e, g, atol=1e-12)
    # x_e orthogonal to the wire tangent; proper, orthonormal rotation
    t = G.needle_tangents(params[:, 0])
    np.testing.assert_allclose(np.einsum("ij,ij->i", H[:, :3, 0], t), 0.0, atol=1e-12)
    R = H[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # spherical angles: phi is the angle between the needle normal and b_e - g
    cos_phi = (b_e - g)[:, 2] / np.linalg.norm(b_e - g, axis=1)
    np.testing.assert_allclose(cos_phi, np.cos(params[:, 3]), atol=1e-12)


@pytest.mark.parametrize("radius", [5.4e-3, 7e-3, 11.5e-3])
def test_inverse_recovers_alpha_across_whole_range(radius):
    alpha = np.linspace(np.pi / 2, 3 * np.pi / 2, 721)  # includes both ends and pi (atan2 wrap)
    params = np.stack([alpha, np.full_like(alpha, 5e-3), np.full_like(alpha, np.pi),
                       np.full_like(alpha, 0.5)], axis=-1)
    back = G.pose_to_params(G.params_to_pose(params, radius))
    np.testing.assert_allclose(back[:, 0], alpha, atol=1e-12)
    np.testing.assert_allclose(back, params, atol=1e-12)


def test_inverse_is_projection_of_perturbed_pose():
    """Sliding the EE along its own jaw axis keeps alpha, theta, phi and changes only d."""
    params = np.array([2.0, 5e-3, 3.5, 0.6])
    H = G.params_to_pose(params)
    H2 = H.copy()
    H2[:3, 3] -= 1e-3 * H[:3, 1]  # move 1 mm back along y_e
    back = G.pose_to_params(H2)
    np.testing.assert_allclose(back, params + [0, 1e-3, 0, 0], atol=1e-12)


def test_weighted_mean_of_states_is_feasible(states):
    rng = np.random.default_rng(7)
    box = G.DEFAULT_BOX
    for _ in range(20):
        w = rng.dirichlet(np.full(len(states), 0.05))
        mean = w @ states
        assert box.contains(mean)
        G.state_to_pose(mean)  # and maps to a valid pose


def test_sample_clip_contains():
    box = G.DEFAULT_BOX
    rng = np.random.default_rng(3)
    s = box.sample(rng, 1000)
    assert box.contains(s).all()
    outside = s + rng.normal(0, 1, s.shape) * box.s_range
    clipped = box.clip(outside)
    assert box.contains(clipped).all()
    assert not box.contains(box.s_max + 0.01 * box.s_range)
    assert not box.contains(np.full(4, np.nan))
    # sampling is uniform in the box: mean of each coordinate near the centre
    big = box.sample(rng, 200_000)
    np.testing.assert_allclose(box.normalize(big).mean(0), 0.5, atol=0.005)


def test_box_validation():
    with pytest.raises(ValueError, match="d_min"):
        G.GraspBox(d_min=5e-3, d_max=4e-3)
    with pytest.raises(ValueError, match="theta"):
        G.GraspBox(theta_min=0.0, theta_max=7.0)
    with pytest.raises(ValueError, match="phi"):
        G.GraspBox(phi_min=np.nan)


def test_camera_composition_round_trip(states):
    rng = np.random.default_rng(11)
    from scipy.spatial.transform import Rotation

    H_c_e = G.make_transform(Rotation.random(len(states), random_state=5).as_matrix(),
                             rng.normal(0, 0.05, (len(states), 3)))
    H_c_n = G.state_to_camera_pose(states, H_c_e)
    # the needle point p(alpha), mapped to the camera, lies d along the EE's y axis
    params = G.state_to_params(states)
    g_c = np.einsum("nij,nj->ni", H_c_n[:, :3, :3], G.needle_points(params[:, 0])) + H_c_n[:, :3, 3]
    np.testing.assert_allclose(g_c, H_c_e[:, :3, 3] + params[:, 1:2] * H_c_e[:, :3, 1], atol=1e-12)
    back = G.camera_pose_to_state(H_c_n, H_c_e)
    np.testing.assert_allclose(G.DEFAULT_BOX.normalize(back), G.DEFAULT_BOX.normalize(states),
                               atol=1e-9)


def test_invert_transform():
    from scipy.spatial.transform import Rotation

    H = G.make_transform(Rotation.random(10, random_state=1).as_matrix(),
                         np.random.default_rng(0).normal(size=(10, 3)))
    np.testing.assert_allclose(H @ G.invert_transform(H), np.broadcast_to(np.eye(4), H.shape),
                               atol=1e-12)


def test_rotation_angle_known_values():
    R = G.rot_y(np.array([0.0, 1e-7, 0.3, np.pi - 1e-3]))
    np.testing.assert_allclose(G.rotation_angle(R, np.eye(3)), [0.0, 1e-7, 0.3, np.pi - 1e-3],
                               rtol=1e-9, atol=1e-15)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="NaN"):
        G.state_to_pose([np.nan, 1e-7, 0.5, 0.9])
    with pytest.raises(ValueError, match="shape"):
        G.state_to_pose(np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        G.pose_to_state(np.eye(3))
    with pytest.raises(ValueError, match="NaN"):
        G.pose_to_state(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="radius"):
        G.needle_points(1.0, radius=-1.0)
    # a pose whose y axis is parallel to the needle plane has no grasped point
    H = np.eye(4)
    H[:3, 3] = [0.0, 0.0, 3e-3]
    with pytest.raises(ValueError, match="parallel"):
        G.pose_to_state(H)
    # one bad pose in a batch is reported too, not turned into NaN
    good = G.state_to_pose(G.DEFAULT_BOX.sample(np.random.default_rng(0), 3))
    batch = np.concatenate([good, H[None]], axis=0)
    with pytest.raises(ValueError):
        G.pose_to_state(batch)


def test_project_to_so3():
    from scipy.spatial.transform import Rotation

    R = Rotation.random(20, random_state=2).as_matrix()
    np.testing.assert_allclose(G.project_to_so3(R), R, atol=1e-12)      # rotations are fixed
    P = G.project_to_so3(-np.eye(3))                                      # a reflection input
    np.testing.assert_allclose(np.linalg.det(P), 1.0, atol=1e-12)
    # the chordal mean of rotations about one axis is the rotation by the mean angle
    mean = np.mean(G.rot_y(np.array([0.1, 0.3])), axis=0)
    np.testing.assert_allclose(G.project_to_so3(mean), G.rot_y(0.2), atol=1e-12)


def test_log_and_exp_so3_known_values_and_round_trips():
    """Rotation vectors of known rotations (a quarter turn about z, a half turn about x, the
    identity), and round trips at every angle: tiny ones, ordinary ones and close to pi (where
    the axis comes from the matrix's symmetric part)."""
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(G.log_so3(Rz), [0.0, 0.0, np.pi / 2], atol=1e-15)
    Rx = np.diag([1.0, -1.0, -1.0])
    assert abs(abs(G.log_so3(Rx)[0]) - np.pi) < 1e-15
    np.testing.assert_array_equal(G.log_so3(np.eye(3)), np.zeros(3))
    np.testing.assert_allclose(G.exp_so3([0.0, 0.0, np.pi / 2]), Rz, atol=1e-15)
    np.testing.assert_array_equal(G.exp_so3(np.zeros(3)), np.eye(3))
    rng = np.random.default_rng(3)
    for angle in (1e-12, 1e-7, 1e-3, 0.5, 2.0, np.pi - 1e-4, np.pi - 1e-9):
        for _ in range(20):
            axis = rng.normal(size=3)
            v = angle * axis / np.linalg.norm(axis)
            R = G.exp_so3(v)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
            w = G.log_so3(R)
            assert np.linalg.norm(w) == pytest.approx(angle, rel=1e-9, abs=1e-15)
            np.testing.assert_allclose(G.exp_so3(w), R, atol=1e-14)
            if angle < 3.0:                # away from pi the vector itself comes back
                np.testing.assert_allclose(w, v, rtol=1e-9, atol=1e-15)
            # the geodesic angle agrees with the trace formula used elsewhere
            assert G.rotation_angle(R, np.eye(3)) == pytest.approx(angle, rel=1e-9, abs=1e-15)
