"""A learned needle-keypoint detector: a small convolutional heatmap network (torch, CPU).

On the real robot the five needle keypoints come from a learned detector run on the endoscope
images (the paper uses DeepLabCut). :class:`Detector` is this project's counterpart: it finds the
keypoints (0 tail ... 4 tip) in each rendered image, with a confidence per point, and flags a
point whose confidence is under a threshold as not visible (``keypoints="detector"`` in
:mod:`regrasp_env.sensor`). Its errors are those of a real detector (missed points, tip and tail
swapped, points on a jaw), not white noise; :mod:`regrasp_env.detector_eval` measures them and
:mod:`regrasp_env.detector_training` trains it.

The network (:class:`HeatmapNet`)
---------------------------------
A U-shaped encoder-decoder, fully convolutional: a 3x3 stride-2 stem, then three stages at 1/4,
1/8 and 1/16 of the input resolution (depthwise-separable 3x3 convolutions, batch norm, ReLU; the
last one dilated), a feature-pyramid decoder that upsamples back to 1/4 (1x1 laterals added to
the skip features, then separable convolutions), and a 1x1 head with one channel per keypoint.
The receptive field (~200 px) covers the whole needle (~50 px) and the holding jaw, which is what
tells the tip from the tail: the two ends look alike, but the needle is presented with the same
side to the camera (the reset tilts it at most 35 degrees), so the arc runs the same way round
from tail to tip. No flip augmentation may be used in training for that reason. With the default
channels the net has ~61 k parameters (a 0.3 MB checkpoint) and, traced and frozen
(TorchScript), runs a 256x256 stereo pair in about 5 ms on one CPU thread.

Heatmaps and sub-pixel decoding
-------------------------------
Heatmap cell ``(r, c)`` (stride ``s`` = :data:`STRIDE`) stands for the image point
``(s (c + 1/2), s (r + 1/2))`` in the pixel convention of :mod:`regrasp_env.camera` (pixel ``i``
covers ``[i, i + 1)``). The training target of a visible keypoint at ``(u, v)`` is the Gaussian
``exp(-|p - (u, v)|^2 / (2 (s sigma)^2))`` sampled at the cell centres ``p`` (peak 1, ``sigma`` in
cells); a point that is hidden or outside the image has an all-zero map
(:func:`heatmap_targets`). Decoding (:func:`decode_heatmaps`) takes the arg-max cell; its value is
the point's **confidence**; the location is refined to sub-pixel precision as in DARK (Zhang et
al., "Distribution-Aware Coordinate Representation for Human Pose Estimation", CVPR 2020): the map
is smoothed with the target's Gaussian, and one Newton step on its logarithm at the maximum,
``delta = -Hess^-1 grad`` (central differences, clipped to one cell), finds the peak. The logarithm
of a Gaussian is a quadratic, so a Gaussian blob's centre is recovered exactly, wherever it lies
between cell centres (checked in ``tests/test_detector.py``).

The body points on the arc
--------------------------
The three body points sit at fixed angles between the ends with nothing on the wire to mark
them: a heatmap places them precisely across the wire but only loosely along it, and more so
when a jaw hides an end (their error along the wire is most of the detector's 95th percentile).
With ``arc_fit`` (the default) :func:`refine_on_arc` reads them off the needle's arc instead: an
affine image of the semicircle fitted to the ends (sharp) and the body points (across the wire
sharp, along it loose), each weighted by its confidence; a weak end under the detection
threshold still enters the fit (and stays flagged not visible). The ends and all confidences are
left as decoded. Where an end is hidden or weak, nothing pins the body points down along the
wire; the fit's own standard error along it (:func:`refine_on_arc_std`, the linear propagation
of its error scales) says so, and a body point above ``max_along_std_px`` (1.5 px) is flagged not
visible rather than reported at a guessed place: on held-out frames with the tools in view this
withholds about a sixth of the body points and takes the 95th-percentile error from 3.8 to
2.7 px (``docs/results/detector.md``). The constrained trackers lose nothing measurable by it in
the loop (``docs/results/middle_detector.md``): their likelihood uses a body point only through
its distance to the projected wire.

Checkpoints
-----------
One ``torch.save`` file (``model.pt``) holding a format tag, the :class:`DetectorConfig` and the
weights (read back with ``weights_only=True``: no code is unpickled). The committed checkpoint is
:data:`DEFAULT_CHECKPOINT` (package data), with its training config, command, library versions and
validation figures beside it. A missing file is a ``FileNotFoundError`` and an unreadable or
foreign one a ``ValueError``, each one line naming the file.
"""

