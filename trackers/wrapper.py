"""The tracker wrapper: runs a needle tracker inside ``NeedleRegrasp-v0`` on every reset and step.

``gymnasium.make("NeedleRegrasp-v0", tracker="cpfrp")`` (or any tracker name, config dict or YAML
path) returns the environment wrapped in :class:`TrackerWrapper`. The wrapper installs an adapter
into the environment's estimator hook, so the tracker runs inside ``reset``/``step`` and fills the
observation's needle-estimate block before the goals and the reward are computed; the policy sees
the tracked estimate, never the truth. The tracker's random generator is drawn from the
environment's ``np_random`` at every reset, so seeded rollouts stay deterministic.

``info["tracker_estimate"]`` carries the full :class:`trackers.base.Estimate` and
``info["tracking_error"]`` its errors against the truth (for evaluation only): camera-frame
position (m) and orientation (rad) of the needle, and the same for the needle pose relative to
PSM1's end-effector.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from regrasp_env import geometry as geo
from regrasp_env.observation import NeedleEstimate
from trackers.base import Estimate, Measurement, Tracker, make_tracker


class TrackerEstimator:
    """Adapter from a :class:`Tracker` to the environment's estimator hook."""

    def __init__(self, tracker: Tracker) -> None:
        self.tracker = tracker
        self.name = tracker.name
        self.last: Estimate | None = None

    @staticmethod
    def _measurement(frame) -> Measurement:
        return Measurement(frame.H_c_e[frame.holder], frame.keypoints, frame.visible)

    def _convert(self, est: Estimate) -> NeedleEstimate:
        self.last = est
        return NeedleEstimate(
            H_e_n=est.H_e_n, state_normalized=est.state_unit,
            pos_std=float(est.spread.get("pos_std_m", 0.0)),
            rot_std=float(est.spread.get("rot_std_rad", 0.0)),
            ess_fraction=float(est.ess) / max(est.n_particles, 1), valid=True)

    def reset(self, frame, rng: np.random.Generator) -> NeedleEstimate:
        return self._convert(self.tracker.reset(self._measurement(frame), rng))

    def update(self, frame) -> NeedleEstimate:
        return self._convert(self.tracker.update(self._measurement(frame)))


def tracking_errors(est: Estimate, info: dict[str, Any]) -> dict[str, float]:
    """Errors of an estimate against the truth in ``info`` (paper Eq. (20) and relative)."""
    H_true = info["needle_pose_c"]
    H_rel_true = info["needle_pose_in_ee1"]
    return {
        "pos_m": float(np.linalg.norm(est.H_c_n[:3, 3] - H_true[:3, 3])),
        "rot_rad": float(geo.rotation_angle(est.H_c_n[:3, :3], H_true[:3, :3])),
        "rel_pos_m": float(np.linalg.norm(est.H_e_n[:3, 3] - H_rel_true[:3, 3])),
        "rel_rot_rad": float(geo.rotation_angle(est.H_e_n[:3, :3], H_rel_true[:3, :3])),
    }


class TrackerWrapper(gym.Wrapper):
    """Run ``tracker`` (a name, config dict, YAML path, config object or :class:`Tracker`)
    in the wrapped ``NeedleRegrasp-v0``; ``overrides`` replace config fields."""

    def __init__(self, env: gym.Env, tracker: Any, **overrides: Any) -> None:
        super().__init__(env)
        base = env.unwrapped
        if isinstance(tracker, Tracker):
            self.tracker = tracker
        else:
            self.tracker = make_tracker(tracker, camera=base.camera, radius=base.needle_radius,
                                        box=base.box, **overrides)
        self.estimator = TrackerEstimator(self.tracker)
        base.set_tracker(self.estimator)

    def _augment(self, info: dict[str, Any]) -> dict[str, Any]:
        est = self.estimator.last
        if est is not None:
            info = dict(info)
            info["tracker_estimate"] = est
            info["tracking_error"] = tracking_errors(est, info)
        return info

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self._augment(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._augment(info)
