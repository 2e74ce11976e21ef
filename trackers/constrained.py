"""The paper's reparameterised constrained trackers: cPFrp and cHFrp (Algorithm 1).

State space
    ``s = (alpha, w, u, v)`` (paper Eq. (5)): the grasped needle point ``alpha`` and the jaw
    pivot's spherical coordinates around it, ``w = d^3``, ``u = theta / 2pi``,
    ``v = (cos phi + 1) / 2``. The feasible set G (:class:`regrasp_env.geometry.GraspBox`) is a
    box, so uniform sampling is trivial (paper Eqs. (15)-(19)), clipping keeps particles feasible
    and weighted means of states are feasible (G is convex; Algorithm 1, line "Return Mean").

Observation
    A state is turned into the camera-frame needle pose through the *detected* EE pose,
    ``H_c_n = H_c_e H_e_n(s)`` with ``H_e_n(s) = state_to_pose(s)^-1`` (``alpha wuv 2 pose`` in
    Algorithm 1; fused as :func:`trackers.poses.grasp_axes`), and weighed with the
    points-to-ellipse likelihood (:mod:`trackers.likelihood`).

cPFrp (particle filter)
    init ``s_i ~ U(G)``; predict ``s_i <- clip(s_i + N(0, diag(motion_std^2)), G)`` (the paper's
    zero-action Gaussian motion model, clipped to stay in G); update the log-weights; stratified
    resampling when ``N_eff < resample_threshold * N``; output ``s = sum_i w_i s_i``.
    Recovery: re-draw the particles from ``U(G)``.

cPFrp options (``trackers.config.CPFrpConfig``; defaults = the paper; ``cpfrp_tuned.yaml``)
    The paper's filter keeps a static grasp's posterior poorly: every particle gets motion noise
    every frame, so it keeps forgetting what earlier frames taught it (halving the noise starves
    the set instead); a fixed step in ``w = d^3`` or ``v = (cos phi + 1)/2`` is a large step in
    ``d`` at 2 mm and a tiny one at 9 mm (and in ``phi`` at 15 vs 60 deg); clipping piles
    particles on the faces of G; and 2000 uniform particles often find a wrong mode of the
    first frame's likelihood, from which a whole trial never escapes.

    * ``move='resample_move'``: the prediction adds no noise (the grasp does not change); after a
      resampling, each ancestor's first copy stays where it is and its other copies are jittered
      by ``N(0, (move_scale * std)^2)`` per parameter, with ``std`` the resampled set's std (at
      least ``move_min_std`` of the range): a resample-move step whose kernel shrinks with the
      posterior, so the set neither forgets nor collapses.
    * ``noise_space='physical'``: noise (motion or jitter) on ``(alpha, d, theta, phi)`` and
      mapped back to the state (``motion_std_params`` for the Gaussian move).
    * ``boundary='reflect'``: a noisy value that leaves ``[lo, hi]`` is folded back into it (a
      reflected random walk keeps the uniform density uniform; clipping puts mass on the faces).
    * ``reseed_fraction``: that share of the particles (drawn at random every frame) are replaced
      by draws from U(G) and keep their weights: sampling from the motion model "stay, or slip
      anywhere in G with probability reseed_fraction", so a better mode found by a fresh particle
      takes the weight over (slips, wrong modes).
    * ``init_particles``: at (re-)initialisation, that many states are drawn from U(G), weighed
      with the frame (after a lost detection, also with the earlier frames of the streak that
      triggered it: the slipped grasp has been seen ``lost_patience`` times) and resampled
      (stratified) down to ``n_particles`` (then moved as after any resampling); their
      log-weights cancel the current frame's likelihood, which the filter loop then applies, so
      that frame counts once.

cHFrp (histogram filter)
    ``N`` fixed states ``s_i ~ U(G)`` drawn at reset; predict ``w <- T w`` with the column-
    stochastic Gaussian kernel ``T_ij ~ exp(-|u_i - u_j|^2 / (2 kernel_std^2))`` between the
    fixed states in normalised box units ``u = (s - s_min) / (s_max - s_min)``, truncated at
    ``kernel_cutoff`` stds and stored as a sparse matrix (a KD-tree finds the pairs); update and
    output as cPFrp; no resampling (the states never move). Recovery: uniform weights.

Shapes: states ``(N, 4)``; EE-frame and camera-frame poses ``(3, 4, N)`` axes.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from regrasp_env import geometry as geo
from regrasp_env.perception import Measurement, NeedleEstimate
from trackers import kernels
from trackers.config import CHFrpConfig, CPFrpConfig
from trackers.filtering import FilterTracker, weighted_state_mean
from trackers.likelihood import (
    KeypointTerms,
    ee_noise_jacobian,
    log_likelihood_ee_noise,
    log_likelihood_relative,
    log_likelihood_robust,
    prepare_keypoints,
)
from trackers.poses import axes_to_matrices, grasp_axes, transform_axes
from trackers.registry import register_tracker
from trackers.resampling import normalize_log_weights, weights_from_log


class _ReparameterisedTracker(FilterTracker):
    """Shared parts of cPFrp and cHFrp: states ``_S`` and their EE-frame poses ``_F_e``."""

    weighs_ee_noise = True

    _S: np.ndarray
    _axes_fresh: bool = False

    def _camera_axes(self, m: Measurement) -> np.ndarray:
        self._refresh_ee_axes()
        return transform_axes(m.H_c_e, self._F_e, out=self._F_c)

    def _loglik(self, m: Measurement, obs: KeypointTerms) -> np.ndarray:
        self._refresh_ee_axes()
        cfg = self.config
        if cfg.ee_pos_noise_m > 0.0 or cfg.ee_rot_noise_rad > 0.0:
            JP = ee_noise_jacobian(m.H_c_e, self._linearisation_pose(m, obs), obs, self.camera,
                                   self.radius, cfg.ee_pos_noise_m, cfg.ee_rot_noise_rad)
            per_m = self.camera.focal_px / max(float(m.H_c_e[2, 3]), self.camera.near)  # px/m
            floor = cfg.ee_noise_floor * (per_m * cfg.ee_pos_noise_m) ** 2 / (per_m * self.radius)
            if cfg.outlier_fraction > 0.0:
                return log_likelihood_robust(transform_axes(m.H_c_e, self._F_e), obs,
                                             self.camera, self.radius, max(self._sigma_o, floor),
                                             cfg.outlier_fraction, JP)
            return log_likelihood_ee_noise(self._F_e, m.H_c_e, obs, self.camera, self.radius,
                                           max(self._sigma_o, floor), JP)
        return log_likelihood_relative(self._F_e, m.H_c_e, obs, self.camera, self.radius,
                                       self._sigma_o, cfg.outlier_fraction)

    def _linearisation_pose(self, m: Measurement, obs: KeypointTerms) -> np.ndarray:
        """``H_e_n`` at which the EE-noise model is linearised: the last estimate, or right after
        a (re-)initialisation the best state under the plain likelihood."""
        if self._H_lin is None:
            ll = log_likelihood_relative(self._F_e, m.H_c_e, obs, self.camera, self.radius,
                                         self._sigma_o, self.config.outlier_fraction)
            self._H_lin = axes_to_matrices(self._F_e[:, :, [int(np.argmax(ll))]])[0]
        return self._H_lin

    def _refresh_ee_axes(self) -> None:
        if not self._axes_fresh:
            grasp_axes(self._S, self.radius, out=self._F_e)
            self._axes_fresh = True

    _H_lin: np.ndarray | None = None

    def _allocate(self) -> None:
        self._H_lin = None  # a new set: linearise the EE-noise model afresh
        self._s_range = self.box.s_range
        n = self._S.shape[0]
        self._F_e = np.empty((3, 4, n))
        self._F_c = np.empty((3, 4, n))
        self._axes_fresh = False

    def _output(self, m: Measurement, w: np.ndarray, ess: float, updated: bool,
                recovered: bool, info: dict[str, Any]) -> NeedleEstimate:
        self._refresh_ee_axes()
        if kernels.ENABLED and self._F_e.flags.c_contiguous:
            box = self.box
            state, state_std, unit, H_e_n, pos_std, rot_std, finite = \
                kernels.reparam_output_kernel(self._S, w, self._F_e, box.s_min, box.s_max,
                                              self._s_range, self.radius)
            self._H_lin = H_e_n
            return self._estimate(m, H_e_n, w, ess, updated, recovered, info, state=state,
                                  state_unit=unit, feasible=finite, pos_std=pos_std,
                                  rot_std=rot_std, state_std=state_std)
        state, state_std = weighted_state_mean(self._S, w, self.box)
        H_e_n = axes_to_matrices(grasp_axes(state[None], self.radius))[0]  # state_to_pose^-1
        self._H_lin = H_e_n
        return self._estimate_from_relative(m, H_e_n, self._F_e, w, ess, updated, recovered,
                                            info, state=state, state_std=state_std)

    @property
    def states(self) -> np.ndarray:
        """Current particle / grid states ``(N, 4)`` (a copy)."""
        return self._S.copy()


@register_tracker
class CPFrp(_ReparameterisedTracker):
    """cPFrp: the paper's particle filter over ``(alpha, w, u, v)`` (module docstring)."""

    name: ClassVar[str] = "cpfrp"
    config_class = CPFrpConfig
    config: CPFrpConfig

    def __init__(self, config: Any = None, camera: Any = None,
                 radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                 box: geo.GraspBox = geo.DEFAULT_BOX) -> None:
        super().__init__(config, camera=camera, radius=radius, box=box)
        self._std = np.asarray(self.config.motion_std, dtype=float)
        self._std_params = np.asarray(self.config.motion_std_params, dtype=float)

    def _initialise(self, m: Measurement, recovery: bool, info: dict[str, Any]) -> None:
        cfg = self.config
        n = self.n_particles
        self._init_log_w: np.ndarray | None = None
        if cfg.init_particles > n:
            self._S = self.box.sample(self.rng, cfg.init_particles)
            self._allocate()
            obs = prepare_keypoints(m.keypoints, m.visible, self.camera)
            if obs is not None:
                ll = self._loglik(m, obs)
                # after a lost detection, the frames that triggered it show the new grasp too
                for m_k, obs_k in self._reinit_frames if recovery else ():
                    ll = ll + self._loglik(m_k, obs_k)
                info["init_frames"] = 1 + (len(self._reinit_frames) if recovery else 0)
                idx = self._resampler(weights_from_log(ll), self.rng, n)
                self._move_after_resample(idx)
                self._allocate()
                self._init_log_w = -self._loglik(m, obs)  # the loop applies this frame again
            else:
                self._S = self._S[:n]
                self._allocate()
            info["init_particles"] = int(cfg.init_particles)
        else:
            self._S = self.box.sample(self.rng, n)
            self._allocate()
        self._noise = np.empty_like(self._S)

    def _initial_log_weights(self) -> np.ndarray:
        if self._init_log_w is None:
            return super()._initial_log_weights()
        log_w, _ = normalize_log_weights(self._init_log_w)
        return log_w

    def _predict(self, m: Measurement, info: dict[str, Any]) -> None:
        cfg = self.config
        if cfg.move == "gaussian":
            if cfg.noise_space == "state" and cfg.boundary == "clip":  # the paper's model
                S, noise = self._S, self._noise
                if kernels.ENABLED and S.flags.c_contiguous:
                    kernels.gaussian_move_and_clip(self.rng, S, self._std, self.box.s_min,
                                                   self.box.s_max)
                else:
                    self.rng.standard_normal(out=noise)
                    noise *= self._std
                    S += noise
                    np.minimum(np.maximum(S, self.box.s_min, out=S), self.box.s_max, out=S)
            else:
                self._S = self._perturb(self._S, self._std if cfg.noise_space == "state"
                                        else self._std_params)
            self._axes_fresh = False
        if cfg.reseed_fraction > 0.0:
            n = self._S.shape[0]
            k = int(self.rng.binomial(n, cfg.reseed_fraction))
            if k:
                idx = self.rng.integers(0, n, size=k)
                self._S[idx] = self.box.sample(self.rng, k)
                self._axes_fresh = False
                info["reseeded"] = k

    def _perturb(self, S: np.ndarray, std: np.ndarray) -> np.ndarray:
        """``S`` plus Gaussian noise of std ``std`` per parameter, in ``config.noise_space``,
        kept in G by ``config.boundary``."""
        box = self.box
        noise = self.rng.standard_normal(S.shape) * std
        if self.config.noise_space == "state":
            return keep_in_box(S + noise, box.s_min, box.s_max, self.config.boundary)
        lo, hi = _param_bounds(box)
        P = keep_in_box(geo.state_to_params(S) + noise, lo, hi, self.config.boundary)
        return np.clip(geo.params_to_state(P), box.s_min, box.s_max)  # rounding only

    def _apply_resample(self, idx: np.ndarray) -> None:
        if self.config.move == "resample_move":
            self._move_after_resample(idx)
        else:
            self._S = np.take(self._S, idx, axis=0)  # = self._S[idx], without fancy indexing
        self._axes_fresh = False  # the next prediction recomputes the poses anyway

    def _move_after_resample(self, idx: np.ndarray) -> None:
        """Resample to ``idx`` and jitter the duplicates (``move='resample_move'``)."""
        cfg = self.config
        S = self._S[idx]
        dup = duplicates(idx)
        k = int(dup.sum())
        if k:
            if cfg.noise_space == "state":
                X, lo, hi = S, self.box.s_min, self.box.s_max
            else:
                lo, hi = _param_bounds(self.box)
                X = geo.state_to_params(S)
            std = np.maximum(cfg.move_scale * X.std(axis=0), cfg.move_min_std * (hi - lo))
            moved = self._perturb(S[dup], std)
            S[dup] = moved
        self._S = S
        self._axes_fresh = False


