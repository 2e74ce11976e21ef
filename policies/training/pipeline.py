"""The training pipeline of the learned regrasp policy (a residual on the scripted planner,
:mod:`policies.learned`), one function per stage.

:func:`train` runs, on one :class:`Run` (the environments, the TD3+BC model, the data so far and
the records):

1. :func:`demonstrations`: the scripted planner alone (zero residual) on the seeds
   ``demo_seed + i``, with exploration noise on the residual in a fraction of the episodes
   (:func:`policies.training.data.rollout`);
2. :func:`behaviour_cloning`: the TD3 actor regressed on the zero residual (it starts at zero;
   this stage's evaluation is the planner's own success rate, the reference RL must beat);
3. :func:`reinforcement`: TD3 (:class:`~policies.training.td3bc.TD3BC`, a replay buffer
   pre-filled with every transition so far), the critic pre-trained on that buffer, the TD3+BC
   actor loss pulling the residual toward zero where the critic sees no gain;
4. :func:`confirmation`: the fresh check. The best evaluation is chosen on the same 100
   episodes it is scored on, so a gain of two or three episodes there is mostly the choice
   itself. When an RL evaluation is the best, it and behaviour cloning run ``confirm_episodes``
   fresh paired episodes (seeds ``confirm_seed + i``, :func:`policies.training.compare.run_paired`)
   and the RL policy stays ``model.zip`` only if it gains more episodes than it loses there
   with McNemar's exact p below ``confirm_alpha``; otherwise ``model.zip`` becomes the
   behaviour-cloned policy. The RL candidate is kept as ``rl_model.zip`` either way.

Without demonstrations (``demo_episodes = 0``) stages 1-2 give way to one evaluation of the
untrained policy (:func:`initial_evaluation`). Every stage ends with an evaluation on the fixed
seeds ``eval_seed + i`` (:meth:`Run.record`: a row of ``log.csv``; the best evaluation so far,
ties to the later, is saved as ``model.zip``, which the fresh check may replace); RL evaluates
every ``eval_freq`` steps. The first evaluation (behaviour cloning's: the planner itself;
without demonstrations the untrained policy's) is the reference of every later one: each row
gives the episodes it succeeds in and the reference fails (``gained``), the reverse (``lost``)
and McNemar's exact p on those pairs, so that an RL gain is read as a paired test on the same
episodes, not as two rates side by side.

Random streams (so that a run is reproducible from ``seed``): SB3's ``set_random_seed(seed)``
(Python, numpy and torch global state: network initialisation, replay sampling, target noise),
a ``numpy`` generator ``default_rng(seed)`` for the exploration noise of the demonstrations and
the cloning minibatches, and fixed episode seeds for every stage but RL (one seeded reset, then
the environment's stream).

Outputs in ``out``: ``model.zip`` (the policy the run ships: an SB3 zip without replay buffer
and optimiser moments), ``last_model.zip``, ``bc_model.zip`` (the behaviour-cloned policy, the
reference the RL phase must beat; with demonstrations), ``rl_model.zip``, ``confirm.md`` and
``confirm.csv`` (the fresh check's candidate, report and episodes; when it ran),
``config.yaml`` (the resolved config keyed by env id, loadable as a training config),
``meta.json`` (command, seed, library versions, seeds used, stage timings and outcomes, every
evaluation, the fresh check, ``ships``: the stage ``model.zip`` comes from), ``log.csv`` and
``curve.png`` (:mod:`policies.training.records`). Nothing is written before the environments
and the model exist, so a configuration the environment refuses leaves ``out`` untouched. A
``KeyboardInterrupt`` stops the current stage and saves what exists (``meta["interrupted"]``;
interrupted before the fresh check decided, an RL best evaluation is kept as ``rl_model.zip``
and ``model.zip`` is behaviour cloning's, as when the check refuses it, and
``meta["confirmation"]`` says the check did not finish).

A directory that holds an earlier run's outputs (any of :data:`OUTPUTS`) is refused
(:class:`EarlierRun`, before anything is built) unless ``overwrite`` is given; then those files
are deleted once the environments and the model exist, so that none of them (a ``model.zip``
the run would otherwise leave in place if interrupted before its first evaluation, an
``rl_model.zip`` or ``confirm.md`` of a check this run does not make) passes as this run's.
"""

from __future__ import annotations

