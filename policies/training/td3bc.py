"""TD3+BC: TD3 whose actor also imitates demonstrations, with a critic warm-up and clipped targets.

:class:`TD3BC` is a :class:`stable_baselines3.TD3` that overrides the documented hook ``train``
(one call per ``train_freq`` environment steps) and ``_excluded_save_params``:

* **Critic** (as TD3, Fujimoto et al. 2018): twin critics regress the clipped double-Q target
  ``y = r + gamma (1 - done) min_i Q_i'(s', clip(pi'(s') + eps, -1, 1))`` with target policy
  smoothing ``eps ~ clip(N(0, target_policy_noise), +-target_noise_clip)``. With
  ``clip_return`` the target is clipped to ``[-1/(1-gamma), 0]``, the returns that the sparse
  -1/0 reward allows (as OpenAI baselines' HER).
* **Actor**, every ``policy_delay`` critic updates and only after the first ``critic_warmup``
  of them (so that the critic has learnt the value of the cloned policy before the actor follows
  its gradient): the TD3+BC loss (Fujimoto and Gu 2021)
  ``-rl_weight * Q_1(s, pi(s)) / mean|Q_1| + bc_weight * mean_d |pi(s_d) - a_d|^2`` over a
  minibatch of demonstration pairs ``(s_d, a_d)`` (:meth:`TD3BC.set_demonstrations`), optionally
  Q-filtered (Nair et al. 2018: the BC term only where ``Q_1(s_d, a_d) >= Q_1(s_d, pi(s_d))``).
* :meth:`TD3BC.train_critic` makes critic-only updates (the actor and its target fixed), to
  pre-train the critic on a pre-filled buffer before RL.

Bookkeeping through SB3's public surface: :attr:`TD3BC.n_updates` counts the critic updates of
``train`` (critic pre-training not included); the losses go to SB3's logger
(``logger.record_mean`` of ``train/critic_loss``, ``train/actor_loss``, ``train/bc_loss``), and
:meth:`TD3BC.dump_losses` returns their means since the last dump and dumps the logger. Call
``learn(..., log_interval=None)`` so that SB3 does not dump the logger every few episodes itself.
"""

from __future__ import annotations

import math
import pathlib
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import VecEnv

from policies.learned import RegraspFeatures
from policies.training.config import TrainConfig

LOSSES = ("critic_loss", "actor_loss", "bc_loss")
"""The losses :class:`TD3BC` logs (under ``train/``)."""


class TD3BC(TD3):
    """TD3 with a critic warm-up, clipped TD targets and a Q-filtered behaviour-cloning term in
    the actor loss (see the module docstring). The TD3 arguments are passed on as they are.

    :param bc_weight: weight of the behaviour-cloning term (0: none).
    :param rl_weight: weight of the normalised Q term.
    :param q_filter: apply the BC term only where the demonstration's Q is the higher.
    :param critic_warmup: critic updates before the actor's first update.
    :param clip_return: clip TD targets to ``[-1/(1-gamma), 0]``.
    """

    def __init__(self, *args: Any, bc_weight: float = 0.0, rl_weight: float = 1.0,
                 q_filter: bool = True, critic_warmup: int = 0, clip_return: bool = True,
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.bc_weight = bc_weight
        self.rl_weight = rl_weight
        self.q_filter = q_filter
        self.critic_warmup = critic_warmup
        self.clip_return = clip_return
        self.n_updates = 0
        self.demo_obs: dict[str, th.Tensor] | None = None
        self.demo_actions: th.Tensor | None = None

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "demo_obs", "demo_actions"]

    def set_demonstrations(self, obs: dict[str, th.Tensor], actions: th.Tensor) -> None:
        """The demonstration pairs of the BC term (actions clipped to [-1, 1]).

        :param obs: observation dict of ``(N, ...)`` tensors.
        :param actions: ``(N, n_actions)`` demonstrated actions (residuals).
        """
        self.demo_obs, self.demo_actions = obs, actions.clamp(-1, 1)

    def train_critic(self, gradient_steps: int, batch_size: int) -> float:
        """Critic-only updates (the actor and its target stay fixed); not counted in
        :attr:`n_updates`.

        :return: the mean critic loss (NaN without steps).
        """
        losses = [self._critic_step(batch_size)[0] for _ in range(gradient_steps)]
        return float(np.mean(losses)) if losses else math.nan

    def _critic_step(self, batch_size: int) -> tuple[float, DictReplayBufferSamples]:
        """One critic update on a replay minibatch; returns the loss and the minibatch."""
        assert self.replay_buffer is not None
        data = self.replay_buffer.sample(batch_size, env=self.get_vec_normalize_env())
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
        assert isinstance(loss, th.Tensor)
        self.critic.optimizer.zero_grad()
        loss.backward()
        self.critic.optimizer.step()
        polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        return float(loss.detach()), data  # type: ignore[return-value]

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """``gradient_steps`` critic updates, each followed by an actor update where due."""
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        critic_losses, actor_losses, bc_losses = [], [], []
        for _ in range(gradient_steps):
            self.n_updates += 1
            closs, data = self._critic_step(batch_size)
            critic_losses.append(closs)
            if self.n_updates % self.policy_delay or self.n_updates <= self.critic_warmup:
                continue
            obs: Any = data.observations  # a dict of tensors (SB3 annotates a tensor)
            pi = self.actor(obs)
            q = self.critic.q1_forward(obs, pi)
            lam = 1.0 / q.abs().mean().detach().clamp_min(1e-3)
            loss = -self.rl_weight * lam * q.mean()
            if self.bc_weight > 0 and self.demo_obs is not None and self.demo_actions is not None:
                idx = th.randint(len(self.demo_actions), (batch_size,))
                s_d: Any = {k: v[idx] for k, v in self.demo_obs.items()}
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
        self.logger.record("train/n_updates", self.n_updates, exclude="tensorboard")
        for name, values in zip(LOSSES, (critic_losses, actor_losses, bc_losses), strict=True):
            for value in values:
                self.logger.record_mean(f"train/{name}", value)

    def dump_losses(self) -> dict[str, float]:
        """The mean of each of :data:`LOSSES` since the logger's last dump (NaN where there was
        no such update), then dump the logger (SB3's ``Logger.dump``: write its outputs, if any,
        and clear it)."""
        recorded = self.logger.name_to_value
        out = {name: float(recorded[f"train/{name}"]) if f"train/{name}" in recorded
               else math.nan for name in LOSSES}
        self.logger.dump(step=self.num_timesteps)
        return out


