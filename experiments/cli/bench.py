"""Benchmarks of the environment and the trackers (see :mod:`experiments.benchmark`). Prints
figures; asserts nothing.

    python scripts/bench.py            # readable table
    python scripts/bench.py --json     # one JSON object
"""

from __future__ import annotations

import sys

from experiments import cli


def main(argv: list[str] | None = None) -> int:
    """Run the benchmarks and print them; return the exit code."""
    ap = cli.Parser(description="Benchmarks of the environment, the trackers, the tool-collision "
                                "check and the policies; prints figures, asserts nothing.")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--steps", type=cli.positive_int, default=5000,
                    help="steps per throughput figure")
    ap.add_argument("--resets", type=cli.positive_int, default=200,
                    help="resets for the reset figure")
    ap.add_argument("--tracker-frames", type=cli.positive_int, default=200,
                    help="frames per tracker timing (the median of as many updates; the first "
                         "frames of a sequence, while the set converges, cost more)")
    ap.add_argument("--full-grid", action="store_true",
                    help="also time the full default evaluation grid (990 episodes: 900 and "
                         "the oracle row's 90, --jobs 2, minutes) as eval_full_grid_s")
    ap.add_argument("--grid-policy", default=None,
                    help="policy for --full-grid (default: the grid's own)")
    ap.add_argument("--renders", type=cli.positive_int, default=None,
                    help="render() calls for render_ms (default: steps / 50, at least 10)")
    ap.add_argument("--rendered-steps", type=cli.positive_int, default=None,
                    help="steps for env_steps_per_s_rendered (default: steps / 10, at least 20)")
    ap.add_argument("--detector-frames", type=cli.positive_int, default=None,
                    help="detections for detector_ms (default: steps / 50, at least 10)")
    ap.add_argument("--tracker-numpy", action="store_true",
                    help="also time every tracker with the compiled kernels off")
    ap.add_argument("--reference", default=None, metavar="MODULE:FUNC",
                    help="time another tracker implementation in the same run (reference_pf)")
    ap.add_argument("--trackers-only", action="store_true", help="skip the environment figures")
    ap.add_argument("--policy-episodes", type=cli.positive_int, default=None,
                    help="episodes per policy for policy_ms_* (default: steps / 500, at least 5)")
    ap.add_argument("--policies-only", action="store_true",
                    help="only the policies' figures (and the grid's with --full-grid)")
    ap.add_argument("--tracker-clock", choices=("wall", "cpu"), default="wall",
                    help="tracker timings in wall time (default) or the thread's CPU time")
    args = ap.parse_args(argv)
    from experiments.benchmark import run_benchmarks

    try:
        out = run_benchmarks(args.steps, args.resets, args.tracker_frames, args.renders,
                             args.rendered_steps, args.full_grid, args.grid_policy,
                             args.trackers_only, args.tracker_numpy, args.reference,
                             args.tracker_clock, detector_frames=args.detector_frames,
                             policy_episodes=args.policy_episodes,
                             policies_only=args.policies_only)
    except KeyboardInterrupt:
        return cli.interrupted()
    if args.json:
        cli.print_json(out)
        return 0
    for k, v in out.items():
        if k == "tracker_table":
            print(v)
        else:
            print(f"{k:36s} {v:10.3f}" if isinstance(v, float) else f"{k:36s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
