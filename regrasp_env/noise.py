"""Sensor-noise model of the paper (Sec. III-A and III-B).

* Needle keypoints: each detected pixel gets ``N(0, sigma_n^2 I_2)`` noise, independently per
  point and per image.
* End-effector poses (camera frame): position noise ``N(0, sigma_ep^2 I_3)``; orientation noise a
  rotation by ``theta_e ~ N(0, sigma_eo^2)`` about the end-effector's own y axis (the jaw axis),
  ``R_noisy = R_true Rot_y(theta_e)``, i.e. the paper's ``theta_e [0 1 0]^T`` axis-angle error.

White noise, drawn fresh at every step from the ``numpy.random.Generator`` handed in (the
environment passes its own ``np_random``); nothing here touches the global numpy RNG.
The paper's grid: ``sigma_n`` in {1, ..., 5} px and ``(sigma_ep, sigma_eo)`` in
{(0 mm, 0 deg), (1 mm, 5 deg), (2 mm, 10 deg)}.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from regrasp_env.geometry import rot_y

PAPER_KEYPOINT_NOISE_PX = (1.0, 2.0, 3.0, 4.0, 5.0)
PAPER_EE_NOISE = ((0.0, 0.0), (1.0e-3, math.radians(5.0)), (2.0e-3, math.radians(10.0)))
"""``(sigma_ep [m], sigma_eo [rad])`` levels of the paper's Table I (the one place they are
written; grids, configs and scripts derive theirs from these)."""
PAPER_EE_NOISE_MM_DEG = tuple((round(p * 1e3, 9), round(math.degrees(o), 9))
                              for p, o in PAPER_EE_NOISE)
"""The same levels in the units of the command line and the tables: ``(mm, deg)``."""

EE_POS_NOISE_MAX = 20.0e-3
"""Largest EE-detection position noise std (m) the environment takes: ten times the paper's
worst 2 mm and twice the needle's diameter, far past any arm's calibration error, so that a
value above it is most likely millimetres given as metres (``1`` for 1 mm)."""
EE_ROT_NOISE_MAX = math.radians(45.0)
"""Largest EE-detection rotation noise std (rad): 45 deg, 4.5 times the paper's worst 10 deg, so
that a value above it is most likely degrees given as radians (``5`` for 5 deg)."""
KEYPOINT_NOISE_MAX = 50.0
"""Largest keypoint noise std (px): ten times the paper's worst 5 px and twice the needle's
image radius in the workspace (about 24 px for the 5.4 mm needle 10 cm from the default
camera), past which the keypoints no longer tell the needle's pose."""
NOISE_MAXIMA = {"keypoint_noise_px": KEYPOINT_NOISE_MAX, "ee_pos_noise_m": EE_POS_NOISE_MAX,
                "ee_rot_noise_rad": EE_ROT_NOISE_MAX}
"""The maxima by the environment's argument names."""


def _check_sigma(name: str, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    return value


@dataclass(frozen=True)
class NoiseModel:
    """Standard deviations of the sensor noise.

    :param keypoint_px: ``sigma_n``, keypoint pixel noise (px).
    :param ee_pos_m: ``sigma_ep``, end-effector position noise (m).
    :param ee_rot_rad: ``sigma_eo``, end-effector rotation noise about its y axis (rad).
    """

    keypoint_px: float = 0.0
    ee_pos_m: float = 0.0
    ee_rot_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("keypoint_px", "ee_pos_m", "ee_rot_rad"):
            object.__setattr__(self, name, _check_sigma(name, getattr(self, name)))

    def keypoints(self, uv, rng: np.random.Generator) -> np.ndarray:
        """``uv`` plus i.i.d. ``N(0, keypoint_px^2)`` per coordinate; zero noise returns a copy."""
        uv = np.asarray(uv, dtype=float)
        if self.keypoint_px == 0.0:
            return uv.copy()
        return uv + rng.normal(0.0, self.keypoint_px, size=uv.shape)

    def ee_pose(self, H, rng: np.random.Generator) -> np.ndarray:
        """A noisy detection of camera-frame EE pose(s) ``H`` of shape ``(..., 4, 4)``."""
        H = np.asarray(H, dtype=float)
        if H.ndim < 2 or H.shape[-2:] != (4, 4):
            raise ValueError(f"EE pose must have shape (..., 4, 4), got {H.shape}")
        out = H.copy()
        batch = H.shape[:-2]
        if self.ee_pos_m > 0.0:
            out[..., :3, 3] += rng.normal(0.0, self.ee_pos_m, size=batch + (3,))
        if self.ee_rot_rad > 0.0:
            theta = rng.normal(0.0, self.ee_rot_rad, size=batch)
            out[..., :3, :3] = H[..., :3, :3] @ rot_y(theta)
        return out

    def as_dict(self) -> dict[str, float]:
        return {"keypoint_px": self.keypoint_px, "ee_pos_m": self.ee_pos_m,
                "ee_rot_rad": self.ee_rot_rad}
