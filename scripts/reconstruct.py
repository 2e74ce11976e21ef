"""Needle reconstruction figure (the paper's Figs. 1 and 5): the live image, and top and side views
of PSM1's tool with the needle as reconstructed by PF and by cPFrp against the truth.

    python scripts/reconstruct.py --episodes 2 --seed 0 --out docs   # docs/reconstruction.png
    python scripts/reconstruct.py --episodes 4 --seed 10 --keypoint-noise-px 2 \\
        --ee-pos-noise-mm 2 --ee-rot-noise-deg 10 --out out/reconstruct

For each episode (seed ``--seed + i``) both trackers run in their own environment with the same
seed, so the scene, the sensor noise and (for ``--motion still`` / ``wiggle``, open loop) the
motion are identical (paired). After ``--steps`` steps (or the last step at which PSM1 still holds
the needle) one row of the figure is drawn:

* the live left image (rendered, cropped around the needle and enlarged) with the detected
  keypoints (green; hollow circles: flagged invisible), the true needle (gold) and the PF (cyan)
  and cPFrp (magenta) needles (a dot marks the needle tip in the views);
* top and side views (orthographic) in a frame with the camera's axes and its origin at PSM1's
  jaw pivot: the top view looks along the camera's optical axis (as the live image), the side view
  along the camera's x axis (depth to the right). PSM1's tool (jaws, wrist, last 12 mm of the
  shaft) is drawn at its true pose.

The estimates are drawn relative to PSM1's *true* tool pose: a tracker estimates the needle's pose
``H_e_n`` relative to the holding end-effector (what the planner uses), so the views show whether
that relative pose is a feasible grasp (wire between the jaws) or an infeasible one (needle
floating beside the jaws or through them), as in the paper.

Writes ``OUT/reconstruction.png`` (``--per-episode``: also ``OUT/reconstruction_<i>.png``); prints
the errors (``--json``: one JSON object).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import regrasp_env  # noqa: E402, F401  (registers the env)
from regrasp_env import render as rd  # noqa: E402
from regrasp_env.sim import psm_urdf_path  # noqa: E402

TRACKERS = ("pf", "cpfrp")
LABELS = {"pf": "PF", "cpfrp": "cPFrp", "truth": "truth"}
RGB = {"truth": (255, 200, 0), "pf": (0, 190, 255), "cpfrp": (255, 60, 220),
       "keypoints": (40, 230, 40)}
TOOL_LINKS = ("tool_roll_link", "wrist_pitch_link", "wrist_yaw_link", "jaw_left", "jaw_right")
SHAFT_SEGMENT = 12e-3
ZOOM = 4
CROP = 96


def _mpl(name):
    return tuple(c / 255.0 for c in RGB[name])


# ------------------------------------------------------------------------- tool geometry
def _urdf_visuals() -> dict[str, list[tuple[np.ndarray, str, tuple[float, ...]]]]:
    """Visual primitives per link: (H_link_visual, "box" | "cylinder", dimensions)."""
    out: dict[str, list] = {}
    root = ET.parse(psm_urdf_path()).getroot()
    for link in root.iter("link"):
        name = link.get("name")
        if name not in TOOL_LINKS:
            continue
        for vis in link.iter("visual"):
            o = vis.find("origin")
            xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
            rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
            H = np.eye(4)
            H[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()  # URDF: fixed-axis r, p, y
            H[:3, 3] = xyz
            geom = vis.find("geometry")
            box, cyl = geom.find("box"), geom.find("cylinder")
            if box is not None:
                out.setdefault(name, []).append(
                    (H, "box", tuple(float(v) for v in box.get("size").split())))
            elif cyl is not None:
                out.setdefault(name, []).append(
                    (H, "cylinder", (float(cyl.get("radius")), float(cyl.get("length")))))
    return out


def _primitive_points(H_c_vis: np.ndarray, kind: str, dims, near: np.ndarray | None = None):
    """Camera-frame vertices of a box (8 corners) or a cylinder (two rims); a cylinder is cut to
    the ``SHAFT_SEGMENT`` next to ``near`` if it is longer."""
    if kind == "box":
        s = 0.5 * np.asarray(dims)
        local = np.array([[x, y, z] for x in (-s[0], s[0]) for y in (-s[1], s[1])
                          for z in (-s[2], s[2])])
    else:
        r, length = dims
        z0, z1 = -0.5 * length, 0.5 * length
        if length > 2 * SHAFT_SEGMENT and near is not None:
            local_near = (np.linalg.inv(H_c_vis) @ np.append(near, 1.0))[2]
            if abs(local_near - z1) < abs(local_near - z0):
                z0 = z1 - SHAFT_SEGMENT
            else:
                z1 = z0 + SHAFT_SEGMENT
        a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
        rim = np.column_stack([r * np.cos(a), r * np.sin(a)])
        local = np.vstack([np.column_stack([rim, np.full(32, z0)]),
                           np.column_stack([rim, np.full(32, z1)])])
    return local @ H_c_vis[:3, :3].T + H_c_vis[:3, 3]


def tool_shapes(env) -> list[np.ndarray]:
    """PSM1's tool as camera-frame vertex sets of convex primitives (true pose, PyBullet FK)."""
    sim = env.unwrapped.sim
    visuals = _urdf_visuals()
    wrist = sim.link_pose("psm1", "wrist_pitch_link")[:3, 3]
    shapes = []
    for link, prims in visuals.items():
        H_c_link = sim.link_pose("psm1", link)
        for H_link_vis, kind, dims in prims:
            shapes.append(_primitive_points(H_c_link @ H_link_vis, kind, dims, near=wrist))
    return shapes


