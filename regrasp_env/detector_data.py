"""Labelled stereo frames for the keypoint detector: rendered from the environment's own scenes,
optionally with domain randomisation (:mod:`regrasp_env.detector_training` trains on them,
:mod:`regrasp_env.detector_eval` measures on them).

Scenes (:class:`SceneVariation`)
--------------------------------
Each frame starts from a seeded reset of ``NeedleRegrasp-v0`` (PSM1 holding the needle at a grasp
in G, the needle anywhere the reset puts it) and then, drawn from a generator seeded by the same
seed, moves the arms the way an episode does: PSM1 carries the needle by up to a few millimetres
and degrees; PSM2 comes near the needle (its jaw axis aimed at a random wire point from a random
side, at a random distance, its jaw at a random opening: approach, grasp and handover views, with
its jaws over the wire) or stays near home. A few frames hide both tools (the bare needle).

Labels
------
* ``uv``: the analytic projection of the five keypoints (:meth:`regrasp_env.sensor.Sensor.project`),
  the ground truth every error is measured against;
* ``visible``: the keypoint itself is seen: it projects in front of the camera and inside the
  image, and a pixel within :data:`VISIBLE_RADIUS_PX` of its projection shows the needle link(s)
  next to it (per the segmentation; a jaw, a tool or another part of the needle in front hides
  it). This is the detector's target: a hidden point must come out as "not there";
* ``rendered_visible``: the stricter flags of ``keypoints="rendered"`` (both neighbouring links
  wholly seen), for comparison.

Domain randomisation (:class:`Appearance`)
------------------------------------------
So that the detector does not learn the renderer's exact look: the light (direction, ambient,
diffuse and specular strength, colour), the background (a random tissue-like colour, sometimes any
colour, with a smooth random texture), the needle's colour and the tools' colours (each link's
colour scaled and tinted) change per frame at render time; blur, gain, gamma and pixel noise are
applied per image when training (:func:`photometric`), so each epoch sees new ones. With
``appearance=None`` frames look exactly as the environment renders them (the evaluation's
setting). Nothing here changes the environment's defaults: the randomisation is passed to
:meth:`regrasp_env.scene.StereoScene.render` per call, the colours are those of this module's
own scene, and its default-look frames restore PyBullet's light settings
(:data:`regrasp_env.sim.LIGHTING_DEFAULTS`), which PyBullet would otherwise keep from the last
randomised frame.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from regrasp_env import geometry as geo
from regrasp_env import render as rd
from regrasp_env.config import (
    Check,
    Config,
    ConfigError,
    integer,
    nonneg,
    number,
    param,
    sequence,
    unit_interval,
)

VISIBLE_RADIUS_PX = 1.5
"""A keypoint is seen when a pixel centre this close (px) to its projection shows the needle
next to it (the wire is ~2 px wide at the working distance)."""

PSM2_DEPTH = 5.0e-3
"""Grasp depth (m) of the PSM2 poses drawn near the needle (before backing off): the planner's
grasp depth when the committed data sets were drawn, kept so that they stay reproducible."""

_PSMS = ("psm1", "psm2")
LABEL_NAMES = ("background", "needle", "psm1", "psm2")
"""Values of :attr:`Frames.labels` (0 background, 1 needle, 2 PSM1, 3 PSM2)."""
LABEL_TOOLS = (2, 3)
ARC_SAMPLES = 181
"""Points of :attr:`Frames.arc` (1 degree of needle angle apart, ~0.3 px at 10 cm)."""


def _range(lo: float | None = None, hi: float | None = None) -> Check:
    """A ``[low, high]`` pair with ``low <= high`` (within ``[lo, hi]`` when given)."""
    inner = sequence(number, length=2)

    def check(where: str, value: Any) -> tuple[float, float]:
        a, b = inner(where, value)
        if a > b or (lo is not None and a < lo) or (hi is not None and b > hi):
            within = "" if lo is None else f" within [{lo:g}, {math.inf if hi is None else hi:g}]"
            raise ConfigError(f"{where} must be [low, high] with low <= high{within}, "
                              f"got {list(value)}")
        return (a, b)

    return check


@dataclass(frozen=True, kw_only=True)
class SceneVariation(Config):
    """How the arms are moved away from a reset scene before a frame is rendered."""

    psm1_move_prob: float = param(0.7, unit_interval, "probability that PSM1 carries the "
                                                      "needle away from its reset pose")
    psm1_shift: float = param(8e-3, nonneg, "largest shift (m) of PSM1's tool tip per axis")
    psm1_turn: float = param(math.radians(25.0), nonneg, "largest turn (rad) of PSM1's tool")
    psm2_near_prob: float = param(0.6, unit_interval, "probability that PSM2 comes near the "
                                                      "needle")
    psm2_retreat: tuple[float, float] = param((0.0, 12e-3), _range(0.0),
                                              "distance (m) of PSM2's jaw pivot back along its "
                                              "jaw axis from a grasp of the wire")
    psm2_phi: tuple[float, float] = param((math.radians(20.0), math.radians(160.0)),
                                          _range(0.0, math.pi),
                                          "polar angle (rad) of PSM2's approach to the needle "
                                          "plane (both sides)")
    psm2_home_shift: float = param(6e-3, nonneg, "largest shift (m) per axis of PSM2's tool "
                                                 "tip from home when not near the needle")
    psm2_tries: int = param(8, integer(min=1), "approach poses tried before PSM2 stays home")
    jaw_open: float = param(math.radians(40.0), nonneg, "PSM2's widest jaw opening (rad)")
    hide_tools_prob: float = param(0.1, unit_interval, "probability that both tools are out of "
                                                       "view (the bare needle)")


@dataclass(frozen=True, kw_only=True)
class Appearance(Config):
    """Domain randomisation of the look (see the module docstring); ranges are ``[low, high]``
    drawn uniformly per frame (render time) or per image (:func:`photometric`)."""

    light_xy: float = param(1.0, nonneg, "light direction x and y components within +-this")
    light_z: tuple[float, float] = param((-1.5, -0.3), _range(),
                                         "light direction z component (negative: from the "
                                         "camera's side)")
    ambient: tuple[float, float] = param((0.35, 0.85), _range(0.0), "ambient coefficient")
    diffuse: tuple[float, float] = param((0.1, 0.6), _range(0.0), "diffuse coefficient")
    specular: tuple[float, float] = param((0.0, 0.4), _range(0.0), "specular coefficient")
    light_tint: float = param(0.15, nonneg, "light colour: each channel 1 +- this")
    background_low: tuple[float, ...] = param((40.0, 8.0, 8.0),
                                              sequence(number, length=3),
                                              "darkest tissue background rgb")
    background_high: tuple[float, ...] = param((210.0, 120.0, 120.0),
                                               sequence(number, length=3),
                                               "brightest tissue background rgb")
    background_any_prob: float = param(0.2, unit_interval, "probability of a background colour "
                                                           "drawn from the whole rgb cube")
    texture_amplitude: float = param(40.0, nonneg, "largest amplitude (grey levels) of the "
                                                   "background's smooth texture")
    texture_cells: tuple[float, float] = param((3.0, 24.0), _range(1.0),
                                               "texture grid (cells across the image)")
    needle_gray: tuple[float, float] = param((0.3, 1.0), _range(0.0, 1.0),
                                             "needle grey level")
    needle_tint: float = param(0.15, nonneg, "needle colour: each channel +- this")
    tool_gain: tuple[float, float] = param((0.5, 1.3), _range(0.0), "tool colours scaled by")
    tool_tint: float = param(0.1, nonneg, "tool colours: each channel +- this")
    blur_prob: float = param(0.5, unit_interval, "probability of a Gaussian blur per image")
    blur_sigma: tuple[float, float] = param((0.3, 1.2), _range(0.0), "blur std (px)")
    noise_std: tuple[float, float] = param((0.0, 8.0), _range(0.0), "pixel noise std (levels)")
    gain: tuple[float, float] = param((0.75, 1.25), _range(0.0), "image intensity gain")
    gamma: tuple[float, float] = param((0.8, 1.25), _range(0.01), "image gamma")


@dataclass
class Frames:
    """Labelled stereo frames (``N`` frames; see the module docstring for the labels).

    :param images: ``(N, 2, H, W, 3)`` uint8, left and right.
    :param uv: ``(N, 2, 5, 2)`` analytic keypoints (px).
    :param visible: ``(N, 2, 5)`` seen in the image (the detector's target).
    :param rendered_visible: ``(N, 2, 5)`` the flags of ``keypoints="rendered"``.
    :param seeds: ``(N,)`` the reset seed of each frame.
    :param tools: ``(N,)`` the tools are in view.
    :param labels: ``(N, 2, H, W)`` uint8 what each pixel shows (:data:`LABEL_NAMES`), or None.
    :param arc: ``(N, 2, A, 2)`` the projected needle arc, tail to tip (:data:`ARC_SAMPLES`
        points), or None.
    """

    images: np.ndarray
    uv: np.ndarray
    visible: np.ndarray
    rendered_visible: np.ndarray
    seeds: np.ndarray
    tools: np.ndarray
    labels: np.ndarray | None = None
    arc: np.ndarray | None = None

    FIELDS = ("images", "uv", "visible", "rendered_visible", "seeds", "tools", "labels", "arc")

    def __len__(self) -> int:
        return len(self.images)

    def subset(self, mask: np.ndarray) -> Frames:
        """The frames where ``mask`` (a bool or index array) holds."""
        parts: dict[str, Any] = {k: None if getattr(self, k) is None else getattr(self, k)[mask]
                                 for k in self.FIELDS}
        return Frames(**parts)

    @staticmethod
    def stack(frames: Iterable[Frames]) -> Frames:
        fs = list(frames)
        parts: dict[str, Any] = {}
        for k in Frames.FIELDS:
            ps = [getattr(f, k) for f in fs]
            parts[k] = None if any(p is None for p in ps) else np.concatenate(ps)
        return Frames(**parts)


def keypoint_visibility(seg: np.ndarray, uv: np.ndarray, in_view: np.ndarray, needle_body: int,
                        boundaries: np.ndarray, n_links: int,
                        radius: float = VISIBLE_RADIUS_PX) -> np.ndarray:
    """Whether each keypoint is seen in one image (see the module docstring).

    :param seg: the image's segmentation (:meth:`regrasp_env.sim.Sim.render`).
    :param uv: ``(K, 2)`` analytic projections (px).
    :param in_view: ``(K,)`` in front of the camera and inside the image.
    :param boundaries: ``(K,)`` link-boundary index of each keypoint
        (:func:`regrasp_env.render.keypoint_boundaries`).
    """
    body, link = rd.decode_segmentation(seg)
    H, W = body.shape
    out = np.zeros(len(uv), dtype=bool)
    r = int(math.ceil(radius))
    for k, (p, b) in enumerate(zip(np.asarray(uv, dtype=float), boundaries, strict=True)):
        if not in_view[k] or not np.all(np.isfinite(p)):
            continue
        c0, r0 = int(math.floor(p[0])), int(math.floor(p[1]))
        rows = np.arange(max(r0 - r, 0), min(r0 + r + 1, H))
        cols = np.arange(max(c0 - r, 0), min(c0 + r + 1, W))
        if not len(rows) or not len(cols):
            continue
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        near = (cc + 0.5 - p[0]) ** 2 + (rr + 0.5 - p[1]) ** 2 <= radius * radius
        adjacent = [x for x in (b - 1, b) if 0 <= x < n_links]
        hit = (body[rr, cc] == needle_body) & np.isin(link[rr, cc], adjacent) & near
        out[k] = bool(hit.any())
    return out


def tissue_background(rng: np.random.Generator, shape: tuple[int, int],
                      appearance: Appearance, disparity_px: int = 0) -> np.ndarray:
    """A random smooth background pair ``(2, H, W, 3)`` uint8; the right image is the left one
    shifted by ``disparity_px`` (a surface behind the needle)."""
    a = appearance
    H, W = shape
    if rng.random() < a.background_any_prob:
        base = rng.uniform(0.0, 255.0, 3)
    else:
        base = rng.uniform(a.background_low, a.background_high)
    cells = rng.uniform(*a.texture_cells)
    gw = max(int(round(cells)), 1) + 1
    grid = rng.normal(0.0, 1.0, (gw, gw, 3)) * rng.uniform(0.0, a.texture_amplitude)
    grid[..., 1:] = 0.6 * grid[..., 1:] + 0.4 * grid[..., :1]  # mostly brightness
    tex = cv2.resize(grid.astype(np.float32), (W + disparity_px, H),
                     interpolation=cv2.INTER_CUBIC)
    img = np.clip(base + tex, 0.0, 255.0).astype(np.uint8)
    return np.stack([img[:, disparity_px:disparity_px + W], img[:, :W]])


def photometric(image: np.ndarray, rng: np.random.Generator, appearance: Appearance
                ) -> np.ndarray:
    """One image with a random gain, gamma, blur (sometimes) and pixel noise (uint8 in and out)."""
    a = appearance
    x = image.astype(np.float32) / 255.0
    x = np.clip(x * rng.uniform(*a.gain), 0.0, 1.0) ** rng.uniform(*a.gamma)
    if rng.random() < a.blur_prob:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(*a.blur_sigma))
    x = 255.0 * x + rng.normal(0.0, rng.uniform(*a.noise_std), x.shape).astype(np.float32)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


class FrameRenderer:
    """Renders labelled frames from seeded scenes of its own environment.

    :param variation: how the arms move away from the reset scene.
    :param env_kwargs: arguments of :class:`regrasp_env.env.NeedleRegraspEnv` (e.g. the needle
        radius or the camera).
    :param labels: keep what each pixel shows (:attr:`Frames.labels`, for the evaluation).
    """

    def __init__(self, variation: SceneVariation | None = None,
                 env_kwargs: dict | None = None, labels: bool = False) -> None:
        from regrasp_env.env import NeedleRegraspEnv

        self.keep_labels = labels
        self.variation = variation or SceneVariation()
        self.env = NeedleRegraspEnv(**(env_kwargs or {}))
        self.scene = self.env.scene
        sim = self.scene.sim
        self._colors = {name: sim.colors(name) for name in (*_PSMS, "needle")}

    # ------------------------------------------------------------------------ the scene
    def _pose_scene(self, rng: np.random.Generator) -> tuple[np.ndarray, bool]:
        """Move the arms as :class:`SceneVariation` says; the needle pose and tools-in-view."""
        v, env = self.variation, self.env
        psm1, psm2 = env.psms
        H_c_n = env.H_c_n.copy()
        H_e1_n = geo.invert_transform(psm1.H_c_e) @ H_c_n
        if rng.random() < v.psm1_move_prob:
            H = psm1.H_c_e.copy()
            axis = rng.normal(size=3)
            turn = Rotation.from_rotvec(axis / np.linalg.norm(axis)
                                        * rng.uniform(0.0, v.psm1_turn)).as_matrix()
            H[:3, :3] = turn @ H[:3, :3]
            H[:3, 3] += rng.uniform(-v.psm1_shift, v.psm1_shift, 3)
            if psm1.move_to(H).success:
                H_c_n = psm1.H_c_e @ H_e1_n
        placed = False
        if rng.random() < v.psm2_near_prob:
            for _ in range(v.psm2_tries):
                params = [rng.uniform(0.5 * math.pi, 1.5 * math.pi), PSM2_DEPTH,
                          rng.uniform(0.0, 2.0 * math.pi), rng.uniform(*v.psm2_phi)]
                try:
                    H = H_c_n @ geo.params_to_pose(params, env.needle_radius)
                except ValueError:  # jaw axis along the wire
                    continue
                H[:3, 3] -= rng.uniform(*v.psm2_retreat) * H[:3, 1]
                res = psm2.solve(H)
                if res.success:
                    psm2.set_state(res.q, rng.uniform(0.0, v.jaw_open))
                    placed = True
                    break
        if not placed and v.psm2_home_shift > 0.0:
            H = psm2.H_c_e.copy()
            H[:3, 3] += rng.uniform(-v.psm2_home_shift, v.psm2_home_shift, 3)
            psm2.move_to(H)
            psm2.jaw = float(rng.uniform(0.0, v.jaw_open))
        return H_c_n, bool(rng.random() >= v.hide_tools_prob)

    def _set_look(self, rng: np.random.Generator, appearance: Appearance | None) -> dict:
        """Colour the bodies (random, or the originals) and return :meth:`StereoScene.render`'s
        look arguments."""
        from regrasp_env.sim import LIGHTING_DEFAULTS

        sim = self.scene.sim
        if appearance is None:  # the environment's look (PyBullet keeps light settings)
            for name, colors in self._colors.items():
                sim.set_color(name, list(colors.values()), links=list(colors))
            return {"lighting": dict(LIGHTING_DEFAULTS)}
        a = appearance
        gray = rng.uniform(*a.needle_gray)
        needle = np.clip(gray + rng.uniform(-a.needle_tint, a.needle_tint, 3), 0.0, 1.0)
        links = list(self._colors["needle"])
        sim.set_color("needle", [*needle, 1.0], links=links)
        for name in _PSMS:
            gain = rng.uniform(*a.tool_gain)
            tint = rng.uniform(-a.tool_tint, a.tool_tint, 3)
            cols = []
            for rgba in self._colors[name].values():
                c = np.clip(np.asarray(rgba[:3]) * gain + tint, 0.0, 1.0)
                cols.append([*c, rgba[3]])
            sim.set_color(name, cols, links=list(self._colors[name]))
        cam = self.env.camera
        direction = [*rng.uniform(-a.light_xy, a.light_xy, 2), rng.uniform(*a.light_z)]
        lighting = {"lightAmbientCoeff": rng.uniform(*a.ambient),
                    "lightDiffuseCoeff": rng.uniform(*a.diffuse),
                    "lightSpecularCoeff": rng.uniform(*a.specular),
                    "lightColor": np.clip(1.0 + rng.uniform(-a.light_tint, a.light_tint, 3),
                                          0.0, 1.0).tolist()}
        disparity = int(round(cam.focal_px * cam.baseline / 0.12))  # tissue ~2 cm behind
        background = tissue_background(rng, (cam.height, cam.width), a, disparity)
        return {"background": background, "light_direction": direction, "lighting": lighting}

    def frame(self, seed: int, appearance: Appearance | None = None) -> Frames:
        """One labelled frame of the scene of reset ``seed`` (a batch of one)."""
        env = self.env
        env.reset(seed=int(seed))
        rng = np.random.default_rng([int(seed), 0x5EED])
        H_c_n, tools = self._pose_scene(rng)
        look = self._set_look(rng, appearance)
        return label_frame(env, H_c_n, seed, tools, look, self.keep_labels)

    def frames(self, seeds: Iterable[int], appearance: Appearance | None = None
               ) -> Iterator[Frames]:
        """:meth:`frame` for each seed."""
        for seed in seeds:
            yield self.frame(seed, appearance)

    def close(self) -> None:
        self.env.close()


def label_frame(env: Any, H_c_n: np.ndarray, seed: int, tools: bool = True,
                look: dict[str, Any] | None = None, keep_labels: bool = False) -> Frames:
    """Render and label the current scene of ``env`` (a :class:`regrasp_env.env.
    NeedleRegraspEnv`; its arms as they are, the needle at ``H_c_n``) as one frame.

    :param seed: recorded as the frame's seed.
    :param tools: False: both tools out of view (moved behind the camera for this render).
    :param look: :meth:`regrasp_env.scene.StereoScene.render`'s look arguments (none: the
        environment's look).
    :param keep_labels: keep what each pixel shows (:attr:`Frames.labels`).
    """
    scene = env.scene
    sim = scene.sim
    if not tools:
        far = geo.make_transform(t=[0.0, 0.0, -1.0])  # behind the camera
        for name in _PSMS:
            sim.set_pose(name, far)
    try:
        rgb, depth, seg = scene.render(H_c_n, segmentation=True, **(look or {}))
    finally:
        if not tools:
            for name, psm in zip(_PSMS, env.psms, strict=True):
                sim.set_pose(name, psm.H_c_base)
    assert seg is not None and depth is not None
    needle = sim.bodies["needle"]
    bounds = rd.keypoint_boundaries(env.sensor.keypoint_angles, sim.n_needle_links)
    uv, in_view = env.sensor.project(H_c_n)
    vis = np.stack([keypoint_visibility(seg[i], uv[i], in_view[i], needle, bounds,
                                        sim.n_needle_links) for i in range(2)])
    rvis = np.stack([rd.extract_keypoints(seg[i], depth[i], needle, sim.n_needle_links,
                                          bounds)[1] for i in range(2)])
    labels = None
    if keep_labels:
        body = rd.decode_segmentation(seg)[0]
        labels = np.zeros(body.shape, dtype=np.uint8)
        for value, name in enumerate(LABEL_NAMES[1:], start=1):
            labels[body == sim.bodies[name]] = value
        labels = labels[None]
    arc = rd.needle_arc_pixels(env.camera, H_c_n, env.needle_radius, ARC_SAMPLES)[0]
    return Frames(rgb[None], uv[None], vis[None], rvis[None], np.array([int(seed)]),
                  np.array([bool(tools)]), labels, arc[None])


def episode_frames(env: Any, policy: Any, seeds: Iterable[int], every: int = 5,
                   keep_labels: bool = False, progress: bool = False) -> Frames:
    """Labelled frames of whole episodes: every ``every``-th step (the reset included) of
    ``policy`` acting in ``env`` (the environment's look), one episode per seed.

    :param env: a :class:`regrasp_env.env.NeedleRegraspEnv` (e.g. with ``tracker="oracle"``).
    :param policy: anything with ``act(observation) -> action`` (and optionally ``reset()``),
        e.g. the scripted planner of :mod:`policies`.
    """
    seeds = list(seeds)
    parts = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(seeds), desc="episodes", unit="episode", dynamic_ncols=True)
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        if hasattr(policy, "reset"):
            policy.reset()
        step, done = 0, False
        while not done:
            if step % every == 0:
                parts.append(label_frame(env, env.H_c_n, seed, keep_labels=keep_labels))
            obs, _, terminated, truncated, _ = env.step(policy.act(obs))
            done = bool(terminated or truncated) or step + 1 >= env.max_episode_steps
            step += 1
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    return Frames.stack(parts)


def render_frames(seeds: Iterable[int], appearance: Appearance | None = None,
                  variation: SceneVariation | None = None, env_kwargs: dict | None = None,
                  labels: bool = False, progress: bool = False, desc: str = "frames") -> Frames:
    """Labelled frames of the given reset seeds (see :class:`FrameRenderer`), stacked.

    :param appearance: domain randomisation (``None``: the environment's look).
    :param labels: keep the per-pixel labels.
    :param progress: show a progress bar.
    """
    seeds = list(seeds)
    renderer = FrameRenderer(variation, env_kwargs, labels)
    try:
        it: Iterable[int] = seeds
        if progress:
            from tqdm import tqdm

            it = tqdm(seeds, desc=desc, unit="frame", dynamic_ncols=True)
        return Frames.stack(renderer.frame(s, appearance) for s in it)
    finally:
        renderer.close()


__all__ = ["LABEL_NAMES", "LABEL_TOOLS", "Appearance", "FrameRenderer", "Frames",
           "SceneVariation", "episode_frames", "keypoint_visibility", "label_frame",
           "photometric", "render_frames", "tissue_background"]
