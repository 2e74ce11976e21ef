"""PyBullet layer: one ``BulletClient`` per environment, bodies loaded once, poses set on reset.

The world frame of the PyBullet scene is the camera frame {c} (left camera optical frame, see
:mod:`regrasp_env.camera`). Motion is kinematic: joint states and the needle pose are set each
step (``resetJointState`` / ``resetBasePositionAndOrientation``), never simulated dynamically, so
no physics step is needed and a reset never reloads the world.

Rendering (:meth:`Sim.render`, PyBullet's CPU renderer ``ER_TINY_RENDERER``; the matrices come
from :mod:`regrasp_env.render`). The TinyRenderer draws PyBullet's procedural cylinders and capsules
as a coarse hull grown by 1 mm in every direction (measured: a 0.4 mm wire renders 2.2 mm thick,
a 4 mm radius shaft as 5 mm), so every visual here is an exact triangle mesh instead:

* the needle's visual is one curved tube segment per link, following the circle exactly from the
  link's start angle to its end angle (flat caps), so link ``k`` covers exactly
  ``g in [pi/2 + k pi/24, pi/2 + (k + 1) pi/24]`` (tip at link 0) and the boundaries between links
  are cross-sections of the wire; the collision capsules are unchanged;
* the PSM's URDF is loaded from a copy whose visual ``<cylinder>`` elements are replaced by exact
  OBJ meshes; collision shapes, links and joints are untouched. Collision cylinders are exact
  (``URDF_USE_IMPLICIT_CYLINDER``; PyBullet's default convex hull of a URDF cylinder would make
  an 8 mm shaft collide as a 10 mm one).

Every mesh is a file in one temporary directory per process (:func:`mesh_directory`, removed at
exit), named by its content: PyBullet caches meshes by file name for the life of the process, so
the thousandth environment loads the same files as the first and memory stays flat (meshes passed
as vertex lists, or written under new names per environment, are cached anew each time and never
freed: about 0.8 MB per environment).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import hashlib
import math
import os
import shutil
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
from pybullet_utils.bullet_client import BulletClient
from scipy.spatial.transform import Rotation

PSM_JOINTS = ("outer_yaw", "outer_pitch", "insertion", "tool_roll", "wrist_pitch", "wrist_yaw")
JAW_JOINTS = ("jaw_left", "jaw_right")
NEEDLE_RGBA = (0.75, 0.75, 0.8, 1.0)
LIGHTING_KEYS = ("lightColor", "lightDistance", "lightAmbientCoeff", "lightDiffuseCoeff",
                 "lightSpecularCoeff")
"""Light settings :meth:`Sim.render` passes on to PyBullet when given (its defaults otherwise)."""
LIGHTING_DEFAULTS = {"lightColor": (1.0, 1.0, 1.0), "lightDistance": 2.0,
                     "lightAmbientCoeff": 0.6, "lightDiffuseCoeff": 0.35,
                     "lightSpecularCoeff": 0.05}
"""PyBullet's own light settings: rendering with them gives the default images bit for bit
(checked in ``tests/test_detector_training.py``). PyBullet keeps light settings once given (per
client), so a scene that was rendered with other ones must be given these to look as by
default again."""


def psm_urdf_path() -> str:
    """Path of the packaged PSM URDF (``urdf/psm.urdf`` in the repository, installed as the
    package data ``regrasp_env.urdf``)."""
    try:
        path = resources.files("regrasp_env.urdf") / "psm.urdf"
        if path.is_file():
            return str(path)
    except ModuleNotFoundError:
        pass
    path = Path(__file__).resolve().parent.parent / "urdf" / "psm.urdf"  # source checkout
    if not path.is_file():
        raise FileNotFoundError(f"PSM URDF not found (looked in the package and at {path})")
    return str(path)


@contextlib.contextmanager
def _native_stdout_silenced():
    """Silence what native code prints to file descriptor 1 (PyBullet prints ``argv[0]=`` on
    every connection, which would corrupt e.g. a script's JSON output on stdout)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # stdout replaced (e.g. captured): leave it
        yield
        return
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        libc = None
    sys.stdout.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), fd)
        yield
    finally:
        if libc is not None:
            libc.fflush(None)  # C-buffered output goes to /dev/null, not to the restored fd
        os.dup2(saved, fd)
        os.close(saved)


