"""Layout of the policy-facing observation of ``NeedleRegrasp-v0`` (the one place it is defined).

``observation["observation"]`` is a float32 vector; :data:`LAYOUT` maps names to slices and
:func:`decode` splits a vector back into named arrays. Poses are given as position (m) and a 6-D
rotation (the first two columns of the rotation matrix, row-major per column: ``R[:, 0], R[:, 1]``).

=====================  ====  ==================================================================
name                   size  content
=====================  ====  ==================================================================
q1, jaw1, jaw1_set     6,1,1 PSM1 joint positions (rad, m for insertion), jaw angle (rad) and
                              the jaw controller's set point (rad), exact (encoders, commands)
q2, jaw2, jaw2_set     6,1,1 the same for PSM2
ee1_pos, ee1_rot        3, 6  PSM1 end-effector pose in the camera frame, *detected* (noisy)
ee2_pos, ee2_rot        3, 6  PSM2 end-effector pose in the camera frame, detected (noisy)
ee2_in_ee1_pos/_rot     3, 6  PSM2's detected pose relative to PSM1's detected pose
keypoints              20     stereo needle keypoints ``[camera, point tail->tip, (u, v)]`` in
                              units of the image size (u / W, v / H), noisy; 0 where invisible
visible                10     visibility flags of the keypoints (1 visible)
est_pos, est_rot        3, 6  estimated needle pose relative to PSM1's end-effector
est_state               4     estimated grasp state normalised to [0, 1]^4 in the box G
est_pos_std             1     spread of the estimate: position std (m)
est_rot_std             1     orientation std (rad)
est_ess                 1     effective sample size / number of particles (1 for the oracle)
est_valid               1     1 when a tracker (or the oracle) filled the block, else 0
=====================  ====  ==================================================================

Nothing in it depends on ``desired_goal``, so goals that HER relabels stay consistent with the
observation; a policy computes goal features from ``desired_goal`` (e.g. the goal's needle
angle: :func:`goal_angle`). With ``goal_in_observation=True`` the environment appends the goal
copies of :data:`LAYOUT_WITH_GOAL` (which relabelling does not update):

=====================  ====  ==================================================================
goal_cos_sin            2     cos and sin of the goal needle angle alpha_goal
goal_in_ee2             3     estimated goal point in PSM2's detected end-effector frame (m)
tangent_in_ee2          3     estimated needle tangent at the goal, in PSM2's frame
=====================  ====  ==================================================================

``achieved_goal`` (4) = [PSM2's jaw grasp point (pivot + ``GRASP_DEPTH`` along its jaw) in PSM1's
detected EE frame (3), handover flag (1: PSM2 holds the needle and PSM1 has let go, and the
episode has not failed)]; ``desired_goal`` (4) = [estimated goal needle point in PSM1's EE frame
(3), 1].
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from regrasp_env import kinematics as kin
from regrasp_env.geometry import (
    GRASP_DEPTH,
    invert_transform,
    needle_points,
    needle_tangents,
    wrap_to_window,
)
from regrasp_env.perception import Measurement, NeedleEstimate

_FIELDS = (
    ("q1", 6), ("jaw1", 1), ("jaw1_set", 1), ("q2", 6), ("jaw2", 1), ("jaw2_set", 1),
    ("ee1_pos", 3), ("ee1_rot", 6), ("ee2_pos", 3), ("ee2_rot", 6),
    ("ee2_in_ee1_pos", 3), ("ee2_in_ee1_rot", 6),
    ("keypoints", 20), ("visible", 10),
    ("est_pos", 3), ("est_rot", 6), ("est_state", 4), ("est_pos_std", 1), ("est_rot_std", 1),
    ("est_ess", 1), ("est_valid", 1),
)
_GOAL_FIELDS = (("goal_cos_sin", 2), ("goal_in_ee2", 3), ("tangent_in_ee2", 3))


def _build_layout(fields) -> tuple[dict[str, slice], int]:
    out, i = {}, 0
    for name, n in fields:
        out[name] = slice(i, i + n)
        i += n
    return out, i


LAYOUT, OBS_SIZE = _build_layout(_FIELDS)
"""The default layout (no goal copies) and its size."""
LAYOUT_WITH_GOAL, OBS_SIZE_WITH_GOAL = _build_layout(_FIELDS + _GOAL_FIELDS)
"""The layout with ``goal_in_observation=True``."""
ESTIMATE_FIELDS = ("est_pos", "est_rot", "est_state", "est_pos_std", "est_rot_std", "est_ess",
                   "est_valid")
ESTIMATE_SIZE = sum(LAYOUT[name].stop - LAYOUT[name].start for name in ESTIMATE_FIELDS)
GOAL_SIZE = 4


def layout(goal_in_observation: bool = False) -> dict[str, slice]:
    """The layout of either observation vector."""
    return LAYOUT_WITH_GOAL if goal_in_observation else LAYOUT


def bounds(goal_in_observation: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Real bounds of every observation entry (float32 arrays)."""
    L = layout(goal_in_observation)
    n = OBS_SIZE_WITH_GOAL if goal_in_observation else OBS_SIZE
    lo = np.full(n, -1.0)
    hi = np.full(n, 1.0)
    jl, ju = kin.JOINT_LIMITS
    jaw_lo, jaw_hi = kin.JAW_LIMITS
    for arm in ("1", "2"):
        lo[L["q" + arm]], hi[L["q" + arm]] = jl, ju
        for name in ("jaw" + arm, f"jaw{arm}_set"):
            lo[L[name]], hi[L[name]] = jaw_lo, jaw_hi
    for name in ("ee1_pos", "ee2_pos", "ee2_in_ee1_pos", "est_pos") + (
            ("goal_in_ee2",) if goal_in_observation else ()):
        lo[L[name]], hi[L[name]] = -0.5, 0.5
    lo[L["keypoints"]], hi[L["keypoints"]] = -1.0, 2.0
    for name in ("visible", "est_state", "est_ess", "est_valid"):
        lo[L[name]], hi[L[name]] = 0.0, 1.0
    lo[L["est_pos_std"]], hi[L["est_pos_std"]] = 0.0, 0.1
    lo[L["est_rot_std"]], hi[L["est_rot_std"]] = 0.0, math.pi
    return lo.astype(np.float32), hi.astype(np.float32)


