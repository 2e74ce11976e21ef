"""Rendering helpers: OpenGL matrices from :class:`~regrasp_env.camera.StereoCamera`, keypoints
from segmentation masks, and overlays. Pure numpy + OpenCV (no pybullet import); the PyBullet
calls live in :mod:`regrasp_env.sim` and run inside ``env.sim``.

Matrices
--------
The PyBullet world frame is the left camera's optical frame {c} (OpenCV: x right, y down,
z forward). An OpenGL eye frame looks down its -z with y up, so the view matrix of camera ``i``
(centre ``c_i`` in {c}) is ``diag(1, -1, -1, 1) @ [I | -c_i]``. The projection is derived from
the intrinsics, principal point included: with ``u = f x / z + cx`` and ``v = f y / z + cy``
(OpenCV pixels, ``v`` down), clip coordinates must give ``x_ndc = 2 u / W - 1`` and
``y_ndc = 1 - 2 v / H``::

    P = [[2 f / W, 0,        1 - 2 cx / W,                 0],
         [0,       2 f / H,  2 cy / H - 1,                 0],
         [0,       0,        -(F + N) / (F - N), -2 F N / (F - N)],
         [0,       0,        -1,                           0]]

PyBullet takes both matrices as 16 floats in column-major order (:func:`gl_list`).

Pixel convention
----------------
Continuous pixel coordinates as in :mod:`regrasp_env.camera`: pixel ``i`` covers ``[i, i + 1)``,
so its centre is ``i + 0.5``; every mask pixel ``(row, col)`` stands for the point
``(col + 0.5, row + 0.5)``. The TinyRenderer samples a pixel at its corner instead (at integer
window coordinates, window y up, row 0 at the top), which would shift images by
``(+0.5, -0.5)`` px; :func:`gl_projection_matrix` therefore renders with the principal point moved
by :data:`TINY_RENDERER_SHIFT` so that each pixel is sampled at its centre (checked in
``tests/test_render.py``: a 1 mm sphere's mask centroid lands on its analytic projection within
0.35 px, on average within 0.08 px, also with an off-centre principal point; measured 0.25 px max
and 0.02 px mean bias over 60 views).

Rendered keypoints
------------------
:func:`extract_keypoints` turns one image's segmentation (body and link index per pixel) and
depth into the 5 keypoints. The needle is rendered at its true thickness (0.4 mm: about 1.8 px,
two pixel rows, at 10 cm; not thickened) as ``n_links`` links from the tip (link 0) to the tail,
link ``k`` covering exactly ``g in [pi/2 + k pi/n, pi/2 + (k + 1) pi/n]``
(:meth:`regrasp_env.sim.Sim.load_needle`), so the keypoint angles ``3pi/2, 5pi/4, pi, 3pi/4,
pi/2`` are the link boundaries ``n, 3n/4, n/2, n/4, 0`` (for 24 links: 24, 18, 12, 6, 0): the
points are evenly spaced along the needle (in ``g``, i.e. in arc length on the needle, not in image
arc length, which perspective foreshortens).

1. Centreline samples: the mask centroid of each link (pixel centres at ``i + 0.5``); the centroid
   of a link's curved strip lies on the projected wire within ~0.02 px, so it samples the
   centreline at the link's middle angle.
2. Usable links: a link is used only when its whole strip is seen: it has pixels, none on the
   image border, and none next to (8-neighbourhood) an occluder, i.e. a pixel of another body,
   or of a needle link that is not its neighbour, nearer to the camera by more than
   ``depth_tol`` (a jaw, the tool, or the needle itself). A partly hidden link always borders its
   occluder, so its (biased) centroid is never used.
3. Visibility: an interior keypoint (boundary ``b``) is visible when links ``b - 1`` and ``b``
   are usable; the tip (tail) when the two end links are. Otherwise the point is flagged
   invisible and reported as NaN: a point under or next to a jaw, or leaving the image, is
   invisible, and a needle entirely out of view gives all points invisible.
4. Position: with at least :data:`ARC_FIT_MIN_LINKS` usable links, the visible keypoints are read
   off the least-squares image of the circle through the usable centroids (:func:`fit_arc`: the
   plane homography of the needle circle, exact for a pinhole camera, 8 parameters), if its RMS
   residual is under :data:`ARC_FIT_MAX_RMS`; otherwise locally, an interior point as the midpoint
   of its two links' centroids and an end point by extrapolating the three (two) end links'
   centroids half a link outwards.

Measured over 48 seeded resets with the tools moved out of view (the check in
``tests/test_render.py`` uses 24): median 0.12 px, max 0.64 px from the analytic projection over
480 points. With the tools in view about a third of
the points at reset are hidden, mostly by PSM1's wrist.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import cv2
import numpy as np

from regrasp_env.camera import StereoCamera

DEFAULT_FAR = 2.0
"""Far clipping plane (m) of the rendered images (the PSM shafts reach ~0.5 m)."""

TINY_RENDERER_SHIFT = (-0.5, 0.5)
"""Principal-point shift ``(dcx, dcy)`` (px) applied when rendering with ``ER_TINY_RENDERER`` so
that pixel ``i`` is sampled at ``i + 0.5`` (see the module docstring)."""

OVERLAY_LAYERS = ("keypoints", "estimate", "truth")
DRAW_ORDER = ("truth", "estimate", "keypoints")
BACKGROUND_RGB = (92, 38, 40)
"""Colour of pixels where nothing was rendered (a dark tissue red instead of the renderer's
white; only in the images :meth:`NeedleRegraspEnv.render` returns)."""
COLORS = {
    "keypoints": (40, 230, 40),   # green: the detected (noisy) keypoints of the last observation
    "estimate": (255, 60, 220),   # magenta: the tracker's estimated needle
    "truth": (255, 200, 0),       # amber: the true needle
}
"""RGB overlay colours."""

_BODY_MASK = (1 << 24) - 1

MIN_LINK_PIXELS = 1
"""Fewest pixels of a usable link (a 0.4 mm wire at 10 cm covers 2 rows, ~6 px per link; a
foreshortened link may cover only 2)."""


# --------------------------------------------------------------------------- matrices
def gl_view_matrix(camera: StereoCamera, index: int) -> np.ndarray:
    """4x4 view matrix (row-major numpy) of camera ``index`` (0 left, 1 right)."""
    T = np.eye(4)
    T[:3, 3] = -camera.offsets[int(index)]
    return np.diag([1.0, -1.0, -1.0, 1.0]) @ T


def gl_projection_matrix(camera: StereoCamera, near: float | None = None,
                         far: float = DEFAULT_FAR,
                         shift: tuple[float, float] = TINY_RENDERER_SHIFT) -> np.ndarray:
    """4x4 OpenGL projection (row-major numpy) from the intrinsics; ``shift`` moves the principal
    point (px) to correct the renderer's pixel sampling (``(0, 0)``: the ideal projection)."""
    n = camera.near if near is None else float(near)
    f = float(far)
    if not 0.0 < n < f:
        raise ValueError(f"need 0 < near < far, got near={n}, far={f}")
    W, H, fp = float(camera.width), float(camera.height), float(camera.focal_px)
    cx, cy = camera.cx + shift[0], camera.cy + shift[1]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fp / W
    P[0, 2] = 1.0 - 2.0 * cx / W
    P[1, 1] = 2.0 * fp / H
    P[1, 2] = 2.0 * cy / H - 1.0
    P[2, 2] = -(f + n) / (f - n)
    P[2, 3] = -2.0 * f * n / (f - n)
    P[3, 2] = -1.0
    return P