def needle_points(H_c_n: np.ndarray, radius: float, n: int = 97) -> np.ndarray:
    g = np.linspace(0.5 * math.pi, 1.5 * math.pi, n)
    p = radius * np.column_stack([np.cos(g), np.sin(g), np.zeros(n)])
    return p @ H_c_n[:3, :3].T + H_c_n[:3, 3]


# ----------------------------------------------------------------------------- episodes
def _action(motion: str, t: int) -> np.ndarray:
    a = np.zeros(14, dtype=np.float32)
    a[6] = -1.0   # PSM1 holds the needle
    a[13] = 1.0   # PSM2's jaw open
    if motion == "wiggle":  # slow open-loop rotation and translation of PSM1
        w = 2 * math.pi * t
        a[0:3] = 0.3 * np.array([math.sin(w / 23), math.cos(w / 29), math.sin(w / 31)])
        a[3:6] = 0.4 * np.array([math.sin(w / 17), math.sin(w / 19 + 1.0), math.cos(w / 13)])
    return a


def run_episode(tracker: str, seed: int, args) -> dict:
    kw = dict(tracker=tracker, keypoints=args.keypoints, render_mode="rgb_array",
              keypoint_noise_px=args.keypoint_noise_px,
              ee_pos_noise_m=args.ee_pos_noise_mm * 1e-3,
              ee_rot_noise_rad=math.radians(args.ee_rot_noise_deg))
    if args.n_particles is not None:
        kw["tracker_overrides"] = {"n_particles": args.n_particles}
    env = gym.make("NeedleRegrasp-v0", **kw)
    base = env.unwrapped
    policy = None
    if args.motion == "scripted":
        from policies import load_policy

        policy = load_policy("scripted", env)
        policy.reset()
    obs, info = env.reset(seed=seed)

    def snapshot(info, steps):
        est = info["estimate"]
        f = base.measurement
        return {"steps": steps, "image": env.render()[:, :base.camera.width].copy(),
                "H_c_e": base.psms[0].H_c_e.copy(), "H_e_n_true": info["needle_pose_in_ee1"],
                "H_e_n_est": np.array(est.H_e_n), "feasible": bool(est.feasible),
                "keypoints": f.keypoints[0].copy(), "visible": f.visible[0].copy(),
                "errors": dict(info["tracking_error"]), "tool": tool_shapes(env),
                "camera": base.camera, "radius": base.needle_radius}

    snap = snapshot(info, 0)
    for t in range(args.steps):
        a = policy.act(obs) if policy is not None else _action(args.motion, t)
        obs, _, term, trunc, info = env.step(a)
        if not info["holds"][0]:
            break
        snap = snapshot(info, t + 1)
        if term or trunc:
            break
    env.close()
    return snap


