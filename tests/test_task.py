"""The task's parts on their own: the action layout, the perception contract, the grasp judge
(against closed-form geometry) and the frozen configs of the layout and the judge."""

import dataclasses
import math

import numpy as np
import pytest

from regrasp_env import actions as act
from regrasp_env import geometry as geo
from regrasp_env import kinematics as kin
from regrasp_env.config import ConfigError
from regrasp_env.perception import ERROR_KEYS, Measurement, NeedleEstimate, tracking_errors
from regrasp_env.psm import Psm
from regrasp_env.task import (
    JAW_SETPOINT_MIN,
    EpisodeState,
    GraspCandidates,
    GraspJudge,
    JudgeConfig,
    SceneLayout,
    feasible_psm2_grasps,
)

R = geo.DEFAULT_NEEDLE_RADIUS
RHO = geo.WIRE_RADIUS


# ------------------------------------------------------------------------ action layout
def test_action_layout_covers_every_entry_once():
    idx = []
    for arm in (act.PSM1, act.PSM2):
        idx += list(range(act.ACTION_SIZE))[act.translation(arm)]
        idx += list(range(act.ACTION_SIZE))[act.rotation(arm)]
        idx.append(act.jaw(arm))
    assert sorted(idx) == list(range(act.ACTION_SIZE)) == list(range(14))
    assert act.motion(act.PSM2) == slice(7, 13) and act.jaw(act.PSM1) == 6


def test_make_and_jaw_rates():
    a = act.make(motion2=np.arange(6) / 10, jaw1=act.CLOSE, jaw2=act.OPEN)
    assert a.dtype == np.float32 and a.shape == (14,)
    np.testing.assert_allclose(a[7:13], np.arange(6) / 10, atol=1e-7)
    assert np.all(a[:6] == 0.0)
    assert act.jaw_rate(a, act.PSM1) == -act.JAW_SPEED
    assert act.jaw_rate(a, act.PSM2) == act.JAW_SPEED
    # inside the dead band the set point stays; beyond it the rate grows linearly
    for u, rate in ((0.0, 0.0), (0.5, 0.0), (-0.5, 0.0), (0.75, 0.5 * act.JAW_SPEED),
                    (-0.75, -0.5 * act.JAW_SPEED), (1.0, act.JAW_SPEED)):
        b = np.zeros(14)
        b[act.jaw(act.PSM2)] = u
        assert act.jaw_rate(b, act.PSM2) == pytest.approx(rate)


def test_motion_entries_scale():
    u = act.motion_entries([1e-3, -0.5e-3, 0.0], [0.08, 0.0, -0.04])
    np.testing.assert_allclose(u, [1.0, -0.5, 0.0, 1.0, 0.0, -0.5])


# ----------------------------------------------------------------- perception contract
def test_tracking_errors_against_a_known_offset():
    H_true = geo.make_transform(np.eye(3), [0.0, 0.0, 0.1])
    R_off = geo.rot_y(math.radians(10.0))
    H_est = geo.make_transform(R_off, [2e-3, 0.0, 0.1])
    H_rel_true = np.eye(4)
    H_rel = geo.make_transform(np.eye(3), [0.0, 1e-3, 0.0])
    est = NeedleEstimate(H_e_n=H_rel, H_c_n=H_est)
    err = tracking_errors(est, H_true, H_rel_true)
    assert tuple(err) == ERROR_KEYS
    assert err["pos_m"] == pytest.approx(2e-3) and err["rot_rad"] == pytest.approx(
        math.radians(10.0))
    assert err["rel_pos_m"] == pytest.approx(1e-3) and err["rel_rot_rad"] == pytest.approx(0.0)
    # without a camera-frame pose the detected holding pose composes it
    est2 = NeedleEstimate(H_e_n=H_rel)
    with pytest.raises(ValueError, match="H_c_e"):
        tracking_errors(est2, H_true, H_rel_true)
    err2 = tracking_errors(est2, H_true, H_rel_true, H_c_e=H_true)
    assert err2["pos_m"] == pytest.approx(1e-3)


def test_estimate_equality_and_fractions():
    a = NeedleEstimate(H_e_n=np.eye(4), state=np.array([np.nan, 1, 2, 3]), ess=500.0,
                       n_particles=2000)
    b = NeedleEstimate(H_e_n=np.eye(4), state=np.array([np.nan, 1, 2, 3]), ess=500.0,
                       n_particles=2000)
    assert a == b and a.ess_fraction == 0.25
    assert a != NeedleEstimate(H_e_n=np.eye(4), ess=500.0, n_particles=2000)
    H = geo.make_transform(t=[0.0, 0.0, 0.1])
    np.testing.assert_array_equal(a.camera_pose(H), H)


