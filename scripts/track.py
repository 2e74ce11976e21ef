"""Tracking experiment: the paper's Fig. 4 in NeedleRegrasp-v0.

PSM1 holds the needle and moves along a smooth random trajectory (a bounded sum of sinusoids in
position and orientation about its starting pose); PSM2 stays at home. For every trial and noise
level the environment's perception (detected end-effector pose, noisy stereo keypoints) is
recorded once and replayed to every tracker, so all trackers see identical frames (paired).

    python scripts/track.py --quick                  # a small run, well under a minute
    python scripts/track.py --out runs/track         # 20 trials x 100 steps x sigma_n 1..5
    python scripts/track.py --ee-noise --out runs/track_ee   # and the three EE-noise levels
    python scripts/track.py --slip 50 --out runs/slip        # needle slips at step 50

Metrics per step (paper Eq. (20)): camera-frame position error |b - b_true| (mm) and orientation
error |log(R R_true^T)| (deg) of the needle; the same for the needle pose relative to PSM1's
end-effector (what regrasping needs); the tracker's update time (ms). Outputs in ``--out``:
``steps.csv`` (one row per tracker and step), ``summary.md`` (per tracker and noise level, mean
over trials of the per-trial mean error, +- std), ``errors.png``; with ``--slip``,
``slip.md`` with the steps cPFrp needs to re-acquire the needle.
"""

from __future__ import annotations

import argparse
import csv
import math
import pathlib
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = pathlib.Path(__file__).resolve().parent.parent

TRACKER_ORDER = ("pf", "chfrj", "cpfrj", "chfrp", "cpfrp")
EE_LEVELS = ((0.0, 0.0), (1.0, 5.0), (2.0, 10.0))


def smooth_trajectory(rng: np.random.Generator, n_steps: int, pos_amp: float = 3e-3,
                      rot_amp: float = 0.15, n_waves: int = 3) -> np.ndarray:
    """Offsets (n_steps + 1, 4, 4) from the start pose: bounded sums of sinusoids."""
    t = np.arange(n_steps + 1)
    out = np.zeros((n_steps + 1, 4, 4))
    pos = np.zeros((n_steps + 1, 3))
    rot = np.zeros((n_steps + 1, 3))
    for _ in range(n_waves):
        period = rng.uniform(30, 120)
        phase = rng.uniform(0, 2 * np.pi, 6)
        amp = rng.uniform(0.5, 1.0, 6) / n_waves
        w = 2 * np.pi / period
        pos += pos_amp * amp[:3] * (np.sin(w * t[:, None] + phase[:3]) - np.sin(phase[:3]))
        rot += rot_amp * amp[3:] * (np.sin(w * t[:, None] + phase[3:]) - np.sin(phase[3:]))
    out[:, :3, :3] = Rotation.from_rotvec(rot).as_matrix()
    out[:, :3, 3] = pos
    out[:, 3, 3] = 1.0
    return out


def record_sequence(seed: int, n_steps: int, keypoint_noise_px: float, ee_pos_noise_mm: float,
                    ee_rot_noise_deg: float, slip_step: int | None = None,
                    keypoints: str = "projected", ee_filter: str = "none"):
    """Run PSM1 along a smooth trajectory; return the frames and the truth per step."""
    from regrasp_env import geometry as geo
    from regrasp_env.actions import MAX_STEP_M, MAX_STEP_RAD
    from regrasp_env.env import NeedleRegraspEnv

    kw = {} if keypoints == "projected" else {"keypoints": keypoints}
    if ee_filter != "none":
        kw["ee_filter"] = ee_filter
    env = NeedleRegraspEnv(tracker=None, keypoint_noise_px=keypoint_noise_px,
                           ee_pos_noise_m=ee_pos_noise_mm * 1e-3,
                           ee_rot_noise_rad=math.radians(ee_rot_noise_deg),
                           max_episode_steps=n_steps + 1, slip_step=slip_step, **kw)
    _, info = env.reset(seed=seed)
    traj = smooth_trajectory(np.random.default_rng([seed, 7]), n_steps)
    H0 = env.psms[0].H_c_e.copy()
    frames = [env.measurement]
    truth = [(info["needle_pose_c"], info["needle_pose_in_ee1"])]
    for k in range(n_steps):
        target = H0 @ traj[k + 1]
        delta = geo.invert_transform(env.psms[0].H_c_e) @ target
        a = np.zeros(14)
        a[0:3] = delta[:3, 3] / MAX_STEP_M
        a[3:6] = Rotation.from_matrix(delta[:3, :3]).as_rotvec() / MAX_STEP_RAD
        a[6] = -1.0   # PSM1 holds
        a[13] = 1.0   # PSM2 open, idle
        _, _, term, _, info = env.step(np.clip(a, -1, 1))
        frames.append(env.measurement)
        truth.append((info["needle_pose_c"], info["needle_pose_in_ee1"]))
        if term:
            break
    env.close()
    return frames, truth