from __future__ import annotations

import os
import pathlib
import warnings
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from regrasp_env import geometry as geo
from regrasp_env.config import (
    Config,
    ConfigError,
    boolean,
    integer,
    optional,
    param,
    positive,
    sequence,
    unit_interval,
)

STRIDE = 4
"""Input pixels per heatmap cell."""

INPUT_MULTIPLE = 16
"""Image sides must be multiples of this (the net downsamples four times by two)."""

N_KEYPOINTS = 5
CHECKPOINT_FORMAT = "needle-regrasp-keypoint-detector"
CHECKPOINT_VERSION = 1
CHECKPOINT_DIR = pathlib.Path(__file__).resolve().parent / "checkpoints" / "detector"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "model.pt"
"""The committed checkpoint (trained by ``scripts/train_detector.py``; see its ``meta.json``)."""

_MEAN, _STD = 0.5, 0.25  # input normalisation of [0, 1] intensities

ENV_RADIUS_OVER_BASELINE = 1.08
"""The environment's needle radius over its stereo baseline (5.4 mm / 5 mm; checked in
``tests/test_detector.py``)."""


@dataclass(frozen=True, kw_only=True)
class DetectorConfig(Config):
    """The network's shape and the decoding; stored in every checkpoint."""

    channels: tuple[int, ...] = param((16, 32, 64, 96), sequence(integer(min=1), length=4),
                                      "feature channels at 1/2, 1/4, 1/8 and 1/16 resolution")
    n_keypoints: int = param(N_KEYPOINTS, integer(min=1), "keypoints (heatmap channels), "
                                                          "tail first, tip last")
    sigma: float = param(1.0, positive, "heatmap Gaussian sigma (cells)")
    threshold: float = param(0.5, unit_interval, "a point with a lower confidence (heatmap peak) "
                                                 "is flagged not visible")
    arc_fit: bool = param(True, boolean,
                          "refine the body points on the needle's arc "
                          "(:func:`refine_on_arc`)")
    arc_fit_confidence: float = param(0.2, unit_interval, "points with at least this "
                                                          "confidence enter the arc fit")
    arc_radius_over_baseline: float | None = param(
        ENV_RADIUS_OVER_BASELINE, optional(positive),
        "the needle's radius over the stereo baseline: ties the fitted arc's size to the "
        "disparity of a stereo pair (the environment's sensor sets its own); None: no size "
        "constraint")
    max_along_std_px: float | None = param(
        1.5, optional(positive),
        "a body point that the arc fit places along the wire only to a standard error above "
        "this (px; :func:`refine_on_arc_std`: an end hidden under a jaw or too weak to fix the "
        "arc) is flagged not visible; None: no check. 1.5 px was chosen on the validation "
        "frames (seeds 200000-200299, tools in view: 95th percentile 3.19 -> 2.83 px, miss rate "
        "0.13 -> 0.19)")
    stereo_check_px: float | None = param(
        None, optional(positive), "if set: points found in both images whose rows differ by "
                                  "more than this (px; a rectified pair has equal rows) are "
                                  "flagged not visible in both")
    threads: int | None = param(
        1, optional(integer(min=1)), "torch's intra-op threads, set (process-wide) when the "
                                     "detector is built; None: leave torch's setting")


