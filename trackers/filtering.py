"""The filter loop shared by every tracker (Algorithm 1 of the paper), as a template class.

:class:`FilterTracker` owns the log-weights ``log_w`` ``(N,)`` and runs, per frame::

    predict (motion model; skipped at reset)
    obs = prepare_keypoints(keypoints, visible)         # None if < 2 usable points
    if obs: log_w <- normalise(log_w + log L(poses))      # likelihood, log-sum-exp
            (recover if max(log_w + log L) < recovery_loglik)
    estimate = output(weights)                            # before resampling
    if resampling filter and N_eff < threshold * N: resample, log_w <- -log N

Subclasses supply the model through five hooks: ``_initialise`` (first frame and recovery),
``_predict``, ``_camera_axes`` (needle poses in the camera frame as ``(3, 4, N)`` axes, see
:mod:`trackers.poses`), ``_apply_resample`` and ``_output``. The estimate is computed from the
weighted set *before* resampling (same expectation as after, lower variance).

Lost: if the best particle's log-likelihood per usable keypoint stays below
``config.lost_loglik_per_point``, or more than ``config.lost_drop`` below its median over the
frames since the last (re)initialisation, for ``config.lost_patience`` consecutive frames (the
needle slipped in the jaws, say), the tracker re-initialises the same way (``info["lost"]``);
the earlier frames of that streak are kept in ``_reinit_frames`` for an initialisation that can
use them (cPFrp with ``init_particles``).

Recovery: if every posterior weight would underflow (``max(log_w + log L)`` below
``config.recovery_loglik``; this includes every particle being behind the camera, whose
log-likelihood is :data:`trackers.likelihood.LOG_LIK_PENALTY`), the tracker re-initialises
(``_initialise(recovery=True)``), weighs the new set with the same frame and flags
``recovered``; if even the new set matches nothing the weights stay uniform (``updated`` False).

Observation std (``config.sigma_o_mode``, :class:`~trackers.config.TrackerConfig`): ``'fixed'``
uses ``sigma_o`` (the paper); ``'keypoint_noise'`` the keypoint noise the tracker is told about
(``keypoint_noise_px``, at least ``sigma_o_min``); ``'auto'`` that when it is told, otherwise
``'online'``; ``'online'`` estimates it from the residuals of
the tracker's own estimate: after every update, the mean square of the estimate's pixel residuals
(tail/tip in u and v, body points' distances to the ellipse) is recorded, and ``sigma_o`` is the
square root of the median of the last ``sigma_o_window`` such values (at least ``sigma_o_min``;
``sigma_o`` until the first one). A converged estimate averages many frames, so its residual is
the keypoint noise plus what the model does not explain (the EE-detection noise, a slip), which is
the std the likelihood should have; early on, while the estimate is poor, it is large, so the first
frames are weighed softly (an annealing the filter sets itself). The lost detector's thresholds
are log-likelihoods, i.e. in units of the ``sigma_o`` in use (``-18`` per point: a 6 sigma_o
residual), so a told 1 px makes it more sensitive to a slip and an estimate inflated by EE noise
less prone to false alarms.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from typing import Any, ClassVar

import numpy as np

from regrasp_env import geometry as geo
from regrasp_env.perception import Measurement, NeedleEstimate
from trackers import kernels
from trackers.base import Tracker
from trackers.config import ParticleFilterConfig
from trackers.feasibility import pose_feasibility, project_states
from trackers.likelihood import (
    LOG_LIK_PENALTY,
    KeypointTerms,
    log_likelihood_axes,
    prepare_keypoints,
)
from trackers.poses import axes_to_matrices, matrices_to_axes, pose_spread
from trackers.resampling import get_resampler, normalize_log_weights, weights_from_log


class FilterTracker(Tracker):
    """Template for the particle and histogram filters (see the module docstring)."""

    resamples: ClassVar[bool] = True

    def __init__(self, config: Any = None, camera: Any = None,
                 radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                 box: geo.GraspBox = geo.DEFAULT_BOX) -> None:
        super().__init__(config, camera=camera, radius=radius, box=box)
        self._rng: np.random.Generator | None = None
        self._resample_threshold = 0.0
        self._log_w = np.zeros(0)
        self._weights: tuple[np.ndarray, float] | None = None
        self._prev_H_c_e = np.eye(4)
        self._last: NeedleEstimate | None = None
        self._sigma_o = float(self.config.sigma_o)
        mode, told = self.config.sigma_o_mode, self.config.keypoint_noise_px
        self._online_sigma_o = mode == "online" or (mode == "auto" and told is None)
        if self.resamples:
            assert isinstance(self.config, ParticleFilterConfig)
            self._resampler = get_resampler(self.config.resampling)
            self._resample_threshold = self.config.resample_threshold

    # ------------------------------------------------------------------ public interface
    @property
    def rng(self) -> np.random.Generator:
        """The generator handed to :meth:`reset` (all of the tracker's randomness)."""
        if self._rng is None:
            raise RuntimeError(f"{type(self).__name__} has no generator before reset")
        return self._rng

    @property
    def log_weights(self) -> np.ndarray:
        """Current normalised log-weights ``(N,)`` (a copy)."""
        return self._log_w.copy()

    @property
    def last_estimate(self) -> NeedleEstimate | None:
        return self._last

    def reset(self, measurement: Measurement, rng: np.random.Generator) -> NeedleEstimate:
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator")
        if not isinstance(measurement, Measurement):
            raise TypeError("measurement must be a regrasp_env.perception.Measurement")
        self._rng = rng
        self._last = None
        self._lost = 0
        self._lost_frames: list[tuple[Measurement, KeypointTerms]] = []
        self._reinit_frames: list[tuple[Measurement, KeypointTerms]] = []
        self._fit_history = _RunningMedian(50)
        self._sigma_o = self._initial_sigma_o()
        self._residuals = _RunningMedian(self.config.sigma_o_window)
        self._prev_H_c_e = measurement.H_c_e
        info: dict[str, Any] = {}
        self._initialise(measurement, recovery=False, info=info)
        self._log_w = self._initial_log_weights()
        return self._step(measurement, predict=False, info=info)

    def update(self, measurement: Measurement) -> NeedleEstimate:
        if self._rng is None:
            raise RuntimeError(f"{type(self).__name__}.update called before reset")
        if not isinstance(measurement, Measurement):
            raise TypeError("measurement must be a regrasp_env.perception.Measurement")
        return self._step(measurement, predict=True, info={})

    # ------------------------------------------------------------------------ the loop
    def _step(self, m: Measurement, predict: bool, info: dict[str, Any]) -> NeedleEstimate:
        if predict:
            self._predict(m, info)
        self._prev_H_c_e = m.H_c_e
        obs = prepare_keypoints(m.keypoints, m.visible, self.camera)
        updated = recovered = False
        self._weights = None
        if obs is not None:
            updated, recovered = self._weigh(m, obs, info)
        if self._weights is not None:  # from the update's normalisation
            w, ess = self._weights
        else:
            w = weights_from_log(self._log_w)
            ess = float(1.0 / np.dot(w, w))
        est = self._output(m, w, ess, updated, recovered, info)
        if obs is not None and self._online_sigma_o:
            self._update_sigma_o(est, obs, info)
        if self.resamples and ess < self._resample_threshold * w.size:
            self._apply_resample(self._resampler(w, self.rng, None))
            self._log_w = np.full(w.size, -math.log(w.size))
        self._last = est
        return est

    def _loglik(self, m: Measurement, obs: KeypointTerms) -> np.ndarray:
        return log_likelihood_axes(self._camera_axes(m), obs, self.camera, self.radius,
                                   self._sigma_o, self.config.outlier_fraction)

    # ------------------------------------------------------------------- observation std
    @property
    def sigma_o(self) -> float:
        """The observation-model std (px) in use (see ``config.sigma_o_mode``)."""
        return self._sigma_o

    def _initial_sigma_o(self) -> float:
        cfg = self.config
        if cfg.sigma_o_mode in ("keypoint_noise", "auto") and cfg.keypoint_noise_px is not None:
            return max(float(cfg.keypoint_noise_px), cfg.sigma_o_min)
        return float(cfg.sigma_o)

    def _update_sigma_o(self, est: NeedleEstimate, obs: KeypointTerms,
                        info: dict[str, Any]) -> None:
        """Online ``sigma_o``: the median over recent frames of the mean square residual (px^2)
        of the estimate's pose (module docstring)."""
        H = est.camera_pose(self._prev_H_c_e)
        ll = float(log_likelihood_axes(matrices_to_axes(H), obs, self.camera, self.radius,
                                       self._sigma_o)[0])
        n_residuals = 2 * len(obs.ends) + sum(obs.n_body)
        if ll <= LOG_LIK_PENALTY or n_residuals == 0:
            return
        self._residuals.push(-2.0 * self._sigma_o * self._sigma_o * ll / n_residuals)
        self._sigma_o = max(math.sqrt(self._residuals.median()), self.config.sigma_o_min)
        info["sigma_o"] = self._sigma_o

    def _initial_log_weights(self) -> np.ndarray:
        """Log-weights of a freshly initialised set (uniform; a subclass whose initial set is
        already drawn from the first frame's posterior cancels that frame's likelihood)."""
        return np.full(self._size(), -math.log(self._size()))

    def _weigh(self, m: Measurement, obs: KeypointTerms,
               info: dict[str, Any]) -> tuple[bool, bool]:
        ll = self._loglik(m, obs)
        compiled = kernels.ENABLED and ll.dtype == np.float64 and self._log_w.shape == ll.shape
        if compiled:
            post, ll_max, post_max = kernels.add_log_weights(self._log_w, ll)
        else:
            post = self._log_w + ll
            ll_max = float(ll.max())
        recovered = False
        # lost: even the best particle explains the detections badly for several frames (e.g.
        # the needle slipped in the jaws to a grasp far from every particle)
        cfg = self.config
        best = ll_max / max(obs.n_points, 1)
        history = self._fit_history
        typical = history.median() if len(history) >= 5 else 0.0
        lost_now = cfg.lost_patience > 0 and (
            best < cfg.lost_loglik_per_point
            or (len(history) >= 5 and best < min(typical - cfg.lost_drop, -2.0)))
        if lost_now:
            self._lost += 1
            self._lost_frames.append((m, obs))
        else:
            self._lost = 0
            self._lost_frames.clear()
            history.push(best)
        if self._lost >= max(cfg.lost_patience, 1):
            info["lost"] = True
            self._lost = 0
            history.clear()
            # the earlier frames of the streak, for a re-initialisation that can use them
            self._reinit_frames = self._lost_frames[:-1]
            self._lost_frames = []
            post = np.full_like(post, -np.inf)  # re-initialise below
            post_max = -np.inf
        if not compiled:
            post_max = float(post.max())
        if not post_max >= self.config.recovery_loglik:
            recovered = True
            self._initialise(m, recovery=True, info=info)
            self._reinit_frames = []
            self._log_w = self._initial_log_weights()
            post = self._log_w + self._loglik(m, obs)
            if not post.max() >= self.config.recovery_loglik:
                return False, True
        if kernels.ENABLED:
            self._log_w, w, ess = kernels.normalize_weights(post, post_max if compiled and
                                                            not recovered else None)
            self._weights = (w, ess)
        else:
            self._log_w, _ = normalize_log_weights(post)
        return True, recovered

    # --------------------------------------------------------------------------- hooks
    def _size(self) -> int:
        return self.n_particles

    def _initialise(self, m: Measurement, recovery: bool, info: dict[str, Any]) -> None:
        raise NotImplementedError

    def _predict(self, m: Measurement, info: dict[str, Any]) -> None:
        raise NotImplementedError

    def _camera_axes(self, m: Measurement) -> np.ndarray:
        raise NotImplementedError

    def _apply_resample(self, idx: np.ndarray) -> None:
        raise NotImplementedError

    def _output(self, m: Measurement, w: np.ndarray, ess: float, updated: bool,
                recovered: bool, info: dict[str, Any]) -> NeedleEstimate:
        raise NotImplementedError

    # ------------------------------------------------------------------ output helpers
    def _state_unit(self, state: np.ndarray | None) -> np.ndarray | None:
        if state is None:
            return None
        return np.clip(self.box.normalize(state), 0.0, 1.0)

    def _estimate_from_relative(self, m: Measurement, H_e_n: np.ndarray, F_rel: np.ndarray,
                                w: np.ndarray, ess: float, updated: bool, recovered: bool,
                                info: dict[str, Any], state: np.ndarray | None = None,
                                state_std: np.ndarray | None = None,
                                spread: tuple[float, float] | None = None) -> NeedleEstimate:
        """NeedleEstimate from the output pose relative to the EE and the particles' relative poses
        ``F_rel`` (any frame rigidly attached to the EE gives the same spread).

        With ``state`` given (reparameterised trackers) the pose is a contact grasp by
        construction and ``feasible`` is ``state in G``; otherwise the pose is projected and
        tested with :func:`trackers.feasibility.grasp_feasibility`. ``state_std`` (normalised box
        units) is passed through; so is ``spread`` ``(pos_std, rot_std)`` if already computed.
        """
        pos_std, rot_std = (pose_spread(F_rel, w, H_e_n[:3, :3], H_e_n[:3, 3]) if spread is None
                            else spread)
        if state is not None:
            feasible = bool(self.box.contains(state))
        else:
            fz = pose_feasibility(geo.invert_transform(H_e_n), self.radius, self.box,
                                  self.config.feasible_pos_tol, self.config.feasible_rot_tol)
            state = fz.states[0] if fz.defined[0] else None
            feasible = bool(fz.feasible[0])
            info["pos_residual_m"] = float(fz.pos_err[0])
            info["rot_residual_rad"] = float(fz.rot_err[0])
        return self._estimate(m, H_e_n, w, ess, updated, recovered, info, state=state,
                              state_unit=self._state_unit(state), feasible=feasible,
                              pos_std=float(pos_std), rot_std=float(rot_std),
                              state_std=state_std)

    def _estimate(self, m: Measurement, H_e_n: np.ndarray, w: np.ndarray, ess: float,
                  updated: bool, recovered: bool, info: dict[str, Any], *,
                  state: np.ndarray | None, state_unit: np.ndarray | None, feasible: bool,
                  pos_std: float, rot_std: float, state_std: np.ndarray | None = None,
                  H_c_n: np.ndarray | None = None) -> NeedleEstimate:
        """The frame's :class:`NeedleEstimate` from its parts (``H_c_n``: ``H_c_e @ H_e_n``
        unless given)."""
        return NeedleEstimate(H_e_n=H_e_n, H_c_n=m.H_c_e @ H_e_n if H_c_n is None else H_c_n,
                              state=state, state_unit=state_unit, feasible=feasible,
                              pos_std=pos_std, rot_std=rot_std, state_std=state_std, ess=ess,
                              n_particles=int(w.size), updated=updated, recovered=recovered,
                              info=info)


def projected_state_std(F_rel: np.ndarray, w: np.ndarray, box: geo.GraspBox) -> np.ndarray:
    """Weighted std ``(4,)`` (normalised box units) of the grasp projections of relative poses
    ``F_rel`` (``H_e_n`` axes); poses without a projection are left out."""
    states, defined = project_states(geo.invert_transform(axes_to_matrices(F_rel)), box)
    if not defined.any():
        return np.zeros(4)
    wd = w[defined] / max(w[defined].sum(), 1e-300)
    return weighted_state_mean(states[defined], wd, box)[1]


def weighted_state_mean(S: np.ndarray, w: np.ndarray,
                        box: geo.GraspBox) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean ``(4,)`` of states ``S`` ``(N, 4)`` and its std ``(4,)`` in box units."""
    mean = w @ S
    var = w @ (S * S) - mean * mean  # raw moments: one pass, fine in float64 at these scales
    std = np.sqrt(np.maximum(var, 0.0)) / box.s_range
    return np.clip(mean, box.s_min, box.s_max), std


class _RunningMedian:
    """The median of the last ``size`` pushed values, kept sorted as they arrive (no sort, no
    ``np.median`` per frame; the same value as ``np.median`` of the window)."""

    def __init__(self, size: int) -> None:
        self.size = int(size)
        self._fifo: deque[float] = deque()
        self._sorted: list[float] = []

    def __len__(self) -> int:
        return len(self._fifo)

    def push(self, value: float) -> None:
        value = float(value)
        self._fifo.append(value)
        bisect.insort(self._sorted, value)
        if len(self._fifo) > self.size:
            old = self._fifo.popleft()
            del self._sorted[bisect.bisect_left(self._sorted, old)]

    def clear(self) -> None:
        self._fifo.clear()
        self._sorted.clear()

    def median(self) -> float:
        s, n = self._sorted, len(self._sorted)
        if n == 0:
            raise ValueError("median of an empty window")
        return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2.0
