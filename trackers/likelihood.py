"""The "Points Matching to Ellipse" observation model (Chiu et al., ICRA 2021), in closed form.

The paper's trackers all weigh needle poses with this model (Sec. II-C, "Observation Model";
Algorithm 1, ``weightUpdate``). The detections of one stereo frame are ``K`` keypoints per image,
ordered from the tail (index 0) to the tip (index ``K - 1``); here they are compared with a needle
pose ``H_c_n`` (centre ``t``, axes ``r1, r2, r3`` in the left camera frame {c}) as follows.

Tail and tip (pixels)
    The tail ``p(3pi/2) = -r y_n`` and the tip ``p(pi/2) = +r y_n`` project to
    ``pi_c(t -+ r r2)`` in camera ``c``. Each visible tail/tip detection ``x`` contributes
    ``-|x - pi_c(.)|^2 / (2 sigma_o^2)``.

Body (points to ellipse)
    The needle circle ``{t + r (cos g r1 + sin g r2)}`` images, through the plane homography
    ``H_c = K [r1 r2 t_c]`` (``t_c`` the centre in camera ``c``'s frame; for the right camera
    ``t_c = t - [b, 0, 0]``), to the conic ``C = H_c^-T diag(1, 1, -r^2) H_c^-1``: a pixel ``x``
    (homogeneous) lies on the projected circle iff ``x^T C x = 0``. A body detection's residual
    is the first-order geometric (Sampson) distance

        e(x) = x^T C x / |grad_x (x^T C x)|,   grad over the pixel coordinates (u, v),

    and contributes ``-e^2 / (2 sigma_o^2)``. The conic is the *full* circle: the half-circle
    restriction (which half carries the needle, which end is the tip) is carried by the tail and
    tip terms, exactly as in the original model.

Stereo: the log-likelihoods of both images add. Points that are not visible (or whose pixel is not
finite) are skipped; if fewer than :data:`MIN_POINTS` points are visible in the two images
together, :func:`prepare_keypoints` returns ``None`` and the trackers skip the update.
Constants that do not depend on the pose are dropped, so 0 is a perfect match.

Closed form and cost
    ``e(x)`` is invariant to the scale of ``C``, so ``H_c^-1`` is replaced by the adjugate
    ``adj(M)`` of ``M = [r1 r2 t_c]`` (no division, no ``np.linalg.inv``), whose rows are
    ``a1 = r2 x t_c``, ``a2 = t_c x r1`` and ``a3 = r1 x r2 = r3``; in normalised image
    coordinates ``xn = K^-1 x`` the conic is ``C_n = a1 a1^T + a2 a2^T - r^2 a3 a3^T`` (six
    coefficients per particle and camera, elementwise on contiguous ``(N,)`` rows), and with
    ``C = K^-T C_n K^-1``::

        x^T C x = xn^T C_n xn,    grad_(u,v) = (2 / f) (C_n xn)_{0,1},
        e = f (xn^T C_n xn) / (2 |(C_n xn)_{0,1}|).

    ``xn^T C_n xn`` and ``(C_n xn)_{0,1}`` are linear in the six coefficients, so all body
    detections of a camera are evaluated by one BLAS product ``(3P, 6) @ (6, N)`` with the
    detections' monomials (built once per frame by :func:`prepare_keypoints`). The adjugate
    form stays finite when the camera sees the needle plane edge-on (the conic degenerates to a
    double line and ``e`` to half the distance to that line). About 0.2 ms for 2000 particles and
    10 detections on the project's 2-core machine.

Poses whose needle circle reaches behind the near plane get the finite log-likelihood
:data:`LOG_LIK_PENALTY` (never NaN or -inf).

Outlier-tolerant option (``TrackerConfig.outlier_fraction`` = ``eps`` > 0; 0, the default, is the
model above, computed by the compiled kernel)
    A learned detector's errors are not all Gaussian: a point is swapped (tip for tail) or lands
    on a jaw. With ``eps > 0`` each detection is an inlier (the Gaussian above) with probability
    ``1 - eps`` or an outlier, uniform over the image, with probability ``eps``
    (:func:`log_likelihood_robust`): per point

        log L_k = log((1 - eps) exp(-q_k) + eps kappa_k) - log((1 - eps) + eps kappa_k),

    ``q_k`` the point's Gaussian exponent (``|x - pi(.)|^2 / 2 sigma_o^2`` for a tail/tip,
    ``e^2 / 2 sigma_o^2`` for a body point) and ``kappa_k`` the outlier density relative to the
    inlier density's peak: ``2 pi sigma_o^2 / (W H)`` for a tail/tip (a pixel of the ``W x H``
    image), ``sqrt(2 pi) sigma_o / sqrt(W H)`` for a body point (its distance to the ellipse).
    A wild point costs at most ``-log(1 + (1 - eps) / (eps kappa_k))`` (about -8.4 for a tail/tip,
    -4.9 for a body point at 3 px and eps = 0.2 on 256 x 256 images) instead of growing with its
    distance, so it cannot destroy a particle set. Perfect match: 0, as above. The option is
    numpy (:func:`residual_matrix`), about 3x the kernel's cost.

Shapes: poses as ``(3, 4, N)`` axes (see :mod:`trackers.poses`) or ``(N, 4, 4)`` matrices;
keypoints ``(2, K, 2)`` = ``[camera (0 left, 1 right), keypoint, (u, v)]``; visibility ``(2, K)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from regrasp_env.camera import StereoCamera
from trackers import kernels
from trackers.poses import matrices_to_axes, transform_axes

MIN_POINTS = 2
"""Fewest visible keypoints (both images together) for a likelihood update (DESIGN section 5)."""

LOG_LIK_PENALTY = -1.0e6
"""Log-likelihood of a pose whose needle is (partly) behind the camera or otherwise degenerate."""

_TINY = 1e-300


@dataclass(frozen=True)
class KeypointTerms:
    """The terms of one frame's keypoints that the likelihood needs, computed once for all
    particles from a :class:`~regrasp_env.perception.Measurement`'s keypoints and visibility (a
    cache of the likelihood, not a measurement type of its own).

    :param n_points: number of usable (visible, finite) keypoints in both images.
    :param ends: usable tail/tip detections as ``(camera, sign, u, v)`` with ``sign`` -1 for the
        tail (``t - r r2``) and +1 for the tip (``t + r r2``).
    :param body_rows: per camera, a ``(3 P_c, 6)`` matrix for its ``P_c`` usable body detections:
        the monomials that turn the six conic coefficients ``(c00, c01, c02, c11, c12, c22)`` of a
        particle into ``x^T C x`` (rows ``0..P_c-1``) and the gradient components ``(C x)_0``
        (rows ``P_c..2P_c-1``) and ``(C x)_1`` (rows ``2P_c..``), in normalised image
        coordinates ``x = K^-1 [u, v, 1]``.
    """

    n_points: int
    body_rows: tuple[np.ndarray, np.ndarray]
    ends_array: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    """``ends`` as a ``(E, 4)`` float array (for the compiled kernel)."""

    @property
    def ends(self) -> tuple[tuple[int, float, float, float], ...]:
        return tuple((int(c), sign, u, v) for c, sign, u, v in self.ends_array.tolist())

    @property
    def n_body(self) -> tuple[int, int]:
        return (self.body_rows[0].shape[0] // 3, self.body_rows[1].shape[0] // 3)


def usable_mask(keypoints: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """``(2, K)`` mask of detections that are flagged visible and have finite pixels."""
    return np.asarray(visible, dtype=bool) & np.isfinite(keypoints).all(axis=-1)


def _body_rows(uv: np.ndarray, camera: StereoCamera) -> np.ndarray:
    p = uv.shape[0]
    x = (uv[:, 0] - camera.cx) / camera.focal_px
    y = (uv[:, 1] - camera.cy) / camera.focal_px
    rows = np.zeros((3 * p, 6))
    # x^T C x = c00 x^2 + 2 c01 x y + 2 c02 x + c11 y^2 + 2 c12 y + c22
    q = rows[:p]
    q[:, 0], q[:, 1], q[:, 2], q[:, 3], q[:, 4], q[:, 5] = x * x, 2 * x * y, 2 * x, y * y, 2 * y, 1
    # (C x)_0 = c00 x + c01 y + c02 ;  (C x)_1 = c01 x + c11 y + c12
    g0, g1 = rows[p:2 * p], rows[2 * p:]
    g0[:, 0], g0[:, 1], g0[:, 2] = x, y, 1.0
    g1[:, 1], g1[:, 3], g1[:, 4] = x, y, 1.0
    return rows


def prepare_keypoints(keypoints: np.ndarray, visible: np.ndarray,
                        camera: StereoCamera) -> KeypointTerms | None:
    """Split a frame's detections into tail/tip pixels and body-point monomials.

    :return: the observation, or ``None`` when fewer than :data:`MIN_POINTS` points are usable.
    """
    kp = np.asarray(keypoints, dtype=float)
    if kp.ndim != 3 or kp.shape[0] != 2 or kp.shape[2] != 2 or kp.shape[1] < 2:
        raise ValueError(f"keypoints must have shape (2, K, 2) with K >= 2, got {kp.shape}")
    vis = np.asarray(visible, dtype=bool)
    if vis.shape != kp.shape[:2]:
        raise ValueError(f"visible must have shape {kp.shape[:2]}, got {vis.shape}")
    if kernels.ENABLED:
        n_points, ends_array, rows0, rows1 = kernels.prepare_keypoints_kernel(
            kp, vis, camera.cx, camera.cy, camera.focal_px)
        if n_points < MIN_POINTS:
            return None
        return KeypointTerms(n_points=n_points, body_rows=(rows0, rows1),
                             ends_array=ends_array)
    ok = usable_mask(kp, vis)
    n_points = int(ok.sum())
    if n_points < MIN_POINTS:
        return None
    # a handful of points: plain floats (the same IEEE operations as _body_rows) cost less than
    # numpy's per-call overhead
    last = kp.shape[1] - 1
    px, okl = kp.tolist(), ok.tolist()
    ends = tuple((c, sign, px[c][k][0], px[c][k][1])
                 for c in range(2) for k, sign in ((0, -1.0), (last, 1.0)) if okl[c][k])
    cx, cy, f = camera.cx, camera.cy, camera.focal_px
    body = []
    for c in range(2):
        pts = [((u - cx) / f, (v - cy) / f) for k, (u, v) in enumerate(px[c])
               if 0 < k < last and okl[c][k]]
        rows = ([[x * x, 2 * x * y, 2 * x, y * y, 2 * y, 1.0] for x, y in pts]
                + [[x, y, 1.0, 0.0, 0.0, 0.0] for x, y in pts]
                + [[0.0, x, 0.0, y, 1.0, 0.0] for x, y in pts])
        body.append(np.array(rows, dtype=float).reshape(-1, 6))
    ends_array = np.array(ends, dtype=float).reshape(-1, 4)
    return KeypointTerms(n_points=n_points, body_rows=(body[0], body[1]), ends_array=ends_array)


def log_likelihood_relative(F_e: np.ndarray, H_c_e: np.ndarray, obs: KeypointTerms,
                            camera: StereoCamera, radius: float, sigma_o: float,
                            outlier_fraction: float = 0.0) -> np.ndarray:
    """Log-likelihood ``(N,)`` of the poses ``H_c_e @ F_e`` (``F_e`` ``(3, 4, N)`` axes relative
    to the EE, ``H_c_e`` the detected EE pose); compiled, the camera-frame poses are never
    stored. ``outlier_fraction`` > 0: :func:`log_likelihood_robust`."""
    if outlier_fraction > 0.0:
        return log_likelihood_robust(transform_axes(H_c_e, F_e), obs, camera, radius, sigma_o,
                                     outlier_fraction)
    if kernels.ENABLED:
        return kernels.loglik_kernel(F_e, obs.ends_array, obs.body_rows, camera.focal_px,
                                     camera.cx, camera.cy, camera.baseline, camera.near,
                                     radius, sigma_o, H=H_c_e)
    return log_likelihood_axes(transform_axes(H_c_e, F_e), obs, camera, radius, sigma_o)


def log_likelihood_axes(F: np.ndarray, obs: KeypointTerms, camera: StereoCamera,
                        radius: float, sigma_o: float, outlier_fraction: float = 0.0
                        ) -> np.ndarray:
    """Log-likelihood ``(N,)`` of needle poses ``F`` (``(3, 4, N)`` axes in {c}) for ``obs``.

    Vectorised over particles; the Python-level branches run over the (at most 2 x K)
    detections and the two cameras, never over particles. With :data:`trackers.kernels.ENABLED`
    the compiled kernel computes the same (:mod:`trackers.kernels`). ``outlier_fraction`` > 0:
    the outlier-tolerant model (:func:`log_likelihood_robust`, numpy).
    """
    if outlier_fraction > 0.0:
        return log_likelihood_robust(F, obs, camera, radius, sigma_o, outlier_fraction)
    if kernels.ENABLED and F.flags.c_contiguous and F.dtype == np.float64:
        return kernels.loglik_kernel(F, obs.ends_array, obs.body_rows, camera.focal_px,
                                     camera.cx, camera.cy, camera.baseline, camera.near,
                                     radius, sigma_o)
    return log_likelihood_axes_numpy(F, obs, camera, radius, sigma_o)


def _components(F: np.ndarray) -> tuple[np.ndarray, ...]:
    """The 12 rows ``(N,)`` of ``(3, 4, N)`` poses: r1, r2, r3, t (x, y, z each)."""
    return tuple(F[i, a] for a in range(4) for i in range(3))


def log_likelihood_axes_numpy(F: np.ndarray, obs: KeypointTerms, camera: StereoCamera,
                              radius: float, sigma_o: float) -> np.ndarray:
    """The numpy form of :func:`log_likelihood_axes` (the reference of the compiled kernel)."""
    n = F.shape[-1]
    f, base = camera.focal_px, camera.baseline
    r1x, r1y, r1z, r2x, r2y, r2z, r3x, r3y, r3z, tx, ty, tz = _components(F)
    sq = np.zeros(n)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # ---- tail / tip: reprojection error in pixels
        proj: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for cam, sign, u_obs, v_obs in obs.ends:
            if sign not in proj:
                sr = sign * radius
                iz = f / (tz + sr * r2z)
                proj[sign] = ((tx + sr * r2x) * iz, (ty + sr * r2y) * iz, iz)
            xf, yf, iz = proj[sign]
            du = xf + (camera.cx - u_obs) if cam == 0 else xf - base * iz + (camera.cx - u_obs)
            dv = yf + (camera.cy - v_obs)
            sq += du * du
            sq += dv * dv
        # ---- body: first-order geometric distance to the projected circle
        if obs.body_rows[0].size or obs.body_rows[1].size:
            # adjugate rows of M_c = [r1 r2 t_c]: a1 = r2 x t_c, a2 = t_c x r1, a3 = r3.
            # Camera 1 (t_c = t - [b, 0, 0]) changes only the y, z components of a1 and a2.
            r_sq = radius * radius
            a1x = r2y * tz - r2z * ty
            a2x = ty * r1z - tz * r1y
            a1y = r2z * tx - r2x * tz
            a1z = r2x * ty - r2y * tx
            a2y = tz * r1x - tx * r1z
            a2z = tx * r1y - ty * r1x
            m3x, m3y, m3z = r_sq * r3x, r_sq * r3y, r_sq * r3z
            c00 = a1x * a1x + a2x * a2x - m3x * r3x  # camera independent
            s33 = (m3x * r3y, m3x * r3z, m3y * r3y, m3y * r3z, m3z * r3z)
            Cc = np.empty((6, n))
            for c, rows in enumerate(obs.body_rows):
                if c == 1:
                    a1y = a1y - base * r2z
                    a1z = a1z + base * r2y
                    a2y = a2y + base * r1z
                    a2z = a2z - base * r1y
                p = rows.shape[0] // 3
                if p == 0:
                    continue
                # conic C ~ a1 a1^T + a2 a2^T - r^2 a3 a3^T (normalised image coordinates)
                Cc[0] = c00
                Cc[1] = a1x * a1y + a2x * a2y - s33[0]
                Cc[2] = a1x * a1z + a2x * a2z - s33[1]
                Cc[3] = a1y * a1y + a2y * a2y - s33[2]
                Cc[4] = a1y * a1z + a2y * a2z - s33[3]
                Cc[5] = a1z * a1z + a2z * a2z - s33[4]
                R = rows @ Cc  # (3P, N): x^T C x, (C x)_0, (C x)_1
                q, g0, g1 = R[:p], R[p:2 * p], R[2 * p:]
                g0 *= g0
                g1 *= g1
                g0 += g1
                np.maximum(g0, _TINY, out=g0)
                q *= q
                q /= g0
                # e^2 = (f (x^T C x) / (2 |(C x)_{0,1}|))^2   (pixel units)
                sq += (0.25 * f * f) * q.sum(axis=0)
        ll = sq * (-0.5 / (sigma_o * sigma_o))
        # ---- the whole circle must be in front of the near plane
        z_min = tz - radius * np.sqrt(r1z * r1z + r2z * r2z)
        ok = (z_min > camera.near) & np.isfinite(ll)
    return np.where(ok, ll, LOG_LIK_PENALTY)


def log_likelihood(H_c_n: np.ndarray, keypoints: np.ndarray, visible: np.ndarray,
                   camera: StereoCamera, radius: float, sigma_o: float,
                   outlier_fraction: float = 0.0) -> np.ndarray | None:
    """Log-likelihood ``(N,)`` of camera-frame needle poses ``H_c_n`` ``(N, 4, 4)``.

    Returns ``None`` when fewer than :data:`MIN_POINTS` detections are usable (skip the update).
    """
    obs = prepare_keypoints(keypoints, visible, camera)
    if obs is None:
        return None
    return log_likelihood_axes(matrices_to_axes(H_c_n), obs, camera, radius, sigma_o,
                               outlier_fraction)


def outlier_ratios(camera: StereoCamera, var_u: np.ndarray | float, var_v: np.ndarray | float,
                   var_body: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """``kappa`` of :func:`log_likelihood_robust`: the uniform outlier density over the inlier
    Gaussian's peak, for tail/tip points (2-D, variances ``var_u``, ``var_v`` px^2) and for body
    points (1-D distance to the ellipse, variance ``var_body``)."""
    area = float(camera.width) * float(camera.height)
    ends = 2.0 * math.pi * np.sqrt(np.asarray(var_u, dtype=float) * var_v) / area
    body = np.sqrt(2.0 * math.pi * np.asarray(var_body, dtype=float)) / math.sqrt(area)
    return ends, body


def log_likelihood_robust(F: np.ndarray, obs: KeypointTerms, camera: StereoCamera,
                          radius: float, sigma_o: float, outlier_fraction: float,
                          JP: np.ndarray | None = None) -> np.ndarray:
    """The outlier-tolerant log-likelihood ``(N,)`` of poses ``F`` (``(3, 4, N)`` axes in {c}):
    per detection a Gaussian-plus-uniform mixture with outlier probability ``outlier_fraction``
    (module docstring). 0 for a perfect match; :data:`LOG_LIK_PENALTY` behind the near plane.

    :param JP: with told EE-detection noise, :func:`ee_noise_jacobian`'s ``J P^(1/2)`` ``(R, L)``:
        each residual's variance becomes ``sigma_o^2 + |JP_r|^2`` (the EE noise's share, per
        point; unlike :func:`log_likelihood_ee_noise` the correlation between points is not
        modelled).
    """
    eps = float(outlier_fraction)
    if not 0.0 < eps < 1.0:
        raise ValueError(f"outlier_fraction must lie in (0, 1), got {outlier_fraction}")
    Rm, ok = residual_matrix(F, obs, camera, radius)
    n_rows = Rm.shape[0]
    var = np.full(n_rows, float(sigma_o) ** 2)
    if JP is not None and JP.size:
        var = var + np.einsum("rl,rl->r", JP, JP)
    n_ends = len(obs.ends)
    iu, iv = np.arange(0, 2 * n_ends, 2), np.arange(1, 2 * n_ends, 2)
    k_ends, k_body = outlier_ratios(camera, var[iu], var[iv], var[2 * n_ends:])
    log_in = math.log1p(-eps)
    with np.errstate(invalid="ignore", over="ignore"):
        q_ends = 0.5 * (Rm[iu] ** 2 / var[iu, None] + Rm[iv] ** 2 / var[iv, None])
        q_body = 0.5 * Rm[2 * n_ends:] ** 2 / var[2 * n_ends:, None]
        q = np.concatenate([q_ends, q_body])
        kappa = np.concatenate([k_ends, k_body])[:, None]
        log_out = np.log(eps * kappa)
        terms = np.logaddexp(log_in - q, log_out) - np.logaddexp(log_in, log_out)
        ll = terms.sum(axis=0)
        ok = ok & np.isfinite(ll)
    return np.where(ok, ll, LOG_LIK_PENALTY)


# --------------------------------------------------------------------------------------------
# reference forms (tests, plots): the conic itself and its residuals
# --------------------------------------------------------------------------------------------
def projected_circle_conic(H_c_n: np.ndarray, radius: float, camera: StereoCamera,
                           cam_index: int) -> np.ndarray:
    """Pixel conic ``C = H^-T diag(1, 1, -r^2) H^-1`` of the needle circle in camera ``cam_index``.

    ``H = K [r1 r2 t_c]`` is the homography from the needle plane (coordinates ``(x, y, 1)`` in
    {n}) to the image. Batched: ``H_c_n`` of shape ``(..., 4, 4)`` gives ``(..., 3, 3)``.
    """
    H_c_n = np.asarray(H_c_n, dtype=float)
    t = H_c_n[..., :3, 3] - camera.offsets[int(cam_index)]
    M = np.stack([H_c_n[..., :3, 0], H_c_n[..., :3, 1], t], axis=-1)
    Hh = camera.K @ M
    Hinv = np.linalg.inv(Hh)
    D = np.diag([1.0, 1.0, -radius * radius])
    return np.swapaxes(Hinv, -1, -2) @ D @ Hinv


def conic_residuals(C: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """First-order geometric distance (px) of pixels ``uv`` ``(..., 2)`` to the conic ``C``.

    ``e = x^T C x / |grad_(u, v) x^T C x|`` with ``x = [u, v, 1]``; signed (negative inside an
    ellipse whose ``C`` has the sign convention of :func:`projected_circle_conic`).
    """
    uv = np.asarray(uv, dtype=float)
    x = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    Cx = np.einsum("...ij,...j->...i", C, x)
    val = np.einsum("...i,...i->...", x, Cx)
    grad = 2.0 * Cx[..., :2]
    return val / np.linalg.norm(grad, axis=-1)


# --------------------------------------------------------------------------------------------
# residuals one by one: the EE-detection-noise model (TrackerConfig.ee_pos_noise_m / _rot_)
# --------------------------------------------------------------------------------------------
def n_residuals(obs: KeypointTerms) -> int:
    """Number of scalar residuals of ``obs``: u and v of each tail/tip, one per body point."""
    return 2 * len(obs.ends) + sum(obs.n_body)


def residual_matrix(F: np.ndarray, obs: KeypointTerms, camera: StereoCamera,
                    radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Signed residuals ``(R, N)`` (px) of poses ``F`` (``(3, 4, N)`` axes in {c}) and a mask
    ``(N,)`` of the poses in front of the near plane.

    Rows: for each tail/tip detection of ``obs.ends`` (in order) its ``u`` and ``v`` errors
    (projection minus detection), then each body point's first-order distance to the projected
    circle ``f (x^T C x) / (2 |(C x)_{0,1}|)`` (camera 0's points, then camera 1's). The sum of
    their squares over ``-2 sigma_o^2`` is :func:`log_likelihood_axes`.
    """
    n = F.shape[-1]
    f, base = camera.focal_px, camera.baseline
    r1x, r1y, r1z, r2x, r2y, r2z, r3x, r3y, r3z, tx, ty, tz = _components(F)
    out = np.empty((n_residuals(obs), n))
    row = 0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for cam, sign, u_obs, v_obs in obs.ends:
            sr = sign * radius
            iz = f / (tz + sr * r2z)
            xf = (tx + sr * r2x) * iz
            out[row] = (xf + (camera.cx - u_obs) if cam == 0
                        else xf - base * iz + (camera.cx - u_obs))
            out[row + 1] = (ty + sr * r2y) * iz + (camera.cy - v_obs)
            row += 2
        r_sq = radius * radius
        for c, rows in enumerate(obs.body_rows):
            p = rows.shape[0] // 3
            if p == 0:
                continue
            t_c = (tx - base, ty, tz) if c == 1 else (tx, ty, tz)
            a1 = (r2y * t_c[2] - r2z * t_c[1], r2z * t_c[0] - r2x * t_c[2],
                  r2x * t_c[1] - r2y * t_c[0])
            a2 = (t_c[1] * r1z - t_c[2] * r1y, t_c[2] * r1x - t_c[0] * r1z,
                  t_c[0] * r1y - t_c[1] * r1x)
            a3 = (r3x, r3y, r3z)
            pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
            Cc = np.stack([a1[i] * a1[j] + a2[i] * a2[j] - r_sq * a3[i] * a3[j] for i, j in pairs])
            R = rows @ Cc
            q, g0, g1 = R[:p], R[p:2 * p], R[2 * p:]
            out[row:row + p] = 0.5 * f * q / np.sqrt(np.maximum(g0 * g0 + g1 * g1, _TINY))
            row += p
        z_min = tz - radius * np.sqrt(r1z * r1z + r2z * r2z)
        ok = (z_min > camera.near) & np.isfinite(out).all(axis=0)
    return out, ok


