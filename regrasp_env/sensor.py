"""The robot's perception in ``NeedleRegrasp-v0``: from the true scene to a
:class:`~regrasp_env.perception.Measurement` (paper Sec. III-A and III-B).

Each step :meth:`Sensor.sense` produces

* **end-effector detections**: the true camera-frame pose of each arm's tool tip with the
  :class:`~regrasp_env.noise.NoiseModel`'s white position and jaw-axis rotation noise; with
  ``ee_filter="kinematic"`` the running estimate of each arm's fixed base composed with its exact
  forward kinematics instead (:class:`regrasp_env.ee_filter.KinematicEEFilter`);
* **stereo needle keypoints**, 5 per image at evenly spaced needle angles from tail to tip, then
  ``N(0, sigma_n^2)`` pixel noise from the same generator in both modes:

  - ``keypoints="projected"`` (default, the fast path): the analytic projection; visible means
    the true point is in front of the camera and inside the image (its noisy detection may then
    fall outside the image, as a detector's near the border does);
  - ``keypoints="rendered"``: read off the stereo pair that PyBullet renders
    (:meth:`regrasp_env.scene.StereoScene.rendered_keypoints`): hidden by a jaw or a tool, or
    outside the image, means invisible (and NaN);
  - ``keypoints="detector"``: found in the rendered stereo pair (the environment's look, as
    ``env.render()`` shows it) by the learned heatmap detector :class:`regrasp_env.detector.
    Detector`, as on the real robot: a point whose confidence is under the detector's threshold
    is invisible (and NaN); its errors are a detector's (misses, tip/tail swaps, points on a jaw),
    not white noise, so ``keypoint_noise_px`` is usually left at zero in this mode. The last
    detection with its confidences is :attr:`Sensor.last_detection`.

The draws happen in a fixed order (EE noise, then keypoint noise), so the noise stream is the same
for every tracker (the oracle included) and keypoint mode (paired trials). Not for
``tracker=None``: ``reset`` draws each estimator's generator seed from the environment's
``np_random`` after the first frame, and without an estimator it draws nothing, so from the
first step on the noise of a trackerless episode is another stream (the tracking experiment
records its perception that way; its recordings are the ones its results were made on).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import numpy as np

from regrasp_env import geometry as geo
from regrasp_env.camera import StereoCamera
from regrasp_env.ee_filter import KinematicEEFilter
from regrasp_env.noise import NoiseModel
from regrasp_env.perception import Measurement

if TYPE_CHECKING:  # pragma: no cover
    from regrasp_env.psm import Psm
    from regrasp_env.scene import StereoScene

KEYPOINT_MODES: tuple[str, ...] = ("projected", "rendered", "detector")
EE_FILTERS: tuple[str, ...] = ("none", "kinematic")
N_KEYPOINTS = 5


class Sensor:
    """End-effector detections and stereo keypoints (see the module docstring).

    :param camera: the stereo endoscope.
    :param noise: the sensor noise.
    :param needle_radius: needle radius (m).
    :param keypoints: ``"projected"``, ``"rendered"`` or ``"detector"``.
    :param ee_filter: ``"none"`` (the paper's setting) or ``"kinematic"``.
    :param scene: the rendered scene (needed for ``keypoints="rendered"`` and ``"detector"``).
    :param detector: with ``keypoints="detector"``: a :class:`regrasp_env.detector.Detector` or
        the path of a detector checkpoint (``None``: the committed one,
        :data:`regrasp_env.detector.DEFAULT_CHECKPOINT`); loaded here, so that a missing torch or
        a bad checkpoint fails at construction.
    """

    def __init__(self, camera: StereoCamera, noise: NoiseModel, needle_radius: float,
                 keypoints: str = "projected", ee_filter: str = "none",
                 scene: StereoScene | None = None, n_arms: int = 2, detector: Any = None
                 ) -> None:
        if not isinstance(keypoints, str) or keypoints not in KEYPOINT_MODES:
            raise ValueError(f"keypoints must be one of {KEYPOINT_MODES}, got {keypoints!r}")
        if not isinstance(ee_filter, str) or ee_filter not in EE_FILTERS:
            raise ValueError(f"ee_filter must be one of {EE_FILTERS}, got {ee_filter!r}")
        if keypoints in ("rendered", "detector") and scene is None:
            raise ValueError(f"keypoints={keypoints!r} needs a scene to render")
        if detector is not None and keypoints != "detector":
            raise ValueError(f"detector= is used only with keypoints='detector', not with "
                             f"keypoints={keypoints!r}")
        self.detector = (_load_detector(detector).for_rig(needle_radius, camera.baseline)
                         if keypoints == "detector" else None)
        self.last_detection: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        """With ``keypoints="detector"``: ``(uv, visible, confidence)`` of the last frame, as
        :meth:`regrasp_env.detector.Detector.detect` returned them (before any pixel noise)."""
        self.camera = camera
        self.noise = noise
        self.needle_radius = float(needle_radius)
        self.keypoints_mode = keypoints
        self.ee_filter = ee_filter
        self.scene = scene
        self.keypoint_angles = geo.keypoint_angles(N_KEYPOINTS)
        self.keypoints_n = geo.needle_points(self.keypoint_angles, self.needle_radius)
        self._filter = KinematicEEFilter(n_arms)
        self.frames = 0
        """Frames sensed since construction (the stamp of rendered images)."""

    def reset(self) -> None:
        """Start a new episode (forgets the EE filter's history)."""
        self._filter.reset()

    def project(self, H_c_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free analytic keypoints ``(2, K, 2)`` and visibility ``(2, K)`` of a needle at
        ``H_c_n``."""
        kp_c = self.keypoints_n @ H_c_n[:3, :3].T + H_c_n[:3, 3]
        uv, vis = self.camera.project_with_visibility(kp_c)  # (K, 2, 2), (K, 2)
        return np.swapaxes(uv, 0, 1), np.swapaxes(vis, 0, 1).copy()

    def sense(self, psms: tuple[Psm, ...], H_c_n: np.ndarray, holder: int,
              rng: np.random.Generator) -> Measurement:
        """The measurement of one frame: arms ``psms`` (true poses, exact joints), the needle at
        ``H_c_n``, held by arm ``holder``."""
        self.frames += 1
        H_true = np.stack([psm.H_c_e for psm in psms])
        H_det = self.noise.ee_pose(H_true, rng)
        if self.ee_filter == "kinematic":
            H_det = self._filter.update(H_det, np.stack([psm.q for psm in psms]))
        if self.keypoints_mode == "rendered":
            assert self.scene is not None
            uv, vis = self.scene.rendered_keypoints(H_c_n, self.keypoint_angles,
                                                    stamp=self.frames)
            uv = self.noise.keypoints(uv, rng)
        elif self.keypoints_mode == "detector":
            assert self.scene is not None and self.detector is not None
            images = self.scene.images(H_c_n, stamp=self.frames)
            self.last_detection = self.detector.detect(images)
            uv, vis = self.last_detection[0], self.last_detection[1]
            uv = self.noise.keypoints(uv, rng)
        else:
            uv, vis = self.project(H_c_n)
            uv = self.noise.keypoints(uv, rng)
        return Measurement(H_det, uv, vis, holder)


def _load_detector(detector: Any) -> Any:
    """The detector of ``keypoints="detector"``: a Detector as it is, else loaded from a
    checkpoint path (``None``: the committed one); one clear error if that is impossible."""
    try:
        from regrasp_env import detector as det
    except ImportError as exc:
        raise ImportError(f"keypoints='detector' needs torch (pip install torch): {exc}"
                          ) from None
    if isinstance(detector, det.Detector):
        return detector
    if detector is not None and not isinstance(detector, (str, os.PathLike)):
        raise ValueError(f"detector must be None, a checkpoint path or a "
                         f"regrasp_env.detector.Detector, got {detector!r}")
    return det.load_detector(detector)
