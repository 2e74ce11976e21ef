"""The regrasp task: scene layout, reset sampling, grasp candidates, and the true-state judge.

Three parts, each with a narrow interface, composed by :class:`regrasp_env.env.NeedleRegraspEnv`:

* :class:`SceneLayout` (a frozen config): where the arms and the workspace are, how the needle is
  presented at reset.
* :class:`SceneSampler`: the reset scene (PSM1's grasp, the needle pose, the goal).
* :class:`GraspJudge` with :class:`JudgeConfig` (a frozen config whose every threshold is a named
  field with its physical reason): jaws, clamps, collisions, success and the failure reasons, on
  the true state only (:class:`EpisodeState`).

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
images, PSM1's jaws touch the wire only at the clamp, and PSM2 has at least one reachable,
collision-free grasp at the goal. The goal is a needle angle ``alpha_goal`` at least
``min_goal_separation`` of arc away from PSM1's grasp, so that both jaws fit. The clamp test skips
22.5 % of G (all of it at ``phi`` above 35 deg, where the wire can lie along the jaw; see
:mod:`regrasp_env.geometry`), so the reset's grasps are uniform on the rest of G, not on G.

Judging (true state only)
-------------------------
A closing jaw with part of the wire between its fingers (inside the jaw rectangle and the
opening, :func:`wire_in_jaws`) clamps the wire it touches (:meth:`GraspJudge.clamp`): the clamped
point is the wire sample nearest the jaw's axis; the fingers squeeze it onto the jaw's midplane
(the needle moves along the closing direction) and turn the needle about it until the local
tangent lies in the midplane, the point keeping its place along and across the finger; the
needle is then held at that relative pose, and the fingers rest at the wire's angle of first
contact (:func:`contact_angle`; the grip holds while the set point stays below it). The clamp
slips (the wire is pushed out, the jaw closes through, visible in the exact jaw angle) when the
point lies within ``tip_margin`` of the finger tips or ``min_clamp_depth`` of the pivot, or the
squeeze would turn the needle by more than ``max_seat_rotation``. While both arms hold, the
second clamp slips off if its arm moves relative to the needle, after the clamp, by more than
``max_drift_pos`` / ``max_drift_rot``. A finger that penetrates the wire (by more than
``penetration_tol``) while its arm is not holding the needle is a collision (not the wire that
slipped out of that jaw, pushed aside, while the fingers shut on it and open again, until they
have stopped opening and are clear of it: the needle springs back to where the other arm holds
it, which is where it stays here, and the reopening fingers push it aside as the closing ones
did), and so is a contact
between the two tools' collision shapes (:class:`regrasp_env.scene.ToolModel`). When PSM1 opens
with PSM2 holding, the needle passes to PSM2: a success if PSM2's clamped point is within
``goal_tolerance`` of arc length from the goal point, else "missed". PSM1 opening with no other
holder drops the needle. A failure leaves the episode in an absorbing failed state (the
environment's ``end_on_failure`` ends it instead). An episode that reaches its length is
"unreachable" when PSM2's IK failed (a pose past a joint limit, where the arm went only as far as
the limit, or one with no solution) in more than ``unreachable_fraction`` of the steps, "missed"
when PSM2 shut its jaw without keeping the wire (on nothing, the wire slipping out, or a second
clamp that slid off) or held it without a handover, else "timeout".
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from regrasp_env import geometry as geo
from regrasp_env import kinematics as kin
from regrasp_env.actions import (
    JAW_MAX,
    JAW_OPEN,
    MAX_STEP_M,
    MAX_STEP_RAD,
    motion_entries,
    saturate,
)
from regrasp_env.camera import DEFAULT_WORKING_DISTANCE, StereoCamera
from regrasp_env.config import (
    Config,
    in_range,
    integer,
    nonneg,
    number,
    optional,
    param,
    positive,
    sequence,
)
from regrasp_env.psm import Psm

FAILURE_REASONS: tuple[str, ...] = ("missed", "collision", "dropped", "timeout", "unreachable")
"""Every failed episode has exactly one of these reasons (see the module docstring)."""


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def rcm_pose(rcm: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Base pose of a PSM at ``rcm`` whose zero-configuration shaft ``-z_0`` aims at ``target``."""
    z = _normalize(rcm - target)
    x = _normalize(np.cross([0.0, 1.0, 0.0], z))
    y = np.cross(z, x)
    return geo.make_transform(np.column_stack([x, y, z]), rcm)


_vec3 = sequence(number, length=3)
MAX_BASE_JITTER_ROT = math.pi / 4
"""Largest ``SceneLayout.base_jitter_rot`` (rad): a new set-up turns an arm's base by degrees,
not by more than 45."""