import json
import pathlib
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv
from tqdm import tqdm

from policies.base import episode_outcome
from policies.learned import LearnedPolicy
from policies.training.compare import Episode, report, run_paired, write_csv
from policies.training.config import DEFAULT_ENV_ID, TrainConfig
from policies.training.data import Episodes, behaviour_clone, prefill, rollout
from policies.training.records import CsvLog, json_default, library_versions, plot_curve
from policies.training.td3bc import TD3BC, build_model, save_model
from policies.training.wrappers import make_raw_env, make_train_env
from regrasp_env.config import json_ready
from regrasp_env.stats import mcnemar_exact
from regrasp_env.task import FAILURE_REASONS

OUTPUTS = ("model.zip", "last_model.zip", "bc_model.zip", "rl_model.zip", "confirm.md",
           "confirm.csv", "config.yaml", "meta.json", "log.csv", "curve.png")
"""The files a training run writes into its output directory."""


class EarlierRun(FileExistsError):
    """The output directory holds an earlier training run's outputs (``files``)."""

    def __init__(self, out: pathlib.Path, files: Sequence[str]) -> None:
        self.out, self.files = out, tuple(files)
        super().__init__(f"{out} holds an earlier training run ({', '.join(self.files)}); "
                         f"choose another output directory or overwrite it")


def earlier_outputs(out: pathlib.Path) -> list[str]:
    """The names of :data:`OUTPUTS` that exist in ``out``."""
    return [name for name in OUTPUTS if (out / name).exists()]


ALGORITHM = ("residual TD3 (TD3+BC actor loss toward the zero residual) on the closed-loop "
             "scripted planner, the replay buffer pre-filled with the planner's demonstrations")


def evaluate(policy: BasePolicy, env: gym.Env, seeds: Iterable[int]) -> dict[str, Any]:
    """Deterministic episodes of an SB3 policy (acting through :class:`LearnedPolicy`).

    :param policy: the SB3 policy (set to eval mode).
    :param env: the raw environment.
    :param seeds: one reset seed per episode.
    :return: ``success_rate``, ``successes``, ``episodes``, ``mean_steps``, the count of each
        failure reason, and ``outcomes`` (the success of each episode, in the order of ``seeds``).
    """
    pol = LearnedPolicy(env=env, sb3_policy=policy)
    policy.set_training_mode(False)
    outcomes: list[bool] = []
    steps: list[int] = []
    reasons = Counter[str]()
    for seed in seeds:
        ok, reason, n = episode_outcome(pol, env, seed)
        steps.append(n)
        outcomes.append(ok)
        if not ok:
            reasons[reason] += 1
    k, succ = len(steps), sum(outcomes)
    return {"success_rate": succ / k, "successes": succ, "episodes": k,
            "mean_steps": float(np.mean(steps)), **{r: reasons.get(r, 0) for r in FAILURE_REASONS},
            "outcomes": outcomes}


