"""Entry point of the registered environments.

``gymnasium.make("NeedleRegrasp-v0", tracker=...)`` resolves the tracker here: ``None`` and
``"oracle"`` are built into the environment; any other name (``"pf"``, ``"cpfrp"``, ...), a config
dict, a path to a tracker config file or a :class:`trackers.Tracker` is built by
:func:`trackers.make_tracker` (imported only then, so that ``regrasp_env`` never depends on
``trackers`` at import time) and installed as the environment's estimator.

The episode length: ``gymnasium.make(..., max_episode_steps=N)`` puts gymnasium's ``TimeLimit``
around the environment, which the environment itself cannot see. :class:`EpisodeLength`, which
the registration adds outside the ``TimeLimit``, reads ``N`` from the spec and gives it to the
environment, so that the environment's own truncation (with its failure reason) happens at the
same step (and ``max_episode_steps=-1`` leaves the environment's own length, 150).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from regrasp_env.env import NeedleRegraspEnv
from regrasp_env.wrappers import GoalWrapper


def make_env(tracker: Any = None, tracker_config: Any = None,
             tracker_overrides: dict[str, Any] | None = None, **kwargs: Any) -> gym.Env:
    """Build ``NeedleRegrasp-v0``; ``tracker_overrides`` replace tracker config fields (e.g.
    ``{"n_particles": 500}``); ``tracker_config`` is a synonym of ``tracker`` for configs."""
    if tracker is not None and tracker_config is not None:
        raise ValueError(f"give the tracker once: tracker={tracker!r} and "
                         f"tracker_config={tracker_config!r} (tracker_config is a synonym)")
    if tracker_overrides is not None and not isinstance(tracker_overrides, Mapping):
        raise TypeError(f"tracker_overrides must be a mapping of tracker config fields, e.g. "
                        f"{{'n_particles': 500}}, got {type(tracker_overrides).__name__} "
                        f"{tracker_overrides!r}")
    spec = tracker if tracker_config is None else tracker_config
    builtin = spec is None or (isinstance(spec, str) and spec.lower() in ("none", "oracle"))
    if builtin:
        if tracker_overrides:
            raise ValueError("tracker_overrides need a tracker (not None or 'oracle')")
        return NeedleRegraspEnv(tracker=spec, **kwargs)
    env = NeedleRegraspEnv(tracker=None, **kwargs)
    from trackers.wrapper import install_tracker

    try:
        install_tracker(env, spec, **(tracker_overrides or {}))
    except BaseException:
        env.close()                           # its PyBullet connections
        raise
    return env


class EpisodeLength(GoalWrapper, gym.utils.RecordConstructorArgs):
    """Hands the episode length of the spec (``gym.make(..., max_episode_steps=N)``) to the
    environment; otherwise transparent."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        steps = env.spec.max_episode_steps if env.spec is not None else None
        base = env.unwrapped
        if steps is not None and isinstance(base, NeedleRegraspEnv):
            base.set_max_episode_steps(steps)  # checked there (not True)