def test_measurement_is_read_only():
    m = Measurement(np.eye(4), np.zeros((2, 5, 2)))
    with pytest.raises(ValueError):
        m.keypoints[0, 0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.holder = 1  # type: ignore[misc]


# ------------------------------------------------------------------------ the judge
def _psm_at(name: str, H_c_e: np.ndarray) -> Psm:
    """A PSM whose end-effector is at ``H_c_e`` with zero joints."""
    return Psm(name, H_c_e @ geo.invert_transform(kin.fk(np.zeros(6))))


def _handover_scene(alpha2: float, d2: float = 5e-3, alpha_goal: float = math.pi):
    """PSM1 holds the needle at alpha = 0.6 pi; PSM2's open jaw straddles the wire at ``alpha2``
    from straight above the needle plane (phi = 0: the jaw axis along the plane's normal, the
    closing direction radial, the wire across the fingers)."""
    H_c_n = geo.make_transform(np.eye(3), [0.0, 0.0, 0.1])
    H_n_e1 = geo.params_to_pose(np.array([0.6 * math.pi, 5e-3, math.pi, math.radians(40)]), R)
    H_n_e2 = geo.params_to_pose(np.array([alpha2, d2, math.pi, 0.0]), R)
    psms = (_psm_at("psm1", H_c_n @ H_n_e1), _psm_at("psm2", H_c_n @ H_n_e2))
    psms[1].jaw = act.JAW_OPEN
    H_e1_n = geo.invert_transform(H_n_e1)
    psms[0].jaw = 2 * math.atan2(RHO, 5e-3)
    psms[0].jaw_setpoint = JAW_SETPOINT_MIN
    st = EpisodeState(alpha_goal=alpha_goal, holder=0, H_e_n=[H_e1_n, None],
                      clamp_ref=[H_e1_n, None], clamp_angle=[psms[0].jaw, math.nan],
                      holds=[True, False], grasp_alpha=[0.6 * math.pi, math.nan], H_c_n=H_c_n)
    return psms, st


CLOSE, OPEN = -act.JAW_SPEED, act.JAW_SPEED


def test_closing_on_a_centred_wire_clamps_at_the_contact_angle():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _handover_scene(alpha2=math.pi)
    for _ in range(10):
        judge.jaw_step(st, psms, 1, CLOSE)
    assert st.holds[1] and not st.over
    # the fingers stop where they first touch the wire: at the edges of the finger (half width
    # w / 2, grown by the wire radius), where the circle has bent R (1 - cos(s / R)) out of the
    # midplane; the jaw angle is 2 atan((rho + sagitta) / d) with the wire 0.1 mm sampled
    w2 = psms[1].jaw_geometry.width / 2
    lo = 2 * math.atan2(RHO + R * (1 - math.cos((w2 - 0.1e-3) / R)), 5e-3)
    hi = 2 * math.atan2(RHO + R * (1 - math.cos((w2 + RHO) / R)), 5e-3)
    assert lo <= psms[1].jaw <= hi
    assert st.grasp_alpha[1] == pytest.approx(math.pi, abs=1e-9)
    # PSM1 opens: its set point leaves the squeeze and passes the wire; the needle passes to
    # PSM2 at the goal
    for _ in range(3):
        judge.jaw_step(st, psms, 0, OPEN)
    assert st.success and st.holder == 1 and st.done_reason is None


def test_handover_away_from_the_goal_is_missed():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _handover_scene(alpha2=math.pi, alpha_goal=math.pi + 4e-3 / R)  # 4 mm of arc
    for _ in range(10):
        judge.jaw_step(st, psms, 1, CLOSE)
    for _ in range(3):
        judge.jaw_step(st, psms, 0, OPEN)
    assert not st.success and st.done_reason == "missed"
    # a looser judge accepts the same grasp
    judge = GraspJudge(JudgeConfig(goal_tolerance=5e-3), R, RHO)
    psms, st = _handover_scene(alpha2=math.pi, alpha_goal=math.pi + 4e-3 / R)
    for _ in range(10):
        judge.jaw_step(st, psms, 1, CLOSE)
    for _ in range(3):
        judge.jaw_step(st, psms, 0, OPEN)
    assert st.success


def test_opening_psm1_with_nothing_else_holding_drops_the_needle():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _handover_scene(alpha2=math.pi)
    judge.jaw_step(st, psms, 0, OPEN)
    judge.jaw_step(st, psms, 0, OPEN)
    assert st.holder == 0 and not st.over      # still squeezing: the set point is inside
    judge.jaw_step(st, psms, 0, OPEN)
    assert st.done_reason == "dropped" and st.holder is None


# -------------------------------------------------------------- PSM2's approach planning
_ONE_GRASP = GraspCandidates(thetas=(math.pi,), phis=(0.0,))  # jaw axis along the plane normal


def _psm2_beside(shift_e: list[float]) -> tuple[Psm, np.ndarray, np.ndarray, np.ndarray]:
    """The handover scene's needle and PSM1, and PSM2 (jaw open, mid-insertion) at the one
    candidate grasp at alpha = pi moved by ``shift_e`` (m, in the grasp's own frame: x the
    closing direction, y the jaw axis); also the needle pose, PSM1's pose and the far
    pre-grasp."""
    H_c_n = geo.make_transform(np.eye(3), [0.0, 0.0, 0.1])
    H_c_e1 = H_c_n @ geo.params_to_pose(np.array([0.6 * math.pi, 5e-3, math.pi,
                                                  math.radians(40)]), R)
    H_c_g = H_c_n @ geo.params_to_pose(np.array([math.pi, _ONE_GRASP.d, math.pi, 0.0]), R)
    start = H_c_g.copy()
    start[:3, 3] += H_c_g[:3, :3] @ np.asarray(shift_e)
    q_mid = np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0])
    psm2 = Psm("psm2", start @ geo.invert_transform(kin.fk(q_mid)))
    psm2.set_state(q_mid, act.JAW_OPEN)
    far = H_c_g.copy()
    far[:3, 3] -= _ONE_GRASP.far * far[:3, 1]
    return psm2, H_c_n, H_c_e1, far


