"""Compiled per-particle loops (numba) behind the trackers' hot paths, with a numpy fallback.

The numpy forms of the likelihood (:mod:`trackers.likelihood`) and of the grasp poses
(:mod:`trackers.poses`) are vectorised over particles, but at 2000 particles each of their ~200
array operations costs more in dispatch than in arithmetic. The kernels here run the same
arithmetic once per particle, in registers:

* :func:`grasp_axes_kernel`: the needle poses ``H_e_n`` of grasp states (``(3, 4, N)`` axes);
* :func:`loglik_kernel`: the points-to-ellipse log-likelihood of ``(3, 4, N)`` needle poses,
  optionally composed with one rigid transform first (the detected EE pose), so the
  camera-frame poses are never stored;
* the motion models, drawing from the tracker's generator: :func:`gaussian_move_and_clip` (the
  paper's cPFrp), :func:`move_and_perturb_poses_kernel` (the PF: EE motion, then pose noise);
  :func:`rotate_body_kernel`;
* the filter's bookkeeping: :func:`prepare_keypoints_kernel`, :func:`add_log_weights` and
  :func:`normalize_weights` (log-sum-exp, weights and effective sample size in one pass),
  :func:`stratified_kernel` / :func:`sorted_search` (resampling), and the outputs
  (:func:`reparam_output_kernel`, :func:`pose_spread_kernel`, :func:`weighted_axes_mean_kernel`);
* :func:`residual_stats_kernel` (the EE-noise likelihood, an option).

Same decisions as the numpy code. Every kernel that changes the particles performs numpy's IEEE
operations in numpy's order and gives its bits: elementwise arithmetic rounds the same in both;
numpy's BLAS products (the conic's 6-term products, the 3x3 rotation of the poses) accumulate as
chains of fused multiply-adds, which the kernels write out with LLVM's ``fma``; the draws come
from the same generator in the same order (numba's ``np.random.Generator`` support runs numpy's
own algorithms on the same bit generator). Where only rounding can differ, the kernels trade
the last bit for speed: the weights' ``exp`` and ``log`` are the C library's (numpy has its own
SIMD routines), weighted sums run in order (BLAS's order is its own), and the poses' ``sin`` and
``cos`` are polynomials that vectorise (:func:`_sincos`, within one unit in the last place of
the library's). Those differences are ~1e-16 relative in a weight or a pose, far below anything
that could move a resampling index or a lost/recovery decision: the tests run whole tracking
runs with and without the kernels on recorded sequences and require the same resampling
history, the same flags and estimates equal to 1e-9, and the faithful configurations reproduce
the tracking figures of the code before the kernels to 1e-9. The cbrt, arccos and arctan2
of the poses stay numpy calls.

Numba is a dependency of the package; without it (or with ``NEEDLE_REGRASP_NUMBA=0`` in the
environment, read at import) every caller uses the numpy code, with the same results to
rounding. :data:`ENABLED` says which path is in use; :func:`use_numba` switches it at run time
(tests).
"""

from __future__ import annotations

import math
import os
import threading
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


_SCRATCH = threading.local()


def _scratch(key: str, shape: tuple[int, ...]) -> np.ndarray:
    """A work array of ``shape`` kept between calls (one per thread and key): the kernels' large
    temporaries (e.g. the likelihood's 26 rows per particle) would otherwise be allocated, and
    at these sizes often page-faulted in afresh, on every frame."""
    pool = getattr(_SCRATCH, "pool", None)
    if pool is None:
        pool = _SCRATCH.pool = {}
    a = pool.get(key)
    if a is None or a.shape != shape:
        a = pool[key] = np.empty(shape)
    return a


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


# sin and cos without library calls (so that a loop over particles vectorises): reduction by
# k = round(x 2 / pi) with pi / 2 in two parts (Cody and Waite; 33 + 53 bits), then the minimax
# polynomials on [-pi/4, pi/4] of the classic fdlibm kernels (their published coefficients).
# Within one unit in the last place of the C library's sin and cos (1.1e-16 absolute on
# [pi/2, 3 pi/2], where G keeps alpha and theta), not always its bits; accurate to that for
# |x| below ~1e5 (far beyond any angle of G).
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_HI = 1.57079632673412561417e+00
_PIO2_LO = 6.07710050650619224932e-11


