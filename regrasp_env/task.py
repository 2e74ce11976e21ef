"""The regrasp task: scene layout, reset sampling, grasp candidates, and the true-state judge.

Scene
-----
World = camera frame {c}. The workspace centre ``W`` lies on the stereo midline at the working
distance (10 cm). The remote centres of motion of PSM1 (left) and PSM2 (right) sit 12 cm from ``W``,
above it and toward the camera, with their zero-configuration shaft pointing at ``W``.

Reset
-----
PSM1 holds the needle at a grasp ``s1`` sampled uniformly in G; the needle centre is placed within a
few millimetres of ``W`` with its plane facing the camera (tilted up to 35 deg, any in-plane
rotation); the sample is kept only if PSM1 reaches it, all five keypoints are visible in both
images,
PSM1's jaws touch the wire only at the clamp, and PSM2 has at least one reachable, collision-free
grasp at the goal. The goal is a needle angle ``alpha_goal`` at least ``min_goal_separation`` of arc
away from PSM1's grasp, so that both jaws fit.

Judging (true state only)
-------------------------
A closing jaw grasps the needle when part of the wire lies between its fingers (inside the jaw
rectangle and the opening, :func:`wire_in_jaws`): the fingers stop at the first contact and the
needle is re-seated to the contact
grasp obtained by projecting its pose (:func:`regrasp_env.geometry.pose_to_params`), as a real jaw
seats a wire. A finger that penetrates the wire (by more than 0.05 mm) while its arm is not holding
the needle is a collision. When PSM1 opens with PSM2 holding, the needle passes to PSM2 and the
episode ends: a success if PSM2's grasped point is within ``goal_tolerance`` of arc length from the
goal point, else "missed". PSM1 opening with no other holder drops the needle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from regrasp_env import geometry as geo
from regrasp_env import kinematics as kin
from regrasp_env.camera import DEFAULT_WORKING_DISTANCE, StereoCamera
from regrasp_env.psm import Psm

FAILURE_REASONS = ("missed", "collision", "dropped", "timeout", "unreachable")


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def rcm_pose(rcm: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Base pose of a PSM at ``rcm`` whose zero-configuration shaft ``-z_0`` aims at ``target``."""
    z = _normalize(rcm - target)
    x = _normalize(np.cross([0.0, 1.0, 0.0], z))
    y = np.cross(z, x)
    return geo.make_transform(np.column_stack([x, y, z]), rcm)


@dataclass(frozen=True)
class SceneLayout:
    working_distance: float = DEFAULT_WORKING_DISTANCE
    rcm_distance: float = 0.12
    psm1_direction: tuple[float, float, float] = (-1.0, -0.7, -0.6)
    psm2_direction: tuple[float, float, float] = (1.0, -0.7, -0.6)
    center_jitter: tuple[float, float, float] = (4e-3, 4e-3, 5e-3)
    max_tilt: float = math.radians(35.0)
    psm2_home_offset: tuple[float, float, float] = (0.022, -0.008, -0.004)
    psm2_home_jaw: float = math.radians(40.0)

    def center(self, camera: StereoCamera) -> np.ndarray:
        return np.array([0.5 * camera.baseline, 0.0, self.working_distance])

    def bases(self, camera: StereoCamera) -> tuple[np.ndarray, np.ndarray]:
        W = self.center(camera)
        out = []
        for d in (self.psm1_direction, self.psm2_direction):
            rcm = W + self.rcm_distance * _normalize(np.asarray(d, dtype=float))
            out.append(rcm_pose(rcm, W))
        return out[0], out[1]


