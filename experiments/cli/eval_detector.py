"""Accuracy of the needle-keypoint detector against the analytic projection, on held-out seeds:
frames with the tools in view (the arms moved as in an episode), the plain reset frames, the
frames of scripted-planner episodes, the bare needle (tools out of view), and the randomised look.

    python scripts/eval_detector.py                                  # print the table
    python scripts/eval_detector.py --out docs/results               # detector.md + figure
    python scripts/eval_detector.py --checkpoint runs/detector --frames 100 --episodes 5 --json
    python -m experiments.cli.eval_detector --frames 50 --episodes 2   # installed: no scripts/

The library is :mod:`regrasp_env.detector_eval` (the figures and their definitions) and
:mod:`regrasp_env.detector_data` (the frames and their labels); this module parses, composes the
sets and prints. With ``--out`` it writes ``detector.md`` (the table, the definitions, the
inference time and the command) and ``detector.png``. A bad flag or checkpoint is one
line on stderr, exit code 2.
"""

from __future__ import annotations

import os
import pathlib
import sys

from experiments import cli
from experiments.store import StoreError, check_writable


def parse_args(argv: list[str] | None):
    ap = cli.Parser(prog="eval_detector.py", description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--checkpoint", help="detector checkpoint (default: the committed one)")
    ap.add_argument("--threshold", type=cli.flag_type(float, lambda v: 0.0 <= v <= 1.0,
                                                      "a number in [0, 1]"),
                    help="override its confidence threshold")
    ap.add_argument("--frames", type=cli.positive_int, default=300,
                    help="frames per sampled set (default: %(default)s)")
    ap.add_argument("--episodes", type=cli.nonneg_int, default=20,
                    help="scripted-planner episodes (default: %(default)s; 0: none)")
    ap.add_argument("--every", type=cli.positive_int, default=5,
                    help="label every k-th step of the episodes (default: %(default)s)")
    ap.add_argument("--seed", type=cli.nonneg_int, default=300_000,
                    help="first held-out seed (default: %(default)s; training uses 100000+, "
                         "validation 200000+)")
    ap.add_argument("--out", help="write detector.md and detector.png here")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Parse, evaluate, print (and write); return the exit code."""
    args = parse_args(argv)
    from regrasp_env import detector as det

    try:
        overrides = {} if args.threshold is None else {"threshold": args.threshold}
        detector = det.load_detector(args.checkpoint, **overrides)
        out = pathlib.Path(args.out) if args.out else None
        if out is not None:
            check_writable(out, ["detector.md", "detector.png"])
    except (ValueError, OSError, StoreError) as exc:
        return cli.fail(exc)
    from regrasp_env import detector_data as dd
    from regrasp_env import detector_eval as ev

    try:
        progress = not args.no_progress and not args.json
        seeds = range(args.seed, args.seed + args.frames)
        moved = dd.SceneVariation(hide_tools_prob=0.0)
        plain = dd.SceneVariation(psm1_move_prob=0.0, psm2_near_prob=0.0, psm2_home_shift=0.0,
                                  hide_tools_prob=0.0)
        bare = dd.SceneVariation(hide_tools_prob=1.0)
        sets = {
            "tools in view": dd.render_frames(seeds, variation=moved, labels=True,
                                              progress=progress, desc="tools in view"),
            "reset frames": dd.render_frames(seeds, variation=plain, labels=True,
                                             progress=progress, desc="reset frames"),
        }
        if args.episodes:
            from policies import load_policy
            from regrasp_env.env import NeedleRegraspEnv

            env = NeedleRegraspEnv(tracker="oracle")
            sets["scripted episodes"] = dd.episode_frames(
                env, load_policy("scripted", env), range(args.seed, args.seed + args.episodes),
                every=args.every, keep_labels=True, progress=progress)
            env.close()
        sets["tools out of view"] = dd.render_frames(seeds, variation=bare, labels=True,
                                                     progress=progress, desc="tools out of view")
        sets["randomised look, tools in view"] = dd.render_frames(
            seeds, dd.Appearance(), variation=moved, labels=True, progress=progress,
            desc="randomised look")
        results = ev.evaluate_sets(detector, sets)
        if detector.config.arc_fit and detector.config.max_along_std_px is not None:
            # what the along-wire check costs and buys: the same frames, every body point reported
            unchecked = detector.replace(max_along_std_px=None)
            for name in ("tools in view", "scripted episodes"):
                if name in sets:
                    results[f"{name}, without the along-wire check"] = ev.accuracy(
                        ev.detect_frames(unchecked, sets[name]), sets[name])
        timing = ev.time_detector(detector, sets["tools in view"].images)
        timing["load_average_1min"] = os.getloadavg()[0]
    except KeyboardInterrupt:
        return cli.interrupted()
    command = cli.command_line("eval_detector", argv)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        figure = out / "detector.png"
        examples = sets.get("scripted episodes", sets["tools in view"])
        ev.plot_examples(detector, examples, figure, title="detector on held-out frames")
        text = ev.report(results, timing, detector, command, figure.name)
        (out / "detector.md").write_text(text)
    if args.json:
        cli.print_json({"results": results, "timing": timing})
        return 0
    print(ev.markdown_table(results))
    print(f"detect(): median {timing['median_ms']:.2f} ms per stereo pair "
          f"(load average {timing['load_average_1min']:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