# ------------------------------------------------------------------------------ drawing
def _live_image(ax, snaps: dict[str, dict]) -> None:
    s0 = snaps[TRACKERS[-1]]
    cam, radius = s0["camera"], s0["radius"]
    img = s0["image"]
    true_c = s0["H_c_e"] @ s0["H_e_n_true"]
    uv_true = cam.project(needle_points(true_c, radius))[:, 0]
    centre = np.nanmean(uv_true, axis=0)
    x0 = int(np.clip(round(centre[0] - CROP / 2), 0, cam.width - CROP))
    y0 = int(np.clip(round(centre[1] - CROP / 2), 0, cam.height - CROP))
    crop = cv2.resize(img[y0:y0 + CROP, x0:x0 + CROP], None, fx=ZOOM, fy=ZOOM,
                      interpolation=cv2.INTER_NEAREST)
    off = np.array([x0, y0], dtype=float)
    curves = [("truth", true_c, 3)] + [(t, s0["H_c_e"] @ snaps[t]["H_e_n_est"], 2)
                                       for t in TRACKERS]
    for name, H, width in curves:
        uv, ok = rd.needle_arc_pixels(cam, H, radius)
        rd.draw_curve(crop, (uv[0] - off) * ZOOM, ok[0], RGB[name], thickness=width)
    rd.draw_keypoints(crop, (s0["keypoints"] - off) * ZOOM, s0["visible"], RGB["keypoints"],
                      radius=2.5 * ZOOM / 2)
    ax.imshow(crop)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"left image (crop x{ZOOM}), step {s0['steps']}", fontsize=9)


