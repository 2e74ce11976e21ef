"""PyBullet layer: one ``BulletClient`` per environment, bodies loaded once, poses set on reset.

The world frame of the PyBullet scene is the camera frame {c} (left camera optical frame, see
:mod:`regrasp_env.camera`). Motion is kinematic: joint states and the needle pose are set each
step (``resetJointState`` / ``resetBasePositionAndOrientation``), never simulated dynamically, so
no physics step is needed and a reset never reloads the world.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pybullet as p
from pybullet_utils.bullet_client import BulletClient
from scipy.spatial.transform import Rotation

PSM_JOINTS = ("outer_yaw", "outer_pitch", "insertion", "tool_roll", "wrist_pitch", "wrist_yaw")
JAW_JOINTS = ("jaw_left", "jaw_right")


def psm_urdf_path() -> str:
    """Path of the packaged PSM URDF (``urdf/psm.urdf`` in the repository, installed as the
    package data ``regrasp_env.urdf``)."""
    try:
        path = resources.files("regrasp_env.urdf") / "psm.urdf"
        if path.is_file():
            return str(path)
    except ModuleNotFoundError:
        pass
    path = Path(__file__).resolve().parent.parent / "urdf" / "psm.urdf"  # source checkout
    if not path.is_file():
        raise FileNotFoundError(f"PSM URDF not found (looked in the package and at {path})")
    return str(path)


def _quat(R: np.ndarray) -> list[float]:
    return Rotation.from_matrix(R).as_quat().tolist()  # x, y, z, w as PyBullet


class Sim:
    """Owns one PyBullet client in DIRECT mode and the bodies of the regrasp scene."""

    def __init__(self) -> None:
        self.client = BulletClient(connection_mode=p.DIRECT)
        self.client.setGravity(0.0, 0.0, 0.0)
        self.bodies: dict[str, int] = {}
        self._joint_index: dict[str, dict[str, int]] = {}
        self._closed = False

    # ------------------------------------------------------------------------- loading
    def load_psm(self, name: str, H_c_base: np.ndarray) -> int:
        body = self.client.loadURDF(psm_urdf_path(), basePosition=H_c_base[:3, 3].tolist(),
                                    baseOrientation=_quat(H_c_base[:3, :3]), useFixedBase=True,
                                    flags=p.URDF_USE_INERTIA_FROM_FILE)
        index = {}
        for j in range(self.client.getNumJoints(body)):
            info = self.client.getJointInfo(body, j)
            index[info[1].decode()] = j
            index["link:" + info[12].decode()] = j
        missing = [n for n in PSM_JOINTS + JAW_JOINTS if n not in index]
        if missing:
            raise RuntimeError(f"PSM URDF lacks joints {missing}")
        self.bodies[name] = body
        self._joint_index[name] = index
        return body

    def load_needle(self, radius: float, wire_radius: float, n_segments: int = 24) -> int:
        """A semicircular wire as a compound of capsules (visual and collision)."""
        g = np.linspace(0.5 * np.pi, 1.5 * np.pi, n_segments + 1)
        mids = 0.5 * (g[1:] + g[:-1])
        seg_len = 2 * radius * np.sin(0.5 * (g[1] - g[0]))
        positions, orientations = [], []
        for m in mids:
            positions.append([radius * np.cos(m) * np.cos(0.5 * (g[1] - g[0])),
                              radius * np.sin(m) * np.cos(0.5 * (g[1] - g[0])), 0.0])
            tangent = np.array([-np.sin(m), np.cos(m), 0.0])
            # capsule axis is local z: rotate z onto the tangent
            z = tangent
            x = np.array([0.0, 0.0, 1.0])
            y = np.cross(z, x)
            orientations.append(_quat(np.column_stack([x, y, z])))
        n = len(mids)
        # one fixed link per segment (createVisualShapeArray is unreliable in DIRECT mode)
        col = self.client.createCollisionShape(p.GEOM_CAPSULE, radius=wire_radius, height=seg_len)
        vis = self.client.createVisualShape(p.GEOM_CAPSULE, radius=wire_radius, length=seg_len,
                                            rgbaColor=[0.75, 0.75, 0.8, 1.0])
        body = self.client.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=-1,
            linkMasses=[0.0] * n, linkCollisionShapeIndices=[col] * n,
            linkVisualShapeIndices=[vis] * n, linkPositions=positions,
            linkOrientations=orientations, linkInertialFramePositions=[[0, 0, 0]] * n,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * n, linkParentIndices=[0] * n,
            linkJointTypes=[p.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n)
        self.bodies["needle"] = body
        return body

    # --------------------------------------------------------------------------- poses
    def set_psm(self, name: str, q: np.ndarray, jaw: float) -> None:
        body = self.bodies[name]
        index = self._joint_index[name]
        reset = self.client.resetJointState
        for jn, value in zip(PSM_JOINTS, q, strict=True):
            reset(body, index[jn], float(value))
        reset(body, index["jaw_left"], 0.5 * float(jaw))
        reset(body, index["jaw_right"], 0.5 * float(jaw))

    def set_pose(self, name: str, H: np.ndarray) -> None:
        self.client.resetBasePositionAndOrientation(self.bodies[name], H[:3, 3].tolist(),
                                                    _quat(H[:3, :3]))

    def link_pose(self, name: str, link: str) -> np.ndarray:
        """World (camera-frame) pose of a named link, from PyBullet's forward kinematics."""
        state = self.client.getLinkState(self.bodies[name], self._joint_index[name]["link:" + link],
                                         computeForwardKinematics=True)
        H = np.eye(4)
        H[:3, :3] = Rotation.from_quat(state[5]).as_matrix()  # URDF link frame, not inertial
        H[:3, 3] = state[4]
        return H

    # --------------------------------------------------------------------------- close
    def close(self) -> None:
        if not self._closed:
            try:
                self.client.disconnect()
            except p.error:
                pass
            self._closed = True
