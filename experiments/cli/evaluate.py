"""Evaluate regrasping with a needle tracker in the loop: one cell, or the paper's Table I grid.

Single cell (prints a summary, or one JSON object with ``--json``)::

    python scripts/evaluate.py --policy scripted --tracker oracle --episodes 200 --seed 0 --json

Grid (trackers x end-effector noise x keypoint noise x trials), resumable, into ``--out DIR``::

    python scripts/evaluate.py --quick                          # small grid, under a minute
    python scripts/evaluate.py --grid paper --out runs/paper --jobs 2
    python scripts/evaluate.py --grid paper --out runs/abl \\
        --tracker-config configs/trackers/cpfrp.yaml --tracker-config my_cpfrp_500.yaml
    python scripts/evaluate.py --grid paper --out runs/mine --tracker-module my_tracker.py \\
        --tracker mine                                        # a tracker of your own

Trial ``i`` uses seed ``seed + i`` in every cell, so every tracker (and noise level) is run on the
same initial scenes and noise streams: comparisons are paired. ``--out DIR`` receives
``episodes.jsonl`` (one line per finished episode, appended atomically), ``grid.json`` (the grid;
a rerun with another grid is refused), ``table.md`` (Table I layout with 95 % Wilson intervals and
McNemar's exact test of the first two trackers), ``results.csv`` and ``success.png``. Rerunning
with the same ``--out`` skips finished episodes; a killed run loses only the episodes in flight;
an interrupted last line (a kill mid-write) is reported and set aside, never used. Everything is
checked (flags, grid and tracker files, the output directory, building every environment) before
the first episode runs; a problem is one line on stderr and return code 2.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time
from typing import Any

from experiments import cli
from experiments.failures import write_failures
from experiments.grid import Grid, default_runs_dir, grid_path, task_key
from experiments.report import REPORT_FILES, single_cell, summarize, write_reports
from experiments.runner import check_backend, check_setup, run_tasks, scene_mismatch
from experiments.store import EpisodeStore, check_writable
from regrasp_env.perception import TrackerError

STORE_FILES = ("episodes.jsonl", "grid.json", "inputs.json")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line (errors: one line, exit code 2)."""
    ap = cli.Parser(description="Evaluate regrasping with a tracker in the loop.")
    ap.add_argument("--policy", default=None,
                    help="policy: scripted, learned or a checkpoint path (single cell: scripted)")
    ap.add_argument("--tracker", default=None,
                    help="tracker: none, oracle, a name or a config (single cell: oracle)")
    ap.add_argument("--episodes", type=cli.positive_int, default=None,
                    help="episodes / trials per cell")
    ap.add_argument("--seed", type=cli.nonneg_int, default=None, help="seed of the first trial")
    cli.add_noise_flags(ap)
    ap.add_argument("--max-steps", type=cli.positive_int, default=None,
                    help="episode length (default 150)")
    ap.add_argument("--n-particles", type=cli.positive_int, default=None,
                    help="particles per tracker given by name (a --tracker-config file keeps "
                         "its own n_particles)")
    cli.add_needle_radius(ap)
    ap.add_argument("--keypoints", choices=("projected", "rendered", "detector"), default=None,
                    help="keypoints from the analytic projection (default), the rendered "
                         "images' segmentation, or the learned detector on the rendered images")
    ap.add_argument("--ee-filter", choices=("none", "kinematic"), default=None,
                    help="EE detections raw each step (default, the paper's) or filtered "
                         "through the exact kinematics")
    ap.add_argument("--no-oracle-row", action="store_true",
                    help="grid: leave out the oracle row (the policy with the oracle at every "
                         "EE-noise level, the table's ceiling)")
    ap.add_argument("--json", action="store_true", help="single cell: print one JSON object")
    ap.add_argument("--grid", default=None,
                    help="grid: a name in configs/experiments (paper, quick) or a YAML path")
    ap.add_argument("--quick", action="store_true", help="the small 'quick' grid")
    ap.add_argument("--tracker-config", action="append", default=None, metavar="PATH",
                    help="a tracker config (repeatable); replaces the grid's trackers")
    ap.add_argument("--tracker-module", action="append", default=None, metavar="MODULE",
                    help="a module that registers a tracker of your own (a dotted name or a "
                         ".py file; repeatable), imported before --tracker / the grid's "
                         "trackers are looked up and in every worker")
    ap.add_argument("--out", default=None, help="output directory (grid mode)")
    ap.add_argument("--jobs", type=cli.positive_int, default=1,
                    help="worker processes (default 1, serial)")
    ap.add_argument("--backend", choices=("local", "ray"), default="local")
    ap.add_argument("--ray-address", default=None, help="address of an existing Ray cluster")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap.parse_args(argv)


