"""The perception contract: what a needle tracker receives every frame and what it returns.

Pure numpy (no PyBullet), so trackers, policies and tests use it without a physics server. These
two types are the only ones that cross the boundary between the environment and a tracker:

:class:`Measurement` (one frame of what the robot perceives)
    ``ee_poses`` ``(A, 4, 4)``: the *detected* (noisy) camera-frame poses of the end-effectors
    (``A = 2`` in ``NeedleRegrasp-v0``: PSM1, PSM2; a single ``(4, 4)`` pose is accepted and
    stored as ``(1, 4, 4)``); ``keypoints`` ``(2, K, 2)``: ``[camera (0 left, 1 right), keypoint
    (0 tail .. K-1 tip), (u, v)]`` pixels, NaN/inf where missing; ``visible`` ``(2, K)``: flags
    (non-finite pixels never count as visible); ``holder``: the arm that holds the needle, whose
    detected pose :attr:`Measurement.H_c_e` is the tracker's reference.

:class:`NeedleEstimate` (a tracker's output for one frame)
    the needle pose relative to the holding end-effector ``H_e_n`` and in the camera frame
    ``H_c_n`` (``H_c_n = H_c_e @ H_e_n`` with the measurement's detected ``H_c_e``), the grasp
    state ``(alpha, w, u, v)`` when defined and its normalisation to G's unit cube, whether it is
    a feasible contact grasp, the spread of the particle set, the effective sample size, and
    flags of the filter step. The policy sees a fixed-length summary of it
    (:func:`regrasp_env.observation.estimate_block`).

:func:`check_estimate` is the environment's check of every estimate a tracker returns (a
:class:`TrackerError` naming the tracker and the frame when it is not a finite rigid pose with
finite spread: a tracker whose arithmetic broke, or one that averaged rotation matrices, would
otherwise reach the policy as NaN or a sheared "rotation").

:func:`tracking_errors` compares an estimate with the truth; its keys (:data:`ERROR_KEYS`, SI
units) are the one naming scheme of tracking errors (tables convert units at the edge).

Life cycle of a tracker (anything with these two methods, e.g. :class:`trackers.Tracker`, or the
environment's built-in oracle)::

    estimate = tracker.reset(first_measurement, rng)   # rng: numpy.random.Generator
    estimate = tracker.update(measurement)             # every later frame
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from regrasp_env import geometry as geo

ERROR_KEYS: tuple[str, ...] = ("pos_m", "rot_rad", "rel_pos_m", "rel_rot_rad")
"""Keys of :func:`tracking_errors`: needle position / orientation error in the camera frame
(paper Eq. (20)), and of the needle pose relative to the holding end-effector."""


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Measurement:
    """One frame of perception (see the module docstring for the shapes). Arrays are copied and
    made read-only; ``visible`` defaults to "every finite keypoint".

    :raises ValueError: shapes that do not fit, non-finite poses or poses that are not rigid
        transforms (within :data:`RIGID_TOL`), ``visible`` values other than booleans or 0 / 1,
        a holder out of range.
    """

    ee_poses: np.ndarray
    keypoints: np.ndarray
    visible: np.ndarray = None  # type: ignore[assignment]  # None: every finite keypoint
    holder: int = 0

    def __post_init__(self) -> None:
        H = np.array(self.ee_poses, dtype=float)
        if H.shape == (4, 4):
            H = H[None]
        if H.ndim != 3 or H.shape[1:] != (4, 4) or H.shape[0] < 1:
            raise ValueError(f"Measurement.ee_poses must have shape (4, 4) or (A, 4, 4), "
                             f"got {H.shape}")
        if not np.all(np.isfinite(H)):
            raise ValueError("Measurement.ee_poses contains NaN or inf")
        for k in range(H.shape[0]):
            problem = _pose_problem(H[k], f"Measurement.ee_poses[{k}]")
            if problem:   # e.g. a transposed (column-major) pose
                raise ValueError(problem)
        kp = np.array(self.keypoints, dtype=float)
        if kp.ndim != 3 or kp.shape[0] != 2 or kp.shape[2] != 2 or kp.shape[1] < 2:
            raise ValueError(f"Measurement.keypoints must have shape (2, K, 2) with K >= 2, "
                             f"got {kp.shape}")
        finite = np.isfinite(kp).all(axis=-1)
        if self.visible is None:
            vis = finite
        else:
            given = np.asarray(self.visible)
            if given.dtype != bool and not (
                    given.dtype.kind in "iuf" and np.all((given == 0) | (given == 1))):
                raise ValueError("Measurement.visible must be booleans (or 0 / 1): a detection "
                                 "is used or not; got values such as "
                                 f"{given.ravel()[:3].tolist()}")
            vis = given.astype(bool)
            if vis.shape != kp.shape[:2]:
                raise ValueError(f"Measurement.visible must have shape {kp.shape[:2]}, "
                                 f"got {vis.shape}")
            vis = vis & finite
        holder = self.holder
        if isinstance(holder, bool) or not isinstance(holder, (int, np.integer)) or not (
                0 <= holder < H.shape[0]):
            raise ValueError(f"Measurement.holder must be an arm index in [0, {H.shape[0]}), "
                             f"got {holder!r}")
        object.__setattr__(self, "ee_poses", _frozen(H))
        object.__setattr__(self, "keypoints", _frozen(kp))
        object.__setattr__(self, "visible", _frozen(vis))
        object.__setattr__(self, "holder", int(holder))

    @property
    def H_c_e(self) -> np.ndarray:
        """Detected camera-frame pose ``(4, 4)`` of the holding end-effector."""
        return self.ee_poses[self.holder]

    @property
    def n_keypoints(self) -> int:
        return int(self.keypoints.shape[1])

    @property
    def n_visible(self) -> int:
        return int(self.visible.sum())


@dataclass(frozen=True, eq=False)
class NeedleEstimate:
    """A needle estimate for one frame. Its arrays are copied and made read-only.

    :param H_e_n: needle pose relative to the (detected) holding end-effector, ``(4, 4)``.
    :param H_c_n: needle pose in the camera frame ``(4, 4)``, or ``None`` when the estimator
        does not produce one (then ``H_c_e @ H_e_n`` with the measurement's detected pose).
    :param state: grasp state ``(alpha, w, u, v)`` ``(4,)``. Constrained trackers: their
        estimate. Pose trackers: the grasp projection of the estimate (may lie outside G);
        ``None`` if undefined.
    :param state_unit: ``state`` normalised to ``[0, 1]^4`` over G, or ``None``.
    :param feasible: ``state`` in G and the pose a contact grasp (within the tracker's tolerance).
    :param pos_std: spread of the estimate: weighted RMS deviation of the particles' relative
        positions (m); 0 for the oracle.
    :param rot_std: the same for orientations (rad).
    :param state_std: weighted std ``(4,)`` of the particles' grasp states in normalised box
        units (constrained trackers), or ``None``.
    :param ess: effective sample size after this frame's update (before resampling).
    :param n_particles: number of particles or states (1 for the oracle).
    :param updated: the likelihood update was applied this frame.
    :param recovered: the tracker re-initialised because every weight underflowed.
    :param info: method-specific diagnostics (e.g. ``proposals`` of the rejection samplers,
        ``lost``).
    """

    H_e_n: np.ndarray
    H_c_n: np.ndarray | None = None
    state: np.ndarray | None = None
    state_unit: np.ndarray | None = None
    feasible: bool = True
    pos_std: float = 0.0
    rot_std: float = 0.0
    state_std: np.ndarray | None = None
    ess: float = 1.0
    n_particles: int = 1
    updated: bool = True
    recovered: bool = False
    info: dict[str, Any] = field(default_factory=dict)

    def __eq__(self, other: object) -> bool:
        """Field by field; arrays compared by value (NaN equal to NaN)."""
        if not isinstance(other, NeedleEstimate):
            return NotImplemented
        for name in self.__dataclass_fields__:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if a is None or b is None or not np.array_equal(a, b, equal_nan=True):
                    return False
            elif a != b:
                return False
        return True

    # unhashable: ``info`` is mutable
    __hash__ = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        # the arrays are the estimate's own, read-only copies: a tracker may keep working on
        # the arrays it built the estimate from (cPFrp linearises the EE-noise likelihood at
        # its last estimate), and a caller who edits an estimate in place would change them
        for name in ("H_e_n", "H_c_n", "state", "state_unit", "state_std"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _frozen(np.array(value, dtype=float)))

    @property
    def ess_fraction(self) -> float:
        """``ess / n_particles`` in ``(0, 1]``."""
        return float(self.ess) / max(int(self.n_particles), 1)

    @property
    def position(self) -> np.ndarray:
        """Needle centre in the camera frame (m); needs ``H_c_n``."""
        if self.H_c_n is None:
            raise ValueError("this estimate has no camera-frame pose (H_c_n is None)")
        return self.H_c_n[:3, 3]

    def camera_pose(self, H_c_e: np.ndarray) -> np.ndarray:
        """``H_c_n`` if the estimator gave one, else ``H_c_e @ H_e_n``."""
        return self.H_c_n if self.H_c_n is not None else H_c_e @ self.H_e_n

    def as_dict(self) -> dict[str, Any]:
        """Plain dict of every field (arrays copied; for logs and JSON via ``tolist``)."""
        out: dict[str, Any] = {}
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            out[name] = np.array(v, dtype=float) if isinstance(v, np.ndarray) else v
        out["info"] = dict(self.info)
        return out


class TrackerError(RuntimeError):
    """A tracker returned an estimate the environment cannot use (:func:`check_estimate`)."""


RIGID_TOL = 1e-6
"""Largest deviation of a pose's rotation block from orthonormality (``|R^T R - I|``, max
entry) and of its last row from ``(0, 0, 0, 1)`` that :class:`Measurement` (its EE poses) and
:func:`check_estimate` (an estimate's poses) accept: float
round-off of composed rigid transforms is ~1e-15; a weighted mean of rotation matrices (a
classic averaging slip) is off by 1e-3 or more."""


def _pose_problem(H: Any, name: str) -> str | None:
    try:
        H = np.asarray(H, dtype=float)
    except (TypeError, ValueError):
        return f"{name} is not numeric"
    if H.shape != (4, 4):
        return f"{name} has shape {H.shape}, not (4, 4)"
    if not np.isfinite(H).all():
        return f"{name} contains NaN or inf"
    R = H[:3, :3]
    off = max(float(np.abs(R.T @ R - np.eye(3)).max()),
              float(np.abs(H[3] - (0.0, 0.0, 0.0, 1.0)).max()))
    if off > RIGID_TOL or np.linalg.det(R) < 0.0:
        return f"{name} is not a rigid transform (off by {off:.2g}; a rotation block must be " \
               f"orthonormal with determinant +1)"
    return None


def check_estimate(estimate: Any, tracker: str, frame: int) -> NeedleEstimate:
    """Return ``estimate`` if the environment can use it, else raise :class:`TrackerError`.

    Usable: a :class:`NeedleEstimate` whose ``H_e_n`` (and ``H_c_n`` unless ``None``) is a
    finite rigid transform (within :data:`RIGID_TOL`) and whose ``pos_std``, ``rot_std``,
    ``ess`` and ``state_unit`` (unless ``None``) are finite.

    :param estimate: what the tracker's ``reset`` or ``update`` returned.
    :param tracker: the tracker's name, for the message.
    :param frame: 0 for ``reset``, else the step of the episode.
    :raises TrackerError: one line naming the tracker, the frame and every problem found.
    """
    where = f"tracker {tracker!r} at {'reset' if frame == 0 else f'step {frame}'}"
    if not isinstance(estimate, NeedleEstimate):
        raise TrackerError(f"{where} returned {type(estimate).__name__}, not a "
                           f"regrasp_env.perception.NeedleEstimate")
    problems = [_pose_problem(estimate.H_e_n, "H_e_n")]
    if estimate.H_c_n is not None:
        problems.append(_pose_problem(estimate.H_c_n, "H_c_n"))
    for name in ("pos_std", "rot_std", "ess", "state_unit"):
        value = getattr(estimate, name)
        if value is None and name == "state_unit":
            continue
        try:
            finite = bool(np.isfinite(np.asarray(value, dtype=float)).all())
        except (TypeError, ValueError):
            finite = False
        if not finite:
            problems.append(f"{name} is not finite ({value!r})")
    found = [p for p in problems if p]
    if found:
        raise TrackerError(f"{where} returned an unusable estimate: {'; '.join(found)}")
    return estimate


class Estimator(Protocol):
    """Anything that turns measurements into needle estimates (a tracker, the oracle)."""

    def reset(self, measurement: Measurement, rng: np.random.Generator) -> NeedleEstimate: ...

    def update(self, measurement: Measurement) -> NeedleEstimate: ...


def tracking_errors(estimate: NeedleEstimate, H_c_n_true: np.ndarray, H_e_n_true: np.ndarray,
                    H_c_e: np.ndarray | None = None) -> dict[str, float]:
    """Errors of ``estimate`` against the truth (keys :data:`ERROR_KEYS`, m and rad).

    :param H_c_n_true: true needle pose in the camera frame.
    :param H_e_n_true: true needle pose relative to the holding end-effector.
    :param H_c_e: the detected holding pose, used when the estimate has no ``H_c_n``.
    """
    if estimate.H_c_n is None and H_c_e is None:
        raise ValueError("the estimate has no H_c_n: pass the detected holding pose H_c_e")
    H_c_n = estimate.H_c_n if estimate.H_c_n is not None else H_c_e @ estimate.H_e_n
    return {
        "pos_m": float(np.linalg.norm(H_c_n[:3, 3] - H_c_n_true[:3, 3])),
        "rot_rad": float(geo.rotation_angle(H_c_n[:3, :3], H_c_n_true[:3, :3])),
        "rel_pos_m": float(np.linalg.norm(estimate.H_e_n[:3, 3] - H_e_n_true[:3, 3])),
        "rel_rot_rad": float(geo.rotation_angle(estimate.H_e_n[:3, :3], H_e_n_true[:3, :3])),
    }