def gl_list(M: np.ndarray) -> list[float]:
    """A 4x4 matrix as the 16 column-major floats PyBullet expects."""
    return np.asarray(M, dtype=float).T.ravel().tolist()


def linear_depth(buffer: np.ndarray, near: float, far: float = DEFAULT_FAR) -> np.ndarray:
    """Metric depth (m, along the optical axis) from the renderer's [0, 1] depth buffer."""
    d = np.asarray(buffer, dtype=float)
    return far * near / (far - (far - near) * d)


def decode_segmentation(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(body, link)`` per pixel from ``ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX`` output;
    background pixels get body ``-1`` (and link ``-2``); a body's base has link ``-1``."""
    seg = np.asarray(seg, dtype=np.int64)
    bg = seg < 0
    body = np.where(bg, -1, seg & _BODY_MASK)
    link = np.where(bg, -2, (seg >> 24) - 1)
    return body, link


# ------------------------------------------------------------------ rendered keypoints
def keypoint_boundaries(angles, n_links: int) -> np.ndarray:
    """Link-boundary index ``b`` (angle ``pi/2 + b pi / n_links``) of each keypoint angle."""
    b = (np.asarray(angles, dtype=float) - 0.5 * math.pi) / (math.pi / n_links)
    bi = np.rint(b).astype(int)
    if np.any(np.abs(b - bi) > 1e-9) or np.any((bi < 0) | (bi > n_links)):
        raise ValueError(f"keypoint angles {angles} do not fall on boundaries of a "
                         f"{n_links}-link needle")
    return bi


def _shifted(a: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    """``out[y, x] = a[y + dy, x + dx]`` (``fill`` outside)."""
    out = np.full_like(a, fill)
    H, W = a.shape
    ys, yd = (slice(dy, H), slice(0, H - dy)) if dy >= 0 else (slice(0, H + dy), slice(-dy, H))
    xs, xd = (slice(dx, W), slice(0, W - dx)) if dx >= 0 else (slice(0, W + dx), slice(-dx, W))
    out[yd, xd] = a[ys, xs]
    return out


def link_centroids(seg: np.ndarray, depth: np.ndarray, needle_body: int, n_links: int,
                   depth_tol: float = 0.25e-3):
    """Per-link mask statistics of one image.

    :param seg: segmentation (H, W) as returned by :meth:`regrasp_env.sim.Sim.render`.
    :param depth: metric depth (H, W) (m).
    :returns: ``(centroids (n_links, 2) (u, v) px with pixel centres at i + 0.5 (NaN for links
        without pixels), counts (n_links,), usable (n_links,) bool)``.
    """
    body, link = decode_segmentation(seg)
    needle = (body == needle_body) & (link >= 0) & (link < n_links)
    counts = np.zeros(n_links, dtype=np.int64)
    cent = np.full((n_links, 2), np.nan)
    usable = np.zeros(n_links, dtype=bool)
    if not needle.any():
        return cent, counts, usable
    H, W = needle.shape
    rows, cols = np.nonzero(needle)
    # work in the needle's bounding box grown by one pixel
    r0, r1 = max(rows.min() - 1, 0), min(rows.max() + 2, H)
    c0, c1 = max(cols.min() - 1, 0), min(cols.max() + 2, W)
    lab = np.where(needle, link, -1)[r0:r1, c0:c1]
    other = (body >= 0)[r0:r1, c0:c1] & (lab < 0)
    z = np.asarray(depth, dtype=float)[r0:r1, c0:c1]
    k = lab[lab >= 0]
    rr, cc = np.nonzero(lab >= 0)
    counts = np.bincount(k, minlength=n_links)
    with np.errstate(invalid="ignore", divide="ignore"):
        cent[:, 0] = np.bincount(k, weights=cc + c0 + 0.5, minlength=n_links) / counts
        cent[:, 1] = np.bincount(k, weights=rr + r0 + 0.5, minlength=n_links) / counts
    cent[counts == 0] = np.nan
    # occluders in the 8-neighbourhood: nearer pixels of other bodies or of non-adjacent links
    occluded = np.zeros(lab.shape, dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            nl = _shifted(lab, dy, dx, -1)
            no = _shifted(other, dy, dx, False)
            nz = _shifted(z, dy, dx, np.inf)
            nearer = nz < z - depth_tol
            occluded |= nearer & (no | ((nl >= 0) & (np.abs(nl - lab) > 1)))
    bad = np.zeros(n_links, dtype=bool)
    hit = lab >= 0
    bad[np.unique(lab[hit & occluded])] = True
    # links touching the image border may continue outside it
    border = np.zeros((H, W), dtype=bool)
    border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
    bad[np.unique(link[needle & border])] = True
    usable = (counts >= MIN_LINK_PIXELS) & ~bad
    return cent, counts, usable


def fit_arc(g: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """Least-squares image of a circle: ``u(g) = (a . q) / (c . q)``, ``v(g) = (b . q) / (c . q)``
    with ``q = (cos g, sin g, 1)`` and ``c_3 = 1`` (the plane homography of the needle circle, exact
    for a pinhole camera); returns the 3x3 matrix ``[a; b; c]`` or None if ill-posed."""
    g = np.asarray(g, dtype=float)
    uv = np.asarray(uv, dtype=float)
    if len(g) < 6:
        return None
    mean = uv.mean(axis=0)
    scale = max(float(np.abs(uv - mean).max()), 1.0)
    x = (uv - mean) / scale  # conditioning
    q = np.stack([np.cos(g), np.sin(g), np.ones_like(g)], axis=-1)
    n = len(g)
    A = np.zeros((2 * n, 8))
    A[:n, 0:3] = q
    A[n:, 3:6] = q
    A[:n, 6:8] = -x[:, :1] * q[:, :2]
    A[n:, 6:8] = -x[:, 1:] * q[:, :2]
    rhs = np.concatenate([x[:, 0], x[:, 1]])
    sol, _, rank, sv = np.linalg.lstsq(A, rhs, rcond=None)
    if rank < 8 or sv[-1] < 1e-6 * sv[0]:
        return None
    M = np.array([sol[0:3], sol[3:6], [sol[6], sol[7], 1.0]])
    # undo the conditioning: x = (uv - mean) / scale
    T = np.array([[scale, 0.0, mean[0]], [0.0, scale, mean[1]], [0.0, 0.0, 1.0]])
    return T @ M


def eval_arc(M: np.ndarray, g) -> np.ndarray:
    """Pixels ``(..., 2)`` of the fitted arc :func:`fit_arc` at angles ``g``."""
    g = np.asarray(g, dtype=float)
    q = np.stack([np.cos(g), np.sin(g), np.ones_like(g)], axis=-1)
    h = q @ M.T
    return h[..., :2] / h[..., 2:3]


ARC_FIT_MIN_LINKS = 8
"""Usable links needed to place keypoints on the fitted arc rather than from local centroids."""

ARC_FIT_MAX_RMS = 0.5
"""Largest RMS residual (px) of the link centroids about the fitted arc for it to be used."""


def keypoints_from_links(cent: np.ndarray, usable: np.ndarray, boundaries,
                         use_fit: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints ``(K, 2)`` (NaN where invisible) and visibility ``(K,)`` at link boundaries
    from link centroids (see the module docstring)."""
    n = len(cent)
    bs = np.asarray(boundaries, dtype=int)
    uv = np.full((len(bs), 2), np.nan)
    vis = np.zeros(len(bs), dtype=bool)
    for i, b in enumerate(bs):
        if 0 < b < n:
            if usable[b - 1] and usable[b]:
                uv[i] = 0.5 * (cent[b - 1] + cent[b])
                vis[i] = True
            continue
        # an end: links e0 (the end link), e1, e2 inwards
        e = (0, 1, 2) if b == 0 else (n - 1, n - 2, n - 3)
        if n >= 3 and usable[e[0]] and usable[e[1]] and usable[e[2]]:
            # quadratic through link centres at 0.5, 1.5, 2.5 links from the end, taken at 0
            uv[i] = 1.875 * cent[e[0]] - 1.25 * cent[e[1]] + 0.375 * cent[e[2]]
            vis[i] = True
        elif n >= 2 and usable[e[0]] and usable[e[1]]:
            uv[i] = 1.5 * cent[e[0]] - 0.5 * cent[e[1]]
            vis[i] = True
    if use_fit and vis.any() and usable.sum() >= ARC_FIT_MIN_LINKS:
        step = math.pi / n
        g_mid = 0.5 * math.pi + (np.arange(n) + 0.5) * step
        M = fit_arc(g_mid[usable], cent[usable])
        if M is not None:
            res = eval_arc(M, g_mid[usable]) - cent[usable]
            if np.sqrt(np.mean(np.sum(res**2, axis=-1))) <= ARC_FIT_MAX_RMS:
                uv[vis] = eval_arc(M, 0.5 * math.pi + bs[vis] * step)
    return uv, vis


def extract_keypoints(seg: np.ndarray, depth: np.ndarray, needle_body: int, n_links: int,
                      boundaries, depth_tol: float = 0.25e-3) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints of one image from its segmentation and metric depth: ``(uv (K, 2), vis (K,))``,
    ``uv`` NaN where not visible."""
    cent, _, usable = link_centroids(seg, depth, needle_body, n_links, depth_tol)
    return keypoints_from_links(cent, usable, boundaries)


# ------------------------------------------------------------------------- overlays
def parse_overlay(value) -> tuple[str, ...]:
    """``render_overlay`` option -> the layers drawn: False/None -> none, True -> keypoints and
    estimate, a name or an iterable of names from :data:`OVERLAY_LAYERS` (``"all"``: all)."""
    if value is None or value is False:
        return ()
    if value is True:
        return ("keypoints", "estimate")
    if isinstance(value, str):
        value = OVERLAY_LAYERS if value == "all" else (value,)
    if not isinstance(value, Iterable):
        raise ValueError(f"render_overlay must be a bool or layer names from {OVERLAY_LAYERS}, "
                         f"got {value!r}")
    layers = tuple(value)
    bad = [v for v in layers if v not in OVERLAY_LAYERS]
    if bad:
        raise ValueError(f"render_overlay: unknown layers {bad}; choose from {OVERLAY_LAYERS}")
    return tuple(v for v in DRAW_ORDER if v in layers)


_SHIFT = 4  # fractional bits of cv2 drawing coordinates (1/16 px)


def _fixed(uv: np.ndarray) -> np.ndarray:
    # cv2 draws pixel (i, j) at integer coordinates: continuous u -> u - 0.5
    return np.rint((np.asarray(uv, dtype=float) - 0.5) * (1 << _SHIFT)).astype(np.int32)


def draw_keypoints(img: np.ndarray, uv: np.ndarray, visible: np.ndarray, color,
                   radius: float = 2.5) -> None:
    """Filled circles at visible keypoints, hollow ones at invisible but finite ones (in place)."""
    r = int(round(radius * (1 << _SHIFT)))
    for p, v in zip(np.asarray(uv, dtype=float), np.asarray(visible, dtype=bool), strict=True):
        if not np.all(np.isfinite(p)) or np.any(np.abs(p) > 1e4):
            continue
        cv2.circle(img, tuple(int(x) for x in _fixed(p)), r, color, -1 if v else 1,
                   cv2.LINE_AA, _SHIFT)


def draw_curve(img: np.ndarray, uv: np.ndarray, valid: np.ndarray, color,
               thickness: int = 1) -> None:
    """Polyline through the valid points ``uv (N, 2)``, broken where points are invalid."""
    uv = np.asarray(uv, dtype=float)
    ok = np.asarray(valid, dtype=bool) & np.all(np.isfinite(uv), axis=-1)
    ok &= np.all(np.abs(uv) < 1e4, axis=-1)
    runs, cur = [], []
    for p, good in zip(uv, ok, strict=True):
        if good:
            cur.append(p)
        elif cur:
            runs.append(cur)
            cur = []
    if cur:
        runs.append(cur)
    pts = [_fixed(np.array(r)).reshape(-1, 1, 2) for r in runs if len(r) >= 2]
    if pts:
        cv2.polylines(img, pts, False, color, thickness, cv2.LINE_AA, _SHIFT)


def needle_arc_pixels(camera: StereoCamera, H_c_n: np.ndarray, radius: float,
                      n: int = 49) -> tuple[np.ndarray, np.ndarray]:
    """The needle arc (tail to tip) projected into both images: ``(uv (2, n, 2), valid (2, n))``
    with ``valid`` = in front of the near plane."""
    g = np.linspace(1.5 * math.pi, 0.5 * math.pi, n)
    pts_n = radius * np.stack([np.cos(g), np.sin(g), np.zeros_like(g)], axis=-1)
    H = np.asarray(H_c_n, dtype=float)
    pts_c = pts_n @ H[:3, :3].T + H[:3, 3]
    uv = np.swapaxes(camera.project(pts_c), 0, 1)
    front = np.swapaxes(camera.to_camera(pts_c)[..., 2] > camera.near, 0, 1)
    return uv, front


def draw_overlays(images: np.ndarray, layers: Iterable[str], camera: StereoCamera,
                  radius: float, measurement=None, estimate_pose: np.ndarray | None = None,
                  truth_pose: np.ndarray | None = None) -> None:
    """Draw the overlay ``layers`` (in the given order) onto the stereo ``images``
    ``(2, H, W, 3)`` in place: ``"keypoints"`` the measurement's detections (filled if visible,
    hollow if flagged invisible), ``"estimate"`` and ``"truth"`` the needle arc at those poses.
    Layers whose input is ``None`` are skipped."""
    for layer in layers:
        color = COLORS[layer]
        if layer == "keypoints":
            if measurement is None:
                continue
            for i in range(2):
                draw_keypoints(images[i], measurement.keypoints[i], measurement.visible[i],
                               color)
            continue
        H = truth_pose if layer == "truth" else estimate_pose
        if H is None:
            continue
        uv, ok = needle_arc_pixels(camera, H, radius)
        for i in range(2):
            draw_curve(images[i], uv[i], ok[i], color)