def run_tracker(name: str, frames, truth, seed: int, n_particles: int | None):
    from regrasp_env import geometry as geo
    from regrasp_env.camera import StereoCamera
    from trackers import make_tracker

    overrides = {} if n_particles is None else {"n_particles": n_particles}
    tracker = make_tracker(name, camera=StereoCamera(), **overrides)
    rng = np.random.default_rng([seed, 11])
    rows = []
    for k, (frame, (H_true, H_rel_true)) in enumerate(zip(frames, truth, strict=True)):
        m = frame
        t0 = time.perf_counter()
        est = tracker.reset(m, rng) if k == 0 else tracker.update(m)
        ms = 1e3 * (time.perf_counter() - t0)
        rows.append({
            "step": k,
            "pos_err_mm": 1e3 * float(np.linalg.norm(est.H_c_n[:3, 3] - H_true[:3, 3])),
            "rot_err_deg": math.degrees(float(geo.rotation_angle(est.H_c_n[:3, :3],
                                                                  H_true[:3, :3]))),
            "rel_pos_err_mm": 1e3 * float(np.linalg.norm(est.H_e_n[:3, 3] - H_rel_true[:3, 3])),
            "rel_rot_err_deg": math.degrees(float(geo.rotation_angle(est.H_e_n[:3, :3],
                                                                      H_rel_true[:3, :3]))),
            "feasible": bool(est.feasible), "recovered": bool(est.recovered), "ms": ms,
        })
    return rows


def reacquisition_steps(rows, slip_step: int, pos_tol_mm: float, rot_tol_deg: float):
    """Steps after the slip until the relative-pose error is back within tolerance for 5
    consecutive steps (None if never)."""
    ok = [(r["rel_pos_err_mm"] <= pos_tol_mm and r["rel_rot_err_deg"] <= rot_tol_deg)
          for r in rows]
    for k in range(slip_step, len(ok) - 4):
        if all(ok[k:k + 5]):
            return k - slip_step
    return None


def summarize(rows_all, trackers, levels):
    """mean and std over trials of each trial's mean error, per (tracker, ee level, sigma_n)."""
    keys = ("pos_err_mm", "rot_err_deg", "rel_pos_err_mm", "rel_rot_err_deg", "ms")
    out = {}
    for name in trackers:
        for lvl in levels:
            per_trial = {}
            for r in rows_all:
                if r["tracker"] == name and (r["ee_pos_noise_mm"], r["ee_rot_noise_deg"],
                                             r["keypoint_noise_px"]) == lvl:
                    per_trial.setdefault(r["trial"], []).append(r)
            if not per_trial:
                continue
            stats = {}
            for key in keys:
                means = [np.median([x[key] for x in v]) if key == "ms"
                         else np.mean([x[key] for x in v[1:]]) for v in per_trial.values()]
                stats[key] = (float(np.mean(means)), float(np.std(means)))
            stats["feasible"] = float(np.mean([x["feasible"] for v in per_trial.values()
                                               for x in v]))
            out[(name, *lvl)] = stats
    return out


