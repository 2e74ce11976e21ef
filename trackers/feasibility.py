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

import math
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


def pose_feasibility(H_n_e: np.ndarray, radius: float, box: geo.GraspBox, pos_tol: float,
                     rot_tol: float) -> Feasibility:
    """:func:`grasp_feasibility` of a single pose ``(4, 4)``, in scalar arithmetic (the output of
    the pose-state trackers needs it every frame; the batched form costs ~0.2 ms for one pose in
    numpy overhead). The same operations in the same order, with numpy's own ``arctan2``,
    ``arccos`` and ``power`` (they differ from the C library's in the last bit): the same
    results (tests pin the two together). Returns arrays of length 1, as
    :func:`grasp_feasibility`."""
    H = np.asarray(H_n_e, dtype=float)
    undefined = Feasibility(states=np.full((1, 4), np.nan), defined=np.zeros(1, dtype=bool),
                            in_box=np.zeros(1, dtype=bool), pos_err=np.full(1, np.inf),
                            rot_err=np.full(1, np.inf), feasible=np.zeros(1, dtype=bool))
    if H.shape != (4, 4):
        raise ValueError(f"H_n_e must have shape (4, 4), got {H.shape}")
    if not np.isfinite(H).all():
        return undefined
    (bx, by, bz), (yx, yy, yz) = H[:3, 3].tolist(), H[:3, 1].tolist()
    if abs(yz) < _PARALLEL_TOL or bz == 0.0:
        return undefined
    # pose -> (alpha, d, theta, phi): the jaw axis meets the needle plane at g = b + beta y
    beta = -bz / yz
    gx, gy, gz = bx + beta * yx, by + beta * yy, bz + beta * yz
    alpha = _wrap(_np1(np.arctan2, gy, gx), box.alpha_center)
    rx, ry, rz = bx - gx, by - gy, bz - gz
    d = math.sqrt(rx * rx + ry * ry + rz * rz)
    theta = _wrap(_np1(np.arctan2, ry, rx), box.theta_center)
    phi = _np1(np.arccos, min(max(rz / d, -1.0), 1.0))
    state = np.array([alpha, _np1(np.power, d, 3), theta / geo.TWO_PI,
                      0.5 * (math.cos(phi) + 1.0)])
    tol = 1e-12 * np.maximum(1.0, np.abs(box.s_max))  # as GraspBox.contains
    in_box = all(lo - e <= v <= hi + e for v, lo, hi, e in
                 zip(state.tolist(), box.s_min.tolist(), box.s_max.tolist(), tol.tolist(),
                     strict=True))
    pos_err = rot_err = math.inf
    if in_box:
        cp = 2.0 * state[3] - 1.0
        sc = math.sqrt(max(1.0 - cp * cp, 0.0)) * math.cos(geo.TWO_PI * state[2] - alpha)
        if cp * cp + sc * sc > 1e-18:  # the jaw axis is not along the wire tangent
            # state -> H_n_e of the contact grasp (geometry.state_to_pose, in scalars)
            phi2 = _np1(np.arccos, min(max(cp, -1.0), 1.0))
            d2 = _np1(np.cbrt, float(state[1]))
            th2 = geo.TWO_PI * state[2]
            ca, sa = math.cos(alpha), math.sin(alpha)
            D = (math.sin(phi2) * math.cos(th2), math.sin(phi2) * math.sin(th2), math.cos(phi2))
            b = (radius * ca + d2 * D[0], radius * sa + d2 * D[1], d2 * D[2])
            y = (-D[0], -D[1], -D[2])
            t = (-sa, ca, 0.0)
            x = (y[1] * t[2] - y[2] * t[1], y[2] * t[0] - y[0] * t[2], y[0] * t[1] - y[1] * t[0])
            nx = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
            x = (x[0] / nx, x[1] / nx, x[2] / nx)
            z = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
            ex, ey, ez = bx - b[0], by - b[1], bz - b[2]
            pos_err = math.sqrt(ex * ex + ey * ey + ez * ez)
            Rp = np.array([x, y, z]).T  # columns x_e, y_e, z_e
            rot_err = float(geo.rotation_angle(H[:3, :3], Rp))
    feasible = in_box and pos_err <= pos_tol and rot_err <= rot_tol
    return Feasibility(states=state[None], defined=np.ones(1, dtype=bool),
                       in_box=np.array([in_box]), pos_err=np.array([pos_err]),
                       rot_err=np.array([rot_err]), feasible=np.array([feasible]))


def _np1(fn, *args: float) -> float:
    """``fn`` (a numpy ufunc) on one value, through its array loop (numpy's SIMD functions)."""
    return float(fn(*(np.array([a]) for a in args))[0])


def _wrap(angle: float, center: float) -> float:
    """:func:`regrasp_env.geometry.wrap_to_window` for one angle."""
    return (angle - center + math.pi) % geo.TWO_PI + center - math.pi
