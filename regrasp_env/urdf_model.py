"""The PSM model ``urdf/psm.urdf`` as text (:func:`build_urdf`): one da Vinci PSM with a large
needle driver, from our DH table (``python scripts/make_psm_urdf.py`` writes the file; a test
checks that the committed file equals :func:`build_urdf`).

The kinematic chain is built with the modified-DH trick: URDF link i *is* DH frame i, and joint
i's ``<origin>`` is the constant part ``RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_offset_i)
TransZ(d_i)`` of the Craig transform, with ``<axis xyz="0 0 1"/>``; the joint variable then adds
``RotZ(q_i)`` (revolute) or ``TransZ(q_i)`` (prismatic; its origin carries ``TransZ(-0.4318)`` so
that ``d_3 = q3 - 0.4318``). Link ``tool_tip`` is fixed to the wrist-yaw link by ``H_6_TIP`` and is
exactly the end-effector frame {e} of DESIGN section 2.

Shapes are our own primitives, at real metric scale:

* base_link (at the RCM): a small visual marker sphere. outer_pitch_link carries a visual-only
  cannula behind the RCM; insertion_link a visual-only instrument housing at the shaft's back end.
* tool_roll_link: the 8 mm shaft cylinder along the roll axis z4, from the instrument base (DH
  frame 3) through the RCM to 4 mm short of the wrist-pitch axis (visual + collision).
* wrist_pitch_link: a small clevis box between the pitch and yaw axes (visual + collision).
* wrist_yaw_link: a thin yaw pin along z6 (visual + collision; radius 0.8 mm, inside the closed
  jaws, so it does not hit a needle held >= 1 mm from the pivot).
* jaw_left / jaw_right: thin boxes 10.2 mm (along y_e) x 2 mm (along the yaw axis z_e) x 0.8 mm
  (along x_e), inner face on the jaw midplane x_e = 0 when closed. Looking from the pivot along
  y_e with z_e up, jaw_right is on the +x_e side, jaw_left on the -x_e side. Each jaw joint turns
  about the yaw axis with its axis chosen so that a *positive* value opens that jaw; set both to
  jaw/2 (jaw angle in JAW_LIMITS, -20 .. 80 deg, so each joint is limited to -10 .. 40 deg).

Every link has an explicit inertial (small masses, box/cylinder inertia about its centre);
``tool_tip`` is massless (mass 0, zero inertia).
"""


from __future__ import annotations

import math

import numpy as np

SHAFT_RADIUS = 0.004
SHAFT_GAP = 0.004  # shaft ends this far before the wrist-pitch axis
JAW_THICKNESS = 0.0008  # along x_e
JAW_WIDTH = 0.002  # along the yaw axis z_e


def _kinematics():
    from regrasp_env import kinematics

    return kinematics