@dataclass
class Run:
    """What the stages share: the config, the environments (``raw_env`` for rollouts,
    ``eval_env`` for evaluations, ``venv`` for TD3), the model, the data so far,
    the numpy generator, the counters and the records. Made by :func:`setup`."""

    cfg: TrainConfig
    env_id: str
    out: pathlib.Path
    raw_env: gym.Env
    eval_env: gym.Env
    venv: DummyVecEnv
    model: TD3BC
    rng: np.random.Generator
    meta: dict[str, Any]
    log: CsvLog
    t_start: float
    progress: bool = True
    echo: Callable[[str], None] | None = None
    jobs: int = 1
    data: Episodes = field(default_factory=Episodes)
    env_steps: int = 0
    best: float = -1.0
    reference: list[bool] | None = None

    @property
    def eval_seeds(self) -> range:
        return range(self.cfg.eval_seed, self.cfg.eval_seed + self.cfg.eval_episodes)

    def bar(self, total: int, desc: str, unit: str) -> tqdm:
        """A progress bar on stderr (disabled without ``progress``)."""
        return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=not self.progress,
                    dynamic_ncols=True, leave=True)

    def say(self, message: str) -> None:
        if self.echo is not None:
            self.echo(message)

    def record(self, stage: str, **extra: Any) -> dict[str, Any]:
        """Evaluate the current policy; add the row to ``log.csv`` and ``meta``; save it as
        ``model.zip`` if it is the best so far (ties to the later). The first evaluation becomes
        the reference; a later row gets ``gained``, ``lost`` and ``mcnemar_p`` against it.

        :param stage: the stage label of the row.
        :param extra: further columns (``rl_steps``, losses).
        :return: the evaluation (:func:`evaluate`, without ``outcomes``).
        """
        res = evaluate(self.model.policy, self.eval_env, self.eval_seeds)
        outcomes = res.pop("outcomes")
        if self.reference is None:
            self.reference = outcomes
        else:
            test = mcnemar_exact(outcomes, self.reference)
            extra = {"gained": test["only_first"], "lost": test["only_second"],
                     "mcnemar_p": test["p_value"], **extra}
        row = {"stage": stage, "env_steps": self.env_steps,
               "gradient_steps": self.model.n_updates,
               "wall_s": time.perf_counter() - self.t_start, **res, **extra}
        self.log.add(row)
        self.meta["evaluations"].append({k: v for k, v in row.items() if v != ""})
        if res["success_rate"] >= self.best:
            self.best = res["success_rate"]
            save_model(self.model, self.out / "model.zip")
            self.meta["best"] = {"stage": stage, "env_steps": self.env_steps,
                                 "rl_steps": extra.get("rl_steps", 0), **res}
        self.say(f"[{stage}] env steps {self.env_steps}: eval success "
                 f"{res['successes']}/{res['episodes']}")
        return res

    def close(self) -> None:
        self.venv.close()
        self.raw_env.close()
        self.eval_env.close()


def setup(cfg: TrainConfig, env_id: str, out: pathlib.Path, command: str, progress: bool = True,
          echo: Callable[[str], None] | None = None, overwrite: bool = False) -> Run:
    """Seed, make the environments and the model, then create ``out`` with
    ``config.yaml`` and the header of ``log.csv``.

    :param overwrite: delete an earlier run's outputs in ``out`` (after the environments and
        the model exist) instead of refusing the directory.
    :raises EarlierRun: ``out`` holds an earlier run's outputs and not ``overwrite`` (``out``
        untouched).
    :raises ConfigError: the environment refuses the configuration (``out`` untouched).
    """
    earlier = earlier_outputs(out)
    if earlier and not overwrite:
        raise EarlierRun(out, earlier)
    th.set_num_threads(1)
    set_random_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t_start = time.perf_counter()
    envs: list[Any] = []
    try:
        envs.append(make_raw_env(cfg, env_id))
        envs.append(make_raw_env(cfg, env_id))
        envs.append(DummyVecEnv([lambda: make_train_env(cfg, env_id)]))
        model = build_model(cfg, envs[2])
    except BaseException:
        for env in envs:
            env.close()
        raise
    raw_env, eval_env, venv = envs
    for name in earlier:
        (out / name).unlink()
    out.mkdir(parents=True, exist_ok=True)
    cfg.save_yaml(out / "config.yaml", env_id)
    c = cfg
    meta: dict[str, Any] = {
        "env_id": env_id, "command": command, "seed": c.seed, "config": cfg.to_dict(),
        "versions": library_versions(), "algorithm": ALGORITHM,
        "interrupted": False, "stages": {}, "evaluations": [],
        "eval_seeds": [c.eval_seed, c.eval_seed + c.eval_episodes - 1],
        "seeds_used": {"demos": [c.demo_seed, c.demo_seed + c.demo_episodes - 1],
                       "rl": f"one seeded reset (seed {c.seed}), then the env's stream"},
    }
    if earlier:
        meta["replaced"] = earlier
    run = Run(cfg=cfg, env_id=env_id, out=out, raw_env=raw_env, eval_env=eval_env, venv=venv,
               model=model, rng=rng, meta=meta, log=CsvLog(out / "log.csv"),
               t_start=t_start, progress=progress, echo=echo)
    if earlier:
        run.say(f"replaced an earlier run's outputs in {out}: {', '.join(earlier)}")
    return run


