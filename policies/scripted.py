"""Scripted regrasp planner: a closed-loop state machine on the policy-facing observation.

It reads only what a policy may know (exact joints and jaw angles, detected end-effector poses,
the needle estimate, the desired goal, the sensor-noise levels it is told about) and never the
true needle pose. Every step it first updates its two pieces of memory: the arms' relative pose
through the kinematic filter of the detections (``smoothing="kinematic"``, the default; the raw
single-frame pose is the option ``"none"``) and an average of the tracker's estimates: with noisy
raw EE detections the mean of the episode's estimates (:data:`ESTIMATE_MEMORY`), with the
kinematic filter's or without EE noise a moving average (``estimate_smoothing``;
:data:`ESTIMATE_MEANS`). Then, by phase:

1. ``settle``: unless told the EE detections are too noisy for it (``sweep="auto"``:
   :data:`SWEEP_MAX_EE_FRACTION`), first sweep the needle: PSM1's wrist pitches by
   ``sweep_angle`` about its tool x axis and back, both ways (:data:`SWEEP_ANGLE`;
   :meth:`ScriptedPlanner.sweep_steps`), each way only as far as PSM1's joint limits allow
   (:data:`SWEEP_WITHIN_LIMITS`). A semicircular needle seen in stereo has two poses
   that explain its keypoints about equally (the mirror tilts of its plane against the line of
   sight); the tracker can settle on the wrong one, by ~5 mm / ~55 deg with a spread that does
   not show it, and tilting the plane against the view tells them apart. Then hold still until
   the tracker's position spread is below ``settle_fraction`` of the goal tolerance, or for at
   most ``max_settle_steps``. When the end-effector detections that the tracker weighs are the
   kinematic filter's (``ee_filter="kinematic"``, told like the noise), it also holds (the two
   waits run at the same time, and the sweep within them) until that filter's error,
   ``max(sigma_ep, 2 r sigma_eo) / sqrt(n)`` after ``n`` steps, is below ``filter_fraction`` of
   the goal tolerance (at most ``max_filter_settle_steps``;
   :meth:`ScriptedPlanner.filter_settle_steps`): the tracker's estimate can only become as good
   as the poses it is given. With raw detections (``"none"``, the paper's setting) their error
   does not fall with time and nothing is added.
2. ``plan``: pick a PSM2 grasp at the goal point (:meth:`policies.planning.GraspPlanner.plan`:
   reachable, clear of the wire and of PSM1's tool along the whole approach), with clearances
   that grow with the uncertainty: the estimate's spread and the EE noise it is told about
   (``clearance_gain``); if nothing fits, smaller margins, then wait and re-plan, and once it has
   waited as long as it settles, also at finer azimuths (:data:`FALLBACK_AZIMUTHS`).
3. ``approach_far``, ``approach``, ``insert``: servo PSM2 to the far and the near pre-grasp back
   along its jaw axis, jaws open, then onto the goal point with the jaws opened wide
   (:data:`CAPTURE_JAW`; each phase ends when converged or after its budget).
4. ``close``: close PSM2's jaws until they stop.
5. ``verify``: before PSM1 lets go, check the clamp from what the robot knows: the exact jaw
   angle (shut through, at or near zero, means the wire slipped out or was missed) and, from the
   estimate, which point of the needle PSM2's jaw holds against the goal (within
   ``verify_fraction`` of the goal tolerance).
6. ``release``: open PSM1's jaws (keeping PSM2's squeezed) until the needle has passed.

After a failed clamp it re-opens (``reopen``), backs off to the near pre-grasp (``back_off``),
lets the estimate settle again and re-plans from another approach direction where one fits
(:data:`AVOID_FAILED_CONE`), up to ``max_attempts`` attempts in all; after the last it holds the
needle in PSM1 (``hold``) rather than drop it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from policies.base import EstimateSmoother, Policy
from policies.planning import GraspPlanner, clamped_angle
from regrasp_env import actions as act
from regrasp_env import config as cfg
from regrasp_env import geometry as geo
from regrasp_env import kinematics as kin
from regrasp_env import observation as ob
from regrasp_env.env import setup_mismatches
from regrasp_env.task import GraspCandidates

PHASES = ("settle", "approach_far", "approach", "insert", "close", "verify", "release",
          "reopen", "back_off", "hold")
SETTLE_STD = 1.0e-3
"""Plan once the tracker's position spread is below this (m; 0.4 of the 2.5 mm goal
tolerance) ..."""
MAX_SETTLE_STEPS = 30
"""... or after this many steps of holding still."""
FILTER_FRACTION = 0.09
"""With kinematically filtered end-effector detections, settle until their error at the needle,
``max(sigma_ep, 2 r sigma_eo) / sqrt(n)``, is below this fraction of the goal tolerance (0.225 mm
of the 2.5 mm: 20 steps at 1 mm / 5 deg, 79 at 2 mm / 10 deg for the 5.4 mm needle) ...
Chosen on seeds 30..89 (``configs/experiments/filter_wait.yaml``; 0.2 / 0.15 / 0.12 / 0.09 /
0.07 tried), not on Table I's seeds."""
MAX_FILTER_SETTLE_STEPS = 75
"""... or for at most this many steps since the episode's start (an attempt needs ~70 of the
150; 60 and 75 tried)."""
SWEEP_ANGLE = 0.4
"""Amplitude (rad, 23 deg) of the needle sweep at the start of an episode (PSM1's wrist about its
tool x axis: up, back through the start to the other side, back to the start). Chosen on seeds
30..89 (0.2 / 0.4 / 0.6 rad about x, 0.4 about y and z; 0.6 made the oracle fail in 1 and 3 of
60 episodes), not on Table I's seeds."""
SWEEP_AXIS = 0
"""The tool-frame axis (x) of the sweep's rotation."""
SWEEP_WITHIN_LIMITS = True
"""The sweep keeps PSM1 within its joint limits: before it starts, the planner runs it through
PSM1's inverse kinematics from the exact joints (the servo's own steps, chained) and turns each
way only as far as every step's pose is reached without a joint past its limit; the rest of that
leg it holds still, so the sweep's length (and everything timed after it) is unchanged. A
surgeon's wrist stops short of its end stop rather than push the instrument into it. Without it
(``False``) the sweep is commanded in full, and at a limit the servo clamps the joint onto it, so
PSM1 turns about another axis than commanded and need not come back to where it started: on
Table I's seeds 0..29 the sweep reaches a limit in 4 of 30 scenes (seeds 8, 11, 27 and 28).
The planner's prediction and the servo solve the same poses up to rounding (the servo composes
them in the camera frame); in the 990 episodes of Table I's default grid PSM1 reaches no limit.
Measured on held-out seeds 2300..2399, where it reaches one in 24 of 100 scenes (100 paired
trials per cell, 1-5 px, scripted planner, raw EE detections; ``docs/results/sweep_limits.md``),
within the limits against in full: without EE noise cPFrp 496 against 494 of 500, PF 451 against
450, the oracle 100 against 99 of 100; at 1 mm / 5 deg cPFrp 454 against 452, PF 372 against
375, the oracle 100 against 99 (in full, seed 2303's sweep ends with PSM1 turned off its start,
and even the oracle times out there). Only those 24 scenes' episodes differ. Not chosen on Table
I's seeds."""
SWEEPS = ("auto", "always", "never")
"""``sweep``: ``"auto"`` (the default) sweeps when the told EE error at the needle is at most
:data:`SWEEP_MAX_EE_FRACTION` of the goal tolerance; ``"always"`` in every episode."""
SWEEP_MAX_EE_FRACTION = 0.5
"""``sweep="auto"`` sweeps when the told EE detections' error at the needle, ``max(sigma_ep, 2 r
sigma_eo)``, is at most this fraction of the goal tolerance (1.25 mm of the 2.5 mm): at 0, and at
1 mm / 5 deg (1.0 mm, 0.4 of it), not at 2 mm / 10 deg (2.0 mm, 0.8 of it). Measured on seeds
30..89 (``docs/results/sweep.md``), scripted planner, 60 trials per cell, the sweep against none:
without EE noise cPFrp 298 against 284 of 300 (McNemar p = 5e-4), PF 214 against 195 (p = 0.03);
at 1 mm / 5 deg cPFrp 238 against 222 (p = 0.04), PF 127 against 125; at 2 mm / 10 deg cPFrp 161
against 161, PF 64 against 59, and there its 20 steps are time a retry no longer has (cPFrp's
timeouts 5 -> 12 of 300); that was the planner before its wide capture and transit check.
Re-measured at the current version (``sweep.md``): without EE noise cPFrp 299 against 289 (p =
0.006), PF 273 against 258 (p = 0.02); at 1 mm / 5 deg cPFrp 284 against 262 (p = 1e-5), PF 244
against 239; at 2 mm / 10 deg cPFrp 240 against 246 (p = 0.46; unreachable 2 -> 7, timeouts
5 -> 7), PF 195 against 177. On fresh seeds 90..149, used for no choice, at 1 mm / 5 deg: cPFrp
171 against 158 of 180 (p = 0.007; 169 against 158, p = 0.052, at 3738572). Levels between the
two measured ones are not measured. The threshold
was set after Table I's seeds had been run with the sweep in every episode (cPFrp 75 against 91
of 150 at 2 mm / 10 deg, 130 against 124 at 1 mm / 5 deg), so at 2 mm / 10 deg those seeds are
not an independent check of it."""
CAPTURE_JAW = act.JAW_MAX
"""PSM2's jaw opening (rad) while it slides from the near pre-grasp onto the goal point: the
tool's full 80 deg, as a surgeon opens the needle driver wide to catch a needle whose place is
uncertain; the V of the open fingers then takes a wire misplaced by up to ``d sin 40 deg``
(3.9 mm at the 6 mm grasp depth, :data:`regrasp_env.geometry.GRASP_DEPTH`) against
``d sin 20 deg`` (2.1 mm) at the approach's 40 deg.
The approach legs keep :data:`regrasp_env.actions.JAW_OPEN`. The grasp's feasibility checks
(:func:`regrasp_env.task.feasible_psm2_grasps`) see the last leg and the closing at this
opening; where no grasp fits it, the plan falls back to the approach's opening
(:meth:`ScriptedPlanner.capture_openings`). Measured on seeds 30..89 (60 paired trials per
cell, sigma_n = 1, 3, 5 px, scripted planner, raw EE detections, the grasp depth 5 mm of the
time), against 40 deg all the way:
cPFrp 180 against 178 of 180 without EE noise, 150 against 141 at 1 mm / 5 deg (McNemar p =
0.004), 109 against 95 at 2 mm / 10 deg (p = 0.01; collisions 69 -> 51); PF 134 / 80 / 42
against 127 / 74 / 31; the oracle 60 of 60 in each row either way. 60 deg was tried too (cPFrp
101 against 95 at 2 mm / 10 deg, before the checks saw the wider jaw). Not chosen on Table I's
seeds. Opening to this width at the near pre-grasp, PSM2 holding still until its jaw is there,
before the slide (rather than during the slide's first four steps) was measured and left out:
cPFrp 83 against 83 of 90 at 1 mm / 5 deg and 69 against 72 at 2 mm / 10 deg (seeds 30..59,
1 / 3 / 5 px, scripted, raw EE detections)."""
FALLBACK_AZIMUTHS = 24
"""When none of PSM2's candidate grasps has fitted (at any margin or opening) for as long as
the planner waits for the estimate to settle (``max_settle_steps``, :data:`MAX_SETTLE_STEPS`:
re-plans :data:`REPLAN_WAIT` steps apart), the planner also tries the same candidates at this
many evenly spaced azimuths (15 deg apart against the default 30): where the goal lies close to
PSM1's jaw or at the edge of PSM2's reach, only a narrow range of approaches is reachable and
clear of PSM1, and the coarse set can miss it, so that the episode times out waiting for a plan
(found in Table I's failures: seed 1 at 1 mm / 5 deg, in three of its five cells). The coarse
set stays first, so every episode in which it fits in time is unchanged; the wait before the
finer set is tried is there because a coarse set that does not fit is more often the estimate's
passing error, which waiting mends (the plan found later, from a better estimate, is the better
one), than geometry it misses. 0: no fallback."""
REPLAN_WAIT = 5
"""Steps the planner holds still before it tries again when no grasp fits. Where the estimate
puts the needle so that every approach fails the check against PSM1's tool model, the planner
waits the episode out (fresh seeds 315 and 316 at 1 mm / 5 deg, in all five keypoint-noise
cells; the true needle has grasps). Trying the candidates without the tool check after 12
re-plans without a grasp was measured and left out: scripted, cPFrp, seeds 300..329, 1-5 px,
148 / 123 / 104 against 148 / 123 / 102 of 150 at 0 / 1 mm / 5 deg / 2 mm / 10 deg (McNemar p =
1, 1, 0.5): the 11 timeouts at 1 mm / 5 deg became collisions and misses, none a handover; the
check refuses those approaches rightly."""
AVOID_FAILED_CONE = math.radians(20.0)
"""After a failed clamp the next plan avoids PSM2 approach axes within this angle of the failed
attempts' (a candidate there is taken only when nothing else fits): the estimate the retry plans
from is nearly the one that failed (its mean changes little in a few steps), so the same approach
would repeat the same miss, while another approach direction meets the estimate's error from
another side (a surgeon who missed the needle comes in at another angle). 20 deg covers the
failed candidate and its nearest neighbours (15 deg away in polar angle; in azimuth 12.5 deg
away at the 25 deg polar angle, 19 at 40 deg, 24.5 at 55 deg)."""
EE_FILTERS = ("none", "kinematic")
ESTIMATE_SMOOTHING = 0.1
"""Weight of the newest tracker estimate in the moving average the policies act on."""
ESTIMATE_MEANS = ("auto", "running", "moving")
"""``estimate_mean``: how the planner averages the tracker's estimates. ``"moving"``: the moving
average of weight ``estimate_smoothing``; ``"running"``: the plain mean of the episode's
estimates while there are at most :data:`ESTIMATE_MEMORY`, then a moving average of weight
``1 / ESTIMATE_MEMORY``; ``"auto"`` (the default): running
with noisy raw EE detections (``ee_filter="none"``, the paper's setting, and a told EE noise),
moving with the kinematic filter's or without EE noise."""
ESTIMATE_MEMORY = 50
"""``"running"``: the mean covers the episode's first ``ESTIMATE_MEMORY`` estimates, then goes on
as a moving average of weight ``1 / ESTIMATE_MEMORY`` (so a needle that slips in PSM1's jaws is
followed within about that many steps). With raw EE detections every frame's estimate errs by
an offset the detections' noise sets, which lasts tens of steps and does not shrink with time;
a longer memory averages more of them (the goal point's error at 2 mm / 10 deg, median / 90th
percentile, held-out seeds 30..39: 1.20 / 4.13 mm with the 0.1 moving average, 1.07 / 3.01 with
the mean of every estimate since step 10). Measured on seeds 30..89
(``docs/results/estimate_mean.md``; scripted planner, cPFrp, 60 paired trials per cell,
1 / 3 / 5 px), against the 0.1 moving average, raw detections: 157 against 150 of 180 at
1 mm / 5 deg (McNemar p = 0.02), 124 against 109 at 2 mm / 10 deg (p = 0.03); memory 100 did as
well (157 / 126), 20 worse (155 / 104), restarts of the mean no better. Without EE noise
(cPFrp 179 against 180, PF 128 against 134) and with the kinematic filter (170 against 167,
155 against 158) no gain: there the estimates improve with time, and ``"auto"`` keeps the moving
average. Not chosen on Table I's seeds; measured before the judge's reopening rule
(:meth:`regrasp_env.task.GraspJudge.check_collision`); re-measured at the current version,
170 against 166 and 147 against 134 (p = 0.13, 0.035), without EE noise 178 against 179, with
the filter 176 against 176 and 161 against 159."""
SHUT_ANGLE = 0.02
"""A jaw that stops at or below this angle (rad) holds nothing: a wire between the fingers
keeps them at least ``2 atan(rho / L)`` (0.039 rad for a 0.2 mm wire at the 10.2 mm tip)
apart."""


