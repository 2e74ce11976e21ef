"""Validated, frozen tracker configurations: one dataclass per method, loadable from YAML.

Every tunable of a tracker lives here (DESIGN section 5: "Put every tunable in a config"). The
hand-editable defaults are ``configs/trackers/<method>.yaml``; the test suite checks that each
file equals its dataclass defaults. Units are SI (metres, radians); pixel quantities say ``px``.

Shared by all methods (:class:`TrackerConfig`)
    ``n_particles`` (2000, the paper's count of particles or pre-collected states),
    ``sigma_o`` (observation-model std, px), ``recovery_loglik`` (see below), and the contact-grasp
    tolerances ``feasible_pos_tol`` / ``feasible_rot_tol`` used for the ``feasible`` flag of every
    estimate and as the acceptance test of the rejection-sampling trackers.

Particle filters (:class:`ParticleFilterConfig`)
    ``resample_threshold`` (resample when ``N_eff < threshold * N``) and ``resampling``
    (``'stratified'``, the paper's choice, ``'systematic'`` or ``'multinomial'``).

Observation noise (:class:`TrackerConfig`, all methods)
    ``sigma_o_mode`` chooses the likelihood's std: ``'fixed'`` (``sigma_o``, the paper's 3 px
    whatever the keypoint noise), ``'keypoint_noise'`` (``max(keypoint_noise_px, sigma_o_min)``:
    the keypoint noise the tracker is told about, e.g. by ``tracker_overrides``) or ``'online'``
    (estimated from the residuals of the tracker's own estimates, see
    :mod:`trackers.filtering`: it also absorbs what the keypoints do not explain, such as the
    EE-detection noise) or ``'auto'`` (``'keypoint_noise'`` when ``keypoint_noise_px`` is given,
    else ``'online'``). The lost detector's thresholds are in units of the ``sigma_o`` in use.

EE-detection noise (``ee_pos_noise_m``, ``ee_rot_noise_rad``; cPFrp and cHFrp)
    When the tracker is told the EE-detection noise (both 0 by default: the paper's model, which
    takes the detected EE pose as exact), the likelihood marginalises it: the detection error
    moves all keypoints of a frame together, so the residuals are correlated; linearised at the
    current estimate, they are ``N(0, sigma_o^2 I + J P J^T)``
    (:func:`trackers.likelihood.log_likelihood_ee_noise`). A static grasp is then averaged over
    frames instead of following each frame's detection error. The linearisation is crude (the
    keypoints sit several pixels off the predicted ellipse at the detected EE pose, where the
    first-order distance bends: a point ``s`` pixels off an ellipse of image radius ``R`` is
    misjudged by ~``s^2 / 2R``), so ``sigma_o`` is kept at least ``ee_noise_floor * s^2 / R`` with
    ``s = f ee_pos_noise_m / z`` and ``R = f r / z`` (``z`` the EE's depth): 2.5 px at 1 mm and 10
    px at 2 mm with the default camera and needle.

Outlier-tolerant likelihood (``outlier_fraction``, all methods)
    0 (the default): the paper's Gaussian points-to-ellipse model. > 0: each keypoint detection
    is an outlier, uniform over the image, with this probability
    (:func:`trackers.likelihood.log_likelihood_robust`), so a swapped or wild point (a learned
    detector's, ``keypoints="detector"``) costs a bounded amount instead of destroying the
    particle set. A lost track's per-point log-likelihood is then bounded too (about -8 for a
    tail/tip, -5 for a body point), so ``lost_loglik_per_point`` must be set above that
    (``cpfrp_robust``: -4). The online ``sigma_o`` estimate still uses the Gaussian residuals.

Recovery
    If, after a likelihood update, the best posterior log-weight ``max_i(log w_i + log L_i)``
    (log-weights normalised, ``log L`` = 0 for a perfect match) is below ``recovery_loglik``, the
    weights of a linear-domain filter would all have underflowed (``log`` of the smallest normal
    float64 is -708.4): the tracker re-initialises and flags ``recovered``.

Load with :func:`trackers.registry.load_config` from a method name, a named configuration
(``'cpfrp_tuned'``, :data:`trackers.registry.NAMED_CONFIGS`), a dict, a config object or a YAML
path (the registry knows which config class a ``method`` names; this module imports no other
module of the package but :mod:`trackers.resampling`). Unknown keys and invalid values raise
``ValueError`` naming the key.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, ClassVar

from regrasp_env.config import (
    Config,
    ConfigError,
    at_most,
    choice,
    fraction,
    in_range,
    integer,
    negative,
    nonneg,
    optional,
    param,
    positive,
    sequence,
    unit_interval,
)
from regrasp_env.noise import EE_POS_NOISE_MAX, EE_ROT_NOISE_MAX, KEYPOINT_NOISE_MAX
from trackers.resampling import RESAMPLERS

RESAMPLING_SCHEMES: tuple[str, ...] = tuple(RESAMPLERS)
"""Names of the resampling schemes (the keys of :data:`trackers.resampling.RESAMPLERS`)."""

_f = param

SIGMA_O_MODES: tuple[str, ...] = ("fixed", "keypoint_noise", "online", "auto")
MOVES: tuple[str, ...] = ("gaussian", "resample_move")
NOISE_SPACES: tuple[str, ...] = ("state", "physical")
BOUNDARIES: tuple[str, ...] = ("clip", "reflect")
INIT_FITS: tuple[str, ...] = ("reprojection", "kabsch")


MAX_PARTICLES = 10_000_000
"""The most particles (``n_particles``, ``init_particles``) a config takes: at 10^6 a cPFrp or
PF frame took 0.14-0.22 s and 0.63-0.67 GB on the project's 2-core machine, so 10^7 is several
seconds and several GB per frame, past any use (the paper runs 2000); beyond it an allocation
fails inside numpy."""
MAX_PARTICLES_WHY = "more takes several GB and seconds per frame; the paper runs 2000"

MAX_POS_STD = 0.05
"""The widest position spread (m) a config takes (motion, initial, proposal and kernel stds):
50 mm is nine radii of the paper's needle and half the working distance, so a value past it is
most likely millimetres given as metres (``0.5`` for 0.5 mm)."""
MAX_ROT_STD = math.pi
"""The widest rotation spread (rad) a config takes: past pi rad a rotation spread is a uniform
rotation, so a value past it is most likely degrees given as radians (``17`` for 17 deg)."""
MAX_SIGMA_O = KEYPOINT_NOISE_MAX
"""The widest observation std (px): :data:`regrasp_env.noise.KEYPOINT_NOISE_MAX`, twice the
needle's image radius, past which the likelihood weighs no detection."""
MAX_PROPOSALS = 1_000_000_000
"""cHFrj's largest rejection-sampling budget: about 8 min of sampling on the project's 2-core
machine (the default 2 * 10^6 takes about 1 s), where 10^12 would take days before it gave up."""
MAX_KERNEL_CUTOFF = 39.0
"""The widest kernel truncation (in kernel stds): the Gaussian weight ``exp(-x^2 / 2)`` is 5e-324,
float64's smallest number, at 38.6 stds and exactly 0.0 past 38.61, so a cutoff past 39 keeps
only zeros; a value past it is most likely not in stds."""
MAX_STATE_STEP = (math.pi, MAX_POS_STD ** 3, 1.0, 1.0)
"""The widest per-step std of cPFrp's state ``(alpha [rad], w = d^3 [m^3], u = theta / 2 pi,
v = (cos phi + 1) / 2)``: pi rad (a uniform rotation about the jaw axis), the cube of
:data:`MAX_POS_STD` (the ``w`` of a 50 mm depth, 170 times the default box's range of ``w``), a
whole turn of the arc and the whole range of ``cos phi``. Past them a step redraws the state
anywhere and clipping piles every particle on G's faces; a value past them is most likely in
another unit (``d`` in metres for ``w = d^3``, degrees for radians)."""
_POS_WHY = "50 mm; millimetres given as metres?"
_ROT_WHY = "pi rad is a uniform rotation; degrees given as radians?"
_PX_WHY = "twice the needle's image radius, past which no detection weighs"