def _view(ax, snaps: dict[str, dict], axes: tuple[int, int], depth_axis: int, far_first: bool,
          title: str) -> None:
    s0 = snaps[TRACKERS[-1]]
    origin = s0["H_c_e"][:3, 3]
    to_mm = 1e3
    shapes = [(pts - origin) * to_mm for pts in s0["tool"]]
    shapes.sort(key=lambda p: p[:, depth_axis].mean(), reverse=far_first)
    for z, pts in enumerate(shapes):
        xy = pts[:, axes]
        hull = ConvexHull(xy)
        ax.add_patch(Polygon(xy[hull.vertices], closed=True, facecolor=(0.72, 0.72, 0.76),
                             edgecolor=(0.35, 0.35, 0.4), lw=0.6, zorder=1 + 0.01 * z))
    radius = s0["radius"]
    truth = (needle_points(s0["H_c_e"] @ s0["H_e_n_true"], radius) - origin) * to_mm
    ax.plot(truth[:, axes[0]], truth[:, axes[1]], color=_mpl("truth"), lw=4.0, zorder=5,
            solid_capstyle="round", label="truth")
    for t in TRACKERS:
        s = snaps[t]
        est = (needle_points(s0["H_c_e"] @ s["H_e_n_est"], radius) - origin) * to_mm
        e = s["errors"]
        label = (f"{LABELS[t]}: {1e3 * e['rel_pos_m']:.1f} mm, "
                 f"{math.degrees(e['rel_rot_rad']):.1f} deg, "
                 f"{'feasible' if s['feasible'] else 'infeasible'}")
        ax.plot(est[:, axes[0]], est[:, axes[1]], color=_mpl(t), lw=1.6, zorder=6, label=label)
        ax.plot(est[0, axes[0]], est[0, axes[1]], "o", ms=3, color=_mpl(t), zorder=6)
    ax.plot(truth[0, axes[0]], truth[0, axes[1]], "o", ms=5, color=_mpl("truth"), zorder=5)
    # limits: the true needle and the tool parts near the pivot (jaws, wrist), with a margin
    near = [p for p in shapes if np.linalg.norm(p.mean(axis=0)) < 12.0]
    keep = np.vstack([truth, *near])
    lo, hi = keep[:, axes].min(axis=0) - 3.0, keep[:, axes].max(axis=0) + 3.0
    span = max(hi - lo)
    mid = 0.5 * (lo + hi)
    ax.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
    ax.set_ylim(mid[1] + span / 2, mid[1] - span / 2)  # image convention: y down
    ax.set_aspect("equal")
    names = "xyz"
    ax.set_xlabel(f"{names[axes[0]]}_c (mm)", fontsize=8)
    ax.set_ylabel(f"{names[axes[1]]}_c (mm)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6.5, loc="lower left", framealpha=0.85)


def draw(rows: list[dict[str, dict]], args, path: Path) -> None:
    fig, axes = plt.subplots(len(rows), 3, figsize=(12.0, 4.0 * len(rows)), squeeze=False)
    for r, snaps in enumerate(rows):
        _live_image(axes[r][0], snaps)
        _view(axes[r][1], snaps, (0, 1), 2, True,
              "top view (along the optical axis)")
        _view(axes[r][2], snaps, (2, 1), 0, True,
              "side view (along x_c; depth z_c to the right)")
        axes[r][0].set_ylabel(f"seed {snaps[TRACKERS[0]]['seed']}", fontsize=9)
    fig.suptitle(
        f"Needle reconstruction, PF vs cPFrp (keypoint noise {args.keypoint_noise_px:g} px, "
        f"EE noise {args.ee_pos_noise_mm:g} mm / {args.ee_rot_noise_deg:g} deg, "
        f"{args.keypoints} keypoints, motion {args.motion}); estimates drawn relative to "
        f"PSM1's true tool pose", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------- CLI
def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=2, help="episodes (figure rows)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    ap.add_argument("--keypoint-noise-px", type=float, default=2.0, help="sigma_n (px)")
    ap.add_argument("--ee-pos-noise-mm", type=float, default=1.0, help="sigma_ep (mm)")
    ap.add_argument("--ee-rot-noise-deg", type=float, default=5.0, help="sigma_eo (deg)")
    ap.add_argument("--steps", type=int, default=60, help="steps before the snapshot")
    ap.add_argument("--motion", choices=("wiggle", "still", "scripted"), default="wiggle",
                    help="PSM1 wiggles open loop (default), holds still, or the scripted "
                         "planner acts (closed loop: the two runs may then differ)")
    ap.add_argument("--keypoints", choices=("rendered", "projected"), default="rendered")
    ap.add_argument("--n-particles", type=int, default=None, help="particles per tracker")
    ap.add_argument("--out", default="out/reconstruct", help="output directory")
    ap.add_argument("--per-episode", action="store_true", help="also one PNG per episode")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    if args.steps < 0:
        ap.error("--steps must be >= 0")
    if args.n_particles is not None and args.n_particles < 1:
        ap.error("--n-particles must be >= 1")
    for name in ("keypoint_noise_px", "ee_pos_noise_mm", "ee_rot_noise_deg"):
        v = getattr(args, name)
        if not math.isfinite(v) or v < 0:
            ap.error(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, summary = [], []
    for i in range(args.episodes):
        seed = args.seed + i
        snaps = {t: run_episode(t, seed, args) for t in TRACKERS}
        for s in snaps.values():
            s["seed"] = seed
        a, b = (snaps[t] for t in TRACKERS)
        if args.motion != "scripted" and not (
                np.array_equal(a["keypoints"], b["keypoints"], equal_nan=True)
                and np.array_equal(a["H_c_e"], b["H_c_e"])):
            print(f"warning: seed {seed}: the {TRACKERS} runs are not paired (different scenes)",
                  file=sys.stderr)
        rows.append(snaps)
        if args.per_episode:
            draw([snaps], args, out / f"reconstruction_{i}.png")
        summary.append({"seed": seed, **{t: {"steps": s["steps"], "feasible": s["feasible"],
                                             "rel_pos_mm": 1e3 * s["errors"]["rel_pos_m"],
                                             "rel_rot_deg": math.degrees(
                                                 s["errors"]["rel_rot_rad"])}
                                         for t, s in snaps.items()}})
    path = out / "reconstruction.png"
    draw(rows, args, path)
    if args.json:
        print(json.dumps({"figure": str(path), "episodes": summary}))
    else:
        for row in summary:
            parts = [f"seed {row['seed']}:"]
            for t in TRACKERS:
                r = row[t]
                parts.append(f"{LABELS[t]} {r['rel_pos_mm']:.2f} mm {r['rel_rot_deg']:.1f} deg "
                             f"{'feasible' if r['feasible'] else 'infeasible'} "
                             f"(step {r['steps']})")
            print("  ".join(parts))
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
