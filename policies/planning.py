"""Grasp planning for PSM2 from what a policy may know: the public component that the scripted
planner and the learned policy's inputs compose.

Everything here reads the policy-facing observation only (decoded with
:func:`regrasp_env.observation.decode_dict`): exact joints, detected end-effector poses, the
tracker's needle estimate relative to PSM1 and the desired goal; never the true needle pose.

* :meth:`GraspPlanner.goal_angle`: the goal needle angle ``alpha_goal``, from the desired goal
  point and the estimate (so that a relabelled goal is planned for consistently);
* :meth:`GraspPlanner.needle_estimate`: the estimated needle pose relative to PSM1, or the prior
  (the grasp at the centre of G) when no tracker filled the estimate;
* :meth:`GraspPlanner.arms_relative`: PSM2's pose in PSM1's end-effector frame, from this
  frame's detections or (``smoothing="kinematic"``) through the running estimate of the arms'
  fixed bases (:class:`policies.base.ArmsRelativeFilter`);
* :meth:`GraspPlanner.plan`: a PSM2 grasp at the goal point
  (:func:`regrasp_env.task.feasible_psm2_grasps`: reachable, collision-free approach, clear of
  PSM1's jaws, least rotation from where PSM2 is), as ``H_n_e``;
* :meth:`GraspPlanner.servo`: PSM2's ego-centric action entries toward the grasp (or a
  pre-grasp backed off along the jaw axis), saturated at one step, and whether it has converged;
* :func:`approach_angles`: the spherical angles ``(theta, phi)`` of a planned grasp (paper
  Sec. II-B).
"""

from __future__ import annotations

import math

import numpy as np

from policies.base import ArmsRelativeFilter, check_smoothing
from regrasp_env import actions as act
from regrasp_env import config as C
from regrasp_env import geometry as geo
from regrasp_env import kinematics as kin
from regrasp_env import observation as ob
from regrasp_env.env import NEEDLE_RADIUS_RANGE, WIRE_RADIUS_MAX
from regrasp_env.psm import Psm
from regrasp_env.scene import ToolModel
from regrasp_env.task import GraspCandidates, PlanCache, converged, feasible_psm2_grasps

AVOID_PENALTY = 4.0 * math.pi
"""Added to the ranking cost (a rotation, at most pi) of a candidate to avoid: it comes after
every other candidate."""
Decoded = dict[str, np.ndarray]
"""An observation dict split into named entries (:func:`regrasp_env.observation.decode_dict`)."""


