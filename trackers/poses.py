"""Batched pose arithmetic for particle sets, in a structure-of-arrays layout.

A set of ``N`` needle poses ``H_a_n`` (needle frame {n} in some frame {a}) is stored as one
array ``F`` of shape ``(3, 4, N)``: ``F[:, 0]``, ``F[:, 1]``, ``F[:, 2]`` are the needle axes
``x_n, y_n, z_n`` (the columns ``r1, r2, r3`` of the rotation) and ``F[:, 3]`` is the needle
centre ``t``, each as a ``(3, N)`` block whose rows (``F[i, j]``, shape ``(N,)``) are contiguous.
This is what the likelihood consumes (it only needs ``r1, r2, r3, t``), and it makes the common
operations one BLAS call or a handful of elementwise operations on contiguous rows:

* a rigid transform ``H`` of all poses: ``R_H @ F.reshape(3, 4N)``, then ``t += t_H``;
* body-frame rotation noise ``R_i <- R_i exp([omega_i]x)``: Rodrigues' formula per particle,
  written elementwise (:func:`rotate_body`);
* weighted means: ``F @ w``.

Conversion to and from ``(N, 4, 4)`` matrices: :func:`axes_to_matrices`,
:func:`matrices_to_axes`.

:func:`grasp_axes` is a fused, vectorised evaluation of the needle pose relative to the
end-effector, ``H_e_n = state_to_pose(s)^-1`` (:func:`regrasp_env.geometry.state_to_pose`), for the
reparameterised states ``s = (alpha, w, u, v)`` (paper Eq. (5) and Sec. II-B). It is the hot path
of cPFrp (one call per frame on 2000 particles); the geometry module's validated, general version
takes about 0.8 ms for 2000 states, this one about 0.05 ms. The test suite pins the two together.
"""

from __future__ import annotations

import math

import numpy as np

from regrasp_env.geometry import project_to_so3
from regrasp_env.observation import rot_from6
from trackers import kernels

TWO_PI = 2.0 * np.pi


# --------------------------------------------------------------------------------------------
# layout conversions and rigid transforms
# --------------------------------------------------------------------------------------------
def axes_to_matrices(F: np.ndarray) -> np.ndarray:
    """``(3, 4, N)`` axes -> ``(N, 4, 4)`` homogeneous matrices."""
    n = F.shape[-1]
    H = np.zeros((n, 4, 4))
    H[:, :3, :] = np.moveaxis(F, -1, 0)
    H[:, 3, 3] = 1.0
    return H


