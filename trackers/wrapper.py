"""The tracker wrapper: runs a needle tracker inside ``NeedleRegrasp-v0`` on every reset and step.

``gymnasium.make("NeedleRegrasp-v0", tracker="cpfrp")`` (or any tracker name, config dict or YAML
path) returns the environment wrapped in :class:`TrackerWrapper`. A tracker speaks the
environment's perception contract (:mod:`regrasp_env.perception`), so the wrapper installs it
as it is into the environment's estimator hook: the tracker runs inside ``reset``/``step`` and
fills the observation's needle-estimate block before the goals and the reward are computed; the
policy sees the tracked estimate, never the truth. The tracker's random generator is drawn from
the environment's ``np_random`` at every reset, so seeded rollouts stay deterministic.

``info["estimate"]`` carries the :class:`~regrasp_env.perception.NeedleEstimate` and
``info["tracking_error"]`` its errors against the truth (for evaluation only;
:func:`regrasp_env.perception.tracking_errors`, keys
:data:`~regrasp_env.perception.ERROR_KEYS`): camera-frame position (m) and orientation (rad) of
the needle, and the same for the needle pose relative to PSM1's end-effector.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from regrasp_env.env import NeedleRegraspEnv
from regrasp_env.perception import tracking_errors
from trackers.base import Tracker
from trackers.registry import make_tracker


class TrackerWrapper(gym.Wrapper):
    """Run ``tracker`` (a name, config dict, YAML path, config object or :class:`Tracker`)
    in the wrapped ``NeedleRegrasp-v0``; ``overrides`` replace config fields."""

    def __init__(self, env: gym.Env, tracker: Any, **overrides: Any) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, NeedleRegraspEnv):
            raise TypeError(f"TrackerWrapper wraps NeedleRegrasp-v0, got {type(base).__name__}")
        if isinstance(tracker, Tracker):
            if overrides:
                raise ValueError("tracker overrides need a tracker spec, not a built Tracker")
            self.tracker = tracker
        else:
            self.tracker = make_tracker(tracker, camera=base.camera, radius=base.needle_radius,
                                        box=base.box, **overrides)
        base.set_tracker(self.tracker)

    def _augment(self, info: dict[str, Any]) -> dict[str, Any]:
        est = info.get("estimate")
        if est is not None:
            info = dict(info)
            info["tracking_error"] = tracking_errors(est, info["needle_pose_c"],
                                                     info["needle_pose_in_ee1"])
        return info

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self._augment(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._augment(info)
