"""Needle trackers: the unconstrained PF, the paper's cPFrp and the ablations cHFrp, cPFrj, cHFrj.

All share :class:`~trackers.base.Tracker` (``reset(measurement, rng)``, ``update(measurement)``
on the environment's perception contract, :mod:`regrasp_env.perception`), the points-to-ellipse
likelihood (:mod:`trackers.likelihood`) and validated configs (:mod:`trackers.config`, YAML
defaults in ``configs/trackers/``). Trackers are registered by their modules
(:mod:`trackers.registry`); build one with :func:`make_tracker`::

    from regrasp_env.perception import Measurement
    from trackers import make_tracker
    tracker = make_tracker("cpfrp", camera=camera, radius=5.4e-3)   # or "cpfrp_tuned"
    estimate = tracker.reset(Measurement(H_c_e, keypoints, visible), rng)
"""

# the tracker modules register themselves on import, in the paper's order of comparison
from trackers import pf as _pf  # noqa: F401, I001  (pf first: registration order)
from trackers import constrained as _constrained  # noqa: F401
from trackers import rejection as _rejection  # noqa: F401
from trackers.base import Tracker
from trackers.config import (
    CHFrjConfig,
    CHFrpConfig,
    CPFrjConfig,
    CPFrpConfig,
    PFConfig,
    TrackerConfig,
)
from trackers.constrained import CHFrp, CPFrp
from trackers.pf import PF
from trackers.registry import (
    NAMED_CONFIGS,
    config_class,
    config_names,
    load_config,
    load_tracker_modules,
    make_tracker,
    register_tracker,
    tracker_class,
    tracker_names,
)
from trackers.rejection import CHFrj, CPFrj

TRACKERS: tuple[str, ...] = tracker_names()
"""Registered tracker names, in registration order: ``('pf', 'cpfrp', 'chfrp', 'cpfrj',
'chfrj')``, the paper's order of comparison."""

TRACKER_CONFIGS: tuple[str, ...] = config_names()
"""Every name a tracker can be built from: :data:`TRACKERS`, then the named configurations
(``'cpfrp_tuned'``, :data:`trackers.registry.NAMED_CONFIGS`)."""

__all__ = [
    "TRACKERS", "TRACKER_CONFIGS", "NAMED_CONFIGS", "Tracker", "make_tracker", "register_tracker",
    "tracker_class", "config_class", "tracker_names", "config_names", "TrackerConfig", "PFConfig",
    "CPFrpConfig", "CHFrpConfig", "CPFrjConfig",
    "CHFrjConfig", "load_config", "load_tracker_modules", "PF", "CPFrp", "CHFrp", "CPFrj", "CHFrj",
]
