"""A regrasping policy learned with stable-baselines3: a residual on the scripted planner.

The policy is the closed-loop scripted planner (:class:`policies.scripted.ScriptedPlanner`,
which settles, plans, approaches, closes, verifies the clamp and retries) plus a learned
correction of PSM2's motion (residual policy learning, Silver et al. 2018; Johannink et al.
2019): the action is the planner's, with ``RESIDUAL_SCALE`` times the network's output added to
PSM2's six motion entries, bounded by a fraction of the planner's own command (:func:`compose`,
:data:`RESIDUAL_BOUND`). The network is an SB3 ``MultiInputPolicy`` (a TD3 actor,
deterministic) trained by :mod:`policies.training` with TD3 from the planner's demonstrations;
its output layer starts at zero, so the untrained policy *is* the planner and RL can only move
it from there. Three parts are applied identically in training (:class:`LearnedEnv`, a gym
wrapper) and in :meth:`LearnedPolicy.act` (both run
:class:`PolicyInputs`):

1. **Its own inputs** (:class:`PolicyInputs`), appended to ``observation["observation"]``
   (:data:`ob.OBS_SIZE` -> :data:`AUGMENTED_SIZE`):

   * ``jaw1_prev, jaw2_prev``: the previous step's jaw angles (rad; at reset the current ones).
   * ``planned, cos theta, sin theta, cos phi, sin phi``: the grasp approach the planner has
     chosen (:meth:`policies.planning.GraspPlanner.plan`), as the spherical angles ``(theta,
     phi)`` of the grasp (paper Sec. II-B); zeros until it has planned.
   * the planner's action this step (14) and its phase (one-hot over
     :data:`policies.scripted.PHASES`).

   The planner plans for the episode's goal, so these entries depend on ``desired_goal``: the
   residual is trained without HER relabelling (:mod:`policies.training`).

2. **Features** (:class:`RegraspFeatures`, a parameter-free SB3 features extractor in torch):
   scaled geometry computed from the dict. Positions are in cm, with fine copies
   ``tanh(x / 2 mm)``:

   =========================  ====  ==========================================================
   feature                    size  content
   =========================  ====  ==========================================================
   needle in ee2              3, 9  estimated needle centre and rotation in PSM2's frame
   goal in ee2                3, 3  ``desired_goal`` point in PSM2's frame, and its fine copy
   tangent in ee2                3  needle tangent at the goal's angle on the needle
   goal angle                    2  cos, sin of that angle
   target in ee2          3, 3, 9, 3  the planned grasp pose at the goal in PSM2's frame:
                                    position, fine copy, rotation, rotation vector
   plan                          5  ``planned``, cos/sin theta, cos/sin phi
   ee1 in ee2                 3, 9  PSM1's detected pose in PSM2's frame
   joints                     6, 6  q1, q2 (insertion in dm)
   jaws                          8  jaw1, jaw2, their previous values, their changes (x5), the
                                    jaw set points
   estimate                      8  est_state (4), est_valid, est_ess, pos_std (cm), rot_std
   goal error                    3  achieved minus desired goal point (PSM1's frame)
   flags                         2  achieved and desired handover flags
   planner                   14, 10  the planner's action and phase
   =========================  ====  ==========================================================

3. **Smoothing** of two inputs (policy-side memory, from the observation only; the trackers
   still get the raw detections): the relative pose of the arms is replaced by a kinematic filter
   of the detections (:class:`policies.base.ArmsRelativeFilter`; ``smoothing="kinematic"``), and
   the tracker's estimate of the needle in PSM1's frame by its exponential moving average
   (:data:`ESTIMATE_SMOOTHING` on the newest), with the goals that depend on them. Both are
   identities for exact inputs (no noise, the oracle); the planner keeps its own, identical ones.

:class:`LearnedPolicy` loads a checkpoint (the SB3 ``.zip`` written by ``scripts/train.py``, i.e.
:mod:`policies.training`, or its run directory) and acts deterministically;
``policies.load_policy("learned", env)`` loads the committed one, :data:`DEFAULT_CHECKPOINT`.
A file that is not such a checkpoint is a ``ValueError`` naming the file and what is wrong with
it. The run record beside the checkpoint (``config.yaml`` or ``meta.json``) gives the needle
radius it was trained with (:func:`trained_needle_radii`); in an environment with another radius
the policy warns once.
"""

from __future__ import annotations

import json
import math
import pathlib
import warnings
import zipfile
import zlib
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from policies.base import ArmsRelativeFilter, EstimateSmoother, Policy, check_smoothing
from policies.planning import approach_angles
from policies.scripted import ESTIMATE_SMOOTHING as SCRIPTED_ESTIMATE_SMOOTHING
from policies.scripted import PHASES, ScriptedPlanner, told
from regrasp_env import actions as act
from regrasp_env import geometry as geo
from regrasp_env import observation as ob
from regrasp_env.config import ConfigError, read_yaml

CHECKPOINT_DIR = pathlib.Path(__file__).resolve().parent / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "residual_noisy" / "model.zip"
"""The committed policy, trained over the trackers and noise levels of the paper's Table I
(``configs/train/residual_noisy.yaml``)."""

