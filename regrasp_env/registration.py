"""Entry point of the registered environments.

``gymnasium.make("NeedleRegrasp-v0", tracker=...)`` resolves the tracker here: ``None`` and
``"oracle"`` are built into the environment; any other name (``"pf"``, ``"cpfrp"``, ...), a config
dict or a path to a tracker config file is handed to :class:`trackers.TrackerWrapper`, imported only
then so that ``regrasp_env`` never depends on ``trackers`` at import time.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from regrasp_env.env import NeedleRegraspEnv


def make_env(tracker: Any = None, tracker_config: Any = None, **kwargs: Any) -> gym.Env:
    builtin = tracker is None or (isinstance(tracker, str) and tracker.lower() in ("none",
                                                                                   "oracle"))
    if builtin and tracker_config is None:
        return NeedleRegraspEnv(tracker=tracker, **kwargs)
    env = NeedleRegraspEnv(tracker=None, **kwargs)
    from trackers.wrapper import TrackerWrapper

    return TrackerWrapper(env, tracker if tracker_config is None else tracker_config)