@dataclass(frozen=True)
class GraspCandidates:
    """Approach grasps PSM2 may use at the goal: ``(d, theta, phi)`` combinations."""

    d: float = 5.0e-3
    thetas: tuple[float, ...] = tuple(np.linspace(0.0, 2 * np.pi, 12, endpoint=False))
    phis: tuple[float, ...] = tuple(np.radians([25.0, 40.0, 55.0, 125.0, 140.0, 155.0]))
    approach: float = 6.0e-3
    far: float = 15.0e-3
    open_jaw: float = math.radians(40.0)
    min_clearance: float = 3.0e-3

    def params(self, alpha: float) -> np.ndarray:
        th, ph = np.meshgrid(self.thetas, self.phis, indexing="ij")
        n = th.size
        return np.stack([np.full(n, alpha), np.full(n, self.d), th.ravel(), ph.ravel()], axis=-1)


def wire_points(radius: float, spacing: float = 0.1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Angles and points (in {n}) sampling the wire centreline every ``spacing`` metres."""
    n = max(16, int(math.ceil(math.pi * radius / spacing)) + 1)
    g = np.linspace(0.5 * np.pi, 1.5 * np.pi, n)
    return g, geo.needle_points(g, radius)


@dataclass
class JawContact:
    """Wire between the fingers: the clamp point, the jaw angle of first contact, and which wire
    samples lie between the fingers (they are clamped when the jaws close, not penetrated)."""

    g: float
    point: np.ndarray
    stop_angle: float
    g_first: float
    between: np.ndarray


def wire_in_jaws(wire_g: np.ndarray, wire_e: np.ndarray, jaw_angle: float, jaw_length: float,
                 jaw_width: float, wire_radius: float) -> JawContact | None:
    """The part of the wire between the jaws (open at ``jaw_angle``), or ``None``.

    ``wire_g`` (M,) and ``wire_e`` (M, 3) sample the wire centreline in the end-effector frame.
    A sample is between the jaws when it lies inside the jaw rectangle (``0 < y_e <= length``,
    ``|z_e| <= width / 2``, grown by the wire radius) and inside the opening
    (``|x_e| <= y_e tan(jaw / 2) + wire_radius``). Closing fingers stop at the first contact,
    ``max 2 atan((|x_e| + rho) / y_e)`` over those samples, and squeeze the wire onto the midplane:
    the clamp point is the sample nearest it. (Where the jaw clamps a contact grasp, the wire is
    tangent to the midplane, see :mod:`regrasp_env.geometry`.)
    """
    x, y, z = wire_e[:, 0], wire_e[:, 1], wire_e[:, 2]
    half_open = math.tan(0.5 * max(jaw_angle, 0.0))
    between = ((y > 0.0) & (y <= jaw_length + wire_radius)
               & (np.abs(z) <= 0.5 * jaw_width + wire_radius)
               & (np.abs(x) <= y * half_open + wire_radius))
    if not between.any():
        return None
    idx = np.flatnonzero(between)
    ax = np.abs(x[idx])
    k = idx[np.argmin(ax)]
    angles = 2.0 * np.arctan2(ax + wire_radius, np.maximum(y[idx], 1e-6))
    first = int(np.argmax(angles))
    return JawContact(float(wire_g[k]), wire_e[k], float(angles[first]),
                      float(wire_g[idx[first]]), between)


def segment_distances(p0, p1, q0, q1) -> np.ndarray:
    """Minimum distance between segment [p0, p1] and segments [q0[k], q1[k]] (sampled at 11
    points each, accurate to a few percent of the segment length); shape ``(K,)``."""
    t = np.linspace(0.0, 1.0, 11)
    a = p0 + t[:, None] * (p1 - p0)                                   # (11, 3)
    b = q0[:, None, :] + t[None, :, None] * (q1 - q0)[:, None, :]     # (K, 11, 3)
    diff = a[None, :, None, :] - b[:, None, :, :]                     # (K, 11, 11, 3)
    return np.sqrt(np.min(np.einsum("kijx,kijx->kij", diff, diff), axis=(1, 2)))


@dataclass
class CandidateResult:
    params: np.ndarray        # (alpha, d, theta, phi)
    H_n_e: np.ndarray         # grasp pose of PSM2 in the needle frame
    q: np.ndarray             # PSM2 joints at the grasp
    cost: float


_WIRE_CACHE: dict[float, tuple[np.ndarray, np.ndarray]] = {}


def feasible_psm2_grasps(H_c_n: np.ndarray, alpha: float, radius: float, wire_radius: float,
                         psm2: Psm, H_c_e1: np.ndarray, cands: GraspCandidates,
                         H_b2_c: np.ndarray | None = None,
                         max_results: int | None = None) -> list[CandidateResult]:
    """PSM2 grasps at needle angle ``alpha`` that are reachable (IK, joint limits) for the
    pre-grasp and the grasp, whose open jaws do not penetrate the wire along the approach, and
    that keep ``min_clearance`` from PSM1's jaws. Sorted by the rotation from PSM2's current
    orientation (cheapest checks first, stopping after ``max_results``). ``H_b2_c`` is PSM2's
    base pose as known to the caller (default: the true one).
    """
    H_b2_c = psm2.H_base_c if H_b2_c is None else H_b2_c
    params = cands.params(alpha)
    H_n_e = geo.params_to_pose(params, radius)
    H_b_e = H_b2_c @ H_c_n @ H_n_e                       # candidate grasps in PSM2's base frame
    R_now = kin.fk(psm2.q)[:3, :3]                       # current orientation (exact joints)
    cost = geo.rotation_angle(H_b_e[:, :3, :3], R_now)
    jaw_len = psm2.jaw_geometry.length
    H_c_e = H_c_n @ H_n_e
    clearance = segment_distances(H_c_e1[:3, 3], H_c_e1[:3, 3] + jaw_len * H_c_e1[:3, 1],
                                  H_c_e[:, :3, 3], H_c_e[:, :3, 3] + jaw_len * H_c_e[:, :3, 1])
    if radius not in _WIRE_CACHE:
        _WIRE_CACHE[radius] = wire_points(radius, 0.1e-3)
    wire_g, wire_n = _WIRE_CACHE[radius]
    H_e_n = geo.invert_transform(H_n_e)
    shifts = np.array([[0.0, b, 0.0] for b in np.arange(0.0, cands.far + 1e-9, 1.0e-3)])
    out = []
    for k in np.argsort(cost):
        if clearance[k] < cands.min_clearance:
            continue
        wire_e = wire_n @ H_e_n[k, :3, :3].T + H_e_n[k, :3, 3]
        # closing at the grasp must first touch the wire at the goal point (not a curved part
        # of the wire lying along the jaw)
        hit = wire_in_jaws(wire_g, wire_e, cands.open_jaw, jaw_len, psm2.jaw_geometry.width,
                           wire_radius)
        if (hit is None or abs(hit.g - alpha) * radius > 0.3e-3
                or abs(hit.g_first - alpha) * radius > psm2.jaw_geometry.width):
            continue
        shifted = (wire_e[None] + shifts[:, None, :]).reshape(-1, 3)
        if psm2.finger_penetration(shifted, wire_radius, jaw_angle=cands.open_jaw).max() > 0:
            continue
        far = H_b_e[k].copy()
        far[:3, 3] -= cands.far * far[:3, 1]
        res_pre = kin.ik(far, q_ref=psm2.q)
        if not res_pre.success:
            continue
        res = kin.ik(H_b_e[k], q_ref=res_pre.q)
        if not res.success:
            continue
        out.append(CandidateResult(params[k], H_n_e[k], res.q, float(cost[k])))
        if max_results is not None and len(out) >= max_results:
            break
    return out


@dataclass
class EpisodeState:
    """True state of one episode (never shown to the policy)."""

    alpha_goal: float = math.pi
    holder: int | None = 0                      # arm that carries the needle (0 PSM1, 1 PSM2)
    H_e_n: list = field(default_factory=lambda: [None, None])  # grasp pose per holding arm
    holds: list = field(default_factory=lambda: [False, False])
    grasp_alpha: list = field(default_factory=lambda: [math.nan, math.nan])
    missed_close: bool = False
    ik_failures: int = 0
    steps: int = 0
    done_reason: str | None = None
    success: bool = False