HISTORY_SIZE = 2
PLAN_SIZE = 5
PLANNER_SIZE = act.ACTION_SIZE + len(PHASES)
AUGMENTED_SIZE = ob.OBS_SIZE + HISTORY_SIZE + PLAN_SIZE + PLANNER_SIZE
"""Length of the policy's observation vector (the environment's plus :class:`PolicyInputs`)."""
RESIDUAL_SCALE = 0.3
"""A full-scale network output moves PSM2's motion entries by this much of their full scale."""
RESIDUAL_ENTRIES = act.motion(act.PSM2)
"""The action entries the residual corrects: PSM2's translation and rotation (the jaws and PSM1
stay the planner's)."""


RESIDUAL_PHASES = ("approach_far", "approach", "insert", "back_off")
"""The planner's phases in which the residual acts: where the planner moves PSM2 through free
space or onto the wire. In the others PSM2 holds still as the planner commands (``settle``,
``hold``: waiting; ``close``, ``verify``, ``release``, ``reopen``: the jaw is on or around the
wire, where a residual motion would drag the fingers through it; in the Table I grid a PF
episode's residual reached 0.77 of full scale while PSM2's jaw reopened and pressed a finger into
the wire). Its outputs in these phases are dropped, in training (the demonstrations and
:class:`LearnedEnv`) and in use alike; the committed network is trained with the rule."""


RESIDUAL_BOUND = 0.5
"""The residual's share of the planner's own command: in each of PSM2's two motion groups
(translation, rotation) the added correction ``RESIDUAL_SCALE * r`` is shortened, where needed,
to this fraction of the norm of the planner's command in that group (:func:`compose`). Why: the
planner servoes PSM2 to each waypoint with a command proportional to the remaining error, and a
residual that does not vanish there holds PSM2 short of the waypoint wherever it balances that
command (traced with the unbounded residual, fresh seed 403, 2 mm / 10 deg EE noise, kinematic
EE filter: near the far pre-grasp the residual was exactly opposite the planner's command, cosine
-1.00, for 24 steps, and the episode ran out of time). Bounded, the correction vanishes where the
planner's command does, so the planner's convergence is kept, and below 1 it can never reverse
the planner's motion; 0.5 leaves it half the planner's speed to steer with.

What this leaves the residual (and so RL): the path to each waypoint, not the waypoint. PSM2
converges where the planner's servo puts it, whatever the network outputs
(``tests/test_training_parts.py`` checks it with adversarial residuals); where PSM2 closes its
jaw is the planner's, from the tracker's estimate. Nor can it make PSM2 faster: the servo
commands the whole remaining error each step, saturated at one step's bound, which PSM2's
command sits at in most approach steps."""


def compose(planner_action: np.ndarray, residual: np.ndarray,
            phase: str | None = None) -> np.ndarray:
    """The environment action ``(14,)`` float32: the planner's, with ``RESIDUAL_SCALE`` times
    the residual's PSM2 motion entries added, each motion group's correction bounded by
    :data:`RESIDUAL_BOUND` times the planner's command in that group, clipped to [-1, 1]; with
    the planner's ``phase`` outside :data:`RESIDUAL_PHASES`, the planner's alone."""
    a = np.array(planner_action, dtype=np.float32)
    if phase is not None and phase not in RESIDUAL_PHASES:
        return a
    r = np.asarray(residual, dtype=np.float32)
    for group in (act.translation(act.PSM2), act.rotation(act.PSM2)):   # RESIDUAL_ENTRIES
        add = RESIDUAL_SCALE * r[group]
        limit = RESIDUAL_BOUND * float(np.linalg.norm(a[group]))
        norm = float(np.linalg.norm(add))
        if norm > limit:
            add *= limit / norm
        a[group] = np.clip(a[group] + add, -1.0, 1.0)
    return a


ESTIMATE_SMOOTHING = SCRIPTED_ESTIMATE_SMOOTHING
"""Weight of the newest tracker estimate in the policy's moving average of it
(:meth:`PolicyInputs._smoothed`; 1 = no smoothing), as the scripted planner's moving average
(the network was trained on it; where the planner acts on the running mean of the estimates,
with noisy raw EE detections, the inputs keep their own moving average)."""

POS_SCALE = 100.0
"""Positions enter the network in cm."""
FINE_SCALE = 500.0
"""Fine copies of positions are ``tanh(x / 2 mm)``."""


