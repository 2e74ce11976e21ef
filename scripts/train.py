"""Train the learned regrasp policy on ``NeedleRegrasp-v0``: demonstrations of the scripted
planner, behaviour cloning and DAgger, then TD3 + HER fine-tuning (stable-baselines3).

    python scripts/train.py                                   # configs/train/td3_her.yaml defaults
    python scripts/train.py --tracker cpfrp --out runs/cpfrp --set total_timesteps=50000
    python scripts/train.py --set bc_epochs=10 --set env_kwargs.keypoint_noise_px=3

The policy is :class:`policies.learned.LearnedPolicy` (its inputs, the planned grasp and the jaw
history, and its features are documented there). Stages, each followed by an evaluation on the
fixed seeds ``eval_seed + i`` (a row of ``log.csv``):

1. ``demos``: the :class:`Teacher` (the scripted planner in a form whose action is a function of
   the policy's inputs) on seeds ``demo_seed + i``; in a fraction of the episodes PSM2's
   executed motion gets Gaussian noise while it heads for the far pre-grasp (DART), the label
   staying the teacher's clean action.
2. ``bc``: behaviour cloning of the TD3 actor (MSE to the teacher's actions).
3. ``dagger``: rounds of rollouts of the cloned policy, labelled by the teacher, aggregated and
   cloned again.
4. ``rl``: TD3 with a :class:`~stable_baselines3.HerReplayBuffer` ("future" relabelling)
   pre-filled with every transition so far; the critic is pre-trained on that buffer, the actor
   then stays frozen for ``critic_warmup_steps`` updates and afterwards minimises the TD3+BC loss
   ``-rl_weight Q / mean|Q| + bc_weight |pi(s_d) - a_d|^2`` over teacher pairs, with a Q-filter
   (Nair et al. 2018; off by default). TD targets are clipped to the returns that the -1/0
   reward allows, ``[-1/(1-gamma), 0]`` (as in OpenAI baselines' HER). The reward is the
   environment's, but only a success ends an episode for the learner: a failure is treated as a
   time-out (:class:`FailureAsTimeout`), otherwise a failure that ends the episode early would
   be worth more than the -1s on the way to a success.

Conditions: ``tracker`` and ``env_kwargs`` make one environment; ``variants`` (a list of
``{tracker, env_kwargs}`` mappings over those) makes every episode run in one of several, drawn
from its seed (:class:`EnvVariants`): ``configs/train/td3_her_noisy.yaml`` trains the committed
noise-robust policy this way over the trackers and noise levels of the paper's Table I.

Outputs in ``--out`` (default ``runs/td3_her_<tracker>_seed<seed>``): ``model.zip`` (the best
evaluation, ties to the later; an SB3 zip without replay buffer and optimiser moments),
``last_model.zip``, ``config.yaml`` (the exact resolved config), ``meta.json`` (command, seed,
library versions, seeds used, stage timings and outcomes, every evaluation), ``log.csv`` and
``curve.png``. Ctrl-C stops the current stage and saves what exists (``meta.json`` then says
``"interrupted": true``; exit code 130).
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import pathlib
import platform
import shlex
import sys
import time
from collections import Counter
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
import yaml

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import regrasp_env  # noqa: E402,F401  (registers the env)
from policies.learned import (  # noqa: E402
    AUGMENTED_SIZE,
    LearnedPolicy,
    PolicyInputs,
    RegraspFeatures,
    wrap_env,
)
from policies.scripted import ScriptedPlanner  # noqa: E402
from regrasp_env.task import FAILURE_REASONS  # noqa: E402

DEFAULT_CONFIG = ROOT / "configs" / "train" / "td3_her.yaml"
DEFAULT_ENV_ID = "NeedleRegrasp-v0"

DEFAULTS: dict[str, Any] = {
    "tracker": "oracle",          # none, oracle, or a tracker name/config for the tracker wrapper
    "seed": 0,                    # seeds SB3/torch/numpy and the training environment
    "max_episode_steps": 150,
    "env_kwargs": {},             # extra gym.make kwargs (noise levels, ...)
    "variants": [],               # per-episode [{tracker, env_kwargs}, ...] (EnvVariants)
    "demo_episodes": 2000,
    "demo_seed": 100000,
    "demo_noise": 0.3,
    "demo_noise_fraction": 0.5,
    "bc_epochs": 40,
    "bc_batch_size": 256,
    "bc_learning_rate": 1e-3,
    "dagger_rounds": 3,
    "dagger_episodes": 400,
    "dagger_epochs": 15,
    "dagger_seed": 200000,
    "net_arch": [256, 256],
    "total_timesteps": 20000,     # environment steps of TD3 + HER (0: behaviour cloning only)
    "learning_rate": 1e-4,
    "buffer_size": 300000,
    "batch_size": 256,
    "gamma": 0.98,
    "tau": 0.005,
    "train_freq": 1,
    "gradient_steps": 1,
    "policy_delay": 2,
    "action_noise_std": 0.05,
    "target_policy_noise": 0.05,
    "target_noise_clip": 0.1,
    "n_sampled_goal": 4,
    "goal_selection_strategy": "future",
    "critic_warmup_steps": 5000,
    "critic_pretrain_steps": 5000,
    "rl_weight": 0.05,
    "bc_weight": 1.0,
    "q_filter": False,
    "clip_return": True,          # clip TD targets to [-1/(1-gamma), 0] (as baselines' HER)
    "eval_freq": 5000,
    "eval_episodes": 100,
    "eval_seed": 500000,
}

_NONNEG_INT = ("demo_episodes", "bc_epochs", "dagger_rounds", "dagger_episodes",
               "dagger_epochs", "total_timesteps", "critic_warmup_steps",
               "critic_pretrain_steps", "demo_seed", "dagger_seed", "eval_seed", "seed")
_POS_INT = ("max_episode_steps", "bc_batch_size", "buffer_size", "batch_size", "train_freq",
            "gradient_steps", "policy_delay", "n_sampled_goal", "eval_freq", "eval_episodes")
_NONNEG_FLOAT = ("demo_noise", "action_noise_std", "target_policy_noise", "target_noise_clip",
                 "rl_weight", "bc_weight")
_POS_FLOAT = ("bc_learning_rate", "learning_rate")


# ------------------------------------------------------------------------------ config
def load_config(path: str | pathlib.Path, env_id: str) -> dict[str, Any]:
    """Built-in defaults, then the file's ``default`` section, then its ``env_id`` section."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training config not found: {path}")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"training config {path} is not valid YAML: {exc}") from exc
    if not isinstance(raw, dict):
        raise ValueError(f"training config {path} must be a mapping keyed by env id")
    cfg = copy.deepcopy(DEFAULTS)
    for section in ("default", env_id):
        part = raw.get(section) or {}
        if not isinstance(part, dict):
            raise ValueError(f"section {section!r} of {path} must be a mapping")
        _merge(cfg, part, f"{path}:{section}")
    return cfg