def ee_noise_jacobian(H_c_e: np.ndarray, H_e_n: np.ndarray, obs: KeypointTerms,
                      camera: StereoCamera, radius: float, pos_std: float,
                      rot_std: float) -> np.ndarray:
    """``J P^(1/2)`` ``(R, L)``: how the residuals of the needle pose ``H_c_e H_e_n`` move with the
    EE-detection error, scaled by its std (columns: a rotation about the EE's jaw axis ``y_e``,
    std ``rot_std``, if > 0; a translation along each camera axis, std ``pos_std``, if > 0).
    Central differences at the given pose."""
    cols = []
    base = H_c_e @ H_e_n
    steps: list[tuple[np.ndarray, float]] = []
    eps_r, eps_p = 1e-4, 1e-6
    if rot_std > 0.0:
        for s in (eps_r, -eps_r):
            c, si = np.cos(s), np.sin(s)
            Ry = np.array([[c, 0.0, si, 0.0], [0.0, 1.0, 0.0, 0.0], [-si, 0.0, c, 0.0],
                           [0.0, 0.0, 0.0, 1.0]])
            steps.append((H_c_e @ Ry @ H_e_n, rot_std / (2 * eps_r)))
    if pos_std > 0.0:
        for axis in range(3):
            for s in (eps_p, -eps_p):
                H = base.copy()
                H[axis, 3] += s
                steps.append((H, pos_std / (2 * eps_p)))
    if not steps:
        return np.zeros((n_residuals(obs), 0))
    F = matrices_to_axes(np.stack([H for H, _ in steps]))
    Rm, _ = residual_matrix(F, obs, camera, radius)
    for k in range(0, len(steps), 2):
        cols.append((Rm[:, k] - Rm[:, k + 1]) * steps[k][1])
    return np.stack(cols, axis=1)