class GraspPlanner:
    """PSM2's grasp at the goal and the servo onto it (see the module docstring).

    :param needle_radius: needle radius (m), as the environment's.
    :param wire_radius: wire radius (m).
    :param box: the grasp box G (for the prior pose).
    :param candidates: PSM2's candidate grasps.
    :param pos_tol: servo convergence tolerance (m).
    :param rot_tol: servo convergence tolerance (rad).
    :param smoothing: ``"none"`` (raw detections each step) or ``"kinematic"``.
    :param tool_clearance: check PSM2's approach against PSM1's tool (its collision shapes).
    """

    def __init__(self, needle_radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                 wire_radius: float = geo.WIRE_RADIUS, box: geo.GraspBox | None = None,
                 candidates: GraspCandidates | None = None, pos_tol: float = 0.15e-3,
                 rot_tol: float = 0.01, smoothing: str = "none",
                 tool_clearance: bool = True) -> None:
        self.needle_radius = C.in_range(*NEEDLE_RADIUS_RANGE)("needle_radius (m)", needle_radius)
        self.wire_radius = C.in_range(0.0, WIRE_RADIUS_MAX)("wire_radius (m)", wire_radius)
        if self.wire_radius <= 0.0:
            raise C.ConfigError(f"wire_radius (m) must be positive, got {wire_radius!r}")
        if box is not None and not isinstance(box, geo.GraspBox):
            raise TypeError(f"box must be a regrasp_env.geometry.GraspBox, got "
                            f"{type(box).__name__}")
        if candidates is not None and not isinstance(candidates, GraspCandidates):
            raise TypeError(f"candidates must be a regrasp_env.task.GraspCandidates, got "
                            f"{type(candidates).__name__}")
        self.box = box or geo.DEFAULT_BOX
        self.candidates = candidates or GraspCandidates()
        self.pos_tol = pos_tol
        self.rot_tol = rot_tol
        self.smoothing = check_smoothing(smoothing)
        self._prior = self.box.centre_needle_pose(self.needle_radius)
        self._filter = ArmsRelativeFilter()
        self.tool_clearance = bool(tool_clearance)
        self._tools: ToolModel | None = None
        self._cache = PlanCache()     # one scene's candidate checks, across margins and jaws

    def reset(self) -> None:
        """Start a new episode (forgets the kinematic filter's history)."""
        self._filter.reset()

    # ------------------------------------------------------------------------ reading
    def goal_angle(self, o: Decoded) -> float:
        """The goal needle angle ``alpha_goal`` (rad, in the window around pi): where the
        desired goal point lies on the needle as estimated."""
        return ob.goal_angle(o["desired_goal"], self.needle_estimate(o))

    def needle_estimate(self, o: Decoded) -> np.ndarray:
        """The estimated needle pose relative to PSM1 ``H_e1_n``, or the prior pose (the grasp at
        the centre of G) when the estimate block is not valid."""
        if o["est_valid"][0] > 0.5:
            return ob.pose_from(o["est_pos"], o["est_rot"])
        return self._prior

    def arms_relative(self, o: Decoded) -> np.ndarray:
        """PSM2's pose in PSM1's end-effector frame: from this frame's detections, or (kinematic
        smoothing) through the running estimate of the arms' bases. Call once per step."""
        if self.smoothing == "none":
            return ob.pose_from(o["ee2_in_ee1_pos"], o["ee2_in_ee1_rot"])
        return self._filter(o)

    # ------------------------------------------------------------------------ planning
    def plan(self, o: Decoded, H_e1_n: np.ndarray | None = None, wire_margin: float = 0.0,
             tool_margin: float = 0.0, capture_jaw: float | None = None,
             candidates: GraspCandidates | None = None,
             avoid_axes: np.ndarray | None = None,
             avoid_cone: float = 0.0) -> np.ndarray | None:
        """A feasible PSM2 grasp ``H_n_e`` at the goal point from the estimate (or ``H_e1_n``),
        or ``None``: reachable, its approach clear of the wire (grown by ``wire_margin``) and
        (with ``tool_clearance``) of PSM1's tool by the candidates' ``min_tool_clearance`` plus
        ``tool_margin``, checked on the robot's own collision model at the arms' bases as
        detected; with ``capture_jaw`` (rad), for a jaw that opens to it on the last leg and
        closes from it (the candidates' own ``capture_jaw`` otherwise); ``candidates``: another
        candidate set than the planner's own. ``avoid_axes`` (k, 3): PSM2 jaw axes in the needle
        frame to stay away from; candidates whose axis lies within ``avoid_cone`` (rad) of one
        come after all others (:data:`AVOID_PENALTY`)."""
        if H_e1_n is None:
            H_e1_n = self.needle_estimate(o)
        H_c_e1 = ob.pose_from(o["ee1_pos"], o["ee1_rot"])
        H_c_e2 = ob.pose_from(o["ee2_pos"], o["ee2_rot"])
        q1 = np.asarray(o["q1"], dtype=float)
        q2 = np.asarray(o["q2"], dtype=float)
        H_c_b2 = H_c_e2 @ geo.invert_transform(kin.fk(q2))  # bases as detected
        psm2 = Psm("psm2", H_c_b2)
        psm2.set_state(q2, float(o["jaw2"][0]))
        tools = None
        if self.tool_clearance:
            if self._tools is None:
                self._tools = ToolModel((np.eye(4), np.eye(4)))
            self._tools.set_bases(H_c_e1 @ geo.invert_transform(kin.fk(q1)), H_c_b2)
            tools = self._tools
        cands = self.candidates if candidates is None else candidates
        if tool_margin:
            cands = cands.replace(min_tool_clearance=cands.min_tool_clearance + tool_margin)
        if capture_jaw is not None:
            cands = cands.replace(capture_jaw=capture_jaw)
        alpha = self.goal_angle(o)
        bias = None
        if avoid_axes is not None and len(avoid_axes):
            axes = geo.params_to_pose(cands.params(alpha), self.needle_radius)[:, :3, 1]
            near = (axes @ np.asarray(avoid_axes, dtype=float).T).max(axis=1) \
                > math.cos(avoid_cone)
            bias = np.where(near, AVOID_PENALTY, 0.0)
        found = feasible_psm2_grasps(H_c_e1 @ H_e1_n, alpha,
                                     self.needle_radius, self.wire_radius, psm2, H_c_e1, cands,
                                     max_results=1, tools=tools, q1=q1,
                                     jaw1=float(o["jaw1"][0]), wire_margin=wire_margin,
                                     cache=self._cache, rank_bias=bias)
        return found[0].H_n_e if found else None

    def servo(self, o: Decoded, grasp_H_n_e: np.ndarray, back: float,
              H_e1_e2: np.ndarray, H_e1_n: np.ndarray | None = None
              ) -> tuple[np.ndarray, bool]:
        """PSM2's 6 motion entries toward the grasp ``grasp_H_n_e`` backed off by ``back`` (m)
        along its jaw axis, saturated at one step, and whether it has converged (within
        ``pos_tol`` / ``rot_tol``). The target is ``H_e1_n grasp_H_n_e`` in PSM1's detected
        frame (the estimate, unless ``H_e1_n`` is given); the error is taken in PSM2's own frame
        (the action frame)."""
        if H_e1_n is None:
            H_e1_n = self.needle_estimate(o)
        target = H_e1_n @ grasp_H_n_e
        if back:
            target = target.copy()
            target[:3, 3] -= back * target[:3, 1]
        err = geo.invert_transform(H_e1_e2) @ target
        return act.step_toward(err), converged(err, self.pos_tol, self.rot_tol)