def is_single(args: argparse.Namespace) -> bool:
    """One cell (no grid, no output directory) or a grid run."""
    return not (args.grid or args.quick or args.out or args.tracker_config)


def check_flags(args: argparse.Namespace) -> None:
    """Refuse flags that contradict each other (one of them would be dropped silently).

    :raises ValueError: naming the flags.
    """
    if args.quick and args.grid:
        raise ValueError(f"--quick and --grid {args.grid}: give one grid")
    if args.tracker is not None and args.tracker_config:
        raise ValueError("--tracker and --tracker-config both set the trackers: give the "
                         "configs as --tracker-config (repeatable), or one --tracker")
    if args.json and not is_single(args):
        raise ValueError("--json prints the result of one cell; a grid (--grid, --quick, --out "
                         "or --tracker-config) writes table.md and results.csv instead")
    if args.ray_address is not None and args.backend != "ray":
        raise ValueError(f"--ray-address {args.ray_address} needs --backend ray")


def grid_from_args(args: argparse.Namespace) -> tuple[Grid, str]:
    """The grid the command line asks for, and the name of its file (or "command line").

    :raises ValueError: an invalid grid file or flag combination (naming the file or flag).
    """
    check_flags(args)
    if is_single(args):
        grid = Grid(name="single", policy="scripted", trackers=("oracle",),
                    ee_noise=((0.0, 0.0),), keypoint_noise_px=(0.0,), trials=200, seed=0,
                    n_particles=None, oracle_row=False)
        source = "command line"
    else:
        path = grid_path("quick" if args.quick and not args.grid else (args.grid or "paper"))
        grid, source = Grid.from_yaml(path), str(path)
    kw: dict[str, Any] = {}
    if args.policy is not None:
        kw["policy"] = args.policy
    if args.tracker is not None:
        kw["trackers"] = (args.tracker,)
    if args.tracker_config:
        kw["trackers"] = tuple(args.tracker_config)
    if args.tracker_module:
        kw["tracker_modules"] = tuple(grid.tracker_modules) + tuple(args.tracker_module)
    if args.episodes is not None:
        kw["trials"] = args.episodes
    if args.seed is not None:
        kw["seed"] = args.seed
    if args.keypoint_noise_px is not None:
        kw["keypoint_noise_px"] = (args.keypoint_noise_px,)
    if args.ee_pos_noise_mm is not None or args.ee_rot_noise_deg is not None:
        kw["ee_noise"] = ((args.ee_pos_noise_mm or 0.0, args.ee_rot_noise_deg or 0.0),)
    for key in ("max_steps", "n_particles", "keypoints", "ee_filter"):
        if getattr(args, key) is not None:
            kw[key] = getattr(args, key)
    if args.needle_radius is not None:
        kw["needle_radius_mm"] = args.needle_radius
    if args.no_oracle_row:
        kw["oracle_row"] = False
    try:
        return grid.replace(**kw), source
    except ValueError as exc:
        raise ValueError(f"command line: {exc}") from None