def told(env: Any) -> dict[str, Any]:
    """What the robot is told about an environment's task and sensors: the planner keywords
    ``goal_tolerance``, ``ee_noise`` ``(sigma_ep [m], sigma_eo [rad])`` and ``ee_filter``."""
    u = env.unwrapped
    return {"goal_tolerance": u.goal_tolerance,
            "ee_noise": (u.noise.ee_pos_m, u.noise.ee_rot_rad),
            "ee_filter": getattr(u, "ee_filter", "none")}


class ScriptedPlanner(Policy):
    """Closed-loop handover planner (see the module docstring). ``env`` (:meth:`for_env`) is
    used once for constants (needle and wire radius, box, goal tolerance, the noise levels the
    robot is told about), never for the state.

    :param goal_tolerance: the task's goal tolerance (m of arc); the settling and verification
        thresholds are fractions of it.
    :param ee_noise: ``(sigma_ep [m], sigma_eo [rad])`` the robot is told its end-effector
        detections have (widens the clearances).
    :param pos_tol, rot_tol: servo convergence tolerances (m, rad).
    :param phase_budget: steps after which ``approach_far``, ``approach`` and ``insert`` end even
        if the servo has not converged (with noisy detections it may never).
    :param max_attempts: clamp attempts per episode (``None``: 3).
    :param settle_fraction: plan once the estimate's spread is below this fraction of the goal
        tolerance ...
    :param max_settle_steps: ... or after this many steps (also after each failed attempt).
    :param verify_fraction: release only when the estimated clamped point is within this
        fraction of the goal tolerance of the goal.
    :param clearance_gain: clearance margins (m) = gain x (the estimate's position spread +
        sigma_ep), for the wire and for PSM1's tool.
    :param smoothing: ``"kinematic"`` (default) or ``"none"`` (raw relative pose each step).
    :param estimate_smoothing: weight of the newest estimate in its moving average (1: none).
    :param estimate_mean: ``"auto"`` (default), ``"running"`` or ``"moving"``
        (:data:`ESTIMATE_MEANS`): which average of the estimates it acts on.
    :param estimate_memory: the running mean's length (:data:`ESTIMATE_MEMORY`).
    :param approach_jaw: PSM2's jaw opening (rad) on the way to the grasp.
    :param capture_jaw: PSM2's jaw opening (rad) while it slides onto the goal point
        (:data:`CAPTURE_JAW`: wide, to catch a wire the estimate misplaces).
    :param ee_filter: the end-effector detections the tracker weighs: ``"none"`` (raw, the
        paper's setting) or ``"kinematic"`` (the environment's filter; the planner then also
        settles for :meth:`filter_settle_steps`).
    :param filter_fraction, max_filter_settle_steps: see :data:`FILTER_FRACTION`.
    :param sweep: when to sweep the needle first (:data:`SWEEPS`): ``"auto"`` (default: when
        the told EE error is at most ``sweep_max_ee_fraction`` of the goal tolerance),
        ``"always"`` or ``"never"``.
    :param sweep_max_ee_fraction: see :data:`SWEEP_MAX_EE_FRACTION`.
    :param sweep_angle: the sweep's amplitude (rad; :data:`SWEEP_ANGLE`).
    :param sweep_within_limits: turn each way only as far as PSM1's joint limits allow
        (:data:`SWEEP_WITHIN_LIMITS`).
    :param max_retries: legacy name: ``max_attempts - 1``.
    :param fallback_azimuths: the finer set of azimuths tried when no candidate has fitted for
        as long as it waits for the estimate to settle (:data:`FALLBACK_AZIMUTHS`; 0: none).
    :param avoid_failed: after a failed clamp, plan another approach direction than the failed
        attempts' where one fits (:data:`AVOID_FAILED_CONE`).
    """

    name = "scripted"
    _sweep_reach: tuple[int, int] | None
    """The sweep's steps each way (:meth:`sweep_reach`), fixed at its first step."""

    def __init__(self, needle_radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                 wire_radius: float = geo.WIRE_RADIUS, box: geo.GraspBox | None = None,
                 pos_tol: float = 0.15e-3, rot_tol: float = 0.01,
                 candidates: GraspCandidates | None = None,
                 phase_budget: tuple[int, int, int] = (40, 15, 12),
                 max_attempts: int | None = None,
                 goal_tolerance: float = 2.5e-3, ee_noise: tuple[float, float] = (0.0, 0.0),
                 settle_fraction: float = SETTLE_STD / 2.5e-3,
                 max_settle_steps: int = MAX_SETTLE_STEPS, verify_fraction: float = 0.8,
                 clearance_gain: float = 1.0, smoothing: str = "kinematic",
                 estimate_smoothing: float = ESTIMATE_SMOOTHING, estimate_mean: str = "auto",
                 estimate_memory: int = ESTIMATE_MEMORY,
                 approach_jaw: float = act.JAW_OPEN,
                 capture_jaw: float = CAPTURE_JAW, ee_filter: str = "none",
                 filter_fraction: float = FILTER_FRACTION,
                 max_filter_settle_steps: int = MAX_FILTER_SETTLE_STEPS,
                 sweep: str = "auto", sweep_angle: float = SWEEP_ANGLE,
                 sweep_max_ee_fraction: float = SWEEP_MAX_EE_FRACTION,
                 sweep_within_limits: bool = SWEEP_WITHIN_LIMITS,
                 max_retries: int | None = None,
                 fallback_azimuths: int = FALLBACK_AZIMUTHS, avoid_failed: bool = True) -> None:
        if ee_filter not in EE_FILTERS:
            raise ValueError(f"ee_filter must be 'none' or 'kinematic', got {ee_filter!r}")
        steps = cfg.integer(min=0)
        self.ee_filter = ee_filter
        self.filter_fraction = cfg.positive("filter_fraction", filter_fraction)
        self.max_filter_settle_steps = steps("max_filter_settle_steps", max_filter_settle_steps)
        if sweep not in SWEEPS:
            raise ValueError(f"sweep must be one of {SWEEPS}, got {sweep!r}")
        self.sweep = sweep
        self.sweep_angle = cfg.positive("sweep_angle", sweep_angle)
        if not self.sweep_angle <= math.pi / 4:
            raise ValueError(f"sweep_angle must be in (0, pi/4] rad, got {sweep_angle!r}")
        self.sweep_max_ee_fraction = cfg.nonneg("sweep_max_ee_fraction", sweep_max_ee_fraction)
        self.sweep_within_limits = cfg.boolean("sweep_within_limits", sweep_within_limits)
        self.approach_jaw = cfg.in_range(0.0, act.JAW_MAX)("approach_jaw", approach_jaw)
        self.capture_jaw = cfg.in_range(0.0, act.JAW_MAX)("capture_jaw", capture_jaw)
        self.planning = GraspPlanner(needle_radius, wire_radius, box, candidates,
                                     cfg.positive("pos_tol", pos_tol),
                                     cfg.positive("rot_tol", rot_tol), smoothing)
        self.fallback_azimuths = cfg.integer(min=0)("fallback_azimuths", fallback_azimuths)
        self.avoid_failed = cfg.boolean("avoid_failed", avoid_failed)
        budget = cfg.sequence(cfg.integer(min=1), length=3)("phase_budget", phase_budget)
        self.phase_budget = dict(zip(("approach_far", "approach", "insert"), budget, strict=True))
        if max_attempts is not None and max_retries is not None:
            raise ValueError(f"give max_attempts or its legacy name max_retries, not both (got "
                             f"{max_attempts!r} and {max_retries!r})")
        self.max_attempts = (cfg.integer(min=0)("max_retries", max_retries) + 1
                             if max_retries is not None else
                             cfg.integer(min=1)("max_attempts", 3 if max_attempts is None
                                                else max_attempts))
        self.goal_tolerance = cfg.positive("goal_tolerance", goal_tolerance)
        noise = cfg.sequence(cfg.nonneg, length=2)("ee_noise", ee_noise)
        self.ee_noise = (noise[0], noise[1])
        self.settle_std = cfg.nonneg("settle_fraction", settle_fraction) * self.goal_tolerance
        self.max_settle_steps = steps("max_settle_steps", max_settle_steps)
        self.verify_tol = cfg.positive("verify_fraction", verify_fraction) * self.goal_tolerance
        self.clearance_gain = cfg.nonneg("clearance_gain", clearance_gain)
        self.estimate_mean = cfg.choice(*ESTIMATE_MEANS)("estimate_mean", estimate_mean)
        memory = cfg.integer(min=1)("estimate_memory", estimate_memory)
        self._ema = EstimateSmoother(estimate_smoothing)
        self._running = EstimateSmoother(1.0 / memory, running=True)
        self.reset()

    @classmethod
    def for_env(cls, env: Any, **kwargs: Any) -> ScriptedPlanner:
        u = env.unwrapped
        return cls(u.needle_radius, u.wire_radius, u.box, **{**told(env), **kwargs})

    def check_env(self, env: Any) -> None:
        """Raise ``ValueError`` unless this planner was built for ``env``'s needle radius, wire
        radius and grasp box: it plans every grasp with them, and a planner made for another
        needle (``load_policy("scripted")`` without the environment, used in one with a 10 mm
        needle) fails every episode, silently."""
        P = self.planning
        problems = setup_mismatches(env, needle_radius=P.needle_radius,
                                    wire_radius=P.wire_radius, box=P.box)
        if problems:
            raise ValueError("the scripted planner was built for another set-up ("
                             + "; ".join(problems) + "): build it for the environment, "
                             "load_policy('scripted', env)")

    def tell(self, env: Any) -> None:
        """Take the sensor setup of ``env`` (its EE noise and EE filter; they change between the
        variants of a training mixture) for the next episode."""
        t = told(env)
        self.ee_noise = (float(t["ee_noise"][0]), float(t["ee_noise"][1]))
        self.ee_filter = t["ee_filter"]

    def filter_settle_steps(self) -> int:
        """Steps from the episode's start the first settling lasts at least: 0 with raw
        detections or no EE noise; else the ``n`` at which the filtered detections' error at the
        needle, ``max(sigma_ep, 2 r sigma_eo) / sqrt(n)``, falls below ``filter_fraction`` of the
        goal tolerance, at most ``max_filter_settle_steps``."""
        if self.ee_filter == "none":
            return 0
        err = self.told_ee_error()
        if err <= 0.0:
            return 0
        n = math.ceil((err / (self.filter_fraction * self.goal_tolerance)) ** 2 - 1e-9)
        return min(n, self.max_filter_settle_steps)

    def told_ee_error(self) -> float:
        """The told EE detections' error at the needle (m): ``max(sigma_ep, 2 r sigma_eo)``, the
        position noise or the rotation noise's displacement across the needle's diameter."""
        return max(self.ee_noise[0], 2.0 * self.needle_radius * self.ee_noise[1])

    def sweep_steps(self) -> int:
        """Steps of the needle sweep at the start of the episode: 0 when it is off (``"never"``,
        or ``"auto"`` when :meth:`told_ee_error` is above ``sweep_max_ee_fraction`` of the goal
        tolerance), else four legs of ``ceil(sweep_angle / MAX_STEP_RAD)`` steps (20 for 0.4
        rad)."""
        if self.sweep == "never" or (self.sweep == "auto" and self.told_ee_error()
                                     > self.sweep_max_ee_fraction * self.goal_tolerance):
            return 0
        return 4 * math.ceil(self.sweep_angle / act.MAX_STEP_RAD - 1e-9)

    def sweep_reach(self, q1: np.ndarray) -> tuple[int, int]:
        """Steps of the sweep's leg PSM1 can take each way (``+``, ``-`` about its tool x axis)
        from the joints ``q1`` without a joint past its limit: each step's pose, the servo's own
        (the tool-tip pose times the commanded rotation), solved by the inverse kinematics
        nearest to the previous step's joints, as the servo does. At most a full leg each way."""
        leg = self.sweep_steps() // 4
        q0 = np.asarray(q1, dtype=float)
        H0 = kin.fk(q0)
        reach = []
        for sign in (1.0, -1.0):
            u = np.zeros(6)
            u[3 + SWEEP_AXIS] = sign * self._sweep_entry()
            step = act.displacement(u)
            q, H, n = q0, H0, 0
            while n < leg:
                H = H @ step
                res = kin.ik(H, q_ref=q)
                if not res.success:
                    break
                q, n = res.q, n + 1
            reach.append(n)
        return reach[0], reach[1]

    def _sweep_entry(self) -> float:
        """The rotation entry of a sweep step, as the float32 action carries it (0 without a
        sweep): :meth:`sweep_reach` predicts the steps :meth:`_sweep_action` commands."""
        leg = self.sweep_steps() // 4
        return float(np.float32(self.sweep_angle / (leg * act.MAX_STEP_RAD))) if leg else 0.0

    def _sweep_action(self, a: np.ndarray, q1: np.ndarray) -> None:
        """PSM1's wrist command of this step of the sweep (``a`` in place): legs up, down, down,
        up, so it ends where it started. With ``sweep_within_limits`` each way turns only by
        :meth:`sweep_reach`'s steps (from the joints of the sweep's first step) and holds still
        for the rest of its two legs."""
        leg = self.sweep_steps() // 4
        k = self.steps - 1
        if self._sweep_reach is None:
            self._sweep_reach = self.sweep_reach(q1) if self.sweep_within_limits else (leg, leg)
        part, j = divmod(k, leg)
        if j >= self._sweep_reach[0 if part < 2 else 1]:
            return                                    # this way's limit: hold still
        sign = 1.0 if part in (0, 3) else -1.0
        rotation = act.motion(act.PSM1).start + 3     # translation entries, then rotation
        a[rotation + SWEEP_AXIS] = sign * self._sweep_entry()

    @property
    def estimate_smoothing(self) -> float:
        """Weight of the newest tracker estimate in the moving average it acts on."""
        return self._ema.weight

    @property
    def estimate_running(self) -> bool:
        """Whether it acts on the running mean of the estimates (:data:`ESTIMATE_MEANS`; with
        ``"auto"`` this follows the EE filter it was last told about)."""
        return self.estimate_mean == "running" or (
            self.estimate_mean == "auto" and self.ee_filter == "none"
            and self.told_ee_error() > 0.0)

    @property
    def needle_radius(self) -> float:
        return self.planning.needle_radius

    @property
    def cands(self) -> GraspCandidates:
        return self.planning.candidates

    def reset(self) -> None:
        self.phase = "settle"
        self.phase_steps = 0
        self.steps = 0
        self.attempts = 0
        self.settle_steps = 0
        self.wait = 0
        self.planning.reset()
        self._ema.reset()
        self._running.reset()
        self.grasp_H_n_e: np.ndarray | None = None
        self.grasp_capture = self.capture_jaw     # the planned grasp's opening on the last leg
        self.last_jaw2 = math.nan
        self.failures: list[str] = []
        self.failed_axes: list[np.ndarray] = []
        """PSM2's approach axes (in the needle frame) of the attempts that failed."""
        self.plan_failures = 0
        """Re-plans in a row that found no grasp."""
        self._sweep_reach = None
        self.arms: np.ndarray | None = None
        """The arms' relative pose ``H_e1_e2`` the last :meth:`act` acted on (the kinematic
        filter's with ``smoothing="kinematic"``), for the learned policy's inputs."""
        self.estimate: np.ndarray | None = None
        """The needle estimate ``H_e1_n`` the last :meth:`act` acted on: the average of the
        estimates (:attr:`estimate_running`) when the tracker's estimate was valid, else the
        prior."""
        self._start_q2: np.ndarray | None = None
        """PSM2's joints in this episode's first observation (:meth:`_check_episode`)."""
        self._q2_moved = False

    def status(self) -> dict[str, Any]:
        return {"phase": self.phase, "failed_clamps": self.attempts}

    def _check_episode(self, q2: np.ndarray) -> None:
        """Refuse an observation that only a new episode gives: PSM2 back at exactly (to the
        last bit) the joints of this episode's first observation, after it has moved. A reset
        puts PSM2 at its start pose; within an episode nothing commands it back there. So a
        forgotten :meth:`reset` between episodes is caught at the new episode's first step, and
        one planner stepped over two environments of the same rig once PSM2 has moved. It cannot
        tell before PSM2's first motion, nor on a rig drawn anew at every reset (``base_jitter``),
        where the start pose differs between episodes; it never fires within an episode."""
        if self._start_q2 is None:
            self._start_q2 = np.array(q2, dtype=float)
            return
        same = bool(np.array_equal(q2, self._start_q2))
        if not self._q2_moved:
            self._q2_moved = not same
        elif same:
            raise RuntimeError("the observation is from a new episode (PSM2 is back at its "
                               "start pose after moving), but the policy was not reset: call "
                               "policy.reset() after every env.reset(), one policy per "
                               "environment")

    # ------------------------------------------------------------------------ helpers
    def _estimate(self, o: dict[str, np.ndarray]) -> np.ndarray:
        raw = self.planning.needle_estimate(o)
        if o["est_valid"][0] <= 0.5:
            return raw
        return self._running(raw) if self.estimate_running else self._ema(raw)

    def _margins(self, o: dict[str, np.ndarray], scale: float) -> tuple[float, float]:
        spread = float(o["est_pos_std"][0]) if o["est_valid"][0] > 0.5 else 0.0
        m = scale * self.clearance_gain * (spread + self.ee_noise[0])
        return m, m

    def capture_openings(self) -> tuple[float, ...]:
        """The jaw openings on the last leg that a plan may use, widest first:
        ``capture_jaw``, then the approach's (where the wide fingers do not fit the scene)."""
        if self.capture_jaw > self.approach_jaw:
            return (self.capture_jaw, self.approach_jaw)
        return (self.capture_jaw,)

    def fallback_candidates(self) -> GraspCandidates | None:
        """The candidates at :attr:`fallback_azimuths` azimuths, or ``None`` when that set is
        no finer than the planner's own (:data:`FALLBACK_AZIMUTHS`)."""
        if self.fallback_azimuths <= len(self.cands.thetas):
            return None
        thetas = np.linspace(0.0, 2.0 * np.pi, self.fallback_azimuths, endpoint=False)
        return self.cands.replace(thetas=tuple(float(t) for t in thetas))

    def _plan(self, o: dict[str, np.ndarray], H_e1_n: np.ndarray) -> bool:
        fallback = (self.fallback_candidates()
                    if self.plan_failures * REPLAN_WAIT >= self.max_settle_steps else None)
        avoid = np.array(self.failed_axes) if self.avoid_failed and self.failed_axes else None
        for cands in (None,) if fallback is None else (None, fallback):   # its own set first
            for scale in (1.0, 0.5, 0.0):     # the widest margins first
                wire_m, tool_m = self._margins(o, scale)
                for jaw in self.capture_openings():   # at each, the widest capture that fits
                    grasp = self.planning.plan(o, H_e1_n, wire_margin=wire_m,
                                               tool_margin=tool_m, capture_jaw=jaw,
                                               candidates=cands, avoid_axes=avoid,
                                               avoid_cone=AVOID_FAILED_CONE)
                    if grasp is not None:
                        self.grasp_H_n_e, self.grasp_capture = grasp, jaw
                        self.plan_failures = 0
                        return True
                if wire_m == 0.0:
                    break
        self.plan_failures += 1
        return False

    def _fail(self, reason: str) -> None:
        """A clamp attempt failed: reopen, back off, settle, re-plan (or hold after the last)."""
        self.failures.append(reason)
        if self.grasp_H_n_e is not None:
            self.failed_axes.append(self.grasp_H_n_e[:3, 1].copy())
        self.attempts += 1
        self.phase, self.phase_steps, self.last_jaw2 = "reopen", 0, math.nan

    def _verified(self, o: dict[str, np.ndarray], H_e1_n: np.ndarray,
                  H_e1_e2: np.ndarray) -> str | None:
        """``None`` if the clamp looks good, else why not.

        The servo has just put PSM2's jaw where the estimate places the goal, so the estimated
        clamped point is near the goal by construction: what this check cannot see is the
        estimate's own error. The exact jaw angle at rest was also compared with the angle at
        which the fingers would rest on the estimated wire
        (:meth:`regrasp_env.task.GraspJudge.rest_angle`: the wire's depth in the jaw and its
        slant): at 2 mm / 10 deg (cPFrp, Table I's seeds, 1-5 px, scripted) it does not tell the
        clamps that missed the goal from the good ones (Mann-Whitney p = 0.14; a 0.05 rad
        threshold rejects 6 of 9 misses and 37 of 110 successes), so it is not used."""
        if float(o["jaw2"][0]) <= SHUT_ANGLE:
            return "shut"
        g, dist = clamped_angle(H_e1_n, H_e1_e2, self.needle_radius, kin.JAW_LENGTH)
        if not math.isfinite(dist):
            return "not_in_jaw"
        if abs(g - self.planning.goal_angle(o)) * self.needle_radius > self.verify_tol:
            return "off_goal"
        return None

    # ------------------------------------------------------------------------------- act
    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        ob.check_observation(observation)
        o = ob.decode_dict(observation)
        self._check_episode(o["q2"])
        P = self.planning
        H_e1_e2 = P.arms_relative(o)
        H_e1_n = self._estimate(o)
        self.arms, self.estimate = H_e1_e2, H_e1_n
        jaw1, jaw2 = act.jaw(act.PSM1), act.jaw(act.PSM2)
        setpoint2 = float(o["jaw2_set"][0])
        # PSM1 keeps squeezing; PSM2's jaw goes to (or stays at) its approach opening
        a = act.make(jaw1=act.CLOSE, jaw2=act.jaw_command(self.approach_jaw - setpoint2))
        cands = P.candidates
        self.steps += 1
        if self.phase == "settle":
            if self.attempts == 0 and self.steps <= self.sweep_steps():
                self._sweep_action(a, o["q1"])  # the spread's settling starts after it
                return a
            valid = o["est_valid"][0] > 0.5
            if self.attempts == 0 and self.steps <= self.filter_settle_steps():
                self.settle_steps += 1        # the two waits overlap: the spread's budget runs
                return a                      # the filtered EE poses are still converging
            if self.settle_steps < self.max_settle_steps and (
                    not valid or o["est_pos_std"][0] > self.settle_std):
                self.settle_steps += 1
                return a
            if self.wait > 0:
                self.wait -= 1
                return a
            if not self._plan(o, H_e1_n):
                self.wait = REPLAN_WAIT       # nothing fits now: hold still and try again
                return a
            self.phase, self.phase_steps = "approach_far", 0
        for phase, back, nxt in (("approach_far", cands.far, "approach"),
                                 ("approach", cands.approach, "insert"),
                                 ("insert", 0.0, "close")):
            if self.phase == phase:
                assert self.grasp_H_n_e is not None
                u, done = P.servo(o, self.grasp_H_n_e, back, H_e1_e2, H_e1_n)
                a[act.motion(act.PSM2)] = u
                if phase == "insert":
                    a[jaw2] = act.jaw_command(self.grasp_capture - setpoint2)
                self.phase_steps += 1
                if done or self.phase_steps >= self.phase_budget[phase]:
                    self.phase, self.phase_steps = nxt, 0
                return a
        if self.phase == "close":
            a[jaw2] = act.CLOSE
            angle = float(o["jaw2"][0])
            if abs(angle - self.last_jaw2) < 1e-9:   # the jaw has stopped (wire, or shut)
                self.phase = "verify"
            self.last_jaw2 = angle
            if self.phase != "verify":
                return a
        if self.phase == "verify":
            a[jaw2] = act.CLOSE
            why = self._verified(o, H_e1_n, H_e1_e2)
            if why is not None:
                self._fail(why)
                a[jaw2] = act.jaw_command(self.approach_jaw - setpoint2)
                return a
            self.phase = "release"
        if self.phase == "release":
            a[jaw2] = act.CLOSE
            a[jaw1] = act.OPEN
            return a
        if self.phase == "reopen":                   # let go of the wire before moving
            if float(o["jaw2"][0]) >= self.approach_jaw - 1e-6:
                self.phase, self.phase_steps = "back_off", 0
            return a
        if self.phase == "back_off":
            assert self.grasp_H_n_e is not None
            u, done = P.servo(o, self.grasp_H_n_e, cands.approach, H_e1_e2, H_e1_n)
            a[act.motion(act.PSM2)] = u
            self.phase_steps += 1
            if done or self.phase_steps >= self.phase_budget["approach"]:
                if self.attempts >= self.max_attempts:
                    self.phase = "hold"
                else:                               # re-estimate, re-plan from here
                    self.phase, self.settle_steps = "settle", self.max_settle_steps - 5
                self.phase_steps = 0
            return a
        return a                                     # hold: keep the needle in PSM1