@_jit
def _sincos(x):  # pragma: no cover - compiled
    k = math.floor(x * _TWO_OVER_PI + 0.5)
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    z = r * r
    s = r + (z * r) * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    p = z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (((1.0 - w) - hz) + z * p)
    q = k - 4.0 * math.floor(k * 0.25)  # quadrant 0..3, without integer conversions
    odd = q == 1.0 or q == 3.0
    a = c if odd else s
    b = s if odd else c
    return (-a if q >= 2.0 else a), (-b if (q == 1.0 or q == 2.0) else b)


@_jit
def _grasp_axes(S, d, radius, out, work):  # pragma: no cover - compiled
    two_pi = 2.0 * np.pi
    n = S.shape[0]
    # sin and cos of alpha and theta first, in one loop over a contiguous array (it vectorises,
    # see _sincos), then the arithmetic; work: (3, 2N) scratch
    x = work[0]
    for j in range(n):
        x[j] = S[j, 0]
        x[n + j] = two_pi * S[j, 2]
    sin_x = work[1]
    cos_x = work[2]
    for j in range(2 * n):
        sin_x[j], cos_x[j] = _sincos(x[j])
    for j in range(n):
        ca = cos_x[j]
        sa = sin_x[j]
        ct = cos_x[n + j]
        st = sin_x[n + j]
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
    work = _scratch("grasp_axes", (3, 2 * S.shape[0]))
    _grasp_axes(S, np.cbrt(S[:, 1]), float(radius), out, work)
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
            _scratch("loglik", (_WORK_ROWS, n)))
    return out


@_jit
def _rotate_body(F, omega, series, sinc, cosc):  # pragma: no cover - compiled
    # trackers.poses.rodrigues then rotate_body, per particle, in their order of operations;
    # in passes over contiguous rows, so that the series and the product vectorise
    n = F.shape[2]
    n_c = sinc.shape[0]
    th2 = np.empty(n)
    a = np.empty(n)
    b = np.empty(n)
    for j in range(n):
        wx = omega[0, j]
        wy = omega[1, j]
        wz = omega[2, j]
        th2[j] = wx * wx + wy * wy + wz * wz
    if series:
        for j in range(n):
            a[j] = sinc[n_c - 1]
            b[j] = cosc[n_c - 1]
        for k in range(n_c - 2, -1, -1):
            sk = sinc[k]
            ck = cosc[k]
            for j in range(n):
                a[j] = a[j] * th2[j] + sk
                b[j] = b[j] * th2[j] + ck
    else:
        for j in range(n):
            t2 = th2[j]
            th = math.sqrt(t2)
            if th < 1e-6:
                a[j] = 1.0 - t2 / 6.0
                b[j] = 0.5 - t2 / 24.0
            else:
                a[j] = math.sin(th) / th
                b[j] = (1.0 - math.cos(th)) / (th * th)
    for j in range(n):
        wx = omega[0, j]
        wy = omega[1, j]
        wz = omega[2, j]
        aj = a[j]
        bj = b[j]
        c = 1.0 - bj * th2[j]
        bxy = bj * wx * wy
        bxz = bj * wx * wz
        byz = bj * wy * wz
        awx = aj * wx
        awy = aj * wy
        awz = aj * wz
        e00 = c + bj * wx * wx
        e01 = bxy - awz
        e02 = bxz + awy
        e10 = bxy + awz
        e11 = c + bj * wy * wy
        e12 = byz - awx
        e20 = bxz - awy
        e21 = byz + awx
        e22 = c + bj * wz * wz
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
                    _scratch("residuals", (_WORK_ROWS, n)))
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
def _stratified(w, r, out):  # pragma: no cover - compiled
    # numpy: u = (arange(n) + r) / n; cum = cumsum(w); cum /= cum[-1];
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
        u[k] = (k + r[k]) / n
    _merge_search(cum, u, out)
    for k in range(n):
        out[k] = min(out[k], n_w - 1)


