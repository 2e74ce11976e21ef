"""Grasp mechanics of the judge against geometry: a closing needle driver clamps the wire it
touches and squeezes it onto its midplane; clamps that cannot hold let the wire slip out."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrasp_env import actions as act
from regrasp_env import geometry as geo
from regrasp_env import kinematics as kin
from regrasp_env.psm import Psm
from regrasp_env.task import JAW_SETPOINT_MIN, EpisodeState, GraspJudge, JudgeConfig

R = geo.DEFAULT_NEEDLE_RADIUS
RHO = geo.WIRE_RADIUS
CLOSE, OPEN = -act.JAW_SPEED, act.JAW_SPEED
ALPHA2 = math.pi


def _psm_at(name, H_c_e):
    return Psm(name, H_c_e @ geo.invert_transform(kin.fk(np.zeros(6))))


def _scene(H_e2_offset=None, d2=5e-3, alpha_goal=ALPHA2):
    """PSM1 holds the needle at 0.6 pi; PSM2's open jaw is above the needle plane at the contact
    grasp (alpha = pi, d2, phi = 0: the jaw axis along the plane's normal), moved by
    ``H_e2_offset`` (a motion of the needle in PSM2's frame)."""
    H_c_n = geo.make_transform(np.eye(3), [0.0, 0.0, 0.1])
    H_n_e1 = geo.params_to_pose(np.array([0.6 * math.pi, 5e-3, math.pi, math.radians(40)]), R)
    H_n_e2 = geo.params_to_pose(np.array([ALPHA2, d2, math.pi, 0.0]), R)
    H_c_e2 = H_c_n @ H_n_e2
    if H_e2_offset is not None:  # move the needle, not PSM2: the needle follows PSM1
        H_c_n = H_c_e2 @ H_e2_offset @ geo.invert_transform(H_n_e2)
    psm1 = _psm_at("psm1", H_c_n @ H_n_e1)
    psm2 = _psm_at("psm2", H_c_e2)
    psm2.jaw = psm2.jaw_setpoint = act.JAW_OPEN
    H_e1_n = geo.invert_transform(H_n_e1)
    psm1.jaw, psm1.jaw_setpoint = 0.08, JAW_SETPOINT_MIN
    st = EpisodeState(alpha_goal=alpha_goal, holder=0, H_e_n=[H_e1_n, None],
                      clamp_ref=[H_e1_n, None], clamp_angle=[0.08, math.nan],
                      holds=[True, False], grasp_alpha=[0.6 * math.pi, math.nan], H_c_n=H_c_n)
    return (psm1, psm2), st


def _close(judge, psms, st, steps=8):
    for _ in range(steps):
        judge.jaw_step(st, psms, 1, CLOSE)


def _needle_point_in_ee(H_e_n, g):
    return H_e_n[:3, :3] @ geo.needle_points(g, R) + H_e_n[:3, 3]


def _shift(x=0.0, y=0.0, z=0.0):
    return geo.make_transform(np.eye(3), [x, y, z])


def _turn_about_jaw_axis(angle, d2=5e-3):
    """A rotation of the needle by ``angle`` about PSM2's jaw axis through the grasped point."""
    p = np.array([0.0, d2, 0.0])
    return (geo.make_transform(np.eye(3), p)
            @ geo.make_transform(Rotation.from_rotvec([0.0, angle, 0.0]).as_matrix())
            @ geo.make_transform(np.eye(3), -p))


@pytest.mark.parametrize("offset", [0.5e-3, -0.5e-3])
def test_wire_off_the_midplane_is_clamped_and_squeezed_onto_it(offset):
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _scene(_shift(x=offset))
    _close(judge, psms, st)
    assert st.holds[1] and not st.over
    g = st.grasp_alpha[1]
    assert abs(g - ALPHA2) * R < 0.1e-3          # the middle of the clamped segment
    # seated: the clamped point on the midplane, where it was along and across the finger
    seated = st.H_e_n[1]
    p = _needle_point_in_ee(seated, g)
    before = _needle_point_in_ee(st.clamp_ref[1], g)
    assert abs(p[0]) < 1e-9
    np.testing.assert_allclose(p[1:], before[1:], atol=1e-9)
    assert abs(before[0] - offset) < 1e-5
    # and the needle's relative pose at the clamp is the one of first contact
    np.testing.assert_allclose(st.clamp_ref[1], st.needle_in(psms[1]), atol=1e-12)


def test_oblique_wire_is_turned_into_the_midplane():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _scene(_turn_about_jaw_axis(math.radians(10)))
    _close(judge, psms, st)
    assert st.holds[1]
    g = st.grasp_alpha[1]
    t_before = st.clamp_ref[1][:3, :3] @ geo.needle_tangents(g)
    t_after = st.H_e_n[1][:3, :3] @ geo.needle_tangents(g)
    assert abs(math.degrees(math.asin(abs(t_before[0]))) - 10.0) < 1.0   # it was 10 deg oblique
    assert abs(t_after[0]) < 1e-9                                       # now in the midplane
    # turned about the clamped point, which keeps its place
    p_before = _needle_point_in_ee(st.clamp_ref[1], g)
    p_after = _needle_point_in_ee(st.H_e_n[1], g)
    np.testing.assert_allclose(p_after[1:], p_before[1:], atol=1e-9)


def test_too_oblique_a_wire_slips_out_and_the_jaw_shuts():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _scene(_turn_about_jaw_axis(math.radians(45)))
    _close(judge, psms, st)
    assert not st.holds[1] and st.slipped[1] and not st.over
    assert psms[1].jaw == 0.0                    # closed through: the encoder shows it
    assert st.missed_close
    # a looser judge would seat it
    judge = GraspJudge(JudgeConfig(max_seat_rotation=math.radians(50)), R, RHO)
    psms, st = _scene(_turn_about_jaw_axis(math.radians(45)))
    _close(judge, psms, st)
    assert st.holds[1] and psms[1].jaw > 0.0


def test_wire_at_the_finger_tip_slips_out():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _scene(d2=kin.JAW_LENGTH - 0.2e-3)    # 0.2 mm from the tips
    _close(judge, psms, st)
    assert not st.holds[1] and st.slipped[1] and psms[1].jaw == 0.0
    # 1 mm further in, the same jaw holds it
    psms, st = _scene(d2=kin.JAW_LENGTH - 1.2e-3)
    _close(judge, psms, st)
    assert st.holds[1] and psms[1].jaw > 0.0


def test_a_refused_clamp_can_be_retried():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _scene(d2=kin.JAW_LENGTH - 0.2e-3)
    _close(judge, psms, st)
    assert st.slipped[1] and psms[1].jaw == 0.0
    for _ in range(6):                            # reopen: the set point climbs out again
        judge.jaw_step(st, psms, 1, OPEN)
    assert not st.slipped[1] and psms[1].jaw > 0.5
    # PSM2 moves 4 mm toward the needle and closes again: the wire now sits well in the jaw
    psms[1].set_state(psms[1].q, psms[1].jaw, psms[1].jaw_setpoint)
    H = psms[1].H_c_e @ _shift(y=4e-3)
    psms[1].__init__("psm2", H @ geo.invert_transform(kin.fk(np.zeros(6))))
    psms[1].jaw = psms[1].jaw_setpoint = act.JAW_OPEN
    _close(judge, psms, st)
    assert st.holds[1] and not st.over


def test_clamp_rests_where_the_fingers_touch_and_squeezes_below():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _scene()
    _close(judge, psms, st, steps=10)
    assert st.holds[1]
    angle = psms[1].jaw
    assert psms[1].jaw_setpoint == JAW_SETPOINT_MIN < angle        # the controller squeezes
    # the set point opening up to the wire keeps the clamp; past it, the wire is let go
    while psms[1].jaw_setpoint + OPEN < angle:
        judge.jaw_step(st, psms, 1, OPEN)
        assert st.holds[1] and psms[1].jaw == angle
    judge.jaw_step(st, psms, 1, OPEN)
    assert not st.holds[1] and psms[1].jaw > angle


def test_drift_is_judged_only_after_the_clamp():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _scene(_shift(x=0.5e-3) @ _turn_about_jaw_axis(math.radians(8)))
    _close(judge, psms, st)
    assert st.holds[1]
    judge.check_second_grasp_drift(st, psms)
    assert st.holds[1]                            # seating is not drift
    # PSM2 then moves 2 mm away along its jaw axis while PSM1 still holds the needle
    H = psms[1].H_c_e @ _shift(y=-2e-3)
    psms[1].__init__("psm2", H @ geo.invert_transform(kin.fk(np.zeros(6))))
    judge.check_second_grasp_drift(st, psms)
    assert not st.holds[1]


def test_handover_after_an_off_axis_clamp_settles_in_the_seat():
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _scene(_shift(x=0.5e-3))
    _close(judge, psms, st)
    for _ in range(3):
        judge.jaw_step(st, psms, 0, OPEN)
    assert st.success and st.holder == 1
    np.testing.assert_allclose(st.needle_in(psms[1]), st.H_e_n[1], atol=1e-12)


def test_a_clamp_made_above_the_seated_angle_keeps_holding_as_the_jaw_closes_on():
    """A wire 1 mm off the midplane meets the closing fingers at about 2 atan(1.2 / 5) = 27 deg;
    seated, they rest at a few degrees: the grip must survive the set point's way down (it is
    lost only when the set point opens past the angle of first contact)."""
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _scene(_shift(x=1.0e-3))
    for _ in range(2):                           # 40 -> 28.5 -> 17 deg: contact, clamp
        judge.jaw_step(st, psms, 1, CLOSE)
    assert st.holds[1] and psms[1].jaw < psms[1].jaw_setpoint
    first_contact = st.clamp_angle[1]
    assert first_contact == pytest.approx(2 * math.atan2(1.0e-3 + RHO, 5e-3), abs=0.02)
    for _ in range(4):
        judge.jaw_step(st, psms, 1, CLOSE)
        assert st.holds[1] and not st.over
    judge.check_collision(st, psms)
    assert not st.over


def test_a_wire_against_a_finger_at_the_edge_grips_where_the_jaw_is():
    """The jaw wide open (80 deg, the tool's limit) with the wire against one finger at the
    edge of the opening (inside the opening by half the wire's radius, so its first contact
    would be wider than the tool opens): closing grips at once, the fingers rest within the
    tool's limit, and opening the jaw to its limit lets go (the grip's release angle is not
    beyond what the jaw can reach)."""
    psms, st = _scene(_shift(x=5e-3 * math.tan(0.5 * act.JAW_MAX) + 0.5 * RHO))
    psm2 = psms[1]
    psm2.jaw = psm2.jaw_setpoint = act.JAW_MAX
    judge = GraspJudge(JudgeConfig(), R, RHO)
    hit = judge._contact(psm2, st.needle_in(psm2))
    assert hit is not None and hit.stop_angle > act.JAW_MAX      # the case at hand
    judge.jaw_step(st, psms, 1, CLOSE)
    assert st.holds[1]
    assert psm2.jaw <= act.JAW_MAX and st.clamp_angle[1] <= act.JAW_MAX
    for _ in range(20):
        judge.jaw_step(st, psms, 1, OPEN)
    assert psm2.jaw_setpoint == act.JAW_MAX
    assert not st.holds[1] and st.holds[0] and st.holder == 0


def test_fingers_reopening_past_a_wire_that_slipped_out_do_not_collide_with_it():
    """A wire too oblique to seat slips out of the shutting jaw (pushed aside; the needle stays
    where PSM1 holds it, so the shut fingers overlap where it is). Reopening, the fingers pass
    back through that place: no collision until they are clear of it; after that a finger in
    the wire is one again."""
    judge = GraspJudge(JudgeConfig(), R, RHO)
    psms, st = _scene(_turn_about_jaw_axis(math.radians(45)))
    _close(judge, psms, st)
    assert st.slipped[1] and psms[1].jaw == 0.0

    def depth():
        wire = judge.wire_in_ee(st.needle_in(psms[1]))
        return psms[1].finger_penetration(wire, RHO, tol=judge.config.penetration_tol).max()

    overlaps = []
    while psms[1].jaw < act.JAW_OPEN:
        judge.jaw_step(st, psms, 1, OPEN)
        overlaps.append(depth())
        judge.check_collision(st, psms)
        assert not st.over, (psms[1].jaw, overlaps[-1])
    assert max(overlaps[1:]) > 0.3e-3            # opening, the fingers passed through the wire
    assert overlaps[-1] == 0.0 and st.clearing[1]  # clear, but still opening
    judge.jaw_step(st, psms, 1, 0.0)             # the jaw stays open: done
    judge.check_collision(st, psms)
    assert not st.clearing[1] and not st.over
    # clear of it, the open jaw slides sideways (0.1 mm a step) until a finger meets the wire:
    # that is a collision again
    for _ in range(60):
        psms[1].__init__("psm2", psms[1].H_c_e @ _shift(x=0.1e-3)
                         @ geo.invert_transform(kin.fk(np.zeros(6))))
        psms[1].jaw = psms[1].jaw_setpoint = act.JAW_OPEN
        judge.check_collision(st, psms)
        if st.over:
            break
    assert st.over and st.done_reason == "collision"
    assert st.failure_detail == "psm2 finger in the wire"