def _print_single(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        cli.print_json(result)
        return
    lo, hi = result["wilson95"]
    print(f"policy {result['policy']}, tracker {result['tracker']}, noise: "
          f"{result['keypoint_noise_px']:g} px, {result['ee_pos_noise_mm']:g} mm, "
          f"{result['ee_rot_noise_deg']:g} deg")
    print(f"success rate {result['successes']}/{result['episodes']} = "
          f"{result['success_rate']:.3f}  (95% Wilson interval {lo:.3f}-{hi:.3f})")
    print("failures: " + (", ".join(f"{r} {n}" for r, n in result["failure_reasons"].items()
                                    if n) or "none"))
    print(f"mean episode length {result['mean_steps']:.1f} steps, "
          f"{result['seconds']:.1f} s in all")


def main(argv: list[str] | None = None) -> int:
    """Run the evaluation the command line asks for; return the exit code."""
    args = parse_args(argv)
    single = is_single(args)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr)

    try:
        grid, source = grid_from_args(args)
        out = pathlib.Path(args.out) if args.out else (
            None if single else default_runs_dir() / grid.name)
        if out is not None:
            check_writable(out, STORE_FILES + REPORT_FILES)
        check_backend(args.backend)
        check_setup(grid, "--needle-radius" if args.needle_radius is not None
                    else f"{source}: needle_radius_mm")
        store = EpisodeStore(out, grid, log=log) if out is not None else None
        records = {} if store is None else store.records
        tasks = [t for t in grid.tasks() if task_key(t) not in records]
        stale = (scene_mismatch(list(records.values()), str(store.path))
                 if store is not None and records else None)
        if stale and tasks:   # resuming would mix two versions of the environment in one table
            raise ValueError(f"{stale}; resuming would mix two versions in one table: use a "
                             f"new --out directory or delete this one")
        if stale:             # nothing left to run: the report is the recorded episodes'
            log(f"warning: {stale}; the report below is of the recorded episodes")
    except cli.USAGE_ERRORS as exc:
        return cli.fail(exc)
    except KeyboardInterrupt:  # while checking the set-up: no episode ran
        log("interrupted before the first episode ran; rerun the same command")
        return 130
    if store is not None and len(records):
        log(f"resuming {out}: {len(records)} episodes done, {len(tasks)} to run")
    bar = None
    if not args.no_progress and tasks:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc="episodes", unit="ep", file=sys.stderr)
    successes = [0]

    def on_result(rec: dict[str, Any]) -> None:
        if store is not None:
            store.append(rec)
        else:
            records[task_key(rec)] = rec
        successes[0] += rec["success"]
        if bar is not None:
            bar.update(1)
            bar.set_postfix(successes=successes[0])

    t0 = time.perf_counter()
    try:
        run_tasks(tasks, on_result, args.backend, args.jobs, args.ray_address)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        log(f"interrupted: {len(records)} episodes are saved"
            + (f" in {store.path}; rerun the same command to resume" if store else ""))
        return 130
    except TrackerError as exc:   # a tracker of the user's that broke: stop, keep the episodes
        if bar is not None:
            bar.close()
        saved = "" if store is None else (
            f"; {len(records)} finished episode{'' if len(records) == 1 else 's'} saved in "
            f"{store.path}")
        cli.fail(f"{exc}{saved}")
        return 1
    if bar is not None:
        bar.close()
    elapsed = time.perf_counter() - t0
    if out is None:
        _print_single(single_cell(grid, records, elapsed), args.json)
        return 0
    try:
        table = write_reports(out, grid, summarize(grid, records))
        write_failures(out, grid, records)
    except KeyboardInterrupt:  # the reports are the episodes': none is left half written
        for name in REPORT_FILES:
            (out / name).unlink(missing_ok=True)
        log(f"interrupted while writing the reports: the {len(records)} episodes are saved in "
            f"{store.path if store else out}; rerun the same command to write "
            f"{', '.join(REPORT_FILES)}")
        return 130
    print(table)
    print(f"{len(records)} episodes in {out} ({elapsed:.1f} s this run): episodes.jsonl, "
          f"table.md, results.csv, success.png, failures.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