def markdown(summary, trackers, levels, args) -> str:
    lines = [f"# Tracking errors ({args.trials} trials x {args.steps} steps, "
             f"{args.n_particles or 2000} particles; mean +- std over trials of the per-trial "
             f"mean error, first frame excluded)", ""]
    ee_levels = sorted({lvl[:2] for lvl in levels})
    kps = sorted({lvl[2] for lvl in levels})
    metrics = (("pos_err_mm", "needle position error, camera frame (mm)"),
               ("rot_err_deg", "needle orientation error, camera frame (deg)"),
               ("rel_pos_err_mm", "needle position error relative to the EE (mm)"),
               ("rel_rot_err_deg", "needle orientation error relative to the EE (deg)"))
    for ep, eo in ee_levels:
        for key, title in metrics:
            lines += [f"**{title}; EE noise {ep:g} mm, {eo:g} deg**", "",
                      "| tracker | " + " | ".join(f"sigma_n {k:g} px" for k in kps) + " |",
                      "|---|" + "---|" * len(kps)]
            for name in trackers:
                cells = []
                for kp in kps:
                    s = summary.get((name, ep, eo, kp))
                    cells.append("-" if s is None else f"{s[key][0]:.2f} +- {s[key][1]:.2f}")
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
            lines.append("")
    lines += ["**update time per stereo frame (ms, median) and share of feasible estimates**", "",
              "| tracker | ms/frame | feasible |", "|---|---|---|"]
    for name in trackers:
        ss = [v for k, v in summary.items() if k[0] == name]
        if ss:
            lines.append(f"| {name} | {np.median([s['ms'][0] for s in ss]):.2f} | "
                         f"{np.mean([s['feasible'] for s in ss]):.2f} |")
    return "\n".join(lines) + "\n"