# ------------------------------------------------------------------------------ the network
def _conv_bn(cin: int, cout: int, stride: int = 1, kernel: int = 3, groups: int = 1,
             dilation: int = 1) -> nn.Sequential:
    pad = dilation * (kernel // 2)
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, pad, dilation=dilation,
                                   groups=groups, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _separable(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """Depthwise 3x3 then pointwise 1x1, each with batch norm and ReLU."""
    return nn.Sequential(_conv_bn(cin, cin, stride, 3, groups=cin, dilation=dilation),
                         _conv_bn(cin, cout, 1, 1))


def _up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


HEAD_BIAS = -4.0
"""Initial bias of the heatmap logits: every cell starts at a probability of ~0.02 (the focal
loss prior of Lin et al. 2017), so that the rare keypoint cells do not start as noise."""


class HeatmapNet(nn.Module):
    """The keypoint network (see the module docstring): ``(N, 3, H, W)`` normalised images to
    ``(N, K, H / 4, W / 4)`` heatmap logits (the heatmaps are their sigmoid).

    :param config: the channels and the number of keypoints.
    """

    def __init__(self, config: DetectorConfig) -> None:
        super().__init__()
        c1, c2, c3, c4 = config.channels
        self.stem = _conv_bn(3, c1, 2)                                          # 1/2
        self.stage2 = nn.Sequential(_separable(c1, c2, 2), _separable(c2, c2),  # 1/4
                                    _separable(c2, c2))
        self.stage3 = nn.Sequential(_separable(c2, c3, 2), _separable(c3, c3),  # 1/8
                                    _separable(c3, c3))
        self.stage4 = nn.Sequential(_separable(c3, c4, 2), _separable(c4, c4),  # 1/16
                                    _separable(c4, c4, dilation=2))
        self.lateral4 = _conv_bn(c4, c3, 1, 1)
        self.up3 = _separable(c3, c3)
        self.lateral3 = _conv_bn(c3, c2, 1, 1)
        self.up2 = nn.Sequential(_separable(c2, c2), _separable(c2, c2))
        self.head = nn.Conv2d(c2, config.n_keypoints, 1)
        assert self.head.bias is not None
        nn.init.constant_(self.head.bias, HEAD_BIAS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f1 = self.stem(x)
        f2 = self.stage2(f1)
        f3 = self.stage3(f2)
        f4 = self.stage4(f3)
        y = self.up3(_up(self.lateral4(f4), f3) + f3)
        y = self.up2(_up(self.lateral3(y), f2) + f2)
        return self.head(y)


# ------------------------------------------------------------------- pre- and post-processing
def check_images(images: Any) -> np.ndarray:
    """``images`` as a ``(N, H, W, 3)`` uint8 array (one ``(H, W, 3)`` image is accepted).

    :raises ValueError: another shape or dtype, or sides not multiples of
        :data:`INPUT_MULTIPLE`.
    """
    a = np.asarray(images)
    if a.ndim == 3:
        a = a[None]
    if a.ndim != 4 or a.shape[-1] != 3 or a.dtype != np.uint8:
        raise ValueError(f"images must be uint8 of shape (N, H, W, 3), got {a.dtype} "
                         f"{np.shape(images)}")
    if a.shape[1] % INPUT_MULTIPLE or a.shape[2] % INPUT_MULTIPLE:
        raise ValueError(f"image sides must be multiples of {INPUT_MULTIPLE}, got "
                         f"{a.shape[1]}x{a.shape[2]}")
    return a


def to_tensor(images: Any) -> torch.Tensor:
    """Normalised network input ``(N, 3, H, W)`` float32 (channels-last memory) from uint8 rgb
    images ``(N, H, W, 3)``: ``(x / 255 - 0.5) / 0.25``."""
    a = check_images(images)
    x = torch.from_numpy(np.ascontiguousarray(a)).permute(0, 3, 1, 2).float()
    return x.mul_(1.0 / (255.0 * _STD)).sub_(_MEAN / _STD)


def cell_centres(n: int, stride: int = STRIDE) -> np.ndarray:
    """Image coordinates (px) of the centres of ``n`` heatmap cells along one axis."""
    return stride * (np.arange(n) + 0.5)


def heatmap_targets(uv: np.ndarray, visible: np.ndarray, shape: tuple[int, int],
                    sigma: float, stride: int = STRIDE) -> np.ndarray:
    """Training heatmaps ``(..., K, h, w)`` float32 of keypoints ``uv (..., K, 2)`` (px):
    a Gaussian of peak 1 and std ``sigma`` cells at each visible point, zero maps for the others.

    :param shape: heatmap size ``(h, w)`` (the image's divided by ``stride``).
    """
    uv = np.asarray(uv, dtype=float)
    vis = np.asarray(visible, dtype=bool) & np.all(np.isfinite(uv), axis=-1)
    h, w = shape
    s2 = 2.0 * (stride * sigma) ** 2
    u = np.where(vis, uv[..., 0], 0.0)[..., None]
    v = np.where(vis, uv[..., 1], 0.0)[..., None]
    gx = np.exp(-(cell_centres(w, stride) - u) ** 2 / s2)  # (..., K, w)
    gy = np.exp(-(cell_centres(h, stride) - v) ** 2 / s2)  # (..., K, h)
    out = gy[..., :, None] * gx[..., None, :]
    out[~vis] = 0.0
    return out.astype(np.float32)


def _refine(logmap: np.ndarray, r: int, c: int) -> tuple[float, float]:
    """Newton step ``-H^-1 g`` (cells, ``(dx, dy)``, each within [-1, 1]) on a log heatmap at
    cell ``(r, c)``; along an axis at the map's border only that axis is left unrefined."""
    h, w = logmap.shape
    dx = dy = 0.0
    inside_x, inside_y = 0 < c < w - 1, 0 < r < h - 1
    L = logmap
    gx = 0.5 * (L[r, c + 1] - L[r, c - 1]) if inside_x else 0.0
    gy = 0.5 * (L[r + 1, c] - L[r - 1, c]) if inside_y else 0.0
    hxx = L[r, c + 1] - 2.0 * L[r, c] + L[r, c - 1] if inside_x else 0.0
    hyy = L[r + 1, c] - 2.0 * L[r, c] + L[r - 1, c] if inside_y else 0.0
    hxy = (0.25 * (L[r + 1, c + 1] - L[r + 1, c - 1] - L[r - 1, c + 1] + L[r - 1, c - 1])
           if inside_x and inside_y else 0.0)
    det = hxx * hyy - hxy * hxy
    if inside_x and inside_y and hxx < 0.0 and det > 1e-12:
        dx = -(hyy * gx - hxy * gy) / det
        dy = -(hxx * gy - hxy * gx) / det
    else:
        if inside_x and hxx < 0.0:
            dx = -gx / hxx
        if inside_y and hyy < 0.0:
            dy = -gy / hyy
    return float(np.clip(dx, -1.0, 1.0)), float(np.clip(dy, -1.0, 1.0))


def decode_heatmaps(heatmaps: np.ndarray, sigma: float, stride: int = STRIDE
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints from heatmaps (see the module docstring).

    :param heatmaps: ``(..., K, h, w)``.
    :param sigma: the smoothing Gaussian's std (cells); 0: refine on the map as it is.
    :returns: ``(uv (..., K, 2) px, confidence (..., K))``: the refined peak location and the
        map's maximum.
    """
    hm = np.asarray(heatmaps, dtype=np.float32)
    lead = hm.shape[:-2]
    flat = hm.reshape(-1, *hm.shape[-2:])
    uv = np.empty((len(flat), 2))
    conf = np.empty(len(flat))
    eps = 1e-10
    for i, m in enumerate(flat):
        k = int(np.argmax(m))
        r, c = divmod(k, m.shape[1])
        conf[i] = m[r, c]
        sm = cv2.GaussianBlur(m, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT) if sigma > 0 \
            else m
        ks = int(np.argmax(sm))
        rs, cs = divmod(ks, m.shape[1])
        dx, dy = _refine(np.log(np.maximum(sm, eps)), rs, cs)
        uv[i] = stride * (cs + 0.5 + dx), stride * (rs + 0.5 + dy)
    return uv.reshape(*lead, 2), conf.reshape(lead)


ARC_SIGMA_END_PX = 1.0
ARC_SIGMA_ACROSS_PX = 0.7
ARC_SIGMA_ALONG_PX = 2.5
"""The arc fit's error scales (px) of an end point, and of a body point across and along the
wire (about the committed detector's validation spreads)."""

ARC_SIGMA_SIZE_PX = 0.5
"""The arc fit's error scale (px) of the arc's size (its major semi-axis) predicted from the
stereo disparity."""

ARC_ROBUST_PX = 5.0
"""Scale (px) of the arc fit's Cauchy reweighting of points far from the fitted arc."""


def refine_on_arc(uv: np.ndarray, confidence: np.ndarray, min_confidence: float = 0.2,
                  pairs: bool = False, radius_over_baseline: float | None = None,
                  disparity_confidence: float = 0.5, iterations: int = 6) -> np.ndarray:
    """The body points (all but the first and last keypoint) read off the needle's arc fitted to
    the detections (the ends are returned as they are).

    The keypoints sit at the angles ``g_k`` of :func:`regrasp_env.geometry.keypoint_angles` on a
    circle; their image is, up to perspective (under 0.3 px at the working distance), the affine
    image ``x(g) = c + A cos g + B sin g`` of the circle. A detector places a body point
    precisely across the wire but only loosely along it (nothing marks it there), while the ends
    are sharp; the fit therefore weights an end's residual by ``1 / ARC_SIGMA_END_PX^2`` and a
    body point's by ``1 / ARC_SIGMA_ACROSS_PX^2`` across the fitted arc and
    ``1 / ARC_SIGMA_ALONG_PX^2`` along it, each times its confidence squared, over the points
    with at least ``min_confidence`` (also ends under the detection threshold: a weak end still
    fixes the arc better than the body points' positions along it). Weighted least squares in
    ``(c, A, B)``, then ``iterations`` refits with the tangents of the last fit and Cauchy weights
    (scale :data:`ARC_ROBUST_PX`) against points far from it.

    With ``pairs`` the images come as rectified stereo pairs (left, right), fitted jointly: a
    point has the same row in both images, so the rows of ``c``, ``A`` and ``B`` are shared. With
    ``radius_over_baseline`` (the needle's radius over the stereo baseline) the arc's size is
    tied to the pair's disparity ``d`` (the median of ``u_left - u_right`` over the points
    detected in both with at least ``disparity_confidence``): the major semi-axis of the image
    of a circle of radius ``r`` at depth ``Z`` is ``f r / Z = d r / b`` (weight
    ``1 / ARC_SIGMA_SIZE_PX^2``). With the size known, one end and the body points' positions
    across the wire fix the arc where a jaw hides the other end.

    Images (pairs) with fewer than three points in the fit keep their detections.

    :param uv: ``(..., K, 2)`` detected locations (px), K >= 3; with ``pairs``, the images
        (flattened leading axes) alternate left, right.
    :param confidence: ``(..., K)``.
    :returns: ``uv`` with the body points replaced where the fit applies.
    """
    return refine_on_arc_std(uv, confidence, min_confidence, pairs, radius_over_baseline,
                             disparity_confidence, iterations)[0]


def refine_on_arc_std(uv: np.ndarray, confidence: np.ndarray, min_confidence: float = 0.2,
                      pairs: bool = False, radius_over_baseline: float | None = None,
                      disparity_confidence: float = 0.5, iterations: int = 6
                      ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine_on_arc` and the standard error (px) of each fitted body point along the
    fitted arc, ``(..., K)``: the linear propagation of the fit's error scales (the
    ``ARC_SIGMA_*`` constants, a point's weight scaled by its confidence squared) through the
    last weighted least-squares step, ``sqrt(t^T J (R^T W R)^-1 J^T t)`` with ``t`` the arc's
    tangent at the point. It is small where both ends pin the arc's parameterisation down and
    grows where an end is weak or missing (under a jaw) and only the body points' loose
    positions along the wire remain. 0 for the ends (returned as detected), NaN where the fit
    does not apply (the body points keep their detections)."""
    uv = np.asarray(uv, dtype=float)
    lead, K = uv.shape[:-2], uv.shape[-2]
    C = 2 if pairs else 1
    P = uv.reshape(-1, C, K, 2)
    N = len(P)
    conf = np.asarray(confidence, dtype=float).reshape(N, C, K)
    g = geo.keypoint_angles(K)
    m = np.stack([np.ones(K), np.cos(g), np.sin(g)], axis=1)        # (K, 3)
    dm = np.stack([np.zeros(K), -np.sin(g), np.cos(g)], axis=1)     # d/dg
    finite = np.all(np.isfinite(P), axis=-1)
    w = np.where((conf >= min_confidence) & finite, conf ** 2, 0.0)  # (N, C, K)
    ok = (w > 0).sum(axis=(1, 2)) >= 3
    end = np.zeros(K, dtype=bool)
    end[[0, -1]] = True
    Pz = np.nan_to_num(P)
    # unknowns: per image the columns (c, A, B) of u, then (c, A, B) of v (shared by a pair)
    n_x = 3 * C + 3
    size = None
    if pairs and radius_over_baseline is not None:
        both = (conf >= disparity_confidence).all(axis=1) & finite.all(axis=1)  # (N, K)
        disp = np.where(both, Pz[:, 0, :, 0] - Pz[:, 1, :, 0], np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # pairs without a common point
            size = radius_over_baseline * np.nanmedian(disp, axis=1)
        size = np.where(size > 0, size, np.nan)
    sel = np.zeros((C, 3 * C, 3))  # sel[c] places image c's u columns (c, A, B) into x
    for c in range(C):
        sel[c, 3 * c:3 * c + 3] = np.eye(3)
    mu = np.einsum("cjk,gk->cgj", sel, m)      # (C, K, 3C): the u part of x(g_k) per image
    robust = np.ones_like(w)
    x = np.zeros((N, n_x))
    # first pass: image axes, body points loosely in both
    D = np.broadcast_to(np.eye(2)[:, None, None, None, :], (2, N, C, K, 2))
    S = np.stack([np.where(end, ARC_SIGMA_END_PX, 2.0 * ARC_SIGMA_ACROSS_PX)] * 2)
    fit = Pz
    for it in range(iterations + 1):
        # one row per direction d, image, camera and point: d . x(g_k) against d . uv_k
        rows = np.concatenate([mu[None, None] * D[..., :1], m * D[..., 1:]], axis=-1)
        wt = w[None] * robust[None] / S[:, None, None, :] ** 2                # (2, N, C, K)
        R = np.moveaxis(rows, 0, 1).reshape(N, -1, n_x)
        Rw = R * np.moveaxis(wt, 0, 1).reshape(N, -1, 1)
        b = np.moveaxis((D * Pz[None]).sum(axis=-1), 0, 1).reshape(N, -1)
        ata = Rw.transpose(0, 2, 1) @ R
        atb = (Rw * b[..., None]).sum(axis=1)
        if size is not None and it > 0:
            # each image's major semi-axis, the largest singular value of
            # [[A_u, B_u], [A_v, B_v]], linearised at the last fit
            AB = np.stack([x[:, :3 * C].reshape(N, C, 3)[..., 1:],
                           np.broadcast_to(x[:, None, 3 * C + 1:], (N, C, 2))], axis=2)
            U, sv, Vt = np.linalg.svd(AB)                                     # (N, C, 2, 2)
            grad = U[..., :, 0, None] * Vt[..., None, 0, :]                   # dS1 / dAB
            row = np.zeros((N, C, n_x))
            row[..., :3 * C] = np.einsum("ncj,cij->nci", grad[:, :, 0], sel[:, :, 1:])
            row[..., 3 * C + 1:] = grad[:, :, 1]
            rhs = np.nan_to_num(size[:, None] - sv[..., 0] + (row * x[:, None]).sum(axis=-1))
            wsize = np.where(np.isfinite(size), 1.0 / ARC_SIGMA_SIZE_PX ** 2, 0.0)[:, None]
            wrow = wsize[..., None] * row
            ata += wrow.transpose(0, 2, 1) @ row
            atb += (wrow * rhs[..., None]).sum(axis=1)
        ridge = 1e-9 * np.maximum(np.trace(ata, axis1=1, axis2=2), 1e-12)
        ata += ridge[:, None, None] * np.eye(n_x)
        x = np.linalg.solve(ata, atb[..., None])[..., 0]
        X = np.concatenate([x[:, :3 * C].reshape(N, C, 3, 1),
                            np.broadcast_to(x[:, None, 3 * C:, None], (N, C, 3, 1))], axis=-1)
        fit = m @ X                                                            # (N, C, K, 2)
        t = dm @ X
        tangent = t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-9)
        D = np.stack([tangent, np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)])
        S = np.stack([np.where(end, ARC_SIGMA_END_PX, ARC_SIGMA_ALONG_PX),
                      np.where(end, ARC_SIGMA_END_PX, ARC_SIGMA_ACROSS_PX)])
        robust = 1.0 / (1.0 + (np.linalg.norm(fit - Pz, axis=-1) / ARC_ROBUST_PX) ** 2)
    good = ok & np.all(np.isfinite(fit), axis=(1, 2, 3))
    out = P.copy()
    idx = np.flatnonzero(good)
    out[idx[:, None], :, ~end] = np.moveaxis(fit[idx][:, :, ~end], 2, 1)
    # d(t . x(g_k)) / dx for each image and point, through the covariance of the last solve
    a = np.zeros((N, C, K, n_x))
    a[..., :3 * C] = tangent[..., 0, None] * mu[None]
    a[..., 3 * C:] = tangent[..., 1, None] * m[None, None]
    cov = np.linalg.inv(ata)                                                  # (N, n_x, n_x)
    along = np.sqrt(np.maximum(np.einsum("ncki,nij,nckj->nck", a, cov, a), 0.0))
    along[~good] = np.nan
    along[..., end] = 0.0
    return out.reshape(*lead, K, 2), along.reshape(*lead, K)


# ------------------------------------------------------------------------------- the detector
class Detector:
    """The keypoint detector: a :class:`HeatmapNet` in eval mode and its decoding.

    :param net: the trained network.
    :param config: its config (decoding, threshold, inference threads).
    :param source: where it was loaded from (for messages), or None.
    """

    def __init__(self, net: HeatmapNet, config: DetectorConfig, source: str | None = None,
                 compile: bool = True) -> None:
        self.net = net.eval().to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.config = config
        self.source = source
        self.compile = compile
        self._frozen: dict[tuple[int, ...], Any] = {}
        if config.threads is not None and torch.get_num_threads() != config.threads:
            # process-wide; switching per call would cost more than the inference itself
            torch.set_num_threads(config.threads)

    @property
    def threshold(self) -> float:
        return self.config.threshold

    def heatmaps(self, images: Any) -> np.ndarray:
        """Heatmaps ``(N, K, H / 4, W / 4)`` in [0, 1] of uint8 rgb images ``(N, H, W, 3)``."""
        x = to_tensor(images).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            out = torch.sigmoid(self._module(x)(x))
        return out.float().numpy()

    def locate(self, images: Any, arc_fit: bool | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Each keypoint's most likely location ``(N, K, 2)`` (px) and its confidence
        ``(N, K)``, whatever the threshold; with the arc fit (``arc_fit``; None: the config's),
        the body points as :meth:`refine` places them."""
        uv, conf = decode_heatmaps(self.heatmaps(images), self.config.sigma)
        if self.config.arc_fit if arc_fit is None else arc_fit:
            uv = self.refine(uv, conf)
        return uv, conf

    def refine(self, uv: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        """:func:`refine_on_arc` of decoded points ``(N, K, 2)`` with this config: an even
        number of images is taken as rectified stereo pairs (left, right, left, right, ...), an
        odd one image by image."""
        return self.refine_std(uv, confidence)[0]

    def refine_std(self, uv: np.ndarray, confidence: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`refine` and each point's standard error along the arc ``(N, K)`` (px,
        :func:`refine_on_arc_std`)."""
        cfg = self.config
        return refine_on_arc_std(uv, confidence, cfg.arc_fit_confidence,
                                 pairs=len(uv) % 2 == 0,
                                 radius_over_baseline=cfg.arc_radius_over_baseline,
                                 disparity_confidence=cfg.threshold)

    def placed(self, along_std: np.ndarray) -> np.ndarray:
        """Which points the arc fit places well enough along the wire to report
        (``max_along_std_px``; all where the check is off or the fit did not apply)."""
        limit = self.config.max_along_std_px
        along_std = np.asarray(along_std, dtype=float)
        if limit is None:
            return np.ones(along_std.shape, dtype=bool)
        return ~(along_std > limit)           # NaN (no fit): kept

    def _module(self, x: torch.Tensor) -> Any:
        """The network for inputs shaped like ``x``: traced and frozen per input shape
        (TorchScript folds the batch norms into the convolutions and fuses the ReLUs: measured
        4.6 ms against 8.5 ms for eager mode with folded batch norms and 14.5 ms without, on a
        256x256 pair), or the eager network with ``compile=False`` or where tracing fails.
        ``torch.jit`` is deprecated in favour of ``torch.compile``, which needs a C++ compiler
        and tens of seconds per shape; with the pinned torch it works, so its warning is
        silenced here."""
        if not self.compile:
            return self.net
        key = tuple(x.shape)
        module = self._frozen.get(key)
        if module is None:
            try:
                with torch.no_grad(), warnings.catch_warnings():
                    warnings.simplefilter("ignore", DeprecationWarning)
                    module = torch.jit.freeze(torch.jit.trace(self.net, x))
            except Exception:  # pragma: no cover (a torch without TorchScript)
                module = self.net
            self._frozen[key] = module
        return module

    def detect(self, images: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Keypoints of each image, e.g. a stereo pair ``(2, H, W, 3)`` uint8.

        :returns: ``(uv (N, K, 2) px, NaN where not visible; visible (N, K) bool;
            confidence (N, K))``; a point is visible when its confidence reaches the threshold,
            a body point also when the arc fit places it along the wire
            (``max_along_std_px``, :meth:`placed`), and, with ``stereo_check_px``, when its
            rows in a stereo pair agree.
        """
        decoded, conf = self.locate(images, arc_fit=False)
        visible = conf >= self.config.threshold
        if self.config.arc_fit:
            uv, along = self.refine_std(decoded, conf)
            visible &= self.placed(along)
        else:
            uv = decoded.copy()
        tol = self.config.stereo_check_px
        if tol is not None and len(uv) == 2:  # on the decoded rows (the pair fit shares them)
            both = visible[0] & visible[1]
            bad = both & (np.abs(decoded[0, :, 1] - decoded[1, :, 1]) > tol)
            visible[:, bad] = False
        uv[~visible] = np.nan
        return uv, visible, conf

    def replace(self, **changes: Any) -> Detector:
        """The same network with some config fields changed (e.g. ``threshold``)."""
        return Detector(self.net, self.config.replace(**changes), self.source, self.compile)

    def for_rig(self, needle_radius: float, baseline: float) -> Detector:
        """This detector with the arc fit's size constraint for a needle of ``needle_radius``
        seen by a stereo pair of ``baseline`` (both m): itself when unchanged, or when it has no
        size constraint."""
        ratio = self.config.arc_radius_over_baseline
        new = float(needle_radius) / float(baseline)
        if ratio is None or abs(ratio - new) <= 1e-9 * new:
            return self
        return self.replace(arc_radius_over_baseline=new)


# ------------------------------------------------------------------------------- checkpoints
def _checkpoint_file(path: str | os.PathLike) -> pathlib.Path:
    p = pathlib.Path(path)
    return p / "model.pt" if p.is_dir() else p


def save_checkpoint(path: str | os.PathLike, net: HeatmapNet, config: DetectorConfig,
                    extra: dict[str, Any] | None = None) -> pathlib.Path:
    """Write ``net`` and ``config`` (and JSON-like ``extra``) to ``path`` (a file, or a
    directory that gets ``model.pt``); returns the file."""
    file = _checkpoint_file(path)
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                "config": config.to_dict(), "state_dict": state, "extra": dict(extra or {})},
               file)
    return file


def load_detector(path: str | os.PathLike | None = None, **overrides: Any) -> Detector:
    """A :class:`Detector` from a checkpoint written by :func:`save_checkpoint`.

    :param path: the ``model.pt`` file or its directory (``None``: :data:`DEFAULT_CHECKPOINT`).
    :param overrides: config fields to change (e.g. ``threshold=0.3``).
    :raises FileNotFoundError: no such file.
    :raises ValueError: not a readable detector checkpoint, or weights that do not fit its
        config (the message names the file).
    """
    file = _checkpoint_file(DEFAULT_CHECKPOINT if path is None else path)
    if not file.is_file():
        raise FileNotFoundError(f"detector checkpoint not found: {file}")
    try:
        data = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt file
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{file}: not a readable detector checkpoint ({reason[:120]})"
                         ) from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{file}: not a needle-regrasp keypoint-detector checkpoint")
    if data.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{file}: detector checkpoint version {data.get('version')!r}, "
                         f"this code reads version {CHECKPOINT_VERSION}")
    try:
        config = DetectorConfig.from_dict(data.get("config", {}), source=str(file))
        if overrides:
            config = config.replace(**overrides)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{file}: bad detector config ({exc})") from None
    net = HeatmapNet(config)
    try:
        net.load_state_dict(data["state_dict"])
    except (KeyError, RuntimeError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{file}: weights do not fit the detector config ({first[:120]})"
                         ) from None
    return Detector(net, config, str(file))


def n_parameters(net: nn.Module) -> int:
    """Number of trainable parameters."""
    return int(sum(p.numel() for p in net.parameters() if p.requires_grad))


__all__ = ["DEFAULT_CHECKPOINT", "Detector", "DetectorConfig", "HeatmapNet", "STRIDE",
           "decode_heatmaps", "heatmap_targets", "load_detector", "save_checkpoint", "to_tensor"]
