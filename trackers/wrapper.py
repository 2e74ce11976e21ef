"""Putting a needle tracker into ``NeedleRegrasp-v0``.

A tracker speaks the environment's perception contract (:mod:`regrasp_env.perception`), so it
is installed as it is into the environment's estimator hook: it runs inside ``reset``/``step``
and fills the observation's needle-estimate block before the goals and the reward are computed;
the policy sees the tracked estimate, never the truth. The tracker's random generator is drawn
from the environment's ``np_random`` at every reset, so seeded rollouts stay deterministic.

``gymnasium.make("NeedleRegrasp-v0", tracker="cpfrp")`` (or any tracker name, config dict, YAML
path or :class:`~trackers.base.Tracker`) installs it with :func:`install_tracker`; for an
environment built by hand, :class:`TrackerWrapper` does the same as a Gymnasium wrapper (the
tracker is then swappable by wrapping another). With ``info_level="full"`` the environment puts
the :class:`~regrasp_env.perception.NeedleEstimate` (``info["estimate"]``) and its errors against
the truth (``info["tracking_error"]``, :func:`regrasp_env.perception.tracking_errors`) into
``info``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import gymnasium as gym

from regrasp_env.env import NeedleRegraspEnv, setup_mismatches
from regrasp_env.wrappers import GoalWrapper
from trackers.base import Tracker
from trackers.registry import config_names, make_tracker


def install_tracker(env: gym.Env, tracker: Any, **overrides: Any) -> Tracker:
    """Build ``tracker`` (a name, config dict, YAML path, config object or :class:`Tracker`)
    for ``env``'s camera, needle radius and grasp box, install it, and return it;
    ``overrides`` replace config fields."""
    base = env.unwrapped
    if not isinstance(base, NeedleRegraspEnv):
        raise TypeError(f"trackers run in NeedleRegrasp-v0, got {type(base).__name__}")
    if isinstance(tracker, Tracker):
        if overrides:
            raise ValueError("tracker overrides need a tracker spec, not a built Tracker")
        check_built_for(tracker, base)
        built = tracker
    else:
        built = make_tracker(tracker, camera=base.camera, radius=base.needle_radius,
                             box=base.box, **overrides)
    base.set_tracker(built)
    if isinstance(tracker, str) and tracker.lower() in config_names():
        base.tracker_name = tracker.lower()  # a named configuration reports its own name
    elif isinstance(tracker, (str, os.PathLike)):
        base.tracker_name = Path(tracker).stem   # a config file: its stem, as a grid's row
    return built


def check_built_for(tracker: Tracker, env: NeedleRegraspEnv) -> None:
    """Raise ``ValueError`` unless a built ``tracker`` has ``env``'s needle radius, camera and
    grasp box (it would weigh the keypoints with another needle's or camera's geometry)."""
    problems = setup_mismatches(env, needle_radius=tracker.radius, camera=tracker.camera,
                                box=tracker.box)
    if problems:
        raise ValueError(f"the {type(tracker).__name__} given was built for another set-up ("
                         + "; ".join(problems) + "): pass its name or config instead, which is "
                         "built for the environment, or build it with camera=, radius= and box= "
                         "of env.unwrapped")


class TrackerWrapper(GoalWrapper):
    """Run ``tracker`` (a name, config dict, YAML path, config object or :class:`Tracker`)
    in the wrapped ``NeedleRegrasp-v0``; ``overrides`` replace config fields."""

    def __init__(self, env: gym.Env, tracker: Any, **overrides: Any) -> None:
        super().__init__(env)
        self.tracker = install_tracker(env, tracker, **overrides)