def _judged_transit(psm2: Psm, H_c_n: np.ndarray, far: np.ndarray,
                    clearance: float = 0.0) -> bool:
    """Walk PSM2 with the straight-line servo the actions command (one saturated step at a
    time) to the far pre-grasp and ask the judge, at every pose, whether a finger is in the
    wire (grown by ``clearance``); ``True`` if it never is."""
    judge = GraspJudge(JudgeConfig(), R, RHO + clearance)
    st = EpisodeState(holder=0, holds=[True, False], H_c_n=H_c_n)
    H = psm2.H_c_e
    for _ in range(200):
        err = geo.invert_transform(H) @ far
        if np.linalg.norm(err[:3, 3]) < 0.15e-3:
            return True
        H = H @ act.displacement(act.step_toward(err))
        res = psm2.solve(H)
        assert res.success
        psm2.set_state(res.q, act.JAW_OPEN)
        judge.check_collision(st, (None, psm2))
        if st.done_reason is not None:
            return False
    raise AssertionError("the servo did not reach the far pre-grasp")


@pytest.mark.parametrize("side", [4e-3, -4e-3])
def test_a_transit_that_sweeps_a_finger_through_the_wire_is_refused(side):
    """PSM2 starts beside the goal point with the wire outside its open fingers; the straight
    servo to the far pre-grasp (back along the jaw axis and sideways at once) drags a finger
    tip through the wire, as the judge confirms: the grasp is not offered, though the straight
    line from the far pre-grasp to the grasp is clear."""
    psm2, H_c_n, H_c_e1, far = _psm2_beside([side, 0.0, 0.0])
    args = (H_c_n, math.pi, R, RHO, psm2, H_c_e1, _ONE_GRASP)
    assert feasible_psm2_grasps(*args) == []
    assert not _judged_transit(psm2, H_c_n, far)
    # from behind the far pre-grasp, on the jaw axis, the same grasp is offered and the
    # judge finds the way clear
    psm2, *_ = _psm2_beside([0.0, -25e-3, 0.0])
    assert len(feasible_psm2_grasps(H_c_n, math.pi, R, RHO, psm2, H_c_e1, _ONE_GRASP)) == 1
    assert _judged_transit(psm2, H_c_n, far)


def test_the_wire_margin_applies_to_the_transit():
    """6 mm to the side the transit clears the wire, but by less than 1 mm: a 1 mm margin
    (room for an uncertain estimate) refuses the grasp."""
    psm2, H_c_n, H_c_e1, far = _psm2_beside([6e-3, 0.0, 0.0])
    args = (H_c_n, math.pi, R, RHO, psm2, H_c_e1, _ONE_GRASP)
    assert len(feasible_psm2_grasps(*args)) == 1
    assert feasible_psm2_grasps(*args, wire_margin=1e-3) == []
    assert _judged_transit(psm2, H_c_n, far)
    psm2, *_ = _psm2_beside([6e-3, 0.0, 0.0])
    assert not _judged_transit(psm2, H_c_n, far, clearance=1e-3)


