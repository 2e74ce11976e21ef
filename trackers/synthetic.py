"""Synthetic tracking sequences built from the foundation modules only (tests and benchmarks).

A needle is held at a fixed grasp ``s`` by an EE that moves along a smooth trajectory about
``distance`` in front of the stereo camera:

* the needle starts at ``(x0, y0, distance)`` facing the camera (its normal ``z_n`` within
  ``tilt`` rad of ``-z_c``, random in-plane angle), the EE pose follows from the grasp,
  ``H_c_e = H_c_n state_to_pose(s)``;
* frame ``k`` moves the needle-EE pair rigidly: a Lissajous translation of amplitude
  ``amplitude`` (m) and a rotation about the needle centre of up to ``rot_amplitude`` rad;
* keypoints: ``Needle(radius).keypoints(K)`` through the true camera-frame pose, projected by the
  :class:`~regrasp_env.camera.StereoCamera`, plus the :class:`~regrasp_env.noise.NoiseModel`'s
  pixel noise; the EE detection gets the noise model's EE noise.

Everything is drawn from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from regrasp_env import geometry as geo
from regrasp_env.camera import DEFAULT_WORKING_DISTANCE, StereoCamera
from regrasp_env.noise import NoiseModel
from regrasp_env.perception import Measurement


@dataclass(frozen=True)
class SyntheticSequence:
    """Measurements and ground truth of a synthetic run (``T`` frames)."""

    measurements: list[Measurement]
    state: np.ndarray  # (4,) true grasp state
    H_c_e: np.ndarray  # (T, 4, 4) true EE poses
    H_c_n: np.ndarray  # (T, 4, 4) true needle poses
    H_e_n: np.ndarray  # (4, 4) true needle pose relative to the EE

    def __len__(self) -> int:
        return len(self.measurements)


def observe(H_c_n: np.ndarray, camera: StereoCamera, radius: float, n_keypoints: int,
            noise: NoiseModel, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Noisy stereo keypoints ``(2, K, 2)`` and visibility ``(2, K)`` of a needle pose."""
    pts = geo.Needle(radius).keypoints(n_keypoints) @ H_c_n[:3, :3].T + H_c_n[:3, 3]
    uv, vis = camera.project_with_visibility(pts)  # (K, 2, 2), (K, 2)
    kp = np.transpose(uv, (1, 0, 2))
    return noise.keypoints(kp, rng), vis.T.copy()


def make_sequence(rng: np.random.Generator, n_steps: int = 40, state: np.ndarray | None = None,
                  noise: NoiseModel | None = None, camera: StereoCamera | None = None,
                  radius: float = geo.DEFAULT_NEEDLE_RADIUS, box: geo.GraspBox = geo.DEFAULT_BOX,
                  distance: float = DEFAULT_WORKING_DISTANCE, amplitude: float = 0.01,
                  rot_amplitude: float = 0.3, tilt: float = 0.5,
                  n_keypoints: int = 5) -> SyntheticSequence:
    """A synthetic sequence (module docstring). ``state`` defaults to a uniform draw in G."""
    camera = StereoCamera() if camera is None else camera
    noise = NoiseModel(keypoint_px=1.0) if noise is None else noise
    s = box.sample(rng) if state is None else np.asarray(state, dtype=float)
    H_n_e = geo.state_to_pose(s, radius)
    tilt_vec = np.append(rng.normal(0.0, 1.0, 2), 0.0)
    tilt_vec *= rng.uniform(0.0, tilt) / max(float(np.linalg.norm(tilt_vec)), 1e-12)
    R0 = (Rotation.from_rotvec([np.pi, 0.0, 0.0]) * Rotation.from_rotvec(tilt_vec)
          * Rotation.from_rotvec([0.0, 0.0, rng.uniform(0.0, 2 * np.pi)])).as_matrix()
    c0 = np.array([rng.uniform(-0.005, 0.005), rng.uniform(-0.005, 0.005), distance])
    phase = rng.uniform(0.0, 2 * np.pi, 3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.arange(n_steps) / max(n_steps - 1, 1)
    H_c_n = np.zeros((n_steps, 4, 4))
    H_c_n[:, 3, 3] = 1.0
    H_c_n[:, :3, 3] = c0 + amplitude * np.sin(2 * np.pi * np.outer(k, [1.0, 1.5, 0.5]) + phase)
    H_c_n[:, :3, :3] = Rotation.from_rotvec(
        np.outer(rot_amplitude * np.sin(np.pi * k), axis)).as_matrix() @ R0
    H_c_e = H_c_n @ H_n_e
    measurements = []
    for i in range(n_steps):
        kp, vis = observe(H_c_n[i], camera, radius, n_keypoints, noise, rng)
        measurements.append(Measurement(ee_poses=noise.ee_pose(H_c_e[i], rng), keypoints=kp,
                                        visible=vis))
    return SyntheticSequence(measurements=measurements, state=s, H_c_e=H_c_e, H_c_n=H_c_n,
                             H_e_n=geo.invert_transform(H_n_e))


def run_tracker(tracker, sequence: SyntheticSequence, rng: np.random.Generator) -> list:
    """Run a tracker over a sequence; returns the list of estimates."""
    out = [tracker.reset(sequence.measurements[0], rng)]
    for m in sequence.measurements[1:]:
        out.append(tracker.update(m))
    return out


def tracking_errors(estimates: list, sequence: SyntheticSequence) -> dict[str, np.ndarray]:
    """Per-frame errors (paper Eq. (20)): camera-frame position (m) and rotation (rad), and the
    relative-pose position (m) and rotation (rad) errors w.r.t. the true ``H_e_n``."""
    H_c = np.stack([e.H_c_n for e in estimates])
    H_e = np.stack([e.H_e_n for e in estimates])
    n = len(estimates)
    truth_c = sequence.H_c_n[:n]
    return {
        "pos": np.linalg.norm(H_c[:, :3, 3] - truth_c[:, :3, 3], axis=-1),
        "rot": geo.rotation_angle(H_c[:, :3, :3], truth_c[:, :3, :3]),
        "rel_pos": np.linalg.norm(H_e[:, :3, 3] - sequence.H_e_n[:3, 3], axis=-1),
        "rel_rot": geo.rotation_angle(H_e[:, :3, :3], sequence.H_e_n[:3, :3]),
    }