# ------------------------------------------------------------------------------------------
# Small helpers
# ------------------------------------------------------------------------------------------
def _rotx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rotz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x: float, y: float, z: float) -> np.ndarray:
    H = np.eye(4)
    H[:3, 3] = (x, y, z)
    return H


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)), handling gimbal lock."""
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if abs(math.cos(pitch)) > 1e-9:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:
        roll = math.atan2(-R[1, 2], R[1, 1])
        yaw = 0.0
    return roll, pitch, yaw


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _num(x: float, exact: bool = False) -> str:
    """Float text, tiny values snapped to 0.

    ``exact``: shortest round-trip text (joint origins and limits, so the URDF carries exactly
    the kinematics constants); otherwise 15 significant digits (shapes and inertias: drops binary
    round-off such as 0.0035000000000000005).
    """
    x = float(x)
    if abs(x) < 1e-15:
        return "0"
    if x == int(x) and abs(x) < 1e6:
        return str(int(x))
    return repr(x) if exact else format(x, ".15g")


def _vec(v, exact: bool = False) -> str:
    return " ".join(_num(x, exact) for x in v)


def _origin(H: np.ndarray) -> str:
    rpy = _rpy(H[:3, :3])
    if not np.allclose(_rpy_matrix(*rpy), H[:3, :3], atol=1e-12):
        raise AssertionError("rpy extraction failed")
    return f'<origin xyz="{_vec(H[:3, 3], True)}" rpy="{_vec(rpy, True)}"/>'


def _box_inertia(m: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return (m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12)


def _cyl_inertia(m: float, r: float, length: float) -> tuple[float, float, float]:
    """Solid cylinder along its local z."""
    i = m * (3 * r**2 + length**2) / 12
    return (i, i, m * r**2 / 2)


def _inertial(m: float, xyz, diag, rpy=(0.0, 0.0, 0.0)) -> list[str]:
    ixx, iyy, izz = diag
    return [
        "    <inertial>",
        f'      <origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>',
        f'      <mass value="{_num(m)}"/>',
        f'      <inertia ixx="{_num(ixx)}" ixy="0" ixz="0" iyy="{_num(iyy)}" iyz="0" '
        f'izz="{_num(izz)}"/>',
        "    </inertial>",
    ]


def _shape(kind: str, geom: str, xyz, rpy=(0.0, 0.0, 0.0), material: str | None = None):
    lines = [f"    <{kind}>", f'      <origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>']
    lines.append(f"      <geometry>{geom}</geometry>")
    if material is not None and kind == "visual":
        lines.append(f'      <material name="{material}"/>')
    lines.append(f"    </{kind}>")
    return lines


def _box(s) -> str:
    return f'<box size="{_vec(s)}"/>'


def _cyl(r: float, length: float) -> str:
    return f'<cylinder radius="{_num(r)}" length="{_num(length)}"/>'


def _link(name: str, body: list[str]) -> list[str]:
    return [f'  <link name="{name}">', *body, "  </link>"]


def _joint(
    name: str, jtype: str, parent: str, child: str, H: np.ndarray, axis=(0, 0, 1), limits=None
) -> list[str]:
    lines = [
        f'  <joint name="{name}" type="{jtype}">',
        f'    <parent link="{parent}"/>',
        f'    <child link="{child}"/>',
        f"    {_origin(H)}",
    ]
    if jtype != "fixed":
        lines.append(f'    <axis xyz="{_vec(axis)}"/>')
        lo, hi, effort, vel = limits
        lines.append(
            f'    <limit lower="{_num(lo, True)}" upper="{_num(hi, True)}" effort="{_num(effort)}" '
            f'velocity="{_num(vel)}"/>'
        )
        lines.append('    <dynamics damping="0" friction="0"/>')
    lines.append("  </joint>")
    return lines


# ------------------------------------------------------------------------------------------
# The model
# ------------------------------------------------------------------------------------------
LINK_NAMES = (
    "outer_yaw_link",
    "outer_pitch_link",
    "insertion_link",
    "tool_roll_link",
    "wrist_pitch_link",
    "wrist_yaw_link",
)


def build_urdf() -> str:
    """Return the URDF text (deterministic)."""
    K = _kinematics()
    lo, hi = K.JOINT_LIMITS
    jaw_lo, jaw_hi = K.JAW_LIMITS
    out = [
        '<?xml version="1.0"?>',
        "<!-- GENERATED by scripts/make_psm_urdf.py from regrasp_env/kinematics.py: do not edit."
        " -->",
        "<!-- da Vinci PSM with a large needle driver; modified-DH (Craig) chain, link i = DH"
        " frame i; base_link at the RCM; link tool_tip = end-effector frame {e}. SI units. -->",
        '<robot name="psm">',
        '  <material name="grey"><color rgba="0.55 0.55 0.6 1"/></material>',
        '  <material name="dark"><color rgba="0.2 0.2 0.22 1"/></material>',
        '  <material name="metal"><color rgba="0.8 0.8 0.85 1"/></material>',
        '  <material name="cannula"><color rgba="0.4 0.4 0.45 0.5"/></material>',
    ]

    # base_link: at the RCM, fixed.
    out += _link(
        "base_link",
        _inertial(1.0, (0, 0, 0), (1e-3, 1e-3, 1e-3))
        + _shape("visual", '<sphere radius="0.002"/>', (0, 0, 0), material="dark"),
    )

    # Links 1..6 (DH frames). Shapes per link, in the link's own (DH) frame.
    shaft_len = K.TOOL_LENGTH - SHAFT_GAP
    wrist_box = (K.PITCH_TO_YAW - 0.0021, 0.004, 0.006)  # x5 x y5 x z5, from the pitch axis
    pin = (JAW_THICKNESS, 0.003)  # yaw pin radius, length along z6
    bodies = {
        # outer yaw: no shape of its own (the arm above the RCM is not modelled).
        "outer_yaw_link": _inertial(0.5, (0, 0, 0), (1e-3, 1e-3, 1e-3)),
        # outer pitch: the cannula, visual only, along +y2 (the shaft axis, behind the RCM).
        "outer_pitch_link": _inertial(0.5, (0, 0.06, 0), (1e-3, 1e-3, 1e-3))
        + _shape(
            "visual", _cyl(0.0045, 0.12), (0, 0.06, 0), rpy=(math.pi / 2, 0, 0), material="cannula"
        ),
        # insertion: the instrument housing at the shaft's back end, visual only.
        "insertion_link": _inertial(0.2, (0, 0, -0.03), _box_inertia(0.2, 0.04, 0.04, 0.06))
        + _shape("visual", _box((0.04, 0.04, 0.06)), (0, 0, -0.03), material="grey"),
        # tool roll: the shaft along z4, ending SHAFT_GAP before the wrist-pitch axis.
        "tool_roll_link": _inertial(
            0.05, (0, 0, -SHAFT_GAP - shaft_len / 2), _cyl_inertia(0.05, SHAFT_RADIUS, shaft_len)
        )
        + _shape(
            "visual", _cyl(SHAFT_RADIUS, shaft_len), (0, 0, -SHAFT_GAP - shaft_len / 2),
            material="grey",
        )
        + _shape("collision", _cyl(SHAFT_RADIUS, shaft_len), (0, 0, -SHAFT_GAP - shaft_len / 2)),
        # wrist pitch: clevis box from the pitch axis toward the yaw axis along x5.
        "wrist_pitch_link": _inertial(
            0.002, (wrist_box[0] / 2, 0, 0), _box_inertia(0.002, *wrist_box)
        )
        + _shape("visual", _box(wrist_box), (wrist_box[0] / 2, 0, 0), material="metal")
        + _shape("visual", _cyl(0.003, 0.006), (0, 0, 0), material="metal")
        + _shape("collision", _box(wrist_box), (wrist_box[0] / 2, 0, 0)),
        # wrist yaw: the yaw pin along z6.
        "wrist_yaw_link": _inertial(0.0005, (0, 0, 0), _cyl_inertia(0.0005, *pin))
        + _shape("visual", _cyl(*pin), (0, 0, 0), material="metal")
        + _shape("collision", _cyl(*pin), (0, 0, 0)),
    }
    parent = "base_link"
    for i, row in enumerate(K.DH_TABLE):
        child = LINK_NAMES[i]
        H = _rotx(row.alpha) @ _trans(row.a, 0, 0) @ _rotz(row.theta_offset) @ _trans(0, 0, row.d)
        jtype = "prismatic" if row.joint_type == "prismatic" else "revolute"
        effort, vel = (100.0, 0.5) if jtype == "prismatic" else (10.0, 10.0)
        out += _link(child, bodies[child])
        out += _joint(row.name, jtype, parent, child, H, limits=(lo[i], hi[i], effort, vel))
        parent = child

    # Jaws: side +1 = jaw_right (+x_e side, axis -z so that +angle opens toward +x_e),
    # side -1 = jaw_left (-x_e side, axis +z).
    jaw = (JAW_THICKNESS, K.JAW_LENGTH, JAW_WIDTH)
    jaw_mass = 0.0005
    for name, side in (("jaw_left", -1.0), ("jaw_right", 1.0)):
        centre = (side * JAW_THICKNESS / 2, K.JAW_LENGTH / 2, 0.0)
        out += _link(
            name,
            _inertial(jaw_mass, centre, _box_inertia(jaw_mass, *jaw))
            + _shape("visual", _box(jaw), centre, material="metal")
            + _shape("collision", _box(jaw), centre),
        )
        out += _joint(
            name, "revolute", "wrist_yaw_link", name, np.eye(4), axis=(0, 0, -side),
            limits=(jaw_lo / 2, jaw_hi / 2, 1.0, 10.0),
        )

    # Tool tip = {e}: fixed, massless.
    out += _link("tool_tip", _inertial(0.0, (0, 0, 0), (0.0, 0.0, 0.0)))
    out += _joint("tool_tip_fixed", "fixed", "wrist_yaw_link", "tool_tip", np.asarray(K.H_6_TIP))
    out.append("</robot>")
    return "\n".join(out) + "\n"