def test_classify_end():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    st = EpisodeState(steps=100, ik_failures=21)
    assert judge.classify_end(st) == "unreachable"
    st = EpisodeState(steps=100, ik_failures=20, missed_close=True)
    assert judge.classify_end(st) == "missed"
    assert judge.classify_end(EpisodeState(steps=100)) == "timeout"


# ---------------------------------------------------------------------- frozen configs
@pytest.mark.parametrize("cls", [JudgeConfig, SceneLayout])
def test_every_threshold_is_a_documented_field(cls):
    docs = cls.field_docs()
    assert docs and all(len(d) > 10 for d in docs.values()), docs


def test_layout_and_judge_configs_validate_and_load(tmp_path):
    with pytest.raises(ConfigError, match="goal_tolerance"):
        JudgeConfig(goal_tolerance=-1.0)
    with pytest.raises(ConfigError, match="psm1_direction"):
        SceneLayout(psm1_direction=(1.0, 2.0))
    path = tmp_path / "judge.yaml"
    path.write_text("goal_tolerance: 2e-3\nmax_drift_rot: 0.1\n")
    cfg = JudgeConfig.from_yaml(path)
    assert cfg.goal_tolerance == 2e-3 and cfg.max_drift_rot == 0.1
    path.write_text("goal_tolerance: 2e-3\ngoal_tol: 1\n")
    with pytest.raises(ConfigError, match=r"judge\.yaml: unknown key\(s\) \['goal_tol'\]"):
        JudgeConfig.from_yaml(path)


def _servo_walk(H_now: np.ndarray, H_grasp: np.ndarray, cands: GraspCandidates,
                max_steps: int = 60) -> list[list[np.ndarray]]:
    """The poses the policy-side servo visits (``converged``, ``step_toward``,
    ``displacement``, the functions the planner's actions use), leg by leg."""
    from regrasp_env.task import approach_waypoints, converged

    legs, H = [], H_now.copy()
    for target in approach_waypoints(H_grasp, cands):
        leg = []
        for _ in range(max_steps):
            err = geo.invert_transform(H) @ target
            if converged(err, cands.servo_pos_tol, cands.servo_rot_tol):
                break
            H = H @ act.displacement(act.step_toward(err))
            leg.append(H)
        legs.append(leg)
    return legs


def test_approach_legs_are_the_poses_the_servo_visits():
    """The planner's closed-form servo path visits the poses the actions' servo visits, step
    for step, from starts that need a long turn, a short one and none."""
    from regrasp_env.task import approach_legs

    cands = GraspCandidates()
    grasp = geo.make_transform(np.eye(3), [0.0, 0.0, 0.1])
    rng = np.random.default_rng(0)
    for turn in (2.5, 0.3, 0.0):
        axis = rng.normal(size=3)
        start = geo.make_transform(geo.exp_so3(turn * axis / np.linalg.norm(axis)),
                                   [0.01, -0.02, 0.08])
        ours, ref = approach_legs(start, grasp, cands), _servo_walk(start, grasp, cands)
        assert [len(leg) for leg in ours] == [len(leg) for leg in ref]
        assert sum(len(leg) for leg in ours) > 20
        for a, b in zip(sum(ours, []), sum(ref, []), strict=True):
            np.testing.assert_allclose(a, b, atol=1e-12)


def test_the_plan_cache_gives_the_grasps_found_without_it():
    """A planner's sequence of calls on one scene (margins shrinking, wide and narrow capture)
    finds with a :class:`PlanCache` the grasps it finds without one, and a cache carried over
    to another scene is not used stale."""
    from regrasp_env.env import NeedleRegraspEnv
    from regrasp_env.task import PlanCache

    env = NeedleRegraspEnv(info_level="full")
    cache = PlanCache()
    calls = [(m, jaw) for m in (2e-3, 1e-3, 0.0) for jaw in (act.JAW_MAX, None)]
    found = 0
    for seed in range(3):
        env.reset(seed=seed)
        st, (psm1, psm2) = env.state, env.psms
        args = (st.H_c_n, st.alpha_goal, env.needle_radius, env.wire_radius, psm2, psm1.H_c_e)
        for margin, jaw in calls:
            cands = env.scene_candidates.replace(capture_jaw=jaw)
            kw = dict(max_results=2, tools=env.tools, q1=psm1.q, jaw1=psm1.jaw,
                      wire_margin=margin)
            plain = feasible_psm2_grasps(*args, cands, **kw)
            cached = feasible_psm2_grasps(*args, cands, cache=cache, **kw)
            assert [r.params.tolist() for r in cached] == [r.params.tolist() for r in plain]
            for a, b in zip(cached, plain, strict=True):
                np.testing.assert_array_equal(a.q, b.q)
            found += len(plain)
    assert found > 0


