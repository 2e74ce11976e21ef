"""Kinematic filtering of end-effector detections: exactness without noise, no leak of rotation
noise into positions, 1/sqrt(n) convergence, moving arms, bad input."""

import numpy as np
import pytest

from regrasp_env import geometry as geo
from regrasp_env import kinematics as kin
from regrasp_env.ee_filter import KinematicEEFilter
from regrasp_env.noise import NoiseModel

Q = np.array([[0.3, -0.2, 0.12, 0.5, 0.4, -0.3], [-0.25, 0.1, 0.14, -0.4, 0.2, 0.3]])


def _bases():
    rng = np.random.default_rng(1)
    B = np.stack([geo.make_transform(geo.project_to_so3(np.eye(3) + 0.3 * rng.normal(size=(3, 3))),
                                     rng.normal(0, 0.05, 3)) for _ in range(2)])
    return B


def test_noise_free_detections_are_returned_unchanged():
    B, f = _bases(), KinematicEEFilter(2)
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = Q + rng.normal(0, 0.05, Q.shape)
        H = B @ kin.fk(q)
        np.testing.assert_allclose(f.update(H, q), H, atol=1e-12)


def test_rotation_noise_does_not_leak_into_positions():
    """Rotation-only noise about the tip's y axis and arms at rest: the filtered positions are
    the exact ones (a transform average would shorten the ~12 cm tip-to-base lever arm by
    ~sigma^2 / 2, 1.8 mm at 10 deg). Moving arms: the position error is at most the base
    rotation error times the kinematic displacement from the mean tip position."""
    B = _bases()
    noise = NoiseModel(ee_rot_rad=np.radians(10))
    rng = np.random.default_rng(2)
    for moving in (False, True):
        f = KinematicEEFilter(2)
        p_fk = []
        for _ in range(200):
            q = Q + (rng.normal(0, 0.05, Q.shape) if moving else 0.0)
            F = kin.fk(q)
            H = B @ F
            p_fk.append(F[:, :3, 3])
            out = f.update(noise.ee_pose(H, rng), q)
        rot_err = geo.rotation_angle(out[:, :3, :3], H[:, :3, :3])
        assert np.all(np.degrees(rot_err) < 3 * 10 / np.sqrt(200))
        pos_err = np.linalg.norm(out[:, :3, 3] - H[:, :3, 3], axis=-1)
        if not moving:
            assert np.all(pos_err < 1e-12)
        else:
            lever = np.linalg.norm(F[:, :3, 3] - np.mean(p_fk, axis=0), axis=-1)
            assert np.all(pos_err <= rot_err * lever + 1e-12)


@pytest.mark.slow
def test_error_shrinks_like_one_over_sqrt_n():
    """Position noise 1 mm per axis: after n detections of a moving arm the filtered position
    error has the standard deviation of an n-sample mean."""
    B = _bases()
    noise = NoiseModel(ee_pos_m=1e-3, ee_rot_rad=np.radians(5))
    rng = np.random.default_rng(3)
    n, trials = 25, 200
    errs = []
    for _ in range(trials):
        f = KinematicEEFilter(2)
        q = Q.copy()
        for _ in range(n):
            q = q + rng.normal(0, 0.01, Q.shape)
            H = B @ kin.fk(q)
            out = f.update(noise.ee_pose(H, rng), q)
        errs.append(out[:, :3, 3] - H[:, :3, 3])
    std = np.std(np.concatenate(errs), axis=0)       # per axis, both arms
    # the position mean alone gives 1 mm / 5 = 0.2 mm; the rotation estimate's error moves it
    # only through the kinematic displacement since the first steps (small here)
    assert np.all(std > 0.15e-3) and np.all(std < 0.3e-3)


def test_bad_input_is_refused():
    f = KinematicEEFilter(2)
    H = kin.fk(Q)
    with pytest.raises(ValueError, match="expected"):
        f.update(H[:1], Q)
    bad = H.copy()
    bad[0, 0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        f.update(bad, Q)
    assert f.count == 0, "a refused detection is not counted"
    with pytest.raises(ValueError, match="n_arms"):
        KinematicEEFilter(0)