def stratified_kernel(w: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    """:func:`trackers.resampling.stratified` compiled: the same uniforms from ``rng`` (drawn
    by numpy: cheaper than handing the generator to a kernel) and the same indices."""
    out = np.empty(n, dtype=np.int64)
    _stratified(np.ascontiguousarray(w, dtype=float), rng.random(n), out)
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


# asin on [0, 0.5] without a library call (so that the spread's loop vectorises): fdlibm's
# rational approximation (its published coefficients), within one unit in the last place of
# the C library's asin; larger arguments use the library
_PS0, _PS1 = 1.66666666666666657415e-01, -3.25565818622400915405e-01
_PS2, _PS3 = 2.01212532134862925881e-01, -4.00555345006794114027e-02
_PS4, _PS5 = 7.91534994289814532176e-04, 3.47933107596021167570e-05
_QS1, _QS2 = -2.40339491173441421878e+00, 2.02094576023350569471e+00
_QS3, _QS4 = -6.88283971605453293030e-01, 7.70381505559019352791e-02


@_jit
def _asin_small(x):  # pragma: no cover - compiled
    t = x * x
    p = t * (_PS0 + t * (_PS1 + t * (_PS2 + t * (_PS3 + t * (_PS4 + t * _PS5)))))
    q = 1.0 + t * (_QS1 + t * (_QS2 + t * (_QS3 + t * _QS4)))
    return x + x * (p / q)


@_jit
def _pose_spread(F, w, R, t):  # pragma: no cover - compiled
    # trackers.poses.pose_spread: weighted RMS distance and chordal-distance angle
    n = F.shape[2]
    inv_chord_pi = 1.0 / (2.0 * math.sqrt(2.0))
    d2 = np.empty(n)
    x = np.empty(n)
    for j in range(n):  # vectorises
        d0 = F[0, 3, j] - t[0]
        d1 = F[1, 3, j] - t[1]
        e2 = F[2, 3, j] - t[2]
        d2[j] = d0 * d0 + d1 * d1 + e2 * e2
        chord = 0.0
        for i in range(3):
            for a in range(3):
                e = F[i, a, j] - R[i, a]
                chord += e * e
        x[j] = min(math.sqrt(chord) * inv_chord_pi, 1.0)
    ang = np.empty(n)
    for j in range(n):  # vectorises
        ang[j] = 2.0 * _asin_small(x[j])
    pos = 0.0
    rot = 0.0
    for j in range(n):
        if not x[j] <= 0.5:  # a particle more than 60 deg off (or NaN): the library's asin
            ang[j] = 2.0 * math.asin(x[j])
        pos += w[j] * d2[j]
        rot += w[j] * (ang[j] * ang[j])
    return math.sqrt(max(pos, 0.0)), math.sqrt(max(rot, 0.0))


def pose_spread_kernel(F: np.ndarray, w: np.ndarray, R_ref: np.ndarray,
                       t_ref: np.ndarray) -> tuple[float, float]:
    """:func:`trackers.poses.pose_spread` compiled, in one pass. Not numpy's bits: numpy's dot
    products accumulate in BLAS's order and its ``arcsin`` is its own SIMD routine, so the two
    agree to rounding (~1e-16 relative); the spread is an output of the filters, never fed
    back into them."""
    return _pose_spread(F, np.ascontiguousarray(w, dtype=float), np.ascontiguousarray(R_ref),
                        np.ascontiguousarray(t_ref))


@_jit
def _reparam_output(S, w, F_e, s_min, s_max, s_range, radius, mean, std, unit, H):
    # trackers.filtering.weighted_state_mean, the pose of the mean state (grasp_axes), the
    # spread of the particles' poses about it (pose_spread) and the state in box units
    n = S.shape[0]
    m0 = m1 = m2 = m3 = q0 = q1 = q2 = q3 = 0.0  # independent accumulators, each in order
    for j in range(n):
        wj = w[j]
        x0, x1, x2, x3 = S[j, 0], S[j, 1], S[j, 2], S[j, 3]
        m0 += wj * x0
        m1 += wj * x1
        m2 += wj * x2
        m3 += wj * x3
        q0 += wj * (x0 * x0)
        q1 += wj * (x1 * x1)
        q2 += wj * (x2 * x2)
        q3 += wj * (x3 * x3)
    m = np.array([m0, m1, m2, m3])
    q = np.array([q0, q1, q2, q3])
    finite = True
    for k in range(4):
        std[k] = math.sqrt(max(q[k] - m[k] * m[k], 0.0)) / s_range[k]
        x = m[k]
        if x < s_min[k]:  # clip, NaN kept
            x = s_min[k]
        elif x > s_max[k]:
            x = s_max[k]
        mean[k] = x
        finite = finite and not math.isnan(x)
        u = (x - s_min[k]) / s_range[k]
        if u < 0.0:
            u = 0.0
        elif u > 1.0:
            u = 1.0
        unit[k] = u
    F1 = np.empty((3, 4, 1))
    _grasp_axes(mean.reshape((1, 4)), np.cbrt(mean[1:2]), radius, F1, np.empty((3, 2)))
    for i in range(3):
        for a in range(4):
            H[i, a] = F1[i, a, 0]
    H[3, 0] = 0.0
    H[3, 1] = 0.0
    H[3, 2] = 0.0
    H[3, 3] = 1.0
    pos, rot = _pose_spread(F_e, w, H[:3, :3], H[:3, 3])
    return pos, rot, finite


def reparam_output_kernel(S: np.ndarray, w: np.ndarray, F_e: np.ndarray, s_min: np.ndarray,
                          s_max: np.ndarray, s_range: np.ndarray, radius: float
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float,
                                     float, bool]:
    """The output of a reparameterised tracker in one pass: the weighted mean state (clipped to
    G) and its std in box units, the mean in box units, its pose ``H_e_n`` (4, 4), the spread
    ``(pos, rot)`` of the particle poses ``F_e`` about it, and whether the mean is a number.
    Equal to the numpy forms to rounding (the weighted sums accumulate in another order than
    BLAS's): outputs, never fed back into the filter's decisions."""
    mean, std, unit, H = np.empty(4), np.empty(4), np.empty(4), np.empty((4, 4))
    pos, rot, finite = _reparam_output(np.ascontiguousarray(S), np.ascontiguousarray(w), F_e,
                                       s_min, s_max, s_range, float(radius), mean, std, unit, H)
    return mean, std, unit, H, pos, rot, finite


@_jit
def _prepare_keypoints(kp, vis, cx, cy, f):  # pragma: no cover - compiled
    # trackers.likelihood.prepare_keypoints' numpy form: usable = visible and finite; tail
    # (k = 0, sign -1) and tip (k = K - 1, +1) rows (camera, sign, u, v) per camera; the body
    # points' monomial rows per camera, with the same operations
    K = kp.shape[1]
    last = K - 1
    ok = np.zeros((2, K), dtype=np.bool_)
    n_points = 0
    n_ends = 0
    n_body = np.zeros(2, dtype=np.int64)
    for c in range(2):
        for k in range(K):
            usable = vis[c, k] and math.isfinite(kp[c, k, 0]) and math.isfinite(kp[c, k, 1])
            ok[c, k] = usable
            if usable:
                n_points += 1
                if k == 0 or k == last:
                    n_ends += 1
                else:
                    n_body[c] += 1
    ends = np.empty((n_ends, 4))
    e = 0
    for c in range(2):
        for k in (0, last):
            if ok[c, k]:
                ends[e, 0] = c
                ends[e, 1] = -1.0 if k == 0 else 1.0
                ends[e, 2] = kp[c, k, 0]
                ends[e, 3] = kp[c, k, 1]
                e += 1
    rows0 = np.zeros((3 * n_body[0], 6))
    rows1 = np.zeros((3 * n_body[1], 6))
    for c in range(2):
        rows = rows0 if c == 0 else rows1
        p = n_body[c]
        i = 0
        for k in range(1, last):
            if ok[c, k]:
                x = (kp[c, k, 0] - cx) / f
                y = (kp[c, k, 1] - cy) / f
                rows[i, 0] = x * x
                rows[i, 1] = 2.0 * x * y
                rows[i, 2] = 2.0 * x
                rows[i, 3] = y * y
                rows[i, 4] = 2.0 * y
                rows[i, 5] = 1.0
                rows[p + i, 0] = x
                rows[p + i, 1] = y
                rows[p + i, 2] = 1.0
                rows[2 * p + i, 1] = x
                rows[2 * p + i, 3] = y
                rows[2 * p + i, 4] = 1.0
                i += 1
    return n_points, ends, rows0, rows1


def prepare_keypoints_kernel(kp: np.ndarray, vis: np.ndarray, cx: float, cy: float,
                             f: float) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`trackers.likelihood.prepare_keypoints` compiled (validated ``(2, K, 2)``
    keypoints and ``(2, K)`` visibility): ``(n_points, ends (E, 4), rows0, rows1)``, the same
    values as the numpy form."""
    n, ends, rows0, rows1 = _prepare_keypoints(np.ascontiguousarray(kp, dtype=np.float64),
                                               np.ascontiguousarray(vis, dtype=np.bool_),
                                               float(cx), float(cy), float(f))
    return int(n), ends, rows0, rows1


@_jit
def _transform_in_place(F, R, t):  # pragma: no cover - compiled
    # trackers.poses.transform_axes(H, F, out=F): R @ F.reshape(3, 4N) as BLAS rounds it
    # (((r0 f0) + r1 f1) + r2 f2, each step one FMA), then the translation added to F[:, 3]
    n = F.shape[2]
    for a in range(4):
        for j in range(n):
            f0 = F[0, a, j]
            f1 = F[1, a, j]
            f2 = F[2, a, j]
            for i in range(3):
                F[i, a, j] = _fma(R[i, 2], f2, _fma(R[i, 1], f1, R[i, 0] * f0))
    for i in range(3):
        ti = t[i]
        for j in range(n):
            F[i, 3, j] = F[i, 3, j] + ti


def move_and_perturb_poses_kernel(F: np.ndarray, H: np.ndarray, pos_std: float,
                                  rot_std: float, rng: np.random.Generator, sinc: np.ndarray,
                                  cosc: np.ndarray) -> np.ndarray:
    """The PF's prediction in place on C-contiguous ``F``: ``transform_axes(H, F, out=F)``
    then :func:`trackers.pf.perturb_poses`, the same bits and draws as the numpy code."""
    _transform_in_place(F, np.ascontiguousarray(H[:3, :3]), np.ascontiguousarray(H[:3, 3]))
    _perturb_poses(rng, F, float(pos_std), float(rot_std), _scratch("omega", (3, F.shape[2])),
                   sinc, cosc)
    return F


@_jit
def _weighted_axes_mean(F, w, M):  # pragma: no cover - compiled
    # twelve sums in one pass (independent accumulators; each in order)
    n = F.shape[2]
    m00 = m01 = m02 = m03 = m10 = m11 = m12 = m13 = m20 = m21 = m22 = m23 = 0.0
    for j in range(n):
        wj = w[j]
        m00 += F[0, 0, j] * wj
        m01 += F[0, 1, j] * wj
        m02 += F[0, 2, j] * wj
        m03 += F[0, 3, j] * wj
        m10 += F[1, 0, j] * wj
        m11 += F[1, 1, j] * wj
        m12 += F[1, 2, j] * wj
        m13 += F[1, 3, j] * wj
        m20 += F[2, 0, j] * wj
        m21 += F[2, 1, j] * wj
        m22 += F[2, 2, j] * wj
        m23 += F[2, 3, j] * wj
    M[0, 0], M[0, 1], M[0, 2], M[0, 3] = m00, m01, m02, m03
    M[1, 0], M[1, 1], M[1, 2], M[1, 3] = m10, m11, m12, m13
    M[2, 0], M[2, 1], M[2, 2], M[2, 3] = m20, m21, m22, m23


def weighted_axes_mean_kernel(F: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``F @ w`` ``(3, 4)`` for ``(3, 4, N)`` poses (to rounding: the sums run in another order
    than BLAS's)."""
    M = np.empty((3, 4))
    _weighted_axes_mean(F, np.ascontiguousarray(w, dtype=float), M)
    return M


@_jit
def _add_log_weights(log_w, ll, post):  # pragma: no cover - compiled
    # post = log_w + ll; returns (max ll, max post), NaN if any is NaN (as numpy's max)
    ll_max = -np.inf
    post_max = -np.inf
    ll_nan = False
    post_nan = False
    for j in range(ll.shape[0]):
        x = ll[j]
        p = log_w[j] + x
        post[j] = p
        if x > ll_max:
            ll_max = x
        elif x != x:
            ll_nan = True
        if p > post_max:
            post_max = p
        elif p != p:
            post_nan = True
    return (np.nan if ll_nan else ll_max), (np.nan if post_nan else post_max)


def add_log_weights(log_w: np.ndarray, ll: np.ndarray) -> tuple[np.ndarray, float, float]:
    """``(log_w + ll, max(ll), max(log_w + ll))`` in one pass (the same sums as numpy's)."""
    post = np.empty(ll.shape[0])
    ll_max, post_max = _add_log_weights(log_w, ll, post)
    return post, float(ll_max), float(post_max)


@_jit
def _normalize_weights(post, e, m, log_w, w):  # pragma: no cover - compiled
    # e = exp(post - m) (numpy's exp: vectorised); the sums in order
    n = post.shape[0]
    s = 0.0
    for j in range(n):
        s += e[j]
    log_z = m + math.log(s)
    inv_s = 1.0 / s
    for j in range(n):
        log_w[j] = post[j] - log_z
        w[j] = e[j] * inv_s
    q = 0.0
    for j in range(n):
        q += w[j] * w[j]
    return 1.0 / q


def normalize_weights(post: np.ndarray, post_max: float | None = None
                      ) -> tuple[np.ndarray, np.ndarray, float]:
    """Normalised log-weights, linear weights and effective sample size of log-weights
    ``post`` in one pass: :func:`trackers.resampling.normalize_log_weights`, then
    :func:`~trackers.resampling.weights_from_log` and ``1 / sum w^2``, equal to rounding (sums
    in order); uniform if no weight is finite. ``post_max``: ``max(post)`` if known."""
    n = post.shape[0]
    m = float(np.max(post)) if post_max is None else float(post_max)
    if not math.isfinite(m):
        return np.full(n, -math.log(n)), np.full(n, 1.0 / n), float(n)
    post = np.ascontiguousarray(post, dtype=float)
    log_w, w = np.empty(n), np.empty(n)
    ess = _normalize_weights(post, np.exp(post - m), m, log_w, w)
    return log_w, w, float(ess)


@_jit
def _sincos_array(x, s, c):  # pragma: no cover - compiled
    for j in range(x.shape[0]):
        s[j], c[j] = _sincos(x[j])


def sincos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The kernels' ``(sin x, cos x)`` of a 1-D array (for tests and comparisons)."""
    x = np.ascontiguousarray(x, dtype=float)
    s, c = np.empty_like(x), np.empty_like(x)
    _sincos_array(x, s, c)
    return s, c


@_jit
def _pf_output(F, w, M, R):  # pragma: no cover - compiled
    # trackers.poses.weighted_mean_pose (F @ w, then the nearest rotation by SVD with the
    # determinant correction, geometry.project_to_so3) and the spread about it
    _weighted_axes_mean(F, w, M)
    A = np.ascontiguousarray(M[:, :3])
    U, _, Vt = np.linalg.svd(A)
    d = np.linalg.det(U @ Vt)
    sign = 1.0 if d == 0.0 else (1.0 if d > 0.0 else -1.0)
    for i in range(3):
        U[i, 2] *= sign
    R[:, :] = U @ Vt
    return _pose_spread(F, w, R, np.ascontiguousarray(M[:, 3]))


@_jit
def _wrap_angle(angle, center):  # pragma: no cover - compiled
    two_pi = 2.0 * np.pi
    return (angle - center + math.pi) % two_pi + center - math.pi


@_jit
def _pose_feasibility(H, radius, alpha_c, theta_c, s_min, s_max, pos_tol, rot_tol,
                      state):  # pragma: no cover - compiled
    # trackers.feasibility.pose_feasibility, the same scalar operations (the C library's
    # arctan2, arccos, cbrt and pow: equal to rounding); returns
    # (defined, in_box, pos_err, rot_err, feasible) and fills state
    two_pi = 2.0 * np.pi
    for k in range(4):
        state[k] = np.nan
    for i in range(4):
        for j in range(4):
            if not math.isfinite(H[i, j]):
                return False, False, np.inf, np.inf, False
    bx, by, bz = H[0, 3], H[1, 3], H[2, 3]
    yx, yy, yz = H[0, 1], H[1, 1], H[2, 1]
    if abs(yz) < 1e-9 or bz == 0.0:  # feasibility._PARALLEL_TOL
        return False, False, np.inf, np.inf, False
    beta = -bz / yz
    gx, gy, gz = bx + beta * yx, by + beta * yy, bz + beta * yz
    alpha = _wrap_angle(math.atan2(gy, gx), alpha_c)
    rx, ry, rz = bx - gx, by - gy, bz - gz
    d = math.sqrt(rx * rx + ry * ry + rz * rz)
    theta = _wrap_angle(math.atan2(ry, rx), theta_c)
    phi = math.acos(min(max(rz / d, -1.0), 1.0))
    state[0] = alpha
    state[1] = d ** 3
    state[2] = theta / two_pi
    state[3] = 0.5 * (math.cos(phi) + 1.0)
    in_box = True
    for k in range(4):
        e = 1e-12 * max(1.0, abs(s_max[k]))
        if not (s_min[k] - e <= state[k] <= s_max[k] + e):
            in_box = False
    pos_err = np.inf
    rot_err = np.inf
    if in_box:
        cp = 2.0 * state[3] - 1.0
        sc = math.sqrt(max(1.0 - cp * cp, 0.0)) * math.cos(two_pi * state[2] - alpha)
        if cp * cp + sc * sc > 1e-18:
            phi2 = math.acos(min(max(cp, -1.0), 1.0))
            d2 = np.cbrt(state[1])
            th2 = two_pi * state[2]
            ca, sa = math.cos(alpha), math.sin(alpha)
            D0 = math.sin(phi2) * math.cos(th2)
            D1 = math.sin(phi2) * math.sin(th2)
            D2 = math.cos(phi2)
            b0, b1, b2 = radius * ca + d2 * D0, radius * sa + d2 * D1, d2 * D2
            y0, y1, y2 = -D0, -D1, -D2
            t0, t1, t2 = -sa, ca, 0.0
            x0, x1, x2 = y1 * t2 - y2 * t1, y2 * t0 - y0 * t2, y0 * t1 - y1 * t0
            nx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
            x0, x1, x2 = x0 / nx, x1 / nx, x2 / nx
            z0, z1, z2 = x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0
            ex, ey, ez = bx - b0, by - b1, bz - b2
            pos_err = math.sqrt(ex * ex + ey * ey + ez * ez)
            # geometry.rotation_angle(H[:3, :3], Rp), Rp's columns x, y, z
            Rp = np.empty((3, 3))
            Rp[0, 0], Rp[1, 0], Rp[2, 0] = x0, x1, x2
            Rp[0, 1], Rp[1, 1], Rp[2, 1] = y0, y1, y2
            Rp[0, 2], Rp[1, 2], Rp[2, 2] = z0, z1, z2
            Q = np.empty((3, 3))
            for i in range(3):
                for j in range(3):
                    Q[i, j] = H[i, 0] * Rp[j, 0] + H[i, 1] * Rp[j, 1] + H[i, 2] * Rp[j, 2]
            cos_a = (Q[0, 0] + Q[1, 1] + Q[2, 2] - 1.0) / 2.0
            k0, k1, k2 = Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]
            sin_a = 0.5 * math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
            rot_err = math.atan2(sin_a, cos_a)
    feasible = in_box and pos_err <= pos_tol and rot_err <= rot_tol
    return True, in_box, pos_err, rot_err, feasible


