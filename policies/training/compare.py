"""Paired evaluation of learned-policy checkpoints on a training config's conditions.

Every checkpoint runs the same episodes: one reset seed per episode gives the condition (the
variant of the config's mixture, :meth:`~policies.training.wrappers.EnvVariants.variant_of`), the
scene and the noise, so two checkpoints differ only where their actions do. A difference is read
as McNemar's exact test on the episodes only one of them succeeds in
(:func:`regrasp_env.stats.mcnemar_exact`), which is how an RL phase is checked against the
behaviour cloning it started from (``bc_model.zip`` of a training run) on seeds the training
never evaluated on. The trainer's own evaluations (``log.csv``) use 100 fixed episodes that also
choose ``model.zip``; this is the check on fresh ones.

:func:`run_paired` runs the episodes (serial or in spawned worker processes, one environment
and every checkpoint loaded once per process); :func:`report` writes the markdown summary.
The command line is :mod:`experiments.cli.compare_checkpoints` (``scripts/compare_checkpoints.py``).
"""

from __future__ import annotations

import math
import pathlib
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from policies.base import episode_outcome
from policies.training.config import DEFAULT_ENV_ID, TrainConfig
from policies.training.wrappers import EnvVariants, make_raw_env
from regrasp_env.stats import mcnemar_exact


@dataclass(frozen=True)
class Episode:
    """The outcome of one seed for every checkpoint (in the order given)."""

    seed: int
    variant: int
    success: tuple[bool, ...]
    reason: tuple[str, ...]
    steps: tuple[int, ...]


_STATE: dict[str, Any] = {}


def _init(checkpoints: Sequence[str], cfg: TrainConfig, env_id: str) -> None:
    """Build this process's environment and policies (once per process)."""
    import torch

    from policies.learned import LearnedPolicy

    torch.set_num_threads(1)
    env = make_raw_env(cfg, env_id)
    _STATE["env"] = env
    _STATE["policies"] = [LearnedPolicy(path, env) for path in checkpoints]


def _run(seed: int) -> Episode:
    env = _STATE["env"]
    out = [episode_outcome(p, env, seed) for p in _STATE["policies"]]
    variant = env.variant_of(seed) if isinstance(env, EnvVariants) else 0
    return Episode(seed=int(seed), variant=variant, success=tuple(o[0] for o in out),
                   reason=tuple(o[1] for o in out), steps=tuple(o[2] for o in out))


def _run_in_worker(task: tuple[int, tuple[Sequence[str], TrainConfig, str]]) -> Episode:
    """A worker's task: its first builds the process's state, inside the task, so that an
    error there reaches the parent (an initializer's error would make the pool respawn its
    workers for ever)."""
    seed, setup = task
    if "env" not in _STATE:
        _init(*setup)
    return _run(seed)


def check_checkpoints(checkpoints: Sequence[str | pathlib.Path]) -> list[str]:
    """The checkpoint files (a ``.zip`` or a run directory each), each loaded once to check it.

    :raises FileNotFoundError, ValueError: naming the checkpoint and the problem.
    """
    from policies.learned import load_sb3_policy, resolve_checkpoint

    files = [str(resolve_checkpoint(c)) for c in checkpoints]
    for f in files:
        load_sb3_policy(f)
    return files


def run_paired(checkpoints: Sequence[str | pathlib.Path], cfg: TrainConfig, seeds: Sequence[int],
               jobs: int = 1, env_id: str = DEFAULT_ENV_ID,
               on_episode: Callable[[Episode], None] | None = None) -> list[Episode]:
    """Run every checkpoint on the episodes ``seeds`` of ``cfg``'s environment (its mixture).

    :param checkpoints: checkpoint files or run directories.
    :param cfg: the training config whose environment (and variants) the episodes run in.
    :param seeds: one reset seed per episode.
    :param jobs: worker processes (1: in this process).
    :param on_episode: called with each episode as it ends (a progress bar).
    :return: the episodes in the order of ``seeds``; on ``KeyboardInterrupt`` the ones that
        ended (every checkpoint's run of each), and the exception propagates with them as
        its ``episodes`` attribute.
    :raises FileNotFoundError, ValueError: a checkpoint that is missing or not one (loading it
        is the check; :func:`check_checkpoints` checks them before any episode runs).
    """
    from policies.learned import resolve_checkpoint

    files = [str(resolve_checkpoint(c)) for c in checkpoints]
    done: dict[int, Episode] = {}

    def take(ep: Episode) -> None:
        done[ep.seed] = ep
        if on_episode is not None:
            on_episode(ep)

    try:
        if jobs <= 1 or len(seeds) <= 1:
            try:
                _init(files, cfg, env_id)
                for s in seeds:
                    take(_run(s))
            finally:
                env = _STATE.pop("env", None)
                if env is not None:
                    env.close()
                _STATE.clear()
        else:
            import multiprocessing as mp
            import pickle

            setup = (files, cfg, env_id)
            pickle.loads(pickle.dumps(setup))  # what the workers receive must load there
            ctx = mp.get_context("spawn")  # a fresh PyBullet client per worker process
            with ctx.Pool(jobs) as pool:
                tasks = [(int(s), setup) for s in seeds]
                for ep in pool.imap_unordered(_run_in_worker, tasks, chunksize=4):
                    take(ep)
    except KeyboardInterrupt as exc:
        exc.episodes = [done[s] for s in seeds if s in done]  # type: ignore[attr-defined]
        raise
    return [done[s] for s in seeds]


