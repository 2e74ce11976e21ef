"""The needle reconstruction figure (the paper's Figs. 1 and 5).

For each episode (seed ``seed + i``) PF and cPFrp run in their own environment with the same
seed, so the scene, the sensor noise and (for ``motion`` ``"still"`` / ``"wiggle"``, open loop) the
motion are identical (paired). After ``steps`` steps (or the last step at which PSM1 still holds
the needle) one row of the figure is drawn (:func:`draw`):

* the live left image (rendered, cropped around the needle and enlarged) with the detected
  keypoints (green; hollow circles: flagged invisible), the true needle (gold) and the PF (cyan)
  and cPFrp (magenta) needles (a dot marks the needle tip in the views);
* top and side views (orthographic) in a frame with the camera's axes and its origin at PSM1's
  jaw pivot: the top view looks along the camera's optical axis (as the live image), the side view
  along the camera's x axis (depth to the right). PSM1's tool (jaws, wrist, last 12 mm of the
  shaft) is drawn at its true pose (:func:`tool_shapes`, from the URDF's visual primitives and
  PyBullet's forward kinematics).

The estimates are drawn relative to PSM1's *true* tool pose: a tracker estimates the needle's pose
``H_e_n`` relative to the holding end-effector (what the planner uses), so the views show whether
that relative pose is a feasible grasp (wire between the jaws) or an infeasible one (needle
floating beside the jaws or through them), as in the paper. Lengths in the views are mm; the
errors reported (:func:`run_reconstruction`) use the :mod:`experiments.metrics` keys (mm, deg).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from experiments.grid import keypoints_field, n_particles_field, needle_radius_field, seed_field
from experiments.metrics import to_display_units
from regrasp_env import actions as act
from regrasp_env import config as C
from regrasp_env import render as rd
from regrasp_env.sim import psm_urdf_path

TRACKERS = ("pf", "cpfrp")
LABELS = {"pf": "PF", "cpfrp": "cPFrp", "truth": "truth"}
RGB = {"truth": (255, 200, 0), "pf": (0, 190, 255), "cpfrp": (255, 60, 220),
       "keypoints": (40, 230, 40)}
TOOL_LINKS = ("tool_roll_link", "wrist_pitch_link", "wrist_yaw_link", "jaw_left", "jaw_right")
SHAFT_SEGMENT = 12e-3
ZOOM = 4
CROP = 96


@dataclass(frozen=True, kw_only=True)
class ReconstructionConfig(C.Config):
    """What the reconstruction figure shows (defaults: the committed ``docs/reconstruction.png``
    but for the episode count)."""

    episodes: int = C.param(2, C.integer(min=1), "episodes (figure rows)")
    seed: int = seed_field()
    keypoint_noise_px: float = C.param(2.0, C.nonneg, "sigma_n (px)")
    ee_pos_noise_mm: float = C.param(1.0, C.nonneg, "sigma_ep (mm)")
    ee_rot_noise_deg: float = C.param(5.0, C.nonneg, "sigma_eo (deg)")
    steps: int = C.param(60, C.integer(min=0), "steps before the snapshot")
    motion: str = C.param("wiggle", C.choice("wiggle", "still", "scripted"),
                          "PSM1 wiggles open loop, holds still, or the scripted planner acts")
    keypoints: str = keypoints_field("rendered")
    n_particles: int | None = n_particles_field(None)
    needle_radius_mm: float = needle_radius_field()


Snapshot = dict[str, Any]
"""One tracker's state at the snapshot step: image, poses, estimate, keypoints, errors, tool."""


def _mpl(name: str) -> tuple[float, ...]:
    return tuple(c / 255.0 for c in RGB[name])


# ------------------------------------------------------------------------- tool geometry
def _urdf_visuals() -> dict[str, list[tuple[np.ndarray, str, tuple[float, ...]]]]:
    """Visual primitives per link: (H_link_visual, "box" | "cylinder", dimensions)."""
    out: dict[str, list[tuple[np.ndarray, str, tuple[float, ...]]]] = {}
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
            box = geom.find("box") if geom is not None else None
            cyl = geom.find("cylinder") if geom is not None else None
            if box is not None:
                out.setdefault(str(name), []).append(
                    (H, "box", tuple(float(v) for v in box.get("size", "").split())))
            elif cyl is not None:
                out.setdefault(str(name), []).append(
                    (H, "cylinder", (float(cyl.get("radius", "nan")),
                                     float(cyl.get("length", "nan")))))
    return out


