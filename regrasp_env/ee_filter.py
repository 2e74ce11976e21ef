"""Kinematic filtering of noisy end-effector detections (arms with fixed bases, exact joints).

A PSM's base (its remote centre of motion) does not move during an episode and its joints are
read exactly, so every detection ``H_c_e_det = (R_det, p_det)`` of the tool tip, together with
the forward kinematics ``fk(q) = (R_F, p_F)``, is a sample of the fixed base pose
``H_c_b = (R_b, p_b)``:

* rotation: ``R_det R_F^T`` samples ``R_b``; the estimate is the chordal mean of the samples
  (:func:`regrasp_env.geometry.project_to_so3` of their arithmetic mean), unbiased for the
  symmetric rotation noise of :class:`regrasp_env.noise.NoiseModel`;
* position: ``p_det = p_b + R_b p_F + noise``, so ``p_b = mean(p_det) - R_b mean(p_F)``.

The filtered tool-tip pose is ``(R_b R_F, p_b + R_b p_F)`` at the current joints. Its position
is ``mean(p_det) + R_b (p_F - mean(p_F))``: the mean of the position detections carried along by
the (exact) kinematic displacement since, so the rotation noise never leaks into it.

Averaging the base *transforms* instead (``mean(H_det fk(q)^-1)``) is biased: the rotation noise
swings the ~12 cm lever arm from tool tip to base, and the mean of ``R(theta) r`` is shorter than
``r`` by ``~ sigma^2 / 2`` (about 0.5 mm at 5 deg and 1.8 mm at 10 deg for this lever arm), a
bias that does not average out.
"""

from __future__ import annotations

import numpy as np

from regrasp_env import geometry as geo
from regrasp_env import kinematics as kin


class KinematicEEFilter:
    """Running estimate of ``n_arms`` fixed bases from detections and exact joints.

    Call :meth:`reset` at the start of an episode and :meth:`update` with every detection.
    """

    def __init__(self, n_arms: int = 2) -> None:
        if n_arms < 1:
            raise ValueError(f"n_arms must be >= 1, got {n_arms}")
        self.n_arms = int(n_arms)
        self.reset()

    def reset(self) -> None:
        k = self.n_arms
        self.count = 0
        self._rot_sum = np.zeros((k, 3, 3))
        self._p_det_sum = np.zeros((k, 3))
        self._p_fk_sum = np.zeros((k, 3))

    def update(self, H_det: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Add one detection per arm; return the filtered tool-tip poses ``(n_arms, 4, 4)``.

        :param H_det: detected camera-frame tool-tip poses ``(n_arms, 4, 4)``.
        :param q: the arms' joint positions ``(n_arms, 6)`` at the detection.
        """
        H_det = np.asarray(H_det, dtype=float)
        q = np.asarray(q, dtype=float)
        k = self.n_arms
        if H_det.shape != (k, 4, 4) or q.shape != (k, 6):
            raise ValueError(f"expected H_det ({k}, 4, 4) and q ({k}, 6), got {H_det.shape} and "
                             f"{q.shape}")
        if not (np.all(np.isfinite(H_det)) and np.all(np.isfinite(q))):
            raise ValueError("end-effector detections and joints must be finite")
        F = kin.fk(q)                                       # (k, 4, 4)
        self.count += 1
        self._rot_sum += H_det[:, :3, :3] @ np.swapaxes(F[:, :3, :3], -1, -2)
        self._p_det_sum += H_det[:, :3, 3]
        self._p_fk_sum += F[:, :3, 3]
        R_b = geo.project_to_so3(self._rot_sum / self.count)
        p_det = self._p_det_sum / self.count
        p_fk = self._p_fk_sum / self.count
        pos = p_det + np.einsum("kij,kj->ki", R_b, F[:, :3, 3] - p_fk)
        return geo.make_transform(R_b @ F[:, :3, :3], pos)