def _merge(cfg: dict[str, Any], part: dict[str, Any], where: str) -> None:
    for key, value in part.items():
        if key not in DEFAULTS:
            raise ValueError(f"unknown training option {key!r} in {where}; known: "
                             f"{', '.join(sorted(DEFAULTS))}")
        if key == "env_kwargs":
            if not isinstance(value, dict):
                raise ValueError(f"env_kwargs in {where} must be a mapping")
            cfg["env_kwargs"] = {**cfg["env_kwargs"], **value}
        else:
            cfg[key] = value


def apply_overrides(cfg: dict[str, Any], items: list[str]) -> dict[str, Any]:
    """Apply ``key=value`` overrides (values parsed as YAML; ``env_kwargs.name=value``)."""
    cfg = copy.deepcopy(cfg)
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        key = key.strip()
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ValueError(f"--set {key}: cannot parse value {text!r}: {exc}") from exc
        if key.startswith("env_kwargs."):
            cfg["env_kwargs"] = {**cfg["env_kwargs"], key.split(".", 1)[1]: value}
        else:
            _merge(cfg, {key: value}, "--set")
    return cfg


def validate_config(cfg: dict[str, Any]) -> dict[str, Any]:
    def bad(key, why):
        raise ValueError(f"training option {key}={cfg[key]!r}: {why}")

    for key in _NONNEG_INT + _POS_INT:
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, int):
            bad(key, "must be an integer")
        if v < (1 if key in _POS_INT else 0):
            bad(key, f"must be {'>= 1' if key in _POS_INT else '>= 0'}")
    for key in _NONNEG_FLOAT + _POS_FLOAT + ("gamma", "tau", "demo_noise_fraction"):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            bad(key, "must be a finite number")
        cfg[key] = float(v)
        if v < 0 or (key in _POS_FLOAT and v == 0):
            bad(key, "must be > 0" if key in _POS_FLOAT else "must be >= 0")
    for key in ("gamma", "tau", "demo_noise_fraction"):
        if not 0.0 <= cfg[key] <= 1.0:
            bad(key, "must be in [0, 1]")
    arch = cfg["net_arch"]
    if (not isinstance(arch, list) or not arch
            or not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in arch)):
        bad("net_arch", "must be a non-empty list of positive integers")
    if cfg["goal_selection_strategy"] not in ("future", "final", "episode"):
        bad("goal_selection_strategy", "must be future, final or episode")
    for key in ("q_filter", "clip_return"):
        if not isinstance(cfg[key], bool):
            bad(key, "must be true or false")
    if cfg["tracker"] is not None and not isinstance(cfg["tracker"], (str, dict)):
        bad("tracker", "must be a tracker name, a config path or a mapping")
    variants = cfg["variants"]
    if not isinstance(variants, list):
        bad("variants", "must be a list of mappings with keys tracker and/or env_kwargs")
    for i, v in enumerate(variants):
        if not isinstance(v, dict) or set(v) - {"tracker", "env_kwargs"}:
            raise ValueError(f"training option variants[{i}]={v!r}: must be a mapping with keys "
                             "tracker and/or env_kwargs")
        if not isinstance(v.get("env_kwargs", {}), dict):
            raise ValueError(f"training option variants[{i}].env_kwargs must be a mapping")
    if cfg["demo_episodes"] == 0 and cfg["total_timesteps"] == 0:
        raise ValueError("nothing to train: demo_episodes and total_timesteps are both 0")
    return cfg


def library_versions() -> dict[str, str]:
    import gymnasium
    import pybullet  # noqa: F401
    import stable_baselines3

    out = {"python": platform.python_version(), "numpy": np.__version__,
           "torch": th.__version__, "gymnasium": gymnasium.__version__,
           "stable_baselines3": stable_baselines3.__version__}
    try:
        from importlib.metadata import version

        out["pybullet"] = version("pybullet")
        out["needle-regrasp"] = version("needle-regrasp")
    except Exception:  # pragma: no cover (not installed as a distribution)
        pass
    return out


