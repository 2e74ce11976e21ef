"""Tracking experiment: the paper's Fig. 4 in NeedleRegrasp-v0 (see :mod:`experiments.tracking`).

    python scripts/track.py --quick                  # a small run, well under a minute
    python scripts/track.py --out runs/track         # 20 trials x 100 steps x sigma_n 1..5
    python scripts/track.py --ee-noise --out runs/track_ee   # and the three EE-noise levels
    python scripts/track.py --slip 50 --out runs/slip        # needle slips at step 50
    python scripts/track.py --trackers cpfrp,cpfrp_tuned,cpfrp_tuned:untold --reference
    python scripts/track.py --camera-fov-deg 65 --trackers pf,cpfrp,cpfrp_tuned

``--trackers`` takes methods and named configurations (``trackers.TRACKER_CONFIGS``); a named
configuration (``cpfrp_tuned``) is told the recording's noise unless written ``NAME:untold``, a
method is not unless written ``NAME:told`` (:func:`experiments.grid.tracker_spec`).
``--reference`` adds the batch posterior of the static grasp (the data's limit; refused with
``--ee-noise`` or ``--slip``, where it is none). ``--camera-fov-deg`` records with a camera of that
horizontal field of view (the default camera's is 31.8 deg), which every tracker then uses.

Outputs in ``--out``: ``steps.csv`` (one row per tracker and step; errors in the columns
``pos_mm``, ``rot_deg``, ``rel_pos_mm``, ``rel_rot_deg``), ``summary.md`` (per tracker and noise
level, mean over trials of the per-trial mean error, +- std), ``errors.png``; with ``--slip``,
``slip.md`` with the steps each tracker needs to re-acquire the needle (a slip at step S needs
``--steps`` >= S + 4: re-acquired means 5 consecutive steps within tolerance, the slip's the
first; :data:`experiments.tracking.REACQUIRED_STEPS`).
The files are written under temporary names and moved into place together at the end: Ctrl-C
at any point is ``interrupted: nothing written`` (exit code 130) and leaves none of them, an
earlier run's in ``--out`` as they were.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
from typing import Any

from experiments import cli
from experiments.grid import DEFAULT_NEEDLE_RADIUS_MM, default_runs_dir
from experiments.runner import check_needle_radius
from experiments.store import check_writable
from experiments.tracking import (
    EE_LEVELS,
    KEYPOINT_LEVELS,
    OUTPUT_FILES,
    REACQUIRED_STEPS,
    REFERENCE,
    TRACKER_ORDER,
    TrackingConfig,
    check_camera,
    min_steps_for_slip,
    reference_problem,
    run_experiment,
    tracker_spec,
    write_reports,
)
from regrasp_env.perception import TrackerError
from trackers.registry import load_tracker_modules

field_of_view = cli.flag_type(float, lambda v: 0.0 < v < 180.0,
                              "a field of view strictly between 0 and 180 deg")

QUICK_TRIALS, QUICK_STEPS, QUICK_PARTICLES = 2, 30, 500
QUICK_KEYPOINT_LEVELS = KEYPOINT_LEVELS[::2]
"""``--quick``: at most 2 trials of 30 steps, 500 particles, sigma_n 1, 3, 5 px by default."""


def _levels(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got {text!r}") \
            from None
    if any(not math.isfinite(v) or v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"values must be finite and >= 0, got {text!r}")
    if len(set(values)) != len(values):   # the level's rows would be written twice
        raise argparse.ArgumentTypeError(f"a level named twice in {text!r}")
    return values


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line (errors: one line, exit code 2); ``args.config`` is the
    experiment's :class:`~experiments.tracking.TrackingConfig`."""
    ap = cli.Parser(description="Tracking experiment (the paper's Fig. 4).")
    ap.add_argument("--trackers", default=",".join(TRACKER_ORDER),
                    help="comma-separated tracker names (default: the five methods): methods "
                         "and named configurations (cpfrp_tuned: told the recording's noise; "
                         "NAME:untold / NAME:told to choose)")
    ap.add_argument("--reference", action="store_true",
                    help="add the batch posterior of the static grasp on the same detections "
                         "(the data's limit; ~7 s per trial; not with --ee-noise or --slip)")
    ap.add_argument("--camera-fov-deg", type=field_of_view, default=None, metavar="DEG",
                    help="camera horizontal field of view (default: the environment's camera, "
                         "31.8 deg)")
    ap.add_argument("--trials", type=cli.positive_int, default=20)
    ap.add_argument("--steps", type=int, default=100, help="steps per trial (>= 2)")
    ap.add_argument("--keypoint-noise-px", type=_levels, default=None,
                    help="comma-separated sigma_n values (px; default 1,2,3,4,5, with "
                         "--keypoints detector 0: the detector's own errors)")
    ap.add_argument("--ee-noise", action="store_true",
                    help="also the paper's EE-noise levels (1 mm, 5 deg) and (2 mm, 10 deg)")
    ap.add_argument("--n-particles", type=cli.positive_int, default=None,
                    help="default: each config's")
    ap.add_argument("--seed", type=cli.nonneg_int, default=0)
    ap.add_argument("--slip", type=int, default=None, metavar="STEP",
                    help="the needle slips in PSM1's jaws to a new grasp at this step (at "
                         f"most --steps - {REACQUIRED_STEPS - 1}: re-acquisition is judged over "
                         f"{REACQUIRED_STEPS} steps)")
    ap.add_argument("--keypoints", choices=("projected", "rendered", "detector"),
                    default="projected",
                    help="keypoints: analytic projection + noise, the rendered segmentation, or "
                         "the learned detector on the rendered images (default: projected)")
    ap.add_argument("--ee-filter", choices=("none", "kinematic"), default="none",
                    help="EE detections raw (default) or filtered through the kinematics")
    cli.add_needle_radius(ap)
    ap.add_argument("--tracker-module", action="append", default=[], metavar="MODULE",
                    help="a module that registers a tracker of your own (a dotted name or a .py "
                         "file; repeatable), imported before --trackers is read")
    ap.add_argument("--quick", action="store_true", help="a small run (seconds)")
    ap.add_argument("--out", default=None,
                    help="output directory (default runs/track; with --quick runs/track_quick)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    kps = args.keypoint_noise_px
    if kps is None and args.keypoints == "detector":  # the detector's own errors, no added noise
        kps = (0.0,)
    if args.quick:
        args.trials, args.steps = min(args.trials, QUICK_TRIALS), min(args.steps, QUICK_STEPS)
        kps = QUICK_KEYPOINT_LEVELS if kps is None else kps
        args.n_particles = QUICK_PARTICLES if args.n_particles is None else args.n_particles
    try:
        load_tracker_modules(args.tracker_module)
    except ValueError as exc:
        ap.error(f"argument --tracker-module: {exc}")
    names = [t.strip().lower() for t in args.trackers.split(",") if t.strip()]
    if not names:
        ap.error("argument --trackers: no tracker named")
    for name in names:
        if name == REFERENCE:
            ap.error("argument --trackers: 'reference' is not a tracker; add the row with "
                     "--reference")
        try:
            tracker_spec(name, "argument --trackers")
        except ValueError as exc:
            ap.error(str(exc))
    if len(set(names)) != len(names):
        ap.error(f"argument --trackers: a tracker named twice in {args.trackers!r}")
    if args.steps < 2:
        ap.error(f"argument --steps: must be >= 2, got {args.steps}")
    if args.slip is not None and args.slip < 1:
        ap.error(f"argument --slip: must be a step >= 1, got {args.slip}")
    if args.slip is not None and min_steps_for_slip(args.slip) > args.steps:
        cap = f" (--quick runs at most {QUICK_STEPS})" if args.quick else ""
        ap.error(f"argument --slip: a slip at step {args.slip} needs --steps >= "
                 f"{min_steps_for_slip(args.slip)} (re-acquired means {REACQUIRED_STEPS} "
                 f"consecutive steps within tolerance, the slip's the first), got --steps "
                 f"{args.steps}{cap}")
    ee_levels = EE_LEVELS if args.ee_noise else EE_LEVELS[:1]
    kps = KEYPOINT_LEVELS if kps is None else kps
    problem = reference_problem(ee_levels, args.slip, kps) if args.reference else None
    if problem:
        flag = ("--ee-noise" if args.ee_noise else "--slip" if args.slip is not None
                else "--keypoint-noise-px")
        ap.error(f"argument --reference: not with {flag}: {problem}")
    try:
        args.config = TrackingConfig(
            trackers=tuple(names), tracker_modules=tuple(args.tracker_module),
            trials=args.trials, steps=args.steps,
            keypoint_noise_px=kps, ee_noise=ee_levels,
            n_particles=args.n_particles, seed=args.seed, slip_step=args.slip,
            keypoints=args.keypoints, ee_filter=args.ee_filter,
            needle_radius_mm=(DEFAULT_NEEDLE_RADIUS_MM if args.needle_radius is None
                              else args.needle_radius),
            reference=args.reference, camera_fov_deg=args.camera_fov_deg)
    except ValueError as exc:
        ap.error(str(exc))
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the tracking experiment the command line asks for; return the exit code."""
    args = parse_args(argv)
    bars: list[Any] = []       # the progress bar, for Ctrl-C to close
    try:
        return _run(args, bars)
    except KeyboardInterrupt:  # anywhere in the run: the reports are staged, none is left
        return cli.interrupted(*bars)


def _run(args: argparse.Namespace, bars: list[Any]) -> int:
    """The experiment of ``main`` after the parsing (Ctrl-C is ``main``'s); its progress bar
    goes into ``bars``."""
    cfg: TrackingConfig = args.config
    out = pathlib.Path(args.out) if args.out else default_runs_dir() / (
        "track_quick" if args.quick else "track")
    try:
        check_writable(out, OUTPUT_FILES)
        check_needle_radius(cfg.needle_radius_mm, "--needle-radius")
        try:
            check_camera(cfg)
        except ValueError as exc:
            raise ValueError(f"--camera-fov-deg: {exc}") from None
    except cli.USAGE_ERRORS as exc:
        return cli.fail(exc)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=len(cfg.levels()) * cfg.trials * len(cfg.rows()),
                   desc="tracker runs", unit="run", file=sys.stderr)
        bars.append(bar)
    try:
        result = run_experiment(cfg, on_run=None if bar is None else lambda: bar.update(1))
    except TrackerError as exc:   # a tracker of the user's that broke
        if bar is not None:
            bar.close()
        cli.fail(f"{exc}; nothing written")
        return 1
    if bar is not None:
        bar.close()
    try:
        text, slip_text = write_reports(out, cfg, result)   # all or none of the files
    except OSError as exc:
        return cli.fail(f"{exc}; nothing written")
    print(text)
    if slip_text is not None:
        print(slip_text)
    print(f"wrote {out}/steps.csv, summary.md, errors.png" + (", slip.md" if slip_text else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
