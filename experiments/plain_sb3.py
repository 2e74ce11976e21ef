"""The plain stable-baselines3 baseline: TD3 with a HER replay buffer on ``NeedleRegrasp-v0``
exactly as the README's snippet writes it (no wrapper, no demonstrations, default network), then
a deterministic evaluation.

It answers "what does an off-the-shelf goal-conditioned RL learner reach on this task?". With the
episode semantics of the environment (terminated only on success, failures absorbing until the
time limit) no failure returns more than a success, so the learner can no longer profit from
dropping the needle at once: its episodes run to the time limit unless it succeeds.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np


def make_model(env: Any, seed: int = 0, learning_starts: int = 1000) -> Any:
    """The README's model: ``TD3("MultiInputPolicy", env, HerReplayBuffer(n_sampled_goal=4,
    "future"), NormalActionNoise(0, 0.1))``."""
    from stable_baselines3 import TD3, HerReplayBuffer
    from stable_baselines3.common.noise import NormalActionNoise

    n = env.action_space.shape[0]
    return TD3("MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer,
               replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
               action_noise=NormalActionNoise(np.zeros(n), 0.1 * np.ones(n)),
               learning_starts=learning_starts, seed=seed, verbose=0)


def evaluate(model: Any, env: Any, seeds: range) -> dict[str, Any]:
    """Deterministic episodes of ``model`` on ``seeds``: success rate, mean length, the failure
    reasons and the mean step of the failure (from ``info["failure_reason"]``'s first step)."""
    successes, lengths, failed_at = 0, [], []
    reasons: Counter[str] = Counter()
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        n, first = 0, None
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            n += 1
            if first is None and info.get("failure_reason"):
                first = n
            if terminated or truncated:
                break
        successes += bool(info["is_success"])
        lengths.append(n)
        if not info["is_success"]:
            reasons[info.get("failure_reason") or "timeout"] += 1
            if first is not None:
                failed_at.append(first)
    return {"episodes": len(seeds), "success_rate": successes / len(seeds),
            "mean_episode_length": float(np.mean(lengths)), "failure_reasons": dict(reasons),
            "mean_failure_step": float(np.mean(failed_at)) if failed_at else None}


def run(steps: int, seed: int = 0, eval_episodes: int = 50, eval_seed: int = 1000,
        progress: Callable[[int], None] | None = None, **env_kwargs: Any) -> dict[str, Any]:
    """Train the README's model for ``steps`` environment steps and evaluate it.

    :param steps: training steps (``model.learn(total_timesteps=steps)``).
    :param seed: the model's seed.
    :param eval_episodes: deterministic evaluation episodes, seeds ``eval_seed + i``.
    :param env_kwargs: arguments of ``gym.make`` (default: ``tracker="oracle"``).
    :return: the evaluation, the training episodes' mean length and success rate, the wall time.
    """
    import gymnasium as gym
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    import regrasp_env  # noqa: F401  (registers the environment)

    # one thread: the network is small, and torch's default of one thread per core makes each
    # gradient step ~50x slower whenever another process holds a core (measured on 2 cores)
    torch.set_num_threads(1)
    env = gym.make("NeedleRegrasp-v0", **{"tracker": "oracle", **env_kwargs})

    class _Progress(BaseCallback):
        def _on_step(self) -> bool:
            if progress is not None:
                progress(1)
            return True

    # learning starts once an episode has ended (HER relabels from finished episodes only)
    first = int(env.unwrapped.max_episode_steps) + 1  # type: ignore[attr-defined]
    model = make_model(env, seed, learning_starts=max(min(1000, steps // 2), first))
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, callback=_Progress())
    train_s = time.perf_counter() - t0
    episodes = list(model.ep_info_buffer)      # the last 100 training episodes (SB3's Monitor)
    result = {
        "steps": steps, "seed": seed, "train_seconds": train_s,
        "train_episodes_mean_length": (float(np.mean([e["l"] for e in episodes]))
                                       if episodes else None),
        "train_success_rate": (float(np.mean(model.ep_success_buffer))
                               if len(model.ep_success_buffer) else None),
        "evaluation": evaluate(model, env, range(eval_seed, eval_seed + eval_episodes)),
    }
    env.close()
    return result


__all__ = ["evaluate", "make_model", "run"]
