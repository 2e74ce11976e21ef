"""Tolerance curve: success rate of a policy on the oracle's estimate with a fixed error
(see :mod:`experiments.tolerance`).

    python scripts/tolerance.py --quick                           # a few minutes
    python scripts/tolerance.py --pos-mm 0,0.25,0.5,1,2 --rot-deg 0,5,10,20 --episodes 100 \\
        --policy scripted --out runs/tolerance
    python scripts/tolerance.py --quick --json   # {"pos_mm": {...}, "rot_deg": {...}}

Trial ``i`` uses seed ``seed + i`` at every level and draws its error direction from that seed
(paired). ``--out`` receives ``table.md``, ``results.csv`` and ``tolerance.png``.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

from experiments import cli
from experiments.grid import DEFAULT_NEEDLE_RADIUS_MM
from experiments.store import check_writable

OUTPUT_FILES = ("table.md", "results.csv", "tolerance.png")
QUICK_POS_MM = (0.0, 0.5, 1.0, 2.0)
QUICK_ROT_DEG = (0.0, 5.0, 10.0, 20.0)


def _levels(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got {text!r}") \
            from None
    if not values or any(not math.isfinite(v) or v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"values must be finite and >= 0, got {text!r}")
    return values


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = cli.Parser(prog="tolerance.py",
                    description="Success rate against a fixed estimate error.")
    ap.add_argument("--policy", default="scripted",
                    help="scripted, learned or a checkpoint path (default: scripted)")
    ap.add_argument("--pos-mm", type=_levels, default=None,
                    help="position error levels (mm), comma-separated")
    ap.add_argument("--rot-deg", type=_levels, default=None,
                    help="rotation error levels (deg), comma-separated")
    ap.add_argument("--episodes", type=cli.positive_int, default=None,
                    help="paired trials per level")
    ap.add_argument("--seed", type=cli.nonneg_int, default=0, help="seed of the first trial")
    ap.add_argument("--quick", action="store_true",
                    help=f"levels {QUICK_POS_MM} mm and {QUICK_ROT_DEG} deg, 40 episodes each")
    ap.add_argument("--out", default=None, help="directory for table.md, results.csv, png")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.quick:
        args.pos_mm = args.pos_mm or QUICK_POS_MM
        args.rot_deg = args.rot_deg or QUICK_ROT_DEG
        args.episodes = args.episodes or 40
    if args.pos_mm is None and args.rot_deg is None:
        ap.error("give --pos-mm and/or --rot-deg levels, or --quick")
    args.episodes = args.episodes or 100
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import gymnasium as gym
    from tqdm import tqdm

    import regrasp_env  # noqa: F401  (registers the env)
    from experiments import tolerance as tol
    from policies import load_policy

    levels: dict[str, tuple[float, ...]] = {}
    if args.pos_mm:
        levels["pos"] = tuple(v * 1e-3 for v in args.pos_mm)
    if args.rot_deg:
        levels["rot"] = tuple(math.radians(v) for v in args.rot_deg)
    out = pathlib.Path(args.out) if args.out else None
    try:
        if out is not None:
            check_writable(out, OUTPUT_FILES)
        probe = gym.make("NeedleRegrasp-v0")
        load_policy(args.policy, probe)
        probe.close()
    except cli.USAGE_ERRORS as exc:
        return cli.fail(exc)
    total = args.episodes * sum(len(v) for v in levels.values())
    bar = tqdm(total=total, desc="episodes", unit="ep", file=sys.stderr,
               disable=args.no_progress)
    t0 = time.perf_counter()
    try:
        result = tol.tolerance_curve(lambda: gym.make("NeedleRegrasp-v0"),
                                     lambda env: load_policy(args.policy, env), levels,
                                     args.episodes, args.seed, progress=bar.update)
    except KeyboardInterrupt:
        return cli.interrupted(bar)
    bar.close()
    title = (f"Tolerance curve: policy {args.policy}, oracle estimate with a fixed error, "
             f"{args.episodes} paired trials per level (seeds {args.seed}.."
             f"{args.seed + args.episodes - 1})")
    if out is not None:
        from experiments.report import reset_scenes_line

        out.mkdir(parents=True, exist_ok=True)
        stamp = reset_scenes_line(range(args.seed, args.seed + args.episodes),
                                  DEFAULT_NEEDLE_RADIUS_MM)
        (out / "table.md").write_text(tol.markdown(result, title) + "\n" + stamp + "\n",
                                      encoding="utf-8")
        tol.write_csv(out / "results.csv", result)
        tol.plot(out / "tolerance.png", result, title)
    if args.json:
        cli.print_json(tol.summary(result))
    else:
        print(tol.markdown(result, title))
        print(f"{total} episodes in {time.perf_counter() - t0:.1f} s"
              + (f"; written to {out}" if out else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
