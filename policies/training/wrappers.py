"""Environments for training: absorbing failures, a mixture of environment variants, and the
constructors that make them from a :class:`~policies.training.config.TrainConfig`.

Why :class:`AbsorbingFailure`: ``NeedleRegrasp-v0`` rewards -1 per step until success (0); a
failure leaves the episode in an absorbing failed state, -1 per step until the time limit, so
that no failure is worth more than a success. Stepping through that state teaches nothing but
its value, so the training environments end a failed episode at once (``end_on_failure``) and
the wrapper hands the learner that value as the last reward: ``-1 / (1 - gamma)``, the
discounted sum of the -1s forever (the lower bound of every return, where TD targets are also
clipped).

Why :class:`EnvVariants`: to train one policy over several conditions (trackers, noise levels),
each episode runs in one variant drawn from its reset seed, so that a seeded episode is
reproducible on its own and the same seed always gives the same variant.

Constructors: :func:`make_raw_env` (the configured environment, failures absorbing, as the
policy's inputs are computed from it), :func:`make_train_env` (what SB3 steps: raw, then
:func:`policies.learned.wrap_env`: observations augmented, actions the residual).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from policies.learned import wrap_env
from policies.training.config import DEFAULT_ENV_ID, ConfigError, TrainConfig
from regrasp_env.config import plain

ObsType = dict[str, np.ndarray]
StepResult = tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]


class AbsorbingFailure(gym.Wrapper):
    """Ends a failed episode (the environment made with ``end_on_failure=True``) with the value
    of the absorbing failed state as its reward, ``-1 / (1 - gamma)`` (see the module
    docstring); successes and time-outs pass unchanged.

    :param gamma: the learner's discount factor (< 1).
    """

    def __init__(self, env: gym.Env, gamma: float) -> None:
        super().__init__(env)
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        self.failure_value = -1.0 / (1.0 - gamma)

    def step(self, action: Any) -> StepResult:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated and not info.get("is_success", False):
            reward = self.failure_value
        return obs, reward, terminated, truncated, info


class EnvVariants(gym.Env):
    """One environment made of several variants of it (trackers, noise levels).

    Each episode runs in one variant, drawn from the reset seed (:meth:`variant_of`: a seeded
    episode is reproducible and the same seed always gives the same variant, whatever ran
    before); an unseeded reset draws a seed from the mixture's own generator, which every seeded
    reset re-seeds (as gymnasium's ``np_random``). Variants are created on first use;
    ``info["variant"]`` names the episode's.

    Spaces, the reward function and the constants a policy reads (``needle_radius``,
    ``wire_radius``, ``box``) are the first variant's; all variants must share the spaces.

    :param makers: one zero-argument constructor per variant.
    :raises ValueError: no variant, or a variant with other spaces than the first.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, makers: Sequence[Callable[[], gym.Env]]) -> None:
        if not makers:
            raise ValueError("EnvVariants needs at least one variant")
        self._makers = list(makers)
        self._envs: list[gym.Env | None] = [None] * len(makers)
        first = self._get(0)
        self.observation_space = first.observation_space
        self.action_space = first.action_space
        u: Any = first.unwrapped  # the constants of NeedleRegraspEnv
        self.needle_radius, self.wire_radius, self.box = u.needle_radius, u.wire_radius, u.box
        self.goal_tolerance = u.goal_tolerance
        self._rng: np.random.Generator | None = None
        self.current = 0

    def _get(self, i: int) -> gym.Env:
        env = self._envs[i]
        if env is None:
            env = self._makers[i]()
            first = self._envs[0]
            if first is not None and (env.observation_space != first.observation_space
                                      or env.action_space != first.action_space):
                raise ValueError(f"variant {i} has other spaces than variant 0")
            self._envs[i] = env
        return env

    def variant_of(self, seed: int) -> int:
        """The variant that an episode reset with ``seed`` runs in."""
        return int(np.random.default_rng([int(seed), 7919]).integers(len(self._makers)))

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[ObsType, dict[str, Any]]:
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

    def step(self, action: Any) -> StepResult:
        return self._get(self.current).step(action)

    @property
    def noise(self) -> Any:
        """The sensor noise of the current variant (what a policy is told)."""
        env: Any = self._get(self.current).unwrapped
        return env.noise

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray,
                       info: Any) -> np.ndarray:
        """The first variant's (batched) reward function, for HER relabelling."""
        first: Any = self._get(0).unwrapped
        return first.compute_reward(achieved_goal, desired_goal, info)

    def close(self) -> None:
        for env in self._envs:
            if env is not None:
                env.close()


def make_one(env_id: str, tracker: Any, max_steps: int, env_kwargs: dict[str, Any],
             gamma: float = 0.98) -> gym.Env:
    """``gym.make(env_id, ..., end_on_failure=True)`` in :class:`AbsorbingFailure`, with the
    tracker name ``"none"`` meaning no tracker.

    :raises ConfigError: the environment refuses the arguments (naming them).
    """
    if isinstance(tracker, str) and tracker.lower() == "none":
        tracker = None
    try:
        env = gym.make(env_id, tracker=plain(tracker), max_episode_steps=max_steps,
                       end_on_failure=True, **plain(env_kwargs))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"cannot make the training environment {env_id} (tracker "
                          f"{plain(tracker)!r}, env_kwargs {plain(env_kwargs)}): {exc}") from None
    return AbsorbingFailure(env, gamma)


def make_raw_env(cfg: TrainConfig, env_id: str = DEFAULT_ENV_ID) -> gym.Env:
    """The environment of ``cfg``: one ``gym.make``, or :class:`EnvVariants` over
    ``cfg.variants`` (each a ``tracker`` and ``env_kwargs`` over the base config's).

    :param cfg: the training config.
    :param env_id: the registered environment id.
    """
    specs = cfg.env_specs()
    if not cfg.variants:
        tracker, kwargs = specs[0]
        return make_one(env_id, tracker, cfg.max_episode_steps, kwargs, cfg.gamma)
    makers = [lambda t=tracker, k=kwargs: make_one(env_id, t, cfg.max_episode_steps, k,
                                                   cfg.gamma)
              for tracker, kwargs in specs]
    return EnvVariants(makers)


def make_train_env(cfg: TrainConfig, env_id: str = DEFAULT_ENV_ID) -> gym.Env:
    """What the RL learner steps: :func:`make_raw_env` through the policy's inputs and residual
    actions (:func:`policies.learned.wrap_env`)."""
    return wrap_env(make_raw_env(cfg, env_id))


__all__ = ["AbsorbingFailure", "EnvVariants", "make_one", "make_raw_env", "make_train_env"]