def goal_bounds() -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([-0.5, -0.5, -0.5, 0.0], dtype=np.float32)
    hi = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)
    return lo, hi


def rot6(R: np.ndarray) -> np.ndarray:
    return np.concatenate([R[:3, 0], R[:3, 1]])


_ROT6_CACHE: dict[bytes, np.ndarray] = {}
_ROT6_CACHE_SIZE = 64


def rot_from6(v: np.ndarray) -> np.ndarray:
    """Rotation matrix from a 6-D representation (Gram-Schmidt of the two columns).

    The last few results are kept by their input's exact value: a policy decodes the same
    observation entries several times per step (the planner, its filters, the network's
    inputs)."""
    v6 = np.asarray(v[:6], dtype=float)
    key = v6.tobytes()
    R = _ROT6_CACHE.get(key)
    if R is None:
        a, b = v6[:3], v6[3:6]
        x = a / max(np.linalg.norm(a), 1e-12)
        b = b - x * (x @ b)
        y = b / max(np.linalg.norm(b), 1e-12)
        R = np.column_stack([x, y, np.cross(x, y)])
        if len(_ROT6_CACHE) >= _ROT6_CACHE_SIZE:
            _ROT6_CACHE.clear()
        _ROT6_CACHE[key] = R
    return R.copy()