# ------------------------------------------------------------------------------ inputs
class PolicyInputs:
    """The learned policy's per-episode state: the scripted planner it corrects (run on every
    observation), the jaw history and the smoothed inputs.

    Call :meth:`reset` at the start of an episode and the instance on every observation (in
    order); it returns the observation dict with the :data:`AUGMENTED_SIZE` vector, and keeps
    the planner's action of that step in :attr:`planner_action`.

    :param needle_radius, wire_radius, box: the environment's constants.
    :param planner: the scripted planner's keyword arguments (goal tolerance, EE noise, ...).
    """

    def __init__(self, needle_radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                 wire_radius: float = geo.WIRE_RADIUS, box: geo.GraspBox | None = None,
                 smoothing: str = "kinematic",
                 estimate_smoothing: float = ESTIMATE_SMOOTHING,
                 planner: Mapping[str, Any] | None = None) -> None:
        self.planner = ScriptedPlanner(needle_radius, wire_radius, box, **dict(planner or {}))
        self.needle_radius = float(needle_radius)
        self.smoothing = check_smoothing(smoothing)
        self._ema = EstimateSmoother(estimate_smoothing)
        self.estimate_smoothing = self._ema.weight
        self._filter = ArmsRelativeFilter()
        self.planner_action = act.make()
        self.env: gym.Env | None = None
        """The environment whose sensor noise and EE filter the planner is told at each
        episode's start (:meth:`for_env`; they change between the variants of a training
        mixture)."""
        self.reset()

    @classmethod
    def for_env(cls, env: gym.Env | None, **kwargs: Any) -> PolicyInputs:
        if env is None:
            return cls(**kwargs)
        u: Any = env.unwrapped
        planner = {**told(env), **dict(kwargs.pop("planner", None) or {})}
        inputs = cls(u.needle_radius, u.wire_radius, u.box, planner=planner, **kwargs)
        inputs.env = env
        return inputs

    def reset(self) -> None:
        self.planner.reset()
        self._filter.reset()
        self._ema.reset()
        self._prev: np.ndarray | None = None
        self._first = True
        self.planner_action = act.make()

    def planner_step(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """Check the observation, tell the planner the environment's sensors at an episode's
        first one, and run the planner on it (its action in :attr:`planner_action`).

        :return: the observation vector (float32).
        """
        ob.check_observation(observation)
        raw = np.asarray(observation["observation"], dtype=np.float32)
        if raw.shape != (ob.OBS_SIZE,):
            raise ValueError(f"observation vector must have {ob.OBS_SIZE} entries (the "
                             f"environment's default layout, goal_in_observation=False), "
                             f"got shape {raw.shape}")
        if self._first and self.env is not None:   # an episode's first observation
            self.planner.tell(self.env)
        self._first = False
        self.planner_action = self.planner.act(observation)
        return raw

    def __call__(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        raw = self.planner_step(observation)
        out = dict(observation)
        if self.estimate_smoothing < 1.0 or self.smoothing == "kinematic":
            raw, out["achieved_goal"], out["desired_goal"] = self._smoothed(observation, raw)
        o = ob.decode(raw.astype(float))
        jaws = np.array([o["jaw1"][0], o["jaw2"][0]], dtype=np.float32)
        prev = jaws if self._prev is None else self._prev
        self._prev = jaws
        phase = np.zeros(len(PHASES), dtype=np.float32)
        phase[PHASES.index(self.planner.phase)] = 1.0
        out["observation"] = np.concatenate([raw, prev, self._plan(observation),
                                             self.planner_action, phase]).astype(np.float32)
        return out

    def _plan(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """The planner's grasp as ``[planned, cos theta, sin theta, cos phi, sin phi]``."""
        H_n_e = self.planner.grasp_H_n_e
        if H_n_e is None:
            return np.zeros(PLAN_SIZE, dtype=np.float32)
        o = ob.decode_dict(observation)
        theta, phi = approach_angles(H_n_e, self.planner.planning.goal_angle(o),
                                     self.needle_radius)
        return np.array([1.0, math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi)],
                        dtype=np.float32)

    def _smoothed(self, observation: dict[str, np.ndarray], raw: np.ndarray):
        """The observation vector, achieved goal and desired goal with the two smoothed inputs:

        * the tracker's estimate of the needle in PSM1's frame by its exponential moving average
          (:class:`policies.base.EstimateSmoother`, weight ``estimate_smoothing`` on the newest);
          invalid estimates pass unchanged; a constant one (the oracle's) is returned as it is;
        * the arms' relative pose by the kinematic filter (``smoothing="kinematic"``,
          :class:`policies.base.ArmsRelativeFilter`);

        and the goals that depend on them (the desired goal point, at the same needle angle on
        the smoothed needle; PSM2's grasp point in PSM1's frame), recomputed as the environment
        computes them (:func:`regrasp_env.observation.goal_entries`).
        """
        o = ob.decode_dict({**observation, "observation": raw})
        L = ob.LAYOUT
        vec = raw.astype(float)
        achieved = np.array(observation["achieved_goal"], dtype=float)
        desired = np.array(observation["desired_goal"], dtype=float)
        H12 = ob.pose_from(o["ee2_in_ee1_pos"], o["ee2_in_ee1_rot"])
        planner = self.planner      # it has just acted on this observation
        if self.estimate_smoothing < 1.0 and o["est_valid"][0] > 0.5:
            H = ob.pose_from(o["est_pos"], o["est_rot"])
            alpha = ob.goal_angle(desired, H)       # the goal's angle on the raw estimate
            if planner.estimate is not None and not planner.estimate_running and \
                    planner.estimate_smoothing == self.estimate_smoothing:   # the same average
                S = planner.estimate
            else:
                S = self._ema(H)
            vec[L["est_pos"]], vec[L["est_rot"]] = S[:3, 3], ob.rot6(S)
            desired[:3] = S[:3, :3] @ geo.needle_points(alpha, self.needle_radius) + S[:3, 3]
        if self.smoothing == "kinematic":
            if planner.arms is not None and planner.planning.smoothing == "kinematic":
                H12 = planner.arms                   # the same filter of the same detections
            else:
                H12 = self._filter(o)
            vec[L["ee2_in_ee1_pos"]], vec[L["ee2_in_ee1_rot"]] = H12[:3, 3], ob.rot6(H12)
        achieved[:3] = ob.goal_entries(desired[:3], np.zeros(3), H12)[2]
        lo, hi = ob.bounds()
        glo, ghi = ob.goal_bounds()
        return (np.clip(vec, lo, hi).astype(np.float32),
                np.clip(achieved, glo, ghi).astype(np.float32),
                np.clip(desired, glo, ghi).astype(np.float32))


class LearnedEnv(gym.Wrapper):
    """The environment as the learned policy's network sees it, for training: observations
    through :class:`PolicyInputs`, actions the residual (composed with the planner's action of
    the same step, :func:`compose`). Stateful; :meth:`reset` restarts the inputs."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        full = env.observation_space
        if not isinstance(full, spaces.Dict) or not isinstance(full["observation"], spaces.Box):
            raise ValueError(f"LearnedEnv wraps NeedleRegrasp-v0's Dict observation, got {full}")
        space = full["observation"]
        lo, hi = ob.bounds()
        jlo = [lo[ob.LAYOUT["jaw1"]][0], lo[ob.LAYOUT["jaw2"]][0]]
        jhi = [hi[ob.LAYOUT["jaw1"]][0], hi[ob.LAYOUT["jaw2"]][0]]
        extra_lo = np.concatenate([jlo, [0.0], -np.ones(4), -np.ones(act.ACTION_SIZE),
                                   np.zeros(len(PHASES))])
        extra_hi = np.concatenate([jhi, [1.0], np.ones(4), np.ones(act.ACTION_SIZE),
                                   np.ones(len(PHASES))])
        self.observation_space = spaces.Dict({
            **full.spaces,
            "observation": spaces.Box(np.concatenate([space.low, extra_lo]).astype(np.float32),
                                      np.concatenate([space.high, extra_hi]).astype(np.float32),
                                      dtype=np.float32),
        })
        self.inputs = PolicyInputs.for_env(env)

    def reset(self, **kwargs: Any):
        self.inputs.reset()
        obs, info = self.env.reset(**kwargs)
        return self.inputs(obs), info

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(
            compose(self.inputs.planner_action, action, self.inputs.planner.phase))
        return self.inputs(obs), reward, terminated, truncated, info


def wrap_env(env: gym.Env) -> gym.Env:
    """The environment as the learned policy's network sees it (training)."""
    return LearnedEnv(env)


# ----------------------------------------------------------------------------- features
def _rot_from6(v: th.Tensor) -> th.Tensor:
    """Batched rotation matrices (..., 3, 3) from the 6-D representation (two columns)."""
    a, b = v[..., :3], v[..., 3:6]
    x = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b = b - x * (x * b).sum(-1, keepdim=True)
    y = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    z = th.linalg.cross(x, y)
    return th.stack([x, y, z], dim=-1)


def _apply(R: th.Tensor, p: th.Tensor) -> th.Tensor:
    return (R @ p.unsqueeze(-1)).squeeze(-1)


def _unit(v: th.Tensor) -> th.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-8)


def _rotvec(R: th.Tensor) -> th.Tensor:
    """Batched rotation vectors (log map) of rotation matrices."""
    w = 0.5 * th.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0],
                        R[:, 1, 0] - R[:, 0, 1]], dim=-1)
    s = w.norm(dim=-1, keepdim=True)
    c = ((R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0) * 0.5).unsqueeze(-1)
    angle = th.atan2(s, c)
    return w * th.where(s > 1e-6, angle / s.clamp_min(1e-6), th.ones_like(s))


