"""Training data: episodes of the planner or the learner, behaviour cloning, replay-buffer prefill.

An episode (:class:`Episode`) holds, per step ``t`` of ``T``:

* ``obs[k][t]`` for ``k`` in :data:`KEYS`: the observation as the policy's network sees it
  (augmented by :class:`policies.learned.PolicyInputs`), float32, shapes
  ``(T, AUGMENTED_SIZE)``, ``(T, 4)``, ``(T, 4)``; ``final_obs[k]``: the observation after the
  last step;
* ``label[t]``: the residual of the planner itself, zero, ``(T, 14)``: the target of behaviour
  cloning and of the TD3+BC term;
* ``action[t]``: the residual executed (zero, zero plus exploration noise, or the learner's);
  the environment got :func:`policies.learned.compose` of it with the planner's action;
* ``reward[t]``, ``terminated[t]``, ``truncated[t]``: the transition as the RL learner sees it
  (a failure ends the episode with the value of the absorbing failed state,
  :class:`policies.training.wrappers.AbsorbingFailure`);
* ``success``: whether the episode succeeded.

:func:`rollout` records episodes in one of two ways: the planner acts alone (*demonstrations*:
zero residual, with exploration noise on PSM2's motion in a fraction of the episodes while it
heads for the far pre-grasp), or a learner adds its residual. :func:`behaviour_clone` regresses
the actor on the labels (MSE); :func:`prefill` puts the episodes into the replay buffer of the
RL stage.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable
from typing import Any, Protocol, TypedDict

import gymnasium as gym
import numpy as np
import torch as th

from policies.learned import LearnedPolicy, PolicyInputs, compose
from regrasp_env import actions as act

KEYS = ("observation", "achieved_goal", "desired_goal")
"""The keys of the policy's observation dict."""


class ProgressBar(Protocol):
    """What the loops report to (a ``tqdm`` bar fits)."""

    def update(self, n: float | None = 1) -> bool | None: ...

    def set_postfix(self, ordered_dict: Any = None, refresh: bool | None = True,
                    **kwargs: Any) -> None: ...


class Episode(TypedDict):
    """One recorded episode (see the module docstring)."""

    obs: dict[str, np.ndarray]
    final_obs: dict[str, np.ndarray]
    label: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    success: bool


class Episodes:
    """Recorded episodes: transitions for behaviour cloning (``obs`` -> ``label``) and for the
    replay buffer (``obs``, ``action``, next observation, ``reward``, ``terminated``,
    ``truncated``). ``len()`` counts transitions."""

    KEYS = KEYS

    def __init__(self) -> None:
        self.episodes: list[Episode] = []

    def __len__(self) -> int:
        return sum(len(e["label"]) for e in self.episodes)

    def extend(self, other: Episodes) -> None:
        """Append ``other``'s episodes."""
        self.episodes.extend(other.episodes)

    def bc_tensors(self) -> tuple[dict[str, th.Tensor], th.Tensor]:
        """Every transition's observation (a dict of ``(N, ...)`` tensors) and label
        ``(N, 14)``, in episode order."""
        obs = {k: th.as_tensor(np.concatenate([e["obs"][k] for e in self.episodes]))
               for k in KEYS}
        labels = th.as_tensor(np.concatenate([e["label"] for e in self.episodes]))
        return obs, labels


