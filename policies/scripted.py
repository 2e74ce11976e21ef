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

from policies.base import Policy
from policies.planning import GraspPlanner
from regrasp_env import actions as act
from regrasp_env import geometry as geo
from regrasp_env import observation as ob
from regrasp_env.task import GraspCandidates

PHASES = ("plan", "approach_far", "approach", "insert", "close", "release", "hold")
SETTLE_STD = 1.0e-3
"""Plan once the tracker's position spread is below this (m) ..."""
MAX_SETTLE_STEPS = 15
"""... or after this many steps of holding still."""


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

    The grasp planning, the goal angle, the estimate (or prior) and the servo are the public
    :class:`policies.planning.GraspPlanner` (:attr:`planning`).
    """

    name = "scripted"

    def __init__(self, needle_radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                 wire_radius: float = geo.WIRE_RADIUS, box: geo.GraspBox | None = None,
                 pos_tol: float = 0.15e-3, rot_tol: float = 0.01,
                 candidates: GraspCandidates | None = None,
                 phase_budget: tuple[int, int, int] = (40, 15, 12), max_retries: int = 1,
                 settle_std: float = SETTLE_STD, max_settle_steps: int = MAX_SETTLE_STEPS,
                 smoothing: str = "none") -> None:
        self.planning = GraspPlanner(needle_radius, wire_radius, box, candidates, pos_tol,
                                     rot_tol, smoothing)
        self.phase_budget = dict(zip(("approach_far", "approach", "insert"), phase_budget,
                                     strict=True))
        self.max_retries = max_retries
        self.settle_std = settle_std
        self.max_settle_steps = max_settle_steps
        self.reset()

    @classmethod
    def for_env(cls, env, **kwargs) -> ScriptedPlanner:
        u = env.unwrapped
        return cls(u.needle_radius, u.wire_radius, u.box, **kwargs)

    @property
    def needle_radius(self) -> float:
        return self.planning.needle_radius

    @property
    def cands(self) -> GraspCandidates:
        return self.planning.candidates

    def reset(self) -> None:
        self.phase = "plan"
        self.phase_steps = 0
        self.retries = 0
        self.settle_steps = 0
        self.planning.reset()
        self.grasp_H_n_e: np.ndarray | None = None
        self.close_steps = 0
        self.last_jaw2 = math.nan

    # ------------------------------------------------------------------------------- act
    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        o = ob.decode_dict(observation)
        P = self.planning
        H_e1_e2 = P.arms_relative(o)
        a = act.make(jaw1=act.CLOSE, jaw2=act.OPEN)  # PSM1 keeps its jaw closed, PSM2 open
        jaw1, jaw2 = act.jaw(act.PSM1), act.jaw(act.PSM2)
        if self.phase == "plan":
            # hold still until the tracker has settled (or for at most max_settle_steps)
            valid = o["est_valid"][0] > 0.5
            if self.settle_steps < self.max_settle_steps and (
                    not valid or o["est_pos_std"][0] > self.settle_std):
                self.settle_steps += 1
                return a
            self.grasp_H_n_e = P.plan(o)
            if self.grasp_H_n_e is None:
                return a  # nothing reachable: hold still
            self.phase = "approach_far"
        cands = P.candidates
        for phase, back, nxt in (("approach_far", cands.far, "approach"),
                                 ("approach", cands.approach, "insert"),
                                 ("insert", 0.0, "close")):
            if self.phase == phase:
                assert self.grasp_H_n_e is not None
                u, done = P.servo(o, self.grasp_H_n_e, back, H_e1_e2)
                a[act.motion(act.PSM2)] = u
                self.phase_steps += 1
                if done or self.phase_steps >= self.phase_budget[phase]:
                    self.phase, self.phase_steps = nxt, 0
                return a
        if self.phase == "close":
            a[jaw2] = act.CLOSE
            jaw_angle = float(o["jaw2"][0])
            self.close_steps += 1
            if abs(jaw_angle - self.last_jaw2) < 1e-9:  # the jaw has stopped (wire or shut)
                if jaw_angle <= 1e-9 and self.retries < self.max_retries:
                    # shut on nothing: open again and re-approach from the near pre-grasp
                    self.retries += 1
                    self.phase, self.phase_steps, self.last_jaw2 = "approach", 0, math.nan
                    a[jaw2] = act.OPEN
                    return a
                self.phase = "release" if jaw_angle > 1e-9 else "hold"
            self.last_jaw2 = jaw_angle
            return a
        if self.phase == "hold":  # nothing in PSM2's jaws: never drop the needle
            a[jaw2] = act.CLOSE
            return a
        # release
        a[jaw2] = act.CLOSE
        a[jaw1] = act.OPEN
        return a
