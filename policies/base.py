"""The policy interface shared by the scripted planner and learned policies.

A policy maps a ``NeedleRegrasp-v0`` observation (the goal-conditioned dict) to an action in
``[-1, 1]^14``; ``reset()`` is called at the start of every episode. Policies see only the
policy-facing observation: the tracker's needle estimate, never the true needle pose.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from regrasp_env import geometry as geo
from regrasp_env import observation as ob
from regrasp_env.ee_filter import KinematicEEFilter

SMOOTHING = ("none", "kinematic")


class Policy(ABC):
    name: str = "policy"

    def reset(self) -> None:  # noqa: B027 (optional hook, no-op by default)
        """Forget any per-episode state."""

    @abstractmethod
    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """Action (14,) float32 in [-1, 1] for one (unbatched) observation."""

    def status(self) -> dict[str, Any]:
        """Where the policy is in its episode, for the episode records: ``{"phase": ...,
        "failed_clamps": ...}`` for the planner-based policies (the phase of the last action
        and the clamp attempts its verification has rejected so far), ``{}`` by default."""
        return {}


def run_episode(policy: Any, env: Any, seed: int) -> tuple[dict[str, Any], int]:
    """One episode of ``policy`` (``reset``, then ``act`` each step) on ``env`` from
    ``env.reset(seed=seed)``, until it terminates or is truncated.

    :return: the last step's ``info`` and the number of steps.
    """
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an integer, got {seed!r}")
    check = getattr(policy, "check_env", None)
    if check is not None:                 # built for this environment's needle and layout
        check(env)
    obs, info = env.reset(seed=int(seed))
    policy.reset()
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        steps += 1
        if terminated or truncated:
            return info, steps


def episode_outcome(policy: Any, env: Any, seed: int) -> tuple[bool, str, int]:
    """One episode (:func:`run_episode`) as its outcome.

    :return: success, the failure reason (``""`` on success, ``"timeout"`` when the episode ran
        out of steps without one) and the number of steps.
    """
    info, n = run_episode(policy, env, seed)
    ok = bool(info["is_success"])
    return ok, ("" if ok else (info["failure_reason"] or "timeout")), n


class ArmsRelativeFilter:
    """PSM2's pose in PSM1's end-effector frame, filtered through the exact kinematics.

    Each arm's base (its remote centre of motion) is fixed and the joints are read exactly, so
    every observation's detections are samples of the two base poses; the running estimate of
    the bases (:class:`regrasp_env.ee_filter.KinematicEEFilter`) composed with the current
    forward kinematics replaces the single-frame detections. With noise-free detections it
    returns the raw relative pose.

    This is policy-side memory: it uses only the observation (joints and detected poses).
    Call :meth:`reset` at the start of an episode and the instance on every decoded observation,
    in order.
    """

    def __init__(self) -> None:
        self._filter = KinematicEEFilter(2)

    def reset(self) -> None:
        self._filter.reset()

    def __call__(self, o: dict[str, np.ndarray]) -> np.ndarray:
        """The filtered ``H_e1_e2`` (4, 4) after adding this observation's detections."""
        H = np.stack([ob.pose_from(o["ee1_pos"], o["ee1_rot"]),
                      ob.pose_from(o["ee2_pos"], o["ee2_rot"])])
        q = np.stack([np.asarray(o["q1"], dtype=float), np.asarray(o["q2"], dtype=float)])
        E = self._filter.update(H, q)
        return geo.invert_transform(E[0]) @ E[1]


def check_smoothing(smoothing: str) -> str:
    if smoothing not in SMOOTHING:
        raise ValueError(f"smoothing must be 'none' or 'kinematic', got {smoothing!r}")
    return smoothing


class EstimateSmoother:
    """Exponential moving average of the tracker's needle estimate relative to PSM1 (policy-side
    memory, from the observation only): positions averaged, rotations by the chordal mean of
    the averaged matrices. The needle sits still in PSM1's jaws between slips, while a tracked
    estimate jitters from frame to frame with the detection noise.

    :param weight: weight of the newest estimate in ``(0, 1]`` (1: no smoothing).
    :param running: weigh the ``n``-th estimate since :meth:`reset` by ``max(weight, 1 / n)``:
        the plain mean of the estimates until there are ``1 / weight`` of them, a moving average
        after (default ``False``: ``weight`` from the second estimate on).
    """

    def __init__(self, weight: float, running: bool = False) -> None:
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) \
                or not 0.0 < weight <= 1.0:
            raise ValueError(f"estimate_smoothing must be in (0, 1], got {weight!r}")
        if not isinstance(running, bool):
            raise ValueError(f"running must be True or False, got {running!r}")
        self.weight = float(weight)
        self.running = running
        self.reset()

    def reset(self) -> None:
        self._pos: np.ndarray | None = None
        self._rot = np.zeros((3, 3))
        self._n = 0

    def __call__(self, H: np.ndarray) -> np.ndarray:
        """The smoothed pose ``(4, 4)`` after adding estimate ``H``."""
        self._n += 1
        w = max(self.weight, 1.0 / self._n) if self.running else self.weight
        if self._pos is None or w == 1.0:
            self._pos, self._rot = H[:3, 3].copy(), H[:3, :3].copy()
        else:
            self._pos += w * (H[:3, 3] - self._pos)
            self._rot += w * (H[:3, :3] - self._rot)
        return geo.make_transform(geo.project_to_so3(self._rot), self._pos)
