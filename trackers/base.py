"""The one interface of all needle trackers: measurements in, estimates out.

A tracker is a recursive Bayesian filter over the pose of a needle held by one end-effector (EE)
(paper Sec. II-C, Algorithm 1). Each frame it receives a
:class:`~regrasp_env.perception.Measurement` (the detected EE poses, with the holding arm's
``H_c_e``; stereo keypoints ``(2, K, 2)``, NaN/inf where missing; visibility flags) and returns a
:class:`~regrasp_env.perception.NeedleEstimate`; both types are the environment's perception
contract (:mod:`regrasp_env.perception`), so a tracker plugs into the environment as it is.
Life cycle::

    tracker = make_tracker("cpfrp", camera=camera, radius=radius, box=box)
    est = tracker.reset(first_measurement, rng)   # initialise + weigh with the first frame
    est = tracker.update(measurement)             # predict, weigh, resample, output

All of a tracker's randomness comes from the ``numpy.random.Generator`` given to
:meth:`Tracker.reset` (the environment derives it from ``env.np_random``), and none from numpy's
global RNG; cHFrj draws nothing per episode (its pre-collected states come from its config's
``collection_seed``), so its estimates do not depend on that generator.

:func:`trackers.registry.make_tracker` builds any registered tracker from a name, a dict, a
config object or a YAML path (see :mod:`trackers.config`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np

from regrasp_env.camera import StereoCamera
from regrasp_env.geometry import DEFAULT_BOX, DEFAULT_NEEDLE_RADIUS, GraspBox
from regrasp_env.perception import Measurement, NeedleEstimate
from trackers.config import TrackerConfig
from trackers.registry import load_config

RADIUS_RANGE = (1.0e-3, 50.0e-3)
"""Needle radii (m) a tracker accepts. Curved suture needles are a few millimetres long in eye
surgery and a few centimetres in abdominal closure, radii of about 1 to 25 mm. The range is wider
than the environment's (:data:`regrasp_env.env.NEEDLE_RADIUS_RANGE`, where its reset finds
scenes), so a tracker runs on recorded frames of any real needle, and narrow enough that a
radius in millimetres (``5.4`` for 5.4 mm) is refused."""


class Tracker(ABC):
    """Abstract needle tracker. Subclasses set ``name`` and ``config_class``.

    :param config: the method's config (any form :func:`trackers.registry.load_config` accepts;
        ``None`` for the defaults).
    :param camera: the stereo camera the keypoints come from.
    :param radius: needle radius (m).
    :param box: feasible grasp box G.
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type[TrackerConfig]] = TrackerConfig
    weighs_ee_noise: ClassVar[bool] = False
    """Whether the likelihood marginalises a told EE-detection noise (``ee_pos_noise_m``,
    ``ee_rot_noise_rad``; cPFrp and cHFrp). A tracker that does not refuses a told one, which
    would change nothing."""

    def __init__(self, config: Any = None, camera: StereoCamera | None = None,
                 radius: float = DEFAULT_NEEDLE_RADIUS, box: GraspBox = DEFAULT_BOX) -> None:
        cfg = self.config_class() if config is None else load_config(config)
        if not isinstance(cfg, self.config_class) or cfg.method != self.name:
            raise ValueError(f"{type(self).__name__} needs a '{self.name}' config, "
                             f"got method '{cfg.method}'")
        if isinstance(radius, (bool, str)) or not isinstance(radius, (int, float, np.number)):
            raise TypeError(f"radius must be a number (m), got {type(radius).__name__} "
                            f"{radius!r}")
        radius = float(radius)
        lo, hi = RADIUS_RANGE
        if not lo <= radius <= hi:
            raise ValueError(f"radius must be between {lo * 1e3:g} mm and {hi * 1e3:g} mm (the "
                             f"argument is in metres: {lo:g} to {hi:g}), got {radius!r}")
        if camera is not None and not isinstance(camera, StereoCamera):
            raise TypeError(f"camera must be a regrasp_env.camera.StereoCamera, got "
                            f"{type(camera).__name__}")
        if not isinstance(box, GraspBox):
            raise TypeError("box must be a regrasp_env.geometry.GraspBox")
        if not self.weighs_ee_noise and (cfg.ee_pos_noise_m > 0.0 or cfg.ee_rot_noise_rad > 0.0):
            raise ValueError(f"{type(self).__name__} does not weigh the EE-detection noise (cPFrp "
                             f"and cHFrp marginalise it): a told ee_pos_noise_m / "
                             f"ee_rot_noise_rad ({cfg.ee_pos_noise_m:g} m, "
                             f"{cfg.ee_rot_noise_rad:g} rad) would change nothing; leave them 0")
        self.config = cfg
        self.camera = StereoCamera() if camera is None else camera
        self.radius = radius
        self.box = box

    @property
    def n_particles(self) -> int:
        return int(self.config.n_particles)

    @abstractmethod
    def reset(self, measurement: Measurement, rng: np.random.Generator) -> NeedleEstimate:
        """Initialise from the first frame (and weigh with it); keep ``rng`` for later steps."""

    @abstractmethod
    def update(self, measurement: Measurement) -> NeedleEstimate:
        """One filter step: predict with the motion model, weigh, resample, output."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_particles={self.n_particles}, radius={self.radius})"
