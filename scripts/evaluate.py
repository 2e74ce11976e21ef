"""Evaluate a regrasping policy with a needle tracker in the loop.

Single cell (this form stays stable):

    python scripts/evaluate.py --policy scripted --tracker oracle --episodes 200 --seed 0 --json

Episode ``i`` uses seed ``seed + i`` (same scene and noise stream for every tracker and policy, so
runs are paired). Prints a readable summary, or one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import sys
import time

import gymnasium as gym
import numpy as np

import regrasp_env  # noqa: F401  (registers the env)
from policies import load_policy
from regrasp_env.task import FAILURE_REASONS


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def run_episode(env, policy, seed: int) -> dict:
    obs, info = env.reset(seed=seed)
    policy.reset()
    t0 = time.perf_counter()
    steps = 0
    while True:
        obs, reward, term, trunc, info = env.step(policy.act(obs))
        steps += 1
        if term or trunc:
            break
    reason = None if info["is_success"] else (info.get("failure_reason") or "timeout")
    return {"seed": seed, "success": bool(info["is_success"]), "failure_reason": reason,
            "steps": steps, "seconds": time.perf_counter() - t0}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Evaluate a regrasp policy with a tracker.")
    ap.add_argument("--policy", default="scripted", help="policy name (default: scripted)")
    ap.add_argument("--tracker", default="oracle",
                    help="tracker: none, oracle, or a tracker name/config (default: oracle)")
    ap.add_argument("--episodes", type=int, default=200, help="number of episodes (default 200)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    ap.add_argument("--keypoint-noise-px", type=float, default=0.0, help="sigma_n (px)")
    ap.add_argument("--ee-pos-noise-mm", type=float, default=0.0, help="sigma_ep (mm)")
    ap.add_argument("--ee-rot-noise-deg", type=float, default=0.0, help="sigma_eo (deg)")
    ap.add_argument("--max-steps", type=int, default=150, help="episode length (default 150)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    for name in ("keypoint_noise_px", "ee_pos_noise_mm", "ee_rot_noise_deg"):
        v = getattr(args, name)
        if not math.isfinite(v) or v < 0:
            ap.error(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    tracker = None if args.tracker.lower() == "none" else args.tracker
    try:
        env = gym.make("NeedleRegrasp-v0", tracker=tracker,
                       keypoint_noise_px=args.keypoint_noise_px,
                       ee_pos_noise_m=args.ee_pos_noise_mm * 1e-3,
                       ee_rot_noise_rad=math.radians(args.ee_rot_noise_deg),
                       max_episode_steps=args.max_steps)
        policy = load_policy(args.policy, env)
    except (ValueError, FileNotFoundError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    seeds = range(args.seed, args.seed + args.episodes)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=args.episodes, desc="episodes", unit="ep", file=sys.stderr)
    records, t0 = [], time.perf_counter()
    for seed in seeds:
        records.append(run_episode(env, policy, seed))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=sum(r["success"] for r in records))
    if bar is not None:
        bar.close()
    env.close()
    n = len(records)
    k = sum(r["success"] for r in records)
    reasons = collections.Counter(r["failure_reason"] for r in records if not r["success"])
    lo, hi = wilson_interval(k, n)
    summary = {
        "policy": args.policy, "tracker": args.tracker, "episodes": n, "seed": args.seed,
        "keypoint_noise_px": args.keypoint_noise_px, "ee_pos_noise_mm": args.ee_pos_noise_mm,
        "ee_rot_noise_deg": args.ee_rot_noise_deg,
        "success_rate": k / n, "successes": k, "wilson95": [lo, hi],
        "failure_reasons": {r: reasons.get(r, 0) for r in FAILURE_REASONS},
        "failed_seeds": [r["seed"] for r in records if not r["success"]],
        "mean_steps": float(np.mean([r["steps"] for r in records])),
        "seconds": time.perf_counter() - t0,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"policy {args.policy}, tracker {args.tracker}, noise: "
              f"{args.keypoint_noise_px:g} px, {args.ee_pos_noise_mm:g} mm, "
              f"{args.ee_rot_noise_deg:g} deg")
        print(f"success rate {k}/{n} = {k / n:.3f}  (95% Wilson interval {lo:.3f}-{hi:.3f})")
        print("failures: " + (", ".join(f"{r} {c}" for r, c in summary["failure_reasons"].items()
                                        if c) or "none"))
        print(f"mean episode length {summary['mean_steps']:.1f} steps, "
              f"{summary['seconds']:.1f} s in all")
    return 0


if __name__ == "__main__":
    sys.exit(main())
