"""Paired evaluation of learned-policy checkpoints on fresh episodes of a training config's
conditions: is the RL phase better than the behaviour cloning it started from?

    python scripts/compare_checkpoints.py policies/checkpoints/residual_noisy/bc_model.zip \\
        policies/checkpoints/residual_noisy --names BC,RL --episodes 1000 --jobs 2
    python -m experiments.cli.compare_checkpoints runs/a runs/b --config residual_noisy

Every checkpoint (a ``.zip``, a run directory of ``scripts/train.py``, or ``learned``: the
committed policy's run directory, wherever the package is installed) runs the same episodes,
one reset seed each (``--seed``, ``--seed + 1``, ...): the same condition of the config's mixture,
scene and noise. The report gives each one's successes, mean steps and failures, each one after
the first against the first (episodes gained and lost, McNemar's exact p, the step difference
where both succeed) and the successes per condition. The conditions are the ``--config``
(a file or a built-in training config by name, as ``scripts/train.py`` takes it; default: the
``config.yaml`` beside the first checkpoint, the conditions it was trained on).
The default seeds, 600000 on, are outside the trainer's (demonstrations 100000 on, evaluations
500000 on).

Outputs: the report on stdout; with ``--out DIR`` also ``DIR/compare.md`` and
``DIR/episodes.csv``. A missing or bad checkpoint or config is one line on stderr naming it,
exit code 2. Ctrl-C reports the episodes that ended (exit code 130).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections.abc import Sequence

from experiments import cli

DEFAULT_SEED = 600000


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = cli.Parser(prog="compare_checkpoints.py",
                    description="Paired evaluation of learned-policy checkpoints on the same "
                                "fresh episodes.")
    ap.add_argument("checkpoints", nargs="+", help="checkpoint .zip files or run directories "
                                                   "(learned: the committed one); the first is "
                                                   "the reference")
    ap.add_argument("--names", help="comma-separated names, one per checkpoint (default: the "
                                    "file or directory names)")
    ap.add_argument("--config", help="training config whose conditions the episodes run in: a "
                                     "file or a built-in name (residual, residual_noisy, tiny; "
                                     "default: config.yaml beside the first checkpoint)")
    ap.add_argument("--episodes", type=int, default=1000, help="episodes (default %(default)s)")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED,
                    help="seed of the first episode (default %(default)s)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--out", help="directory for compare.md and episodes.csv")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap.parse_args(argv)


LEARNED = "learned"
"""The checkpoint argument that names the committed policy (its run directory,
``policies.learned.DEFAULT_CHECKPOINT``'s), as ``--policy learned`` does elsewhere."""


def _checkpoint_paths(checkpoints: Sequence[str]) -> list[str]:
    """The arguments with ``learned`` (when no such file or directory exists) replaced by the
    committed policy's run directory."""
    from policies.learned import DEFAULT_CHECKPOINT

    return [str(DEFAULT_CHECKPOINT.parent) if c == LEARNED and not pathlib.Path(c).exists()
            else c for c in checkpoints]


def _names(args: argparse.Namespace) -> list[str]:
    if args.names is None:
        out = []
        for c in args.checkpoints:
            p = pathlib.Path(c)
            if c == LEARNED and not p.exists():
                out.append(LEARNED)
                continue
            out.append(p.name if p.is_dir() else (p.parent.name + "/" + p.stem))
        return out
    names = [n.strip() for n in args.names.split(",")]
    if len(names) != len(args.checkpoints) or not all(names):
        raise ValueError(f"--names: {len(names)} names for {len(args.checkpoints)} checkpoints")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"--names: {', '.join(twice)} named twice (the report's columns and "
                         f"episodes.csv's are told apart by name)")
    return names


def _config_file(args: argparse.Namespace) -> pathlib.Path:
    if args.config is not None:
        from policies.training.config import builtin_configs, config_file

        path = config_file(args.config)
        if not path.is_file():
            raise FileNotFoundError(f"--config {args.config}: no such file (built-in configs: "
                                    f"{', '.join(builtin_configs())})")
        return path
    first = pathlib.Path(_checkpoint_paths(args.checkpoints)[0])
    run_dir = first if first.is_dir() else first.parent
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"no config.yaml beside {args.checkpoints[0]}; give --config")
    return path


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    from tqdm import tqdm

    from experiments.store import StoreError, check_writable
    from policies.training.compare import check_checkpoints, report, run_paired, write_csv
    from policies.training.config import load_train_config

    try:
        if args.episodes < 1:
            raise ValueError(f"--episodes {args.episodes}: must be at least 1")
        if args.jobs < 1:
            raise ValueError(f"--jobs {args.jobs}: must be at least 1")
        if args.seed < 0:
            raise ValueError(f"--seed {args.seed}: must be non-negative")
        names = _names(args)
        cfg_path = _config_file(args)
        cfg = load_train_config(cfg_path)
        checkpoints = _checkpoint_paths(args.checkpoints)
        check_checkpoints(checkpoints)
        if args.out:
            check_writable(pathlib.Path(args.out), ["compare.md", "episodes.csv"])
    except (ValueError, FileNotFoundError, StoreError) as exc:  # ConfigError is a ValueError
        return cli.fail(" ".join(str(exc).split()))

    seeds = range(args.seed, args.seed + args.episodes)
    shown = args.config or str(cfg_path)  # as given (the default: beside the checkpoint)
    title = f"Paired evaluation: {', '.join(names)} (the conditions of {shown})"
    code = 0
    with tqdm(total=len(seeds), desc="episodes", unit="ep", file=sys.stderr,
              disable=args.no_progress, dynamic_ncols=True) as bar:
        try:
            episodes = run_paired(checkpoints, cfg, seeds, jobs=args.jobs,
                                  on_episode=lambda ep: bar.update(1))
        except (ValueError, TypeError) as exc:  # the environment refuses the config
            bar.close()
            return cli.fail(f"the environment of {shown}: " + " ".join(str(exc).split()))
        except KeyboardInterrupt as exc:
            episodes = getattr(exc, "episodes", [])
            title += f", interrupted after {len(episodes)} of {len(seeds)} episodes"
            code = 130
    text = report(episodes, names, cfg.env_specs(), title)
    print(text, end="")
    if args.out:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "compare.md").write_text(text)
        write_csv(out / "episodes.csv", episodes, names)
    return code


if __name__ == "__main__":
    sys.exit(main())
