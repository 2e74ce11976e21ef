"""Scripted regrasp planner: a closed-loop state machine on the policy-facing observation.

It reads only what a policy may know (exact joints, detected end-effector poses, the needle
estimate, the goal angle) and never the true needle pose:

1. ``plan``: hold still until the tracker's spread has settled, then, from the estimated needle
   pose, pick a PSM2 grasp at the goal point
   (:func:`regrasp_env.task.feasible_psm2_grasps`: reachable, collision-free approach, clear of
   PSM1's jaws, least rotation from where PSM2 is).
2. ``approach_far`` then ``approach``: servo PSM2 to a far (15 mm) and a near (6 mm) pre-grasp
   pose back along its jaw axis, jaws open (the line between them is checked collision-free).
   PSM1 holds still: it already presents the needle in the shared workspace.
3. ``insert``: slide along the jaw axis onto the goal point.
4. ``close``: close PSM2's jaws until they rest on the wire.
5. ``release``: open PSM1's jaws; the environment ends the episode when the needle has passed.
   If PSM2's jaws shut on nothing, it re-opens and re-approaches (``max_retries``), then holds
   the needle rather than drop it.

Servoing is re-evaluated every step from the newest estimate (closed loop): the target is
``H_e1_n_est H_n_e2*`` in PSM1's detected frame, the error is taken in PSM2's own frame (the
environment's ego-centric action frame) and saturated at one step.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from policies.base import ArmsRelativeFilter, Policy, check_smoothing
from regrasp_env import geometry as geo
from regrasp_env import kinematics as kin
from regrasp_env import observation as ob
from regrasp_env.actions import MAX_STEP_M, MAX_STEP_RAD
from regrasp_env.psm import Psm
from regrasp_env.task import GraspCandidates, feasible_psm2_grasps

PHASES = ("plan", "approach_far", "approach", "insert", "close", "release", "hold")


class ScriptedPlanner(Policy):
    """Closed-loop handover planner. ``env`` is used once for constants (needle radius, wire
    radius, box), never for the state.

    :param pos_tol: servo convergence tolerance (m).
    :param rot_tol: servo convergence tolerance (rad).
    :param phase_budget: steps after which ``approach_far``, ``approach`` and ``insert`` end even
        if the servo has not converged: with noisy end-effector detections (white noise each
        step, the paper's setting) the servo error never falls below the noise, so the planner
        commits to the last target, as a policy acting on raw detections would.
    :param max_retries: how often to re-open and re-approach after PSM2's jaws shut on nothing.
    :param settle_std: plan once the tracker's position spread is below this (m) ...
    :param max_settle_steps: ... or after this many steps of holding still.
    :param smoothing: ``"none"`` (default, the paper's setting: every step acts on the raw
        detections) or ``"kinematic"``: the pose of PSM2's base relative to PSM1's base is
        constant, and each step's detections give a sample of it through the exact joint
        kinematics (:class:`policies.base.ArmsRelativeFilter`); their running mean replaces the
        single-frame relative pose of the arms.
    """

    name = "scripted"

    def __init__(self, needle_radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                 wire_radius: float = 0.2e-3, box: geo.GraspBox | None = None,
                 pos_tol: float = 0.15e-3, rot_tol: float = 0.01,
                 candidates: GraspCandidates | None = None,
                 phase_budget: tuple[int, int, int] = (40, 15, 12), max_retries: int = 1,
                 settle_std: float = 1.0e-3, max_settle_steps: int = 15,
                 smoothing: str = "none") -> None:
        self.needle_radius = needle_radius
        self.wire_radius = wire_radius
        self.box = box or geo.DEFAULT_BOX
        self.pos_tol = pos_tol
        self.rot_tol = rot_tol
        self.cands = candidates or GraspCandidates()
        self.phase_budget = dict(zip(("approach_far", "approach", "insert"), phase_budget,
                                     strict=True))
        self.max_retries = max_retries
        self.settle_std = settle_std
        self.max_settle_steps = max_settle_steps
        self.smoothing = check_smoothing(smoothing)
        self._filter = ArmsRelativeFilter()
        self.reset()

    @classmethod
    def for_env(cls, env, **kwargs) -> ScriptedPlanner:
        u = env.unwrapped
        return cls(u.needle_radius, u.wire_radius, u.box, **kwargs)

    def reset(self) -> None:
        self.phase = "plan"
        self.phase_steps = 0
        self.retries = 0
        self.settle_steps = 0
        self._filter.reset()
        self.grasp_H_n_e: np.ndarray | None = None
        self.close_steps = 0
        self.last_jaw2 = math.nan

    # --------------------------------------------------------------------------- helpers
    def _estimate(self, o: dict[str, np.ndarray]) -> np.ndarray:
        if o["est_valid"][0] > 0.5:
            return ob.pose_from(o["est_pos"], o["est_rot"])
        centre = 0.5 * (self.box.s_min + self.box.s_max)  # prior: the centre of G
        return geo.invert_transform(geo.state_to_pose(centre, self.needle_radius))

    def _alpha_goal(self, o) -> float:
        c, s = o["goal_cos_sin"]
        return float(geo.wrap_to_window(math.atan2(s, c), math.pi))

    def _plan(self, o) -> bool:
        H_e1_n = self._estimate(o)
        H_c_e1 = ob.pose_from(o["ee1_pos"], o["ee1_rot"])
        H_c_e2 = ob.pose_from(o["ee2_pos"], o["ee2_rot"])
        q2 = np.asarray(o["q2"], dtype=float)
        psm2 = Psm("psm2", H_c_e2 @ geo.invert_transform(kin.fk(q2)))  # base as detected
        psm2.set_state(q2, float(o["jaw2"][0]))
        found = feasible_psm2_grasps(H_c_e1 @ H_e1_n, self._alpha_goal(o), self.needle_radius,
                                     self.wire_radius, psm2, H_c_e1, self.cands, max_results=1)
        if not found:
            return False
        self.grasp_H_n_e = found[0].H_n_e
        return True

    def _arms_relative(self, o) -> np.ndarray:
        """PSM2's pose in PSM1's end-effector frame: from this frame's detections, or (kinematic
        smoothing) through the running estimate of the arms' bases."""
        if self.smoothing == "none":
            return ob.pose_from(o["ee2_in_ee1_pos"], o["ee2_in_ee1_rot"])
        return self._filter(o)

    def _servo(self, o, back: float, H_e1_e2: np.ndarray) -> tuple[np.ndarray, bool]:
        """Ego-centric PSM2 action toward the (pre-)grasp; and whether it has converged."""
        H_e1_n = self._estimate(o)
        target = H_e1_n @ self.grasp_H_n_e
        if back:
            target = target.copy()
            target[:3, 3] -= back * target[:3, 1]
        err = geo.invert_transform(H_e1_e2) @ target
        dp = err[:3, 3]
        dr = Rotation.from_matrix(err[:3, :3]).as_rotvec()
        done = np.linalg.norm(dp) < self.pos_tol and np.linalg.norm(dr) < self.rot_tol
        u = np.concatenate([dp / MAX_STEP_M, dr / MAX_STEP_RAD])
        scale = max(1.0, np.abs(u[:3]).max(), np.abs(u[3:]).max())
        return u / scale, bool(done)

    # ------------------------------------------------------------------------------- act
    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        o = ob.decode(np.asarray(observation["observation"], dtype=float))
        H_e1_e2 = self._arms_relative(o)
        a = np.zeros(14)
        a[6] = -1.0   # PSM1 keeps its jaw closed
        a[13] = 1.0   # PSM2 open
        if self.phase == "plan":
            # hold still until the tracker has settled (or for at most max_settle_steps)
            valid = o["est_valid"][0] > 0.5
            if self.settle_steps < self.max_settle_steps and (
                    not valid or o["est_pos_std"][0] > self.settle_std):
                self.settle_steps += 1
                return a.astype(np.float32)
            if not self._plan(o):
                return a.astype(np.float32)  # nothing reachable: hold still
            self.phase = "approach_far"
        for phase, back, nxt in (("approach_far", self.cands.far, "approach"),
                                 ("approach", self.cands.approach, "insert"),
                                 ("insert", 0.0, "close")):
            if self.phase == phase:
                u, done = self._servo(o, back, H_e1_e2)
                a[7:13] = u
                self.phase_steps += 1
                if done or self.phase_steps >= self.phase_budget[phase]:
                    self.phase, self.phase_steps = nxt, 0
                return a.astype(np.float32)
        if self.phase == "close":
            a[13] = -1.0
            jaw2 = float(o["jaw2"][0])
            self.close_steps += 1
            if abs(jaw2 - self.last_jaw2) < 1e-9:  # the jaw has stopped (on the wire or shut)
                if jaw2 <= 1e-9 and self.retries < self.max_retries:
                    # shut on nothing: open again and re-approach from the near pre-grasp
                    self.retries += 1
                    self.phase, self.phase_steps, self.last_jaw2 = "approach", 0, math.nan
                    a[13] = 1.0
                    return a.astype(np.float32)
                self.phase = "release" if jaw2 > 1e-9 else "hold"
            self.last_jaw2 = jaw2
            return a.astype(np.float32)
        if self.phase == "hold":  # nothing in PSM2's jaws: never drop the needle
            a[13] = -1.0
            return a.astype(np.float32)
        # release
        a[13] = -1.0
        a[6] = 1.0
        return a.astype(np.float32)