def _param_bounds(box: geo.GraspBox) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of G in the physical parameters ``(alpha, d, theta, phi)``."""
    return (np.array([box.alpha_min, box.d_min, box.theta_min, box.phi_min]),
            np.array([box.alpha_max, box.d_max, box.theta_max, box.phi_max]))


def keep_in_box(X: np.ndarray, lo: np.ndarray, hi: np.ndarray, boundary: str) -> np.ndarray:
    """``X`` ``(N, D)`` brought into ``[lo, hi]`` by clipping or by reflection at the faces
    (repeated folding, so any overshoot lands inside)."""
    if boundary == "clip":
        return np.minimum(np.maximum(X, lo), hi)
    span = hi - lo
    y = np.mod(X - lo, 2.0 * span)
    return lo + np.where(y > span, 2.0 * span - y, y)


def duplicates(idx: np.ndarray) -> np.ndarray:
    """Mask ``(n,)`` of the resampled positions that repeat an ancestor already taken (every
    copy after the first, in order of position)."""
    dup = np.ones(idx.size, dtype=bool)
    dup[np.unique(idx, return_index=True)[1]] = False
    return dup


@register_tracker
class CHFrp(_ReparameterisedTracker):
    """cHFrp: histogram filter over fixed states drawn uniformly in G (module docstring)."""

    name: ClassVar[str] = "chfrp"
    config_class = CHFrpConfig
    config: CHFrpConfig
    resamples: ClassVar[bool] = False

    def _initialise(self, m: Measurement, recovery: bool, info: dict[str, Any]) -> None:
        if recovery:
            return  # the grid stays; the template resets the weights to uniform
        self._S = self.box.sample(self.rng, self.n_particles)
        self._allocate()
        self._refresh_ee_axes()
        self._T = gaussian_kernel_matrix(self.box.normalize(self._S) / self.config.kernel_std,
                                         self.config.kernel_cutoff)
        info["kernel_nnz"] = int(self._T.nnz)

    def _predict(self, m: Measurement, info: dict[str, Any]) -> None:
        self._log_w = kernel_predict(self._T, self._log_w)

    def _apply_resample(self, idx: np.ndarray) -> None:  # pragma: no cover - never resamples
        raise RuntimeError("histogram filters do not resample")

    @property
    def transition_matrix(self) -> sparse.csr_matrix:
        """Column-stochastic sparse transition kernel ``T`` ``(N, N)``."""
        return self._T


def gaussian_kernel_matrix(X: np.ndarray, cutoff: float) -> sparse.csr_matrix:
    """Column-stochastic truncated Gaussian kernel between the rows of ``X`` ``(N, D)``.

    ``X`` is already scaled by the kernel std, so ``K_ij = exp(-|x_i - x_j|^2 / 2)`` for
    ``|x_i - x_j| <= cutoff`` (the diagonal always included), columns normalised so that
    ``T @ w`` conserves total weight.
    """
    n = X.shape[0]
    pairs = cKDTree(X).query_pairs(cutoff, output_type="ndarray")
    diff = X[pairs[:, 0]] - X[pairs[:, 1]]
    k = np.exp(-0.5 * np.einsum("ij,ij->i", diff, diff))
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    vals = np.concatenate([k, k, np.ones(n)])
    K = sparse.csr_matrix((vals, (rows, cols)), shape=(n, n))
    col_sum = np.asarray(K.sum(axis=0)).ravel()
    return sparse.csr_matrix(K @ sparse.diags(1.0 / col_sum))


def kernel_predict(T: sparse.csr_matrix, log_w: np.ndarray) -> np.ndarray:
    """Histogram-filter prediction in the log domain: ``log(T @ exp(log_w))``."""
    mx = log_w.max()
    if not np.isfinite(mx):
        return np.full(log_w.shape, -np.log(log_w.size))
    p = T @ np.exp(log_w - mx)
    with np.errstate(divide="ignore"):
        return np.log(p) + mx