@dataclass(frozen=True, kw_only=True)
class SceneLayout(Config):
    """Where the arms and the workspace are, and how the needle is presented at reset."""

    working_distance: float = param(DEFAULT_WORKING_DISTANCE, positive,
                                    "camera to workspace centre W (m)")
    rcm_distance: float = param(0.12, positive, "W to each arm's remote centre of motion (m)")
    psm1_direction: tuple[float, float, float] = param((-1.0, -0.7, -0.6), _vec3,
                                                       "direction from W to PSM1's RCM (camera)")
    psm2_direction: tuple[float, float, float] = param((1.0, -0.7, -0.6), _vec3,
                                                       "direction from W to PSM2's RCM (camera)")
    center_jitter: tuple[float, float, float] = param(
        (4e-3, 4e-3, 5e-3), sequence(nonneg, length=3),
        "half-width (m) of the uniform jitter of the needle centre about W")
    max_tilt: float = param(math.radians(35.0), nonneg,
                            "largest tilt (rad) of the needle plane away from facing the camera")
    psm2_home_offset: tuple[float, float, float] = param(
        (0.022, -0.008, -0.004), _vec3, "PSM2's home tool tip relative to W (m)")
    psm2_home_jaw: float = param(JAW_OPEN, nonneg, "PSM2's jaw angle at home (rad): open")
    min_goal_separation: float = param(
        4.5e-3, positive, "arc (m) between PSM1's grasp and the goal, so that both jaws fit")
    goal_margin: float = param(0.15, nonneg, "the goal angle keeps this far (rad) from the "
                                             "needle's tip and tail")
    psm1_clamp_clearance: float = param(
        1.5e-3, positive, "PSM1's fingers may touch the wire only within this arc (m) of its "
                          "clamp point")
    base_jitter_pos: float = param(
        0.0, nonneg, "half-width (m) of the uniform jitter of each arm's remote centre of motion "
                     "and of PSM2's home tool tip, drawn at every reset (0: the same rig in "
                     "every episode)")
    base_jitter_rot: float = param(
        0.0, in_range(0.0, MAX_BASE_JITTER_ROT),
        "largest rotation (rad) of each arm's base frame and of PSM2's home tool pose about a "
        "random axis, drawn at every reset")
    max_reset_tries: int = param(512, integer(min=1), "candidate scenes before reset gives up")
    reset_batch: int = param(16, integer(min=1), "candidate scenes tested together")

    def center(self, camera: StereoCamera) -> np.ndarray:
        return np.array([0.5 * camera.baseline, 0.0, self.working_distance])

    def bases(self, camera: StereoCamera) -> tuple[np.ndarray, np.ndarray]:
        """The arms' nominal base (remote centre of motion) poses in the camera frame."""
        W = self.center(camera)
        out = []
        for d in (self.psm1_direction, self.psm2_direction):
            rcm = W + self.rcm_distance * _normalize(np.asarray(d, dtype=float))
            out.append(rcm_pose(rcm, W))
        return out[0], out[1]

    @property
    def jitters_bases(self) -> bool:
        """Whether every reset draws a new rig (:meth:`jittered_rig`)."""
        return self.base_jitter_pos > 0.0 or self.base_jitter_rot > 0.0

    def _jitter(self, H: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``H`` turned about its own origin by a uniformly random axis and an angle uniform in
        ``[0, base_jitter_rot]``, then moved by a uniform offset within ``base_jitter_pos`` per
        axis."""
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = Rotation.from_rotvec(axis * rng.uniform(0.0, self.base_jitter_rot)).as_matrix()
        moved = np.array(H, dtype=float)
        moved[:3, :3] = moved[:3, :3] @ R
        moved[:3, 3] += rng.uniform(-self.base_jitter_pos, self.base_jitter_pos, 3)
        return moved

    def jittered_rig(self, camera: StereoCamera, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """One reset's rig: the nominal bases (:meth:`bases`) and PSM2's home tool pose
        (:func:`home_pose`) each jittered independently (:meth:`_jitter`): where the set-up
        joints of a real dVRK place the arms, and where PSM2's tool is parked, differ from one
        procedure to the next, and the camera-to-arm calibration is what the detections give
        (DESIGN Sec. 4). Returns ``(H_c_b1, H_c_b2, H_c_home)``; with both jitters at 0 the
        nominal bases, ``None`` for the home (PSM2's nominal one) and nothing drawn from
        ``rng``."""
        H1, H2 = self.bases(camera)
        if not self.jitters_bases:
            return H1, H2, None
        H1, H2 = self._jitter(H1, rng), self._jitter(H2, rng)
        return H1, H2, self._jitter(home_pose(self, camera, H2), rng)


@dataclass(frozen=True, kw_only=True)
class GraspCandidates(Config):
    """Approach grasps PSM2 may use at the goal: ``(d, theta, phi)`` combinations."""

    d: float = param(geo.GRASP_DEPTH, positive, "grasp depth along the jaw (m)")
    thetas: tuple[float, ...] = param(tuple(np.linspace(0.0, 2 * np.pi, 12, endpoint=False)),
                                      sequence(number, min_length=1), "azimuths (rad)")
    phis: tuple[float, ...] = param(tuple(np.radians([25.0, 40.0, 55.0, 125.0, 140.0, 155.0])),
                                    sequence(number, min_length=1), "polar angles (rad)")
    approach: float = param(6.0e-3, positive, "near pre-grasp distance along the jaw axis (m)")
    far: float = param(15.0e-3, positive, "far pre-grasp distance along the jaw axis (m)")
    open_jaw: float = param(JAW_OPEN, positive, "jaw opening during the approach (rad)")
    capture_jaw: float | None = param(
        None, optional(in_range(0.0, JAW_MAX)),
        "jaw opening (rad) on the last leg, from the near pre-grasp onto the grasp, and when "
        "closing there (a wider V catches a wire the estimate misplaces); None: open_jaw")
    min_clearance: float = param(3.0e-3, nonneg, "least distance (m) of PSM2's jaw axis from "
                                                 "PSM1's at the grasp")
    min_tool_clearance: float = param(
        1.0e-3, nonneg, "least distance (m) between the two tools' collision shapes along "
                        "PSM2's approach (checked when a tool model is given)")
    servo_pos_tol: float = param(0.15e-3, positive, "the servo has reached a waypoint within "
                                                    "this distance (m)")
    servo_rot_tol: float = param(0.01, positive, "... and this rotation (rad)")

    @property
    def capture_opening(self) -> float:
        """The jaw opening at the grasp, where the fingers close (rad)."""
        return self.open_jaw if self.capture_jaw is None else self.capture_jaw

    def insert_openings(self) -> tuple[float, ...]:
        """The jaw openings the fingers pass through on the last leg (rad): ``open_jaw``, and
        when the jaw opens wider there, halfway and ``capture_jaw``."""
        if self.capture_opening == self.open_jaw:
            return (self.open_jaw,)
        return (self.open_jaw, 0.5 * (self.open_jaw + self.capture_opening),
                self.capture_opening)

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

    g: float                # needle angle of the clamped point
    point: np.ndarray       # the clamped point in the end-effector frame (3,)
    stop_angle: float       # jaw angle at the first contact
    g_first: float          # needle angle of the first contact
    between: np.ndarray     # (M,) samples between the fingers
    index: int = -1         # index of the clamped sample


def wire_in_jaws(wire_g: np.ndarray, wire_e: np.ndarray, jaw_angle: float, jaw_length: float,
                 jaw_width: float, wire_radius: float) -> JawContact | None:
    """The part of the wire between the jaws (open at ``jaw_angle``), or ``None``.

    ``wire_g`` (M,) and ``wire_e`` (M, 3) sample the wire centreline in the end-effector frame.
    A sample is between the jaws when it lies inside the jaw rectangle (``0 < y_e <= length``,
    ``|z_e| <= width / 2``, grown by the wire radius) and inside the opening
    (``|x_e| <= y_e tan(jaw / 2) + wire_radius``). Closing fingers stop at the first contact,
    ``max 2 atan((|x_e| + rho) / y_e)`` over those samples. The clamped point is the sample
    nearest the jaw's axis (``min x_e^2 + z_e^2``): the middle of the segment the fingers close
    on, wherever the wire lies between them (off the midplane, oblique). (Where the jaw clamps a
    contact grasp, that is the grasped point and the wire is tangent to the midplane, see
    :mod:`regrasp_env.geometry`.)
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
    k = idx[np.argmin(x[idx] ** 2 + z[idx] ** 2)]
    angles = 2.0 * np.arctan2(ax + wire_radius, np.maximum(y[idx], 1e-6))
    first = int(np.argmax(angles))
    return JawContact(float(wire_g[k]), wire_e[k], float(angles[first]),
                      float(wire_g[idx[first]]), between, int(k))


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


def converged(error: np.ndarray, pos_tol: float, rot_tol: float) -> bool:
    """Whether a pose ``error`` ``(4, 4)`` is within ``pos_tol`` (m) and ``rot_tol`` (rad)."""
    return bool(np.linalg.norm(error[:3, 3]) < pos_tol
                and np.linalg.norm(Rotation.from_matrix(error[:3, :3]).as_rotvec()) < rot_tol)


def approach_waypoints(H_b_grasp: np.ndarray, cands: GraspCandidates) -> list[np.ndarray]:
    """The far pre-grasp, the near pre-grasp and the grasp (base frame), backed off along the
    jaw axis by ``far``, ``approach`` and 0."""
    out = []
    for back in (cands.far, cands.approach, 0.0):
        H = H_b_grasp.copy()
        H[:3, 3] -= back * H[:3, 1]
        out.append(H)
    return out


def approach_legs(H_b_now: np.ndarray, H_b_grasp: np.ndarray, cands: GraspCandidates,
                  max_steps: int = 60) -> list[list[np.ndarray]]:
    """The poses (base frame) that the straight-line servo (:func:`regrasp_env.actions.
    step_toward`) visits from ``H_b_now`` to each waypoint of :func:`approach_waypoints` in
    turn (one list per leg: the transit to the far pre-grasp, then the two legs along the jaw
    axis), each until converged (``servo_pos_tol``, ``servo_rot_tol``) or ``max_steps``."""
    # the servo's step (converged, step_toward, displacement) in closed form for one pose: the
    # same poses to rounding (a test compares them) at a fraction of scipy's per-call cost
    legs = []
    H = H_b_now.copy()
    for target in approach_waypoints(H_b_grasp, cands):
        leg = []
        for _ in range(max_steps):
            R_t = H[:3, :3].T
            d_pos = R_t @ (target[:3, 3] - H[:3, 3])
            d_rot = geo.log_so3(R_t @ target[:3, :3])
            if (np.linalg.norm(d_pos) < cands.servo_pos_tol
                    and np.linalg.norm(d_rot) < cands.servo_rot_tol):
                break
            u = saturate(motion_entries(d_pos, d_rot))
            step = np.eye(4)
            step[:3, :3] = geo.exp_so3(u[3:] * MAX_STEP_RAD)
            step[:3, 3] = u[:3] * MAX_STEP_M
            H = H @ step
            leg.append(H)
        legs.append(leg)
    return legs


def feasible_psm2_grasps(H_c_n: np.ndarray, alpha: float, radius: float, wire_radius: float,
                         psm2: Psm, H_c_e1: np.ndarray, cands: GraspCandidates,
                         H_b2_c: np.ndarray | None = None,
                         max_results: int | None = None, tools: Any = None,
                         q1: np.ndarray | None = None, jaw1: float = 0.0,
                         wire_margin: float = 0.0,
                         cache: PlanCache | None = None,
                         rank_bias: np.ndarray | None = None) -> list[CandidateResult]:
    """PSM2 grasps at needle angle ``alpha`` that are reachable (IK, joint limits) for the
    pre-grasp and the grasp, whose open jaws do not penetrate the wire along the approach (the
    transit from PSM2's current pose to the far pre-grasp, :func:`approach_legs`, and the
    straight line from there to the grasp), and that keep ``min_clearance`` from PSM1's jaws.
    Sorted by the rotation from PSM2's current orientation (cheapest checks first, stopping
    after ``max_results``). ``H_b2_c`` is PSM2's base pose as known to the caller (default: the
    true one).

    With ``tools`` (a :class:`regrasp_env.scene.ToolModel` at the bases the caller knows) and
    PSM1's joints ``q1`` / jaw angle ``jaw1``, the whole approach (:func:`approach_legs`, jaws
    open) must also keep ``min_tool_clearance`` between the two tools. Where the candidates open
    the jaw wider on the last leg (``capture_jaw``), that leg and the closing are checked at
    the wider openings too. ``wire_margin`` (m) grows the wire for the approach's
    finger-penetration tests (room for an uncertain estimate).

    ``cache`` (a :class:`PlanCache`) keeps the checks of each candidate for the next call on the
    same scene (the same needle pose, goal, arms' joints and bases): a planner that tries
    several margins and openings in turn pays for each candidate's inverse kinematics, servo
    path and clearance queries once. The result is the same with and without it.

    ``rank_bias`` (one value per candidate of ``cands.params(alpha)``, rad) is added to the
    rotation cost that orders the candidates (a caller's preference, e.g. against approaches
    that already failed).
    """
    H_b2_c = psm2.H_base_c if H_b2_c is None else H_b2_c
    params = cands.params(alpha)
    H_n_e = geo.params_to_pose(params, radius)
    H_b_e = H_b2_c @ H_c_n @ H_n_e                       # candidate grasps in PSM2's base frame
    R_now = kin.fk(psm2.q)[:3, :3]                       # current orientation (exact joints)
    cost = geo.rotation_angle(H_b_e[:, :3, :3], R_now)
    if rank_bias is None:
        rank = cost
    else:
        rank_bias = np.asarray(rank_bias, dtype=float)
        if rank_bias.shape != cost.shape or not np.all(np.isfinite(rank_bias)):
            raise ValueError(f"rank_bias must hold one finite value per candidate "
                             f"({cost.shape[0]}), got shape {rank_bias.shape}")
        rank = cost + rank_bias
    jaw_len = psm2.jaw_geometry.length
    H_c_e = H_c_n @ H_n_e
    clearance = segment_distances(H_c_e1[:3, 3], H_c_e1[:3, 3] + jaw_len * H_c_e1[:3, 1],
                                  H_c_e[:, :3, 3], H_c_e[:, :3, 3] + jaw_len * H_c_e[:, :3, 1])
    if radius not in _WIRE_CACHE:
        _WIRE_CACHE[radius] = wire_points(radius, 0.1e-3)
    wire_g, wire_n = _WIRE_CACHE[radius]
    H_e_n = geo.invert_transform(H_n_e)
    shifts = np.array([[0.0, b, 0.0] for b in np.arange(0.0, cands.far + 1e-9, 1.0e-3)])
    n_insert = int(np.count_nonzero(shifts[:, 1] <= cands.approach + 1e-9))  # the last leg
    wider = cands.insert_openings()[1:]
    if cache is not None:
        cache.bind(H_c_n, alpha, radius, wire_radius, psm2.q, psm2.jaw, H_b2_c, H_c_e1, params,
                   cands.far, cands.approach, cands.servo_pos_tol, cands.servo_rot_tol,
                   q1, jaw1, *(() if tools is None else (id(tools), *tools.bases)))
    out = []
    for k in np.argsort(rank):
        if clearance[k] < cands.min_clearance:
            continue
        memo = {} if cache is None else cache.candidate(int(k))
        wire_e = memo.get("wire_e")
        if wire_e is None:
            wire_e = memo["wire_e"] = wire_n @ H_e_n[k, :3, :3].T + H_e_n[k, :3, 3]
        # closing at the grasp must first touch the wire at the goal point (not a curved part
        # of the wire lying along the jaw)
        hit = wire_in_jaws(wire_g, wire_e, cands.capture_opening, jaw_len,
                           psm2.jaw_geometry.width, wire_radius)
        if (hit is None or abs(hit.g - alpha) * radius > 0.3e-3
                or abs(hit.g_first - alpha) * radius > psm2.jaw_geometry.width):
            continue
        shifted = (wire_e[None] + shifts[:, None, :]).reshape(-1, 3)
        if psm2.finger_penetration(shifted, wire_radius + wire_margin,
                                   jaw_angle=cands.open_jaw).max() > 0:
            continue
        if wider:                                      # the jaw opens wider on the last leg
            last = shifted[:n_insert * len(wire_e)]
            if any(psm2.finger_penetration(last, wire_radius + wire_margin,
                                           jaw_angle=jaw).max() > 0 for jaw in wider):
                continue
        if "ik" not in memo:
            far = H_b_e[k].copy()
            far[:3, 3] -= cands.far * far[:3, 1]
            res_pre = kin.ik(far, q_ref=psm2.q)
            memo["ik"] = (kin.ik(H_b_e[k], q_ref=res_pre.q) if res_pre.success else res_pre)
        res = memo["ik"]
        if not res.success:
            continue
        if "legs" not in memo:
            memo["legs"] = approach_legs(kin.fk(psm2.q), H_b_e[k], cands)
        legs = memo["legs"]
        transit_key = ("transit", wire_radius + wire_margin, cands.open_jaw)
        if transit_key not in memo:
            memo[transit_key] = _transit_clear(psm2, legs[0], H_b2_c @ H_c_n, wire_n,
                                               wire_radius + wire_margin, cands.open_jaw)
        if not memo[transit_key]:
            continue
        if tools is not None and q1 is not None and not _approach_clear(
                tools, q1, jaw1, psm2.q, legs, cands, memo):
            continue
        out.append(CandidateResult(params[k], H_n_e[k], res.q, float(cost[k])))
        if max_results is not None and len(out) >= max_results:
            break
    return out


def _transit_clear(psm2: Psm, transit: list[np.ndarray], H_b_n: np.ndarray,
                   wire_n: np.ndarray, wire_radius: float, jaw: float) -> bool:
    """Whether PSM2's open fingers (opening ``jaw``) stay out of the wire (grown to
    ``wire_radius``) at every pose of the transit to the far pre-grasp (base frame, the needle
    at ``H_b_n`` in PSM2's base frame): the servo's way there is not along the jaw axis, so it
    can sweep a finger across the needle before the straight approach begins."""
    if not transit:
        return True
    H_e_n = geo.invert_transform(np.asarray(transit)) @ H_b_n
    wire_e = np.einsum("tij,nj->tni", H_e_n[:, :3, :3], wire_n) + H_e_n[:, None, :3, 3]
    return bool(psm2.finger_penetration(wire_e.reshape(-1, 3), wire_radius,
                                        jaw_angle=jaw).max() <= 0.0)


def _approach_clear(tools: Any, q1: np.ndarray, jaw1: float, q2_now: np.ndarray,
                    legs: list[list[np.ndarray]], cands: GraspCandidates,
                    memo: dict | None = None) -> bool:
    """Whether every pose of PSM2's approach (base frame, :func:`approach_legs`) is reachable
    and keeps ``min_tool_clearance`` from PSM1 with the jaws open (on the last leg at each of
    :meth:`GraspCandidates.insert_openings`), and the closing jaws at the grasp keep it too.
    ``memo`` (one candidate's, see :class:`PlanCache`) keeps the joints along the approach and
    the clearance tests made for the next call.

    The joints come first, pose by pose (each pose's inverse kinematics starts from the last
    one's joints, as the servo moves); then the clearance, from the grasp backwards: where the
    approach meets PSM1's tool it is nearly always close to the grasp (the far poses are
    answered by the broad phase), so a refusal costs a few queries instead of a whole path."""
    memo = {} if memo is None else memo
    chain: list = memo.setdefault("chain", [])        # IK along the approach, pose by pose
    poses = [H for leg in legs for H in leg]
    while len(chain) < len(poses) and (not chain or chain[-1] is not None):
        res = kin.ik(poses[len(chain)], q_ref=chain[-1] if chain else q2_now)
        chain.append(res.q if res.success else None)
    if chain and chain[-1] is None:
        return False
    tol = cands.min_tool_clearance

    def clear(where: tuple, q: np.ndarray, jaw: float) -> bool:
        key = ("clear", where, jaw, tol)
        if key not in memo:
            memo[key] = not tools.distance(q1, jaw1, q, jaw, margin=tol) < tol
        return memo[key]

    q_grasp = chain[-1] if poses else np.asarray(q2_now, dtype=float)
    for jaw in (0.5 * cands.capture_opening, 0.0):    # the fingers' sweep when closing
        if not clear(("closing",), q_grasp, jaw):
            return False
    n_last = len(poses) - len(legs[-1]) if legs else 0    # where the last leg starts
    for n in range(len(poses) - 1, -1, -1):
        jaws = cands.insert_openings() if n >= n_last else (cands.open_jaw,)
        if not all(clear((n,), chain[n], jaw) for jaw in jaws):
            return False
    return True


class PlanCache:
    """Checks of :func:`feasible_psm2_grasps` kept per candidate for the next call on the same
    scene (see there). A call on another scene (any of the inputs the kept checks depend on
    changed) empties it first, so a stale entry is never used."""

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._candidates: dict[int, dict] = {}

    def bind(self, *inputs: Any) -> None:
        """Make the cache that of the scene given by ``inputs`` (arrays compared exactly)."""
        key = tuple(np.asarray(x, dtype=float).tobytes() if x is not None and not isinstance(
            x, (int, str)) else x for x in inputs)
        if key != self._key:
            self._key, self._candidates = key, {}

    def candidate(self, k: int) -> dict:
        """The kept checks of candidate ``k`` (filled in by the caller)."""
        return self._candidates.setdefault(k, {})


@dataclass
class EpisodeState:
    """True state of one episode (never shown to the policy)."""

    alpha_goal: float = math.pi
    holder: int | None = 0                      # arm that carries the needle (0 PSM1, 1 PSM2)
    H_e_n: list = field(default_factory=lambda: [None, None])  # seated grasp pose per arm
    clamp_ref: list = field(default_factory=lambda: [None, None])  # needle in EE at the clamp
    clamp_angle: list = field(default_factory=lambda: [math.nan, math.nan])  # grip lost above
    holds: list = field(default_factory=lambda: [False, False])
    slipped: list = field(default_factory=lambda: [False, False])  # wire slipped out, jaw shut
    clearing: list = field(default_factory=lambda: [False, False])  # reopening past that wire
    clearing_jaw: list = field(default_factory=lambda: [0.0, 0.0])  # jaw angle at the last check
    grasp_alpha: list = field(default_factory=lambda: [math.nan, math.nan])
    H_c_n: np.ndarray = field(default_factory=lambda: np.eye(4))  # true needle pose
    grasp_state: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))  # PSM1's grasp
    missed_close: bool = False
    ik_failures: int = 0
    steps: int = 0
    done_reason: str | None = None
    failure_detail: str | None = None           # e.g. which collision
    failed_at: int | None = None                # step of the failure
    success: bool = False

    @property
    def over(self) -> bool:
        """The episode has ended (success or a failure)."""
        return self.success or self.done_reason is not None

    def fail(self, reason: str, detail: str | None = None) -> None:
        """Record the episode's failure (the first one counts)."""
        if self.done_reason is None and not self.success:
            self.done_reason = reason
            self.failure_detail = detail
            self.failed_at = self.steps

    def carry_needle(self, psms: tuple[Psm, ...]) -> None:
        """The needle follows the arm that holds it."""
        if self.holder is not None:
            self.H_c_n = psms[self.holder].H_c_e @ self.H_e_n[self.holder]

    def needle_in(self, psm: Psm) -> np.ndarray:
        """True needle pose relative to ``psm``'s end-effector."""
        return geo.invert_transform(psm.H_c_e) @ self.H_c_n