# ---------------------------------------------------------------------------- stages
def demonstrations(run: Run) -> None:
    """Stage 1: ``demo_episodes`` episodes of the planner (exploration noise in
    ``demo_noise_fraction`` of them), added to ``run.data``."""
    c, t0 = run.cfg, time.perf_counter()
    seeds = range(c.demo_seed, c.demo_seed + c.demo_episodes)
    with run.bar(len(seeds), "demos", "ep") as b:
        demos, outcomes = rollout(run.raw_env, seeds, None, c.demo_noise,
                                  c.demo_noise_fraction, run.rng, b)
    run.data.extend(demos)
    run.env_steps += len(demos)
    run.meta["stages"]["demos"] = {"episodes": len(demos.episodes), "transitions": len(demos),
                                   "outcomes": outcomes, "seconds": time.perf_counter() - t0}


def _clone(run: Run, epochs: int, lr: float, desc: str) -> float:
    """Behaviour cloning of the actor on ``run.data``; the target actor follows."""
    with run.bar(epochs, desc, "epoch") as b:
        loss = behaviour_clone(run.model.actor, run.data, epochs, run.cfg.bc_batch_size, lr,
                               run.rng, b)
    run.model.actor_target.load_state_dict(run.model.actor.state_dict())
    return loss


def behaviour_cloning(run: Run) -> None:
    """Stage 2: ``bc_epochs`` of behaviour cloning on the demonstrations; then evaluate and save
    the cloned policy as ``bc_model.zip``."""
    t0 = time.perf_counter()
    loss = _clone(run, run.cfg.bc_epochs, run.cfg.bc_learning_rate, "behaviour cloning")
    run.meta["stages"]["bc"] = {"epochs": run.cfg.bc_epochs, "loss": loss,
                                "seconds": time.perf_counter() - t0}
    run.record("bc", bc_loss=loss)
    save_model(run.model, run.out / "bc_model.zip")


def initial_evaluation(run: Run) -> None:
    """Instead of stages 1-2 (no demonstrations): evaluate the untrained policy."""
    run.record("init")


class _EvaluateEvery(BaseCallback):
    """Counts environment steps and evaluates every ``eval_freq`` RL steps."""

    def __init__(self, run: Run, bar: tqdm) -> None:
        super().__init__()
        self.run, self.rl_bar = run, bar

    def _on_step(self) -> bool:
        self.run.env_steps += 1
        self.rl_bar.update(1)
        if self.num_timesteps % self.run.cfg.eval_freq == 0:
            res = self.run.record("rl", rl_steps=self.num_timesteps,
                                  **self.run.model.dump_losses())
            self.rl_bar.set_postfix(eval=f"{res['success_rate']:.2f}", refresh=False)
        return True


def reinforcement(run: Run) -> None:
    """Stage 3: TD3 for ``total_timesteps`` steps (nothing if 0): pre-fill the replay
    buffer with every transition so far, give the BC term the demonstrations' pairs (the zero
    residual), pre-train the
    critic ``critic_pretrain_steps`` updates, learn (evaluating every ``eval_freq`` steps, and
    once more at the end unless the last step was an evaluation)."""
    c, model = run.cfg, run.model
    if c.total_timesteps <= 0:
        return
    t0 = time.perf_counter()
    n_pre = prefill(model.replay_buffer, run.data) if run.data.episodes else 0
    if run.data.episodes:
        model.set_demonstrations(*run.data.bc_tensors())
    pre = c.critic_pretrain_steps if n_pre > 0 else 0
    if pre:
        with run.bar(pre, "critic pre-training", "update") as b:
            done = 0
            while done < pre:
                k = min(500, pre - done)
                closs = model.train_critic(k, c.batch_size)
                done += k
                b.update(k)
                b.set_postfix(critic_loss=f"{closs:.4f}", refresh=False)
    run.meta["stages"]["rl_setup"] = {"prefilled_transitions": n_pre,
                                      "critic_pretrain_steps": pre}
    rl_bar = run.bar(c.total_timesteps, "TD3", "step")
    try:
        # log_interval=None: SB3 must not dump (and so clear) the logger's loss means itself
        model.learn(total_timesteps=c.total_timesteps, callback=_EvaluateEvery(run, rl_bar),
                    log_interval=None, progress_bar=False)  # type: ignore[arg-type]
    finally:
        rl_bar.close()
    run.meta["stages"]["rl"] = {"timesteps": int(model.num_timesteps),
                                "gradient_steps": int(model.n_updates),
                                "seconds": time.perf_counter() - t0}
    if model.num_timesteps % c.eval_freq:
        run.record("rl", rl_steps=model.num_timesteps, **model.dump_losses())


