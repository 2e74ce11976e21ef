"""The unconstrained pose-state particle filter (PF), the paper's baseline (Sec. III-A, item 1).

State
    ``N`` needle poses in the camera frame, stored as ``(3, 4, N)`` axes (positions ``F[:, 3]``
    and rotations ``F[:, :3]``, see :mod:`trackers.poses`).

Motion model
    The needle moves with the holding EE: every particle is composed with the *detected* EE motion
    since the previous frame, ``M = H_c_e(t) H_c_e(t-1)^-1``, then perturbed: position
    ``+ N(0, motion_pos_std^2 I)``, rotation ``R <- R exp([omega]x)`` with
    ``omega ~ N(0, motion_rot_std^2 I)`` (body frame, about the needle centre). With noisy EE
    detections ``M`` carries the detection noise of two frames; this is the paper's setting
    ("the needle motions are set to be the same as that of the end-effector").

Initialisation: stereo reconstruction (:func:`stereo_reconstruction`)
    Keypoints seen in both images are triangulated; their needle-frame positions are known from
    the needle frame's definition (keypoint ``k`` at angle ``g_k`` from the tail ``3pi/2`` to the
    tip ``pi/2``, point ``r [cos g_k, sin g_k, 0]``: the middle keypoint ``g = pi`` is at
    ``-r x_n``, the tip at ``+r y_n``, the tail at ``-r y_n``), so the pose is the least-squares
    rigid fit (Kabsch) of the model points to the triangulated ones: it fixes the centre, the
    plane normal and the in-plane orientation at once. Needs 3 matched points; otherwise (or if
    the fit lands behind the camera) the fallback is the detected EE pose composed with the
    box-centre grasp. Particles are drawn around it with ``init_pos_std`` / ``init_rot_std``.

Update / resampling / output
    Points-to-ellipse log-likelihood; resampling (``resampling`` scheme) when
    ``N_eff < resample_threshold * N``; output = weighted mean pose (mean centre, chordal mean
    rotation by SVD projection). The output need not be a feasible grasp; its projection
    ``pose_to_state`` and the ``feasible`` flag are reported.

Recovery: particles are redrawn with the ``init_*`` spreads around the last estimate carried
along with the EE (``H_c_e(t) H_e_n(t-1)``).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from regrasp_env import geometry as geo
from regrasp_env.camera import StereoCamera
from regrasp_env.perception import Measurement, NeedleEstimate
from trackers import kernels
from trackers.config import PFConfig
from trackers.filtering import FilterTracker
from trackers.poses import (
    _COSC_ARRAY,
    _SINC_ARRAY,
    kabsch,
    matrices_to_axes,
    rotate_body,
    take_particles,
    transform_axes,
    weighted_mean_pose,
)
from trackers.registry import register_tracker


def stereo_reconstruction(m: Measurement, camera: StereoCamera,
                          radius: float) -> np.ndarray | None:
    """Needle pose ``H_c_n`` (4, 4) fitted to the triangulated keypoints, or ``None``.

    ``None`` when fewer than 3 keypoints are usable in both images (or triangulate), or the fit
    is not in front of the camera.
    """
    both = m.visible[0] & m.visible[1]
    if both.sum() < 3:
        return None
    X, valid = camera.triangulate(np.transpose(m.keypoints[:, both], (1, 0, 2)))
    if valid.sum() < 3:
        return None
    model = geo.Needle(radius).keypoints(m.n_keypoints)[both][valid]
    R, t = kabsch(model, X[valid])
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and t[2] > camera.near + radius):
        return None
    return geo.make_transform(R, t)


def sample_poses_around(H: np.ndarray, n: int, pos_std: float, rot_std: float,
                        rng: np.random.Generator) -> np.ndarray:
    """``n`` poses ``(3, 4, n)`` around ``H``: centre ``+ N(0, pos_std^2 I)``, rotation
    ``R exp([omega]x)``, ``omega ~ N(0, rot_std^2 I)``."""
    F = np.repeat(matrices_to_axes(H), n, axis=2)
    perturb_poses(F, pos_std, rot_std, rng)
    return F


def perturb_poses(F: np.ndarray, pos_std: float, rot_std: float,
                  rng: np.random.Generator) -> np.ndarray:
    """Add position and body-frame rotation noise to ``(3, 4, N)`` poses in place."""
    n = F.shape[-1]
    if kernels.ENABLED and F.flags.c_contiguous and F.dtype == np.float64:
        return kernels.perturb_poses_kernel(F, pos_std, rot_std, rng, _SINC_ARRAY, _COSC_ARRAY)
    if pos_std > 0.0:
        F[:, 3] += rng.normal(0.0, pos_std, size=(3, n))
    if rot_std > 0.0:
        rotate_body(F, rng.normal(0.0, rot_std, size=(3, n)))
    return F


@register_tracker
class PF(FilterTracker):
    """Unconstrained pose-state particle filter (module docstring)."""

    name: ClassVar[str] = "pf"
    config_class = PFConfig
    config: PFConfig

    # ---------------------------------------------------------------------- hooks
    def _init_centre(self, m: Measurement, recovery: bool, info: dict[str, Any]) -> np.ndarray:
        """Centre pose ``H_c_n`` of the initial distribution."""
        if recovery and self._last is not None:
            info["init"] = "last_estimate"
            return m.H_c_e @ self._last.H_e_n
        H = stereo_reconstruction(m, self.camera, self.radius)
        if H is not None:
            info["init"] = "stereo"
            return H
        info["init"] = "box_centre"
        return m.H_c_e @ self.box.centre_needle_pose(self.radius)

    def _initialise(self, m: Measurement, recovery: bool, info: dict[str, Any]) -> None:
        H = self._init_centre(m, recovery, info)
        self._F = sample_poses_around(H, self.n_particles, self.config.init_pos_std,
                                      self.config.init_rot_std, self.rng)

    def _predict(self, m: Measurement, info: dict[str, Any]) -> None:
        motion = m.H_c_e @ geo.invert_transform(self._prev_H_c_e)
        cfg = self.config
        if kernels.ENABLED and self._F.flags.c_contiguous and self._F.dtype == np.float64:
            kernels.move_and_perturb_poses_kernel(self._F, motion, cfg.motion_pos_std,
                                                  cfg.motion_rot_std, self.rng, _SINC_ARRAY,
                                                  _COSC_ARRAY)
            return
        transform_axes(motion, self._F, out=self._F)
        perturb_poses(self._F, cfg.motion_pos_std, cfg.motion_rot_std, self.rng)

    def _camera_axes(self, m: Measurement) -> np.ndarray:
        return self._F

    def _apply_resample(self, idx: np.ndarray) -> None:
        # into the spare buffer of the same shape (two buffers taking turns: no new 200 kB
        # array, often page-faulted in afresh, per resampling)
        spare = getattr(self, "_F_spare", None)
        if (spare is None or spare.shape != (3, 4, idx.size) or spare is self._F
                or not self._F.flags.c_contiguous):
            self._F_spare = self._F if self._F.shape == (3, 4, idx.size) else None
            self._F = take_particles(self._F, idx)
            return
        if kernels.ENABLED:
            kernels.take_axes_kernel(self._F, idx, spare)
        else:
            np.take(self._F, idx, axis=2, out=spare)
        self._F, self._F_spare = spare, self._F

    def _output(self, m: Measurement, w: np.ndarray, ess: float, updated: bool,
                recovered: bool, info: dict[str, Any]) -> NeedleEstimate:
        if self._spread_in_camera_frame and kernels.ENABLED and self._F.flags.c_contiguous:
            # one pass; the spread about the estimate is the same in {c} as in {e} (one rigid
            # motion moves all of them): no need for the particles in {e}
            cfg = self.config
            H_e_n, H_c_n, state, feasible, pos_std, rot_std, pos_err, rot_err = \
                kernels.pf_estimate_kernel(self._F, w, m.H_c_e, self.radius, self.box,
                                           cfg.feasible_pos_tol, cfg.feasible_rot_tol)
            info["pos_residual_m"] = pos_err
            info["rot_residual_rad"] = rot_err
            return self._estimate(m, H_e_n, w, ess, updated, recovered, info, state=state,
                                  state_unit=self._state_unit(state), feasible=feasible,
                                  pos_std=pos_std, rot_std=rot_std, H_c_n=H_c_n)
        R, t = weighted_mean_pose(self._F, w)
        H_c_n = geo.make_transform(R, t)
        H_e_n = geo.invert_transform(m.H_c_e) @ H_c_n
        F_e = transform_axes(geo.invert_transform(m.H_c_e), self._F)  # particles in {e}
        return self._estimate_from_relative(m, H_e_n, F_e, w, ess, updated, recovered, info,
                                            state_std=self._state_std(F_e, w))

    _spread_in_camera_frame: ClassVar[bool] = True
    """Whether the output needs nothing of the particles in {e} but their spread (the PF; the
    constrained pose trackers also report the spread of the grasp states)."""

    def _state_std(self, F_e: np.ndarray, w: np.ndarray) -> np.ndarray | None:
        """Spread of the grasp state (constrained subclasses); the PF reports none."""
        return None

    @property
    def poses(self) -> np.ndarray:
        """Current particle poses ``(3, 4, N)`` in the camera frame (a copy)."""
        return self._F.copy()
