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
jaw(arm)                  1  jaw command: ``< 0`` closes (:data:`CLOSE`), ``>= 0`` opens
                             (:data:`OPEN`); the jaw moves by :data:`JAW_SPEED` per step toward
                             0 or :data:`JAW_OPEN`
=====================  ====  ==================================================================

Ego-centric motion is exact (joint encoders); a pose the arm cannot reach leaves it where it is.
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
"""The angle the jaws open to (rad); the tool itself opens to 80 deg."""

CLOSE = -1.0
"""Jaw command that closes a jaw."""
OPEN = 1.0
"""Jaw command that opens a jaw."""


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


def closes(action: np.ndarray, arm: int) -> bool:
    """Whether ``action`` commands ``arm``'s jaw to close."""
    return bool(action[jaw(arm)] < 0.0)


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