FEATURES_DIM = 12 + 6 + 3 + 2 + 18 + 5 + 12 + 12 + 8 + 8 + 3 + 2 + PLANNER_SIZE


class RegraspFeatures(BaseFeaturesExtractor):
    """Parameter-free geometric features of the policy's observation dict.

    An SB3 features extractor (batched tensors in, ``(batch, FEATURES_DIM)`` out); see the
    module docstring for the list.
    """

    def __init__(self, observation_space: spaces.Dict) -> None:
        super().__init__(observation_space, FEATURES_DIM)
        shape = observation_space["observation"].shape
        n = shape[0] if shape else 0
        if n != AUGMENTED_SIZE:
            raise ValueError(f"RegraspFeatures expects the policy's observation "
                             f"({AUGMENTED_SIZE} entries), got {n}")

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        o = observations["observation"]
        ag, dg = observations["achieved_goal"], observations["desired_goal"]
        L, S, F = ob.LAYOUT, POS_SCALE, FINE_SCALE
        n = ob.OBS_SIZE
        p1n, R1n = o[:, L["est_pos"]], _rot_from6(o[:, L["est_rot"]])
        p12, R12 = o[:, L["ee2_in_ee1_pos"]], _rot_from6(o[:, L["ee2_in_ee1_rot"]])
        R21 = R12.transpose(-1, -2)
        p21 = -_apply(R21, p12)
        R2n = R21 @ R1n
        p2n = _apply(R21, p1n) + p21
        g1 = dg[:, :3]
        g2 = _apply(R21, g1) + p21
        gn = _apply(R1n.transpose(-1, -2), g1 - p1n)             # goal in the needle frame
        cs = _unit(gn[:, :2])
        zero = th.zeros_like(cs[:, 0])
        t_n = th.stack([-cs[:, 1], cs[:, 0], zero], dim=-1)
        t2 = _apply(R2n, t_n)
        # the planned grasp at the goal: b_e - g = d [sin phi cos theta, sin phi sin theta, cos phi]
        plan = o[:, n + HISTORY_SIZE:n + HISTORY_SIZE + PLAN_SIZE]
        planned = plan[:, 0:1]
        ct, st, cp, sp = plan[:, 1], plan[:, 2], plan[:, 3], plan[:, 4]
        v = th.stack([sp * ct, sp * st, cp], dim=-1)
        y_e = -v
        x_e = _unit(th.linalg.cross(y_e, t_n))
        z_e = th.linalg.cross(x_e, y_e)
        R_ne = th.stack([x_e, y_e, z_e], dim=-1)
        R2t = R2n @ R_ne
        p2t = g2 + geo.GRASP_DEPTH * _apply(R2n, v)  # the candidates' d
        R2t = R2t * planned.unsqueeze(-1)                        # zero until planned
        p2t = p2t * planned
        q1, q2 = o[:, L["q1"]].clone(), o[:, L["q2"]].clone()
        q1[:, 2] = q1[:, 2] * 10.0
        q2[:, 2] = q2[:, 2] * 10.0
        jaw1, jaw2 = o[:, L["jaw1"]], o[:, L["jaw2"]]
        prev1, prev2 = o[:, n:n + 1], o[:, n + 1:n + 2]
        est = th.cat([o[:, L["est_state"]], o[:, L["est_valid"]], o[:, L["est_ess"]],
                      o[:, L["est_pos_std"]] * S, o[:, L["est_rot_std"]]], dim=-1)
        eye = th.eye(3, dtype=o.dtype).expand_as(R2t)
        rv = _rotvec(th.where(planned.unsqueeze(-1) > 0.5, R2t, eye))
        return th.cat([
            p2n * S, R2n.flatten(1), g2 * S, th.tanh(g2 * F), t2, cs,
            p2t * S, th.tanh(p2t * F), R2t.flatten(1), rv, plan,
            p21 * S, R21.flatten(1), q1, q2,
            jaw1, jaw2, prev1, prev2, (jaw2 - prev2) * 5.0, (jaw1 - prev1) * 5.0,
            o[:, L["jaw1_set"]], o[:, L["jaw2_set"]], est,
            (ag[:, :3] - g1) * S, ag[:, 3:4], dg[:, 3:4],
            o[:, n + HISTORY_SIZE + PLAN_SIZE:n + HISTORY_SIZE + PLAN_SIZE + PLANNER_SIZE],
        ], dim=-1)