def pose_from(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    H = np.eye(4)
    H[:3, :3] = rot_from6(rot)
    H[:3, 3] = pos
    return H


def goal_entries(goal_e1: np.ndarray, tangent_e1: np.ndarray,
                 H_e1_e2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The goal-dependent entries from the goal point and tangent in PSM1's frame and PSM2's
    pose in it: ``(goal_in_ee2, tangent_in_ee2, PSM2's grasp point in PSM1's frame)``, the last
    ``GRASP_DEPTH`` along PSM2's jaw axis (the ``achieved_goal`` point)."""
    R, t = H_e1_e2[:3, :3], H_e1_e2[:3, 3]
    goal_e2 = R.T @ (goal_e1 - t)
    tangent_e2 = R.T @ tangent_e1
    grasp_e1 = R[:, 1] * GRASP_DEPTH + t
    return goal_e2, tangent_e2, grasp_e1


def decode(obs: np.ndarray) -> dict[str, np.ndarray]:
    """Split an observation vector (or a batch, last axis) into named arrays (either layout,
    told apart by the length)."""
    obs = np.asarray(obs)
    n = obs.shape[-1]
    if n == OBS_SIZE:
        L = LAYOUT
    elif n == OBS_SIZE_WITH_GOAL:
        L = LAYOUT_WITH_GOAL
    else:
        raise ValueError(f"observation vector must have {OBS_SIZE} entries (or "
                         f"{OBS_SIZE_WITH_GOAL} with goal_in_observation), got {n}")
    return {name: obs[..., s] for name, s in L.items()}


OBSERVATION_KEYS = ("observation", "achieved_goal", "desired_goal")


def check_observation(observation: Any) -> None:
    """Raise ``ValueError`` in one line unless ``observation`` is one observation dict of
    ``NeedleRegrasp-v0`` (either layout) with finite entries, naming what is wrong: the
    ``(obs, info)`` pair ``reset`` returns, a bare vector, a vector environment's batch (a
    policy keeps one episode's state: one policy per environment), a wrong size, or the layout
    fields holding NaN or inf."""
    if isinstance(observation, tuple):
        raise ValueError("a policy acts on the observation dict, got a tuple (pass obs, not the "
                         "(obs, info) pair that reset returns)")
    if not isinstance(observation, Mapping) or any(k not in observation
                                                   for k in OBSERVATION_KEYS):
        raise ValueError(f"a policy acts on the observation dict with keys {OBSERVATION_KEYS}, "
                         f"got {type(observation).__name__}")
    vec = np.asarray(observation["observation"], dtype=float)
    if vec.ndim == 2:
        raise ValueError(f"a policy acts on one observation, got a batch of {vec.shape[0]} (a "
                         "vector environment's): it keeps one episode's state, so give each "
                         "environment its own policy and pass it that environment's observation")
    if vec.shape not in ((OBS_SIZE,), (OBS_SIZE_WITH_GOAL,)):
        raise ValueError(f"observation['observation'] must have {OBS_SIZE} entries (or "
                         f"{OBS_SIZE_WITH_GOAL} with goal_in_observation), got shape {vec.shape}")
    goals = {k: np.asarray(observation[k], dtype=float) for k in OBSERVATION_KEYS[1:]}
    for key, goal in goals.items():
        if goal.shape != (GOAL_SIZE,):
            raise ValueError(f"observation[{key!r}] must have {GOAL_SIZE} entries, got shape "
                             f"{goal.shape}")
    finite = np.isfinite(vec)
    bad = [] if finite.all() else [name for name, sl in layout(
        vec.shape[0] == OBS_SIZE_WITH_GOAL).items() if not finite[sl].all()]
    bad += [key for key, goal in goals.items() if not np.isfinite(goal).all()]
    if bad:
        raise ValueError(f"the observation has NaN or inf in {', '.join(bad)}")


def decode_dict(observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """:func:`decode` of ``observation["observation"]`` (as float64) plus the goals
    (``"achieved_goal"``, ``"desired_goal"``) of the observation dict."""
    out = decode(np.asarray(observation["observation"], dtype=float))
    out["achieved_goal"] = np.asarray(observation["achieved_goal"], dtype=float)
    out["desired_goal"] = np.asarray(observation["desired_goal"], dtype=float)
    return out


def goal_angle(desired_goal: np.ndarray, H_e1_n: np.ndarray) -> float:
    """The goal's needle angle alpha (rad, in the window around pi) from the desired goal point
    (in PSM1's frame) and the needle pose relative to PSM1 it was computed with."""
    p = H_e1_n[:3, :3].T @ (np.asarray(desired_goal[:3], dtype=float) - H_e1_n[:3, 3])
    return float(wrap_to_window(math.atan2(p[1], p[0]), math.pi))


def estimate_block(estimate: NeedleEstimate | None) -> np.ndarray:
    """The ``est_*`` entries (:data:`ESTIMATE_FIELDS`, 17 values, in layout order) for an
    estimate: relative pose, grasp state in G's unit cube (0.5 where undefined, clipped), spread
    (capped at the bounds), ``ess / N`` and ``est_valid = 1``; all zeros for ``None`` (no tracker
    ran). Never NaN."""
    if estimate is None:
        return np.zeros(ESTIMATE_SIZE)
    su = estimate.state_unit
    s = np.full(4, 0.5) if su is None else np.clip(np.nan_to_num(su, nan=0.5), 0.0, 1.0)
    H = estimate.H_e_n
    out = np.concatenate([H[:3, 3], rot6(H), s,
                          [min(estimate.pos_std, 0.1), min(estimate.rot_std, math.pi),
                           float(np.clip(estimate.ess_fraction, 0.0, 1.0)), 1.0]])
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


_LO, _HI = bounds()
_LO_G, _HI_G = bounds(goal_in_observation=True)
_GLO, _GHI = goal_bounds()


def assemble(q: np.ndarray, jaws: np.ndarray, jaw_setpoints: np.ndarray,
             measurement: Measurement, estimate: NeedleEstimate | None,
             prior_H_e1_n: np.ndarray, alpha_goal: float, needle_radius: float,
             image_size: tuple[int, int], handover: bool, goal_in_observation: bool = False
             ) -> dict[str, np.ndarray]:
    """The goal-conditioned observation dict of one step (the layout of this module).

    :param q: exact joints ``(2, 6)`` of PSM1 and PSM2.
    :param jaws: exact jaw angles ``(2,)``.
    :param jaw_setpoints: the jaw controllers' set points ``(2,)``.
    :param measurement: this step's perception (detected EE poses of both arms, keypoints).
    :param estimate: the tracker's needle estimate relative to PSM1, or ``None``.
    :param prior_H_e1_n: the needle pose relative to PSM1 assumed when there is no estimate.
    :param alpha_goal: the goal needle angle (rad).
    :param needle_radius: needle radius (m).
    :param image_size: ``(width, height)`` of the images (px), to scale the keypoints.
    :param handover: the achieved handover flag.
    :param goal_in_observation: append the goal copies (:data:`LAYOUT_WITH_GOAL`).
    """
    L = layout(goal_in_observation)
    lo, hi = (_LO_G, _HI_G) if goal_in_observation else (_LO, _HI)
    o = np.zeros(lo.shape[0])
    o[L["q1"]], o[L["jaw1"]], o[L["jaw1_set"]] = q[0], jaws[0], jaw_setpoints[0]
    o[L["q2"]], o[L["jaw2"]], o[L["jaw2_set"]] = q[1], jaws[1], jaw_setpoints[1]
    H1, H2 = measurement.ee_poses[0], measurement.ee_poses[1]
    o[L["ee1_pos"]], o[L["ee1_rot"]] = H1[:3, 3], rot6(H1)
    o[L["ee2_pos"]], o[L["ee2_rot"]] = H2[:3, 3], rot6(H2)
    H12 = invert_transform(H1) @ H2
    o[L["ee2_in_ee1_pos"]], o[L["ee2_in_ee1_rot"]] = H12[:3, 3], rot6(H12)
    size = np.array(image_size, dtype=float)
    vis = measurement.visible
    kp = np.where(vis[..., None], measurement.keypoints / size, 0.0)
    o[L["keypoints"]] = np.clip(kp, -1.0, 2.0).ravel()
    o[L["visible"]] = vis.ravel()
    if estimate is not None:
        o[slice(L["est_pos"].start, L["est_valid"].stop)] = estimate_block(estimate)
        H_e1_n = estimate.H_e_n
    else:
        H_e1_n = prior_H_e1_n
    goal_n = needle_points(alpha_goal, needle_radius)
    goal_e1 = H_e1_n[:3, :3] @ goal_n + H_e1_n[:3, 3]
    tangent_e1 = H_e1_n[:3, :3] @ needle_tangents(alpha_goal)
    goal_e2, tangent_e2, grasp_pt = goal_entries(goal_e1, tangent_e1, H12)
    if goal_in_observation:
        o[L["goal_cos_sin"]] = math.cos(alpha_goal), math.sin(alpha_goal)
        o[L["goal_in_ee2"]], o[L["tangent_in_ee2"]] = goal_e2, tangent_e2
    achieved = np.concatenate([grasp_pt, [float(handover)]])
    desired = np.concatenate([goal_e1, [1.0]])
    return {
        "observation": np.clip(o, lo, hi).astype(np.float32),
        "achieved_goal": np.clip(achieved, _GLO, _GHI).astype(np.float32),
        "desired_goal": np.clip(desired, _GLO, _GHI).astype(np.float32),
    }