def matrices_to_axes(H: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` (or ``(4, 4)``) homogeneous matrices -> ``(3, 4, N)`` axes."""
    H = np.asarray(H, dtype=float)
    if H.ndim == 2:
        H = H[None]
    return np.ascontiguousarray(np.moveaxis(H[:, :3, :], 0, -1))


def transform_axes(H: np.ndarray, F: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Compose a single rigid transform ``H`` (4, 4) with every pose: ``H @ H_i``.

    ``out`` may be ``F`` itself (in place). Index particle sets with :func:`take_particles`
    (``F[:, :, idx]`` is not C-contiguous).
    """
    n = F.shape[-1]
    if out is None:
        out = np.empty((3, 4, n))
    if out.flags.c_contiguous and out is not F:
        np.matmul(H[:3, :3], F.reshape(3, 4 * n), out=out.reshape(3, 4 * n))
    else:  # in place or a non-contiguous target: reshape would copy, so assign
        out[...] = (H[:3, :3] @ F.reshape(3, 4 * n)).reshape(3, 4, n)
    out[:, 3] += H[:3, 3, None]
    return out


def take_particles(F: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The poses ``F[:, :, idx]`` as a new C-contiguous ``(3, 4, len(idx))`` array."""
    return np.take(F, idx, axis=2)


# --------------------------------------------------------------------------------------------
# grasp state -> pose of the needle relative to the end-effector
# --------------------------------------------------------------------------------------------
def grasp_axes(states: np.ndarray, radius: float, out: np.ndarray | None = None) -> np.ndarray:
    """Needle poses relative to the end-effector, ``H_e_n``, as ``(3, 4, N)`` axes.

    Closed form of ``invert_transform(state_to_pose(s, radius))``. With ``D`` the unit vector from
    the grasped point ``g = r [cos a, sin a, 0]`` to the jaw pivot ``b_e = g + d D`` (all in {n}),
    ``D = [sin phi cos theta, sin phi sin theta, cos phi]``: ``y_e = -D``,
    ``x_e = (y_e x t(a)) / |.|= [cos phi cos a, cos phi sin a, -sin phi cos(theta - a)] / n`` with
    ``n = sqrt(cos^2 phi + sin^2 phi cos^2(theta - a))``, ``z_e = x_e x y_e``. The rotation
    ``R_e_n = [x_e y_e z_e]^T`` and the centre ``t_e_n = -R_e_n b_e
    = [-r cos phi / n, r sin phi cos(theta - a) + d, -r z_e . (cos a, sin a, 0)]``.

    :param states: ``(N, 4)`` states ``(alpha, w, u, v)`` (not validated: keep them in G).
    :param radius: needle radius (m).
    :param out: optional preallocated ``(3, 4, N)`` output.

    With :data:`trackers.kernels.ENABLED` the compiled kernel computes the same to rounding (its
    sin and cos are within an ulp of the library's; see :mod:`trackers.kernels`).
    """
    s = np.asarray(states, dtype=float)
    n = s.shape[0]
    if out is None:
        out = np.empty((3, 4, n))
    if kernels.ENABLED and out.flags.c_contiguous:
        return kernels.grasp_axes_kernel(s, radius, out)
    return grasp_axes_numpy(s, radius, out)


def grasp_axes_numpy(s: np.ndarray, radius: float, out: np.ndarray) -> np.ndarray:
    """The numpy form of :func:`grasp_axes` (the reference of the compiled kernel)."""
    mul = np.multiply
    alpha = s[:, 0]
    ca, sa = np.cos(alpha), np.sin(alpha)
    theta = TWO_PI * s[:, 2]
    ct, st = np.cos(theta), np.sin(theta)
    cp = 2.0 * s[:, 3] - 1.0
    sp = 1.0 - cp * cp
    np.sqrt(np.maximum(sp, 0.0, out=sp), out=sp)
    d0 = mul(sp, ct, out=out[1, 0])  # D = [sp ct, sp st, cp]; y_e = -D (negated below)
    d1 = mul(sp, st, out=out[1, 1])
    c_ta = ct * ca
    c_ta += st * sa  # cos(theta - alpha)
    sc = mul(sp, c_ta, out=c_ta)
    inv_n = cp * cp
    inv_n += sc * sc
    np.sqrt(np.maximum(inv_n, 1e-300, out=inv_n), out=inv_n)
    np.divide(1.0, inv_n, out=inv_n)
    cpn = cp * inv_n
    x0 = mul(cpn, ca, out=out[0, 0])
    x1 = mul(cpn, sa, out=out[0, 1])
    x2 = mul(sc, inv_n, out=out[0, 2])
    np.negative(x2, out=x2)
    # z_e = x_e x y_e = D x x_e
    z0 = mul(d1, x2, out=out[2, 0])
    z0 -= cp * x1
    z1 = mul(cp, x0, out=out[2, 1])
    z1 -= d0 * x2
    z2 = mul(d0, x1, out=out[2, 2])
    z2 -= d1 * x0
    mul(cpn, -radius, out=out[0, 3])
    t1 = mul(sc, radius, out=out[1, 3])
    t1 += np.cbrt(s[:, 1])  # + d
    t2 = mul(z0, ca, out=out[2, 3])
    t2 += z1 * sa
    t2 *= -radius
    np.negative(d0, out=d0)
    np.negative(d1, out=d1)
    np.negative(cp, out=out[1, 2])
    return out


# --------------------------------------------------------------------------------------------
# rotations
# --------------------------------------------------------------------------------------------
def _series(first: int) -> tuple[float, ...]:
    """Coefficients of ``sum_k (-1)^k x^k / (2k + first)!`` for k = 0..5."""
    return tuple((-1.0) ** k / math.factorial(2 * k + first) for k in range(6))


_SINC_SERIES = _series(1)   # sin(th) / th         = sum (-1)^k th^2k / (2k + 1)!
_COSC_SERIES = _series(2)   # (1 - cos th) / th^2  = sum (-1)^k th^2k / (2k + 2)!
_SINC_ARRAY = np.array(_SINC_SERIES)
_COSC_ARRAY = np.array(_COSC_SERIES)


def _horner(x: np.ndarray, coeffs: tuple[float, ...]) -> np.ndarray:
    out = np.full_like(x, coeffs[-1])
    for c in coeffs[-2::-1]:
        out *= x
        out += c
    return out


def rodrigues(omega: np.ndarray) -> tuple[np.ndarray, ...]:
    """Entries of ``E = exp([omega_i]x)`` for every column of ``omega`` ``(3, N)``, row-major:
    ``(e00, e01, e02, e10, e11, e12, e20, e21, e22)``, each ``(N,)``.

    Rodrigues: ``E = I + a [w]x + b [w]x^2`` with ``a = sin th / th``, ``b = (1 - cos th)/th^2``
    and ``[w]x^2 = w w^T - th^2 I``. When every angle is below 0.5 rad (motion noise) ``a`` and
    ``b`` are their Taylor series in ``th^2`` to ``th^10``, exact to ~1e-13 there and
    without transcendental functions; otherwise the closed forms (series near 0).
    """
    wx, wy, wz = omega
    th2 = wx * wx + wy * wy + wz * wz
    if th2.size and float(th2.max()) < 0.25:
        a = _horner(th2, _SINC_SERIES)
        b = _horner(th2, _COSC_SERIES)
    else:
        th = np.sqrt(th2)
        small = th < 1e-6
        safe = np.where(small, 1.0, th)
        a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
        b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    c = 1.0 - b * th2
    bxy, bxz, byz = b * wx * wy, b * wx * wz, b * wy * wz
    awx, awy, awz = a * wx, a * wy, a * wz
    return (c + b * wx * wx, bxy - awz, bxz + awy,
            bxy + awz, c + b * wy * wy, byz - awx,
            bxz - awy, byz + awx, c + b * wz * wz)


def rotate_body(F: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Right-multiply every rotation by ``exp([omega_i]x)`` (in place on ``F``; returns ``F``).

    :param F: ``(3, 4, N)`` poses; only the rotation blocks ``F[:, :3]`` change.
    :param omega: ``(3, N)`` rotation vectors in the body (needle) frame (rad).

    The new column ``k`` is ``sum_j r_j E[j, k]`` (:func:`rodrigues`); compiled with
    :data:`trackers.kernels.ENABLED` (the same operations, to the bit).
    """
    if kernels.ENABLED and F.flags.c_contiguous and F.dtype == np.float64:
        wx, wy, wz = omega
        th2 = wx * wx + wy * wy + wz * wz
        series = bool(th2.size and float(th2.max()) < 0.25)
        return kernels.rotate_body_kernel(F, omega, series, _SINC_ARRAY, _COSC_ARRAY)
    e00, e01, e02, e10, e11, e12, e20, e21, e22 = rodrigues(omega)
    r1, r2, r3 = F[:, 0].copy(), F[:, 1].copy(), F[:, 2].copy()
    F[:, 0] = r1 * e00 + r2 * e10 + r3 * e20
    F[:, 1] = r1 * e01 + r2 * e11 + r3 * e21
    F[:, 2] = r1 * e02 + r2 * e12 + r3 * e22
    return F


# project_to_so3 (nearest rotation) and rotation_from_6d (Gram-Schmidt of the 6-D
# representation) are the environment's own: regrasp_env.geometry / regrasp_env.observation.
rotation_from_6d = rot_from6


# --------------------------------------------------------------------------------------------
# weighted statistics of pose sets
# --------------------------------------------------------------------------------------------
def weighted_mean_pose(F: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean pose: mean centre and the chordal L2 mean rotation.

    The chordal mean ``argmin_R sum w_i |R - R_i|_F^2`` is the SVD projection of ``sum w_i R_i``
    (Hartley et al. 2013). Returns ``(R (3, 3), t (3,))``.
    """
    M = kernels.weighted_axes_mean_kernel(F, w) if kernels.ENABLED else F @ w  # (3, 4)
    return project_to_so3(M[:, :3]), M[:, 3].copy()


def pose_spread(F: np.ndarray, w: np.ndarray, R_ref: np.ndarray,
                t_ref: np.ndarray) -> tuple[float, float]:
    """Weighted RMS position (m) and rotation (rad) deviation of the poses from a reference.

    The angle between ``R_ref`` and ``R_i`` is computed from their chordal distance,
    ``|R_ref - R_i|_F = 2 sqrt(2) sin(angle / 2)``, which is accurate for small angles (the
    trace formula's ``arccos(1 - x)`` turns rounding into ~1e-8 rad, so a set collapsed on the
    reference showed a spread of that size instead of zero). Compiled with
    :data:`trackers.kernels.ENABLED` (one pass; equal to rounding: the sums accumulate in another
    order than numpy's)."""
    if kernels.ENABLED and F.dtype == np.float64:
        return kernels.pose_spread_kernel(F, w, R_ref, t_ref)
    dt = F[:, 3] - t_ref[:, None]
    pos = float(np.sqrt(max(np.dot(w, (dt * dt).sum(axis=0)), 0.0)))
    dR = F[:, :3] - R_ref[:, :, None]
    chord = np.sqrt((dR * dR).sum(axis=(0, 1)))
    ang = 2.0 * np.arcsin(np.minimum(chord / _CHORD_PI, 1.0))
    rot = float(np.sqrt(max(np.dot(w, ang * ang), 0.0)))
    return pos, rot


_CHORD_PI = 2.0 * math.sqrt(2.0)
"""Chordal distance ``|R1 - R2|_F`` of two rotations half a turn apart."""


def kabsch(model: np.ndarray, data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid fit ``data ~ R model + t`` (Kabsch/Umeyama without scale).

    :param model: ``(M, 3)`` points in the body frame.
    :param data: ``(M, 3)`` corresponding measured points; ``M >= 3``, not collinear.
    :return: ``(R (3, 3), t (3,))``.
    """
    pm, pd = model.mean(axis=0), data.mean(axis=0)
    C = (data - pd).T @ (model - pm)  # sum (x_k)(p_k)^T
    R = project_to_so3(C)
    return R, pd - R @ pm