def _clear_forward(tools, q1, jaw1, q2, legs, cands) -> bool:
    """The approach's tool clearance walked the way the servo goes (pose by pose from PSM2's
    start, then the closing at the grasp): the reference for the planner's backward check."""
    tol = cands.min_tool_clearance
    q = np.asarray(q2, dtype=float)
    for i, leg in enumerate(legs):
        jaws = cands.insert_openings() if i == len(legs) - 1 else (cands.open_jaw,)
        for H in leg:
            res = kin.ik(H, q_ref=q)
            if not res.success:
                return False
            q = res.q
            if any(tools.distance(q1, jaw1, q, jaw, margin=tol) < tol for jaw in jaws):
                return False
    return all(tools.distance(q1, jaw1, q, jaw, margin=tol) >= tol
               for jaw in (0.5 * cands.capture_opening, 0.0))


def test_the_approach_clearance_checked_backwards_decides_as_walked_forwards():
    """The planner checks the approach's clearance from the grasp backwards (a refusal costs a
    few queries); over every candidate of three reset scenes, at both captures, it accepts and
    refuses the candidates that a walk along the servo's way accepts and refuses."""
    from regrasp_env.env import NeedleRegraspEnv
    from regrasp_env.task import _approach_clear, approach_legs

    env = NeedleRegraspEnv(info_level="full")
    verdicts = set()
    for seed in range(3):
        env.reset(seed=seed)
        st, (psm1, psm2) = env.state, env.psms
        H_n_e = geo.params_to_pose(env.scene_candidates.params(st.alpha_goal), env.needle_radius)
        H_b_e = psm2.H_base_c @ st.H_c_n @ H_n_e
        for jaw in (None, act.JAW_MAX):
            cands = env.scene_candidates.replace(capture_jaw=jaw)
            for H in H_b_e[::3]:
                legs = approach_legs(kin.fk(psm2.q), H, cands)
                ours = _approach_clear(env.tools, psm1.q, psm1.jaw, psm2.q, legs, cands)
                assert ours == _clear_forward(env.tools, psm1.q, psm1.jaw, psm2.q, legs, cands)
                verdicts.add(ours)
    assert verdicts == {True, False}


class _OneContact:
    """A stand-in for the tool model: the tools touch only at PSM2's joints ``q`` (and, if
    given, only at jaw angle ``jaw``); everywhere else they are far apart."""

    def __init__(self, q: np.ndarray, jaw: float | None = None) -> None:
        self.q, self.jaw = q, jaw

    def distance(self, q1, jaw1, q2, jaw2, margin=1e-3):
        touch = np.array_equal(q2, self.q) and (self.jaw is None or jaw2 == self.jaw)
        return -1e-4 if touch else math.inf


def test_the_backward_clearance_check_refuses_a_contact_anywhere_on_the_way():
    """A single contact anywhere along the approach (the transit's first pose, the middle of
    the way, the last leg at its widest opening only, the grasp) refuses it, as walking the
    servo's way does; without one it is accepted."""
    from regrasp_env.env import NeedleRegraspEnv
    from regrasp_env.task import _approach_clear, approach_legs

    env = NeedleRegraspEnv(info_level="full")
    env.reset(seed=0)
    st, (psm1, psm2) = env.state, env.psms
    cands = env.scene_candidates.replace(capture_jaw=act.JAW_MAX)
    found = feasible_psm2_grasps(st.H_c_n, st.alpha_goal, env.needle_radius, env.wire_radius,
                                 psm2, psm1.H_c_e, cands, max_results=1)
    legs = approach_legs(kin.fk(psm2.q), psm2.H_base_c @ st.H_c_n @ found[0].H_n_e, cands)
    chain, q = [], psm2.q
    for H in (H for leg in legs for H in leg):
        q = kin.ik(H, q_ref=q).q
        chain.append(q)
    n_last = len(chain) - len(legs[-1])
    cases = [(_OneContact(chain[0]), False), (_OneContact(chain[len(chain) // 2]), False),
             (_OneContact(chain[n_last], act.JAW_MAX), False),
             (_OneContact(chain[n_last - 1], act.JAW_MAX), True),   # 40 deg before the last leg
             (_OneContact(chain[-1], 0.0), False), (_OneContact(np.zeros(6)), True)]
    for tools, clear in cases:
        args = (tools, psm1.q, psm1.jaw, psm2.q, legs, cands)
        assert _approach_clear(*args) is clear
        assert _clear_forward(*args) is clear
