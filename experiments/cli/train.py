"""Train the learned regrasp policy on ``NeedleRegrasp-v0``: demonstrations of the scripted
planner, behaviour cloning of the zero residual, then TD3 on a residual correction of the
planner's PSM2 motion (stable-baselines3; :mod:`policies.learned`).

    python scripts/train.py                                   # configs/train/residual.yaml defaults
    python scripts/train.py --tracker cpfrp --out runs/cpfrp --set total_timesteps=50000
    python scripts/train.py --set bc_epochs=10 --set env_kwargs.keypoint_noise_px=3
    python scripts/train.py --config configs/train/residual_noisy.yaml --out runs/noisy
    python -m experiments.cli.train --config tiny --out runs/tiny    # installed: no scripts/

The library is :mod:`policies.training` (the stages, TD3+BC, the config and its
keys: :class:`policies.training.config.TrainConfig`); this module parses the command line and
prints. Configs are YAML keyed by environment id with a ``default`` section (``--config`` is a
file, or a built-in config by name: ``residual``, ``residual_noisy``, ``tiny``, also as their
checkout paths ``configs/train/NAME.yaml``, which then work from any directory and from an
installed package: :func:`policies.training.config.config_file`); ``--set key=value``
(values as YAML, ``env_kwargs.NAME=value``) and the flags below override the file.

Outputs in ``--out`` (default ``runs/residual_<tracker>_seed<seed>``): ``model.zip`` (the policy
the run ships: the best evaluation if it is behaviour cloning's, else the best RL evaluation only
if it beats behaviour cloning on ``confirm_episodes`` fresh paired episodes, McNemar's exact
p < ``confirm_alpha``, and behaviour cloning's otherwise), ``last_model.zip``, ``bc_model.zip``
(the behaviour-cloned policy), ``rl_model.zip``, ``confirm.md``, ``confirm.csv`` (the fresh
check's RL candidate, report and episodes), ``config.yaml``, ``meta.json``, ``log.csv`` (every
evaluation, paired with the first on the same episodes) and ``curve.png``. ``--jobs N`` runs the
fresh check in N worker processes (the same episodes). ``scripts/compare_checkpoints.py``
compares any checkpoints on fresh episodes. An ``--out`` that holds an earlier run's outputs is
refused (one line naming them) unless ``--overwrite`` is given, which deletes them first (so that
none of them passes as this run's).
Ctrl-C stops the current stage and saves what exists (exit code 130). A bad config, key or value
is one line on stderr naming the file or flag and the key, exit code 2, and nothing is written.
The last line on stdout is a JSON summary of the run.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections.abc import Sequence

from experiments import cli

DEFAULT_CONFIG = "configs/train/residual.yaml"


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    from policies.training.config import DEFAULT_ENV_ID

    ap = cli.Parser(prog="train.py",
                    description="Train the learned regrasp policy (a TD3 residual on the "
                                "scripted planner) on NeedleRegrasp-v0.")
    ap.add_argument("--config", default=DEFAULT_CONFIG,
                    help="hyperparameter YAML keyed by env id, or a built-in config by name "
                         "(residual, residual_noisy, tiny; default: %(default)s)")
    ap.add_argument("--env-id", default=DEFAULT_ENV_ID,
                    help="environment id (default: %(default)s)")
    ap.add_argument("--tracker", help="override the config's tracker (oracle, none, cpfrp, pf,"
                                      " ...)")
    ap.add_argument("--seed", type=int, help="override the config's seed")
    ap.add_argument("--total-timesteps", type=int, help="override total_timesteps (RL steps)")
    ap.add_argument("--demo-episodes", type=int, help="override demo_episodes")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override any config key (repeatable; env_kwargs.NAME=VALUE)")
    ap.add_argument("--out", help="output directory (default: runs/residual_<tracker>_seed<seed>"
                                  ", in a checkout its runs/)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="worker processes of the fresh check of RL against behaviour cloning "
                         "(default 1; the same episodes)")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace an earlier run's outputs in --out (they are deleted first)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap.parse_args(argv)


def config_path(arg: str) -> pathlib.Path:
    """``--config`` as a file: itself if it exists, else the built-in config it names
    (:func:`policies.training.config.config_file`).

    :raises ConfigError: no such file (the message lists the built-in configs).
    """
    from policies.training.config import ConfigError, builtin_configs, config_file

    path = config_file(arg)
    if not path.is_file():
        raise ConfigError(f"--config {arg}: no such file (built-in configs: "
                          f"{', '.join(builtin_configs())})")
    return path


def resolve(args: argparse.Namespace):
    """The run's :class:`~policies.training.config.TrainConfig`: the file, ``--set``, flags."""
    from policies.training.config import resolve_config

    flags = {"--tracker": ("tracker", args.tracker), "--seed": ("seed", args.seed),
             "--total-timesteps": ("total_timesteps", args.total_timesteps),
             "--demo-episodes": ("demo_episodes", args.demo_episodes)}
    return resolve_config(config_path(args.config), args.env_id, args.set, flags)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    from tqdm import tqdm

    from experiments.store import StoreError, check_writable
    from policies.training.config import ConfigError
    from policies.training.pipeline import EarlierRun, train

    if args.jobs < 1:
        return cli.fail(f"--jobs must be at least 1, got {args.jobs}")
    import gymnasium as gym

    import regrasp_env  # noqa: F401  (registers the environments)

    try:
        gym.spec(args.env_id)
    except gym.error.Error as exc:
        ours = sorted(k for k in gym.registry if k.startswith("NeedleRegrasp"))
        return cli.fail(f"--env-id {args.env_id}: not a registered environment ({exc}); "
                        f"this package registers {', '.join(ours)}")
    try:
        cfg = resolve(args)
    except ConfigError as exc:
        return cli.fail(exc)
    if args.out:
        out = pathlib.Path(args.out)
    else:
        from experiments.grid import default_runs_dir

        out = default_runs_dir() / f"residual_{cfg.tracker_label}_seed{cfg.seed}"
    try:
        check_writable(out)
    except StoreError as exc:
        return cli.fail(exc)
    command = cli.command_line("train", argv)
    try:
        meta = train(cfg, out, args.env_id, command, progress=not args.no_progress,
                     echo=lambda msg: tqdm.write(msg, file=sys.stderr), jobs=args.jobs,
                     overwrite=args.overwrite)
    except EarlierRun as exc:
        return cli.fail(f"--out {exc.out} holds an earlier training run "
                        f"({', '.join(exc.files)}); choose another --out, or pass "
                        f"--overwrite to replace it")
    except (ValueError, FileNotFoundError, ImportError) as exc:  # ConfigError is a ValueError
        return cli.fail(exc)
    best = meta.get("best", {})
    cli.print_json({"out": str(out), "wall_seconds": round(meta["wall_seconds"], 1),
                    "total_env_steps": meta["total_env_steps"],
                    "rl_timesteps": meta["rl_timesteps"],
                    "best_eval_success": best.get("success_rate"),
                    "best_stage": best.get("stage"), "ships": meta.get("ships"),
                    "interrupted": meta["interrupted"]})
    return 130 if meta["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
