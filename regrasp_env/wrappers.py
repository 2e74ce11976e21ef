"""The wrapper base that keeps ``NeedleRegrasp-v0``'s goal-environment methods.

It has its own module, below both of its users: the registration's
:class:`regrasp_env.registration.EpisodeLength` and the tracker's
:class:`trackers.wrapper.TrackerWrapper` derive from it, and the registration imports
:mod:`trackers.wrapper` (when ``gym.make`` is given a tracker), so in either of them the class
would close an import circle between the two packages.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

__all__ = ["GoalWrapper"]


class GoalWrapper(gym.Wrapper):
    """A wrapper that keeps the environment's goal-environment methods (``compute_reward``,
    ``compute_terminated``, ``compute_truncated``).

    Gymnasium 1.x wrappers forward no attributes: without these, ``gym.make(...).compute_reward``
    is an ``AttributeError``, and so is stable-baselines3's ``check_env`` of the made
    environment, which calls them on the outermost wrapper. Each method goes to the nearest
    inner one (``get_wrapper_attr``): the environment's own unless a wrapper in between
    defines it."""

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        return self.env.get_wrapper_attr("compute_reward")(achieved_goal, desired_goal, info)

    def compute_terminated(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        return self.env.get_wrapper_attr("compute_terminated")(achieved_goal, desired_goal,
                                                               info)

    def compute_truncated(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        return self.env.get_wrapper_attr("compute_truncated")(achieved_goal, desired_goal, info)
