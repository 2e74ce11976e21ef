import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrasp_env.geometry import make_transform, rotation_angle
from regrasp_env.noise import NoiseModel

N = 20_000


def _std_tolerance(sigma, n):
    # the sample std of n Gaussians has standard error sigma / sqrt(2 (n - 1)); allow 5 of them
    return 5 * sigma / math.sqrt(2 * (n - 1))


def test_keypoint_noise_std():
    model = NoiseModel(keypoint_px=3.0)
    uv = np.zeros((N, 2, 2))
    noisy = model.keypoints(uv, np.random.default_rng(0))
    for axis in range(2):
        for cam in range(2):
            x = noisy[:, cam, axis]
            assert abs(x.std() - 3.0) < _std_tolerance(3.0, N)
            assert abs(x.mean()) < 5 * 3.0 / math.sqrt(N)
    # independent between the two images and the two coordinates
    c = np.corrcoef(noisy.reshape(N, 4).T)
    assert np.abs(c - np.eye(4)).max() < 5 / math.sqrt(N)


def test_ee_noise_std_and_axis():
    sigma_p, sigma_o = 2e-3, math.radians(10)
    model = NoiseModel(ee_pos_m=sigma_p, ee_rot_rad=sigma_o)
    R = Rotation.random(N, random_state=3).as_matrix()
    t = np.random.default_rng(1).normal(0, 0.05, (N, 3))
    H = make_transform(R, t)
    noisy = model.ee_pose(H, np.random.default_rng(2))
    dp = noisy[:, :3, 3] - t
    assert np.all(np.abs(dp.std(0) - sigma_p) < _std_tolerance(sigma_p, N))
    # the EE's own y axis is untouched by the orientation noise
    np.testing.assert_allclose(noisy[:, :3, 1], R[:, :, 1], atol=1e-12)
    # rotation is about the local y axis: R^T R_noisy = Rot_y(theta)
    rel = np.swapaxes(R, 1, 2) @ noisy[:, :3, :3]
    theta = np.arctan2(rel[:, 0, 2], rel[:, 0, 0])
    assert abs(theta.std() - sigma_o) < _std_tolerance(sigma_o, N)
    np.testing.assert_allclose(rotation_angle(noisy[:, :3, :3], R), np.abs(theta), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(noisy[:, :3, :3]), 1.0, atol=1e-12)


def test_zero_noise_is_exact():
    model = NoiseModel()
    H = make_transform(Rotation.random(5, random_state=0).as_matrix(), np.ones((5, 3)))
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    np.testing.assert_array_equal(model.ee_pose(H, rng), H)
    uv = np.random.default_rng(1).uniform(0, 256, (5, 2, 2))
    np.testing.assert_array_equal(model.keypoints(uv, rng), uv)
    assert rng.bit_generator.state == state  # zero noise draws nothing


def test_same_seed_same_noise():
    model = NoiseModel(1.0, 1e-3, 0.1)
    H = np.broadcast_to(np.eye(4), (3, 4, 4))
    a = model.ee_pose(H, np.random.default_rng(5))
    b = model.ee_pose(H, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("field", ["keypoint_px", "ee_pos_m", "ee_rot_rad"])
@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), "x"])
def test_invalid_parameters_name_the_field(field, bad):
    with pytest.raises(ValueError, match=field):
        NoiseModel(**{field: bad})
