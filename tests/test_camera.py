import numpy as np
import pytest

from regrasp_env.camera import StereoCamera


def test_defaults_documented():
    cam = StereoCamera()
    assert (cam.width, cam.height) == (256, 256)
    assert cam.cx == 128.0 and cam.cy == 128.0
    assert cam.baseline == pytest.approx(5e-3)


def test_projection_hand_computed():
    cam = StereoCamera(focal_px=400.0, baseline=0.005)
    X = np.array([[0.01, -0.02, 0.1], [0.0, 0.0, 0.08]])
    uv = cam.project(X)
    # left: u = 400*0.01/0.1 + 128 = 168, v = 400*(-0.02)/0.1 + 128 = 48
    # right: x_r = 0.005 -> u = 400*0.005/0.1 + 128 = 148
    np.testing.assert_allclose(uv[0], [[168.0, 48.0], [148.0, 48.0]])
    np.testing.assert_allclose(uv[1], [[128.0, 128.0], [128.0 - 400 * 0.005 / 0.08, 128.0]])
    # the same through the projection matrices
    P = cam.projection_matrices()
    Xh = np.c_[X, np.ones(2)]
    for i in range(2):
        x = Xh @ P[i].T
        np.testing.assert_allclose(x[:, :2] / x[:, 2:], uv[:, i])


def test_triangulate_inverts_project():
    cam = StereoCamera()
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-0.02, 0.02, (1000, 2)), rng.uniform(0.05, 0.2, 1000)]
    Y, valid = cam.triangulate(cam.project(X))
    assert valid.all()
    np.testing.assert_allclose(Y, X, atol=1e-12)


def test_triangulate_invalid_pairs():
    cam = StereoCamera()
    uv = np.array([[[100.0, 100.0], [110.0, 100.0]],  # negative disparity
                   [[np.nan, 100.0], [90.0, 100.0]],
                   [[100.0, 100.0], [90.0, 100.0]]])
    Y, valid = cam.triangulate(uv)
    assert valid.tolist() == [False, False, True]
    assert np.isnan(Y[:2]).all() and np.isfinite(Y[2]).all()


def test_visibility_edges():
    cam = StereoCamera()
    f, b = cam.focal_px, cam.baseline
    z = 0.1
    # u = f x / z + 128 hits the edges at x = (0 - 128) z / f and (256 - 128) z / f
    x_left_edge = -128 * z / f
    x_right_edge = 128 * z / f
    X = np.array([
        [0.0, 0.0, z],                      # centre: both visible
        [0.0, 0.0, -z],                     # behind: neither
        [x_left_edge, 0.0, z],              # u_l = 0 exactly: visible in left; right sees u < 0
        [x_right_edge, 0.0, z],             # u_l = 256: outside left; right sees 256 - f b / z
        [0.0, 128 * z / f, z],              # v = 256: outside both
        [0.0, 0.0, 0.5 * cam.near],         # in front but before near plane
    ])
    vis = cam.visible(X)
    assert vis.tolist() == [[True, True], [False, False], [True, False], [False, True],
                            [False, False], [False, False]]
    assert np.isfinite(cam.project(X)).all()
    uv2, vis2 = cam.project_with_visibility(X)
    np.testing.assert_array_equal(vis2, vis)
    del b


def test_batched_shapes():
    cam = StereoCamera()
    X = np.zeros((4, 7, 3)) + [0, 0, 0.1]
    assert cam.project(X).shape == (4, 7, 2, 2)
    assert cam.visible(X).shape == (4, 7, 2)


def test_invalid_camera_parameters():
    with pytest.raises(ValueError, match="focal_px"):
        StereoCamera(focal_px=-1.0)
    with pytest.raises(ValueError, match="width"):
        StereoCamera(width=0)
    with pytest.raises(ValueError, match="shape"):
        StereoCamera().project(np.zeros(2))


def test_field_of_view_and_focal_length_fix_each_other():
    cam = StereoCamera()
    # default: f = 450 px over 256 px -> 2 atan(128 / 450) = 31.76 deg (the docstring's 31.7)
    assert cam.fov_deg == pytest.approx(np.degrees(2 * np.arctan(128 / 450)))
    assert cam.fov_deg == pytest.approx(31.76, abs=0.01)
    wide = StereoCamera.from_fov(90.0)  # tan(45 deg) = 1: f = W / 2
    assert wide.focal_px == pytest.approx(128.0) and wide.fov_deg == pytest.approx(90.0)
    assert StereoCamera.from_fov(cam.fov_deg) == cam  # round trip to the default camera
    w512 = StereoCamera.from_fov(60.0, width=512, height=384)
    assert w512.focal_px == pytest.approx(256 / np.tan(np.radians(30)))
    assert (w512.cx, w512.cy) == (256.0, 192.0)
    # a point at the edge of the field of view projects to the image border
    x = 0.1 * np.tan(np.radians(30))
    assert w512.project([x, 0.0, 0.1])[0, 0] == pytest.approx(512.0)


def test_camera_from_a_mapping_takes_a_field_of_view():
    cam = StereoCamera.from_dict({"fov_deg": 65.0, "baseline": 4e-3})
    assert cam.fov_deg == pytest.approx(65.0) and cam.baseline == 4e-3
    assert StereoCamera.from_dict(StereoCamera().as_dict()) == StereoCamera()
    with pytest.raises(ValueError, match="not both"):
        StereoCamera.from_dict({"fov_deg": 65.0, "focal_px": 300.0})
    with pytest.raises(ValueError, match="field of view"):
        StereoCamera.from_fov(180.0)
    with pytest.raises(ValueError, match="zoom"):
        StereoCamera.from_dict({"zoom": 2.0})