def log_likelihood_ee_noise(F_e: np.ndarray, H_c_e: np.ndarray, obs: KeypointTerms,
                            camera: StereoCamera, radius: float, sigma_o: float,
                            JP: np.ndarray) -> np.ndarray:
    """Log-likelihood ``(N,)`` of the poses ``H_c_e F_e`` with the EE-detection error marginalised
    (linearised): the residual vector ``r`` is ``N(0, sigma_o^2 I + JP JP^T)`` with ``JP`` from
    :func:`ee_noise_jacobian` (shared by all poses), so by Woodbury

        log L = -(|r|^2 - b^T (sigma_o^2 I + JP^T JP)^-1 b) / (2 sigma_o^2),   b = JP^T r,

    up to a constant. Errors that a rigid shift of the detected EE explains are discounted; the
    rest weighs as before. Poses behind the near plane get :data:`LOG_LIK_PENALTY`."""
    if kernels.ENABLED:
        sq, b, ok = kernels.residual_stats_kernel(F_e, H_c_e, obs.ends_array, obs.body_rows, JP,
                                                  camera.focal_px, camera.cx, camera.cy,
                                                  camera.baseline, camera.near, radius)
    else:
        Rm, ok = residual_matrix(transform_axes(H_c_e, F_e), obs, camera, radius)
        sq = np.einsum("rn,rn->n", Rm, Rm)
        b = JP.T @ Rm
    L = JP.shape[1]
    A = sigma_o * sigma_o * np.eye(L) + JP.T @ JP
    with np.errstate(invalid="ignore", over="ignore"):
        quad = sq - np.einsum("ln,ln->n", b, np.linalg.solve(A, b)) if L else sq
        ll = quad * (-0.5 / (sigma_o * sigma_o))
        ok = ok & np.isfinite(ll)
    return np.where(ok, ll, LOG_LIK_PENALTY)
