"""The action layout of ``NeedleRegrasp-v0``, named once: every policy and script builds and
reads actions through these names instead of raw indices.

An action is 14 values in ``[-1, 1]``, per arm (PSM1 = arm 0 first, then PSM2 = arm 1):

=====================  ====  ==================================================================
entries (per arm)      size  meaning
=====================  ====  ==================================================================
translation(arm)          3  tool-tip translation in the arm's own end-effector frame, times
                             :data:`MAX_STEP_M` (1 mm full scale)
rotation(arm)             3  rotation about the arm's own end-effector axes, an axis-angle
                             vector times :data:`MAX_STEP_RAD` (0.08 rad full scale)
jaw(arm)                  1  jaw command: moves the jaw's set point (:func:`jaw_rate`); inside
                             the dead band ``|u| <= JAW_DEAD_BAND`` (e.g. the zero action) the
                             set point stays, so a held needle stays held; :data:`CLOSE` and
                             :data:`OPEN` move it at the full :data:`JAW_SPEED`
=====================  ====  ==================================================================

Ego-centric motion is exact (joint encoders); a pose the arm cannot reach leaves it where it is.

The jaw is position-controlled, as on the dVRK: the command moves the controller's set point,
between ``-20 deg`` (the dVRK's lower jaw limit: a set point below the angle at which the
fingers rest on the wire squeezes it) and :data:`JAW_MAX` (80 deg); the fingers follow it unless
the wire stops them (:class:`regrasp_env.task.GraspJudge`). Releasing a needle therefore takes a
deliberate, sustained opening command: the set point must travel from the squeeze back past
the wire (about 0.4 rad, three full-scale steps), which the zero action and random actions
rarely do.
"""

from __future__ import annotations

import math

import numpy as np

N_ARMS = 2
"""PSM1 (arm 0, holds the needle at reset) and PSM2 (arm 1, grasps at the goal)."""
PSM1, PSM2 = 0, 1
PER_ARM = 7
ACTION_SIZE = N_ARMS * PER_ARM

MAX_STEP_M = 1.0e-3
"""Tool-tip translation (m) of a full-scale translation entry."""
MAX_STEP_RAD = 0.08
"""Rotation (rad) of a full-scale rotation entry."""
JAW_SPEED = 0.2
"""Jaw angle change per step (rad)."""
JAW_OPEN = math.radians(40.0)
"""The usual opening of the jaws (rad): PSM2's at home, the approach's."""
JAW_MAX = math.radians(80.0)
"""The widest the tool opens (rad), the dVRK's upper jaw limit: the highest set point."""

JAW_DEAD_BAND = 0.5
"""Jaw commands with ``|u| <= JAW_DEAD_BAND`` keep the set point; beyond it the set point moves
proportionally, at :data:`JAW_SPEED` for ``|u| = 1``."""

CLOSE = -1.0
"""Jaw command that closes a jaw (and squeezes what it holds) at full speed."""
OPEN = 1.0
"""Jaw command that opens a jaw at full speed."""
HOLD = 0.0
"""Jaw command that keeps the jaw's set point (the zero action's)."""


def translation(arm: int) -> slice:
    """Entries of ``arm``'s translation (3)."""
    return slice(PER_ARM * arm, PER_ARM * arm + 3)


def rotation(arm: int) -> slice:
    """Entries of ``arm``'s rotation (3)."""
    return slice(PER_ARM * arm + 3, PER_ARM * arm + 6)


def motion(arm: int) -> slice:
    """Entries of ``arm``'s translation and rotation (6)."""
    return slice(PER_ARM * arm, PER_ARM * arm + 6)


def jaw(arm: int) -> int:
    """Index of ``arm``'s jaw command."""
    return PER_ARM * arm + 6


def jaw_rate(action: np.ndarray, arm: int) -> float:
    """Change of ``arm``'s jaw set point (rad) that ``action`` commands this step: zero inside
    the dead band, ``JAW_SPEED * (|u| - b) / (1 - b)`` with the command's sign beyond it."""
    u = float(action[jaw(arm)])
    excess = (abs(u) - JAW_DEAD_BAND) / (1.0 - JAW_DEAD_BAND)
    if excess <= 0.0:
        return 0.0
    return math.copysign(JAW_SPEED * min(excess, 1.0), u)


def jaw_command(rate: float) -> float:
    """The jaw command that moves the set point by ``rate`` (rad) this step (the inverse of
    :func:`jaw_rate`, saturated at :data:`JAW_SPEED`)."""
    r = max(-JAW_SPEED, min(JAW_SPEED, float(rate)))
    if abs(r) < 1e-12:
        return HOLD
    return math.copysign(JAW_DEAD_BAND + (1.0 - JAW_DEAD_BAND) * abs(r) / JAW_SPEED, r)


def make(motion1: np.ndarray | None = None, motion2: np.ndarray | None = None,
         jaw1: float = CLOSE, jaw2: float = OPEN) -> np.ndarray:
    """An action ``(14,)`` float32: each arm's 6 motion entries (default still) and jaw command
    (default: PSM1 keeps the needle clamped, PSM2 open)."""
    a = np.zeros(ACTION_SIZE, dtype=np.float32)
    if motion1 is not None:
        a[motion(PSM1)] = motion1
    if motion2 is not None:
        a[motion(PSM2)] = motion2
    a[jaw(PSM1)] = jaw1
    a[jaw(PSM2)] = jaw2
    return a


def motion_entries(delta_pos: np.ndarray, delta_rotvec: np.ndarray) -> np.ndarray:
    """The 6 motion entries for a tool-tip displacement (m) and rotation vector (rad) in the
    arm's own frame, unsaturated (``|entry| > 1`` where the step would exceed the full scale)."""
    return np.concatenate([np.asarray(delta_pos, dtype=float) / MAX_STEP_M,
                           np.asarray(delta_rotvec, dtype=float) / MAX_STEP_RAD])


def step_toward(error: np.ndarray) -> np.ndarray:
    """The 6 motion entries of one step toward a pose ``error`` ``(4, 4)`` given in the arm's
    own frame (the target relative to the arm): the displacement and rotation vector, scaled
    down together so that no entry exceeds full scale (a straight-line servo)."""
    from scipy.spatial.transform import Rotation

    return saturate(motion_entries(error[:3, 3], Rotation.from_matrix(error[:3, :3]).as_rotvec()))


def saturate(u: np.ndarray) -> np.ndarray:
    """6 motion entries scaled down together so that none exceeds full scale (the translation
    and the rotation each at most 1): the straight-line servo's step toward ``u``."""
    return u / max(1.0, float(np.abs(u[:3]).max()), float(np.abs(u[3:]).max()))


def displacement(u: np.ndarray) -> np.ndarray:
    """The motion ``(4, 4)`` in the arm's own frame that 6 motion entries command: the arm goes
    from ``H`` to ``H @ displacement(u)``."""
    from scipy.spatial.transform import Rotation

    u = np.asarray(u, dtype=float)
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec(u[3:6] * MAX_STEP_RAD).as_matrix()
    delta[:3, 3] = u[:3] * MAX_STEP_M
    return delta
