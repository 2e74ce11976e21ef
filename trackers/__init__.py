"""Needle trackers: the unconstrained PF, the paper's cPFrp and the ablations cHFrp, cPFrj, cHFrj.

All share :class:`~trackers.base.Tracker` (``reset(measurement, rng)``, ``update(measurement)``),
the points-to-ellipse likelihood (:mod:`trackers.likelihood`) and validated configs
(:mod:`trackers.config`, YAML defaults in ``configs/trackers/``). Build one with
:func:`make_tracker`::

    from trackers import Measurement, make_tracker
    tracker = make_tracker("cpfrp", camera=camera, radius=5.4e-3)
    estimate = tracker.reset(Measurement(H_c_e, keypoints, visible), rng)
"""

from trackers.base import (
    ESTIMATE_VECTOR_FIELDS,
    ESTIMATE_VECTOR_SIZE,
    TRACKERS,
    Estimate,
    Measurement,
    Tracker,
    make_tracker,
    register_tracker,
    tracker_class,
)
from trackers.config import (
    CHFrjConfig,
    CHFrpConfig,
    CPFrjConfig,
    CPFrpConfig,
    PFConfig,
    TrackerConfig,
    load_config,
)
from trackers.constrained import CHFrp, CPFrp
from trackers.pf import PF
from trackers.rejection import CHFrj, CPFrj

__all__ = [
    "ESTIMATE_VECTOR_FIELDS", "ESTIMATE_VECTOR_SIZE", "TRACKERS", "Estimate", "Measurement",
    "Tracker", "make_tracker", "register_tracker", "tracker_class", "TrackerConfig", "PFConfig",
    "CPFrpConfig", "CHFrpConfig", "CPFrjConfig", "CHFrjConfig", "load_config", "PF", "CPFrp",
    "CHFrp", "CPFrj", "CHFrj",
]
