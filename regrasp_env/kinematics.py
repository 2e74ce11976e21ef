"""Forward and analytic inverse kinematics of one da Vinci PSM with a large needle driver.

Pure numpy (no pybullet). ``fk`` is vectorised over leading batch dimensions; ``ik`` solves one
pose in closed form with scalar ``math`` (it runs every environment step for two arms, so it avoids
numpy/scipy overhead in its hot path: about 20-30 microseconds per call).

Modified Denavit-Hartenberg (Craig) convention
----------------------------------------------
Frame i is attached to link i with ``z_i`` along joint axis i. The transform from frame i-1 to
frame i is::

    T_{i-1,i} = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i)

i.e. first twist and offset along the *previous* common normal ``x_{i-1}``, then rotate and slide
along the new joint axis ``z_i``. A revolute joint has ``theta_i = q_i + theta_offset_i`` (``d_i``
constant); the prismatic joint 3 has ``d_3 = q_3 + d_const`` with ``d_const = -0.4318`` m.

Published dVRK values for the PSM (large needle driver)::

    joint             type  a_{i-1} (m)  alpha_{i-1}  d_i (m)         theta offset  limits
    1 outer yaw        R     0           +pi/2        0               +pi/2         +-91 deg
    2 outer pitch      R     0           -pi/2        0               -pi/2         +-53 deg
    3 insertion        P     0           +pi/2        q3 - 0.4318     0             0 .. 0.24 m
    4 tool roll        R     0            0           0.4162          0             +-260 deg
    5 wrist pitch      R     0           -pi/2        0               -pi/2         +-80 deg
    6 wrist yaw        R     0.0091      -pi/2        0               -pi/2         +-80 deg

The base frame {0} sits at the remote centre of motion (RCM). Frames 0, 1, 2 share the RCM as
origin. ``z_3 = z_4`` is the tool shaft axis; multiplying out gives

    z_3 = (sin q1 cos q2, -sin q2, -cos q1 cos q2)            (so at q = 0 the shaft points -z_0),

and the insertion direction (away from the RCM, into the patient) is ``+z_3``. Along it, the DH
frame-3 origin is at ``q3 - 0.4318`` (the instrument's back end), the wrist-pitch axis (frame 4
and 5 origin, ``P5``) at ``q3 - 0.4318 + 0.4162 = q3 - 0.0156`` and, with the wrist straight
(q5 = 0), the wrist-yaw axis / jaw pivot (frame-6 origin, 0.0091 m further along ``x_5``) at
``q3 - 0.0065``; the jaw tips are ``JAW_LENGTH = 0.0102`` m beyond the pivot, at ``q3 + 0.0037``.

Tool-tip (end-effector) frame {e}
---------------------------------
DESIGN section 2: origin at the jaw pivot (on the wrist-yaw axis), ``y_e`` along the jaw
centreline from the pivot toward the jaw tips, ``x_e`` the jaw closing direction, ``z_e = x_e x
y_e`` (along the yaw axis). Multiplying out ``R_3_6`` at q4 = q5 = q6 = 0 gives ``x_6 = y_3``,
``y_6 = z_3`` and ``z_6 = x_3``: the DH frame-6 **y axis** is the one that points along the shaft,
away from the RCM, so ``y_6`` is the jaw direction (and, being fixed in link 6, it yaws with q6
about ``z_6``). The closing direction must be orthogonal to the yaw axis and to ``y_6``, i.e.
``+-x_6``; we take ``x_e = +x_6``, hence ``z_e = x_6 x y_6 = +z_6`` and {e} coincides with DH frame
6::

    H_6_TIP = I_4   (no rotation, no offset)

``fk`` still applies ``H_6_TIP`` (and ``ik`` removes it), so a different tip convention would be a
one-line change. (The dVRK software's own tool-tip frame follows a different convention, with its
z axis along the jaws; do not mix the two.)

The two jaws rotate about ``z_e`` by +-jaw/2 each (jaw angle 0 = closed, the inner faces on the
``y_e z_e`` midplane; negative angles down to -20 deg are the dVRK's "squeeze" command). Jaw
geometry lives in the URDF (``urdf/psm.urdf``, built by :mod:`regrasp_env.urdf_model` from the
constants here).

Inverse kinematics (closed form)
--------------------------------
Given ``H_0_e`` (so ``H_0_6 = H_0_e H_6_TIP^-1``) with origin ``O6`` and axes ``x6, y6, z6``:

1. The shaft ``z_4``, the pitch-to-yaw link ``x_5`` and the yaw axis ``z_6 = y_5`` are all
   orthogonal to the pitch axis ``z_5``, so they are coplanar, and the RCM (on the shaft line)
   lies in that plane too. Hence the vector ``RCM - O6 = -O6``, projected onto the plane
   orthogonal to ``z_6``, is parallel to ``x_5``: ``x_5 = +-normalize(-O6 + (O6.z6) z6)``.
   Both signs are tried. (Singular when the RCM lies on the yaw-axis line; then the ``x_5``
   direction of ``q_ref`` is used.)
2. Wrist-pitch point ``P5 = O6 - 0.0091 x_5``; it is on the shaft, so ``z_4 = +-P5/|P5|`` and
   ``q3 = +-|P5| + 0.0156`` (the minus branch, pitch point behind the RCM, is within the q3 limit
   only when ``|P5| <= 0.0156``; it is kept anyway so that an unreachable pose behind the RCM is
   reported as a q3 violation). If ``P5`` is at the RCM, the shaft may lie anywhere in the
   ``(x_5, z_6)`` plane and q_ref's q5 picks it.
3. ``q2 = atan2(-z4_y, hypot(z4_x, z4_z))``, ``q1 = atan2(z4_x, -z4_z)`` (the branch with
   ``cos q2 > 0``; the other one is outside the +-53 deg limit).
4. With ``R_0_3(q1, q2)`` and its columns ``x3, y3, z3``: in frame 3, ``x_5 = (c4 s5, s4 s5, c5)``
   and ``z_6 = (c4 c5, s4 c5, -s5)``, so ``q5 = atan2(-z6.z3, x5.z3)`` and
   ``q4 = atan2(c5 z6.y3 + s5 x5.y3, c5 z6.x3 + s5 x5.x3)``; ``y_6`` rotated into frame 4 is
   ``(s5 c6, -s6, c5 c6)``, giving ``q6``. The ``q4 +- 2 pi`` alternatives within +-260 deg are
   also candidates: up to 2 x 2 x 3 in all.
5. Every candidate is checked with forward kinematics (1e-6 m, 1e-6 rad) and against the joint
   limits; the valid one nearest to ``q_ref`` (default zeros) is returned. If none is valid the
   result has ``success=False`` and a ``reason``; ``ik`` never raises for a pose it cannot reach.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "DHRow",
    "DH_TABLE",
    "JOINT_NAMES",
    "JOINT_LIMITS",
    "JAW_LIMITS",
    "JAW_LENGTH",
    "PITCH_TO_YAW",
    "INSERTION_OFFSET",
    "TOOL_LENGTH",
    "H_6_TIP",
    "IKResult",
    "fk",
    "ik",
    "clip_to_limits",
    "within_limits",
]


class DHRow(NamedTuple):
    """One modified-DH (Craig) row: ``T = RotX(alpha) TransX(a) RotZ(theta) TransZ(d)``.

    For a revolute joint ``theta = q + theta_offset`` and ``d`` is constant; for the prismatic
    joint ``d_i = q + d`` (``d`` is the constant part) and ``theta = theta_offset``.
    """

    name: str
    joint_type: str  # "revolute" or "prismatic"
    a: float  # a_{i-1} [m]
    alpha: float  # alpha_{i-1} [rad]
    d: float  # d_i (constant part for the prismatic joint) [m]
    theta_offset: float  # [rad]


_HALF_PI = 0.5 * math.pi
_TWO_PI = 2.0 * math.pi

#: Distance from the RCM back to the instrument base along the shaft at q3 = 0 (the -0.4318 in d_3).
INSERTION_OFFSET = 0.4318
#: Tool length from the DH frame-3 origin to the wrist-pitch axis (d_4).
TOOL_LENGTH = 0.4162
#: Wrist-pitch axis to wrist-yaw axis (a_5).
PITCH_TO_YAW = 0.0091
#: Wrist-yaw axis (jaw pivot) to the jaw tips.
JAW_LENGTH = 0.0102

DH_TABLE: tuple[DHRow, ...] = (
    DHRow("outer_yaw", "revolute", 0.0, _HALF_PI, 0.0, _HALF_PI),
    DHRow("outer_pitch", "revolute", 0.0, -_HALF_PI, 0.0, -_HALF_PI),
    DHRow("insertion", "prismatic", 0.0, _HALF_PI, -INSERTION_OFFSET, 0.0),
    DHRow("tool_roll", "revolute", 0.0, 0.0, TOOL_LENGTH, 0.0),
    DHRow("wrist_pitch", "revolute", 0.0, -_HALF_PI, 0.0, -_HALF_PI),
    DHRow("wrist_yaw", "revolute", PITCH_TO_YAW, -_HALF_PI, 0.0, -_HALF_PI),
)
JOINT_NAMES: tuple[str, ...] = tuple(row.name for row in DH_TABLE)


def _readonly(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


#: Joint limits, shape (2, 6): ``lower, upper = JOINT_LIMITS`` (rad, except q3 in m).
JOINT_LIMITS: np.ndarray = _readonly(
    [
        [-math.radians(91), -math.radians(53), 0.0, -math.radians(260), -math.radians(80),
         -math.radians(80)],
        [math.radians(91), math.radians(53), 0.24, math.radians(260), math.radians(80),
         math.radians(80)],
    ]
)
#: Jaw opening angle limits (rad): the angle between the two jaws, 0 = closed.
JAW_LIMITS: tuple[float, float] = (-math.radians(20), math.radians(80))

#: Pose of the tool-tip frame {e} in DH frame 6. {e} coincides with DH frame 6 (see module doc).
H_6_TIP: np.ndarray = _readonly(np.eye(4))

_LIMITS_LO = tuple(float(x) for x in JOINT_LIMITS[0])
_LIMITS_HI = tuple(float(x) for x in JOINT_LIMITS[1])
_Q4_LO, _Q4_HI = _LIMITS_LO[3], _LIMITS_HI[3]
_TIP_IS_IDENTITY = bool(np.array_equal(H_6_TIP, np.eye(4)))
_H_TIP_6 = np.linalg.inv(H_6_TIP)
# Wrist-pitch axis position along the shaft is q3 - _PITCH_BACK.
_PITCH_BACK = INSERTION_OFFSET - TOOL_LENGTH  # 0.0156 m

IK_POS_TOL = 1e-6  # m, forward-kinematics check of every IK solution
IK_ROT_TOL = 1e-6  # rad
_LIMIT_TOL = 1e-9  # IK accepts (and clips) solutions this close outside a joint limit


# --------------------------------------------------------------------------------------------
# Forward kinematics
# --------------------------------------------------------------------------------------------
def fk(q) -> np.ndarray:
    """Pose ``H_base_tip`` of the tool-tip frame {e} in the RCM base frame.

    ``q``: joint values, shape ``(..., 6)`` (rad; q3 in m). Returns shape ``(..., 4, 4)``.
    Closed-form product of the modified-DH chain (see module docstring).
    """
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (6,):
        raise ValueError(f"q must have shape (..., 6), got {q.shape}")
    if q.ndim == 1:  # fast scalar path (same formulas), ~10x quicker than the array path
        px, py, pz, r = _fk6_scalar(*q.tolist())
        H = np.array(
            [[r[0], r[1], r[2], px], [r[3], r[4], r[5], py], [r[6], r[7], r[8], pz],
             [0.0, 0.0, 0.0, 1.0]]
        )
        return H if _TIP_IS_IDENTITY else H @ H_6_TIP
    s = np.sin(q)
    c = np.cos(q)
    s1, s2, s4, s5, s6 = s[..., 0], s[..., 1], s[..., 3], s[..., 4], s[..., 5]
    c1, c2, c4, c5, c6 = c[..., 0], c[..., 1], c[..., 3], c[..., 4], c[..., 5]
    zero = np.zeros_like(s1)
    # R_0_3 (columns x3, y3, z3).
    R03 = np.stack(
        [
            np.stack([-s1 * s2, -c1, s1 * c2], axis=-1),
            np.stack([-c2, zero, -s2], axis=-1),
            np.stack([c1 * s2, -s1, -c1 * c2], axis=-1),
        ],
        axis=-2,
    )
    # R_3_6 (columns x6, y6, z6 in frame 3) and the frame-6 origin in frame 3 (minus d_3 z3).
    R36 = np.stack(
        [
            np.stack([s5 * s6 * c4 - s4 * c6, s4 * s6 + s5 * c4 * c6, c4 * c5], axis=-1),
            np.stack([s4 * s5 * s6 + c4 * c6, s4 * s5 * c6 - s6 * c4, s4 * c5], axis=-1),
            np.stack([s6 * c5, c5 * c6, -s5], axis=-1),
        ],
        axis=-2,
    )
    p3 = np.stack(
        [
            PITCH_TO_YAW * s5 * c4,
            PITCH_TO_YAW * s4 * s5,
            PITCH_TO_YAW * c5 + TOOL_LENGTH + q[..., 2] - INSERTION_OFFSET,
        ],
        axis=-1,
    )
    H = np.zeros(q.shape[:-1] + (4, 4))
    H[..., :3, :3] = R03 @ R36
    H[..., :3, 3] = np.einsum("...ij,...j->...i", R03, p3)
    H[..., 3, 3] = 1.0
    if not _TIP_IS_IDENTITY:
        H = H @ H_6_TIP
    return H


def _fk6_scalar(q1, q2, q3, q4, q5, q6):
    """Scalar FK of DH frame 6: returns (px, py, pz, R as 9 floats row-major). Used by ``ik``."""
    s1, c1 = math.sin(q1), math.cos(q1)
    s2, c2 = math.sin(q2), math.cos(q2)
    s4, c4 = math.sin(q4), math.cos(q4)
    s5, c5 = math.sin(q5), math.cos(q5)
    s6, c6 = math.sin(q6), math.cos(q6)
    # R_0_3 (row-major); its columns are x3, y3, z3.
    r00, r01, r02 = -s1 * s2, -c1, s1 * c2
    r10, r11, r12 = -c2, 0.0, -s2
    r20, r21, r22 = c1 * s2, -s1, -c1 * c2
    # R_3_6 entries (row-major).
    b00 = s5 * s6 * c4 - s4 * c6
    b01 = s4 * s6 + s5 * c4 * c6
    b02 = c4 * c5
    b10 = s4 * s5 * s6 + c4 * c6
    b11 = s4 * s5 * c6 - s6 * c4
    b12 = s4 * c5
    b20 = s6 * c5
    b21 = c5 * c6
    b22 = -s5
    t0 = PITCH_TO_YAW * s5 * c4
    t1 = PITCH_TO_YAW * s4 * s5
    t2 = PITCH_TO_YAW * c5 + TOOL_LENGTH + q3 - INSERTION_OFFSET
    px = r00 * t0 + r01 * t1 + r02 * t2
    py = r10 * t0 + r11 * t1 + r12 * t2
    pz = r20 * t0 + r21 * t1 + r22 * t2
    R = (
        r00 * b00 + r01 * b10 + r02 * b20,
        r00 * b01 + r01 * b11 + r02 * b21,
        r00 * b02 + r01 * b12 + r02 * b22,
        r10 * b00 + r11 * b10 + r12 * b20,
        r10 * b01 + r11 * b11 + r12 * b21,
        r10 * b02 + r11 * b12 + r12 * b22,
        r20 * b00 + r21 * b10 + r22 * b20,
        r20 * b01 + r21 * b11 + r22 * b21,
        r20 * b02 + r21 * b12 + r22 * b22,
    )
    return px, py, pz, R


def _pose_errors(fk6, p, R):
    """Position error (m) and rotation angle (rad) between an FK result and the target (p, R)."""
    px, py, pz, F = fk6
    pos = math.sqrt((px - p[0]) ** 2 + (py - p[1]) ** 2 + (pz - p[2]) ** 2)
    # E = F^T R (relative rotation); angle from trace and skew part (robust near 0 and pi).
    f0, f1, f2, f3, f4, f5, f6, f7, f8 = F
    g0, g1, g2, g3, g4, g5, g6, g7, g8 = R
    # e_ij = sum_k F_ki R_kj
    e00 = f0 * g0 + f3 * g3 + f6 * g6
    e11 = f1 * g1 + f4 * g4 + f7 * g7
    e22 = f2 * g2 + f5 * g5 + f8 * g8
    e01 = f0 * g1 + f3 * g4 + f6 * g7
    e10 = f1 * g0 + f4 * g3 + f7 * g6
    e02 = f0 * g2 + f3 * g5 + f6 * g8
    e20 = f2 * g0 + f5 * g3 + f8 * g6
    e12 = f1 * g2 + f4 * g5 + f7 * g8
    e21 = f2 * g1 + f5 * g4 + f8 * g7
    cos_a = 0.5 * (e00 + e11 + e22 - 1.0)
    wx, wy, wz = e21 - e12, e02 - e20, e10 - e01
    sin_a = 0.5 * math.sqrt(wx * wx + wy * wy + wz * wz)
    return pos, math.atan2(sin_a, cos_a)


# --------------------------------------------------------------------------------------------
# Joint limits
# --------------------------------------------------------------------------------------------
def clip_to_limits(q) -> np.ndarray:
    """Clip joint values, shape ``(..., 6)``, into ``JOINT_LIMITS``."""
    q = np.asarray(q, dtype=float)
    return np.clip(q, JOINT_LIMITS[0], JOINT_LIMITS[1])


def within_limits(q, tol: float = 1e-9):
    """True where all six joints of ``q`` (shape ``(..., 6)``) are inside the limits +- ``tol``."""
    q = np.asarray(q, dtype=float)
    return np.all((q >= JOINT_LIMITS[0] - tol) & (q <= JOINT_LIMITS[1] + tol), axis=-1)


# --------------------------------------------------------------------------------------------
# Inverse kinematics
# --------------------------------------------------------------------------------------------
@dataclass
class IKResult:
    """Result of :func:`ik`.

    ``q``: joint values (6,). On success, the valid solution nearest to ``q_ref``. On failure, the
    geometric solution nearest to ``q_ref`` (if any) clamped into the joint limits, else ``q_ref``
    clamped -- a safe command but *not* the requested pose; ``pos_err_m`` / ``rot_err_rad`` are
    then the errors of ``fk(q)`` with respect to the target, and ``reason`` says why.
    ``n_solutions``: number of valid solutions found (the ``q4 +- 2 pi`` alternatives count
    separately). ``at_limit``: the failure is a joint limit only: the pose has a geometric
    solution and ``q`` is it with the joints beyond their limits set onto them, the set point a
    joint controller that clamps its goals into the limits servos to (see
    :meth:`regrasp_env.psm.Psm.servo`).
    """

    q: np.ndarray
    success: bool
    reason: str = ""
    pos_err_m: float = float("nan")
    rot_err_rad: float = float("nan")
    n_solutions: int = 0
    at_limit: bool = False


_JOINT_UNITS = ("rad", "rad", "m", "rad", "rad", "rad")


def _limit_violation(q):
    """(total weighted violation, violated joint indices, largest violation first)."""
    total = 0.0
    bad = []
    for i in range(6):
        lo, hi = _LIMITS_LO[i], _LIMITS_HI[i]
        v = lo - q[i] if q[i] < lo else (q[i] - hi if q[i] > hi else 0.0)
        if v > _LIMIT_TOL:
            # Weight metres as 0.1 m per rad so insertion violations are comparable.
            v *= 10.0 if i == 2 else 1.0
            total += v
            bad.append((v, i))
    bad.sort(reverse=True)
    return total, tuple(i for _v, i in bad)


def _x5_of(q):
    """x5 direction (base frame) of a joint configuration (3 floats)."""
    q1, q2, _q3, q4, q5 = q[0], q[1], q[2], q[3], q[4]
    s1, c1, s2, c2 = math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2)
    s4, c4, s5, c5 = math.sin(q4), math.cos(q4), math.sin(q5), math.cos(q5)
    u = (c4 * s5, s4 * s5, c5)  # x5 in frame 3
    x3 = (-s1 * s2, -c2, c1 * s2)
    y3 = (-c1, 0.0, -s1)
    z3 = (s1 * c2, -s2, -c1 * c2)
    return tuple(u[0] * x3[k] + u[1] * y3[k] + u[2] * z3[k] for k in range(3))


def ik(H_base_tip, q_ref=None) -> IKResult:
    """Analytic inverse kinematics of one PSM.

    ``H_base_tip``: desired pose (4, 4) of the tool-tip frame {e} in the RCM base frame; its
    rotation part must be a proper rotation (orthonormal to 1e-6, det +1).
    ``q_ref``: (6,) joint values used to choose among solutions (nearest in joint space wins;
    default zeros) and to resolve the singular cases (RCM on the wrist-yaw axis line: q_ref's
    x5 direction; wrist-pitch point exactly at the RCM: q_ref's q5).

    Returns an :class:`IKResult`; never raises for unreachable poses (only for malformed input
    shapes). Near the singular sets above the closed form loses accuracy; a solution that fails
    the FK check is discarded, so the result may then be ``success=False``.
    """
    H = np.asarray(H_base_tip, dtype=float)
    if H.shape != (4, 4):
        raise ValueError(f"H_base_tip must have shape (4, 4), got {H.shape}")
    if q_ref is None:
        qr = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    else:
        qr = tuple(np.asarray(q_ref, dtype=float).ravel().tolist())
        if len(qr) != 6 or not all(math.isfinite(x) for x in qr):
            raise ValueError(f"q_ref must be 6 finite numbers, got {q_ref!r}")
    if not _TIP_IS_IDENTITY:
        H = H @ _H_TIP_6
    m = H.tolist()
    p = (m[0][3], m[1][3], m[2][3])
    R = (m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2])
    finite = all(math.isfinite(x) for x in p + R)

    def fail(reason, q=None):
        # q: a geometric solution past a joint limit (the result is then ``at_limit``)
        qf = qr if q is None else q
        qf = tuple(min(max(qf[i], _LIMITS_LO[i]), _LIMITS_HI[i]) for i in range(6))
        pe = re = float("nan")
        if finite:
            pe, re = _pose_errors(_fk6_scalar(*qf), p, R)
        return IKResult(np.array(qf), False, reason, pe, re, 0, at_limit=q is not None)

    if not finite or m[3] != [0.0, 0.0, 0.0, 1.0]:
        return fail("invalid pose (non-finite entries or last row not [0, 0, 0, 1])")
    x6 = (R[0], R[3], R[6])
    y6 = (R[1], R[4], R[7])
    z6 = (R[2], R[5], R[8])
    ortho = max(
        abs(_dot(x6, x6) - 1.0), abs(_dot(y6, y6) - 1.0), abs(_dot(z6, z6) - 1.0),
        abs(_dot(x6, y6)), abs(_dot(x6, z6)), abs(_dot(y6, z6)),
    )
    det = _dot(x6, _cross(y6, z6))
    if ortho > 1e-6 or det < 0.0:
        return fail(
            f"rotation is not a proper rotation matrix (max|R^T R - I| = {ortho:.2g}, "
            f"det = {det:.3g})"
        )

    # Step 1: x5 from the projection of (RCM - O6) onto the plane orthogonal to z6.
    dz = -_dot(p, z6)
    w = (-p[0] - dz * z6[0], -p[1] - dz * z6[1], -p[2] - dz * z6[2])
    n = math.sqrt(_dot(w, w))
    if n < 1e-9:
        # Singular: the RCM is on the yaw-axis line; any x5 orthogonal to z6 is geometrically
        # possible. Use the reference configuration's x5, projected.
        xr = _x5_of(qr)
        dr = _dot(xr, z6)
        w = (xr[0] - dr * z6[0], xr[1] - dr * z6[1], xr[2] - dr * z6[2])
        n = math.sqrt(_dot(w, w))
        if n < 1e-9:
            return fail("singular: RCM on the wrist-yaw axis and q_ref gives no usable x5")

    # Steps 2-4: candidates (x5 sign) x (pitch point in front of / behind the RCM).
    cands = []
    for sgn in (1.0, -1.0):
        x5 = (sgn * w[0] / n, sgn * w[1] / n, sgn * w[2] / n)
        P5 = (p[0] - PITCH_TO_YAW * x5[0], p[1] - PITCH_TO_YAW * x5[1],
              p[2] - PITCH_TO_YAW * x5[2])
        r = math.sqrt(_dot(P5, P5))
        if r < 1e-9:
            # Pitch point at the RCM: the shaft may point anywhere in the (x5, z6) plane;
            # take q_ref's wrist pitch.
            c5r, s5r = math.cos(qr[4]), math.sin(qr[4])
            dirs = [(0.0, tuple(c5r * x5[k] - s5r * z6[k] for k in range(3)))]
        else:
            dirs = [(r, (P5[0] / r, P5[1] / r, P5[2] / r)),
                    (-r, (-P5[0] / r, -P5[1] / r, -P5[2] / r))]
        for s, z4 in dirs:
            q3 = s + _PITCH_BACK
            q2 = math.atan2(-z4[1], math.hypot(z4[0], z4[2]))
            q1 = math.atan2(z4[0], -z4[2])
            s1, c1, s2, c2 = math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2)
            x3 = (-s1 * s2, -c2, c1 * s2)
            y3 = (-c1, 0.0, -s1)
            z3 = (s1 * c2, -s2, -c1 * c2)
            # x5 = (c4 s5, s4 s5, c5) and z6 = (c4 c5, s4 c5, -s5) in frame 3.
            c5 = _dot(x5, z3)
            s5 = -_dot(z6, z3)
            q5 = math.atan2(s5, c5)
            q4 = math.atan2(c5 * _dot(z6, y3) + s5 * _dot(x5, y3),
                            c5 * _dot(z6, x3) + s5 * _dot(x5, x3))
            # y6 rotated into frame 4 is (s5 c6, -s6, c5 c6).
            f0, f1, f2 = _dot(y6, x3), _dot(y6, y3), _dot(y6, z3)
            s4, c4 = math.sin(q4), math.cos(q4)
            u0 = c4 * f0 + s4 * f1
            u1 = -s4 * f0 + c4 * f1
            q6 = math.atan2(-u1, s5 * u0 + c5 * f2)
            # q4 in (-pi, pi] is always within +-260 deg; add the in-range 2 pi alternatives.
            viol, bad_joints = _limit_violation((q1, q2, q3, q4, q5, q6))
            cands.append((viol, bad_joints, (q1, q2, q3, q4, q5, q6)))
            if viol == 0.0:
                if q4 + _TWO_PI <= _Q4_HI:
                    cands.append((0.0, (), (q1, q2, q3, q4 + _TWO_PI, q5, q6)))
                if q4 - _TWO_PI >= _Q4_LO:
                    cands.append((0.0, (), (q1, q2, q3, q4 - _TWO_PI, q5, q6)))

    # Step 5: valid candidates nearest to q_ref first, each verified by FK.
    valid = [c[2] for c in cands if c[0] == 0.0]
    valid.sort(key=lambda q: sum((q[i] - qr[i]) ** 2 for i in range(6)))
    for q_raw in valid:
        q = tuple(min(max(q_raw[i], _LIMITS_LO[i]), _LIMITS_HI[i]) for i in range(6))
        pe, re = _pose_errors(_fk6_scalar(*q), p, R)
        if pe <= IK_POS_TOL and re <= IK_ROT_TOL:
            return IKResult(np.array(q), True, "", pe, re, len(valid))
    # No valid solution: report the geometric (FK-verified) candidate nearest to q_ref, the one
    # a controller iterating from q_ref would reach (its q4 +- 2 pi alternatives included).
    bad = []
    for viol, joints, q in cands:
        if viol == 0.0:
            continue
        bad.append((joints, q))
        for q4 in (q[3] + _TWO_PI, q[3] - _TWO_PI):   # the same joints break their limits
            if _Q4_LO <= q4 <= _Q4_HI:
                bad.append((joints, (q[0], q[1], q[2], q4, q[4], q[5])))
    bad.sort(key=lambda c: sum((c[1][i] - qr[i]) ** 2 for i in range(6)))
    for joints, q in bad:
        pe, re = _pose_errors(_fk6_scalar(*q), p, R)
        if pe <= IK_POS_TOL and re <= IK_ROT_TOL:
            parts = [
                f"q{i + 1} ({JOINT_NAMES[i]}) needs {q[i]:.4g} {_JOINT_UNITS[i]}, limits "
                f"[{_LIMITS_LO[i]:.4g}, {_LIMITS_HI[i]:.4g}]"
                for i in joints
            ]
            return fail("out of workspace: joint limit " + "; ".join(parts), q)
    return fail("no solution passed the FK check (pose at or near a kinematic singularity)")


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