def confirm_decision(rl: Sequence[bool], bc: Sequence[bool], alpha: float) -> dict[str, Any]:
    """The rule of the fresh check: the RL policy ships only if, on the same episodes, it
    succeeds in more of those that behaviour cloning fails than the reverse, and McNemar's exact
    test on those discordant episodes gives ``p < alpha``.

    :param rl: the RL candidate's success in each episode.
    :param bc: behaviour cloning's, on the same episodes.
    :param alpha: the significance level (``confirm_alpha``).
    :return: ``ships`` (``"rl"`` or ``"bc"``), ``gained``, ``lost``, ``mcnemar_p``, ``alpha``.
    """
    test = mcnemar_exact(rl, bc)
    gained, lost, p = test["only_first"], test["only_second"], test["p_value"]
    ships = "rl" if gained > lost and p < alpha else "bc"
    return {"ships": ships, "gained": gained, "lost": lost, "mcnemar_p": p, "alpha": alpha}


def _cloned(run: Run) -> bool:
    """Whether this run cloned a policy (``bc_model.zip`` of its own, not one an earlier run
    left in ``out``)."""
    return "bc" in run.meta.get("stages", {}) and (run.out / "bc_model.zip").is_file()


def confirmation(run: Run) -> None:
    """Stage 4, the fresh check (module docstring): nothing unless ``confirm_episodes`` > 0,
    there were demonstrations and an RL evaluation is the best; then ``rl_model.zip``,
    ``confirm.md``, ``confirm.csv``, ``meta["confirmation"]``, and ``model.zip`` replaced by
    ``bc_model.zip`` unless the RL candidate passes :func:`confirm_decision`."""
    c, out = run.cfg, run.out
    best = run.meta.get("best", {})
    cloned = _cloned(run)
    if c.confirm_episodes <= 0 or not cloned:
        why = ("confirm_episodes is 0" if c.confirm_episodes <= 0
               else "no behaviour-cloned policy (no demonstrations)")
        run.meta["confirmation"] = {"ran": False, "why": why}
        return
    if best.get("stage") != "rl":
        run.meta["confirmation"] = {"ran": False, "why": f"the best evaluation is "
                                    f"{best.get('stage')}'s, not an RL one"}
        return
    t0 = time.perf_counter()
    shutil.copyfile(out / "model.zip", out / "rl_model.zip")
    seeds = range(c.confirm_seed, c.confirm_seed + c.confirm_episodes)
    run.meta["confirmation"] = {"ran": False, "why": "interrupted: model.zip is the best "
                                "evaluation", "seeds": [seeds[0], seeds[-1]]}
    with run.bar(len(seeds), "fresh check (BC, RL)", "ep") as b:
        episodes: list[Episode] = run_paired(
            [out / "bc_model.zip", out / "rl_model.zip"], c, seeds, jobs=run.jobs,
            env_id=run.env_id, on_episode=lambda _: b.update(1))
    decision = confirm_decision([e.success[1] for e in episodes],
                                [e.success[0] for e in episodes], c.confirm_alpha)
    if decision["ships"] == "bc":
        shutil.copyfile(out / "bc_model.zip", out / "model.zip")
    title = (f"Fresh check of the RL candidate ({best.get('rl_steps')} RL steps) against "
             f"behaviour cloning: {decision['ships'].upper()} ships")
    (out / "confirm.md").write_text(report(episodes, ["BC", "RL"], c.env_specs(), title))
    write_csv(out / "confirm.csv", episodes, ["BC", "RL"])
    conf = {"ran": True, "seeds": [seeds[0], seeds[-1]], "episodes": len(episodes),
            "candidate": {"stage": "rl", "rl_steps": best.get("rl_steps")},
            "bc_successes": sum(e.success[0] for e in episodes),
            "rl_successes": sum(e.success[1] for e in episodes), **decision,
            "seconds": time.perf_counter() - t0}
    run.meta["confirmation"] = conf
    run.say(f"[fresh check] {conf['episodes']} episodes: BC {conf['bc_successes']}, RL "
            f"{conf['rl_successes']} (+{conf['gained']} -{conf['lost']}, McNemar p "
            f"{conf['mcnemar_p']:.2g}): model.zip is "
            f"{'the RL policy' if conf['ships'] == 'rl' else 'behaviour cloning'}")