def pose_feasibility_kernel(H_n_e: np.ndarray, radius: float, box: Any, pos_tol: float,
                            rot_tol: float) -> tuple[np.ndarray, bool, bool, float, float, bool]:
    """:func:`trackers.feasibility.pose_feasibility` compiled: ``(state (4,), defined, in_box,
    pos_err, rot_err, feasible)``, equal to it to rounding."""
    state = np.empty(4)
    defined, in_box, pos_err, rot_err, feasible = _pose_feasibility(
        np.ascontiguousarray(H_n_e, dtype=float), float(radius), float(box.alpha_center),
        float(box.theta_center), box.s_min, box.s_max, float(pos_tol), float(rot_tol), state)
    return state, bool(defined), bool(in_box), float(pos_err), float(rot_err), bool(feasible)


@_jit
def _rigid_inverse(H, out):  # pragma: no cover - compiled
    for i in range(3):
        for j in range(3):
            out[i, j] = H[j, i]
        out[i, 3] = -(H[0, i] * H[0, 3] + H[1, i] * H[1, 3] + H[2, i] * H[2, 3])
        out[3, i] = 0.0
    out[3, 3] = 1.0


@_jit
def _pf_estimate(F, w, H_c_e, radius, alpha_c, theta_c, s_min, s_max, pos_tol, rot_tol,
                 H_e_n, H_c_n_est, state):  # pragma: no cover - compiled
    M = np.empty((3, 4))
    R = np.empty((3, 3))
    pos, rot = _pf_output(F, w, M, R)
    H_c_n = np.zeros((4, 4))
    H_c_n[:3, :3] = R
    H_c_n[:3, 3] = M[:, 3]
    H_c_n[3, 3] = 1.0
    H_e_c = np.empty((4, 4))
    _rigid_inverse(H_c_e, H_e_c)
    H_e_n[:, :] = H_e_c @ H_c_n
    H_c_n_est[:, :] = H_c_e @ H_e_n
    H_n_e = np.empty((4, 4))
    _rigid_inverse(H_e_n, H_n_e)
    defined, in_box, pos_err, rot_err, feasible = _pose_feasibility(
        H_n_e, radius, alpha_c, theta_c, s_min, s_max, pos_tol, rot_tol, state)
    return pos, rot, defined, pos_err, rot_err, feasible