def _quat(R: np.ndarray) -> list[float]:
    return Rotation.from_matrix(R).as_quat().tolist()  # x, y, z, w as PyBullet


def tube_mesh(radius: float, wire_radius: float, g0: float, g1: float, n_rings: int = 3,
              n_sides: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed tube of radius ``wire_radius`` around the needle circle from angle ``g0`` to ``g1``.

    Returns ``(vertices (V, 3), normals (V, 3), triangle indices (T, 3))`` in the needle frame
    {n}; ``n_rings`` cross-sections (at least 2) along the arc, ``n_sides`` vertices per ring,
    flat caps at both ends.
    """
    g = np.linspace(g0, g1, max(int(n_rings), 2))
    phi = 2.0 * np.pi * np.arange(n_sides) / n_sides
    e_r = np.stack([np.cos(g), np.sin(g), np.zeros_like(g)], axis=-1)  # (R, 3)
    e_z = np.array([0.0, 0.0, 1.0])
    centre = radius * e_r
    normal = (np.cos(phi)[None, :, None] * e_r[:, None, :]
              + np.sin(phi)[None, :, None] * e_z[None, None, :])  # (R, S, 3)
    wall = (centre[:, None, :] + wire_radius * normal).reshape(-1, 3)
    wall_n = normal.reshape(-1, 3)
    n_r, n_s = len(g), int(n_sides)
    tris = []
    for i in range(n_r - 1):
        for j in range(n_s):
            a, b = i * n_s + j, i * n_s + (j + 1) % n_s
            tris += [(a, b, b + n_s), (a, b + n_s, a + n_s)]
    verts, norms = [wall], [wall_n]
    base = len(wall)
    for ring, sign in ((0, -1.0), (n_r - 1, 1.0)):  # flat caps, outward along the tangent
        t = sign * np.array([-np.sin(g[ring]), np.cos(g[ring]), 0.0])
        rim = wall[ring * n_s:(ring + 1) * n_s]
        verts += [centre[ring][None], rim]
        norms += [np.tile(t, (n_s + 1, 1))]
        for j in range(n_s):
            tris.append((base, base + 1 + j, base + 1 + (j + 1) % n_s))
        base += n_s + 1
    return np.concatenate(verts), np.concatenate(norms), np.asarray(tris, dtype=np.int64)


def cylinder_obj(radius: float, length: float, n_sides: int = 24) -> str:
    """Wavefront OBJ text of a closed cylinder along z, centred at the origin (URDF convention).

    The wall is cut into sections no longer than the diameter: the TinyRenderer tests every pixel
    of a triangle's screen bounding box, and a long shaft crossing the image as a few long
    triangles costs several times more than as many short ones.
    """
    n_len = int(min(max(math.ceil(length / (2.0 * radius)), 1), 256))
    phi = 2.0 * np.pi * np.arange(n_sides) / n_sides
    c, s = np.cos(phi), np.sin(phi)
    zs = np.linspace(-0.5 * length, 0.5 * length, n_len + 1)
    lines = [f"v {radius * ci:.9g} {radius * si:.9g} {z:.9g}" for z in zs
             for ci, si in zip(c, s, strict=True)]
    n_ring = len(zs) * n_sides
    lines += [f"v 0 0 {zs[0]:.9g}", f"v 0 0 {zs[-1]:.9g}"]
    lines += [f"vn {ci:.9g} {si:.9g} 0" for ci, si in zip(c, s, strict=True)]
    lines += ["vn 0 0 -1", "vn 0 0 1"]
    n = n_sides
    bottom, top = n_ring + 1, n_ring + 2  # 1-based OBJ indices
    for i in range(n_len):
        for j in range(n):
            a, b = i * n + j + 1, i * n + (j + 1) % n + 1
            na, nb = j + 1, (j + 1) % n + 1
            lines.append(f"f {a}//{na} {b}//{nb} {b + n}//{nb}")
            lines.append(f"f {a}//{na} {b + n}//{nb} {a + n}//{na}")
    last = n_len * n
    for j in range(n):
        a, b = j + 1, (j + 1) % n + 1
        lines.append(f"f {bottom}//{n + 1} {b}//{n + 1} {a}//{n + 1}")
        lines.append(f"f {top}//{n + 2} {last + a}//{n + 2} {last + b}//{n + 2}")
    return "\n".join(lines) + "\n"


_MESH_DIR: Path | None = None


def mesh_directory() -> Path:
    """The process's directory of mesh files (created on first use, removed at exit)."""
    global _MESH_DIR
    if _MESH_DIR is None or not _MESH_DIR.is_dir():
        _MESH_DIR = Path(tempfile.mkdtemp(prefix=f"regrasp_meshes_{os.getpid()}_"))
        atexit.register(shutil.rmtree, _MESH_DIR, True)
    return _MESH_DIR


def _content_file(text: str, suffix: str) -> str:
    """A file in :func:`mesh_directory` holding ``text``, named by its content (written once)."""
    path = mesh_directory() / (hashlib.sha1(text.encode()).hexdigest()[:20] + suffix)
    if not path.is_file():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return str(path)


def obj_text(vertices: np.ndarray, normals: np.ndarray, triangles: np.ndarray) -> str:
    """Wavefront OBJ of a triangle mesh with one normal per vertex (exact float repr)."""
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(vertices, dtype=float).tolist()]
    lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in np.asarray(normals, dtype=float).tolist()]
    lines += [f"f {a + 1}//{a + 1} {b + 1}//{b + 1} {c + 1}//{c + 1}"
              for a, b, c in np.asarray(triangles, dtype=int).tolist()]
    return "\n".join(lines) + "\n"


