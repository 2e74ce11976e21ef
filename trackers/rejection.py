"""Constrained pose-state trackers by rejection sampling: cPFrj and cHFrj (paper Sec. III-A).

These are the paper's ablations: they keep the 6-D pose state of the PF and enforce the grasp
constraint by *rejecting* infeasible poses (:mod:`trackers.feasibility`: projection into G and
contact within ``feasible_pos_tol`` / ``feasible_rot_tol``), instead of reparameterising. The
feasible set of 6-D poses is a thin tube around a 4-D manifold, so most proposals are rejected;
this is what makes them slow (the paper: 3.6 s per frame for cPFrj) and their sample sets uneven.

cPFrj (Lang et al. 2007 style constrained PF)
    State, motion, likelihood, resampling and output as :class:`trackers.pf.PF`. After the
    noise-free motion (the detected EE motion, which keeps every particle's pose relative to the
    current detected EE, hence its feasibility), each particle draws motion noise; the infeasible
    ones redraw it, in vectorised rounds over the still-infeasible subset, up to ``max_rounds``;
    those still infeasible keep their noise-free prediction. ``info`` reports ``proposals``
    (noise draws this frame), ``rejection_rounds`` and ``kept_previous``.

    Initialisation (and recovery) proposal: the PF initialisation distribution (``init_*`` spreads
    around the stereo reconstruction, or around the last estimate when recovering), mixed 50/50
    with the same spreads around the box-centre grasp on the detected EE; ``n_particles``
    proposals per round, up to ``init_rounds`` rounds. If fewer than ``N`` are accepted the
    accepted ones are duplicated (uniformly at random); if none is, the particles fall back to
    exact grasps drawn uniformly in G (``info['init']`` says so).

cHFrj (Boyko et al. 2021 style constrained HF)
    States: feasible needle poses *relative to the EE* (``H_e_n``), pre-collected once per
    ``(config, radius, box)`` by rejection sampling (:func:`collect_feasible_poses`, cached) from
    the proposal documented on :class:`trackers.config.CHFrjConfig` (Gaussian pose noise around
    the box-centre grasp), with its own generator seeded by ``collection_seed`` so that the grid
    is a deterministic part of the model. Predict: column-stochastic Gaussian kernel in pose space,
    ``exp(-|dt|^2 / (2 kernel_pos_std^2) - |dR|_F^2 / (4 kernel_rot_std^2))`` (chordal distance,
    ``|dR|_F ~ sqrt(2) angle``), truncated at ``kernel_cutoff``. Update: likelihood of
    ``H_c_e H_e_n``. Output: weighted mean relative pose (chordal mean rotation); like cPFrj's it
    need not be feasible, the estimate reports whether it is.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from scipy import sparse

from regrasp_env import geometry as geo
from trackers.base import Estimate, Measurement, register_tracker
from trackers.config import CHFrjConfig, CPFrjConfig
from trackers.constrained import gaussian_kernel_matrix, kernel_predict
from trackers.feasibility import grasp_feasibility, project_states
from trackers.filtering import FilterTracker, projected_state_std, weighted_state_mean
from trackers.pf import PF, box_centre_grasp, perturb_poses, sample_poses_around
from trackers.poses import axes_to_matrices, grasp_axes, transform_axes, weighted_mean_pose


def feasible_mask(F_c: np.ndarray, H_c_e: np.ndarray, radius: float, box: geo.GraspBox,
                  pos_tol: float, rot_tol: float) -> np.ndarray:
    """Feasibility ``(N,)`` of camera-frame needle poses ``F_c`` held by an EE at ``H_c_e``.

    The same test as :func:`trackers.feasibility.grasp_feasibility`, fused into elementwise
    operations (it runs on every proposal of the rejection sampler). With the EE pose
    ``(x, y, b)`` in the needle frame, the jaw axis meets the needle plane at
    ``g = b + beta y``, ``beta = -b_z / y_z`` (must be > 0: the plane is ahead of the pivot).
    The grasp projection keeps ``y`` and ``beta = d``, so its residuals are the radial miss
    ``| |g_xy| - r |`` (position) and the angle between ``x`` and ``normalize(y x t(alpha))``
    (rotation); the projection's ``(alpha, d, theta, phi)`` must lie in G.
    """
    R = F_c[:, :3]                                      # (3, 3, N): R_c_n
    dp = H_c_e[:3, 3, None] - F_c[:, 3]                 # (3, N)
    # EE position and axes in the needle frame: R_c_n^T (.)
    b = np.einsum("jin,jn->in", R, dp)
    y = np.einsum("jin,j->in", R, H_c_e[:3, 1])
    x = np.einsum("jin,j->in", R, H_c_e[:3, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        beta = -b[2] / y[2]
        gx = b[0] + beta * y[0]
        gy = b[1] + beta * y[1]
        rho = np.hypot(gx, gy)
        pos_err = np.abs(rho - radius)
        tx, ty = -gy / rho, gx / rho                    # tangent at alpha (unit)
        cx, cy, cz = -y[2] * ty, y[2] * tx, y[0] * ty - y[1] * tx   # y x t
        cn = np.sqrt(cx * cx + cy * cy + cz * cz)
        cos_rot = (x[0] * cx + x[1] * cy + x[2] * cz) / cn
        alpha = geo.wrap_to_window(np.arctan2(gy, gx), box.alpha_center)
        theta = geo.wrap_to_window(np.arctan2(-y[1], -y[0]), box.theta_center)
        phi = np.arccos(np.clip(-y[2], -1.0, 1.0))
        ok = ((np.abs(y[2]) >= 1e-9) & (beta > 0.0) & (cn > 1e-9)
              & (alpha >= box.alpha_min) & (alpha <= box.alpha_max)
              & (beta >= box.d_min) & (beta <= box.d_max)
              & (theta >= box.theta_min) & (theta <= box.theta_max)
              & (phi >= box.phi_min) & (phi <= box.phi_max)
              & (pos_err <= pos_tol) & (cos_rot >= np.cos(rot_tol)))
    return ok


def feasible_mask_reference(F_c: np.ndarray, H_c_e: np.ndarray, radius: float,
                            box: geo.GraspBox, pos_tol: float, rot_tol: float) -> np.ndarray:
    """:func:`feasible_mask` through the general projection (for tests)."""
    H_n_e = geo.invert_transform(axes_to_matrices(F_c)) @ H_c_e
    return grasp_feasibility(H_n_e, radius, box, pos_tol, rot_tol).feasible


def rejection_fill(propose: Callable[[int], np.ndarray],
                   accept: Callable[[np.ndarray], np.ndarray], n: int, chunk: int,
                   max_rounds: int) -> tuple[np.ndarray, int, int]:
    """Rejection sampling in vectorised rounds of ``chunk`` proposals until ``n`` are accepted.

    :return: ``(accepted poses (3, 4, m) with m <= n, m, number of proposals)``.
    """
    kept: list[np.ndarray] = []
    count = proposals = 0
    for _ in range(max_rounds):
        if count >= n:
            break
        cand = propose(chunk)
        ok = accept(cand)
        proposals += chunk
        if ok.any():
            kept.append(cand[:, :, ok])
            count += int(ok.sum())
    if not kept:
        return np.empty((3, 4, 0)), 0, proposals
    F = np.concatenate(kept, axis=2)[:, :, :n]
    return F, F.shape[-1], proposals


# --------------------------------------------------------------------------------------------
# cPFrj
# --------------------------------------------------------------------------------------------
@register_tracker
class CPFrj(PF):
    """cPFrj: pose-state PF with rejection-sampled motion (module docstring)."""

    name: ClassVar[str] = "cpfrj"
    config_class = CPFrjConfig

    def _feasible(self, F_c: np.ndarray, H_c_e: np.ndarray) -> np.ndarray:
        return feasible_mask(F_c, H_c_e, self.radius, self.box, self.config.feasible_pos_tol,
                             self.config.feasible_rot_tol)

    def _initialise(self, m: Measurement, recovery: bool, info: dict[str, Any]) -> None:
        cfg, n, rng = self.config, self.n_particles, self._rng
        centre = self._init_centre(m, recovery, info)
        prior = m.H_c_e @ box_centre_grasp(self.box, self.radius)

        def propose(k: int) -> np.ndarray:
            half = k // 2
            return np.concatenate(
                [sample_poses_around(centre, k - half, cfg.init_pos_std, cfg.init_rot_std, rng),
                 sample_poses_around(prior, half, cfg.init_pos_std, cfg.init_rot_std, rng)],
                axis=2)

        F, count, proposals = rejection_fill(propose, lambda F_c: self._feasible(F_c, m.H_c_e),
                                             n, n, cfg.init_rounds)
        info["init_proposals"] = proposals
        info["init_accepted"] = count
        if count == 0:
            info["init"] = str(info.get("init", "")) + "+uniform_G"
            F = transform_axes(m.H_c_e, grasp_axes(self.box.sample(rng, n), self.radius))
        elif count < n:
            F = np.concatenate([F, F[:, :, rng.integers(0, count, size=n - count)]], axis=2)
        self._F = np.ascontiguousarray(F)

    def _state_std(self, F_e: np.ndarray, w: np.ndarray) -> np.ndarray | None:
        return projected_state_std(F_e, w, self.box)

    def _predict(self, m: Measurement, info: dict[str, Any]) -> None:
        cfg = self.config
        motion = m.H_c_e @ geo.invert_transform(self._prev_H_c_e)
        F = transform_axes(motion, self._F, out=self._F)  # noise-free: stays feasible
        pending = np.arange(F.shape[-1])
        proposals = rounds = 0
        while pending.size and rounds < cfg.max_rounds:
            # later rounds: more i.i.d. proposals per straggler, keeping each round's batch
            # near n / 2 (fewer rounds of numpy overhead for the same distribution)
            copies = 1 if rounds == 0 else max(cfg.copies_per_round,
                                               min(16, F.shape[-1] // (2 * pending.size)))
            src = np.tile(pending, copies)               # copy c of particle j at c * P + j
            cand = perturb_poses(F[:, :, src], cfg.motion_pos_std, cfg.motion_rot_std,
                                 self._rng)
            ok = self._feasible(cand, m.H_c_e).reshape(copies, pending.size)
            proposals += src.size
            rounds += 1
            hit = ok.any(axis=0)
            first = np.argmax(ok, axis=0)                # first accepted copy per particle
            cols = first[hit] * pending.size + np.flatnonzero(hit)
            F[:, :, pending[hit]] = cand[:, :, cols]
            pending = pending[~hit]
        info["proposals"] = proposals
        info["rejection_rounds"] = rounds
        info["kept_previous"] = int(pending.size)


# --------------------------------------------------------------------------------------------
# cHFrj
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseGrid:
    """Pre-collected feasible relative poses and their transition kernel (read-only).

    :param F_e: ``(3, 4, M)`` needle poses relative to the EE (``H_e_n``).
    :param states: ``(M, 4)`` their grasp projections (all in G).
    :param T: ``(M, M)`` column-stochastic sparse transition kernel.
    :param proposals: number of proposals drawn to collect them.
    """

    F_e: np.ndarray
    states: np.ndarray
    T: sparse.csr_matrix
    proposals: int

    @property
    def size(self) -> int:
        return int(self.F_e.shape[-1])


@functools.lru_cache(maxsize=16)
def collect_feasible_poses(config: CHFrjConfig, radius: float, box: geo.GraspBox) -> PoseGrid:
    """Rejection-sample ``config.n_particles`` feasible ``H_e_n`` (cached per arguments).

    Raises ``RuntimeError`` if the proposal budget yields no feasible pose at all.
    """
    rng = np.random.default_rng(config.collection_seed)
    prior = box_centre_grasp(box, radius)
    n = config.n_particles
    chunk = max(4 * n, 20_000)

    def propose(k: int) -> np.ndarray:
        return sample_poses_around(prior, k, config.proposal_pos_std, config.proposal_rot_std,
                                   rng)

    def accept(F_e: np.ndarray) -> np.ndarray:
        H_n_e = geo.invert_transform(axes_to_matrices(F_e))
        return grasp_feasibility(H_n_e, radius, box, config.feasible_pos_tol,
                                 config.feasible_rot_tol).feasible

    rounds = max(1, math.ceil(config.max_proposals / chunk))
    F_e, count, proposals = rejection_fill(propose, accept, n, chunk, rounds)
    if count == 0:
        raise RuntimeError(f"cHFrj: no feasible pose among {proposals} proposals; raise "
                           "max_proposals or widen the tolerances")
    F_e = np.ascontiguousarray(F_e)
    X = np.concatenate([F_e[:, 3].T / config.kernel_pos_std,
                        F_e[:, :3].reshape(9, -1).T / (math.sqrt(2.0) * config.kernel_rot_std)],
                       axis=1)
    T = gaussian_kernel_matrix(X, config.kernel_cutoff)
    states = project_states(geo.invert_transform(axes_to_matrices(F_e)), box)[0]
    F_e.setflags(write=False)
    states.setflags(write=False)
    return PoseGrid(F_e=F_e, states=states, T=T, proposals=proposals)


@register_tracker
class CHFrj(FilterTracker):
    """cHFrj: histogram filter over pre-collected feasible relative poses (module docstring)."""

    name: ClassVar[str] = "chfrj"
    config_class = CHFrjConfig
    resamples: ClassVar[bool] = False

    def __init__(self, config: Any = None, camera: Any = None,
                 radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                 box: geo.GraspBox = geo.DEFAULT_BOX) -> None:
        super().__init__(config, camera=camera, radius=radius, box=box)
        self._grid: PoseGrid | None = None

    @property
    def grid(self) -> PoseGrid:
        """The pre-collected states (built on first use)."""
        if self._grid is None:
            self._grid = collect_feasible_poses(self.config, self.radius, self.box)
        return self._grid

    def _size(self) -> int:
        return self.grid.size

    def _initialise(self, m: Measurement, recovery: bool, info: dict[str, Any]) -> None:
        if recovery:
            return
        grid = self.grid
        self._F_c = np.empty(grid.F_e.shape)
        info["grid_size"] = grid.size
        info["collection_proposals"] = grid.proposals

    def _predict(self, m: Measurement, info: dict[str, Any]) -> None:
        self._log_w = kernel_predict(self.grid.T, self._log_w)

    def _camera_axes(self, m: Measurement) -> np.ndarray:
        return transform_axes(m.H_c_e, self.grid.F_e, out=self._F_c)

    def _apply_resample(self, idx: np.ndarray) -> None:  # pragma: no cover - never resamples
        raise RuntimeError("histogram filters do not resample")

    def _output(self, m: Measurement, w: np.ndarray, ess: float, updated: bool,
                recovered: bool, info: dict[str, Any]) -> Estimate:
        R, t = weighted_mean_pose(self.grid.F_e, w)
        H_e_n = geo.make_transform(R, t)
        return self._estimate_from_relative(
            m, H_e_n, self.grid.F_e, w, ess, updated, recovered, info,
            state_std=weighted_state_mean(self.grid.states, w, self.box)[1])
