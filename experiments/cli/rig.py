"""The rig check (see :mod:`experiments.rig`): whether the exact joints give away the arms'
relative pose across episodes, on the fixed rig and with jittered bases.

    python scripts/rig.py --out docs/results            # fixed rig and 10 mm / 10 deg jitter
    python scripts/rig.py --episodes 100 --json          # quicker; one JSON object

``--out`` receives ``rig.md``, written only when both rigs are measured (an interrupted run
writes nothing and returns 130).
"""

from __future__ import annotations

import math
import pathlib
import sys

from experiments import cli
from experiments.store import check_writable

OUTPUT_FILES = ("rig.md",)


def main(argv: list[str] | None = None) -> int:
    ap = cli.Parser(prog="rig.py", description="What the exact joints reveal of the arms' "
                                               "relative pose across episodes.")
    ap.add_argument("--episodes", type=cli.positive_int, default=400,
                    help="episodes per rig (default 400; the last fifth are the test set)")
    ap.add_argument("--steps", type=cli.positive_int, default=5,
                    help="samples per episode (default 5)")
    ap.add_argument("--jitter-mm", type=cli.positive_float, default=10.0,
                    help="base_jitter_pos of the jittered rig (mm, default 10)")
    ap.add_argument("--jitter-deg", type=cli.positive_float, default=10.0,
                    help="base_jitter_rot of the jittered rig (deg, default 10)")
    ap.add_argument("--epochs", type=cli.positive_int, default=4000,
                    help="training epochs of the probe network (default 4000)")
    ap.add_argument("--seed", type=cli.nonneg_int, default=0, help="first episode's seed")
    cli.add_noise_flags(ap, ee_pos_mm=2.0, ee_rot_deg=10.0)
    ap.add_argument("--out", default=None, help="directory for rig.md")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.episodes < 2:
        ap.error(f"argument --episodes: at least 2 (the last fifth, at least one, is the test "
                 f"set, and the probe needs one to learn from), got {args.episodes}")
    from regrasp_env.task import MAX_BASE_JITTER_ROT

    if args.jitter_deg > math.degrees(MAX_BASE_JITTER_ROT):
        ap.error(f"argument --jitter-deg: must be at most "
                 f"{math.degrees(MAX_BASE_JITTER_ROT):g}, got {args.jitter_deg:g}")
    try:
        if args.out is not None:
            check_writable(pathlib.Path(args.out), OUTPUT_FILES)
        import gymnasium as gym
        from tqdm import tqdm

        import regrasp_env  # noqa: F401  (registers the env)
        from experiments import rig
    except cli.USAGE_ERRORS as exc:
        return cli.fail(exc)

    rigs = (("fixed", 0.0, 0.0),
            (f"jittered {args.jitter_mm:g} mm / {args.jitter_deg:g} deg",
             args.jitter_mm * 1e-3, math.radians(args.jitter_deg)))
    results = []
    bar = tqdm(total=len(rigs) * args.episodes, unit="episode", disable=args.no_progress,
               file=sys.stderr)
    try:
        for name, pos, rot in rigs:
            env = gym.make("NeedleRegrasp-v0", tracker="oracle",
                           keypoint_noise_px=args.keypoint_noise_px or 0.0,
                           ee_pos_noise_m=args.ee_pos_noise_mm * 1e-3,
                           ee_rot_noise_rad=math.radians(args.ee_rot_noise_deg),
                           base_jitter_pos_m=pos, base_jitter_rot_rad=rot)
            results.append(rig.calibration_probe(env, name, args.episodes, args.steps,
                                                 args.seed, epochs=args.epochs,
                                                 progress=lambda: bar.update(1)))
            env.close()
    except KeyboardInterrupt:
        return cli.interrupted(bar)
    bar.close()
    command = cli.command_line("rig", argv)
    if args.json:
        cli.print_json({r.rig: {"learned_rms_mm": rig.rms_norm(r.learned_rms),
                                "detection_rms_mm": rig.rms_norm(r.detection_rms),
                                "spread_mm": rig.rms_norm(r.spread)} for r in results})
    else:
        for r in results:
            print(f"{r.rig}: learned from the joints {rig.rms_norm(r.learned_rms):.2f} mm rms, "
                  f"one detection {rig.rms_norm(r.detection_rms):.2f} mm, spread "
                  f"{rig.rms_norm(r.spread):.2f} mm")
    if args.out is not None:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "rig.md").write_text(rig.markdown(results, args.ee_pos_noise_mm,
                                                 args.ee_rot_noise_deg, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
