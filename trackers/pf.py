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
    plane normal and the in-plane orientation at once. That fit is then refined to the pose
    whose projected keypoints fit the detected pixels best (``init_fit: reprojection``, the
    default; :func:`refine_reprojection`): triangulation divides by each point's noisy
    disparity, which leaves the rigid fit alone behind the needle and wide along the line of
    sight (``init_fit: kabsch`` keeps it). Needs 3 matched points; otherwise (or if the fit
    lands behind the camera) the fallback is the detected EE pose composed with the box-centre
    grasp. Particles are drawn around it with ``init_pos_std`` / ``init_rot_std``.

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
from trackers.config import INIT_FITS, PFConfig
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


def stereo_reconstruction(m: Measurement, camera: StereoCamera, radius: float,
                          fit: str = "reprojection") -> np.ndarray | None:
    """Needle pose ``H_c_n`` (4, 4) reconstructed from one stereo frame's keypoints, or ``None``.

    The rigid (Kabsch) fit of the needle's keypoints to their triangulations, then, with
    ``fit="reprojection"``, refined to the pose whose projected keypoints lie nearest the
    detected pixels (:func:`refine_reprojection`), from that fit and from its rotation moved
    along the line of sight to where the triangulations' spread is the needle's, whichever
    ends nearer the pixels. ``None`` when fewer than 3 keypoints are
    usable in both images (or triangulate), or the fit is not in front of the camera.
    """
    if fit not in INIT_FITS:
        raise ValueError(f"stereo_reconstruction: fit must be one of {', '.join(INIT_FITS)}, "
                         f"got {fit!r}")
    both = m.visible[0] & m.visible[1]
    if both.sum() < 3:
        return None
    X, valid = camera.triangulate(np.transpose(m.keypoints[:, both], (1, 0, 2)))
    if valid.sum() < 3:
        return None
    points = geo.Needle(radius).keypoints(m.n_keypoints)
    model, data = points[both][valid], X[valid]
    R, t = kabsch(model, data)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and t[2] > camera.near + radius):
        return None
    H = geo.make_transform(R, t)
    if fit != "reprojection":
        return H
    # two starts: the rigid fit, and the same rotation moved along its line of sight until the
    # triangulated points' spread is the needle's (noisy disparities stretch it with depth)
    spread = np.sqrt(np.sum((data - data.mean(0)) ** 2) / np.sum((model - model.mean(0)) ** 2))
    starts = [H]
    if np.isfinite(spread) and spread > 0.0:
        starts.append(geo.make_transform(R, t / spread))
    fits = [refine_reprojection(S, m, camera, points) for S in starts]
    costs = [reprojection_cost(F, m, camera, points) for F in fits]
    return fits[int(np.argmin(costs))]


def _pixel_residuals(R: np.ndarray, t: np.ndarray, points: np.ndarray, camera: StereoCamera,
                     vis: np.ndarray, detected: np.ndarray) -> np.ndarray:
    """Pixel offsets (flat) of the needle keypoints ``points`` at pose ``(R, t)`` from the
    visible detections ``detected`` (``keypoints[vis]``), both images."""
    uv = np.transpose(camera.project(points @ R.T + t), (1, 0, 2))   # [camera, point, uv]
    return (uv[vis] - detected).ravel()


def reprojection_cost(H: np.ndarray, m: Measurement, camera: StereoCamera,
                      points: np.ndarray) -> float:
    """Sum of squared pixel distances (both images, visible detections) between the needle
    keypoints ``points`` (needle frame) at pose ``H`` and the frame's detections."""
    vis = np.asarray(m.visible, dtype=bool)
    r = _pixel_residuals(H[:3, :3], H[:3, 3], points, camera, vis,
                         np.asarray(m.keypoints, dtype=float)[vis])
    return float(r @ r)


REFINE_ITERATIONS = 50
"""Most Levenberg-Marquardt iterations of :func:`refine_reprojection` (it stops earlier once a
step no longer lowers the residual by a part in 10^6): from a rigid fit metres off, as noisy
disparities near zero give, 10 did not reach the needle."""


def refine_reprojection(H: np.ndarray, m: Measurement, camera: StereoCamera,
                        points: np.ndarray, iterations: int = REFINE_ITERATIONS) -> np.ndarray:
    """The pose near ``H`` whose projected needle keypoints ``points`` (``(K, 3)``, needle frame)
    fit the frame's visible detections best (least squares in pixels, both images; a point
    seen in one image counts there): the maximum-likelihood pose under white pixel noise.

    Triangulating each point first divides by its noisy disparity, so the rigid fit to the
    triangulations lies behind the needle and scatters widely along the line of sight (the
    first frames of 300 reset scenes, along the line of sight mean and std, across it rms: at
    3 px +4.5, 11.7 and 1.9 mm, refined from the better of two starts by
    :func:`stereo_reconstruction` -2.6, 4.9 and 0.43 mm; at 5 px +21.1, 72.5 and 4.9 mm against
    -4.6, 7.7 and 0.69 mm). Levenberg-Marquardt on the pose (body-frame rotation, translation),
    a forward-difference Jacobian; ``H`` is returned unchanged when no step lowers the residual
    or the result is not in front of the camera.
    """
    vis = np.asarray(m.visible, dtype=bool)
    detected = np.asarray(m.keypoints, dtype=float)[vis]
    if detected.shape[0] < 3:   # fewer than 6 residuals for 6 unknowns
        return H

    def residual(R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return _pixel_residuals(R, t, points, camera, vis, detected)

    R, t = H[:3, :3].copy(), H[:3, 3].copy()
    r = residual(R, t)
    cost = float(r @ r)
    lam, h_rot, h_pos = 1e-3, 1e-7, 1e-7
    J = np.empty((r.size, 6))
    for _ in range(iterations):
        for j in range(3):
            e = np.zeros(3)
            e[j] = h_rot
            J[:, j] = (residual(R @ geo.exp_so3(e), t) - r) / h_rot
            e[j] = h_pos
            J[:, 3 + j] = (residual(R, t + e) - r) / h_pos
        A, g = J.T @ J, J.T @ r
        try:
            step = -np.linalg.solve(A + lam * np.diag(np.diag(A)), g)
        except np.linalg.LinAlgError:
            break
        R_new, t_new = R @ geo.exp_so3(step[:3]), t + step[3:]
        r_new = residual(R_new, t_new)
        c_new = float(r_new @ r_new)
        if np.isfinite(c_new) and c_new < cost:
            done = cost - c_new <= 1e-6 * cost
            R, t, r, cost = R_new, t_new, r_new, c_new
            lam *= 0.3
            if done:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and t[2] > camera.near):
        return H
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
        H = stereo_reconstruction(m, self.camera, self.radius, self.config.init_fit)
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
