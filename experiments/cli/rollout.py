"""Rollout video: one episode of a policy, the left endoscope image with the detected keypoints,
the tracker's estimate and the true needle, over a panel with the tracking error and the
policy's phase (see :mod:`experiments.rollout`).

    python scripts/rollout.py --tracker cpfrp --seed 0 --out runs/rollout.gif
    python scripts/rollout.py --tracker cpfrp --keypoint-noise-px 3 --ee-pos-noise-mm 1 \\
        --ee-rot-noise-deg 5 --policy learned --out runs/rollout.mp4 --still runs/frame.png

``--out`` ending in ``.gif`` or ``.mp4`` is a video; a path without a suffix a directory of PNG
frames (another video or image suffix, ``.avi``, ``.png``, ..., is refused).
``--still PATH`` also writes one frame (``--still-step``, default: the last) as a PNG. The last
line on stdout is a JSON summary of the episode.

The outputs are written under temporary names beside their targets and moved into place together
when complete: Ctrl-C at any point is ``interrupted: nothing written`` (exit code 130) and
leaves no file, an earlier run's as they were. A frames directory written again holds exactly
the new episode's frames (its earlier ``frame_*.png`` are replaced, other files left alone).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

from experiments import cli
from experiments.store import check_writable
from regrasp_env.perception import TrackerError


def parse_args(argv: list[str] | None = None):
    ap = cli.Parser(prog="rollout.py", description="Render one episode of a policy as a video.")
    ap.add_argument("--tracker", default="cpfrp",
                    help="tracker name, tracker YAML, oracle or none (default: cpfrp)")
    ap.add_argument("--policy", default="scripted",
                    help="scripted, learned or a checkpoint path (default: scripted)")
    ap.add_argument("--seed", type=cli.nonneg_int, default=0, help="reset seed (default: 0)")
    cli.add_noise_flags(ap, 3.0, 1.0, 5.0)
    ap.add_argument("--ee-filter", choices=("none", "kinematic"), default="none",
                    help="end-effector detections raw (default) or kinematically filtered")
    ap.add_argument("--n-particles", type=cli.positive_int, default=None,
                    help="tracker particles (default: the tracker config's)")
    ap.add_argument("--max-steps", type=cli.positive_int, default=150,
                    help="episode length (default: 150)")
    ap.add_argument("--out", required=True,
                    help=".gif, .mp4, or a directory (no suffix) for PNG frames")
    ap.add_argument("--still", default=None, help="also write one frame here (PNG)")
    ap.add_argument("--still-step", type=cli.nonneg_int, default=None,
                    help="the step of --still (default: the last)")
    ap.add_argument("--fps", type=cli.positive_int, default=10, help="frames per second")
    cli.add_needle_radius(ap)
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return _run(args)
    except KeyboardInterrupt:  # anywhere in the run: the outputs are staged, none is left
        return cli.interrupted()


def _run(args: argparse.Namespace) -> int:
    """The rollout of ``main`` after the parsing (Ctrl-C is ``main``'s)."""
    import gymnasium as gym

    import regrasp_env  # noqa: F401  (registers the env)
    from experiments import rollout as ro
    from experiments.store import Staging
    from policies import load_policy

    out = pathlib.Path(args.out)
    tracker = None if args.tracker.lower() == "none" else args.tracker
    kwargs = dict(tracker=tracker, keypoint_noise_px=args.keypoint_noise_px,
                  ee_pos_noise_m=args.ee_pos_noise_mm * 1e-3,
                  ee_rot_noise_rad=math.radians(args.ee_rot_noise_deg),
                  ee_filter=args.ee_filter, max_episode_steps=args.max_steps,
                  render_mode="rgb_array", render_overlay="all", info_level="full",
                  end_on_failure=True)
    if args.needle_radius is not None:
        kwargs["needle_radius"] = args.needle_radius * 1e-3
    if args.n_particles is not None and tracker not in (None, "oracle"):
        kwargs["tracker_overrides"] = {"n_particles": args.n_particles}
    try:
        ro.check_video_path(out)
        target = out if out.suffix.lower() in ro.VIDEO_SUFFIXES else out / "frame_0000.png"
        check_writable(target.parent, [target.name])
        if args.still:
            still = pathlib.Path(args.still)
            if still.suffix.lower() != ".png":
                raise ValueError(f"--still {still}: must be a .png path")
            check_writable(still.parent, [still.name])
        env = gym.make("NeedleRegrasp-v0", **kwargs)
        policy = load_policy(args.policy, env)
    except cli.USAGE_ERRORS as exc:
        return cli.fail(exc)
    title = (f"{args.policy}, {args.tracker}, seed {args.seed}: sigma_n {args.keypoint_noise_px:g}"
             f" px, EE {args.ee_pos_noise_mm:g} mm / {args.ee_rot_noise_deg:g} deg")
    t0 = time.perf_counter()
    try:
        result = ro.record_rollout(env, policy, args.seed, title)
    except TrackerError as exc:
        cli.fail(f"{exc}; nothing written")
        return 1
    finally:
        env.close()
    try:   # the video and the still under temporary names, moved into place together
        with Staging() as stage:
            ro.write_video(out, result.frames, fps=args.fps, stage=stage)
            if args.still:
                k = len(result.frames) - 1 if args.still_step is None else min(
                    args.still_step, len(result.frames) - 1)
                ro.write_still(pathlib.Path(args.still), result.frames[k], stage=stage)
    except OSError as exc:
        return cli.fail(f"{exc}; nothing written")
    cli.print_json({**result.summary(), "out": str(out),
                    "seconds": round(time.perf_counter() - t0, 1)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
