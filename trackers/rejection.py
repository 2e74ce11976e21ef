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
from regrasp_env.perception import Measurement, NeedleEstimate
from trackers.config import CHFrjConfig, CPFrjConfig
from trackers.constrained import gaussian_kernel_matrix, kernel_predict
from trackers.feasibility import grasp_feasibility, project_states
from trackers.filtering import FilterTracker, projected_state_std, weighted_state_mean
from trackers.likelihood import KeypointTerms, log_likelihood_relative
from trackers.pf import PF, sample_poses_around
from trackers.poses import (
    axes_to_matrices,
    grasp_axes,
    rodrigues,
    rotate_body,
    transform_axes,
    weighted_mean_pose,
)
from trackers.registry import register_tracker

BATCH = 1.0
"""cPFrj proposes about ``BATCH * n_particles`` poses per rejection round: each still-infeasible
particle draws ``ceil(BATCH n / pending)`` i.i.d. proposals (at least ``copies_per_round``, at
most :data:`MAX_COPIES`) and keeps the first feasible one. The accepted proposal's law is the
same for any number of copies; fewer, larger rounds cost less numpy overhead per proposal."""
MAX_COPIES = 64


def ee_in_needle_frames(F_c: np.ndarray,
                        H_c_e: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The EE's position ``b`` and axes ``y``, ``x`` in each needle frame of ``F_c``:
    ``R_c_n^T (p_e - t)``, ``R_c_n^T y_e``, ``R_c_n^T x_e``, each ``(3, N)``."""
    R = F_c[:, :3]                                      # (3, 3, N): R_c_n
    dp = H_c_e[:3, 3, None] - F_c[:, 3]                 # (3, N)
    b = np.einsum("jin,jn->in", R, dp)
    y = np.einsum("jin,j->in", R, H_c_e[:3, 1])
    x = np.einsum("jin,j->in", R, H_c_e[:3, 0])
    return b, y, x


def feasible_in_needle_frame(b, y, x, radius: float, box: geo.GraspBox, pos_tol: float,
                             rot_tol: float, E: tuple[np.ndarray, ...] | None = None
                             ) -> np.ndarray:
    """Feasibility ``(N,)`` from the EE's position ``b`` and axes ``y``, ``x`` in the needle
    frame (``(3, N)`` arrays; :func:`feasible_mask` has the geometry).

    With ``E`` (row-major entries of per-column rotations, :func:`trackers.poses.rodrigues`),
    the needle frames are first rotated by ``E``: the EE is seen as ``E^T b``, ``E^T y``,
    ``E^T x``. Evaluated in two stages: the position tests (cheap, and the ones most proposals
    fail) on all columns, the orientation and angle tests on the survivors only.
    """
    if E is not None:
        b, y = _apply_transposed(E, b), _apply_transposed(E, y)
    with np.errstate(divide="ignore", invalid="ignore"):
        beta = -b[2] / y[2]
        gx = b[0] + beta * y[0]
        gy = b[1] + beta * y[1]
        rho = np.hypot(gx, gy)
        # phi = arccos(-y_z) in [phi_min, phi_max]  <=>  -y_z in [cos phi_max, cos phi_min]
        stage1 = ((np.abs(rho - radius) <= pos_tol) & (beta >= box.d_min) & (beta <= box.d_max)
                  & (beta > 0.0) & (np.abs(y[2]) >= 1e-9)
                  & (-y[2] >= math.cos(box.phi_max)) & (-y[2] <= math.cos(box.phi_min)))
        idx = np.flatnonzero(stage1)
        ok = np.zeros(stage1.shape, dtype=bool)
        if idx.size == 0:
            return ok
        gx, gy, rho = gx.take(idx), gy.take(idx), rho.take(idx)
        y0, y1, y2 = y[0].take(idx), y[1].take(idx), y[2].take(idx)
        xs: np.ndarray | tuple[np.ndarray, ...] = np.take(x, idx, axis=1)
        if E is not None:
            xs = _apply_transposed(tuple(e.take(idx) for e in E), xs)
        tx, ty = -gy / rho, gx / rho                    # tangent at alpha (unit)
        cx, cy, cz = -y2 * ty, y2 * tx, y0 * ty - y1 * tx   # y x t
        cn = np.sqrt(cx * cx + cy * cy + cz * cz)
        cos_rot = (xs[0] * cx + xs[1] * cy + xs[2] * cz) / cn
        # alpha = atan2(gy, gx) and theta = atan2(-y1, -y0) in their windows of G: the angle to
        # the window's centre at most its half-width (no arctan2 on every proposal)
        ok[idx] = ((cn > 1e-9) & (cos_rot >= np.cos(rot_tol))
                   & _in_window(gx, gy, rho, box.alpha_min, box.alpha_max)
                   & _in_window(-y0, -y1, np.hypot(y0, y1), box.theta_min, box.theta_max))
    return ok


def _in_window(c: np.ndarray, s: np.ndarray, norm: np.ndarray, lo: float,
               hi: float) -> np.ndarray:
    """Whether the angle of the vectors ``(c, s)`` (of length ``norm``) lies in ``[lo, hi]``
    (mod 2 pi): its cosine to the window's centre is at least the cosine of the half-width."""
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return c * math.cos(centre) + s * math.sin(centre) >= norm * math.cos(min(half, math.pi))


def feasible_mask(F_c: np.ndarray, H_c_e: np.ndarray, radius: float, box: geo.GraspBox,
                  pos_tol: float, rot_tol: float) -> np.ndarray:
    """Feasibility ``(N,)`` of camera-frame needle poses ``F_c`` held by an EE at ``H_c_e``.

    The same test as :func:`trackers.feasibility.grasp_feasibility`, fused into elementwise
    operations (it runs on every proposal of cPFrj's initialisation;
    cPFrj's motion step calls :func:`feasible_in_needle_frame` directly). With the EE pose
    ``(x, y, b)`` in the needle frame, the jaw axis meets the needle plane at
    ``g = b + beta y``, ``beta = -b_z / y_z`` (must be > 0: the plane is ahead of the pivot).
    The grasp projection keeps ``y`` and ``beta = d``, so its residuals are the radial miss
    ``| |g_xy| - r |`` (position) and the angle between ``x`` and ``normalize(y x t(alpha))``
    (rotation); the projection's ``(alpha, d, theta, phi)`` must lie in G.
    """
    return feasible_in_needle_frame(*ee_in_needle_frames(F_c, H_c_e), radius, box, pos_tol,
                                    rot_tol)


def _apply_transposed(E: tuple[np.ndarray, ...], v) -> tuple[np.ndarray, ...]:
    """``E^T v`` per column for the row-major entries ``E`` of :func:`rodrigues`."""
    return (E[0] * v[0] + E[3] * v[1] + E[6] * v[2],
            E[1] * v[0] + E[4] * v[1] + E[7] * v[2],
            E[2] * v[0] + E[5] * v[1] + E[8] * v[2])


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
    config: CPFrjConfig

    def _feasible(self, F_c: np.ndarray, H_c_e: np.ndarray) -> np.ndarray:
        return feasible_mask(F_c, H_c_e, self.radius, self.box, self.config.feasible_pos_tol,
                             self.config.feasible_rot_tol)

    def _initialise(self, m: Measurement, recovery: bool, info: dict[str, Any]) -> None:
        cfg, n, rng = self.config, self.n_particles, self.rng
        centre = self._init_centre(m, recovery, info)
        prior = m.H_c_e @ self.box.centre_needle_pose(self.radius)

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

    _spread_in_camera_frame: ClassVar[bool] = False  # the grasp states' spread needs F_e

    def _state_std(self, F_e: np.ndarray, w: np.ndarray) -> np.ndarray | None:
        return projected_state_std(F_e, w, self.box)

    def _predict(self, m: Measurement, info: dict[str, Any]) -> None:
        """Noise-free motion, then motion noise redrawn until feasible.

        A proposal is ``t' = t + R dt``, ``R' = R exp([omega]x)`` with ``dt ~ N(0, pos_std^2 I)``
        in the needle frame (the same law as in the camera frame: the Gaussian is isotropic)
        and ``omega ~ N(0, rot_std^2 I)`` in the body frame, as :func:`trackers.pf.perturb_poses`.
        It is tested without being built: the EE seen from the proposed needle frame is
        ``E^T (b - dt)``, ``E^T y``, ``E^T x`` (``E = exp([omega]x)``, ``b, y, x`` the EE in the
        particle's needle frame, computed once per frame), and only accepted proposals are
        composed into poses.
        """
        cfg = self.config
        rng = self.rng
        motion = m.H_c_e @ geo.invert_transform(self._prev_H_c_e)
        F = transform_axes(motion, self._F, out=self._F)  # noise-free: stays feasible
        b0, y0, x0 = (np.ascontiguousarray(v) for v in ee_in_needle_frames(F, m.H_c_e))
        n = F.shape[-1]
        pending = np.arange(n)
        proposals = rounds = 0
        tol = (self.radius, self.box, cfg.feasible_pos_tol, cfg.feasible_rot_tol)
        dt_acc = np.zeros((3, n))                        # accepted noise (0: noise-free)
        omega_acc = np.zeros((3, n))
        while pending.size and rounds < cfg.max_rounds:
            copies = max(cfg.copies_per_round,
                         min(MAX_COPIES, -(-int(BATCH * n) // pending.size)))
            src = np.tile(pending, copies)               # copy c of particle j at c * P + j
            k = src.size
            dt = (rng.normal(0.0, cfg.motion_pos_std, size=(3, k)) if cfg.motion_pos_std > 0
                  else np.zeros((3, k)))
            omega = (rng.normal(0.0, cfg.motion_rot_std, size=(3, k)) if cfg.motion_rot_std > 0
                     else np.zeros((3, k)))
            b = np.take(b0, src, axis=1)
            b -= dt
            ok = feasible_in_needle_frame(b, np.take(y0, src, axis=1), np.take(x0, src, axis=1),
                                          *tol, E=rodrigues(omega))
            ok = ok.reshape(copies, pending.size)
            proposals += k
            rounds += 1
            hit = ok.any(axis=0)
            if hit.any():
                first = np.argmax(ok, axis=0)            # first accepted copy per particle
                cols = first[hit] * pending.size + np.flatnonzero(hit)
                idx = pending[hit]
                dt_acc[:, idx] = np.take(dt, cols, axis=1)
                omega_acc[:, idx] = np.take(omega, cols, axis=1)
                pending = pending[~hit]
        # compose the accepted proposals into the poses, all at once: t + R dt, R exp(omega)
        F[:, 3] += F[:, 0] * dt_acc[0] + F[:, 1] * dt_acc[1] + F[:, 2] * dt_acc[2]
        rotate_body(F, omega_acc)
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
    prior = box.centre_needle_pose(radius)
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
    config: CHFrjConfig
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

    def _loglik(self, m: Measurement, obs: KeypointTerms) -> np.ndarray:
        return log_likelihood_relative(self.grid.F_e, m.H_c_e, obs, self.camera, self.radius,
                                       self._sigma_o, self.config.outlier_fraction)

    def _apply_resample(self, idx: np.ndarray) -> None:  # pragma: no cover - never resamples
        raise RuntimeError("histogram filters do not resample")

    def _output(self, m: Measurement, w: np.ndarray, ess: float, updated: bool,
                recovered: bool, info: dict[str, Any]) -> NeedleEstimate:
        R, t = weighted_mean_pose(self.grid.F_e, w)
        H_e_n = geo.make_transform(R, t)
        return self._estimate_from_relative(
            m, H_e_n, self.grid.F_e, w, ess, updated, recovered, info,
            state_std=weighted_state_mean(self.grid.states, w, self.box)[1])
