"""Environments for training: the failure-as-time-out wrapper, a mixture of environment variants,
and the constructors that make them from a :class:`~policies.training.config.TrainConfig`.

Why :class:`FailureAsTimeout`: ``NeedleRegrasp-v0`` rewards -1 per step until success (0), and a
failure ends the episode at once only with ``end_on_failure``; otherwise it leaves the episode in
an absorbing failed state until the time limit. For TD3 a *terminal* failure would be worth 0 from
then on, more than the -1s on the way to a success, so the critic would learn that crashing early
pays. Reported as a truncation, the failed state keeps the value of going on: TD3 bootstraps
there, as in the Fetch tasks where only time ends an episode.

Why :class:`EnvVariants`: to train one policy over several conditions (trackers, noise levels),
each episode runs in one variant drawn from its reset seed, so that a seeded episode is
reproducible on its own and the same seed always gives the same variant.

Constructors: :func:`make_raw_env` (the configured environment, as the policy's inputs are
computed from it), :func:`make_train_env` (what SB3 steps: raw, then
:func:`policies.learned.wrap_env`, then :class:`FailureAsTimeout`).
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


class FailureAsTimeout(gym.Wrapper):
    """Only a success terminates; an episode that a failure (collision, drop, ...) ends is
    reported as truncated, so that TD3 bootstraps there instead of treating it as terminal (see
    the module docstring). ``info["is_success"]`` tells the two apart."""

    def step(self, action: Any) -> StepResult:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated and not info.get("is_success", False):
            terminated, truncated = False, True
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

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray,
                       info: Any) -> np.ndarray:
        """The first variant's (batched) reward function, for HER relabelling."""
        first: Any = self._get(0).unwrapped
        return first.compute_reward(achieved_goal, desired_goal, info)

    def close(self) -> None:
        for env in self._envs:
            if env is not None:
                env.close()


def make_one(env_id: str, tracker: Any, max_steps: int, env_kwargs: dict[str, Any]) -> gym.Env:
    """``gym.make(env_id, ...)`` with the tracker name ``"none"`` meaning no tracker.

    :raises ConfigError: the environment refuses the arguments (naming them).
    """
    if isinstance(tracker, str) and tracker.lower() == "none":
        tracker = None
    try:
        return gym.make(env_id, tracker=plain(tracker), max_episode_steps=max_steps,
                        **plain(env_kwargs))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"cannot make the training environment {env_id} (tracker "
                          f"{plain(tracker)!r}, env_kwargs {plain(env_kwargs)}): {exc}") from None


def make_raw_env(cfg: TrainConfig, env_id: str = DEFAULT_ENV_ID) -> gym.Env:
    """The environment of ``cfg``: one ``gym.make``, or :class:`EnvVariants` over
    ``cfg.variants`` (each a ``tracker`` and ``env_kwargs`` over the base config's).

    :param cfg: the training config.
    :param env_id: the registered environment id.
    """
    specs = cfg.env_specs()
    if not cfg.variants:
        tracker, kwargs = specs[0]
        return make_one(env_id, tracker, cfg.max_episode_steps, kwargs)
    makers = [lambda t=tracker, k=kwargs: make_one(env_id, t, cfg.max_episode_steps, k)
              for tracker, kwargs in specs]
    return EnvVariants(makers)


def make_train_env(cfg: TrainConfig, env_id: str = DEFAULT_ENV_ID) -> gym.Env:
    """What the RL learner steps: :func:`make_raw_env`, the policy's inputs
    (:func:`policies.learned.wrap_env`) and :class:`FailureAsTimeout`."""
    return FailureAsTimeout(wrap_env(make_raw_env(cfg, env_id)))


__all__ = ["EnvVariants", "FailureAsTimeout", "make_one", "make_raw_env", "make_train_env"]