# ---------------------------------------------------------------------------- envs
class FailureAsTimeout(gym.Wrapper):
    """Only a success terminates; an episode that a failure (collision, drop, ...) ends is
    reported as truncated, so that TD3 bootstraps there instead of treating it as terminal.

    With the sparse -1/0 reward a terminal failure is worth 0 from then on, more than the -1s on
    the way to a success: the critic would learn that crashing early pays. As a truncation the
    failed state keeps the value of going on (the standard HER setting, as in the Fetch tasks,
    where only time ends an episode)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated and not info.get("is_success", False):
            terminated, truncated = False, True
        return obs, reward, terminated, truncated, info


class EnvVariants(gym.Env):
    """One environment made of several variants of it (trackers, noise levels): each episode
    runs in one variant, drawn from the reset seed (so a seeded episode is reproducible and the
    same seed always gives the same variant); an unseeded reset draws a seed from the mixture's
    own generator, which every seeded reset re-seeds (as gymnasium's ``np_random``). Variants
    are created on first use.

    Spaces, the reward function and the constants a policy reads (``needle_radius``,
    ``wire_radius``, ``box``) are the first variant's; all variants must share the spaces.
    """

    metadata = {"render_modes": []}

    def __init__(self, makers: list) -> None:
        if not makers:
            raise ValueError("EnvVariants needs at least one variant")
        self._makers = list(makers)
        self._envs: list[gym.Env | None] = [None] * len(makers)
        first = self._get(0)
        self.observation_space = first.observation_space
        self.action_space = first.action_space
        u = first.unwrapped
        self.needle_radius, self.wire_radius, self.box = u.needle_radius, u.wire_radius, u.box
        self._rng: np.random.Generator | None = None
        self.current = 0

    def _get(self, i: int) -> gym.Env:
        if self._envs[i] is None:
            env = self._makers[i]()
            if i and (env.observation_space != self._envs[0].observation_space
                      or env.action_space != self._envs[0].action_space):
                raise ValueError(f"variant {i} has other spaces than variant 0")
            self._envs[i] = env
        return self._envs[i]

    def variant_of(self, seed: int) -> int:
        return int(np.random.default_rng([int(seed), 7919]).integers(len(self._makers)))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None:
            if self._rng is None:
                self._rng = np.random.default_rng()
            seed = int(self._rng.integers(2**31 - 1))
        else:
            self._rng = np.random.default_rng(int(seed))
        self.current = self.variant_of(seed)
        obs, info = self._get(self.current).reset(seed=int(seed), options=options)
        info["variant"] = self.current
        return obs, info

    def step(self, action):
        return self._get(self.current).step(action)

    def compute_reward(self, achieved_goal, desired_goal, info):
        return self._get(0).unwrapped.compute_reward(achieved_goal, desired_goal, info)

    def close(self) -> None:
        for env in self._envs:
            if env is not None:
                env.close()


def _make_one(env_id: str, tracker, max_steps: int, env_kwargs: dict[str, Any]) -> gym.Env:
    if isinstance(tracker, str) and tracker.lower() == "none":
        tracker = None
    return gym.make(env_id, tracker=tracker, max_episode_steps=max_steps, **env_kwargs)


def make_raw_env(cfg: dict[str, Any], env_id: str) -> gym.Env:
    """The environment of ``cfg``: one ``gym.make``, or :class:`EnvVariants` over
    ``cfg["variants"]`` (each a ``tracker`` and ``env_kwargs`` over the base config's)."""
    if not cfg["variants"]:
        return _make_one(env_id, cfg["tracker"], cfg["max_episode_steps"], cfg["env_kwargs"])
    makers = []
    for v in cfg["variants"]:
        tracker = v.get("tracker", cfg["tracker"])
        kwargs = {**cfg["env_kwargs"], **(v.get("env_kwargs") or {})}
        makers.append(lambda t=tracker, k=kwargs: _make_one(env_id, t, cfg["max_episode_steps"],
                                                            k))
    return EnvVariants(makers)


def make_train_env(cfg: dict[str, Any], env_id: str) -> gym.Env:
    return FailureAsTimeout(wrap_env(make_raw_env(cfg, env_id)))


# ------------------------------------------------------------------------- experts
class Teacher(ScriptedPlanner):
    """The scripted planner reshaped into a teacher whose action is a function of what the
    learned policy observes (the observation as augmented by
    :class:`~policies.learned.PolicyInputs`: the previous jaw angles and the planned grasp), so
    that behaviour cloning can fit it and DAgger can ask it about any state. The planner's own
    action is not such a function, twice over:

    * its phase is hidden state: it idles for a step where a phase ends (identical observations
      get "wait" then "close", "wait" then "release"), and once in "release" it keeps releasing
      whatever happens. Here each step's decision is read off the state: release when PSM2's jaw
      rests on the wire (closed, and not moving since the previous step), keep closing while the
      jaw closes at the grasp, close when PSM2 has converged onto the grasp, else servo with the
      jaw open (hold still until a grasp is planned);
    * a stop-and-go waypoint: it servos to the far pre-grasp until converged and then drives
      along the jaw axis, so that just short of the waypoint the action jumps from "creep back"
      to "go forward", which a regressor blurs into a fixed point where PSM2 hovers. Here the
      servo target is the grasp backed off along the jaw axis by
      ``far * clip((m - funnel_lo) / (funnel_hi - funnel_lo), 0, 1)`` with
      ``m = max(offset from the jaw axis / 1 mm, rotation error / 0.1 rad)``: the far pre-grasp
      while PSM2 is misaligned, sliding continuously onto the grasp as it aligns.

    Under noise the tolerances (the funnel's 1 mm / 0.1 rad scales, convergence, "at the grasp")
    widen by ``spread_gain`` times the tracker's reported spread (``est_pos_std``,
    ``est_rot_std``; zero for the oracle, so there the teacher is unchanged): a tracked estimate
    jitters from frame to frame by about its spread, and a teacher that waits for convergence
    below that jitter never closes.

    The grasp (chosen by :meth:`policies.planning.GraspPlanner.plan`, in the observation), the
    servo (:meth:`~policies.planning.GraspPlanner.servo`) and the jaw commands are the
    planner's.
    """

    funnel_lo = 0.3
    funnel_hi = 1.0
    at_grasp_pos = 0.5e-3   # keep closing while within these of the grasp (m, rad)
    at_grasp_rot = 0.05
    spread_gain = 3.0       # tolerances + spread_gain * the estimate's reported spread

    def reset(self) -> None:
        super().reset()
        self.last_back = math.inf
        self.decision = "hold"

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        from regrasp_env import geometry as geo
        from regrasp_env import observation as ob
        from regrasp_env.actions import JAW_OPEN

        vec = np.asarray(observation["observation"], dtype=float)
        if vec.shape != (AUGMENTED_SIZE,):
            raise ValueError("Teacher.act expects the PolicyInputs-augmented observation")
        o = ob.decode(vec[:ob.OBS_SIZE])
        extra = vec[ob.OBS_SIZE:]
        jaw2, prev2 = float(o["jaw2"][0]), float(extra[1])
        planned, ct, st, cp, sp = extra[2:7]
        a = np.zeros(14)
        a[6], a[13] = -1.0, 1.0                  # PSM1 closed, PSM2 open
        self.last_back = math.inf
        if 1e-9 < jaw2 < JAW_OPEN - 1e-6 and abs(jaw2 - prev2) < 1e-9:
            self.decision = "release"            # PSM2's jaw rests on the wire
            a[6], a[13] = 1.0, -1.0
            return a.astype(np.float32)
        if planned < 0.5:
            self.decision = "hold"               # no grasp planned yet: hold still
            return a.astype(np.float32)
        theta, phi = math.atan2(st, ct), math.atan2(sp, cp)
        P = self.planning
        self.grasp_H_n_e = geo.params_to_pose(
            np.array([P.goal_angle(o), P.candidates.d, theta, phi]), P.needle_radius)
        H_e1_e2 = P.arms_relative(o)
        E = geo.invert_transform(P.needle_estimate(o) @ self.grasp_H_n_e) @ H_e1_e2
        lateral = math.hypot(E[0, 3], E[2, 3])
        rot = float(geo.rotation_angle(E[:3, :3], np.eye(3)))
        closing = jaw2 < prev2 - 1e-9
        # tolerances widen with the tracker's reported spread (zero for the oracle), so that a
        # jittering estimate does not keep PSM2 from committing
        valid = o["est_valid"][0] > 0.5
        s_pos = self.spread_gain * float(o["est_pos_std"][0]) if valid else 0.0
        s_rot = self.spread_gain * float(o["est_rot_std"][0]) if valid else 0.0
        dist = float(np.linalg.norm(E[:3, 3]))
        if closing and dist < self.at_grasp_pos + s_pos and rot < self.at_grasp_rot + s_rot:
            self.decision = "close"              # the jaw is closing at the grasp: go on
            a[13] = -1.0
            return a.astype(np.float32)
        m = max(lateral / (1.0e-3 + s_pos), rot / (0.1 + s_rot))
        back = P.candidates.far * min(max((m - self.funnel_lo)
                                          / (self.funnel_hi - self.funnel_lo), 0.0), 1.0)
        self.last_back = back
        u, done = P.servo(o, self.grasp_H_n_e, back, H_e1_e2)
        done = done or (dist < P.pos_tol + s_pos and rot < P.rot_tol + s_rot)
        if done and back == 0.0 and jaw2 > JAW_OPEN - 1e-6:
            self.decision = "close"              # converged onto the grasp, jaw open: close
            a[13] = -1.0
            return a.astype(np.float32)
        self.decision = "servo"
        a[7:13] = u
        return a.astype(np.float32)


class Episodes:
    """Transitions for BC (``obs`` -> ``label``) and for the replay buffer (``obs``, ``action``,
    ``next_obs``, ``reward``, ``terminated``, ``truncated``), grouped in episodes."""

    KEYS = ("observation", "achieved_goal", "desired_goal")

    def __init__(self) -> None:
        self.episodes: list[dict[str, Any]] = []

    def __len__(self) -> int:
        return sum(len(e["label"]) for e in self.episodes)

    def extend(self, other: Episodes) -> None:
        self.episodes.extend(other.episodes)

    def bc_tensors(self) -> tuple[dict[str, th.Tensor], th.Tensor]:
        obs = {k: th.as_tensor(np.concatenate([e["obs"][k] for e in self.episodes]))
               for k in self.KEYS}
        labels = th.as_tensor(np.concatenate([e["label"] for e in self.episodes]))
        return obs, labels


def rollout(env: gym.Env, seeds, expert: Teacher, learner: LearnedPolicy | None,
            noise: float, noise_fraction: float, rng: np.random.Generator,
            bar=None) -> tuple[Episodes, dict[str, Any]]:
    """Episodes on ``seeds``: the teacher acts (with DART noise on PSM2's motion in a fraction of
    episodes, while it heads for the far pre-grasp), or ``learner`` acts and the teacher labels.
    ``env`` is the raw environment; observations are stored as the policy sees them."""
    data = Episodes()
    outcomes: Counter = Counter()
    inputs = PolicyInputs.for_env(env)
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        inputs.reset()
        expert.reset()
        noisy = learner is None and noise > 0 and rng.random() < noise_fraction
        rec: dict[str, list] = {"obs": [], "label": [], "action": [], "reward": [],
                                "terminated": [], "truncated": []}
        aug = inputs(obs)
        while True:
            label = expert.act(aug)
            if learner is not None:
                action = learner.act_augmented(aug)
            else:
                action = label.copy()
                if noisy and _far_from_wire(expert, label):
                    action[7:13] = np.clip(action[7:13] + rng.normal(0.0, noise, 6), -1, 1)
            obs, reward, terminated, truncated, info = env.step(action)
            rec["obs"].append(aug)
            rec["label"].append(label)
            rec["action"].append(action)
            success = bool(info["is_success"])              # as FailureAsTimeout
            rec["reward"].append(float(reward))
            rec["terminated"].append(bool(terminated) and success)
            rec["truncated"].append(bool(truncated) or (bool(terminated) and not success))
            aug = inputs(obs)
            if terminated or truncated:
                break
        episode = {
            "obs": {k: np.stack([o[k] for o in rec["obs"]]).astype(np.float32)
                    for k in Episodes.KEYS},
            "final_obs": {k: np.asarray(aug[k], dtype=np.float32) for k in Episodes.KEYS},
            "label": np.stack(rec["label"]).astype(np.float32),
            "action": np.stack(rec["action"]).astype(np.float32),
            "reward": np.asarray(rec["reward"], dtype=np.float32),
            "terminated": np.asarray(rec["terminated"]),
            "truncated": np.asarray(rec["truncated"]),
            "success": bool(info["is_success"]),
        }
        data.episodes.append(episode)
        outcomes["success" if info["is_success"] else (info["failure_reason"] or "timeout")] += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=outcomes["success"], refresh=False)
    return data, dict(outcomes)


def _far_from_wire(expert: Teacher, label: np.ndarray) -> bool:
    """DART noise only while the teacher still heads for the far pre-grasp (PSM2 misaligned,
    away from the wire) and its motion is saturated (so that the last step onto the target,
    which is exact, stays clean)."""
    return (expert.decision == "servo" and expert.last_back >= expert.cands.far
            and np.abs(label[7:13]).max() > 0.999)


def behaviour_clone(actor: th.nn.Module, data: Episodes, epochs: int, batch_size: int,
                    lr: float, rng: np.random.Generator, bar=None) -> float:
    """MSE regression of the actor's action on the expert's labels (clipped to +-0.98, inside
    tanh's range); cosine learning-rate decay. Returns the last epoch's mean loss."""
    obs, labels = data.bc_tensors()
    target = labels.clamp(-0.98, 0.98)
    n = len(target)
    opt = th.optim.Adam(actor.parameters(), lr=lr)
    sched = th.optim.lr_scheduler.CosineAnnealingLR(opt, max(epochs, 1))
    actor.train(True)
    loss_mean = math.nan
    gen = th.Generator().manual_seed(int(rng.integers(2**31)))
    for _ in range(epochs):
        perm = th.randperm(n, generator=gen)
        total = 0.0
        for j in range(0, n, batch_size):
            idx = perm[j:j + batch_size]
            pred = actor({k: v[idx] for k, v in obs.items()})
            loss = ((pred - target[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        sched.step()
        loss_mean = total / n
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss_mean:.5f}", refresh=False)
    actor.train(False)
    return loss_mean


def evaluate(policy, env: gym.Env, seeds) -> dict[str, Any]:
    """Deterministic episodes of an SB3 policy (through :class:`LearnedPolicy`) on ``seeds``."""
    pol = LearnedPolicy(env=env, sb3_policy=policy)
    policy.set_training_mode(False)
    succ, steps, reasons = 0, [], Counter()
    for seed in seeds:
        obs, info = env.reset(seed=int(seed))
        pol.reset()
        n = 0
        while True:
            obs, _, terminated, truncated, info = env.step(pol.act(obs))
            n += 1
            if terminated or truncated:
                break
        steps.append(n)
        if info["is_success"]:
            succ += 1
        else:
            reasons[info["failure_reason"] or "timeout"] += 1
    k = len(steps)
    return {"success_rate": succ / k, "successes": succ, "episodes": k,
            "mean_steps": float(np.mean(steps)), **{r: reasons.get(r, 0) for r in FAILURE_REASONS}}


# ---------------------------------------------------------------------------- TD3+BC
def _td3bc_class():
    from stable_baselines3 import TD3
    from stable_baselines3.common.utils import polyak_update

    class TD3BC(TD3):
        """TD3 whose actor is frozen for the first ``critic_warmup`` updates and whose actor loss
        adds a Q-filtered behaviour-cloning term on demonstration pairs."""

        demo_obs: dict[str, th.Tensor] | None = None
        demo_actions: th.Tensor | None = None
        bc_weight: float = 0.0
        rl_weight: float = 1.0
        q_filter: bool = True
        critic_warmup: int = 0
        clip_return: bool = True
        _loss_sums: dict[str, tuple[float, int]] = {}

        def _excluded_save_params(self) -> list[str]:
            return [*super()._excluded_save_params(), "demo_obs", "demo_actions", "_loss_sums"]

        def train_critic(self, gradient_steps: int, batch_size: int) -> float:
            """Critic-only updates (the actor and its target stay fixed)."""
            losses = [self._critic_step(batch_size)[0] for _ in range(gradient_steps)]
            return float(np.mean(losses)) if losses else math.nan

        def _critic_step(self, batch_size: int):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            with th.no_grad():
                noise = data.actions.clone().normal_(0, self.target_policy_noise)
                noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
                next_actions = (self.actor_target(data.next_observations) + noise).clamp(-1, 1)
                next_q = th.cat(self.critic_target(data.next_observations, next_actions), dim=1)
                next_q, _ = th.min(next_q, dim=1, keepdim=True)
                target_q = data.rewards + (1 - data.dones) * self.gamma * next_q
                if self.clip_return:  # the sparse -1/0 reward bounds every return
                    target_q = target_q.clamp(-1.0 / (1.0 - self.gamma), 0.0)
            current = self.critic(data.observations, data.actions)
            loss = sum(th.nn.functional.mse_loss(q, target_q) for q in current)
            self.critic.optimizer.zero_grad()
            loss.backward()
            self.critic.optimizer.step()
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            return float(loss.detach()), data

        def train(self, gradient_steps: int, batch_size: int = 100) -> None:
            self.policy.set_training_mode(True)
            self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
            critic_losses, actor_losses, bc_losses = [], [], []
            for _ in range(gradient_steps):
                self._n_updates += 1
                closs, data = self._critic_step(batch_size)
                critic_losses.append(closs)
                if self._n_updates % self.policy_delay or self._n_updates <= self.critic_warmup:
                    continue
                pi = self.actor(data.observations)
                q = self.critic.q1_forward(data.observations, pi)
                lam = 1.0 / q.abs().mean().detach().clamp_min(1e-3)
                loss = -self.rl_weight * lam * q.mean()
                if self.bc_weight > 0 and self.demo_actions is not None:
                    idx = th.randint(len(self.demo_actions), (batch_size,))
                    s_d = {k: v[idx] for k, v in self.demo_obs.items()}
                    a_d = self.demo_actions[idx]
                    pi_d = self.actor(s_d)
                    err = ((pi_d - a_d) ** 2).sum(dim=1)
                    if self.q_filter:
                        with th.no_grad():
                            keep = (self.critic.q1_forward(s_d, a_d)
                                    >= self.critic.q1_forward(s_d, pi_d)).float().squeeze(1)
                        err = err * keep
                    bc = err.mean()
                    bc_losses.append(float(bc.detach()))
                    loss = loss + self.bc_weight * bc
                actor_losses.append(float(loss.detach()))
                self.actor.optimizer.zero_grad()
                loss.backward()
                self.actor.optimizer.step()
                polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
            for name, vals in (("critic_loss", critic_losses), ("actor_loss", actor_losses),
                               ("bc_loss", bc_losses)):
                total, count = self._loss_sums.get(name, (0.0, 0))
                self._loss_sums[name] = (total + float(np.sum(vals)), count + len(vals))

        def pop_losses(self) -> dict[str, float]:
            """Mean training losses since the last call (NaN where there was no update)."""
            out = {name: (total / count if count else math.nan)
                   for name, (total, count) in self._loss_sums.items()}
            self._loss_sums = {}
            return out

    return TD3BC


def build_model(cfg: dict[str, Any], venv):
    from stable_baselines3 import HerReplayBuffer
    from stable_baselines3.common.noise import NormalActionNoise

    n_act = venv.action_space.shape[0]
    noise = (NormalActionNoise(np.zeros(n_act), cfg["action_noise_std"] * np.ones(n_act))
             if cfg["action_noise_std"] > 0 else None)
    TD3BC = _td3bc_class()
    model = TD3BC(
        "MultiInputPolicy", venv, learning_rate=cfg["learning_rate"],
        buffer_size=cfg["buffer_size"], learning_starts=0, batch_size=cfg["batch_size"],
        tau=cfg["tau"], gamma=cfg["gamma"], train_freq=cfg["train_freq"],
        gradient_steps=cfg["gradient_steps"], action_noise=noise,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": cfg["n_sampled_goal"],
                              "goal_selection_strategy": cfg["goal_selection_strategy"]},
        policy_delay=cfg["policy_delay"], target_policy_noise=cfg["target_policy_noise"],
        target_noise_clip=cfg["target_noise_clip"],
        policy_kwargs={"net_arch": list(cfg["net_arch"]),
                       "features_extractor_class": RegraspFeatures},
        seed=cfg["seed"], device="cpu", verbose=0)
    model.bc_weight = cfg["bc_weight"]
    model.rl_weight = cfg["rl_weight"]
    model.q_filter = cfg["q_filter"]
    model.critic_warmup = cfg["critic_warmup_steps"]
    model.clip_return = cfg["clip_return"]
    model._loss_sums = {}
    return model


def prefill(buffer, data: Episodes) -> int:
    """Add whole episodes to a (HER) replay buffer of one environment."""
    n = 0
    for e in data.episodes:
        T = len(e["label"])
        for t in range(T):
            obs = {k: e["obs"][k][t:t + 1] for k in Episodes.KEYS}
            nxt = ({k: e["obs"][k][t + 1:t + 2] for k in Episodes.KEYS} if t + 1 < T
                   else {k: e["final_obs"][k][None] for k in Episodes.KEYS})
            term, trunc = bool(e["terminated"][t]), bool(e["truncated"][t])
            done = term or trunc or t == T - 1
            buffer.add(obs, nxt, e["action"][t:t + 1], e["reward"][t:t + 1],
                       np.array([done]), [{"TimeLimit.truncated": done and not term}])
            n += 1
    return n


# -------------------------------------------------------------------------- logging
LOG_FIELDS = ("stage", "rl_steps", "env_steps", "gradient_steps", "wall_s", "success_rate",
              "successes", "episodes", "mean_steps", *FAILURE_REASONS, "bc_loss",
              "critic_loss", "actor_loss")


class CsvLog:
    def __init__(self, path: pathlib.Path) -> None:
        self.path = path
        self.rows: list[dict[str, Any]] = []
        with open(path, "w", newline="") as f:
            csv.DictWriter(f, LOG_FIELDS).writeheader()

    def add(self, row: dict[str, Any]) -> None:
        row = {k: row.get(k, "") for k in LOG_FIELDS}
        for k, v in row.items():
            if isinstance(v, float):
                row[k] = "" if math.isnan(v) else round(v, 6)
        self.rows.append(row)
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, LOG_FIELDS).writerow(row)


def plot_curve(log_path: pathlib.Path, png_path: pathlib.Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_path) as f:
        rows = [r for r in csv.DictReader(f) if r["success_rate"] != ""]
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    x = [int(r["env_steps"]) for r in rows]
    y = [float(r["success_rate"]) for r in rows]
    ax.plot(x, y, color="0.6", lw=1, zorder=1)
    for stage, marker in (("bc", "s"), ("dagger", "D"), ("rl", "o")):
        pts = [(xi, yi) for xi, yi, r in zip(x, y, rows, strict=True) if r["stage"] == stage]
        if pts:
            ax.scatter(*zip(*pts, strict=True), marker=marker, label=stage, zorder=2)
    ax.set_xlabel("environment steps (demonstrations + DAgger + RL)")
    ax.set_ylabel(f"success rate ({rows[0]['episodes']} eval episodes)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)


def save_model(model, path: pathlib.Path) -> None:
    """The SB3 zip without the replay buffer and without the optimisers' moment estimates
    (which would double the file; continued training restarts Adam's statistics)."""
    saved = {}
    for name in ("actor", "critic"):
        opt = getattr(model, name).optimizer
        saved[name] = opt.state_dict()
        opt.state.clear()
    try:
        model.save(path)
    finally:
        for name in ("actor", "critic"):
            getattr(model, name).optimizer.load_state_dict(saved[name])


# ----------------------------------------------------------------------------- main
def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Train the learned regrasp policy (BC + DAgger + "
                                             "TD3/HER) on NeedleRegrasp-v0.")
    ap.add_argument("--config", default=str(DEFAULT_CONFIG.relative_to(ROOT)),
                    help="hyperparameter YAML keyed by env id (default: %(default)s)")
    ap.add_argument("--env-id", default=DEFAULT_ENV_ID, help="environment id (default: "
                                                             "%(default)s)")
    ap.add_argument("--tracker", help="override the config's tracker (oracle, none, cpfrp, pf,"
                                      " ...)")
    ap.add_argument("--seed", type=int, help="override the config's seed")
    ap.add_argument("--total-timesteps", type=int, help="override total_timesteps (RL steps)")
    ap.add_argument("--demo-episodes", type=int, help="override demo_episodes")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override any config key (repeatable; env_kwargs.NAME=VALUE)")
    ap.add_argument("--out", help="output directory (default: runs/td3_her_<tracker>_seed<seed>)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap.parse_args(argv)


def resolve(args) -> dict[str, Any]:
    path = pathlib.Path(args.config)
    if not path.is_absolute() and not path.exists():
        path = ROOT / path
    cfg = load_config(path, args.env_id)
    cfg = apply_overrides(cfg, args.set)
    for flag, key in (("tracker", "tracker"), ("seed", "seed"),
                      ("total_timesteps", "total_timesteps"), ("demo_episodes", "demo_episodes")):
        v = getattr(args, flag)
        if v is not None:
            cfg[key] = v
    return validate_config(cfg)


def train(cfg: dict[str, Any], env_id: str, out: pathlib.Path, command: str,
          progress: bool = True) -> dict[str, Any]:
    """Run every stage; write the artefacts into ``out``; return ``meta``."""
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import DummyVecEnv
    from tqdm import tqdm

    th.set_num_threads(1)
    set_random_seed(cfg["seed"])
    rng = np.random.default_rng(cfg["seed"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(yaml.safe_dump({env_id: cfg}, sort_keys=False))
    meta: dict[str, Any] = {
        "env_id": env_id, "command": command, "seed": cfg["seed"], "config": cfg,
        "versions": library_versions(), "algorithm": "TD3 + HerReplayBuffer (TD3+BC actor loss),"
        " warm-started by behaviour cloning and DAgger on the scripted planner",
        "interrupted": False, "stages": {}, "evaluations": [],
        "eval_seeds": [cfg["eval_seed"], cfg["eval_seed"] + cfg["eval_episodes"] - 1],
        "seeds_used": {"demos": [cfg["demo_seed"], cfg["demo_seed"] + cfg["demo_episodes"] - 1],
                       "dagger": [cfg["dagger_seed"],
                                  cfg["dagger_seed"] + cfg["dagger_rounds"]
                                  * cfg["dagger_episodes"] - 1],
                       "rl": f"one seeded reset (seed {cfg['seed']}), then the env's stream"},
    }
    log = CsvLog(out / "log.csv")
    t_start = time.perf_counter()
    raw_env = make_raw_env(cfg, env_id)
    eval_env = make_raw_env(cfg, env_id)
    venv = DummyVecEnv([lambda: make_train_env(cfg, env_id)])
    model = build_model(cfg, venv)
    expert = Teacher.for_env(raw_env)
    eval_seeds = range(cfg["eval_seed"], cfg["eval_seed"] + cfg["eval_episodes"])
    counters = {"env_steps": 0, "best": -1.0}
    data = Episodes()

    def bar(total, desc, unit):
        return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=not progress,
                    dynamic_ncols=True, leave=True)

    def record(stage: str, **extra) -> dict[str, Any]:
        res = evaluate(model.policy, eval_env, eval_seeds)
        row = {"stage": stage, "env_steps": counters["env_steps"],
               "gradient_steps": model._n_updates, "wall_s": time.perf_counter() - t_start,
               **res, **extra}
        log.add(row)
        meta["evaluations"].append({k: v for k, v in row.items() if v != ""})
        if res["success_rate"] >= counters["best"]:
            counters["best"] = res["success_rate"]
            save_model(model, out / "model.zip")
            meta["best"] = {"stage": stage, "env_steps": counters["env_steps"],
                            "rl_steps": extra.get("rl_steps", 0), **res}
        tqdm.write(f"[{stage}] env steps {counters['env_steps']}: eval success "
                   f"{res['successes']}/{res['episodes']}", file=sys.stderr)
        return res

    stage = "setup"
    try:
        # 1. demonstrations
        stage = "demos"
        t0 = time.perf_counter()
        if cfg["demo_episodes"]:
            seeds = range(cfg["demo_seed"], cfg["demo_seed"] + cfg["demo_episodes"])
            with bar(len(seeds), "demos", "ep") as b:
                demos, outcomes = rollout(raw_env, seeds, expert, None, cfg["demo_noise"],
                                          cfg["demo_noise_fraction"], rng, b)
            data.extend(demos)
            counters["env_steps"] += len(demos)
            meta["stages"]["demos"] = {"episodes": len(demos.episodes),
                                       "transitions": len(demos), "outcomes": outcomes,
                                       "seconds": time.perf_counter() - t0}
            # 2. behaviour cloning
            stage = "bc"
            t0 = time.perf_counter()
            with bar(cfg["bc_epochs"], "behaviour cloning", "epoch") as b:
                loss = behaviour_clone(model.actor, data, cfg["bc_epochs"],
                                       cfg["bc_batch_size"], cfg["bc_learning_rate"], rng, b)
            model.actor_target.load_state_dict(model.actor.state_dict())
            meta["stages"]["bc"] = {"epochs": cfg["bc_epochs"], "loss": loss,
                                    "seconds": time.perf_counter() - t0}
            record("bc", bc_loss=loss)
            # 3. DAgger
            stage = "dagger"
            t0 = time.perf_counter()
            for r in range(cfg["dagger_rounds"]):
                s0 = cfg["dagger_seed"] + r * cfg["dagger_episodes"]
                learner = LearnedPolicy(env=raw_env, sb3_policy=model.policy)
                with bar(cfg["dagger_episodes"], f"DAgger {r + 1}/{cfg['dagger_rounds']}",
                         "ep") as b:
                    new, outcomes = rollout(raw_env, range(s0, s0 + cfg["dagger_episodes"]),
                                            expert, learner, 0.0, 0.0, rng, b)
                data.extend(new)
                counters["env_steps"] += len(new)
                with bar(cfg["dagger_epochs"], f"DAgger {r + 1} cloning", "epoch") as b:
                    loss = behaviour_clone(model.actor, data, cfg["dagger_epochs"],
                                           cfg["bc_batch_size"], cfg["bc_learning_rate"] / 3,
                                           rng, b)
                model.actor_target.load_state_dict(model.actor.state_dict())
                meta["stages"].setdefault("dagger", []).append(
                    {"round": r + 1, "rollout_outcomes": outcomes, "transitions": len(new),
                     "loss": loss})
                record("dagger", bc_loss=loss)
            if cfg["dagger_rounds"]:
                meta["stages"]["dagger_seconds"] = time.perf_counter() - t0
        else:
            record("init")
        # 4. TD3 + HER
        stage = "rl"
        if cfg["total_timesteps"] > 0:
            t0 = time.perf_counter()
            n_pre = prefill(model.replay_buffer, data) if data.episodes else 0
            if data.episodes:
                model.demo_obs, model.demo_actions = data.bc_tensors()
                model.demo_actions = model.demo_actions.clamp(-1, 1)
            pre = min(cfg["critic_pretrain_steps"], cfg["critic_pretrain_steps"] * (n_pre > 0))
            if pre:
                with bar(pre, "critic pre-training", "update") as b:
                    done = 0
                    while done < pre:
                        k = min(500, pre - done)
                        closs = model.train_critic(k, cfg["batch_size"])
                        done += k
                        b.update(k)
                        b.set_postfix(critic_loss=f"{closs:.4f}", refresh=False)
            meta["stages"]["rl_setup"] = {"prefilled_transitions": n_pre,
                                          "critic_pretrain_steps": pre}
            rl_bar = bar(cfg["total_timesteps"], "TD3+HER", "step")
            callback = _make_callback(cfg, rl_bar, record, counters, model)
            try:
                model.learn(total_timesteps=cfg["total_timesteps"], callback=callback,
                            progress_bar=False)
            finally:
                rl_bar.close()
            meta["stages"]["rl"] = {"timesteps": int(model.num_timesteps),
                                    "gradient_steps": int(model._n_updates),
                                    "seconds": time.perf_counter() - t0}
            if model.num_timesteps % cfg["eval_freq"]:
                record("rl", rl_steps=model.num_timesteps, **model.pop_losses())
    except KeyboardInterrupt:
        meta["interrupted"] = True
        meta["interrupted_in"] = stage
        print(f"\ninterrupted during {stage}: saving what exists", file=sys.stderr)
    finally:
        meta["wall_seconds"] = time.perf_counter() - t_start
        meta["total_env_steps"] = counters["env_steps"]
        meta["rl_timesteps"] = int(model.num_timesteps)
        meta["gradient_steps"] = int(model._n_updates)
        save_model(model, out / "last_model.zip")
        if not (out / "model.zip").exists():
            save_model(model, out / "model.zip")
        (out / "meta.json").write_text(json.dumps(meta, indent=1, default=_json_default))
        plot_curve(out / "log.csv", out / "curve.png",
                   f"{env_id}, tracker {cfg['tracker']}, seed {cfg['seed']}")
        venv.close()
        raw_env.close()
        eval_env.close()
    return meta


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _make_callback(cfg, rl_bar, record, counters, model):
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        def _on_step(self) -> bool:
            counters["env_steps"] += 1
            rl_bar.update(1)
            if self.num_timesteps % cfg["eval_freq"] == 0:
                res = record("rl", rl_steps=self.num_timesteps, **model.pop_losses())
                rl_bar.set_postfix(eval=f"{res['success_rate']:.2f}", refresh=False)
            return True

    return Progress()


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        cfg = resolve(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    tracker = str(cfg["tracker"]).lower() if not isinstance(cfg["tracker"], dict) else "custom"
    out = pathlib.Path(args.out or f"runs/td3_her_{tracker}_seed{cfg['seed']}")
    argv_list = sys.argv[1:] if argv is None else list(argv)
    command = shlex.join(["python", "scripts/train.py", *argv_list])
    try:
        meta = train(cfg, args.env_id, out, command, progress=not args.no_progress)
    except (ValueError, FileNotFoundError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    best = meta.get("best", {})
    print(json.dumps({"out": str(out), "wall_seconds": round(meta["wall_seconds"], 1),
                      "total_env_steps": meta["total_env_steps"],
                      "rl_timesteps": meta["rl_timesteps"],
                      "best_eval_success": best.get("success_rate"),
                      "best_stage": best.get("stage"), "interrupted": meta["interrupted"]}))
    return 130 if meta["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