_STEP_WHY = ("a wider step redraws the state anywhere and clipping piles every particle on G's "
             "faces; another unit?")
_STEP_BOUNDS = {
    "motion_std": tuple((name, top, _STEP_WHY) for name, top in zip(
        ("alpha [rad]", "w = d^3 [m^3]", "u = theta / 2pi", "v = (cos phi + 1) / 2"),
        MAX_STATE_STEP, strict=True)),
    "motion_std_params": (("alpha [rad]", MAX_ROT_STD, _ROT_WHY), ("d [m]", MAX_POS_STD, _POS_WHY),
                          ("theta [rad]", MAX_ROT_STD, _ROT_WHY),
                          ("phi [rad]", MAX_ROT_STD, _ROT_WHY)),
}
"""cPFrp's per-component bounds of its two step fields, ``(name, bound, reason)`` each, checked in
:meth:`CPFrpConfig.__post_init__` (one field validator checks every item against one bound)."""


def _pos_std(check):
    return at_most(check, MAX_POS_STD, _POS_WHY)


def _rot_std(check):
    return at_most(check, MAX_ROT_STD, _ROT_WHY)


def _cutoff(check):
    return at_most(check, MAX_KERNEL_CUTOFF, "past it the kernel's weights underflow to zero")


def _px(check):
    return at_most(check, MAX_SIGMA_O, _PX_WHY)


