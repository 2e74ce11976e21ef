"""One da Vinci PSM as the environment drives it: exact joint state, kinematic control, jaws.

The arm is controlled kinematically (as the dVRK's position controllers are, at the rate of an
environment step): a desired tool-tip pose goes through the closed-form inverse kinematics of
:mod:`regrasp_env.kinematics` (:meth:`Psm.servo`: a goal beyond a joint limit is clamped onto it,
as the dVRK's joint controller does; a pose with no solution leaves the arm). The
PyBullet body (see :mod:`regrasp_env.sim`) mirrors the joint state for rendering and for the URDF
forward-kinematics check; all geometry the task needs is computed here in closed form, in SI units.

Jaw model
---------
``jaw`` is the angle between the fingers (the encoder); ``jaw_setpoint`` the position
controller's target, which may lie below the angle of a clamped wire (the squeeze).

In the end-effector frame {e} each jaw is a finger of length ``JAW_LENGTH`` along ``y_e`` from the
pivot, width ``jaw_width`` along ``z_e`` and thickness ``jaw_thickness`` outward from its inner
face.
At jaw angle ``a`` the finger on the +x side points along ``(sin a/2, cos a/2, 0)`` and the other
along ``(-sin a/2, cos a/2, 0)``; at ``a = 0`` both inner faces lie on the ``y_e z_e`` midplane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from regrasp_env import kinematics as kin
from regrasp_env.geometry import invert_transform


@dataclass(frozen=True)
class JawGeometry:
    length: float = kin.JAW_LENGTH
    width: float = 2.0e-3
    thickness: float = 0.8e-3


class Psm:
    """Kinematic model of one PSM whose remote centre of motion sits at ``H_c_base``."""

    def __init__(self, name: str, H_c_base: np.ndarray, jaw: JawGeometry | None = None) -> None:
        self.name = name
        self.jaw_geometry = jaw or JawGeometry()
        self.q = np.zeros(6)
        self.jaw = 0.0
        self.jaw_setpoint = 0.0
        self.set_base(H_c_base)

    def set_base(self, H_c_base: np.ndarray) -> None:
        """Move the remote centre of motion (the joints stay; the tool moves with the base)."""
        self.H_c_base = np.asarray(H_c_base, dtype=float).copy()
        self.H_base_c = invert_transform(self.H_c_base)
        self._H_c_e = self.H_c_base @ kin.fk(self.q)

    # ------------------------------------------------------------------------------ state
    def set_state(self, q: np.ndarray, jaw: float, jaw_setpoint: float | None = None) -> None:
        """Joints, the jaw's angle and its controller's set point (default: the angle)."""
        self.q = np.asarray(q, dtype=float).copy()
        self.jaw = float(jaw)
        self.jaw_setpoint = self.jaw if jaw_setpoint is None else float(jaw_setpoint)
        self._H_c_e = self.H_c_base @ kin.fk(self.q)

    @property
    def H_c_e(self) -> np.ndarray:
        """True camera-frame pose of the end-effector (tool tip) frame."""
        return self._H_c_e

    def solve(self, H_c_e: np.ndarray, q_ref: np.ndarray | None = None) -> kin.IKResult:
        """IK for a camera-frame tool-tip pose, nearest to ``q_ref`` (default: the current
        joints)."""
        return kin.ik(self.H_base_c @ H_c_e, q_ref=self.q if q_ref is None else q_ref)

    def move_to(self, H_c_e: np.ndarray) -> kin.IKResult:
        """Move to ``H_c_e`` if reachable; otherwise stay and return the failed result."""
        res = self.solve(H_c_e)
        if res.success:
            self.set_state(res.q, self.jaw, self.jaw_setpoint)
        return res

    def servo(self, H_c_e: np.ndarray) -> kin.IKResult:
        """One servo step towards ``H_c_e``, as the dVRK's arm and joint controllers take it.

        The set point is the inverse kinematics' solution nearest to the current joints. A
        solution beyond a joint limit is clamped onto that limit, joint by joint, and the arm
        goes there (``IKResult.at_limit``): the dVRK's joint PID clamps every position goal into
        the joint limits it is configured with and moves, rather than refusing the command. So an
        arm asked to turn its wrist past its limit turns it to the limit and still translates. A
        pose with no geometric solution (a singularity, a malformed pose) leaves the arm where it
        is. The result is the inverse kinematics' (``success`` False at a limit: the pose asked
        for was not reached).
        """
        res = self.solve(H_c_e)
        if res.success or res.at_limit:
            self.set_state(res.q, self.jaw, self.jaw_setpoint)
        return res

    # ------------------------------------------------------------------------------- jaws
    def finger_frames(self, jaw_angle: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Direction along each finger and outward normal of its inner face, in {e}; (2, 3) each."""
        a = 0.5 * (self.jaw if jaw_angle is None else jaw_angle)
        s, c = math.sin(a), math.cos(a)
        directions = np.array([[s, c, 0.0], [-s, c, 0.0]])
        normals = np.array([[c, -s, 0.0], [-c, -s, 0.0]])
        return directions, normals

    def finger_penetration(self, points_e: np.ndarray, wire_radius: float,
                           tol: float = 0.05e-3, jaw_angle: float | None = None) -> np.ndarray:
        """Penetration depth (m, >= 0) of wire points (given in {e}) into either finger, per point.

        A point penetrates a finger when it lies inside the finger's box grown by the wire radius
        minus ``tol`` (a grazing touch is not a penetration).
        """
        geo = self.jaw_geometry
        directions, normals = self.finger_frames(jaw_angle)
        grow = wire_radius - tol
        depth = np.zeros(points_e.shape[0])
        for k in range(2):
            s = points_e @ directions[k]
            x = points_e @ normals[k]
            z = points_e[:, 2]
            # signed margins to each pair of faces (positive inside the grown box)
            m_s = np.minimum(s + grow, geo.length + grow - s)
            m_x = np.minimum(x + grow, geo.thickness + grow - x)
            m_z = geo.width / 2 + grow - np.abs(z)
            inside = np.minimum(np.minimum(m_s, m_x), m_z)
            depth = np.maximum(depth, inside)
        return np.maximum(depth, 0.0)