# ------------------------------------------------------------------------------ reset
@dataclass
class ResetScene:
    """A sampled reset: PSM1's grasp state, the needle pose, PSM1's joints, the goal angle."""

    grasp_state: np.ndarray
    H_c_n: np.ndarray
    H_e1_n: np.ndarray
    alpha_goal: float
    q1: np.ndarray


SCENE_CACHE_SIZE = 256
"""Scenes :meth:`SceneSampler.sample` keeps, the least recently used dropped first (a grid's
worker resets each of its seeds once per cell; 256 scenes take well under a megabyte)."""
SCENE_CACHE: OrderedDict[tuple, tuple[ResetScene, dict]] = OrderedDict()
"""The kept scenes, by everything a draw depends on (:meth:`SceneSampler._cache_key`), with the
generator's state after the draw."""


def _exact(value: Any) -> Any:
    """A hashable copy of a bit generator's state that tells every two states apart (arrays by
    their bytes: an array's repr follows numpy's print options and may elide its middle, as
    it would for MT19937's 624-word key)."""
    if isinstance(value, dict):
        return tuple((k, _exact(v)) for k, v in sorted(value.items()))
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, value.tobytes())
    return value


class SceneSampler:
    """Samples reset scenes (see the module docstring) in batches, cheapest tests first.

    :param layout: the scene layout.
    :param box: the grasp box G PSM1's grasp is drawn from.
    :param camera: the stereo camera (all keypoints must be visible).
    :param needle_radius: needle radius (m).
    :param wire_radius: wire radius (m).
    :param candidates: PSM2's candidate grasps (one must be feasible at the goal).
    """

    _NEUTRAL_Q = np.zeros(6)

    def __init__(self, layout: SceneLayout, box: geo.GraspBox, camera: StereoCamera,
                 needle_radius: float, wire_radius: float, candidates: GraspCandidates,
                 tools: Any = None) -> None:
        self.tools = tools
        self.layout = layout
        self.box = box
        self.camera = camera
        self.needle_radius = needle_radius
        self.wire_radius = wire_radius
        self.candidates = candidates
        self.wire_g, self.wire_n = wire_points(needle_radius)
        self.keypoints_n = geo.needle_points(geo.keypoint_angles(5), needle_radius)

    def sample(self, rng: np.random.Generator, psm1: Psm, psm2: Psm,
               home_q2: np.ndarray) -> ResetScene:
        """A feasible scene; leaves PSM1 at the grasp (jaw 0) and PSM2 at home.

        A pure function of the generator's state and the rig (this sampler's settings, the arms'
        bases and jaws, PSM2's home, the tool model's bases): a scene drawn before from the same
        state on the same rig is taken from :data:`SCENE_CACHE` (and the generator left in the
        state the draw left it in), so the cells of a grid, which reset the same seeds on the
        same rig, search for each scene once.

        :raises RuntimeError: no feasible scene within ``layout.max_reset_tries`` candidates.
        """
        key = self._cache_key(rng, psm1, psm2, home_q2)
        kept = SCENE_CACHE.get(key)
        if kept is None:
            scene = self._draw(rng, psm1, psm2, home_q2)
            SCENE_CACHE[key] = (scene, dict(rng.bit_generator.state))
            while len(SCENE_CACHE) > SCENE_CACHE_SIZE:
                SCENE_CACHE.popitem(last=False)
        else:
            SCENE_CACHE.move_to_end(key)
            scene, rng.bit_generator.state = kept
            psm1.set_state(scene.q1, 0.0)       # as the draw leaves the arms
            psm2.set_state(home_q2, self.layout.psm2_home_jaw)
        return ResetScene(scene.grasp_state.copy(), scene.H_c_n.copy(), scene.H_e1_n.copy(),
                          scene.alpha_goal, scene.q1.copy())

    def _cache_key(self, rng: np.random.Generator, psm1: Psm, psm2: Psm,
                   home_q2: np.ndarray) -> tuple:
        """Everything :meth:`_draw` depends on: the generator's state, the settings, the rig."""
        rig = [psm1.H_c_base, psm2.H_c_base, home_q2]
        if self.tools is not None:
            rig += list(self.tools.bases)
        return (_exact(rng.bit_generator.state), repr(self.layout), repr(self.box),
                repr(self.camera), repr(self.candidates), self.needle_radius, self.wire_radius,
                repr(psm1.jaw_geometry), repr(psm2.jaw_geometry), self.tools is None,
                *(np.asarray(x, dtype=float).tobytes() for x in rig))

    def _draw(self, rng: np.random.Generator, psm1: Psm, psm2: Psm,
              home_q2: np.ndarray) -> ResetScene:
        """The search behind :meth:`sample` (batches of candidate scenes, cheap checks first)."""
        L = self.layout
        center = L.center(self.camera)
        jitter = np.asarray(L.center_jitter)
        min_sep = L.min_goal_separation / self.needle_radius
        lo, hi = self.box.alpha_min + L.goal_margin, self.box.alpha_max - L.goal_margin
        n = L.reset_batch
        for _ in range(L.max_reset_tries // n):
            # a batch of candidate scenes; the cheap vectorised checks first
            s1b = self.box.sample(rng, n)
            tilt_axis = rng.normal(size=(n, 3))
            tilt_axis[:, 2] = 0.0
            tilt_axis /= np.linalg.norm(tilt_axis, axis=1, keepdims=True)
            tilt = rng.uniform(0.0, L.max_tilt, n)
            spin = rng.uniform(-np.pi, np.pi, n)
            offset = rng.uniform(-jitter, jitter, (n, 3))
            alpha_goal_b = rng.uniform(lo, hi, n)
            R = (Rotation.from_rotvec(tilt_axis * tilt[:, None])
                 * Rotation.from_matrix(np.diag([1.0, -1.0, -1.0]))
                 * Rotation.from_rotvec(np.outer(spin, [0.0, 0.0, 1.0]))).as_matrix()
            H_c_nb = geo.make_transform(R, center + offset)
            kp = np.einsum("bij,kj->bki", R, self.keypoints_n) + H_c_nb[:, None, :3, 3]
            ok = self.camera.visible(kp).all(axis=(1, 2))
            ok &= np.abs(alpha_goal_b - s1b[:, 0]) >= min_sep
            if not ok.any():
                continue
            H_n_e1b = geo.state_to_pose(s1b[ok], self.needle_radius)
            for s1, H_c_n, H_n_e1, alpha_goal in zip(s1b[ok], H_c_nb[ok], H_n_e1b,
                                                     alpha_goal_b[ok], strict=True):
                H_c_e1 = H_c_n @ H_n_e1
                res1 = psm1.solve(H_c_e1, q_ref=self._NEUTRAL_Q)  # not the last episode's
                if not res1.success:
                    continue
                psm1.set_state(res1.q, 0.0)
                psm2.set_state(home_q2, L.psm2_home_jaw)
                # PSM1's fingers may touch the wire only at the clamp: shut (jaw 0), they penetrate
                # no wire beyond psm1_clamp_clearance. That decides as the fingers closed onto the
                # clamped point would (2 atan(rho / d), a few degrees; the same 900 of 4000 states
                # of G fail both), where a wire beyond it between them would hold them open and
                # the squeeze would turn the needle off the sampled grasp. (At the angle the
                # fingers rest at, which such a wire sets, almost nothing fails: 1 in 4000.)
                H_e1_n = geo.invert_transform(H_n_e1)
                far = (np.abs(self.wire_g - s1[0]) * self.needle_radius
                       > L.psm1_clamp_clearance)
                wire_e1 = self.wire_n[far] @ H_e1_n[:3, :3].T + H_e1_n[:3, 3]
                if psm1.finger_penetration(wire_e1, self.wire_radius, jaw_angle=0.0).max() > 0:
                    continue
                jaw1 = rest_angle(psm1, self.wire_g, self.wire_n @ H_e1_n[:3, :3].T
                                  + H_e1_n[:3, 3], self.wire_radius)
                if not feasible_psm2_grasps(H_c_n, alpha_goal, self.needle_radius,
                                            self.wire_radius, psm2, H_c_e1, self.candidates,
                                            max_results=1, tools=self.tools, q1=res1.q,
                                            jaw1=jaw1):
                    continue
                return ResetScene(s1, H_c_n, H_e1_n, float(alpha_goal), res1.q)
        raise RuntimeError(f"could not sample a feasible regrasp scene for a "
                           f"{self.needle_radius * 1e3:g} mm needle of "
                           f"{self.wire_radius * 1e3:g} mm wire radius; check the layout, the "
                           f"needle and the wire")


def home_pose(layout: SceneLayout, camera: StereoCamera, H_c_b2: np.ndarray) -> np.ndarray:
    """PSM2's nominal home tool pose: tool tip at ``layout.psm2_home_offset`` from W, jaw axis
    pointing away from the RCM (of the base ``H_c_b2``), level."""
    target = layout.center(camera) + np.asarray(layout.psm2_home_offset)
    y = target - np.asarray(H_c_b2, dtype=float)[:3, 3]
    y /= np.linalg.norm(y)
    x = np.cross(y, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return geo.make_transform(np.column_stack([x, y, np.cross(x, y)]), target)


def home_configuration(layout: SceneLayout, camera: StereoCamera, psm2: Psm,
                       H_c_home: np.ndarray | None = None) -> np.ndarray:
    """PSM2's home joints: at ``H_c_home`` (default: :func:`home_pose` for its base)."""
    H = home_pose(layout, camera, psm2.H_c_base) if H_c_home is None else H_c_home
    res = psm2.solve(H)
    if not res.success:
        raise RuntimeError(f"PSM2 home pose unreachable: {res.reason}")
    return res.q


# ------------------------------------------------------------------------------ the judge
def contact_angle(wire_radius: float, y_contact: float, min_y: float = 1e-4) -> float:
    """Jaw angle at which both fingers touch a wire on the midplane at distance ``y_contact``
    (m, at least ``min_y``) from the pivot: ``2 atan(rho / y)``."""
    return 2.0 * math.atan2(wire_radius, max(y_contact, min_y))


def rest_angle(psm: Psm, wire_g: np.ndarray, wire_e: np.ndarray, wire_radius: float,
               opening: float = JAW_OPEN, min_y: float = 1e-4) -> float:
    """The jaw angle at which the fingers rest on a seated wire (samples ``wire_e`` in the
    end-effector frame): where they first touch the part of the rigid, curved wire between them
    (``max 2 atan((|x_e| + rho) / y_e)``, :func:`wire_in_jaws` at ``opening``), at least the
    contact angle of the clamped point, and at most :data:`JAW_MAX`: the seated wire may push
    the fingers apart, but not past the tool's widest opening."""
    hit = wire_in_jaws(wire_g, wire_e, opening, psm.jaw_geometry.length,
                       psm.jaw_geometry.width, wire_radius)
    if hit is None:
        angle = contact_angle(wire_radius, float(np.min(np.abs(wire_e[:, 1]))), min_y)
    else:
        angle = max(hit.stop_angle, contact_angle(wire_radius, float(hit.point[1]), min_y))
    return min(angle, JAW_MAX)


JAW_SETPOINT_MIN = -math.radians(20.0)
"""Lowest jaw set point (rad): the dVRK's jaw limit. A set point below the angle at which the
fingers rest on the wire is what squeezes it; the zero action keeps the set point."""


@dataclass(frozen=True, kw_only=True)
class JudgeConfig(Config):
    """Every threshold of the grasp judge, with the physical reason for it."""

    goal_tolerance: float = param(
        2.5e-3, positive, "arc (m) between PSM2's clamp and the goal that still counts as a "
                          "success: half a jaw length, where a surgeon would accept the grasp")
    tip_margin: float = param(
        0.5e-3, nonneg, "a wire clamped this close (m) to the finger tips slips out: the "
                        "rounded tips have no grip surface")
    min_clamp_depth: float = param(
        0.5e-3, nonneg, "a wire clamped this close (m) to the jaw pivot slips out: the hinge "
                        "has no grip surface")
    max_seat_rotation: float = param(
        math.radians(30.0), positive,
        "largest turn (rad) of the wire that squeezing it onto the jaw's midplane may need: a "
        "wire more oblique to the fingers than this is pushed out rather than seated")
    max_drift_pos: float = param(
        1.5e-3, positive, "relative motion (m) of an arm against the needle that its clamp "
                          "survives while the other arm still holds the needle")
    max_drift_rot: float = param(
        0.2, positive, "relative rotation (rad) of an arm against the needle that its clamp "
                       "survives while the other arm still holds the needle")
    penetration_tol: float = param(
        0.05e-3, nonneg, "depth (m) a finger may graze the wire without it being a collision")
    tool_contact_tol: float = param(
        0.0, nonneg, "distance (m) between the two tools' collision shapes below which they "
                     "touch (a tool-tool collision)")
    unreachable_fraction: float = param(
        0.2, nonneg, "an episode whose PSM2 motion failed IK in more than this fraction of its "
                     "steps ends as 'unreachable'")
    min_contact_y: float = param(
        1e-4, positive, "smallest pivot distance (m) used for the contact angle of a clamp")


@dataclass
class Clamp:
    """What a closing jaw does to the wire it reaches: the clamped needle angle, the seated
    needle pose relative to the end-effector, the jaw angle on the wire, whether it holds, and
    why not."""

    g: float
    H_e_n: np.ndarray
    jaw_angle: float
    seat_rotation: float
    holds: bool
    reason: str = ""


class GraspJudge:
    """Jaws, clamps, collisions and the episode's outcome on the true state.

    Jaw model: each arm has a jaw *set point* (the controller's target angle, in
    ``[JAW_SETPOINT_MIN, JAW_MAX]``), which the jaw command moves (see
    :func:`regrasp_env.actions.jaw_rate`). The fingers go to the set point (at most closed, 0)
    unless the wire stops them: a closing jaw reaches the wire at the first-contact angle and
    clamps it (:meth:`clamp`), the fingers resting on the seated wire; a clamping jaw holds while
    its set point stays below the angle at which the fingers first met the wire, and lets go when
    the set point opens past it.

    :param config: the thresholds.
    :param needle_radius: needle radius (m).
    :param wire_radius: wire radius (m).
    """

    def __init__(self, config: JudgeConfig, needle_radius: float, wire_radius: float) -> None:
        self.config = config
        self.needle_radius = needle_radius
        self.wire_radius = wire_radius
        self.wire_g, self.wire_n = wire_points(needle_radius)

    def contact_angle(self, y_contact: float) -> float:
        """Jaw angle at which both fingers touch a wire on the midplane at distance
        ``y_contact`` from the pivot: ``2 atan(rho / y)``."""
        return contact_angle(self.wire_radius, y_contact, self.config.min_contact_y)

    def rest_angle(self, psm: Psm, H_e_n: np.ndarray, opening: float = JAW_OPEN) -> float:
        """The jaw angle at which ``psm``'s fingers rest on the seated wire of a needle at
        ``H_e_n`` (see :func:`rest_angle`)."""
        return rest_angle(psm, self.wire_g, self.wire_in_ee(H_e_n), self.wire_radius, opening,
                          self.config.min_contact_y)

    def wire_in_ee(self, H_e_n: np.ndarray) -> np.ndarray:
        """The wire centreline samples in an end-effector frame ``(M, 3)``."""
        return self.wire_n @ H_e_n[:3, :3].T + H_e_n[:3, 3]

    def _contact(self, psm: Psm, H_e_n: np.ndarray) -> JawContact | None:
        return wire_in_jaws(self.wire_g, self.wire_in_ee(H_e_n), psm.jaw,
                            psm.jaw_geometry.length, psm.jaw_geometry.width, self.wire_radius)

    # ------------------------------------------------------------------------ clamping
    def clamp(self, psm: Psm, H_e_n: np.ndarray, hit: JawContact) -> Clamp:
        """The fingers squeeze the clamped segment onto their midplane: the needle moves along
        the closing direction ``x_e`` until the clamped point lies on the midplane, and turns
        about that point until its tangent lies in the midplane; the point keeps its place along
        (``y_e``) and across (``z_e``) the finger. The clamp cannot hold (the wire slips out)
        when that point is within ``tip_margin`` of the finger tips or ``min_clamp_depth`` of the
        pivot, or when seating needs a turn larger than ``max_seat_rotation``."""
        cfg = self.config
        c = np.asarray(hit.point, dtype=float)
        t = H_e_n[:3, :3] @ geo.needle_tangents(hit.g)
        t = t / np.linalg.norm(t)
        tx = float(np.clip(t[0], -1.0, 1.0))
        seat = math.asin(abs(tx))                    # angle between the tangent and the midplane
        target = c.copy()
        target[0] = 0.0
        R = np.eye(3)
        if abs(tx) > 1e-12:
            t_new = t.copy()
            t_new[0] = 0.0
            t_new /= np.linalg.norm(t_new)
            axis = np.cross(t, t_new)
            R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * seat).as_matrix()
        seated = np.eye(4)
        seated[:3, :3] = R @ H_e_n[:3, :3]
        seated[:3, 3] = R @ (H_e_n[:3, 3] - c) + target
        y_c = float(c[1])
        jaw = self.rest_angle(psm, seated, opening=psm.jaw)
        reason = ""
        if y_c > psm.jaw_geometry.length - cfg.tip_margin:
            reason = "tip"
        elif y_c < cfg.min_clamp_depth:
            reason = "pivot"
        elif seat > cfg.max_seat_rotation:
            reason = "oblique"
        return Clamp(float(hit.g), seated, jaw, seat, not reason, reason)

    def jaw_step(self, st: EpisodeState, psms: tuple[Psm, ...], k: int, rate: float) -> None:
        """Move arm ``k``'s jaw set point by ``rate`` (rad) and the fingers after it; judge what
        that does to the needle: clamps, slips, releases, handovers, drops."""
        if st.over:
            return
        psm = psms[k]
        psm.jaw_setpoint = min(max(psm.jaw_setpoint + rate, JAW_SETPOINT_MIN), JAW_MAX)
        target = max(psm.jaw_setpoint, 0.0)
        if st.holds[k]:
            if psm.jaw_setpoint < st.clamp_angle[k]:
                return  # the fingers rest on the wire and squeeze it
            self._release(st, psms, k)
            psm.jaw = target
            return
        if target >= psm.jaw:                        # opening (or holding still)
            if st.slipped[k] and target > 0.0:
                st.slipped[k] = False                # the jaw opened again: it may retry,
                st.clearing[k] = True                # its fingers passing the wire pushed aside
                st.clearing_jaw[k] = psm.jaw
            psm.jaw = target
            return
        hit = None
        if st.holder is not None and not st.slipped[k]:
            H_e_n = st.needle_in(psm)
            hit = self._contact(psm, H_e_n)
        if hit is None or target > hit.stop_angle:
            if target == 0.0 and psm.jaw > 0.0 and k == 1:
                st.missed_close = True               # shut on nothing
            psm.jaw = target
            return
        clamp = self.clamp(psm, H_e_n, hit)
        if not clamp.holds:
            st.slipped[k] = True                     # the wire slips out; the jaw closes through
            if k == 1:
                st.missed_close = True
            psm.jaw = target
            return
        st.holds[k] = True
        st.slipped[k] = st.clearing[k] = False
        st.grasp_alpha[k] = clamp.g
        st.H_e_n[k] = clamp.H_e_n
        st.clamp_ref[k] = H_e_n.copy()
        # the grip holds while the set point stays below the angle at which the fingers first
        # met the wire (they rest, seated, at the smaller clamp.jaw_angle), at most the widest
        # set point: a wire met at the edge of a fully open jaw (first contact wider than the
        # tool opens) is let go when the jaw opens fully again
        st.clamp_angle[k] = min(max(hit.stop_angle, clamp.jaw_angle), JAW_MAX)
        psm.jaw = clamp.jaw_angle
        if st.holder is None:
            st.holder = k

    def _release(self, st: EpisodeState, psms: tuple[Psm, ...], k: int) -> None:
        st.holds[k] = False
        if st.holder != k:
            return
        other = 1 - k
        if st.holds[other]:
            st.holder = other
            st.carry_needle(psms)                    # the needle settles in the other's seat
            if k == 0:
                arc = abs(st.grasp_alpha[1] - st.alpha_goal) * self.needle_radius
                if arc <= self.config.goal_tolerance:
                    st.success = True
                else:
                    st.fail("missed")
        else:
            st.holder = None
            st.fail("dropped")

    def check_second_grasp_drift(self, st: EpisodeState, psms: tuple[Psm, ...]) -> None:
        """While both arms hold, the second clamp slips off if its arm moves relative to the
        needle (held by the first) after clamping."""
        if not (st.holds[0] and st.holds[1]) or st.holder is None:
            return
        k = 1 - st.holder
        now = st.needle_in(psms[k])
        ref = st.clamp_ref[k]
        dp = np.linalg.norm(now[:3, 3] - ref[:3, 3])
        dr = geo.rotation_angle(now[:3, :3], ref[:3, :3])
        if dp > self.config.max_drift_pos or dr > self.config.max_drift_rot:
            st.holds[k] = False
            if k == 1:
                st.missed_close = True

    def check_collision(self, st: EpisodeState, psms: tuple[Psm, ...]) -> None:
        """Fingers of an arm that does not hold the needle penetrating the wire end the
        episode (wire between closing fingers is clamped, not penetrated; wire that slipped out
        of shut fingers is pushed aside, and stays so while they reopen, until they have
        stopped opening and are clear of it: the wire springs back to where the other arm holds
        it, and the opening fingers push it aside again as the closing ones did)."""
        if st.over or st.holder is None:
            return
        for k in range(len(psms)):
            if st.holds[k] or k == st.holder:
                continue
            psm = psms[k]
            H_e_n = st.needle_in(psm)
            wire_e = self.wire_in_ee(H_e_n)
            depth = psm.finger_penetration(wire_e, self.wire_radius,
                                           tol=self.config.penetration_tol)
            if st.clearing[k]:           # done once the fingers stopped opening, clear of it
                opening = psm.jaw > st.clearing_jaw[k]
                st.clearing_jaw[k] = psm.jaw
                if depth.max() <= 0.0 and not opening:
                    st.clearing[k] = False
            if depth.max() <= 0.0:
                continue
            if st.slipped[k] or st.clearing[k]:   # pushed aside by the shutting fingers
                depth = depth[~self._in_jaw_rectangle(psm, wire_e)]
            else:
                hit = self._contact(psm, H_e_n)
                if hit is not None:
                    depth = depth[~hit.between]
            if depth.size and depth.max() > 0.0:
                st.fail("collision", f"psm{k + 1} finger in the wire")

    def _in_jaw_rectangle(self, psm: Psm, wire_e: np.ndarray) -> np.ndarray:
        g, rho = psm.jaw_geometry, self.wire_radius
        return ((wire_e[:, 1] > 0.0) & (wire_e[:, 1] <= g.length + rho)
                & (np.abs(wire_e[:, 2]) <= 0.5 * g.width + rho))

    def classify_end(self, st: EpisodeState) -> str:
        """The failure reason of an episode that reached its length without ending."""
        if st.ik_failures > self.config.unreachable_fraction * st.steps:
            return "unreachable"
        if st.missed_close or st.holds[1]:
            return "missed"
        return "timeout"
