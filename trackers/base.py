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

All randomness comes from the ``numpy.random.Generator`` given to :meth:`Tracker.reset` (the
environment derives it from ``env.np_random``); nothing touches numpy's global RNG.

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
    def reset(self, measurement: Measurement, rng: np.random.Generator) -> NeedleEstimate:
        """Initialise from the first frame (and weigh with it); keep ``rng`` for later steps."""

    @abstractmethod
    def update(self, measurement: Measurement) -> NeedleEstimate:
        """One filter step: predict with the motion model, weigh, resample, output."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_particles={self.n_particles}, radius={self.radius})"
