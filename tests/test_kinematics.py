"""PSM kinematics: URDF (PyBullet) vs an independent modified-DH FK vs regrasp_env.kinematics.

The reference FK below is written from DESIGN.md section 2 directly (generic Craig chain, table
retyped here), so a wrong constant or a wrong closed form in ``regrasp_env.kinematics`` or in the
generated URDF shows up as a mismatch.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from pybullet_utils.bullet_client import BulletClient

from regrasp_env import kinematics as K

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / "urdf" / "psm.urdf"

DEG = math.pi / 180.0
# DESIGN.md section 2, retyped: (type, a_{i-1}, alpha_{i-1}, d_i (constant part), theta offset).
REF_DH = [
    ("R", 0.0, math.pi / 2, 0.0, math.pi / 2),
    ("R", 0.0, -math.pi / 2, 0.0, -math.pi / 2),
    ("P", 0.0, math.pi / 2, -0.4318, 0.0),
    ("R", 0.0, 0.0, 0.4162, 0.0),
    ("R", 0.0, -math.pi / 2, 0.0, -math.pi / 2),
    ("R", 0.0091, -math.pi / 2, 0.0, -math.pi / 2),
]
REF_LO = np.array([-91 * DEG, -53 * DEG, 0.0, -260 * DEG, -80 * DEG, -80 * DEG])
REF_HI = np.array([91 * DEG, 53 * DEG, 0.24, 260 * DEG, 80 * DEG, 80 * DEG])
ARM_JOINTS = ("outer_yaw", "outer_pitch", "insertion", "tool_roll", "wrist_pitch", "wrist_yaw")


# ------------------------------------------------------------------------------------------
# Independent reference: generic modified-DH chain, batched.
# ------------------------------------------------------------------------------------------
def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([o, z, z, z], -1), np.stack([z, c, -s, z], -1), np.stack([z, s, c, z], -1),
         np.stack([z, z, z, o], -1)], -2)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([c, -s, z, z], -1), np.stack([s, c, z, z], -1), np.stack([z, z, o, z], -1),
         np.stack([z, z, z, o], -1)], -2)


def _trans(x, y, z):
    x, y, z = np.broadcast_arrays(x, y, z)
    H = np.zeros(x.shape + (4, 4))
    H[...] = np.eye(4)
    H[..., 0, 3], H[..., 1, 3], H[..., 2, 3] = x, y, z
    return H


def ref_fk(q, upto=6):
    """H_0_upto of the modified-DH chain; the tool tip {e} is DH frame 6 (see test below)."""
    q = np.asarray(q, dtype=float)
    H = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4)).copy()
    for i, (jt, a, alpha, d, off) in enumerate(REF_DH[:upto]):
        qi = q[..., i]
        theta = off + (qi if jt == "R" else 0.0 * qi)
        di = d + (qi if jt == "P" else 0.0 * qi)
        H = H @ _rot_x(np.full_like(qi, alpha)) @ _trans(a, 0.0 * qi, 0.0 * qi) @ _rot_z(
            theta) @ _trans(0.0 * qi, 0.0 * qi, di)
    return H


def rot_angle(Ra, Rb):
    """Angle of Ra^T Rb, batched, robust near 0."""
    E = np.swapaxes(Ra, -1, -2) @ Rb
    w = np.stack([E[..., 2, 1] - E[..., 1, 2], E[..., 0, 2] - E[..., 2, 0],
                  E[..., 1, 0] - E[..., 0, 1]], -1)
    c = 0.5 * (np.trace(E, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(0.5 * np.linalg.norm(w, axis=-1), c)


def random_q(rng, n):
    return rng.uniform(REF_LO, REF_HI, size=(n, 6))


# ------------------------------------------------------------------------------------------
# PyBullet fixture
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim():
    client = BulletClient(connection_mode=p.DIRECT)
    body = client.loadURDF(str(URDF), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE)
    joints, links = {}, {}
    for j in range(client.getNumJoints(body)):
        info = client.getJointInfo(body, j)
        joints[info[1].decode()] = j
        links[info[12].decode()] = j
    yield client, body, joints, links
    client.disconnect()


def _set_q(client, body, joints, q, jaw=None):
    for name, v in zip(ARM_JOINTS, q, strict=True):
        client.resetJointState(body, joints[name], float(v))
    if jaw is not None:
        client.resetJointState(body, joints["jaw_left"], jaw / 2)
        client.resetJointState(body, joints["jaw_right"], jaw / 2)


def _link_pose(client, body, link):
    st = client.getLinkState(body, link, computeForwardKinematics=True)
    H = np.eye(4)
    H[:3, :3] = np.reshape(client.getMatrixFromQuaternion(st[5]), (3, 3))
    H[:3, 3] = st[4]
    return H


# ------------------------------------------------------------------------------------------
# Constants
# ------------------------------------------------------------------------------------------
def test_constants_match_design():
    assert len(K.DH_TABLE) == 6
    for row, (jt, a, alpha, d, off) in zip(K.DH_TABLE, REF_DH, strict=True):
        assert row.joint_type == ("prismatic" if jt == "P" else "revolute")
        assert (row.a, row.alpha, row.d, row.theta_offset) == pytest.approx((a, alpha, d, off))
    np.testing.assert_allclose(K.JOINT_LIMITS[0], REF_LO)
    np.testing.assert_allclose(K.JOINT_LIMITS[1], REF_HI)
    assert K.JAW_LIMITS == pytest.approx((-20 * DEG, 80 * DEG))
    assert K.JAW_LENGTH == 0.0102 and K.PITCH_TO_YAW == 0.0091
    assert K.JOINT_NAMES == ARM_JOINTS


def test_limit_helpers():
    q = np.array([[2.0, -2.0, 0.5, 0.0, 0.0, 0.0], [0.1, 0.1, 0.1, 0.1, 0.1, 0.1]])
    assert list(K.within_limits(q)) == [False, True]
    c = K.clip_to_limits(q)
    assert K.within_limits(c).all()
    np.testing.assert_allclose(c[0, :3], [91 * DEG, -53 * DEG, 0.24])


# ------------------------------------------------------------------------------------------
# FK: PyBullet URDF == independent DH == regrasp_env.kinematics.fk
# ------------------------------------------------------------------------------------------
def test_urdf_fk_matches_independent_dh(sim):
    client, body, joints, links = sim
    rng = np.random.default_rng(0)
    Q = random_q(rng, 1000)
    H_ref = ref_fk(Q)
    tip = links["tool_tip"]
    H_pb = np.empty_like(H_ref)
    for k, q in enumerate(Q):
        _set_q(client, body, joints, q)
        H_pb[k] = _link_pose(client, body, tip)
    pos_err = np.linalg.norm(H_pb[:, :3, 3] - H_ref[:, :3, 3], axis=-1)
    ang_err = rot_angle(H_pb[:, :3, :3], H_ref[:, :3, :3])
    assert pos_err.max() < 1e-6, pos_err.max()
    assert ang_err.max() < 1e-6, ang_err.max()


def test_urdf_intermediate_links_are_dh_frames(sim):
    """Every URDF arm link frame is its DH frame (what the generator promises)."""
    client, body, joints, links = sim
    rng = np.random.default_rng(1)
    names = ("outer_yaw_link", "outer_pitch_link", "insertion_link", "tool_roll_link",
             "wrist_pitch_link", "wrist_yaw_link")
    for q in random_q(rng, 50):
        _set_q(client, body, joints, q)
        for i, name in enumerate(names):
            H = _link_pose(client, body, links[name])
            np.testing.assert_allclose(H, ref_fk(q, upto=i + 1), atol=1e-6)


def test_fk_matches_independent_dh():
    rng = np.random.default_rng(2)
    Q = random_q(rng, 1000)
    np.testing.assert_allclose(K.fk(Q), ref_fk(Q), atol=1e-12)
    # Single configuration (scalar fast path) and extra batch dimensions.
    np.testing.assert_allclose(K.fk(Q[0]), ref_fk(Q[0]), atol=1e-12)
    assert K.fk(Q.reshape(10, 100, 6)).shape == (10, 100, 4, 4)
    np.testing.assert_allclose(K.fk(Q.reshape(10, 100, 6)).reshape(1000, 4, 4), K.fk(Q))
    # Beyond the limits too (fk is pure geometry).
    Qw = rng.uniform(-7, 7, size=(100, 6))
    np.testing.assert_allclose(K.fk(Qw), ref_fk(Qw), atol=1e-12)


def test_fk_rotation_is_proper():
    Q = random_q(np.random.default_rng(3), 500)
    R = K.fk(Q)[:, :3, :3]
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_array_equal(K.fk(Q)[:, 3], np.broadcast_to([0, 0, 0, 1.0], (500, 4)))


# ------------------------------------------------------------------------------------------
# Geometry facts of the tool-tip frame {e}
# ------------------------------------------------------------------------------------------
def test_tip_at_zero():
    H = K.fk(np.zeros(6))
    # Shaft along -z of the RCM frame at q = 0 (dVRK convention); the jaw pivot sits
    # q3 - 0.4318 + 0.4162 + 0.0091 = -0.0065 m along the insertion direction, i.e. 6.5 mm
    # behind the RCM; the jaw points along the shaft, into the patient.
    np.testing.assert_allclose(H[:3, 1], [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(H[:3, 3], [0, 0, 0.0065], atol=1e-15)
    assert np.linalg.det(H[:3, :3]) == pytest.approx(1.0)


def test_jaw_points_along_shaft_away_from_rcm():
    """With the wrist straight, y_e is the insertion direction and the pivot is on the shaft."""
    rng = np.random.default_rng(4)
    for q in random_q(rng, 200):
        q[4] = q[5] = 0.0
        H = K.fk(q)
        # Insertion direction measured independently: how the pivot moves when q3 grows.
        dq = np.zeros(6)
        dq[2] = 0.01
        ins = (K.fk(q + dq)[:3, 3] - H[:3, 3]) / 0.01
        np.testing.assert_allclose(np.linalg.norm(ins), 1.0, atol=1e-9)
        np.testing.assert_allclose(H[:3, 1], ins, atol=1e-9)
        # Pivot on the shaft line through the RCM, at signed distance q3 - 0.0065.
        np.testing.assert_allclose(H[:3, 3], (q[2] - 0.4318 + 0.4162 + 0.0091) * ins, atol=1e-12)
    # Inserted (q3 = 0.1): the jaw tips are farther from the RCM than the pivot.
    H = K.fk([0.2, -0.3, 0.1, 1.0, 0.0, 0.0])
    tips = H[:3, 3] + K.JAW_LENGTH * H[:3, 1]
    assert np.linalg.norm(tips) == pytest.approx(np.linalg.norm(H[:3, 3]) + K.JAW_LENGTH)


def test_tip_frame_axes_vs_urdf_joints(sim):
    """z_e is along the wrist-yaw axis, y_e yaws about it with q6, x_e = y_e x z_e."""
    client, body, joints, links = sim
    rng = np.random.default_rng(5)
    yaw_axis_local = np.array(client.getJointInfo(body, joints["wrist_yaw"])[13])
    for q in random_q(rng, 50):
        _set_q(client, body, joints, q)
        H_yaw = _link_pose(client, body, links["wrist_yaw_link"])
        H_tip = _link_pose(client, body, links["tool_tip"])
        yaw_axis = H_yaw[:3, :3] @ yaw_axis_local
        assert abs(abs(H_tip[:3, 2] @ yaw_axis) - 1.0) < 1e-9
        np.testing.assert_allclose(H_tip[:3, 3], H_yaw[:3, 3], atol=1e-9)  # origin at the pivot
        np.testing.assert_allclose(np.cross(H_tip[:3, 1], H_tip[:3, 2]), H_tip[:3, 0], atol=1e-9)
        # Changing q6 rotates y_e about the yaw axis and leaves the yaw axis where it is.
        q2 = q.copy()
        q2[5] = q[5] + 0.3 if q[5] < 0 else q[5] - 0.3
        H2 = K.fk(q2)  # (PyBullet link frames agree with numpy to ~1e-7, see the FK test)
        np.testing.assert_allclose(H2[:3, 2], H_tip[:3, 2], atol=1e-6)
        np.testing.assert_allclose(H2[:3, 3], H_tip[:3, 3], atol=1e-6)
        assert math.acos(np.clip(H2[:3, 1] @ H_tip[:3, 1], -1, 1)) == pytest.approx(0.3, abs=1e-6)
    np.testing.assert_array_equal(K.H_6_TIP, np.eye(4))


def test_jaw_opening_angle(sim):
    client, body, joints, links = sim
    q = np.array([0.2, -0.1, 0.12, 0.7, 0.3, -0.4])
    for jaw in np.linspace(K.JAW_LIMITS[0], K.JAW_LIMITS[1], 11):
        _set_q(client, body, joints, q, jaw=jaw)
        H_tip = _link_pose(client, body, links["tool_tip"])
        d_left = _link_pose(client, body, links["jaw_left"])[:3, 1]
        d_right = _link_pose(client, body, links["jaw_right"])[:3, 1]
        between = math.acos(np.clip(d_left @ d_right, -1.0, 1.0))
        assert between == pytest.approx(abs(jaw), abs=1e-6)
        # Symmetric about y_e in the x_e y_e plane; a positive angle opens jaw_right toward +x_e.
        R = H_tip[:3, :3]
        h = jaw / 2
        np.testing.assert_allclose(R.T @ d_right, [math.sin(h), math.cos(h), 0.0], atol=1e-6)
        np.testing.assert_allclose(R.T @ d_left, [-math.sin(h), math.cos(h), 0.0], atol=1e-6)
    # The jaw joints allow the full jaw range (each jaw +-jaw/2).
    for name in ("jaw_left", "jaw_right"):
        info = client.getJointInfo(body, joints[name])
        assert info[8] <= K.JAW_LIMITS[0] / 2 + 1e-12 and info[9] >= K.JAW_LIMITS[1] / 2 - 1e-12


def test_jaw_boxes(sim):
    """Jaw collision boxes: 10.2 mm along y_e, 2 mm along z_e, 0.8 mm along x_e, inner face on
    the midplane when closed."""
    client, body, joints, links = sim
    _set_q(client, body, joints, np.zeros(6), jaw=0.0)
    H_tip = _link_pose(client, body, links["tool_tip"])
    for name, side in (("jaw_left", -1.0), ("jaw_right", 1.0)):
        link = links[name]
        (shape,) = client.getCollisionShapeData(body, link)
        assert shape[2] == p.GEOM_BOX
        np.testing.assert_allclose(shape[3], [0.0008, 0.0102, 0.002], atol=1e-12)
        # Collision frame is given relative to the link's inertial (COM) frame.
        st = client.getLinkState(body, link, computeForwardKinematics=True)
        R_com = np.reshape(client.getMatrixFromQuaternion(st[1]), (3, 3))
        centre_w = np.asarray(st[0]) + R_com @ np.asarray(shape[5])
        centre_e = H_tip[:3, :3].T @ (centre_w - H_tip[:3, 3])
        np.testing.assert_allclose(centre_e, [side * 0.0004, 0.0051, 0.0], atol=1e-9)


def test_every_link_has_explicit_inertial(sim):
    client, body, joints, links = sim
    text = URDF.read_text()
    assert text.count("<link ") == text.count("<inertial>")
    # Loaded with URDF_USE_INERTIA_FROM_FILE, PyBullet keeps our small masses.
    assert client.getDynamicsInfo(body, links["jaw_left"])[0] == pytest.approx(0.0005)
    assert client.getDynamicsInfo(body, links["tool_tip"])[0] == 0.0


# ------------------------------------------------------------------------------------------
# IK
# ------------------------------------------------------------------------------------------
def test_ik_round_trip():
    # Uniform random joints: the singular sets of the closed form (RCM on the wrist-yaw axis
    # line, wrist-pitch point exactly at the RCM) have measure zero and are not hit; they are
    # tested separately below.
    rng = np.random.default_rng(6)
    Q = random_q(rng, 1000)
    H = ref_fk(Q)
    n_behind = 0
    for q, Ht in zip(Q, H, strict=True):
        res = K.ik(Ht)
        assert res.success, (q, res.reason)
        assert res.reason == ""
        assert K.within_limits(res.q, tol=0.0)
        Hs = ref_fk(res.q)
        assert np.linalg.norm(Hs[:3, 3] - Ht[:3, 3]) < 1e-4
        assert rot_angle(Hs[:3, :3], Ht[:3, :3]) < 0.5 * DEG
        assert res.pos_err_m < 1e-6 and res.rot_err_rad < 1e-6
        # With q_ref = the true q the true solution comes back.
        res2 = K.ik(Ht, q_ref=q)
        assert res2.success
        np.testing.assert_allclose(res2.q, q, atol=1e-7)
        n_behind += q[2] < 0.0156  # wrist-pitch point behind the RCM (the "-|P5|" branch)
    assert n_behind > 20


def test_ik_prefers_solution_near_reference():
    q = np.array([0.1, 0.2, 0.1, 170 * DEG, 0.2, 0.3])
    H = K.fk(q)
    alt = q.copy()
    alt[3] -= 2 * math.pi  # -190 deg: the same pose, also within +-260 deg
    assert K.ik(H, q_ref=q).q[3] == pytest.approx(q[3])
    assert K.ik(H, q_ref=alt).q[3] == pytest.approx(alt[3])


@pytest.mark.parametrize(
    ("q", "joint"),
    [
        ([0.3, 0.2, 0.30, 0.2, 0.1, 0.1], "q3"),  # beyond maximum insertion
        ([0.3, 0.2, -0.05, 0.2, 0.1, 0.1], "q3"),  # pivot far behind the RCM
        ([0.3, 0.2, 0.1, 0.2, 100 * DEG, 0.1], "q5"),
        ([0.3, 0.2, 0.1, 0.2, 0.1, -95 * DEG], "q6"),
        ([0.3, 70 * DEG, 0.1, 0.2, 0.1, 0.1], "q2"),
        ([100 * DEG, 0.2, 0.1, 0.2, 0.1, 0.1], "q1"),
    ],
)
def test_ik_out_of_workspace(q, joint):
    H = ref_fk(np.array(q, dtype=float))
    res = K.ik(H)
    assert not res.success
    assert res.reason.startswith(f"out of workspace: joint limit {joint} "), res.reason
    assert K.within_limits(res.q, tol=0.0)  # a safe command, and not the requested pose
    assert res.pos_err_m > 1e-4 or res.rot_err_rad > 1e-3


@pytest.mark.parametrize("joint", [0, 1, 2, 4, 5])
def test_a_pose_just_past_a_joint_limit_gives_its_solution_clamped_onto_the_limit(joint):
    # The pose of a known configuration with one joint 0.02 (rad or m) past its upper limit:
    # its geometric solution is that configuration, so the clamped set point is it with that
    # joint on the limit and every other joint unchanged.
    q = np.array([0.3, 0.2, 0.12, 0.2, 0.1, 0.1])
    q[joint] = REF_HI[joint] + 0.02
    res = K.ik(ref_fk(q), q_ref=q)
    assert not res.success and res.at_limit, res.reason
    expected = q.copy()
    expected[joint] = REF_HI[joint]
    np.testing.assert_allclose(res.q, expected, atol=1e-9)


def test_the_clamped_set_point_is_the_solution_nearest_the_reference():
    # Both x5 branches of a pose past the wrist-yaw limit violate a limit; the one returned is
    # the one the arm stands next to (q_ref), not another branch.
    q = np.array([0.3, 0.2, 0.12, 0.2, 0.1, -82 * DEG])
    near = q.copy()
    near[5] = -79.5 * DEG
    res = K.ik(ref_fk(q), q_ref=near)
    assert res.at_limit
    np.testing.assert_allclose(res.q[:5], q[:5], atol=1e-9)
    assert res.q[5] == pytest.approx(REF_LO[5])
    # The outer roll's q4 +- 2 pi twins break the wrist limit equally; the arm's own is kept.
    q[3] = 200 * DEG
    for q4_ref in (200 * DEG, -160 * DEG):
        near[3] = q4_ref
        res = K.ik(ref_fk(q), q_ref=near)
        assert res.at_limit and res.q[3] == pytest.approx(q4_ref)


def test_no_geometric_solution_is_not_at_a_limit():
    assert not K.ik(np.full((4, 4), np.nan)).at_limit
    bad = K.fk(np.zeros(6))
    bad[:3, :3] *= 1.1
    assert not K.ik(bad).at_limit
    q = np.array([0.3, 0.2, 0.1, 0.2, 0.1, 0.1])
    assert not K.ik(K.fk(q), q_ref=q).at_limit  # a success is not at a limit either


def test_ik_far_away_and_malformed_poses_do_not_raise():
    H = K.fk(np.array([0.3, 0.2, 0.24, 0.2, 0.1, 0.1]))
    H[:3, 3] += 0.05 * H[:3, 1]  # 5 cm beyond full insertion along the jaw
    res = K.ik(H)
    assert not res.success and "q3" in res.reason
    H = K.fk(np.zeros(6))
    H[:3, 3] = [0.0, 0.0, 0.5]  # far behind the RCM
    res = K.ik(H)
    assert not res.success and res.reason
    bad = K.fk(np.zeros(6))
    bad[:3, :3] *= 1.1
    res = K.ik(bad)
    assert not res.success and "rotation" in res.reason
    mirrored = K.fk(np.zeros(6))
    mirrored[:3, 0] *= -1.0
    assert not K.ik(mirrored).success
    res = K.ik(np.full((4, 4), np.nan))
    assert not res.success and res.reason
    with pytest.raises(ValueError):
        K.ik(np.eye(3))


def test_ik_singular_configurations():
    # Wrist-pitch point exactly at the RCM (q3 = 0.4318 - 0.4162): the shaft direction is
    # free in the (x5, z6) plane; IK takes q_ref's q5 and still reaches the pose.
    q = np.array([0.3, 0.2, 0.4318 - 0.4162, 0.2, 0.1, 0.1])
    H = K.fk(q)
    for q_ref in (None, q):
        res = K.ik(H, q_ref=q_ref)
        assert res.success, res.reason
        np.testing.assert_allclose(K.fk(res.q), H, atol=1e-9)
    # Jaw pivot exactly at the RCM with the wrist straight: RCM on the yaw-axis line.
    q = np.array([0.3, 0.2, 0.4318 - 0.4162 - 0.0091, 0.2, 0.0, 0.1])
    H = K.fk(q)
    res = K.ik(H, q_ref=q)
    assert res.success, res.reason
    np.testing.assert_allclose(K.fk(res.q), H, atol=1e-9)


# ------------------------------------------------------------------------------------------
# Generated URDF is current
# ------------------------------------------------------------------------------------------
def test_committed_urdf_equals_generator_output():
    from regrasp_env.urdf_model import build_urdf

    assert URDF.read_text() == build_urdf(), "run: python scripts/make_psm_urdf.py"
