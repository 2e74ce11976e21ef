"""Feasibility of needle poses relative to the holding end-effector (pose-state trackers).

A relative pose ``H_n_e`` (EE in the needle frame) is *feasible* when

1. its grasp projection ``s = pose_to_state(H_n_e)`` (paper Eqs. (10)-(14)) is defined and lies
   in G, and
2. the pose is a contact grasp within tolerance: ``state_to_pose(s)`` is within ``pos_tol`` (EE
   pivot position, m) and ``rot_tol`` (geodesic rotation angle, rad) of ``H_n_e``.

The projection keeps the jaw axis and the pivot-to-plane distance, so the two residuals are exactly
the two directions a 6-D pose can leave the 4-D grasp manifold: the position residual is the radial
miss of the jaw axis from the needle wire, the rotation residual the twist of the jaws about their
axis away from clamping the wire.

:func:`grasp_feasibility` is vectorised and never raises for degenerate poses (jaw axis parallel
to the needle plane, pivot in the plane): those are reported undefined and infeasible. It calls
:func:`regrasp_env.geometry.pose_to_state` and :func:`~regrasp_env.geometry.state_to_pose` on the
well-defined subsets only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regrasp_env import geometry as geo

_PARALLEL_TOL = 1e-9


@dataclass(frozen=True)
class Feasibility:
    """Per-pose results, all of shape ``(N,)`` except ``states`` ``(N, 4)`` (NaN if undefined)."""

    states: np.ndarray
    defined: np.ndarray
    in_box: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    feasible: np.ndarray


def project_states(H_n_e: np.ndarray, box: geo.GraspBox) -> tuple[np.ndarray, np.ndarray]:
    """``pose_to_state`` of ``(N, 4, 4)`` poses without raising: ``(states (N, 4), defined (N,))``
    with NaN rows where the projection is undefined."""
    H = np.asarray(H_n_e, dtype=float)
    if H.ndim == 2:
        H = H[None]
    yz = H[:, 2, 1]
    bz = H[:, 2, 3]
    with np.errstate(invalid="ignore"):
        defined = (np.isfinite(H).all(axis=(1, 2)) & (np.abs(yz) >= _PARALLEL_TOL)
                   & (bz != 0.0))
    states = np.full((H.shape[0], 4), np.nan)
    if defined.any():
        states[defined] = geo.pose_to_state(H[defined], box, _PARALLEL_TOL)
    return states, defined


def grasp_feasibility(H_n_e: np.ndarray, radius: float, box: geo.GraspBox, pos_tol: float,
                      rot_tol: float) -> Feasibility:
    """Project ``H_n_e`` ``(N, 4, 4)`` to grasp states and test feasibility (module docstring)."""
    H = np.asarray(H_n_e, dtype=float)
    if H.ndim == 2:
        H = H[None]
    n = H.shape[0]
    states, defined = project_states(H, box)
    in_box = defined & box.contains(states)
    pos_err = np.full(n, np.inf)
    rot_err = np.full(n, np.inf)
    if in_box.any():
        s = states[in_box]
        # state_to_pose rejects a jaw axis parallel to the wire tangent (x_e undefined)
        cp = 2.0 * s[:, 3] - 1.0
        sc = np.sqrt(np.maximum(1.0 - cp * cp, 0.0)) * np.cos(2.0 * np.pi * s[:, 2] - s[:, 0])
        regular = cp * cp + sc * sc > 1e-18
        idx = np.flatnonzero(in_box)[regular]
        if idx.size:
            Hp = geo.state_to_pose(states[idx], radius)
            pos_err[idx] = np.linalg.norm(H[idx, :3, 3] - Hp[:, :3, 3], axis=-1)
            rot_err[idx] = geo.rotation_angle(H[idx, :3, :3], Hp[:, :3, :3])
    feasible = in_box & (pos_err <= pos_tol) & (rot_err <= rot_tol)
    return Feasibility(states=states, defined=defined, in_box=in_box, pos_err=pos_err,
                       rot_err=rot_err, feasible=feasible)