def pf_estimate_kernel(F: np.ndarray, w: np.ndarray, H_c_e: np.ndarray, radius: float,
                       box: Any, pos_tol: float, rot_tol: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, bool, float, float,
                                  float, float]:
    """The pose-state PF's estimate in one call: ``(H_e_n, H_c_n, state or None, feasible,
    pos_std, rot_std, pos_err, rot_err)``: the weighted mean pose
    (``F @ w`` and its SVD projection) relative to the detected EE ``H_c_e``, ``H_c_e @ H_e_n``, its
    grasp projection and feasibility (:func:`pose_feasibility_kernel`). Equal to the numpy forms
    to rounding."""
    H_e_n, H_c_n, state = np.empty((4, 4)), np.empty((4, 4)), np.empty(4)
    pos, rot, defined, pos_err, rot_err, feasible = _pf_estimate(
        F, np.ascontiguousarray(w, dtype=float), np.ascontiguousarray(H_c_e, dtype=float),
        float(radius), float(box.alpha_center), float(box.theta_center), box.s_min, box.s_max,
        float(pos_tol), float(rot_tol), H_e_n, H_c_n, state)
    return (H_e_n, H_c_n, state if defined else None, bool(feasible), float(pos), float(rot),
            float(pos_err), float(rot_err))


@_jit
def _take_axes(F, idx, out):  # pragma: no cover - compiled
    for i in range(3):
        for a in range(4):
            for k in range(idx.shape[0]):
                out[i, a, k] = F[i, a, idx[k]]


def take_axes_kernel(F: np.ndarray, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``np.take(F, idx, axis=2, out=out)`` for C-contiguous ``(3, 4, N)`` poses (a copy:
    the same values)."""
    _take_axes(F, np.ascontiguousarray(idx, dtype=np.int64), out)
    return out
