"""The teacher of the learned policy: the scripted planner as a function of the policy's inputs.

Behaviour cloning fits a function from what the policy observes to an action, and DAgger asks the
teacher about any state the learner reaches; both need a teacher whose action depends on the
policy's observation alone. :class:`policies.scripted.ScriptedPlanner` is not such a function (its
phase is hidden state, and it servos stop-and-go to a waypoint); :class:`Teacher` reshapes it into
one (the class docstring says how), reading the observation as augmented by
:class:`policies.learned.PolicyInputs`: the previous jaw angles and the planned grasp.

It is the teacher the committed checkpoints were trained with. It composes the public planning
component :class:`policies.planning.GraspPlanner` (goal angle, estimate or prior, arms' relative
pose, servo) as the scripted planner does.
"""

from __future__ import annotations

import math

import numpy as np

from policies.learned import AUGMENTED_SIZE
from policies.scripted import ScriptedPlanner
from regrasp_env import actions as act
from regrasp_env import geometry as geo
from regrasp_env import observation as ob
from regrasp_env.actions import JAW_OPEN


class Teacher(ScriptedPlanner):
    """The scripted planner reshaped into a teacher whose action is a function of what the
    learned policy observes (the observation as augmented by
    :class:`~policies.learned.PolicyInputs`: the previous jaw angles and the planned grasp), so
    that behaviour cloning can fit it and DAgger can ask it about any state. The planner's own
    action is not such a function, twice over:

    * its phase is hidden state: it idles for a step where a phase ends (identical observations
      get "wait" then "close", "wait" then "release"), and once in "release" it keeps releasing
      whatever happens. Here each step's decision is read off the state: release when PSM2's jaw
      rests on the wire (closed, and not moving since the previous step), keep closing while the
      jaw closes at the grasp, close when PSM2 has converged onto the grasp, else servo with the
      jaw open (hold still until a grasp is planned);
    * a stop-and-go waypoint: it servos to the far pre-grasp until converged and then drives
      along the jaw axis, so that just short of the waypoint the action jumps from "creep back"
      to "go forward", which a regressor blurs into a fixed point where PSM2 hovers. Here the
      servo target is the grasp backed off along the jaw axis by
      ``far * clip((m - funnel_lo) / (funnel_hi - funnel_lo), 0, 1)`` with
      ``m = max(offset from the jaw axis / 1 mm, rotation error / 0.1 rad)``: the far pre-grasp
      while PSM2 is misaligned, sliding continuously onto the grasp as it aligns.

    Under noise the tolerances (the funnel's 1 mm / 0.1 rad scales, convergence, "at the grasp")
    widen by ``spread_gain`` times the tracker's reported spread (``est_pos_std``,
    ``est_rot_std``; zero for the oracle, so there the teacher is unchanged): a tracked estimate
    jitters from frame to frame by about its spread, and a teacher that waits for convergence
    below that jitter never closes.

    The grasp (chosen by :meth:`policies.planning.GraspPlanner.plan`, in the observation), the
    servo (:meth:`~policies.planning.GraspPlanner.servo`) and the jaw commands are the
    planner's.

    After each :meth:`act`, ``decision`` says what it chose (``hold``, ``release``, ``close`` or
    ``servo``) and ``last_back`` the servo target's back-off along the jaw axis (m; ``inf`` when
    it did not servo); the DART noise of :func:`policies.training.data.rollout` reads both.
    """

    funnel_lo = 0.3
    funnel_hi = 1.0
    at_grasp_pos = 0.5e-3   # keep closing while within these of the grasp (m, rad)
    at_grasp_rot = 0.05
    spread_gain = 3.0       # tolerances + spread_gain * the estimate's reported spread

    def reset(self) -> None:
        super().reset()
        self.last_back = math.inf
        self.decision = "hold"

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        vec = np.asarray(observation["observation"], dtype=float)
        if vec.shape != (AUGMENTED_SIZE,):
            raise ValueError("Teacher.act expects the PolicyInputs-augmented observation")
        o = ob.decode_dict({**observation, "observation": vec[:ob.OBS_SIZE]})
        extra = vec[ob.OBS_SIZE:]
        jaw2, prev2 = float(o["jaw2"][0]), float(extra[1])
        planned, ct, st, cp, sp = extra[2:7]
        # PSM1 squeezes, PSM2's jaw goes to (or stays at) the usual opening
        a = act.make(jaw1=act.CLOSE,
                     jaw2=act.jaw_command(JAW_OPEN - float(o["jaw2_set"][0])))
        jaw1_cmd, jaw2_cmd = act.jaw(act.PSM1), act.jaw(act.PSM2)
        self.last_back = math.inf
        if 1e-9 < jaw2 < JAW_OPEN - 1e-6 and abs(jaw2 - prev2) < 1e-9:
            self.decision = "release"            # PSM2's jaw rests on the wire
            a[jaw1_cmd], a[jaw2_cmd] = act.OPEN, act.CLOSE
            return a
        if planned < 0.5:
            self.decision = "hold"               # no grasp planned yet: hold still
            return a
        theta, phi = math.atan2(st, ct), math.atan2(sp, cp)
        P = self.planning
        self.grasp_H_n_e = geo.params_to_pose(
            np.array([P.goal_angle(o), P.candidates.d, theta, phi]), P.needle_radius)
        H_e1_e2 = P.arms_relative(o)
        E = geo.invert_transform(P.needle_estimate(o) @ self.grasp_H_n_e) @ H_e1_e2
        lateral = math.hypot(E[0, 3], E[2, 3])
        rot = float(geo.rotation_angle(E[:3, :3], np.eye(3)))
        closing = jaw2 < prev2 - 1e-9
        # tolerances widen with the tracker's reported spread (zero for the oracle), so that a
        # jittering estimate does not keep PSM2 from committing
        valid = o["est_valid"][0] > 0.5
        s_pos = self.spread_gain * float(o["est_pos_std"][0]) if valid else 0.0
        s_rot = self.spread_gain * float(o["est_rot_std"][0]) if valid else 0.0
        dist = float(np.linalg.norm(E[:3, 3]))
        if closing and dist < self.at_grasp_pos + s_pos and rot < self.at_grasp_rot + s_rot:
            self.decision = "close"              # the jaw is closing at the grasp: go on
            a[jaw2_cmd] = act.CLOSE
            return a
        m = max(lateral / (1.0e-3 + s_pos), rot / (0.1 + s_rot))
        back = P.candidates.far * min(max((m - self.funnel_lo)
                                          / (self.funnel_hi - self.funnel_lo), 0.0), 1.0)
        self.last_back = back
        u, done = P.servo(o, self.grasp_H_n_e, back, H_e1_e2)
        done = done or (dist < P.pos_tol + s_pos and rot < P.rot_tol + s_rot)
        if done and back == 0.0 and jaw2 > JAW_OPEN - 1e-6:
            self.decision = "close"              # converged onto the grasp, jaw open: close
            a[jaw2_cmd] = act.CLOSE
            return a
        self.decision = "servo"
        a[act.motion(act.PSM2)] = u
        return a


__all__ = ["Teacher"]