def confirmation_note(conf: dict[str, Any]) -> str:
    """The fresh check's outcome in two lines for ``curve.png`` (empty if it did not run)."""
    if not conf.get("ran"):
        return ""
    return (f"fresh check, {conf['episodes']} other episodes: RL +{conf['gained']} /\n"
            f"-{conf['lost']} against BC, McNemar p = {conf['mcnemar_p']:.2g}: "
            f"model.zip = {'RL' if conf['ships'] == 'rl' else 'BC'}")


def finish(run: Run) -> None:
    """Save ``last_model.zip`` (and ``model.zip`` if no evaluation saved one), ``meta.json``
    and ``curve.png``; close the environments."""
    meta = run.meta
    meta["wall_seconds"] = time.perf_counter() - run.t_start
    meta["total_env_steps"] = run.env_steps
    meta["rl_timesteps"] = int(run.model.num_timesteps)
    meta["gradient_steps"] = int(run.model.n_updates)
    save_model(run.model, run.out / "last_model.zip")
    if not (run.out / "model.zip").exists():
        save_model(run.model, run.out / "model.zip")
    conf = meta.get("confirmation", {})
    if (meta.get("interrupted") and meta.get("best", {}).get("stage") == "rl" and _cloned(run)
            and run.cfg.confirm_episodes > 0 and conf.get("ships") is None):
        # an RL network ships only after passing the fresh check, which did not finish
        if not (run.out / "rl_model.zip").exists():
            shutil.copyfile(run.out / "model.zip", run.out / "rl_model.zip")
        shutil.copyfile(run.out / "bc_model.zip", run.out / "model.zip")
        conf = meta["confirmation"] = {
            "ran": False, "ships": "bc", **{k: v for k, v in conf.items() if k == "seeds"},
            "why": "interrupted before the fresh check decided: model.zip is behaviour "
                   "cloning's; the unchecked RL candidate is rl_model.zip"}
    meta["ships"] = conf.get("ships") or meta.get("best", {}).get("stage")
    (run.out / "meta.json").write_text(json.dumps(json_ready(meta), indent=1,
                                                  default=json_default))
    plot_curve(run.out / "log.csv", run.out / "curve.png",
               f"{run.env_id}, tracker {run.cfg.tracker}, seed {run.cfg.seed}",
               confirmation_note(conf))
    run.close()


def train(cfg: TrainConfig, out: str | pathlib.Path, env_id: str = DEFAULT_ENV_ID,
          command: str = "", progress: bool = True,
          echo: Callable[[str], None] | None = None, jobs: int = 1,
          overwrite: bool = False) -> dict[str, Any]:
    """Run every stage; write the artefacts into ``out``.

    :param cfg: the training config.
    :param out: the output directory (created).
    :param env_id: the registered environment id.
    :param command: the command line, recorded in ``meta.json``.
    :param progress: show progress bars on stderr.
    :param echo: receives one line per evaluation (and the interruption notice).
    :param jobs: worker processes of the fresh check (its episodes do not depend on it).
    :param overwrite: replace an earlier run's outputs in ``out`` (else :class:`EarlierRun`).
    :return: ``meta`` (as written to ``meta.json``).
    :raises EarlierRun: ``out`` holds an earlier run and not ``overwrite`` (nothing written).
    :raises ConfigError: the environment refuses the configuration (nothing written).
    """
    run = setup(cfg, env_id, pathlib.Path(out), command, progress, echo, overwrite)
    run.jobs = jobs
    stages: list[tuple[str, Callable[[Run], None]]] = (
        [("demos", demonstrations), ("bc", behaviour_cloning)]
        if cfg.demo_episodes else [("setup", initial_evaluation)])
    stages += [("rl", reinforcement), ("confirm", confirmation)]
    stage = "setup"
    try:
        for name, run_stage in stages:
            stage = name
            run_stage(run)
    except KeyboardInterrupt:
        run.meta["interrupted"] = True
        run.meta["interrupted_in"] = stage
        run.say(f"\ninterrupted during {stage}: saving what exists")
    finally:
        finish(run)
    return run.meta


__all__ = ["ALGORITHM", "OUTPUTS", "EarlierRun", "Run", "behaviour_cloning", "confirm_decision",
           "confirmation", "confirmation_note", "demonstrations", "earlier_outputs", "evaluate",
           "finish", "initial_evaluation", "reinforcement", "setup", "train"]
