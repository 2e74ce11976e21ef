"""The PyBullet scene as the stereo endoscope sees it: both PSMs and the needle, rendered.

:class:`StereoScene` owns one :class:`regrasp_env.sim.Sim` (a ``BulletClient`` in DIRECT mode),
created on first use, so environments that never render never start a physics server. The
environment's state stays in closed form (:mod:`regrasp_env.psm`, :mod:`regrasp_env.task`); the
scene mirrors it (:meth:`StereoScene.sync`) before every render:

* :meth:`StereoScene.render`: both camera images (and, on request, linear depth and the
  per-link segmentation) from PyBullet's CPU renderer with the projection of the
  :class:`~regrasp_env.camera.StereoCamera`;
* :meth:`StereoScene.rendered_keypoints`: the needle keypoints read off the rendered images
  (see :func:`regrasp_env.render.extract_keypoints`), with occlusion and image-border flags;

:class:`ToolModel` holds the two arms' collision shapes (the URDF's) in a PyBullet client of its
own, at given base poses and joints: :meth:`ToolModel.distance` is the distance between the two
tools, for the judge's tool-tool collisions (true bases) and for a planner's clearance checks (the
bases as it knows them).

The last rendered images are kept with a caller-given stamp (the sensor's frame count), so that
the environment's ``render()`` of the same frame reuses them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from regrasp_env import render as rd
from regrasp_env.camera import StereoCamera

BROAD_PHASE = 30.0e-3
"""Shaft-to-shaft distance (m) beyond which the tools cannot touch: twice the 4 mm shaft radius
plus the wrist and the 10.2 mm jaws, with margin."""


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Exact distance between the segments ``[p0, p1]`` and ``[q0, q1]`` (closed form: clamp the
    closest-point parameters of the lines to the segments)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    if a <= 1e-18 and e <= 1e-18:
        return float(np.linalg.norm(r))
    if a <= 1e-18:
        s, t = 0.0, min(max(f / e, 0.0), 1.0)
    else:
        c = float(d1 @ r)
        if e <= 1e-18:
            s, t = min(max(-c / a, 0.0), 1.0), 0.0
        else:
            b = float(d1 @ d2)
            den = a * e - b * b
            s = min(max((b * f - c * e) / den, 0.0), 1.0) if den > 1e-18 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                s, t = min(max(-c / a, 0.0), 1.0), 0.0
            elif t > 1.0:
                s, t = min(max((b - c) / a, 0.0), 1.0), 1.0
    return float(np.linalg.norm(p0 + s * d1 - (q0 + t * d2)))

if TYPE_CHECKING:  # pragma: no cover
    from regrasp_env.psm import Psm
    from regrasp_env.sim import Sim


class ToolModel:
    """Both arms' collision shapes (a PyBullet client of their own, created on first use).

    :param H_c_bases: the base (remote centre of motion) poses of PSM1 and PSM2 in the camera
        frame.
    """

    NAMES = ("psm1", "psm2")

    def __init__(self, H_c_bases: tuple[np.ndarray, np.ndarray]) -> None:
        self._bases = tuple(np.array(H, dtype=float) for H in H_c_bases)
        self._sim: Sim | None = None
        self.queries = 0
        """PyBullet queries made (the broad phase skips the rest)."""
        self._tip1: tuple[bytes, np.ndarray] | None = None   # PSM1's fk, by its joints
        self._joints: dict[str, tuple[bytes, float]] = {}   # joints and jaw last set, per arm

    @property
    def sim(self) -> Sim:
        if self._sim is None:
            from regrasp_env.sim import Sim

            self._sim = Sim()
            for name, H in zip(self.NAMES, self._bases, strict=True):
                self._sim.load_psm(name, H)
        return self._sim

    @property
    def bases(self) -> tuple[np.ndarray, ...]:
        """The base poses of PSM1 and PSM2 in the camera frame."""
        return self._bases

    def set_bases(self, H_c_b1: np.ndarray, H_c_b2: np.ndarray) -> None:
        """Move the arms' bases (e.g. to the poses a planner knows from detections)."""
        self._bases = (np.array(H_c_b1, dtype=float), np.array(H_c_b2, dtype=float))
        if self._sim is not None:
            for name, H in zip(self.NAMES, self._bases, strict=True):
                self._sim.set_pose(name, H)

    def distance(self, q1: np.ndarray, jaw1: float, q2: np.ndarray, jaw2: float,
                 margin: float = 1.0e-3) -> float:
        """Smallest distance (m) between the two tools' collision shapes at these joints and jaw
        angles (negative: they overlap), or ``inf`` when it exceeds ``margin``. A cheap test
        first: the shafts (remote centre of motion to tool tip) as segments; only when they pass
        within :data:`BROAD_PHASE` of each other is PyBullet asked (closest points between all
        link pairs of the two bodies)."""
        from regrasp_env import kinematics as kin

        H1, H2 = self._bases
        q1, q2 = np.asarray(q1, dtype=float), np.asarray(q2, dtype=float)
        if self._tip1 is None or self._tip1[0] != q1.tobytes():  # PSM1 stays, PSM2 moves
            self._tip1 = (q1.tobytes(), kin.fk(q1))
        tip1 = H1 @ self._tip1[1]
        tip2 = H2 @ kin.fk(q2)
        if segment_distance(H1[:3, 3], tip1[:3, 3], H2[:3, 3], tip2[:3, 3]) > BROAD_PHASE:
            return math.inf
        sim = self.sim
        for name, q, jaw in (("psm1", q1, jaw1), ("psm2", q2, jaw2)):
            key = (q.tobytes(), float(jaw))   # set only what changed since the last query
            last = self._joints.get(name)
            if last is None or last[0] != key[0]:
                sim.set_psm(name, q, jaw)
            elif last[1] != key[1]:
                sim.set_jaw(name, jaw)
            self._joints[name] = key
        self.queries += 1
        pts = sim.client.getClosestPoints(sim.bodies["psm1"], sim.bodies["psm2"],
                                          distance=float(margin))
        return min((float(pt[8]) for pt in pts), default=math.inf)

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None
        self._joints = {}