def _exact_visual_urdf(src: str) -> str:
    """Copy of the URDF ``src`` (in :func:`mesh_directory`) whose visual cylinders are exact OBJ
    meshes."""
    tree = ET.parse(src)
    for visual in tree.getroot().iter("visual"):
        geometry = visual.find("geometry")
        cyl = None if geometry is None else geometry.find("cylinder")
        if geometry is None or cyl is None:
            continue
        path = _content_file(cylinder_obj(float(cyl.attrib["radius"]),
                                          float(cyl.attrib["length"])), ".obj")
        geometry.remove(cyl)
        ET.SubElement(geometry, "mesh", filename=path)
    return _content_file(ET.tostring(tree.getroot(), encoding="unicode"), ".urdf")


class Sim:
    """Owns one PyBullet client in DIRECT mode and the bodies of the regrasp scene."""

    def __init__(self) -> None:
        with _native_stdout_silenced():
            self.client = BulletClient(connection_mode=p.DIRECT)
        self.client.setGravity(0.0, 0.0, 0.0)
        self.bodies: dict[str, int] = {}
        self._joint_index: dict[str, dict[str, int]] = {}
        self._closed = False

    def __reduce_ex__(self, protocol):
        # copying the BulletClient copies its connection id: the copy's close (or its garbage
        # collection, BulletClient.__del__) would disconnect the original
        raise TypeError("a PyBullet scene (regrasp_env.sim.Sim) cannot be copied or pickled: "
                        "the copy would share its connection; build another one")

    # ------------------------------------------------------------------------- loading
    def load_psm(self, name: str, H_c_base: np.ndarray) -> int:
        # the URDF's visual cylinders as exact meshes (see the module docstring)
        urdf = _exact_visual_urdf(psm_urdf_path())
        body = self.client.loadURDF(urdf, basePosition=H_c_base[:3, 3].tolist(),
                                    baseOrientation=_quat(H_c_base[:3, :3]),
                                    useFixedBase=True,
                                    flags=(p.URDF_USE_INERTIA_FROM_FILE
                                           | p.URDF_USE_IMPLICIT_CYLINDER))
        index = {}
        for j in range(self.client.getNumJoints(body)):
            info = self.client.getJointInfo(body, j)
            index[info[1].decode()] = j
            index["link:" + info[12].decode()] = j
        missing = [n for n in PSM_JOINTS + JAW_JOINTS if n not in index]
        if missing:
            raise RuntimeError(f"PSM URDF lacks joints {missing}")
        self.bodies[name] = body
        self._joint_index[name] = index
        return body

    def load_needle(self, radius: float, wire_radius: float, n_segments: int = 24) -> int:
        """A semicircular wire: one fixed link per segment, tip (link 0) to tail.

        Collision: a capsule along each segment's chord. Visual: the exact curved tube of that
        segment (see :func:`tube_mesh`), expressed in the link's frame.
        """
        g = np.linspace(0.5 * np.pi, 1.5 * np.pi, n_segments + 1)
        mids = 0.5 * (g[1:] + g[:-1])
        seg_len = 2 * radius * np.sin(0.5 * (g[1] - g[0]))
        positions, orientations, rotations = [], [], []
        for m in mids:
            positions.append([radius * np.cos(m) * np.cos(0.5 * (g[1] - g[0])),
                              radius * np.sin(m) * np.cos(0.5 * (g[1] - g[0])), 0.0])
            tangent = np.array([-np.sin(m), np.cos(m), 0.0])
            # capsule axis is local z: rotate z onto the tangent
            z = tangent
            x = np.array([0.0, 0.0, 1.0])
            y = np.cross(z, x)
            rotations.append(np.column_stack([x, y, z]))
            orientations.append(_quat(rotations[-1]))
        n = len(mids)
        # one fixed link per segment (createVisualShapeArray is unreliable in DIRECT mode)
        col = self.client.createCollisionShape(p.GEOM_CAPSULE, radius=wire_radius, height=seg_len)
        visuals = []
        for k in range(n):
            v, nrm, tri = tube_mesh(radius, wire_radius, g[k], g[k + 1])
            R, t = rotations[k], np.asarray(positions[k])
            path = _content_file(obj_text((v - t) @ R, nrm @ R, tri), ".obj")
            visuals.append(self.client.createVisualShape(p.GEOM_MESH, fileName=path,
                                                         rgbaColor=list(NEEDLE_RGBA)))
        body = self.client.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=-1,
            linkMasses=[0.0] * n, linkCollisionShapeIndices=[col] * n,
            linkVisualShapeIndices=visuals, linkPositions=positions,
            linkOrientations=orientations, linkInertialFramePositions=[[0, 0, 0]] * n,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * n, linkParentIndices=[0] * n,
            linkJointTypes=[p.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n)
        self.bodies["needle"] = body
        self.n_needle_links = n
        return body

    def set_color(self, name: str, rgba, links=None) -> None:
        """Colour the visuals of body ``name`` (all its links, or the link indices ``links``;
        ``-1`` is the base). ``rgba`` is one colour or one per link."""
        body = self.bodies[name]
        if links is None:
            links = range(-1, self.client.getNumJoints(body))
        links = list(links)
        colors = np.broadcast_to(np.asarray(rgba, dtype=float), (len(links), 4))
        for link, c in zip(links, colors, strict=True):
            self.client.changeVisualShape(body, int(link), rgbaColor=c.tolist())

    def colors(self, name: str) -> dict[int, tuple[float, ...]]:
        """The current rgba colour of each visual link of body ``name`` (``-1``: the base), as
        :meth:`set_color` takes them (e.g. to restore them after a change)."""
        body = self.bodies[name]
        out: dict[int, tuple[float, ...]] = {}
        for entry in self.client.getVisualShapeData(body):
            out.setdefault(int(entry[1]), tuple(float(c) for c in entry[7]))
        return out

    # -------------------------------------------------------------------------- render
    def render(self, view_matrix, projection_matrix, width: int, height: int,
               segmentation: bool = True, light_direction=(0.3, -0.8, -1.0),
               lighting: Mapping[str, Any] | None = None):
        """One image from PyBullet's CPU renderer (``ER_TINY_RENDERER``).

        ``view_matrix`` / ``projection_matrix``: 16 floats each, column-major (OpenGL), e.g. from
        :func:`regrasp_env.render.gl_list`. Returns ``(rgb (H, W, 3) uint8, depth buffer (H, W)
        float32 in [0, 1] (non-linear, see :func:`regrasp_env.render.linear_depth`),
        segmentation (H, W) int32 or None)``; the segmentation holds ``body + ((link + 1) << 24)``
        per pixel and ``-1`` for the background. Row 0 is the top of the image.

        ``light_direction`` points from the scene towards the light (camera frame). ``lighting``
        (optional, e.g. for domain randomisation) sets more of the renderer's light:
        any of :data:`LIGHTING_KEYS` (PyBullet's ``getCameraImage`` arguments). PyBullet keeps
        them for later renders of this client; :data:`LIGHTING_DEFAULTS` restores its defaults.
        """
        flags = (p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if segmentation
                 else p.ER_NO_SEGMENTATION_MASK)
        extra: dict[str, Any] = {}
        if lighting:
            unknown = sorted(set(lighting) - set(LIGHTING_KEYS))
            if unknown:
                raise ValueError(f"unknown lighting keys {unknown}; valid: {list(LIGHTING_KEYS)}")
            extra = {k: (list(v) if k == "lightColor" else float(v)) for k, v in lighting.items()}
        _, _, rgba, depth, seg = self.client.getCameraImage(
            int(width), int(height), viewMatrix=list(view_matrix),
            projectionMatrix=list(projection_matrix), renderer=p.ER_TINY_RENDERER, flags=flags,
            lightDirection=list(light_direction), shadow=0, **extra)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(int(height), int(width), 4)[..., :3]
        depth = np.asarray(depth, dtype=np.float32).reshape(int(height), int(width))
        seg = (np.asarray(seg, dtype=np.int32).reshape(int(height), int(width))
               if segmentation else None)
        return np.ascontiguousarray(rgb), depth, seg

    # --------------------------------------------------------------------------- poses
    def set_psm(self, name: str, q: np.ndarray, jaw: float) -> None:
        body = self.bodies[name]
        index = self._joint_index[name]
        reset = self.client.resetJointState
        for jn, value in zip(PSM_JOINTS, q, strict=True):
            reset(body, index[jn], float(value))
        reset(body, index["jaw_left"], 0.5 * float(jaw))
        reset(body, index["jaw_right"], 0.5 * float(jaw))

    def set_jaw(self, name: str, jaw: float) -> None:
        """Only the jaw of a PSM (as :meth:`set_psm` sets it)."""
        body = self.bodies[name]
        index = self._joint_index[name]
        self.client.resetJointState(body, index["jaw_left"], 0.5 * float(jaw))
        self.client.resetJointState(body, index["jaw_right"], 0.5 * float(jaw))

    def set_pose(self, name: str, H: np.ndarray) -> None:
        self.client.resetBasePositionAndOrientation(self.bodies[name], H[:3, 3].tolist(),
                                                    _quat(H[:3, :3]))

    def link_pose(self, name: str, link: str) -> np.ndarray:
        """World (camera-frame) pose of a named link, from PyBullet's forward kinematics."""
        state = self.client.getLinkState(self.bodies[name], self._joint_index[name]["link:" + link],
                                         computeForwardKinematics=True)
        H = np.eye(4)
        H[:3, :3] = Rotation.from_quat(state[5]).as_matrix()  # URDF link frame, not inertial
        H[:3, 3] = state[4]
        return H

    # --------------------------------------------------------------------------- close
    def close(self) -> None:
        if not self._closed:
            try:
                self.client.disconnect()
            except p.error:
                pass
            self._closed = True