@dataclass(frozen=True, kw_only=True)
class TrackerConfig(Config):
    """Fields shared by every tracker. Subclasses set ``method``."""

    method: ClassVar[str] = ""

    n_particles: int = _f(2000, integer(min=1, max=MAX_PARTICLES, why_max=MAX_PARTICLES_WHY),
                          "number of particles / pre-collected states (paper: 2000)")
    sigma_o: float = _f(3.0, _px(positive),
                        "observation-model std (px) of tail/tip and body residuals")
    recovery_loglik: float = _f(-708.0, negative,
                                "re-initialise when max(log w + log L) falls below this")
    lost_loglik_per_point: float = _f(-18.0, negative,
                                      "lost when the best particle's log-likelihood per usable "
                                      "keypoint stays below this (-18: a 6 sigma_o residual)")
    lost_drop: float = _f(10.0, positive,
                          "also lost when the best per-keypoint log-likelihood falls this far "
                          "below its median over the frames since the last (re)initialisation")
    lost_patience: int = _f(3, integer(min=0), "consecutive lost frames before re-initialising "
                                               "(0 disables)")
    feasible_pos_tol: float = _f(0.5e-3, positive,
                                 "contact tolerance (m): EE pivot vs. its grasp projection")
    feasible_rot_tol: float = _f(0.0873, positive,
                                 "contact tolerance (rad, 5 deg): EE rotation vs. projection")
    sigma_o_mode: str = _f("fixed", choice(*SIGMA_O_MODES),
                           "observation std: 'fixed' (sigma_o, the paper), 'keypoint_noise' "
                           "(the keypoint noise the tracker is told), 'online' (residuals) or "
                           "'auto' (told if keypoint_noise_px is given, else online)")
    keypoint_noise_px: float | None = _f(None, optional(_px(positive)),
                                         "keypoint noise (px) the tracker is told about "
                                         "(sigma_o_mode 'keypoint_noise'); null: unknown")
    sigma_o_min: float = _f(0.5, _px(positive), "lower bound (px) of a told or estimated sigma_o")
    sigma_o_window: int = _f(20, integer(min=1),
                             "frames averaged by the online sigma_o estimate")
    ee_pos_noise_m: float = _f(0.0, at_most(nonneg, EE_POS_NOISE_MAX, "the environment's "
                                                                     "maximum; mm given as m?"),
                               "EE-detection position noise std (m) the tracker is told about; "
                               "> 0: marginalised in the likelihood (cPFrp, cHFrp)")
    ee_rot_noise_rad: float = _f(0.0, at_most(nonneg, EE_ROT_NOISE_MAX, "the environment's "
                                                                         "maximum; deg given as "
                                                                         "rad?"),
                                 "EE-detection rotation noise std (rad, about the jaw axis) the "
                                 "tracker is told about; > 0: marginalised (cPFrp, cHFrp)")
    ee_noise_floor: float = _f(3.0, nonneg,
                               "with told EE noise, sigma_o at least this times s^2 / R (px): s "
                               "the image size of ee_pos_noise_m, R the needle's image radius")
    outlier_fraction: float = _f(0.0, in_range(0.0, 0.99),
                                 "share of keypoint detections taken as outliers, uniform over "
                                 "the image (Gaussian-plus-uniform likelihood per point); 0: the "
                                 "paper's Gaussian model")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.sigma_o_mode == "keypoint_noise" and self.keypoint_noise_px is None:
            raise ConfigError(f"{type(self).__name__}.sigma_o_mode 'keypoint_noise' needs "
                              "keypoint_noise_px ('keypoint_noise_px')")
        if self.keypoint_noise_px is not None and not self.reads_keypoint_noise:
            raise ConfigError(f"{type(self).__name__}.keypoint_noise_px is not used with "
                              f"sigma_o_mode '{self.sigma_o_mode}' (sigma_o "
                              f"{'is fixed' if self.sigma_o_mode == 'fixed' else 'is estimated'}"
                              "); set sigma_o_mode to 'keypoint_noise' or 'auto' to use it, or "
                              "leave it null ('keypoint_noise_px')")

    @property
    def reads_keypoint_noise(self) -> bool:
        """Whether a told ``keypoint_noise_px`` sets ``sigma_o`` (``sigma_o_mode``
        ``'keypoint_noise'`` or ``'auto'``)."""
        return self.sigma_o_mode in ("keypoint_noise", "auto")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict with the ``method`` key (YAML-serialisable; tuples become lists)."""
        return {"method": self.method, **super().to_dict()}


@dataclass(frozen=True, kw_only=True)
class ParticleFilterConfig(TrackerConfig):
    """Fields of the particle filters (PF, cPFrp, cPFrj)."""

    resample_threshold: float = _f(0.5, fraction, "resample when N_eff < threshold * N")
    resampling: str = _f("stratified", choice(*RESAMPLING_SCHEMES), "resampling scheme")


@dataclass(frozen=True, kw_only=True)
class PFConfig(ParticleFilterConfig):
    """Unconstrained pose-state PF (camera frame).

    Motion noise per step is added after applying the detected EE motion: position ``N(0,
    motion_pos_std^2 I)`` and a body-frame rotation ``exp(omega)``, ``omega ~ N(0,
    motion_rot_std^2 I)``. Initial particles are drawn with the same model and the ``init_*``
    spreads around the stereo reconstruction of the first frame.
    """

    method: ClassVar[str] = "pf"
    motion_pos_std: float = _f(0.5e-3, _pos_std(nonneg), "per-step position noise (m)")
    motion_rot_std: float = _f(0.03, _rot_std(nonneg), "per-step rotation noise (rad)")
    init_pos_std: float = _f(3.0e-3, _pos_std(nonneg), "initial position spread (m)")
    init_rot_std: float = _f(0.3, _rot_std(nonneg), "initial rotation spread (rad)")
    init_fit: str = _f("reprojection", choice(*INIT_FITS),
                       "first-frame pose of the stereo reconstruction: 'reprojection' (the pose "
                       "whose projected keypoints fit the detected pixels best, started from the "
                       "Kabsch fit) or 'kabsch' (the rigid fit to the triangulated keypoints "
                       "alone, biased and wide along the line of sight)")


@dataclass(frozen=True, kw_only=True)
class CPFrpConfig(ParticleFilterConfig):
    """The paper's reparameterised-state PF: ``s <- clip(s + N(0, diag(motion_std^2)), G)``.

    ``motion_std`` is in state units of ``(alpha [rad], w [m^3], u [1], v [1])``. The defaults
    are 1% of the default box's ranges (pi, 7.21e-7 m^3, 0.5, 0.233): the grasped needle does not
    move in the jaw, the noise only keeps the particle set diverse.

    Options beyond the paper (the defaults are the paper's cPFrp; ``cpfrp_tuned.yaml`` sets them;
    :mod:`trackers.constrained` explains each):

    ``move``
        ``'gaussian'``: every particle gets the motion noise every frame (the paper; a static
        grasp keeps forgetting). ``'resample_move'``: no motion noise; after each resampling only
        the duplicates (every copy of an ancestor after the first) are jittered, with a std of
        ``move_scale`` times the set's std per parameter (at least ``move_min_std`` of the
        parameter's range): the set keeps what it has learnt and its spread follows the posterior.
    ``noise_space``
        ``'state'``: noise on ``(alpha, w, u, v)`` (the paper; a fixed step in ``w = d^3`` moves
        ``d`` 20x more at 2 mm than at 9 mm, and one in ``v`` moves ``phi`` 3x more at 15 deg than
        at 60 deg). ``'physical'``: noise on ``(alpha, d, theta, phi)``, even steps across G
        (``motion_std_params`` is then the Gaussian move's std).
    ``boundary``
        ``'clip'`` (the paper; piles particles on the faces of G) or ``'reflect'`` (folds a step
        that leaves G back into it).
    ``reseed_fraction``
        share of the particles replaced by draws from U(G) every frame, keeping their weights
        (the motion model becomes a mixture with a jump anywhere in G: a slip), so that a wrong
        mode can be left.
    ``init_particles``
        particles drawn from U(G) at (re-)initialisation, weighed with that frame and resampled
        down to ``n_particles`` (0: ``n_particles``, the paper): the first frame finds the right
        mode far more often.
    """

    method: ClassVar[str] = "cpfrp"
    motion_std: tuple[float, float, float, float] = _f(
        (0.0314, 7.21e-9, 0.005, 0.00233), sequence(nonneg, length=4),
        "per-step std of (alpha, w, u, v)")   # each at most _STEP_BOUNDS' (__post_init__)
    move: str = _f("gaussian", choice(*MOVES),
                   "'gaussian' (every particle, every frame: the paper) or 'resample_move' "
                   "(jitter only the resampled duplicates, scaled to the spread)")
    move_scale: float = _f(0.5, positive, "resample_move: jitter std / the set's std")
    move_min_std: float = _f(0.001, nonneg,
                             "resample_move: smallest jitter std (share of each range)")
    noise_space: str = _f("state", choice(*NOISE_SPACES),
                          "noise on the state (alpha, w, u, v) (paper) or on the physical "
                          "parameters (alpha, d, theta, phi)")
    motion_std_params: tuple[float, float, float, float] = _f(
        (0.0314, 7.0e-5, 0.0314, 0.00785), sequence(nonneg, length=4),
        "per-step std of (alpha [rad], d [m], theta [rad], phi [rad]) when noise_space is "
        "'physical' and move 'gaussian' (1% of the default ranges)")   # and _STEP_BOUNDS'
    boundary: str = _f("clip", choice(*BOUNDARIES),
                       "keep noisy states in G by clipping (paper) or by reflection")
    reseed_fraction: float = _f(0.0, unit_interval,
                                "share of particles redrawn from U(G) every frame")
    init_particles: int = _f(0, integer(min=0, max=MAX_PARTICLES, why_max=MAX_PARTICLES_WHY),
                             "particles drawn from U(G) at (re)initialisation, resampled down "
                             "to n_particles (0: n_particles; else more than n_particles)")

    def __post_init__(self) -> None:
        super().__post_init__()
        for key, components in _STEP_BOUNDS.items():
            for i, (v, (name, top, why)) in enumerate(zip(getattr(self, key), components,
                                                          strict=True)):
                if v > top:
                    raise ConfigError(f"{type(self).__name__}.{key}[{i}] ({name}) must be <= "
                                      f"{top:g} ({why}), got {v:g} ('{key}')")
        if 0 < self.init_particles <= self.n_particles:
            raise ConfigError(f"{type(self).__name__}.init_particles {self.init_particles} is "
                              f"not above n_particles {self.n_particles}: the first frame weighs "
                              f"that many draws from G and resamples them down to n_particles, so "
                              f"it must exceed it (0: n_particles) ('init_particles')")


@dataclass(frozen=True, kw_only=True)
class CHFrpConfig(TrackerConfig):
    """Histogram filter over ``n_particles`` fixed states sampled uniformly in G at reset.

    Transition kernel ``T_ij ~ exp(-|s_i - s_j|^2 / (2 kernel_std^2))`` in normalised box units
    (G mapped to the unit hypercube), truncated at ``kernel_cutoff`` standard deviations, columns
    normalised.
    """

    method: ClassVar[str] = "chfrp"
    kernel_std: float = _f(0.05, at_most(positive, 1.0, "the box's width; a wider kernel is "
                                                           "flat"),
                           "transition-kernel std (normalised box units)")
    kernel_cutoff: float = _f(3.0, _cutoff(positive), "kernel truncation radius (in kernel stds)")


@dataclass(frozen=True, kw_only=True)
class CPFrjConfig(PFConfig):
    """Pose-state PF whose motion-model outputs are rejection-sampled until feasible.

    Each step, the particles still infeasible redraw their motion noise, in up to ``max_rounds``
    vectorised rounds (each still-infeasible particle draws about ``n_particles / pending``
    i.i.d. proposals per round, at least ``copies_per_round``, of which the first feasible is
    kept: the same truncated distribution as one-at-a-time rejection, in fewer numpy calls;
    :data:`trackers.rejection.BATCH`); those still infeasible keep the noise-free prediction
    (feasible). The
    initial particles are drawn from the PF initialisation distribution (mixed 50/50 with the same
    spread around the box-centre grasp) in up to ``init_rounds`` rounds.
    """

    method: ClassVar[str] = "cpfrj"
    max_rounds: int = _f(20, integer(min=1), "rejection rounds per step")
    copies_per_round: int = _f(1, integer(min=1),
                               "minimum proposals per still-infeasible particle in each round "
                               "(the first accepted is kept)")
    init_rounds: int = _f(50, integer(min=1), "rejection rounds at (re-)initialisation")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.copies_per_round * self.n_particles > MAX_PARTICLES:
            raise ConfigError(f"{type(self).__name__}.copies_per_round {self.copies_per_round:,} "
                              f"x n_particles {self.n_particles:,} proposals a round must be <= "
                              f"{MAX_PARTICLES:,} ({MAX_PARTICLES_WHY}) ('copies_per_round')")


@dataclass(frozen=True, kw_only=True)
class CHFrjConfig(TrackerConfig):
    """Histogram filter over feasible relative poses pre-collected by rejection sampling.

    Proposal (end-effector frame): the needle pose of the box-centre grasp with its centre moved
    by ``N(0, proposal_pos_std^2 I)`` and its rotation right-multiplied by ``exp(omega)``,
    ``omega ~ N(0, proposal_rot_std^2 I)``; accepted when feasible. At most ``max_proposals``
    proposals, from a generator seeded with ``collection_seed`` (the set is cached per config).
    Transition kernel: Gaussian in pose space with ``kernel_pos_std`` and ``kernel_rot_std``
    (chordal rotation distance), truncated at ``kernel_cutoff`` stds.
    """

    method: ClassVar[str] = "chfrj"
    proposal_pos_std: float = _f(4.0e-3, _pos_std(positive), "proposal position spread (m)")
    proposal_rot_std: float = _f(0.6, _rot_std(positive), "proposal rotation spread (rad)")
    max_proposals: int = _f(2_000_000, integer(min=1, max=MAX_PROPOSALS,
                                               why_max="about 8 min of sampling"),
                            "rejection-sampling budget")
    collection_seed: int = _f(0, integer(min=0), "seed of the pre-collection (cached per config)")
    kernel_pos_std: float = _f(1.0e-3, _pos_std(positive), "transition-kernel position std (m)")
    kernel_rot_std: float = _f(0.1, _rot_std(positive), "transition-kernel rotation std (rad)")
    kernel_cutoff: float = _f(3.0, _cutoff(positive), "kernel truncation radius (in kernel stds)")


def save_yaml(config: TrackerConfig, path: str | os.PathLike) -> None:
    """Write ``config`` (all fields, with ``method``) to a YAML file."""
    config.save_yaml(path)