class StereoScene:
    """The rendered scene of one environment.

    :param camera: the stereo endoscope.
    :param psms: the arms (their names and base poses are loaded once; joints synced on use).
    :param needle_radius: needle radius (m).
    :param wire_radius: wire radius (m).
    """

    def __init__(self, camera: StereoCamera, psms: tuple[Psm, ...], needle_radius: float,
                 wire_radius: float) -> None:
        self.camera = camera
        self.psms = psms
        self.needle_radius = needle_radius
        self.wire_radius = wire_radius
        self._sim: Sim | None = None
        self._gl: tuple[list[list[float]], list[float]] | None = None
        self._images: tuple[int, np.ndarray] | None = None
        self._closed = False

    @property
    def built(self) -> bool:
        """Whether the PyBullet scene exists (it is created on first use)."""
        return self._sim is not None

    @property
    def sim(self) -> Sim:
        """The PyBullet scene, created on first access (not synchronised: see :meth:`sync`)."""
        if self._closed:
            raise RuntimeError("environment is closed")
        if self._sim is None:
            from regrasp_env.sim import Sim

            self._sim = Sim()
            for psm in self.psms:
                self._sim.load_psm(psm.name, psm.H_c_base)
            self._sim.load_needle(self.needle_radius, self.wire_radius)
        return self._sim

    def place_arms(self) -> None:
        """Move the arms' bodies to their bases' poses (after :meth:`Psm.set_base`)."""
        if self._sim is not None:
            for psm in self.psms:
                self._sim.set_pose(psm.name, psm.H_c_base)
        self._images = None

    def sync(self, H_c_n: np.ndarray) -> Sim:
        """Mirror the arms' joints and jaws and the needle pose into the scene; return it."""
        sim = self.sim
        for psm in self.psms:
            sim.set_psm(psm.name, psm.q, psm.jaw)
        sim.set_pose("needle", H_c_n)
        return sim

    def gl_matrices(self) -> tuple[list[list[float]], list[float]]:
        """(view matrix per camera, projection matrix) in PyBullet's column-major lists."""
        if self._gl is None:
            views = [rd.gl_list(rd.gl_view_matrix(self.camera, i)) for i in range(2)]
            self._gl = (views, rd.gl_list(rd.gl_projection_matrix(self.camera)))
        return self._gl

    def render(self, H_c_n: np.ndarray, segmentation: bool, background: np.ndarray | None = None,
               light_direction: Sequence[float] | None = None,
               lighting: Mapping[str, Any] | None = None
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Render both cameras: ``(rgb (2, H, W, 3) uint8, depth (2, H, W) m or None,
        segmentation (2, H, W) or None)``.

        The optional arguments change the look (e.g. for the detector's domain randomisation,
        :mod:`regrasp_env.detector_data`); without them the images are the environment's:

        :param background: what fills the pixels where nothing is rendered, instead of
            :data:`regrasp_env.render.BACKGROUND_RGB`: an rgb colour, or uint8 images
            ``(H, W, 3)`` or ``(2, H, W, 3)`` (one per camera).
        :param light_direction: from the scene towards the light, camera frame
            (see :meth:`regrasp_env.sim.Sim.render`).
        :param lighting: more light settings (:data:`regrasp_env.sim.LIGHTING_KEYS`).
        """
        sim = self.sync(H_c_n)
        views, proj = self.gl_matrices()
        cam = self.camera
        light: dict[str, Any] = {}
        if light_direction is not None:
            light["light_direction"] = tuple(float(x) for x in light_direction)
        if lighting:
            light["lighting"] = lighting
        bg = None
        if background is not None:
            bg = np.broadcast_to(np.asarray(background, dtype=np.uint8),
                                 (2, cam.height, cam.width, 3))
        rgbs, depths, segs = [], [], []
        for i, view in enumerate(views):
            rgb, buf, seg = sim.render(view, proj, cam.width, cam.height,
                                       segmentation=segmentation, **light)
            empty = buf >= 1.0  # nothing rendered there (far plane)
            rgb[empty] = rd.BACKGROUND_RGB if bg is None else bg[i][empty]
            rgbs.append(rgb)
            if segmentation:
                depths.append(rd.linear_depth(buf, cam.near, rd.DEFAULT_FAR))
                segs.append(seg)
        if not segmentation:
            return np.stack(rgbs), None, None
        return np.stack(rgbs), np.stack(depths), np.stack(segs)

    def rendered_keypoints(self, H_c_n: np.ndarray, keypoint_angles: np.ndarray,
                           stamp: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints ``(2, K, 2)`` (NaN where not detected) and visibility ``(2, K)`` read off the
        rendered stereo pair; the images are kept under ``stamp`` for :meth:`images`."""
        rgb, depth, seg = self.render(H_c_n, segmentation=True)
        assert depth is not None and seg is not None
        sim = self.sim
        n_links = sim.n_needle_links
        bounds = rd.keypoint_boundaries(keypoint_angles, n_links)
        uv = np.full((2, len(bounds), 2), np.nan)
        vis = np.zeros((2, len(bounds)), dtype=bool)
        for i in range(2):
            uv[i], vis[i] = rd.extract_keypoints(seg[i], depth[i], sim.bodies["needle"],
                                                 n_links, bounds)
        if stamp is not None:
            self._images = (stamp, rgb)
        return uv, vis

    def images(self, H_c_n: np.ndarray, stamp: int) -> np.ndarray:
        """The rgb pair ``(2, H, W, 3)`` of frame ``stamp`` (rendered now unless kept), a copy."""
        if self._images is not None and self._images[0] == stamp:
            return self._images[1].copy()
        images = self.render(H_c_n, segmentation=False)[0]
        self._images = (stamp, images.copy())
        return images

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None
        self._images = None
        self._closed = True
