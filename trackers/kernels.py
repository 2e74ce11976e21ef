"""Compiled per-particle loops (numba) behind the trackers' hot paths, with a numpy fallback.

The numpy forms of the likelihood (:mod:`trackers.likelihood`) and of the grasp poses
(:mod:`trackers.poses`) are vectorised over particles, but at 2000 particles each of their ~200
array operations costs more in dispatch than in arithmetic. The kernels here run the same
arithmetic once per particle, in registers:

* :func:`grasp_axes_kernel`: the needle poses ``H_e_n`` of grasp states (``(3, 4, N)`` axes);
* :func:`loglik_kernel`: the points-to-ellipse log-likelihood of ``(3, 4, N)`` needle poses,
  optionally composed with one rigid transform first (the detected EE pose), so the
  camera-frame poses are never stored;
* :func:`rotate_body_kernel` (the PF's rotation noise), :func:`add_scaled_noise_and_clip` (the
  paper's cPFrp motion), :func:`sorted_search` (resampling's inverse-CDF lookup),
  :func:`residual_stats_kernel` (the EE-noise likelihood, an option).

They perform the same IEEE operations in the same order as the numpy code, so they give the same
bits: elementwise arithmetic rounds the same in both; numpy's BLAS products (the conic's 6-term
products, the 3x3 rotation of the poses) accumulate as chains of fused multiply-adds, which the
kernels write out with LLVM's ``fma``; numpy's own SIMD transcendental functions, which differ
from the C library's in the last bit (``cbrt``, ``exp``, ``log``, ``arccos``, ``arctan2``,
``power``), stay numpy calls outside the kernels (``sin``, ``cos`` and ``sqrt`` agree). The tests
check the bits of each kernel against its numpy form, and whole tracking runs with and without
the kernels.

Numba is a dependency of the package; without it (or with ``NEEDLE_REGRASP_NUMBA=0`` in the
environment, read at import) every caller uses the numpy code, with the same results.
:data:`ENABLED` says which path is in use; :func:`use_numba` switches it at run time (tests).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np

ENV_VAR = "NEEDLE_REGRASP_NUMBA"
"""Environment variable: ``0``/``false``/``no``/``off`` disables the compiled kernels."""

LOG_LIK_PENALTY = -1.0e6  # trackers.likelihood.LOG_LIK_PENALTY (kept equal by a test)
_TINY = 1e-300

try:  # pragma: no cover - depends on the installation
    if os.environ.get(ENV_VAR, "1").strip().lower() in ("0", "false", "no", "off"):
        raise ImportError(f"disabled by {ENV_VAR}")
    import numba

    AVAILABLE = True
except ImportError:  # pragma: no cover
    numba = None  # type: ignore[assignment]
    AVAILABLE = False

ENABLED = AVAILABLE
"""Whether the trackers use the compiled kernels (numba importable and not disabled)."""


def use_numba(flag: bool) -> bool:
    """Switch the kernels on or off (on only if numba is available); returns the old state."""
    global ENABLED
    old = ENABLED
    ENABLED = bool(flag) and AVAILABLE
    return old


def _jit(fn: Callable[..., Any]) -> Callable[..., Any]:
    if not AVAILABLE:  # pragma: no cover
        return fn
    # error_model numpy: IEEE division (inf/nan, as numpy), no ZeroDivisionError; no fastmath:
    # no reassociation or FMA contraction, so the operations round as numpy's do
    return numba.njit(cache=True, error_model="numpy", nogil=True)(fn)


if AVAILABLE:  # pragma: no branch
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic

    @intrinsic
    def _fma(typingctx, a, b, c):  # pragma: no cover - compiled
        """``a * b + c`` rounded once (LLVM's fma): the BLAS kernels' accumulation step, so that
        a product written as a chain of these rounds as numpy's matrix products do."""
        sig = types.float64(types.float64, types.float64, types.float64)

        def codegen(context, builder, signature, args):
            d = ir.DoubleType()
            fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
            return builder.call(fn, args)

        return sig, codegen
else:  # pragma: no cover
    def _fma(a, b, c):  # type: ignore[misc]
        return a * b + c


@_jit
def _grasp_axes(S, d, radius, out):  # pragma: no cover - compiled
    two_pi = 2.0 * np.pi
    for j in range(S.shape[0]):
        alpha = S[j, 0]
        ca = math.cos(alpha)
        sa = math.sin(alpha)
        theta = two_pi * S[j, 2]
        ct = math.cos(theta)
        st = math.sin(theta)
        cp = 2.0 * S[j, 3] - 1.0
        sp = 1.0 - cp * cp
        sp = math.sqrt(max(sp, 0.0))
        d0 = sp * ct
        d1 = sp * st
        c_ta = ct * ca
        c_ta += st * sa
        sc = sp * c_ta
        inv_n = cp * cp
        inv_n += sc * sc
        inv_n = 1.0 / math.sqrt(max(inv_n, 1e-300))
        cpn = cp * inv_n
        x0 = cpn * ca
        x1 = cpn * sa
        x2 = -(sc * inv_n)
        z0 = d1 * x2
        z0 -= cp * x1
        z1 = cp * x0
        z1 -= d0 * x2
        z2 = d0 * x1
        z2 -= d1 * x0
        t1 = sc * radius
        t1 += d[j]
        t2 = z0 * ca
        t2 += z1 * sa
        t2 *= -radius
        out[0, 0, j] = x0
        out[0, 1, j] = x1
        out[0, 2, j] = x2
        out[0, 3, j] = cpn * -radius
        out[1, 0, j] = -d0
        out[1, 1, j] = -d1
        out[1, 2, j] = -cp
        out[1, 3, j] = t1
        out[2, 0, j] = z0
        out[2, 1, j] = z1
        out[2, 2, j] = z2
        out[2, 3, j] = t2


def grasp_axes_kernel(states: np.ndarray, radius: float, out: np.ndarray) -> np.ndarray:
    """:func:`trackers.poses.grasp_axes` compiled (``states`` ``(N, 4)`` float64, ``out``
    ``(3, 4, N)`` C-contiguous)."""
    S = np.ascontiguousarray(states, dtype=float)
    _grasp_axes(S, np.cbrt(S[:, 1]), float(radius), out)
    return out


@_jit
def _pose_rows(F, transform, R, t, W):  # pragma: no cover - compiled
    """Rows 0..11 of ``W``: r1, r2, r3, t (x, y, z each) of the poses ``R F + t`` (or ``F``);
    returns them."""
    n = F.shape[2]
    if not transform:
        for a in range(4):
            for i in range(3):
                for j in range(n):
                    W[3 * a + i, j] = F[i, a, j]
        return (W[0], W[1], W[2], W[3], W[4], W[5], W[6], W[7], W[8], W[9], W[10], W[11])
    for a in range(4):
        for i in range(3):
            ri0 = R[i, 0]
            ri1 = R[i, 1]
            ri2 = R[i, 2]
            row = W[3 * a + i]
            for j in range(n):  # as BLAS: ((r0 f0) + r1 f1) + r2 f2, each step one FMA
                row[j] = _fma(ri2, F[2, a, j], _fma(ri1, F[1, a, j], ri0 * F[0, a, j]))
    for i in range(3):
        row = W[9 + i]
        ti = t[i]
        for j in range(n):
            row[j] = row[j] + ti
    return (W[0], W[1], W[2], W[3], W[4], W[5], W[6], W[7], W[8], W[9], W[10], W[11])


@_jit
def _dot6(a0, a1, a2, a3, a4, a5, b0, b1, b2, b3, b4, b5):  # pragma: no cover - compiled
    return _fma(a5, b5, _fma(a4, b4, _fma(a3, b3, _fma(a2, b2, _fma(a1, b1, a0 * b0)))))


@_jit
def _loglik(F, transform, R, t, ends, rows0, rows1, f, cx, cy, base, near, radius, sigma_o,
            out, W):  # pragma: no cover - compiled
    # stage by stage over contiguous rows (each loop over particles vectorises); per particle
    # the operations are those of trackers.likelihood.log_likelihood_axes_numpy, in its order
    n = F.shape[2]
    r1x, r1y, r1z, r2x, r2y, r2z, r3x, r3y, r3z, tx, ty, tz = _pose_rows(F, transform, R, t, W)
    sq = W[12]
    for j in range(n):
        sq[j] = 0.0
    # ---- tail / tip: reprojection error in pixels
    for e in range(ends.shape[0]):
        sr = ends[e, 1] * radius
        du0 = cx - ends[e, 2]
        dv0 = cy - ends[e, 3]
        if ends[e, 0] == 0.0:
            for j in range(n):
                iz = f / (tz[j] + sr * r2z[j])
                du = (tx[j] + sr * r2x[j]) * iz + du0
                dv = (ty[j] + sr * r2y[j]) * iz + dv0
                sq[j] += du * du
                sq[j] += dv * dv
        else:
            for j in range(n):
                iz = f / (tz[j] + sr * r2z[j])
                du = (tx[j] + sr * r2x[j]) * iz - base * iz + du0
                dv = (ty[j] + sr * r2y[j]) * iz + dv0
                sq[j] += du * du
                sq[j] += dv * dv
    # ---- body: first-order geometric distance to the projected circle
    p0 = rows0.shape[0] // 3
    p1 = rows1.shape[0] // 3
    if p0 + p1 > 0:
        r_sq = radius * radius
        a1x, a2x, a1y, a1z, a2y, a2z = W[13], W[14], W[15], W[16], W[17], W[18]
        c0, c1, c2, c3, c4, c5 = W[19], W[20], W[21], W[22], W[23], W[24]
        acc = W[25]
        for j in range(n):
            a1x[j] = r2y[j] * tz[j] - r2z[j] * ty[j]
            a2x[j] = ty[j] * r1z[j] - tz[j] * r1y[j]
            a1y[j] = r2z[j] * tx[j] - r2x[j] * tz[j]
            a1z[j] = r2x[j] * ty[j] - r2y[j] * tx[j]
            a2y[j] = tz[j] * r1x[j] - tx[j] * r1z[j]
            a2z[j] = tx[j] * r1y[j] - ty[j] * r1x[j]
            m3x = r_sq * r3x[j]
            c0[j] = a1x[j] * a1x[j] + a2x[j] * a2x[j] - m3x * r3x[j]
        for c in range(2):
            if c == 0:
                p = p0
                rows = rows0
            else:
                p = p1
                rows = rows1
                for j in range(n):  # camera 1: t_c = t - [b, 0, 0]
                    a1y[j] = a1y[j] - base * r2z[j]
                    a1z[j] = a1z[j] + base * r2y[j]
                    a2y[j] = a2y[j] + base * r1z[j]
                    a2z[j] = a2z[j] - base * r1y[j]
            if p == 0:
                continue
            for j in range(n):
                m3x = r_sq * r3x[j]
                m3y = r_sq * r3y[j]
                m3z = r_sq * r3z[j]
                c1[j] = a1x[j] * a1y[j] + a2x[j] * a2y[j] - m3x * r3y[j]
                c2[j] = a1x[j] * a1z[j] + a2x[j] * a2z[j] - m3x * r3z[j]
                c3[j] = a1y[j] * a1y[j] + a2y[j] * a2y[j] - m3y * r3y[j]
                c4[j] = a1y[j] * a1z[j] + a2y[j] * a2z[j] - m3y * r3z[j]
                c5[j] = a1z[j] * a1z[j] + a2z[j] * a2z[j] - m3z * r3z[j]
                acc[j] = 0.0
            for i in range(p):
                q0, q1, q2, q3, q4, q5 = (rows[i, 0], rows[i, 1], rows[i, 2], rows[i, 3],
                                          rows[i, 4], rows[i, 5])
                k = p + i
                u0, u1, u2, u3, u4, u5 = (rows[k, 0], rows[k, 1], rows[k, 2], rows[k, 3],
                                          rows[k, 4], rows[k, 5])
                k = 2 * p + i
                v0, v1, v2, v3, v4, v5 = (rows[k, 0], rows[k, 1], rows[k, 2], rows[k, 3],
                                          rows[k, 4], rows[k, 5])
                for j in range(n):  # the (3P, 6) @ (6, N) product as BLAS rounds it
                    q = _dot6(q0, q1, q2, q3, q4, q5, c0[j], c1[j], c2[j], c3[j], c4[j], c5[j])
                    g0 = _dot6(u0, u1, u2, u3, u4, u5, c0[j], c1[j], c2[j], c3[j], c4[j], c5[j])
                    g1 = _dot6(v0, v1, v2, v3, v4, v5, c0[j], c1[j], c2[j], c3[j], c4[j], c5[j])
                    g = g0 * g0
                    g += g1 * g1
                    g = max(g, _TINY)
                    q *= q
                    q /= g
                    acc[j] += q
            ff = 0.25 * f * f
            for j in range(n):
                sq[j] += ff * acc[j]
    scale = -0.5 / (sigma_o * sigma_o)
    for j in range(n):
        ll = sq[j] * scale
        z_min = tz[j] - radius * math.sqrt(r1z[j] * r1z[j] + r2z[j] * r2z[j])
        ok = (z_min > near) & (abs(ll) < np.inf)
        out[j] = ll if ok else LOG_LIK_PENALTY


_WORK_ROWS = 26
_NO_ROWS = np.zeros((0, 6))
_EYE = np.eye(3)
_ZERO = np.zeros(3)


def loglik_kernel(F: np.ndarray, ends: np.ndarray, body_rows: tuple[np.ndarray, np.ndarray],
                  focal: float, cx: float, cy: float, baseline: float, near: float,
                  radius: float, sigma_o: float, H: np.ndarray | None = None,
                  out: np.ndarray | None = None) -> np.ndarray:
    """Compiled :func:`trackers.likelihood.log_likelihood_axes` of the poses ``H @ F`` (``F``
    ``(3, 4, N)`` C-contiguous; ``H`` a (4, 4) rigid transform, or ``None`` for ``F`` itself).

    :param ends: ``(E, 4)`` rows ``(camera, sign, u, v)`` (:attr:`KeypointTerms.ends`).
    :param body_rows: the two cameras' ``(3 P_c, 6)`` monomial matrices.
    """
    n = F.shape[-1]
    if out is None:
        out = np.empty(n)
    if H is None:
        R, t, transform = _EYE, _ZERO, False
    else:
        R, t, transform = np.ascontiguousarray(H[:3, :3]), np.ascontiguousarray(H[:3, 3]), True
    r0 = body_rows[0] if body_rows[0].size else _NO_ROWS
    r1 = body_rows[1] if body_rows[1].size else _NO_ROWS
    _loglik(F, transform, R, t, ends, r0, r1, float(focal), float(cx), float(cy),
            float(baseline), float(near), float(radius), float(sigma_o), out,
            np.empty((_WORK_ROWS, n)))
    return out


@_jit
def _rotate_body(F, omega, series, sinc, cosc):  # pragma: no cover - compiled
    # trackers.poses.rodrigues then rotate_body, per particle, in their order of operations
    n = F.shape[2]
    n_c = sinc.shape[0]
    for j in range(n):
        wx = omega[0, j]
        wy = omega[1, j]
        wz = omega[2, j]
        th2 = wx * wx + wy * wy + wz * wz
        if series:
            a = sinc[n_c - 1]
            b = cosc[n_c - 1]
            for k in range(n_c - 2, -1, -1):
                a *= th2
                a += sinc[k]
                b *= th2
                b += cosc[k]
        else:
            th = math.sqrt(th2)
            if th < 1e-6:
                a = 1.0 - th2 / 6.0
                b = 0.5 - th2 / 24.0
            else:
                a = math.sin(th) / th
                b = (1.0 - math.cos(th)) / (th * th)
        c = 1.0 - b * th2
        bxy = b * wx * wy
        bxz = b * wx * wz
        byz = b * wy * wz
        awx = a * wx
        awy = a * wy
        awz = a * wz
        e00 = c + b * wx * wx
        e01 = bxy - awz
        e02 = bxz + awy
        e10 = bxy + awz
        e11 = c + b * wy * wy
        e12 = byz - awx
        e20 = bxz - awy
        e21 = byz + awx
        e22 = c + b * wz * wz
        for i in range(3):
            r1 = F[i, 0, j]
            r2 = F[i, 1, j]
            r3 = F[i, 2, j]
            F[i, 0, j] = r1 * e00 + r2 * e10 + r3 * e20
            F[i, 1, j] = r1 * e01 + r2 * e11 + r3 * e21
            F[i, 2, j] = r1 * e02 + r2 * e12 + r3 * e22


def rotate_body_kernel(F: np.ndarray, omega: np.ndarray, series: bool, sinc: np.ndarray,
                       cosc: np.ndarray) -> np.ndarray:
    """Compiled :func:`trackers.poses.rotate_body` (in place on C-contiguous ``F``)."""
    _rotate_body(F, np.ascontiguousarray(omega, dtype=float), bool(series), sinc, cosc)
    return F


@_jit
def _residual_stats(F, R, t, ends, rows0, rows1, JP, f, cx, cy, base, near, radius, sq, b,
                    ok, W):  # pragma: no cover - compiled
    # residuals as trackers.likelihood.residual_matrix, reduced on the fly to |r|^2 and JP^T r
    n = F.shape[2]
    L = JP.shape[1]
    r1x, r1y, r1z, r2x, r2y, r2z, r3x, r3y, r3z, tx, ty, tz = _pose_rows(F, True, R, t, W)
    for j in range(n):
        sq[j] = 0.0
        for l in range(L):
            b[l, j] = 0.0
    row = 0
    for e in range(ends.shape[0]):
        sr = ends[e, 1] * radius
        du0 = cx - ends[e, 2]
        dv0 = cy - ends[e, 3]
        shift = base if ends[e, 0] != 0.0 else 0.0
        for j in range(n):
            iz = f / (tz[j] + sr * r2z[j])
            du = (tx[j] + sr * r2x[j]) * iz - shift * iz + du0
            dv = (ty[j] + sr * r2y[j]) * iz + dv0
            sq[j] += du * du + dv * dv
            for l in range(L):
                b[l, j] += JP[row, l] * du + JP[row + 1, l] * dv
        row += 2
    r_sq = radius * radius
    for c in range(2):
        rows = rows0 if c == 0 else rows1
        p = rows.shape[0] // 3
        bc = base if c == 1 else 0.0
        for i in range(p):
            for j in range(n):
                tcx = tx[j] - bc
                a1x = r2y[j] * tz[j] - r2z[j] * ty[j]
                a1y = r2z[j] * tcx - r2x[j] * tz[j]
                a1z = r2x[j] * ty[j] - r2y[j] * tcx
                a2x = ty[j] * r1z[j] - tz[j] * r1y[j]
                a2y = tz[j] * r1x[j] - tcx * r1z[j]
                a2z = tcx * r1y[j] - ty[j] * r1x[j]
                c00 = a1x * a1x + a2x * a2x - r_sq * r3x[j] * r3x[j]
                c01 = a1x * a1y + a2x * a2y - r_sq * r3x[j] * r3y[j]
                c02 = a1x * a1z + a2x * a2z - r_sq * r3x[j] * r3z[j]
                c11 = a1y * a1y + a2y * a2y - r_sq * r3y[j] * r3y[j]
                c12 = a1y * a1z + a2y * a2z - r_sq * r3y[j] * r3z[j]
                c22 = a1z * a1z + a2z * a2z - r_sq * r3z[j] * r3z[j]
                q = (rows[i, 0] * c00 + rows[i, 1] * c01 + rows[i, 2] * c02
                     + rows[i, 3] * c11 + rows[i, 4] * c12 + rows[i, 5] * c22)
                k = p + i
                g0 = (rows[k, 0] * c00 + rows[k, 1] * c01 + rows[k, 2] * c02
                      + rows[k, 3] * c11 + rows[k, 4] * c12 + rows[k, 5] * c22)
                k = 2 * p + i
                g1 = (rows[k, 0] * c00 + rows[k, 1] * c01 + rows[k, 2] * c02
                      + rows[k, 3] * c11 + rows[k, 4] * c12 + rows[k, 5] * c22)
                r = 0.5 * f * q / math.sqrt(max(g0 * g0 + g1 * g1, _TINY))
                sq[j] += r * r
                for l in range(L):
                    b[l, j] += JP[row + i, l] * r
        row += p
    for j in range(n):
        z_min = tz[j] - radius * math.sqrt(r1z[j] * r1z[j] + r2z[j] * r2z[j])
        ok[j] = (z_min > near) & (abs(sq[j]) < np.inf)


def residual_stats_kernel(F_e: np.ndarray, H: np.ndarray, ends: np.ndarray,
                          body_rows: tuple[np.ndarray, np.ndarray], JP: np.ndarray,
                          focal: float, cx: float, cy: float, baseline: float, near: float,
                          radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``|r|^2`` ``(N,)``, ``JP^T r`` ``(L, N)`` and the in-front mask of the residuals of the
    poses ``H @ F_e`` (:func:`trackers.likelihood.residual_matrix`, compiled and reduced)."""
    n = F_e.shape[-1]
    sq = np.empty(n)
    b = np.empty((JP.shape[1], n))
    ok = np.empty(n, dtype=np.bool_)
    r0 = body_rows[0] if body_rows[0].size else _NO_ROWS
    r1 = body_rows[1] if body_rows[1].size else _NO_ROWS
    _residual_stats(F_e, np.ascontiguousarray(H[:3, :3]), np.ascontiguousarray(H[:3, 3]), ends,
                    r0, r1, np.ascontiguousarray(JP, dtype=float), float(focal), float(cx),
                    float(cy), float(baseline), float(near), float(radius), sq, b, ok,
                    np.empty((_WORK_ROWS, n)))
    return sq, b, ok


@_jit
def _merge_search(cum, u, out):  # pragma: no cover - compiled
    # np.searchsorted(cum, u, side="right") for non-decreasing u: one merge pass
    i = 0
    n = cum.shape[0]
    for k in range(u.shape[0]):
        x = u[k]
        while i < n and cum[i] <= x:
            i += 1
        out[k] = i


def sorted_search(cum: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``np.searchsorted(cum, u, side="right")`` for sorted ``u`` in one linear merge (the
    stratified and systematic resamplers' uniforms are sorted): the same indices."""
    out = np.empty(u.shape[0], dtype=np.int64)
    _merge_search(cum, u, out)
    return out


@_jit
def _add_scaled_clip(S, noise, std, lo, hi):  # pragma: no cover - compiled
    for j in range(S.shape[0]):
        for k in range(S.shape[1]):
            x = S[j, k] + noise[j, k] * std[k]
            S[j, k] = min(max(x, lo[k]), hi[k])


def add_scaled_noise_and_clip(S: np.ndarray, noise: np.ndarray, std: np.ndarray,
                              lo: np.ndarray, hi: np.ndarray) -> None:
    """``S <- clip(S + noise * std, lo, hi)`` in place (the paper's cPFrp motion), with numpy's
    operations in numpy's order: the same bits."""
    _add_scaled_clip(S, noise, std, np.ascontiguousarray(lo), np.ascontiguousarray(hi))


# ---------------------------------------------------------------------------------------------
# kernels that draw from the tracker's generator: numba's np.random.Generator support runs
# numpy's own algorithms (ziggurat normals, 53-bit doubles) on the same bit generator, so a
# kernel that draws in numpy's order consumes the same stream and gets the same numbers
# ---------------------------------------------------------------------------------------------
@_jit
def _gaussian_clip(rng, S, std, lo, hi):  # pragma: no cover - compiled
    for j in range(S.shape[0]):
        for k in range(S.shape[1]):
            x = S[j, k] + rng.standard_normal() * std[k]
            S[j, k] = min(max(x, lo[k]), hi[k])


def gaussian_move_and_clip(rng: np.random.Generator, S: np.ndarray, std: np.ndarray,
                           lo: np.ndarray, hi: np.ndarray) -> None:
    """``S <- clip(S + N(0, 1) * std, lo, hi)`` in place, the normals drawn from ``rng`` in
    ``rng.standard_normal(S.shape)``'s order (the paper's cPFrp motion): the same draws and the
    same bits as the numpy code, without the noise array."""
    _gaussian_clip(rng, S, std, np.ascontiguousarray(lo), np.ascontiguousarray(hi))


@_jit
def _stratified(rng, w, out):  # pragma: no cover - compiled
    # numpy: u = (arange(n) + rng.random(n)) / n; cum = cumsum(w); cum /= cum[-1];
    # minimum(searchsorted(cum, u, "right"), N - 1); the same operations in the same order
    n_w = w.shape[0]
    cum = np.empty(n_w)
    acc = 0.0
    for i in range(n_w):
        acc += w[i]
        cum[i] = acc
    last = cum[n_w - 1]
    for i in range(n_w):
        cum[i] = cum[i] / last
    n = out.shape[0]
    u = np.empty(n)
    for k in range(n):
        u[k] = rng.random()
    i = 0
    for k in range(n):
        x = (k + u[k]) / n
        while i < n_w and cum[i] <= x:
            i += 1
        out[k] = min(i, n_w - 1)


def stratified_kernel(w: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    """:func:`trackers.resampling.stratified` compiled: the same uniforms from ``rng`` and the
    same indices."""
    out = np.empty(n, dtype=np.int64)
    _stratified(rng, np.ascontiguousarray(w, dtype=float), out)
    return out


@_jit
def _perturb_poses(rng, F, pos_std, rot_std, omega, sinc, cosc):  # pragma: no cover
    # trackers.pf.perturb_poses: F[:, 3] += rng.normal(0, pos_std, (3, n)), then
    # rotate_body(F, rng.normal(0, rot_std, (3, n))), drawn in that order
    n = F.shape[2]
    if pos_std > 0.0:
        for i in range(3):
            for j in range(n):
                F[i, 3, j] = F[i, 3, j] + rng.normal(0.0, pos_std)
    if rot_std > 0.0:
        for i in range(3):
            for j in range(n):
                omega[i, j] = rng.normal(0.0, rot_std)
        th2_max = 0.0
        for j in range(n):
            th2 = omega[0, j] * omega[0, j] + omega[1, j] * omega[1, j] \
                + omega[2, j] * omega[2, j]
            th2_max = max(th2_max, th2)
        _rotate_body(F, omega, n > 0 and th2_max < 0.25, sinc, cosc)


def perturb_poses_kernel(F: np.ndarray, pos_std: float, rot_std: float,
                         rng: np.random.Generator, sinc: np.ndarray,
                         cosc: np.ndarray) -> np.ndarray:
    """:func:`trackers.pf.perturb_poses` compiled (in place on C-contiguous ``F``): the same
    draws from ``rng`` and the same bits."""
    _perturb_poses(rng, F, float(pos_std), float(rot_std), np.empty((3, F.shape[2])), sinc,
                   cosc)
    return F
