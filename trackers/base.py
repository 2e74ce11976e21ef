"""The one interface of all needle trackers: measurements in, estimates out.

A tracker is a recursive Bayesian filter over the pose of a needle held by one end-effector (EE)
(paper Sec. II-C, Algorithm 1). Each frame it receives a :class:`Measurement`:

* ``H_c_e`` (4, 4): the *detected* (noisy) camera-frame pose of the holding EE;
* ``keypoints`` (2, K, 2): ``[camera (0 left, 1 right), keypoint (0 tail .. K-1 tip), (u, v)]``
  pixels, NaN/inf where missing;
* ``visible`` (2, K): visibility flags (non-finite pixels count as not visible),

and returns an :class:`Estimate`. Life cycle::

    tracker = make_tracker("cpfrp", camera=camera, radius=radius, box=box)
    est = tracker.reset(first_measurement, rng)   # initialise + weigh with the first frame
    est = tracker.update(measurement)             # predict, weigh, resample, output

All randomness comes from the ``numpy.random.Generator`` given to :meth:`Tracker.reset` (the
environment derives it from ``env.np_random``); nothing touches numpy's global RNG.

The estimate's :meth:`Estimate.as_vector` is the fixed-length, never-NaN summary that the
environment puts into the policy observation (layout in :data:`ESTIMATE_VECTOR_FIELDS`).

The registry :func:`make_tracker` builds any of :data:`TRACKERS` from a name, a dict, a config
object or a YAML path (see :mod:`trackers.config`).
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from regrasp_env.camera import StereoCamera
from regrasp_env.geometry import DEFAULT_BOX, DEFAULT_NEEDLE_RADIUS, GraspBox
from trackers.config import METHODS, TrackerConfig, load_config

TRACKERS: tuple[str, ...] = METHODS
"""Registered tracker names: ``('pf', 'cpfrp', 'chfrp', 'cpfrj', 'chfrj')``."""

ESTIMATE_VECTOR_FIELDS: tuple[str, ...] = (
    "pos_x", "pos_y", "pos_z",  # needle centre in the EE frame (m): H_e_n[:3, 3]
    "r1_x", "r1_y", "r1_z", "r2_x", "r2_y", "r2_z",  # first two columns of R_e_n (6-D rotation)
    "alpha_unit", "w_unit", "u_unit", "v_unit",  # grasp state normalised to [0, 1]^4 in G
    "pos_std_m", "rot_std_rad",  # spread of the particle set
    "ess_fraction",  # N_eff / N
    "valid",  # 1.0 if the estimate is a feasible grasp (state defined, in G, in contact)
)
"""Layout of :meth:`Estimate.as_vector`."""

ESTIMATE_VECTOR_SIZE = len(ESTIMATE_VECTOR_FIELDS)


def _transform(H: Any, name: str) -> np.ndarray:
    arr = np.array(H, dtype=float)
    if arr.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


@dataclass(frozen=True)
class Measurement:
    """One frame of tracker input (see the module docstring for the shapes).

    ``visible`` defaults to "every finite keypoint". Arrays are copied and made read-only.
    """

    H_c_e: np.ndarray
    keypoints: np.ndarray
    visible: np.ndarray | None = None

    def __post_init__(self) -> None:
        H = _transform(self.H_c_e, "Measurement.H_c_e")
        kp = np.array(self.keypoints, dtype=float)
        if kp.ndim != 3 or kp.shape[0] != 2 or kp.shape[2] != 2 or kp.shape[1] < 2:
            raise ValueError(f"Measurement.keypoints must have shape (2, K, 2) with K >= 2, "
                             f"got {kp.shape}")
        finite = np.isfinite(kp).all(axis=-1)
        if self.visible is None:
            vis = finite
        else:
            vis = np.array(self.visible, dtype=bool)
            if vis.shape != kp.shape[:2]:
                raise ValueError(f"Measurement.visible must have shape {kp.shape[:2]}, "
                                 f"got {vis.shape}")
            vis = vis & finite
        for name, arr in (("H_c_e", H), ("keypoints", kp), ("visible", vis)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_keypoints(self) -> int:
        return int(self.keypoints.shape[1])

    @property
    def n_visible(self) -> int:
        return int(self.visible.sum())


@dataclass
class Estimate:
    """A tracker's output for one frame.

    :param H_c_n: needle pose in the camera frame (4, 4).
    :param H_e_n: needle pose relative to the (detected) holding EE (4, 4);
        ``H_c_n = H_c_e @ H_e_n`` with the measurement's ``H_c_e``.
    :param state: grasp state ``(alpha, w, u, v)`` (4,). Constrained trackers: their estimate.
        Pose trackers: ``pose_to_state`` of the estimate (may lie outside G), ``None`` if
        undefined.
    :param state_unit: ``state`` normalised to ``[0, 1]^4`` over G and clipped; ``None`` if
        ``state`` is.
    :param feasible: state in G and the pose a contact grasp within the config's tolerance.
    :param spread: ``pos_std_m`` and ``rot_std_rad`` (weighted RMS deviation of the particles'
        relative poses from the estimate) and, for the constrained trackers, ``state_std`` (4,):
        the weighted std of the particles' grasp states (cPFrj, cHFrj: of their projections) in
        normalised box units.
    :param ess: effective sample size after this frame's update (before resampling).
    :param n_particles: number of particles or states.
    :param updated: the likelihood update was applied this frame.
    :param recovered: the tracker re-initialised because all weights underflowed.
    :param info: method-specific diagnostics (e.g. ``proposals`` of the rejection samplers).
    """

    H_c_n: np.ndarray
    H_e_n: np.ndarray
    state: np.ndarray | None
    state_unit: np.ndarray | None
    feasible: bool
    spread: dict[str, Any]
    ess: float
    n_particles: int
    updated: bool
    recovered: bool
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def position(self) -> np.ndarray:
        """Needle centre in the camera frame (m)."""
        return self.H_c_n[:3, 3]

    def as_vector(self) -> np.ndarray:
        """Fixed-length float vector (:data:`ESTIMATE_VECTOR_FIELDS`); never NaN.

        Layout: needle position relative to the EE (3, m); the first two columns of the needle
        rotation relative to the EE (6); the grasp state normalised to ``[0, 1]^4`` in G (4; PF's
        projected state clipped, 0.5 when undefined); ``pos_std_m``; ``rot_std_rad``;
        ``ess / N``; valid flag (1.0 when ``feasible``).
        """
        v = np.empty(ESTIMATE_VECTOR_SIZE)
        v[0:3] = self.H_e_n[:3, 3]
        v[3:6] = self.H_e_n[:3, 0]
        v[6:9] = self.H_e_n[:3, 1]
        v[9:13] = 0.5 if self.state_unit is None else np.clip(self.state_unit, 0.0, 1.0)
        v[13] = self.spread.get("pos_std_m", 0.0)
        v[14] = self.spread.get("rot_std_rad", 0.0)
        v[15] = self.ess / max(self.n_particles, 1)
        v[16] = 1.0 if (self.feasible and self.state is not None) else 0.0
        return np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0)


class Tracker(ABC):
    """Abstract needle tracker. Subclasses set ``name`` and ``config_class``.

    :param config: the method's config (any form :func:`trackers.config.load_config` accepts;
        ``None`` for the defaults).
    :param camera: the stereo camera the keypoints come from.
    :param radius: needle radius (m).
    :param box: feasible grasp box G.
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type[TrackerConfig]] = TrackerConfig

    def __init__(self, config: Any = None, camera: StereoCamera | None = None,
                 radius: float = DEFAULT_NEEDLE_RADIUS, box: GraspBox = DEFAULT_BOX) -> None:
        cfg = self.config_class() if config is None else load_config(config)
        if not isinstance(cfg, self.config_class) or cfg.method != self.name:
            raise ValueError(f"{type(self).__name__} needs a '{self.name}' config, "
                             f"got method '{cfg.method}'")
        radius = float(radius)
        if not np.isfinite(radius) or radius <= 0.0:
            raise ValueError(f"needle radius must be positive and finite, got {radius}")
        if not isinstance(box, GraspBox):
            raise TypeError("box must be a regrasp_env.geometry.GraspBox")
        self.config = cfg
        self.camera = StereoCamera() if camera is None else camera
        self.radius = radius
        self.box = box

    @property
    def n_particles(self) -> int:
        return int(self.config.n_particles)

    @abstractmethod
    def reset(self, measurement: Measurement, rng: np.random.Generator) -> Estimate:
        """Initialise from the first frame (and weigh with it); keep ``rng`` for later steps."""

    @abstractmethod
    def update(self, measurement: Measurement) -> Estimate:
        """One filter step: predict with the motion model, weigh, resample, output."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_particles={self.n_particles}, radius={self.radius})"


# --------------------------------------------------------------------------------------------
# registry
# --------------------------------------------------------------------------------------------
_REGISTRY: dict[str, type[Tracker]] = {}


def register_tracker(cls: type[Tracker]) -> type[Tracker]:
    """Class decorator: register a tracker under ``cls.name``."""
    if cls.name not in METHODS:
        raise ValueError(f"tracker name {cls.name!r} is not one of {METHODS}")
    _REGISTRY[cls.name] = cls
    return cls


def _ensure_registered() -> None:
    if len(_REGISTRY) < len(METHODS):
        import trackers.constrained  # noqa: F401
        import trackers.pf  # noqa: F401
        import trackers.rejection  # noqa: F401


def tracker_class(name: str) -> type[Tracker]:
    """The tracker class registered as ``name`` (case-insensitive)."""
    _ensure_registered()
    key = str(name).lower()
    if key not in _REGISTRY:
        raise ValueError(f"unknown tracker {name!r}; choose from {TRACKERS}")
    return _REGISTRY[key]


def make_tracker(name_or_config: str | os.PathLike | Mapping[str, Any] | TrackerConfig,
                 camera: StereoCamera | None = None, radius: float = DEFAULT_NEEDLE_RADIUS,
                 box: GraspBox = DEFAULT_BOX, **overrides: Any) -> Tracker:
    """Build a tracker from a name (``'pf'``, ``'cPFrp'``, ...), a dict with a ``method`` key, a
    config object or a YAML path; ``overrides`` replace config fields (e.g. ``n_particles=500``).
    """
    cfg = load_config(name_or_config)
    if overrides:
        cfg = cfg.replace(**overrides)
    return tracker_class(cfg.method)(cfg, camera=camera, radius=radius, box=box)
