"""Compiled per-particle loops (numba) behind the trackers' hot paths, with a numpy fallback.

The numpy forms of the likelihood (:mod:`trackers.likelihood`) and of the grasp poses
(:mod:`trackers.poses`) are vectorised over particles, but at 2000 particles each of their ~200
array operations costs more in dispatch than in arithmetic. The kernels here run the same
arithmetic once per particle, in registers:

* :func:`grasp_axes_kernel`: the needle poses ``H_e_n`` of grasp states (``(3, 4, N)`` axes);
* :func:`loglik_kernel`: the points-to-ellipse log-likelihood of ``(3, 4, N)`` needle poses,
  optionally composed with one rigid transform first (the detected EE pose), so the
  camera-frame poses are never stored.

They perform the same IEEE operations in the same order as the numpy code, except where numpy
calls BLAS (the conic's 6-term products and the 3x3 rotation of the poses, whose rounding depends
on the BLAS kernel) and where numpy's own SIMD transcendental functions differ from the C
library's by an ulp (``cbrt``, ``exp``, ``log``, ``arccos``: those stay numpy calls outside the
kernels). Results agree with the numpy path to ~1e-15 relative, and the tests check that whole
tracking runs give the same decisions and estimates to 1e-9.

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
def _loglik(F, transform, R, t, ends, rows0, rows1, f, cx, cy, base, near, radius, sigma_o,
            out):  # pragma: no cover - compiled
    n = F.shape[2]
    n_ends = ends.shape[0]
    p0 = rows0.shape[0] // 3
    p1 = rows1.shape[0] // 3
    r_sq = radius * radius
    scale = -0.5 / (sigma_o * sigma_o)
    ff = 0.25 * f * f
    for j in range(n):
        if transform:
            e0 = F[0, 0, j]
            e1 = F[1, 0, j]
            e2 = F[2, 0, j]
            r1x = R[0, 0] * e0 + R[0, 1] * e1 + R[0, 2] * e2
            r1y = R[1, 0] * e0 + R[1, 1] * e1 + R[1, 2] * e2
            r1z = R[2, 0] * e0 + R[2, 1] * e1 + R[2, 2] * e2
            e0 = F[0, 1, j]
            e1 = F[1, 1, j]
            e2 = F[2, 1, j]
            r2x = R[0, 0] * e0 + R[0, 1] * e1 + R[0, 2] * e2
            r2y = R[1, 0] * e0 + R[1, 1] * e1 + R[1, 2] * e2
            r2z = R[2, 0] * e0 + R[2, 1] * e1 + R[2, 2] * e2
            e0 = F[0, 2, j]
            e1 = F[1, 2, j]
            e2 = F[2, 2, j]
            r3x = R[0, 0] * e0 + R[0, 1] * e1 + R[0, 2] * e2
            r3y = R[1, 0] * e0 + R[1, 1] * e1 + R[1, 2] * e2
            r3z = R[2, 0] * e0 + R[2, 1] * e1 + R[2, 2] * e2
            e0 = F[0, 3, j]
            e1 = F[1, 3, j]
            e2 = F[2, 3, j]
            tx = (R[0, 0] * e0 + R[0, 1] * e1 + R[0, 2] * e2) + t[0]
            ty = (R[1, 0] * e0 + R[1, 1] * e1 + R[1, 2] * e2) + t[1]
            tz = (R[2, 0] * e0 + R[2, 1] * e1 + R[2, 2] * e2) + t[2]
        else:
            r1x = F[0, 0, j]
            r1y = F[1, 0, j]
            r1z = F[2, 0, j]
            r2x = F[0, 1, j]
            r2y = F[1, 1, j]
            r2z = F[2, 1, j]
            r3x = F[0, 2, j]
            r3y = F[1, 2, j]
            r3z = F[2, 2, j]
            tx = F[0, 3, j]
            ty = F[1, 3, j]
            tz = F[2, 3, j]
        sq = 0.0
        # ---- tail / tip: reprojection error in pixels
        for e in range(n_ends):
            sr = ends[e, 1] * radius
            iz = f / (tz + sr * r2z)
            xf = (tx + sr * r2x) * iz
            yf = (ty + sr * r2y) * iz
            if ends[e, 0] == 0.0:
                du = xf + (cx - ends[e, 2])
            else:
                du = xf - base * iz + (cx - ends[e, 2])
            dv = yf + (cy - ends[e, 3])
            sq += du * du
            sq += dv * dv
        # ---- body: first-order geometric distance to the projected circle
        if p0 + p1 > 0:
            a1x = r2y * tz - r2z * ty
            a2x = ty * r1z - tz * r1y
            a1y = r2z * tx - r2x * tz
            a1z = r2x * ty - r2y * tx
            a2y = tz * r1x - tx * r1z
            a2z = tx * r1y - ty * r1x
            m3x = r_sq * r3x
            m3y = r_sq * r3y
            m3z = r_sq * r3z
            c0 = a1x * a1x + a2x * a2x - m3x * r3x
            s0 = m3x * r3y
            s1 = m3x * r3z
            s2 = m3y * r3y
            s3 = m3y * r3z
            s4 = m3z * r3z
            for c in range(2):
                if c == 1:
                    a1y = a1y - base * r2z
                    a1z = a1z + base * r2y
                    a2y = a2y + base * r1z
                    a2z = a2z - base * r1y
                    p = p1
                    rows = rows1
                else:
                    p = p0
                    rows = rows0
                if p == 0:
                    continue
                c1 = a1x * a1y + a2x * a2y - s0
                c2 = a1x * a1z + a2x * a2z - s1
                c3 = a1y * a1y + a2y * a2y - s2
                c4 = a1y * a1z + a2y * a2z - s3
                c5 = a1z * a1z + a2z * a2z - s4
                acc = 0.0
                for i in range(p):
                    q = (rows[i, 0] * c0 + rows[i, 1] * c1 + rows[i, 2] * c2
                         + rows[i, 3] * c3 + rows[i, 4] * c4 + rows[i, 5] * c5)
                    k = p + i
                    g0 = (rows[k, 0] * c0 + rows[k, 1] * c1 + rows[k, 2] * c2
                          + rows[k, 3] * c3 + rows[k, 4] * c4 + rows[k, 5] * c5)
                    k = 2 * p + i
                    g1 = (rows[k, 0] * c0 + rows[k, 1] * c1 + rows[k, 2] * c2
                          + rows[k, 3] * c3 + rows[k, 4] * c4 + rows[k, 5] * c5)
                    g = g0 * g0
                    g += g1 * g1
                    g = max(g, _TINY)
                    q *= q
                    q /= g
                    acc += q
                sq += ff * acc
        ll = sq * scale
        z_min = tz - radius * math.sqrt(r1z * r1z + r2z * r2z)
        if z_min > near and math.isfinite(ll):
            out[j] = ll
        else:
            out[j] = LOG_LIK_PENALTY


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
            float(baseline), float(near), float(radius), float(sigma_o), out)
    return out
