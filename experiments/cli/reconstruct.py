"""Needle reconstruction figure (the paper's Figs. 1 and 5): the live image, and top and side views
of PSM1's tool with the needle as reconstructed by PF and by cPFrp against the truth (see
:mod:`experiments.reconstruction`).

    python scripts/reconstruct.py --episodes 2 --seed 0 --out docs   # docs/reconstruction.png
    python scripts/reconstruct.py --episodes 4 --seed 10 --keypoint-noise-px 2 \\
        --ee-pos-noise-mm 2 --ee-rot-noise-deg 10 --out out/reconstruct

Writes ``OUT/reconstruction.png`` (``--per-episode``: also ``OUT/reconstruction_<i>.png``); prints
the errors (``--json``: one JSON object).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments import cli


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line (errors: one line, exit code 2)."""
    ap = cli.Parser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--episodes", type=cli.positive_int, default=2, help="episodes (figure rows)")
    ap.add_argument("--seed", type=cli.nonneg_int, default=0, help="seed of the first episode")
    cli.add_noise_flags(ap, keypoint_px=2.0, ee_pos_mm=1.0, ee_rot_deg=5.0)
    ap.add_argument("--steps", type=cli.nonneg_int, default=60, help="steps before the snapshot")
    ap.add_argument("--motion", choices=("wiggle", "still", "scripted"), default="wiggle",
                    help="PSM1 wiggles open loop (default), holds still, or the scripted "
                         "planner acts (closed loop: the two runs may then differ)")
    ap.add_argument("--keypoints", choices=("rendered", "projected"), default="rendered")
    ap.add_argument("--n-particles", type=cli.positive_int, default=None,
                    help="particles per tracker")
    cli.add_needle_radius(ap)
    ap.add_argument("--out", default="out/reconstruct", help="output directory")
    ap.add_argument("--per-episode", action="store_true", help="also one PNG per episode")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Draw the reconstruction figure the command line asks for; return the exit code."""
    args = parse_args(argv)
    from experiments.reconstruction import (
        LABELS,
        TRACKERS,
        ReconstructionConfig,
        run_reconstruction,
    )
    from experiments.runner import check_needle_radius
    from experiments.store import check_writable

    out = Path(args.out)
    try:
        kw = {k: getattr(args, k) for k in ("episodes", "seed", "keypoint_noise_px",
                                            "ee_pos_noise_mm", "ee_rot_noise_deg", "steps",
                                            "motion", "keypoints", "n_particles")}
        if args.needle_radius is not None:
            kw["needle_radius_mm"] = args.needle_radius
        cfg = ReconstructionConfig(**kw)
        check_needle_radius(cfg.needle_radius_mm, "--needle-radius")
        check_writable(out, ["reconstruction.png"])
        out.mkdir(parents=True, exist_ok=True)
    except cli.USAGE_ERRORS as exc:
        return cli.fail(exc)
    try:
        path, summary = run_reconstruction(cfg, out, args.per_episode,
                                           log=lambda msg: print(msg, file=sys.stderr))
    except KeyboardInterrupt:
        return cli.interrupted()
    if args.json:
        cli.print_json({"figure": str(path), "episodes": summary})
        return 0
    for row in summary:
        parts = [f"seed {row['seed']}:"]
        for t in TRACKERS:
            r = row[t]
            parts.append(f"{LABELS[t]} {r['rel_pos_mm']:.2f} mm {r['rel_rot_deg']:.1f} deg "
                         f"{'feasible' if r['feasible'] else 'infeasible'} (step {r['steps']})")
        print("  ".join(parts))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