def rollout(env: gym.Env, seeds: Iterable[int], learner: LearnedPolicy | None,
            noise: float, noise_fraction: float, rng: np.random.Generator,
            bar: ProgressBar | None = None) -> tuple[Episodes, dict[str, int]]:
    """Episodes on ``seeds`` of the planner (``learner`` ``None``) or of the planner with a
    learner's residual.

    :param env: the raw environment (:func:`policies.training.wrappers.make_raw_env`); the
        observations are stored as the policy's network sees them.
    :param seeds: one reset seed per episode.
    :param learner: ``None`` (the planner acts), or the policy whose residual is added.
    :param noise: std of the exploration noise of the residual (planner acting only), on PSM2's
        motion while the planner heads for the far pre-grasp.
    :param noise_fraction: the fraction of the episodes with that noise.
    :param rng: draws which episodes are noisy and the noise.
    :param bar: progress, one update per episode.
    :return: the episodes, and the count of each outcome (``success`` or the failure reason).
    """
    data = Episodes()
    outcomes: Counter[str] = Counter()
    inputs = PolicyInputs.for_env(env)
    zero = np.zeros(act.ACTION_SIZE, dtype=np.float32)
    m2 = act.motion(act.PSM2)
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        inputs.reset()
        noisy = learner is None and noise > 0 and rng.random() < noise_fraction
        rec: dict[str, list[Any]] = {"obs": [], "label": [], "action": [], "reward": [],
                                     "terminated": [], "truncated": []}
        aug = inputs(obs)
        while True:
            if learner is not None:
                residual = learner.act_augmented(aug)
            else:
                residual = zero.copy()
                if noisy and inputs.planner.phase == "approach_far":
                    residual[m2] = np.clip(rng.normal(0.0, noise, 6), -1, 1)
            obs, reward, terminated, truncated, info = env.step(
                compose(inputs.planner_action, residual, inputs.planner.phase))
            rec["obs"].append(aug)
            rec["label"].append(zero)
            rec["action"].append(residual)
            rec["reward"].append(float(reward))
            rec["terminated"].append(bool(terminated))
            rec["truncated"].append(bool(truncated))
            aug = inputs(obs)
            if terminated or truncated:
                break
        episode: Episode = {
            "obs": {k: np.stack([o[k] for o in rec["obs"]]).astype(np.float32) for k in KEYS},
            "final_obs": {k: np.asarray(aug[k], dtype=np.float32) for k in KEYS},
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


def behaviour_clone(actor: th.nn.Module, data: Episodes, epochs: int, batch_size: int,
                    lr: float, rng: np.random.Generator, bar: ProgressBar | None = None) -> float:
    """Regress the actor's action on the labels (the zero residual): MSE to the labels clipped
    to +-0.98 (inside tanh's range), Adam with cosine learning-rate decay over ``epochs``,
    minibatches in a fresh random order each epoch. The actor is left in eval mode.

    :param actor: the SB3 actor (observation dict -> action in [-1, 1]).
    :param data: the episodes whose transitions it fits.
    :param epochs: passes over the data.
    :param batch_size: minibatch size.
    :param lr: Adam's initial learning rate.
    :param rng: seeds the minibatch order.
    :param bar: progress, one update per epoch.
    :return: the last epoch's mean loss (NaN without epochs).
    """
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


def prefill(buffer: Any, data: Episodes) -> int:
    """Add whole episodes to the replay buffer of one environment (an SB3
    ``DictReplayBuffer``), transition by transition through its public ``add``. The last
    transition of an episode is ``done``; a done that is not terminal is a time-out
    (``TimeLimit.truncated``), so that TD3 bootstraps there.

    :return: the number of transitions added.
    """
    n = 0
    for e in data.episodes:
        T = len(e["label"])
        for t in range(T):
            obs = {k: e["obs"][k][t:t + 1] for k in KEYS}
            nxt = ({k: e["obs"][k][t + 1:t + 2] for k in KEYS} if t + 1 < T
                   else {k: e["final_obs"][k][None] for k in KEYS})
            term, trunc = bool(e["terminated"][t]), bool(e["truncated"][t])
            done = term or trunc or t == T - 1
            buffer.add(obs, nxt, e["action"][t:t + 1], e["reward"][t:t + 1],
                       np.array([done]), [{"TimeLimit.truncated": done and not term}])
            n += 1
    return n


__all__ = ["KEYS", "Episode", "Episodes", "behaviour_clone", "prefill", "rollout"]
