"""The data's limit: the batch posterior of a static grasp on an adaptive grid of G.

A reference for the trackers, not a tracker: it uses every frame seen so far at once. For a grasp
that does not change, the posterior of the grasp state after frames ``0..t`` is

    p(s | o_0..o_t)  ~  p(s) prod_k L_k(H_c_e,k H_e_n(s)),

with the uniform prior of G (the trackers' initial distribution; uniform in ``s = (alpha, w, u,
v)``, i.e. density ``~ d^2 sin(phi)`` in the physical parameters ``(alpha, d, theta, phi)``) and
the points-to-ellipse likelihood ``L_k`` of frame ``k`` (:mod:`trackers.likelihood`) at the
detected EE pose. No filter that starts from U(G) and sees the same detections can do better on
average than this posterior's mean, so its errors (:func:`reference_errors`) are the row against
which every tracker is reported.

The integral is taken on a grid that refines itself where the posterior is:

* level 0: a regular grid of cell centres in the physical parameters (``grid``, 129,024 cells by
  default: 5.0 deg in alpha, 0.44 mm in d, 6.4 deg in theta, 5.6 deg in phi); each cell carries
  the log-prior of its volume and the sum of the log-likelihoods of the frames so far at its
  centre;
* after every frame, each cell that holds more than ``refine_mass`` of the posterior and is coarser
  than level ``levels`` is split into ``split^4`` children, whose sums over all past frames are
  computed at once (at most ``max_splits`` cells per frame, most probable first). Splits are never
  undone, so a cell refined while the posterior was still broad stays refined when it narrows.
  With the defaults (``split`` 3, ``levels`` 3) the finest cells are 0.19 deg x 0.016 mm x 0.24
  deg x 0.21 deg.

The estimate after frame ``t`` is the posterior mean of the state (what cPFrp outputs; G is
convex) or, with ``estimate="map"``, the most probable cell. :func:`batch_posterior` returns both
for every frame.

Cost: about one likelihood evaluation per level-0 cell and frame (1.3e5 x frames), plus the
refinements; a few seconds for 100 frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from regrasp_env import geometry as geo
from regrasp_env.camera import StereoCamera
from regrasp_env.perception import Measurement
from trackers.likelihood import KeypointTerms, log_likelihood_axes, prepare_keypoints
from trackers.poses import axes_to_matrices, grasp_axes, transform_axes

DEFAULT_GRID = (36, 16, 28, 8)
"""Level-0 cells along ``(alpha, d, theta, phi)``: 129,024 cells."""


@dataclass(frozen=True)
class BatchPosterior:
    """Per-frame batch-posterior estimates (``T`` frames).

    :param mean_states: ``(T, 4)`` posterior mean of ``(alpha, w, u, v)``.
    :param map_states: ``(T, 4)`` state of the most probable cell.
    :param H_e_n_mean: ``(T, 4, 4)`` needle pose relative to the EE of the mean state.
    :param H_e_n_map: ``(T, 4, 4)`` the same for the most probable cell.
    :param n_cells: ``(T,)`` number of leaf cells after each frame.
    """

    mean_states: np.ndarray
    map_states: np.ndarray
    H_e_n_mean: np.ndarray
    H_e_n_map: np.ndarray
    n_cells: np.ndarray


class _Grid:
    """Leaf cells of the adaptive grid: centres, level, log-prior and summed log-likelihood."""

    def __init__(self, box: geo.GraspBox, radius: float, shape: Sequence[int]) -> None:
        self.box, self.radius = box, radius
        self.lo = np.array([box.alpha_min, box.d_min, box.theta_min, box.phi_min])
        self.hi = np.array([box.alpha_max, box.d_max, box.theta_max, box.phi_max])
        self.size0 = (self.hi - self.lo) / np.asarray(shape, dtype=float)
        axes = [self.lo[i] + (np.arange(n) + 0.5) * self.size0[i] for i, n in enumerate(shape)]
        P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 4)
        self.P = np.empty((0, 4))
        self.level = np.empty(0, dtype=int)
        self.log_prior = np.empty(0)
        self.cum = np.empty(0)
        self.F_e = np.empty((3, 4, 0))
        self.append(P, 0, np.zeros(P.shape[0]))

    def cell_size(self, level: int, split: int) -> np.ndarray:
        return self.size0 / float(split) ** level

    def append(self, P: np.ndarray, level: int, cum: np.ndarray,
               F_e: np.ndarray | None = None) -> None:
        # prior mass of a cell ~ density d^2 sin(phi) times its (level-dependent) volume
        log_prior = 2.0 * np.log(P[:, 1]) + np.log(np.sin(P[:, 3]))
        states = geo.params_to_state(P)
        self.P = np.concatenate([self.P, P])
        self.level = np.concatenate([self.level, np.full(P.shape[0], level)])
        self.log_prior = np.concatenate([self.log_prior, log_prior])
        self.cum = np.concatenate([self.cum, cum])
        if F_e is None:
            F_e = grasp_axes(states, self.radius)
        self.F_e = np.concatenate([self.F_e, F_e], axis=2)

    def remove(self, idx: np.ndarray) -> None:
        keep = np.ones(self.P.shape[0], dtype=bool)
        keep[idx] = False
        self.P, self.level = self.P[keep], self.level[keep]
        self.log_prior, self.cum = self.log_prior[keep], self.cum[keep]
        self.F_e = np.ascontiguousarray(self.F_e[:, :, keep])

    def log_mass(self, split: int) -> np.ndarray:
        """Unnormalised log posterior mass of every leaf (volume of its level included)."""
        log_vol = -4.0 * math.log(split) * self.level
        return self.log_prior + log_vol + self.cum

    def children(self, idx: np.ndarray, split: int) -> tuple[np.ndarray, int]:
        """Centres ``(len(idx) * split^4, 4)`` of the children of leaves ``idx`` (one level)."""
        level = int(self.level[idx[0]])
        size = self.cell_size(level, split)
        offs = (np.arange(split) + 0.5) / split - 0.5  # child centres in units of the parent
        grid = np.stack(np.meshgrid(offs, offs, offs, offs, indexing="ij"), -1).reshape(-1, 4)
        P = (self.P[idx][:, None, :] + grid[None] * size).reshape(-1, 4)
        return P, level + 1


def _frame_loglik(F_e: np.ndarray, m: Measurement, obs: KeypointTerms | None,
                  camera: StereoCamera, radius: float, sigma_o: float) -> np.ndarray:
    if obs is None:
        return np.zeros(F_e.shape[-1])
    return log_likelihood_axes(transform_axes(m.H_c_e, F_e), obs, camera, radius, sigma_o)


def batch_posterior(measurements: Sequence[Measurement], sigma_o: float,
                    camera: StereoCamera | None = None,
                    radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                    box: geo.GraspBox = geo.DEFAULT_BOX, grid: Sequence[int] = DEFAULT_GRID,
                    split: int = 3, levels: int = 3, refine_mass: float = 1e-3,
                    max_splits: int = 64) -> BatchPosterior:
    """Batch posterior of a static grasp after each of ``measurements`` (module docstring).

    :param measurements: the frames, in order (the holding EE's detected pose and keypoints).
    :param sigma_o: observation-model std (px); the keypoint noise for the data's limit.
    :param grid: level-0 cells along ``(alpha, d, theta, phi)``.
    :param split: children per dimension when a cell is refined.
    :param levels: finest level of refinement.
    :param refine_mass: refine cells holding more than this share of the posterior.
    :param max_splits: at most this many refinements after a frame (most probable first).
    """
    camera = StereoCamera() if camera is None else camera
    g = _Grid(box, float(radius), grid)
    obs_all = [prepare_keypoints(m.keypoints, m.visible, camera) for m in measurements]
    T = len(measurements)
    mean_states = np.empty((T, 4))
    map_states = np.empty((T, 4))
    n_cells = np.empty(T, dtype=int)
    for t, (m, obs) in enumerate(zip(measurements, obs_all, strict=True)):
        g.cum += _frame_loglik(g.F_e, m, obs, camera, radius, sigma_o)
        budget = max_splits
        for _ in range(levels):  # each pass may refine the children of the previous one
            lm = g.log_mass(split)
            w = np.exp(lm - lm.max())
            w /= w.sum()
            cand = np.flatnonzero((w > refine_mass) & (g.level < levels))
            cand = cand[np.argsort(-w[cand])][:budget]
            if cand.size == 0:
                break
            budget -= cand.size
            blocks = []
            for level in np.unique(g.level[cand]):
                P, child_level = g.children(cand[g.level[cand] == level], split)
                F_e = grasp_axes(geo.params_to_state(P), radius)
                cum = np.zeros(P.shape[0])
                for k in range(t + 1):
                    cum += _frame_loglik(F_e, measurements[k], obs_all[k], camera, radius,
                                         sigma_o)
                blocks.append((P, child_level, cum, F_e))
            g.remove(cand)
            for P, child_level, cum, F_e in blocks:
                g.append(P, child_level, cum, F_e)
        lm = g.log_mass(split)
        w = np.exp(lm - lm.max())
        w /= w.sum()
        states = geo.params_to_state(g.P)
        mean_states[t] = np.clip(w @ states, box.s_min, box.s_max)
        map_states[t] = states[int(np.argmax(lm))]
        n_cells[t] = g.P.shape[0]
    H_mean = axes_to_matrices(grasp_axes(mean_states, radius))
    H_map = axes_to_matrices(grasp_axes(map_states, radius))
    return BatchPosterior(mean_states=mean_states, map_states=map_states, H_e_n_mean=H_mean,
                          H_e_n_map=H_map, n_cells=n_cells)


def reference_errors(measurements: Sequence[Measurement],
                     truth: Sequence[tuple[np.ndarray, np.ndarray]], sigma_o: float,
                     camera: StereoCamera | None = None,
                     radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                     box: geo.GraspBox = geo.DEFAULT_BOX, estimate: str = "mean",
                     **grid_options) -> dict[str, np.ndarray]:
    """Per-frame errors of the batch-posterior estimate (the data's limit) against the truth.

    :param measurements: the recorded frames.
    :param truth: per frame ``(H_c_n_true, H_e_n_true)``, the true needle pose in the camera
        frame and relative to the holding EE.
    :param sigma_o: observation-model std (px): the keypoint noise of the recording.
    :param estimate: ``"mean"`` (posterior mean state) or ``"map"`` (most probable cell).
    :param grid_options: passed to :func:`batch_posterior`.
    :return: arrays ``(T,)`` under the keys of :data:`regrasp_env.perception.ERROR_KEYS`
        (``pos_m``, ``rot_rad``, ``rel_pos_m``, ``rel_rot_rad``); the camera-frame pose is
        ``H_c_e H_e_n`` with the detected EE pose, as the trackers report it.
    """
    if estimate not in ("mean", "map"):
        raise ValueError(f"estimate must be 'mean' or 'map', got {estimate!r}")
    post = batch_posterior(measurements, sigma_o, camera, radius, box, **grid_options)
    H_e_n = post.H_e_n_mean if estimate == "mean" else post.H_e_n_map
    H_c_e = np.stack([m.H_c_e for m in measurements])
    H_c_n = H_c_e @ H_e_n
    truth_c = np.stack([np.asarray(tc, dtype=float) for tc, _ in truth])
    truth_e = np.stack([np.asarray(te, dtype=float) for _, te in truth])
    return {
        "pos_m": np.linalg.norm(H_c_n[:, :3, 3] - truth_c[:, :3, 3], axis=-1),
        "rot_rad": geo.rotation_angle(H_c_n[:, :3, :3], truth_c[:, :3, :3]),
        "rel_pos_m": np.linalg.norm(H_e_n[:, :3, 3] - truth_e[:, :3, 3], axis=-1),
        "rel_rot_rad": geo.rotation_angle(H_e_n[:, :3, :3], truth_e[:, :3, :3]),
    }