def build_model(cfg: TrainConfig, venv: VecEnv) -> TD3BC:
    """The TD3+BC learner of ``cfg`` on ``venv`` (one environment): an SB3
    ``MultiInputPolicy`` with :class:`policies.learned.RegraspFeatures`, SB3's plain
    ``DictReplayBuffer`` (no HER: the residual's inputs hold the planner's action for the
    episode's goal, which a relabelled goal would contradict), Gaussian exploration noise, on the
    CPU, seeded with ``cfg.seed``. The actor's output layer (and its target's) starts at zero, so
    that the untrained residual is exactly zero: the policy starts as the planner. Its logger has
    no outputs (``set_logger``; SB3's default for ``verbose=0`` is the same, but makes an empty
    directory in the temporary directory at every ``learn``); set another logger to see the
    losses.

    :param cfg: the training config (its TD3 + HER keys).
    :param venv: the vectorised training environment.
    """
    assert venv.action_space.shape is not None
    n_act = venv.action_space.shape[0]
    noise = (NormalActionNoise(np.zeros(n_act), cfg.action_noise_std * np.ones(n_act))
             if cfg.action_noise_std > 0 else None)
    model = TD3BC(
        "MultiInputPolicy", venv, learning_rate=cfg.learning_rate,
        buffer_size=cfg.buffer_size, learning_starts=0, batch_size=cfg.batch_size,
        tau=cfg.tau, gamma=cfg.gamma, train_freq=cfg.train_freq,
        gradient_steps=cfg.gradient_steps, action_noise=noise,
        policy_delay=cfg.policy_delay, target_policy_noise=cfg.target_policy_noise,
        target_noise_clip=cfg.target_noise_clip,
        policy_kwargs={"net_arch": list(cfg.net_arch),
                       "features_extractor_class": RegraspFeatures},
        seed=cfg.seed, device="cpu", verbose=0,
        bc_weight=cfg.bc_weight, rl_weight=cfg.rl_weight, q_filter=cfg.q_filter,
        critic_warmup=cfg.critic_warmup_steps, clip_return=cfg.clip_return)
    model.set_logger(Logger(folder=None, output_formats=[]))
    zero_output_layer(model.actor)
    model.actor_target.load_state_dict(model.actor.state_dict())
    return model


def zero_output_layer(actor: th.nn.Module) -> None:
    """Set the weights and bias of the actor's last linear layer to zero (its tanh output is
    then 0 for every input: the residual starts at zero)."""
    last = [m for m in actor.modules() if isinstance(m, th.nn.Linear)][-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.zero_()


def save_model(model: TD3BC, path: str | pathlib.Path) -> None:
    """``model.save(path)`` without the replay buffer (never saved by ``save``) and without the
    optimisers' moment estimates, which would double the file (continued training restarts
    Adam's statistics); the optimisers keep their state in memory."""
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


__all__ = ["LOSSES", "TD3BC", "build_model", "save_model", "zero_output_layer"]
