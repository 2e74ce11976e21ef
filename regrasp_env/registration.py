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


def make_env(tracker: Any = None, tracker_config: Any = None,
             tracker_overrides: dict[str, Any] | None = None, **kwargs: Any) -> gym.Env:
    """Build ``NeedleRegrasp-v0``; ``tracker_overrides`` replace tracker config fields (e.g.
    ``{"n_particles": 500}``); ``tracker_config`` is a synonym of ``tracker`` for configs."""
    spec = tracker if tracker_config is None else tracker_config
    builtin = spec is None or (isinstance(spec, str) and spec.lower() in ("none", "oracle"))
    if builtin:
        if tracker_overrides:
            raise ValueError("tracker_overrides need a tracker (not None or 'oracle')")
        return NeedleRegraspEnv(tracker=spec, **kwargs)
    env = NeedleRegraspEnv(tracker=None, **kwargs)
    from trackers.wrapper import TrackerWrapper

    return TrackerWrapper(env, spec, **(tracker_overrides or {}))