def _fmt_p(p: float) -> str:
    return f"{p:.3g}"


def report(episodes: Sequence[Episode], names: Sequence[str], specs: Sequence[Any],
           title: str = "") -> str:
    """Markdown: each checkpoint's successes, mean steps and failures; each one after the first
    against the first (episodes gained and lost, McNemar's exact p, the mean step difference on
    the episodes both succeed in); successes per condition.

    :param episodes: from :func:`run_paired`.
    :param names: one per checkpoint.
    :param specs: ``TrainConfig.env_specs()`` (``(tracker, kwargs)`` per condition).
    """
    n = len(episodes)
    k = len(names)
    lines = [f"# {title or 'Paired evaluation of checkpoints'}", "",
             f"{n} episodes, the same for every checkpoint (seeds "
             f"{min(e.seed for e in episodes)}..{max(e.seed for e in episodes)})." if n else
             "No episode ended.", ""]
    if not n:
        return "\n".join(lines) + "\n"
    lines += ["| checkpoint | successes | rate | mean steps (all episodes) | failures |",
              "|---|---|---|---|---|"]
    for i, name in enumerate(names):
        succ = sum(e.success[i] for e in episodes)
        steps = sum(e.steps[i] for e in episodes) / n
        fails = Counter(e.reason[i] for e in episodes if not e.success[i])
        text = ", ".join(f"{r} {c}" for r, c in sorted(fails.items())) or "none"
        lines.append(f"| {name} | {succ}/{n} | {succ / n:.3f} | {steps:.1f} | {text} |")
    if k > 1:
        lines += ["", f"Against {names[0]} on the same episodes (gained: episodes it succeeds in "
                  f"and {names[0]} fails; lost: the reverse; steps: mean difference on the "
                  "episodes both succeed in):", "",
                  "| checkpoint | gained | lost | McNemar p | steps (both succeed) |",
                  "|---|---|---|---|---|"]
        first = [e.success[0] for e in episodes]
        for i in range(1, k):
            test = mcnemar_exact([e.success[i] for e in episodes], first)
            both = [e.steps[i] - e.steps[0] for e in episodes if e.success[0] and e.success[i]]
            d = sum(both) / len(both) if both else math.nan
            lines.append(f"| {names[i]} | {test['only_first']} | {test['only_second']} | "
                         f"{_fmt_p(test['p_value'])} | {d:+.2f} over {len(both)} |")
    lines += ["", "Successes per condition:", "",
              "| condition | episodes | " + " | ".join(names) + " |",
              "|---|---|" + "---|" * k]
    for v in sorted({e.variant for e in episodes}):
        eps = [e for e in episodes if e.variant == v]
        tracker, kwargs = specs[v]
        label = f"{tracker} " + ", ".join(f"{key}={val}" for key, val in kwargs.items()
                                          if key != "needle_radius")
        cells = " | ".join(str(sum(e.success[i] for e in eps)) for i in range(k))
        lines.append(f"| {label.strip()} | {len(eps)} | {cells} |")
    return "\n".join(lines) + "\n"


def write_csv(path: pathlib.Path, episodes: Sequence[Episode], names: Sequence[str]) -> None:
    """``episodes.csv``: seed, condition, then success, failure reason and steps per checkpoint."""
    import csv

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "variant", *[f"{n}_{c}" for n in names
                                         for c in ("success", "reason", "steps")]])
        for e in episodes:
            w.writerow([e.seed, e.variant, *[x for i in range(len(names))
                                             for x in (int(e.success[i]), e.reason[i],
                                                       e.steps[i])]])


__all__ = ["Episode", "check_checkpoints", "report", "run_paired", "write_csv"]