# ------------------------------------------------------------------------------ policy
class LearnedPolicy(Policy):
    """Deterministic policy from an SB3 checkpoint saved by ``scripts/train.py``.

    :param path: the checkpoint: a ``.zip`` file, or a directory holding ``model.zip``.
    :param env: the environment it will act in (its needle/wire constants are used for the grasp
        planning of :class:`PolicyInputs`; default: the package defaults).
    :param sb3_policy: instead of ``path``, an in-memory SB3 policy (used during training).
    :raises FileNotFoundError: the checkpoint does not exist.
    :raises ValueError: the file is not a readable checkpoint of this environment's policy.
    """

    name = "learned"

    def __init__(self, path: str | pathlib.Path | None = DEFAULT_CHECKPOINT,
                 env: gym.Env | None = None, sb3_policy: Any = None) -> None:
        self.trained_radii: tuple[float, ...] | None = None
        self.radius_record: pathlib.Path | None = None
        self._radius_warned = False
        self._actor: Any = None
        if sb3_policy is not None:
            self.path, self.policy = None, sb3_policy
        else:
            self.path = resolve_checkpoint(path)
            self.policy = load_sb3_policy(self.path)
            self.trained_radii, self.radius_record = trained_needle_radii(self.path)
            self._actor = trace_actor(self.policy)
        self.constant = None if self.path is None else constant_residual(self.policy)
        """The network's residual when it is the same for every observation (a loaded
        checkpoint whose output layer is exactly zero: :func:`constant_residual`), else
        ``None``."""
        self.inputs = PolicyInputs.for_env(env)
        if env is not None:
            self.check_env(env)

    def reset(self) -> None:
        self.inputs.reset()

    def status(self) -> dict[str, Any]:
        """The status of the planner it corrects (:meth:`ScriptedPlanner.status`)."""
        return self.inputs.planner.status()

    def check_env(self, env: gym.Env) -> None:
        """Raise ``ValueError`` unless ``env``'s spaces are the ones this policy was trained on
        and its planner was built for ``env``'s needle, wire and grasp box
        (:meth:`policies.scripted.ScriptedPlanner.check_env`); warn (once per policy) if its
        needle radius is not one the policy was trained with."""
        space = env.observation_space
        where = self.path if self.path is not None else "the learned policy"
        if not isinstance(space, spaces.Dict) or "observation" not in space.spaces:
            raise ValueError(f"{where}: the environment's observation space is a "
                             f"{type(space).__name__}, not NeedleRegrasp-v0's observation dict")
        shape = space["observation"].shape
        if shape != (ob.OBS_SIZE,):
            hint = (": the environment was made with goal_in_observation=True, which the "
                    "policy was not trained on; make it without" if shape == (
                        ob.OBS_SIZE_WITH_GOAL,) else "")
            raise ValueError(f"{where}: the environment's observation vector has shape {shape}, "
                             f"not the NeedleRegrasp-v0 layout's ({ob.OBS_SIZE},){hint}")
        if env.action_space.shape != self.policy.action_space.shape:
            raise ValueError(f"{where}: action space {env.action_space} does not match the "
                             f"policy's {self.policy.action_space}")
        self.inputs.planner.check_env(env)
        radius = getattr(env.unwrapped, "needle_radius", None)
        trained = self.trained_radii
        if (trained and isinstance(radius, (int, float)) and not self._radius_warned
                and not any(math.isclose(radius, r, rel_tol=1e-6) for r in trained)):
            self._radius_warned = True
            source = (f"as its record {self.radius_record} says" if self.radius_record
                      else "the default: no record beside it says otherwise")
            warnings.warn(f"learned policy {self.path} was trained with needle radius "
                          f"{_mm(trained)} mm ({source}), but the environment's needle radius "
                          f"is {_mm((radius,))} mm: it may fail there", UserWarning,
                          stacklevel=2)

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """The planner's action with the network's residual (:func:`compose`); in the phases
        where :func:`compose` leaves the planner's action alone the network is not run, nor
        anywhere when its residual is the same for every observation (:attr:`constant`: then
        neither are its inputs computed)."""
        if self.constant is not None:
            self.inputs.planner_step(observation)
            return compose(self.inputs.planner_action, self.constant, self.inputs.planner.phase)
        aug = self.inputs(observation)
        phase = self.inputs.planner.phase
        if phase not in RESIDUAL_PHASES:
            return compose(self.inputs.planner_action, np.zeros(act.ACTION_SIZE, np.float32), phase)
        return compose(self.inputs.planner_action, self.act_augmented(aug), phase)

    def act_augmented(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """The network's residual for an observation already passed through
        :class:`PolicyInputs`.

        The SB3 policy's deterministic forward pass (``policy(obs, deterministic=True)``, on
        the tensors of its public ``obs_to_tensor``), clipped to [-1, 1]. Not
        ``policy.predict``: it maps the tanh output ``a`` through ``unscale_action``,
        ``-1 + 0.5 (a + 1) 2``, which for the [-1, 1] action box is the identity only up to
        float32 rounding (about 6e-8) and would change the actions' last bits. A loaded
        checkpoint runs the same computation through its traced actor (:func:`trace_actor`).
        """
        batch, _ = self.policy.obs_to_tensor(
            {k: np.asarray(v, dtype=np.float32) for k, v in observation.items()})
        with th.no_grad():
            if self._actor is not None and batch["observation"].shape[0] == 1:
                a = self._actor(*(batch[k] for k in ACTOR_INPUTS))
            else:
                a = self.policy(batch, deterministic=True)
        a = a[0].cpu().numpy().astype(np.float32)
        if not np.all(np.isfinite(a)):
            raise RuntimeError("learned policy produced a non-finite action")
        return np.clip(a, -1.0, 1.0)


def _mm(radii: tuple[float, ...]) -> str:
    return " or ".join(f"{r * 1e3:g}" for r in radii)


def resolve_checkpoint(path: str | pathlib.Path | None) -> pathlib.Path:
    """The checkpoint file for ``path`` (a ``.zip``, or a directory holding ``model.zip``).

    :raises FileNotFoundError: ``path`` does not exist.
    :raises ValueError: ``path`` is a directory without ``model.zip``.
    """
    if path is None:
        raise ValueError("no checkpoint path given")
    p = pathlib.Path(path)
    if p.is_dir():
        if not (p / "model.zip").is_file():
            runs = sorted(d.name for d in p.iterdir() if (d / "model.zip").is_file())
            hint = (f"; its run directories: {', '.join(runs)}" if runs else
                    "; a run directory of scripts/train.py holds one")
            raise ValueError(f"learned-policy checkpoint directory {p} holds no model.zip{hint}")
        p = p / "model.zip"
    if not p.is_file():
        raise FileNotFoundError(f"learned-policy checkpoint not found: {p}")
    return p


def _one_line(exc: BaseException, limit: int = 240) -> str:
    """``Type: message`` of an exception on one line, at most about ``limit`` characters."""
    text = " ".join(str(exc).split())
    if len(text) > limit:
        text = text[:limit].rstrip() + " ..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _load_reason(exc: BaseException) -> str:
    """Why a checkpoint did not load, on one line. torch's refusal of a ``policy.pth`` that is
    not plain tensors is reduced to its cause: the rest of its message advises loading with
    ``weights_only=False``, which would run whatever code the file holds."""
    text = str(exc)
    if text.startswith("Weights only load failed"):
        cause = text.split("WeightsUnpickler error:", 1)[-1].split("Check the documentation")[0]
        cause = " ".join(cause.split()) or "an entry that is not a tensor"
        return (f"its policy.pth is not plain tensors (torch's safe loader: {cause}): damaged, "
                "or not written by stable-baselines3; do not load it with weights_only=False")
    return _one_line(exc)


def _check_archive(path: pathlib.Path) -> None:
    """Raise ``ValueError`` naming ``path`` unless it is an intact zip archive with the entries
    of an SB3 checkpoint: ``data`` (a JSON object naming the policy class and the spaces) and
    ``policy.pth``."""
    what = f"learned-policy checkpoint {path}"
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{what} is not a zip archive (truncated, corrupt or another kind of "
                         "file); a checkpoint is the model.zip that scripts/train.py writes")
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            if "data" not in names:
                shown = ", ".join(sorted(names)[:5]) or "nothing"
                raise ValueError(f"{what} is not a stable-baselines3 checkpoint: the archive has "
                                 f"no 'data' entry (it holds {shown})")
            text = archive.read("data")
            damaged = archive.testzip()  # reads every entry, checking its CRC
            if damaged is not None:
                raise zipfile.BadZipFile(f"entry {damaged!r} fails its CRC check")
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as exc:
        raise ValueError(f"{what} is a damaged zip archive ({_one_line(exc)})") from exc
    try:
        data = json.loads(text.decode("utf-8"))
    except ValueError as exc:  # UnicodeDecodeError, JSONDecodeError
        raise ValueError(f"{what} is not a stable-baselines3 checkpoint: its 'data' entry is "
                         f"not JSON ({_one_line(exc)})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{what} is not a stable-baselines3 checkpoint: its 'data' entry is "
                         "not a JSON object")
    missing = [k for k in ("policy_class", "observation_space", "action_space") if k not in data]
    if missing:
        raise ValueError(f"{what} is not a stable-baselines3 checkpoint: its 'data' entry "
                         f"lacks {missing}")
    if "policy.pth" not in names:
        raise ValueError(f"{what} has no policy weights (no 'policy.pth' entry)")


def load_sb3_policy(path: str | pathlib.Path) -> Any:
    """The SB3 policy network stored in a checkpoint zip (any off-policy algorithm), in eval mode
    on the CPU. Only the policy is rebuilt: no replay buffer, no environment.

    Loading unpickles the policy class and spaces stored in the zip (as SB3 does): load only
    checkpoints from a source you trust.

    :raises FileNotFoundError: the file does not exist.
    :raises ValueError: naming the file and the problem: not a zip archive, damaged, not an SB3
        checkpoint, unreadable with these library versions, weights that do not fit, or a
        checkpoint of another observation/action layout.
    """
    from stable_baselines3.common.save_util import load_from_zip_file

    path = resolve_checkpoint(path)
    what = f"learned-policy checkpoint {path}"
    _check_archive(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # entries SB3 cannot unpickle are checked below
            loaded, params, _ = load_from_zip_file(path, device="cpu")
    except Exception as exc:  # weights or pickles that do not load
        raise ValueError(f"{what} cannot be read ({_load_reason(exc)})") from exc
    data: dict[str, Any] = loaded or {}
    unread = [k for k in ("policy_class", "observation_space", "action_space") if k not in data]
    if unread:
        raise ValueError(f"{what} cannot be read with the installed libraries: its {unread} "
                         "could not be unpickled (saved by another version?)")
    space, action_space = data["observation_space"], data["action_space"]
    vector = (space["observation"] if isinstance(space, spaces.Dict)
              and "observation" in space.spaces else None)
    got = vector.shape[0] if vector is not None and vector.shape else None
    if got != AUGMENTED_SIZE or getattr(action_space, "shape", None) != (14,):
        raise ValueError(f"{what} was trained for another observation/action layout "
                         f"(observation {got} entries, expected {AUGMENTED_SIZE}; action "
                         f"{getattr(action_space, 'shape', None)}, expected (14,))")
    if "policy" not in params:
        raise ValueError(f"{what} has no policy weights (no 'policy.pth' entry)")
    try:
        policy = data["policy_class"](space, action_space, lambda _: 0.0,
                                      **dict(data.get("policy_kwargs") or {}))
        policy.load_state_dict(params["policy"])
    except Exception as exc:  # weights of another network, a class that does not build
        raise ValueError(f"{what}: its weights do not fit the policy it describes "
                         f"({_one_line(exc)})") from exc
    policy.set_training_mode(False)
    return policy


ACTOR_INPUTS = ("observation", "achieved_goal", "desired_goal")
"""The observation keys the traced actor (:func:`trace_actor`) takes, in order."""


class _ActorOnTensors(th.nn.Module):
    """The deterministic actor of an SB3 off-policy policy on its three observation tensors
    (what ``policy(obs, deterministic=True)`` computes), for tracing."""

    def __init__(self, policy: Any) -> None:
        super().__init__()
        self.actor = policy.actor

    def forward(self, observation: th.Tensor, achieved_goal: th.Tensor,
                desired_goal: th.Tensor) -> th.Tensor:
        return self.actor({"observation": observation, "achieved_goal": achieved_goal,
                           "desired_goal": desired_goal})


def constant_residual(policy: Any) -> np.ndarray | None:
    """The residual ``(14,)`` float32 that a deterministic actor gives for every observation,
    or ``None`` when it is not constant.

    The actor's head (``actor.mu``) ends in a ``Linear`` layer and a ``Tanh``. When that layer's
    weights are all exactly zero, its output is its bias whatever the (finite) features are
    (the products with zero weights are zeros), so the actor's output is ``tanh(bias)``. That is
    the network's own output in value; it may differ only in the sign bit of a zero entry
    (``0 * x`` is ``-0.0`` for a negative ``x``), which adding the residual to the planner's
    command does not show. Behaviour cloning's zero residual (the trainer's initialisation,
    ``policies/training``) is such a network: the policy then acts as its planner and need not
    compute the network's inputs.
    """
    mu = getattr(getattr(policy, "actor", None), "mu", None)
    if not isinstance(mu, th.nn.Sequential) or len(mu) < 2:
        return None
    last, squash = mu[-2], mu[-1]
    if not isinstance(last, th.nn.Linear) or not isinstance(squash, th.nn.Tanh):
        return None
    with th.no_grad():
        if bool(th.any(last.weight != 0)):
            return None
        bias = last.bias if last.bias is not None else th.zeros(last.out_features)
        c = th.tanh(bias.to(th.float32)).cpu().numpy()
    if c.shape != (act.ACTION_SIZE,) or not np.all(np.isfinite(c)):
        return None
    return np.clip(c, -1.0, 1.0).astype(np.float32)


def trace_actor(policy: Any) -> Any:
    """The policy's deterministic actor traced by TorchScript for one observation at a time,
    or ``None`` where it cannot be traced (a policy without a single ``actor``, as SB3's
    off-policy algorithms have).

    The same tensor operations in the same order on the CPU as the Python module (the JIT
    fuses no CPU kernels), without the interpreter's cost per operation (for one observation
    the network's time is mostly the feature extractor's ~100 small operations): half the time
    per call measured alone, about a quarter less inside an episode's loop. The weights are
    shared with ``policy``: use it only for a policy that is no longer trained (a loaded
    checkpoint).
    """
    actor = getattr(policy, "actor", None)
    space = getattr(policy, "observation_space", None)
    if not isinstance(actor, th.nn.Module) or not isinstance(space, spaces.Dict) \
            or set(space.spaces) != set(ACTOR_INPUTS):
        return None
    example = tuple(th.zeros((1, *(space[k].shape or ())), dtype=th.float32)
                    for k in ACTOR_INPUTS)
    try:
        with th.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return th.jit.trace(_ActorOnTensors(policy).eval(), example, check_trace=False)
    except Exception:  # noqa: BLE001 - any module the tracer cannot follow runs eagerly
        return None


# ---------------------------------------------------------------------- training record
def trained_needle_radii(checkpoint: str | pathlib.Path
                         ) -> tuple[tuple[float, ...], pathlib.Path | None]:
    """The needle radii (m) a checkpoint was trained with, from the run record beside it.

    The record is ``config.yaml`` (the resolved training config keyed by env id), else
    ``meta.json`` (its ``config``). The radius is the key ``needle_radius_mm``, or, in records of
    older configs, ``env_kwargs.needle_radius`` (m); each of ``variants`` may set its own in its
    ``env_kwargs``. Without a record, or a record that says nothing, it is the environment's
    default (:data:`regrasp_env.geometry.DEFAULT_NEEDLE_RADIUS`, 5.4 mm). An unreadable record is
    a warning naming it, and the default.

    :return: the distinct radii (sorted), and the record they were read from (or ``None``).
    """
    run = pathlib.Path(checkpoint).parent
    for name in ("config.yaml", "meta.json"):
        record = run / name
        if not record.is_file():
            continue
        try:
            return _radii(_record_config(record)), record
        except (ConfigError, ValueError, TypeError, OSError) as exc:
            warnings.warn(f"cannot read the needle radius from the training record {record} "
                          f"({_one_line(exc)}); assuming {geo.DEFAULT_NEEDLE_RADIUS * 1e3:g} mm",
                          UserWarning, stacklevel=2)
            return (geo.DEFAULT_NEEDLE_RADIUS,), None
    return (geo.DEFAULT_NEEDLE_RADIUS,), None


def _record_config(record: pathlib.Path) -> Mapping[str, Any]:
    """The training config in a run record (``config.yaml`` keyed by env id, or ``meta.json``)."""
    if record.suffix == ".json":
        raw = json.loads(record.read_text(encoding="utf-8"))
        cfg = raw.get("config") if isinstance(raw, dict) else None
    else:
        raw = read_yaml(record)
        cfg = {}
        if isinstance(raw, Mapping):
            for section in raw.values():  # the default section, then the env's (one in a record)
                if isinstance(section, Mapping):
                    cfg = {**cfg, **section}
    if not isinstance(cfg, Mapping):
        raise ValueError("it holds no training config")
    return cfg


def _radii(cfg: Mapping[str, Any]) -> tuple[float, ...]:
    """The distinct needle radii (m) of a training config (see :func:`trained_needle_radii`)."""
    def metres(kwargs: Any, fallback: float) -> float:
        value = kwargs.get("needle_radius") if isinstance(kwargs, Mapping) else None
        return fallback if value is None else float(value)

    base = (float(cfg["needle_radius_mm"]) / 1000.0 if cfg.get("needle_radius_mm") is not None
            else metres(cfg.get("env_kwargs"), geo.DEFAULT_NEEDLE_RADIUS))
    variants = cfg.get("variants") or []
    radii = {metres(v.get("env_kwargs") if isinstance(v, Mapping) else None, base)
             for v in variants} or {base}
    for r in radii:
        if not (math.isfinite(r) and r > 0):
            raise ValueError(f"needle radius {r!r} is not a positive number")
    return tuple(sorted(radii))
