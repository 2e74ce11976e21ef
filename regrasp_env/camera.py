"""Stereo endoscope: two rectified parallel pinhole cameras.

Pure numpy, batched over leading dimensions.

Frames and conventions
----------------------
The camera frame {c} is the optical frame of the *left* camera (OpenCV convention: x right, y down,
z forward along the optical axis). The right camera is the left one translated by the baseline ``b``
along +x, with the same orientation, so ``X_right = X_c - [b, 0, 0]``. Both cameras share the
intrinsic matrix::

    K = [[f, 0, cx],
         [0, f, cy],
         [0, 0,  1]],

and a point ``X = (x, y, z)`` in a camera's frame projects to ``u = f x / z + cx``,
``v = f y / z + cy`` (continuous pixel coordinates: pixel ``i`` covers ``[i, i + 1)``, the image
covers ``[0, W) x [0, H)`` and its centre is ``(W/2, H/2)``).

Triangulation of a rectified pair is closed form: disparity ``delta = u_l - u_r``,
``z = f b / delta``, ``x = (u_l - cx) z / f``, ``y = (v - cy) z / f`` with ``v`` the mean of the
two rows. Depth resolution is ``dz = z^2 / (f b) * d(delta)``: about 4.4 mm per pixel of disparity
error at the 10 cm working distance with the defaults, which is why a needle's depth is the hard
part of the problem (paper Sec. III-C).

Defaults (256 x 256 px, f = 450 px, b = 5 mm): at the 10 cm working distance the 10.8 mm diameter of
the default needle spans about 49 px, the disparity is about 22 px and the field of view is
31.7 deg (5.7 cm wide at 10 cm).

Field of view (intrinsics as an option)
---------------------------------------
The horizontal field of view and the focal length fix each other through the image width:
``f = (W / 2) / tan(fov / 2)``. Real endoscopes are much wider than the default's 31.7 deg (60-90
deg are common); at the same resolution a wider view means a smaller focal length, so fewer pixels
per millimetre and a coarser depth (``dz ~ z^2 / (f b)``): at 65 deg, ``f = 201 px`` and the depth
error per pixel of disparity is 2.2x the default's. Build such a camera with
:meth:`StereoCamera.from_fov` (``StereoCamera.from_fov(65.0)``), or from a mapping (a config file)
with :meth:`StereoCamera.from_dict`, which takes ``fov_deg`` in place of ``focal_px``; the
environment takes it as ``camera=`` (``gym.make("NeedleRegrasp-v0", camera=...)``).
:attr:`StereoCamera.fov_deg` reports the horizontal field of view of any camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DEFAULT_WORKING_DISTANCE = 0.10
"""Distance (m) from the camera to the centre of the shared workspace."""


@dataclass(frozen=True)
class StereoCamera:
    """A rectified stereo pair. All lengths in metres, focal length and image sizes in pixels."""

    width: int = 256
    height: int = 256
    focal_px: float = 450.0
    baseline: float = 5.0e-3
    cx: float = math.nan
    """Principal point (px); NaN (or None): the image centre."""
    cy: float = math.nan
    near: float = 1.0e-3

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value <= 0:
                raise ValueError(f"StereoCamera.{name} must be a positive integer, got {value}")
        for name in ("focal_px", "baseline", "near"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"StereoCamera.{name} must be positive and finite, got {value}")
        if self.cx is None or not self.cx == self.cx:  # None or NaN: the image centre
            object.__setattr__(self, "cx", self.width / 2.0)
        if self.cy is None or not self.cy == self.cy:
            object.__setattr__(self, "cy", self.height / 2.0)
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"StereoCamera.{name} must be finite")

    # ---------------------------------------------------------------- intrinsics / extrinsics
    @classmethod
    def from_fov(cls, fov_deg: float, width: int = 256, height: int = 256,
                 baseline: float = 5.0e-3, near: float = 1.0e-3) -> StereoCamera:
        """A camera with horizontal field of view ``fov_deg`` (degrees, in (0, 180)):
        ``focal_px = (width / 2) / tan(fov / 2)``, principal point at the image centre."""
        fov = float(fov_deg)
        if not 0.0 < fov < 180.0:
            raise ValueError(f"StereoCamera field of view must lie in (0, 180) deg, got {fov}")
        focal = 0.5 * int(width) / math.tan(0.5 * math.radians(fov))
        return cls(width=width, height=height, focal_px=focal, baseline=baseline, near=near)

    @classmethod
    def from_dict(cls, data: dict) -> StereoCamera:
        """A camera from a mapping of its fields (e.g. a config file's), where ``fov_deg`` (the
        horizontal field of view, degrees) may stand for ``focal_px`` (not both)."""
        data = dict(data)
        known = {"width", "height", "focal_px", "baseline", "cx", "cy", "near", "fov_deg"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown StereoCamera key(s) {unknown}; valid keys: {sorted(known)}")
        if "fov_deg" in data:
            if "focal_px" in data:
                raise ValueError("give StereoCamera either fov_deg or focal_px, not both")
            fov = data.pop("fov_deg")
            width = int(data.get("width", 256))
            data["focal_px"] = cls.from_fov(fov, width=width).focal_px
        return cls(**data)

    @property
    def fov_deg(self) -> float:
        """Horizontal field of view (degrees): ``2 atan(W / (2 f))``."""
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.focal_px))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.focal_px, 0.0, self.cx], [0.0, self.focal_px, self.cy],
                         [0.0, 0.0, 1.0]])

    @property
    def offsets(self) -> np.ndarray:
        """Position of each camera's centre in {c}, shape ``(2, 3)`` (left, right)."""
        return np.array([[0.0, 0.0, 0.0], [self.baseline, 0.0, 0.0]])

    def H_c_cam(self, index: int) -> np.ndarray:
        """Pose of camera ``index`` (0 left, 1 right) in {c}."""
        H = np.eye(4)
        H[:3, 3] = self.offsets[int(index)]
        return H

    def projection_matrices(self) -> np.ndarray:
        """``P_i = K [I | -c_i]``, shape ``(2, 3, 4)``, mapping homogeneous {c} points to pixels."""
        P = np.zeros((2, 3, 4))
        for i in range(2):
            P[i, :, :3] = self.K
            P[i, :, 3] = -self.K @ self.offsets[i]
        return P

    # --------------------------------------------------------------------------- projection
    def to_camera(self, points) -> np.ndarray:
        """Points in {c} ``(..., 3)`` expressed in both cameras' frames: ``(..., 2, 3)``."""
        X = np.asarray(points, dtype=float)
        if X.ndim == 0 or X.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {X.shape}")
        return X[..., None, :] - self.offsets

    def project(self, points) -> np.ndarray:
        """Pixels of {c} points in both images, shape ``(..., 2, 2)`` as ``[camera, (u, v)]``.

        Points at or behind the near plane are projected with their depth clamped to ``near``;
        they are reported invisible by :meth:`visible`.
        """
        Xc = self.to_camera(points)
        z = np.maximum(Xc[..., 2], self.near)
        u = self.focal_px * Xc[..., 0] / z + self.cx
        v = self.focal_px * Xc[..., 1] / z + self.cy
        return np.stack([u, v], axis=-1)

    def in_image(self, uv) -> np.ndarray:
        uv = np.asarray(uv, dtype=float)
        with np.errstate(invalid="ignore"):
            return ((uv[..., 0] >= 0.0) & (uv[..., 0] < self.width)
                    & (uv[..., 1] >= 0.0) & (uv[..., 1] < self.height))

    def visible(self, points) -> np.ndarray:
        """Visibility per camera ``(..., 2)``: in front of the near plane and inside the image."""
        Xc = self.to_camera(points)
        return (Xc[..., 2] > self.near) & self.in_image(self.project(points))

    def project_with_visibility(self, points) -> tuple[np.ndarray, np.ndarray]:
        Xc = self.to_camera(points)
        uv = self.project(points)
        return uv, (Xc[..., 2] > self.near) & self.in_image(uv)

    # ------------------------------------------------------------------------ triangulation
    def triangulate(self, uv, min_disparity: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """Triangulate matched stereo pixels ``uv`` of shape ``(..., 2, 2)`` (``[camera, (u, v)]``).

        Returns ``(points (..., 3), valid (...))``; a pair is invalid (its point NaN) when a pixel
        is not finite or the disparity is not positive (the point would be at or beyond infinity).
        """
        uv = np.asarray(uv, dtype=float)
        if uv.ndim < 2 or uv.shape[-2:] != (2, 2):
            raise ValueError(f"uv must have shape (..., 2, 2), got {uv.shape}")
        disparity = uv[..., 0, 0] - uv[..., 1, 0]
        with np.errstate(invalid="ignore"):
            valid = np.all(np.isfinite(uv), axis=(-1, -2)) & (disparity > min_disparity)
        safe = np.where(valid, disparity, 1.0)
        z = self.focal_px * self.baseline / safe
        x = (uv[..., 0, 0] - self.cx) * z / self.focal_px
        y = (0.5 * (uv[..., 0, 1] + uv[..., 1, 1]) - self.cy) * z / self.focal_px
        X = np.stack([x, y, z], axis=-1)
        X[~valid] = np.nan
        return X, valid

    def as_dict(self) -> dict[str, float]:
        return {"width": int(self.width), "height": int(self.height),
                "focal_px": float(self.focal_px), "baseline": float(self.baseline),
                "cx": float(self.cx), "cy": float(self.cy), "near": float(self.near)}