def _primitive_points(H_c_vis: np.ndarray, kind: str, dims: tuple[float, ...],
                      near: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame vertices of a box (8 corners) or a cylinder (two rims); a cylinder is cut to
    the ``SHAFT_SEGMENT`` next to ``near`` if it is longer.

    :param H_c_vis: camera-frame pose of the primitive (4, 4).
    :param kind: ``"box"`` (dims: size x, y, z, m) or ``"cylinder"`` (dims: radius, length, m).
    :param dims: the primitive's dimensions.
    :param near: a camera-frame point (3,) marking which end of a long cylinder to keep.
    :return: vertices, shape (8, 3) or (64, 3).
    """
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


def tool_shapes(env: Any) -> list[np.ndarray]:
    """PSM1's tool as camera-frame vertex sets of convex primitives (true pose, PyBullet FK).

    :param env: a ``NeedleRegrasp-v0`` environment (or wrapper) with its PyBullet scene built.
    """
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
    """``n`` points of the needle arc in the camera frame, from the tip (``g = pi/2``) to the tail,
    shape ``(n, 3)``.

    :param H_c_n: the needle's camera-frame pose (4, 4).
    :param radius: needle radius (m).
    :param n: number of points.
    """
    g = np.linspace(0.5 * math.pi, 1.5 * math.pi, n)
    p = radius * np.column_stack([np.cos(g), np.sin(g), np.zeros(n)])
    return p @ H_c_n[:3, :3].T + H_c_n[:3, 3]


# ----------------------------------------------------------------------------- episodes
def _action(motion: str, t: int) -> np.ndarray:
    """PSM1 holds the needle (still, or wiggling slowly, open loop); PSM2's jaw open."""
    if motion != "wiggle":
        return act.make()
    w = 2 * math.pi * t
    return act.make(motion1=np.concatenate([
        0.3 * np.array([math.sin(w / 23), math.cos(w / 29), math.sin(w / 31)]),
        0.4 * np.array([math.sin(w / 17), math.sin(w / 19 + 1.0), math.cos(w / 13)])]))


def run_episode(tracker: str, seed: int, cfg: ReconstructionConfig) -> Snapshot:
    """Run one tracker's episode and return its snapshot at the last step PSM1 holds the needle
    (at most ``cfg.steps``).

    :param tracker: ``"pf"`` or ``"cpfrp"``.
    :param seed: the episode's seed.
    :param cfg: the figure's settings.
    """
    import gymnasium as gym

    import regrasp_env  # noqa: F401  (registers the environment)

    kw: dict[str, Any] = dict(tracker=tracker, keypoints=cfg.keypoints, render_mode="rgb_array",
                              keypoint_noise_px=cfg.keypoint_noise_px,
                              ee_pos_noise_m=cfg.ee_pos_noise_mm * 1e-3,
                              ee_rot_noise_rad=math.radians(cfg.ee_rot_noise_deg),
                              needle_radius=cfg.needle_radius_mm * 1e-3, info_level="full")
    if cfg.n_particles is not None:
        kw["tracker_overrides"] = {"n_particles": cfg.n_particles}
    env: Any = gym.make("NeedleRegrasp-v0", **kw)
    base: Any = env.unwrapped
    policy = None
    if cfg.motion == "scripted":
        from policies import load_policy

        policy = load_policy("scripted", env)
        policy.reset()
    obs, info = env.reset(seed=seed)

    def snapshot(info: dict[str, Any], steps: int) -> Snapshot:
        est = info["estimate"]
        f = base.measurement
        return {"steps": steps, "image": env.render()[:, :base.camera.width].copy(),
                "H_c_e": base.psms[0].H_c_e.copy(), "H_e_n_true": info["needle_pose_in_ee1"],
                "H_e_n_est": np.array(est.H_e_n), "feasible": bool(est.feasible),
                "keypoints": f.keypoints[0].copy(), "visible": f.visible[0].copy(),
                "errors": dict(info["tracking_error"]), "tool": tool_shapes(env),
                "camera": base.camera, "radius": base.needle_radius}

    snap = snapshot(info, 0)
    for t in range(cfg.steps):
        a = policy.act(obs) if policy is not None else _action(cfg.motion, t)
        obs, _, term, trunc, info = env.step(a)
        if not info["holds"][0] or info["failure_reason"] is not None:
            break
        snap = snapshot(info, t + 1)
        if term or trunc:
            break
    env.close()
    return snap


# ------------------------------------------------------------------------------ drawing
def _live_image(ax: Any, snaps: dict[str, Snapshot]) -> None:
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


def _view(ax: Any, snaps: dict[str, Snapshot], axes: tuple[int, int], depth_axis: int,
          far_first: bool, title: str) -> None:
    from matplotlib.patches import Polygon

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
        e = to_display_units(s["errors"])
        label = (f"{LABELS[t]}: {e['rel_pos_mm']:.1f} mm, {e['rel_rot_deg']:.1f} deg, "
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


def draw(rows: list[dict[str, Snapshot]], cfg: ReconstructionConfig, path: Path) -> None:
    """Draw the figure, one row per episode, into ``path``.

    :param rows: per episode, the snapshot of each tracker.
    :param cfg: the figure's settings (for the title).
    :param path: the PNG to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 3, figsize=(12.0, 4.0 * len(rows)), squeeze=False)
    for r, snaps in enumerate(rows):
        _live_image(axes[r][0], snaps)
        _view(axes[r][1], snaps, (0, 1), 2, True,
              "top view (along the optical axis)")
        _view(axes[r][2], snaps, (2, 1), 0, True,
              "side view (along x_c; depth z_c to the right)")
        axes[r][0].set_ylabel(f"seed {snaps[TRACKERS[0]]['seed']}", fontsize=9)
    fig.suptitle(
        f"Needle reconstruction, PF vs cPFrp (keypoint noise {cfg.keypoint_noise_px:g} px, "
        f"EE noise {cfg.ee_pos_noise_mm:g} mm / {cfg.ee_rot_noise_deg:g} deg, "
        f"{cfg.keypoints} keypoints, motion {cfg.motion}); estimates drawn relative to "
        f"PSM1's true tool pose", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)




def run_reconstruction(cfg: ReconstructionConfig, out: Path, per_episode: bool = False,
                       log: Callable[[str], None] = print) -> tuple[Path, list[dict[str, Any]]]:
    """Run every episode for both trackers, draw ``out/reconstruction.png`` (with
    ``per_episode`` also ``out/reconstruction_<i>.png``) and summarise the errors.

    :param cfg: the figure's settings.
    :param out: an existing output directory.
    :param per_episode: also one figure per episode.
    :param log: where a warning about unpaired runs goes.
    :return: the figure's path, and per episode ``{"seed", tracker: {"steps", "feasible",
        "rel_pos_mm", "rel_rot_deg"}}``.
    """
    rows, summary = [], []
    for i in range(cfg.episodes):
        seed = cfg.seed + i
        snaps = {t: run_episode(t, seed, cfg) for t in TRACKERS}
        for s in snaps.values():
            s["seed"] = seed
        a, b = (snaps[t] for t in TRACKERS)
        if cfg.motion != "scripted" and not (
                np.array_equal(a["keypoints"], b["keypoints"], equal_nan=True)
                and np.array_equal(a["H_c_e"], b["H_c_e"])):
            log(f"warning: seed {seed}: the {TRACKERS} runs are not paired (different scenes)")
        rows.append(snaps)
        if per_episode:
            draw([snaps], cfg, out / f"reconstruction_{i}.png")
        summary.append({"seed": seed, **{t: {"steps": s["steps"], "feasible": s["feasible"],
                                             **_relative_errors(s["errors"])}
                                         for t, s in snaps.items()}})
    path = out / "reconstruction.png"
    draw(rows, cfg, path)
    return path, summary


def _relative_errors(errors: dict[str, float]) -> dict[str, float]:
    e = to_display_units(errors)
    return {"rel_pos_mm": e["rel_pos_mm"], "rel_rot_deg": e["rel_rot_deg"]}