def plot(path, summary, trackers, levels) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ee_levels = sorted({lvl[:2] for lvl in levels})
    kps = sorted({lvl[2] for lvl in levels})
    metrics = (("pos_err_mm", "position error (mm)"), ("rot_err_deg", "orientation error (deg)"),
               ("rel_pos_err_mm", "relative position error (mm)"),
               ("rel_rot_err_deg", "relative orientation error (deg)"))
    fig, axes = plt.subplots(len(ee_levels), 4, figsize=(16, 3.4 * len(ee_levels)),
                             squeeze=False)
    for i, (ep, eo) in enumerate(ee_levels):
        for j, (key, label) in enumerate(metrics):
            ax = axes[i][j]
            for name in trackers:
                ys = [summary.get((name, ep, eo, k)) for k in kps]
                x = [k for k, s in zip(kps, ys, strict=True) if s]
                m = np.array([s[key][0] for s in ys if s])
                e = np.array([s[key][1] for s in ys if s])
                # log axes: the lower bar stops short of zero
                ax.errorbar(x, m, yerr=[np.minimum(e, 0.9 * m), e], marker="o", capsize=3,
                            label=name)
            ax.set_yscale("log")
            ax.set_xlabel("keypoint noise sigma_n (px)")
            ax.set_ylabel(label)
            ax.set_title(f"EE noise {ep:g} mm, {eo:g} deg")
            ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Tracking experiment (the paper's Fig. 4).")
    ap.add_argument("--trackers", default=",".join(TRACKER_ORDER),
                    help="comma-separated tracker names (default: all five)")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--keypoint-noise-px", default="1,2,3,4,5",
                    help="comma-separated sigma_n values (px)")
    ap.add_argument("--ee-noise", action="store_true",
                    help="also the paper's EE-noise levels (1 mm, 5 deg) and (2 mm, 10 deg)")
    ap.add_argument("--n-particles", type=int, default=None, help="default: each config's")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--slip", type=int, default=None, metavar="STEP",
                    help="the needle slips in PSM1's jaws to a new grasp at this step")
    ap.add_argument("--keypoints", choices=("projected", "rendered"), default="projected")
    ap.add_argument("--ee-filter", choices=("none", "kinematic"), default="none",
                    help="EE detections raw (default) or filtered through the kinematics")
    ap.add_argument("--quick", action="store_true", help="a small run (seconds)")
    ap.add_argument("--out", default=None, help="output directory (default runs/track)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.trials, args.steps = min(args.trials, 2), min(args.steps, 30)
        args.keypoint_noise_px = "1,3,5" if args.keypoint_noise_px == "1,2,3,4,5" else \
            args.keypoint_noise_px
        args.n_particles = args.n_particles or 500
    try:
        args.kps = [float(x) for x in args.keypoint_noise_px.split(",")]
    except ValueError:
        ap.error(f"--keypoint-noise-px must be comma-separated numbers, got "
                 f"{args.keypoint_noise_px!r}")
    if any(not math.isfinite(k) or k < 0 for k in args.kps):
        ap.error("--keypoint-noise-px values must be finite and >= 0")
    args.tracker_list = [t.strip().lower() for t in args.trackers.split(",") if t.strip()]
    from trackers import TRACKERS

    bad = [t for t in args.tracker_list if t not in TRACKERS]
    if bad or not args.tracker_list:
        ap.error(f"unknown tracker(s) {bad}; choose from {list(TRACKERS)}")
    if args.trials < 1 or args.steps < 2:
        ap.error("--trials must be >= 1 and --steps >= 2")
    if args.slip is not None and not 1 <= args.slip < args.steps:
        ap.error("--slip must be a step between 1 and --steps - 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    out = pathlib.Path(args.out) if args.out else ROOT / "runs" / (
        "track_quick" if args.quick else "track")
    out.mkdir(parents=True, exist_ok=True)
    ee_levels = EE_LEVELS if args.ee_noise else EE_LEVELS[:1]
    levels = [(ep, eo, kp) for ep, eo in ee_levels for kp in args.kps]
    total = len(levels) * args.trials
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=total * len(args.tracker_list), desc="tracker runs", unit="run",
                   file=sys.stderr)
    rows_all = []
    slip_results = []
    for ep, eo, kp in levels:
        for trial in range(args.trials):
            seed = args.seed + trial
            frames, truth = record_sequence(seed, args.steps, kp, ep, eo, args.slip,
                                            args.keypoints, args.ee_filter)
            for name in args.tracker_list:
                rows = run_tracker(name, frames, truth, seed, args.n_particles)
                for r in rows:
                    r.update({"tracker": name, "trial": trial, "seed": seed,
                              "keypoint_noise_px": kp, "ee_pos_noise_mm": ep,
                              "ee_rot_noise_deg": eo})
                rows_all.extend(rows)
                if args.slip is not None:
                    pre = rows[max(1, args.slip - 20):args.slip]
                    tol_p = max(1.0, 2 * float(np.median([r["rel_pos_err_mm"] for r in pre])))
                    tol_r = max(5.0, 2 * float(np.median([r["rel_rot_err_deg"] for r in pre])))
                    slip_results.append({"tracker": name, "trial": trial, "sigma_n": kp,
                                         "ee": (ep, eo), "tol_mm": tol_p, "tol_deg": tol_r,
                                         "steps": reacquisition_steps(rows, args.slip, tol_p,
                                                                      tol_r)})
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    with open(out / "steps.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows_all[0].keys()))
        w.writeheader()
        w.writerows(rows_all)
    summary = summarize(rows_all, args.tracker_list, levels)
    text = markdown(summary, args.tracker_list, levels, args)
    (out / "summary.md").write_text(text, encoding="utf-8")
    plot(out / "errors.png", summary, args.tracker_list, levels)
    print(text)
    if args.slip is not None:
        lines = [f"# Re-acquisition after a slip at step {args.slip}", "",
                 "Steps until the relative-pose error is back within max(1 mm, 2x the pre-slip "
                 "median) and max(5 deg, 2x) for 5 consecutive steps.", "",
                 "| tracker | trials | re-acquired | median steps | max steps |",
                 "|---|---|---|---|---|"]
        for name in args.tracker_list:
            rs = [r["steps"] for r in slip_results if r["tracker"] == name]
            ok = [s for s in rs if s is not None]
            lines.append(f"| {name} | {len(rs)} | {len(ok)} | "
                         f"{np.median(ok) if ok else float('nan'):.0f} | "
                         f"{max(ok) if ok else float('nan')} |")
        slip_text = "\n".join(lines) + "\n"
        (out / "slip.md").write_text(slip_text, encoding="utf-8")
        print(slip_text)
    print(f"wrote {out}/steps.csv, summary.md, errors.png" + (", slip.md" if args.slip else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
