"""Train the needle-keypoint detector of ``keypoints="detector"`` on frames rendered from the
environment (domain-randomised), and write a checkpoint with its records.

    python scripts/train_detector.py                                  # the committed recipe
    python scripts/train_detector.py --out runs/detector --epochs 4 --n-train 600
    python scripts/train_detector.py --set net.channels=[16,32,48,64] --set appearance.blur_prob=0.3
    python scripts/train_detector.py --config configs/detector/train.yaml --out runs/mine
    python -m experiments.cli.train_detector --out runs/detector      # installed: no scripts/

The library is :mod:`regrasp_env.detector_training` (the recipe and every key:
:class:`regrasp_env.detector_training.DetectorTrainConfig`); this module parses the command line and
prints. ``--set KEY=VALUE`` (the value as YAML; nested keys with dots) and the flags override the
config file. Outputs in ``--out`` (default ``runs/detector_seed<seed>``, in a checkout its
``runs/``): ``model.pt``, ``config.yaml``, ``meta.json``, ``log.csv``, ``curve.png``,
``examples.png``; the committed checkpoint is such a directory
(``regrasp_env/checkpoints/detector``). An ``--out`` that holds an earlier run's outputs is refused
unless ``--overwrite`` is given (which deletes them before the run writes). A bad config, key or
value is one line on stderr naming it, exit code 2, and nothing is written. Ctrl-C during training
finishes with the best epoch so far (exit code 130); before the first epoch has ended it saves
nothing (one line, exit code 130). The last line on stdout is a JSON summary of the run.
"""

from __future__ import annotations

import pathlib
import sys

from experiments import cli
from experiments.store import StoreError, check_writable


def parse_args(argv: list[str] | None):
    ap = cli.Parser(prog="train_detector.py",
                    description="Train the needle-keypoint detector (keypoints='detector').")
    ap.add_argument("--config", help="a DetectorTrainConfig YAML (default: the built-in "
                                     "defaults, as configs/detector/train.yaml)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key (repeatable; nested keys with dots, e.g. "
                         "net.threshold=0.4)")
    ap.add_argument("--n-train", type=cli.positive_int, help="override n_train (frames)")
    ap.add_argument("--epochs", type=cli.positive_int, help="override epochs")
    ap.add_argument("--seed", type=cli.nonneg_int, help="override seed")
    ap.add_argument("--out", help="output directory (default: runs/detector_seed<seed>)")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace an earlier run's outputs in --out (deleted before it writes)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Parse, train, print; return the exit code."""
    args = parse_args(argv)
    from regrasp_env.detector_training import (
        DetectorTrainConfig,
        apply_overrides,
        earlier_outputs,
        train,
    )

    try:
        cfg = (DetectorTrainConfig.from_yaml(args.config) if args.config
               else DetectorTrainConfig())
        sets = list(args.set)
        for flag, key in (("n_train", "n_train"), ("epochs", "epochs"), ("seed", "seed")):
            if getattr(args, flag) is not None:
                sets.append(f"{key}={getattr(args, flag)}")
        cfg = apply_overrides(cfg, sets)
        if args.out:
            out = pathlib.Path(args.out)
        else:
            from experiments.grid import default_runs_dir

            out = default_runs_dir() / f"detector_seed{cfg.seed}"
        check_writable(out)
        earlier = earlier_outputs(out)
        if earlier and not args.overwrite:
            raise ValueError(f"--out {out} holds an earlier detector training run "
                             f"({', '.join(earlier)}); choose another --out, or pass "
                             f"--overwrite to replace it")
    except (ValueError, StoreError) as exc:
        return cli.fail(exc)
    command = cli.command_line("train_detector", argv)
    print(f"training the keypoint detector into {out} ({cfg.n_train} frames, "
          f"{cfg.epochs} epochs)", flush=True)
    try:
        meta = train(cfg, out, command=command, progress=not args.no_progress,
                     say=lambda msg: print(msg, flush=True), overwrite=args.overwrite)
    except KeyboardInterrupt:
        partial = earlier_outputs(out)
        print("interrupted before the first epoch ended: nothing saved" if not partial else
              f"interrupted while saving: {out} holds an incomplete run ({', '.join(partial)})",
              file=sys.stderr)
        return 130
    val = meta["validation"]
    cli.print_json({"out": str(out), "best_epoch": meta["best_epoch"],
                    "threshold": meta["threshold"], "median_px": val["median_px"],
                    "p95_px": val["p95_px"], "miss_rate": val["miss_rate"],
                    "swap_rate": val["swap_rate"], "minutes": meta["timings_s"]["total_s"] / 60,
                    "checkpoint_bytes": meta["checkpoint_bytes"],
                    "interrupted": "interrupted" in meta})
    return 130 if "interrupted" in meta else 0


if __name__ == "__main__":
    sys.exit(main())