def approach_angles(grasp_H_n_e: np.ndarray, alpha: float, radius: float) -> tuple[float, float]:
    """Spherical angles ``(theta, phi)`` of a grasp's pivot about its needle point ``p(alpha)``
    (``b_e - g = d [sin phi cos theta, sin phi sin theta, cos phi]``, paper Sec. II-B)."""
    v = grasp_H_n_e[:3, 3] - geo.needle_points(alpha, radius)
    v = v / np.linalg.norm(v)
    return math.atan2(v[1], v[0]), math.acos(float(np.clip(v[2], -1.0, 1.0)))


def clamped_angle(H_e1_n: np.ndarray, H_e1_e2: np.ndarray, radius: float,
                  jaw_length: float) -> tuple[float, float]:
    """Where the (estimated) needle meets PSM2's jaw: the needle angle of the needle point
    nearest PSM2's jaw axis within the jaw (``0 < y <= jaw_length``), and that point's distance
    from the axis (m; ``inf`` if no part of the needle is alongside the jaw). This is the point
    closing fingers clamp (:func:`regrasp_env.task.wire_in_jaws`)."""
    g = np.linspace(0.5 * math.pi, 1.5 * math.pi, 721)
    H = geo.invert_transform(H_e1_e2) @ H_e1_n
    p = geo.needle_points(g, radius) @ H[:3, :3].T + H[:3, 3]
    inside = (p[:, 1] > 0.0) & (p[:, 1] <= jaw_length)
    if not inside.any():
        return math.nan, math.inf
    d = np.hypot(p[:, 0], p[:, 2])
    d[~inside] = np.inf
    k = int(np.argmin(d))
    return float(g[k]), float(d[k])
