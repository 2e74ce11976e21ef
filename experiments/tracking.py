"""The tracking experiment: the paper's Fig. 4 in ``NeedleRegrasp-v0``.

PSM1 holds the needle and moves along a smooth random trajectory (:func:`smooth_trajectory`, a
bounded sum of sinusoids in position and orientation about its starting pose); PSM2 stays at home.
For every trial and noise level the environment's perception (detected end-effector poses, noisy
stereo keypoints) is recorded once (:func:`record_sequence`) and replayed to every tracker
(:func:`run_tracker`), so all trackers see identical frames: comparisons are paired. Trial ``i``
uses seed ``seed + i``; the trajectory and the tracker draw from generators derived from it
(``[seed, 7]`` and ``[seed, 11]``), never from the environment's stream.

Rows (:attr:`TrackingConfig.trackers`) name a method (``"cpfrp"``) or a named configuration
(``"cpfrp_tuned"``, any of :data:`trackers.TRACKER_CONFIGS`), optionally with a suffix ``":told"``
or ``":untold"`` (:func:`experiments.grid.tracker_spec`). A tracker that is *told* the noise is
built with the recording's noise levels (:func:`build_tracker`: ``keypoint_noise_px`` = sigma_n,
``ee_pos_noise_m`` = sigma_ep, ``ee_rot_noise_rad`` = sigma_eo); named configurations are told
unless ``":untold"`` (then e.g. ``cpfrp_tuned`` estimates ``sigma_o`` online and takes the EE
detections as exact), the paper's methods are not unless ``":told"``. With
:attr:`TrackingConfig.reference`, the ``reference`` row is the batch posterior of the static grasp
on the same detections (:func:`run_reference`, :mod:`trackers.reference`): the data's limit,
summarised like the trackers; it is only that for a static grasp seen through exact EE detections,
so it is refused with EE noise or a slip. :attr:`TrackingConfig.camera_fov_deg` replaces the default
camera (31.8 deg) by ``StereoCamera.from_fov``, in the recording environment and so in every tracker
and the reference.

Per step and tracker a *row* holds the step, the four tracking errors
(:func:`regrasp_env.perception.tracking_errors` in display units,
:data:`experiments.metrics.DISPLAY_ERROR_KEYS`: camera-frame position (mm) and orientation (deg)
of the needle, paper Eq. (20), and the same for the needle pose relative to PSM1's end-effector,
what regrasping needs), the errors of the *mean* of the relative estimates so far
(:data:`MEAN_ERROR_KEYS`: frames 1..k, the first left out as in the summaries; positions averaged,
rotations by their chordal mean), ``feasible`` and ``recovered`` (the estimate's flags) and ``ms``
(the update time); :func:`run_experiment` adds the tracker, trial, seed and noise level. Outputs
(:func:`write_reports`): ``steps.csv`` (the rows), ``summary.md`` (:func:`summarize`: per tracker
and noise level, mean +- std over trials of each trial's mean error, first frame excluded, and
of the error of each trial's mean estimate at its last frame), ``errors.png``; with a slip
(:attr:`TrackingConfig.slip_step`: the needle slips in PSM1's jaws to a new grasp), ``slip.md``
with the steps each tracker needs to re-acquire the needle (:func:`slip_result`).
"""

from __future__ import annotations

import csv
import math
import pathlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from experiments.grid import (
    DEFAULT_NEEDLE_RADIUS_MM,
    ee_filter_field,
    ee_noise_field,
    import_tracker_modules,
    keypoint_noise_field,
    keypoints_field,
    n_particles_field,
    needle_radius_field,
    seed_field,
    told_noise,
    tracker_modules_field,
    tracker_spec,
)
from experiments.metrics import DISPLAY_ERROR_KEYS, ERROR_TITLES, to_display_units
from experiments.store import Staging
from policies.base import EstimateSmoother
from regrasp_env import config as C
from regrasp_env.camera import StereoCamera
from regrasp_env.geometry import GraspBox, rotation_angle
from regrasp_env.noise import PAPER_EE_NOISE_MM_DEG, PAPER_KEYPOINT_NOISE_PX

if TYPE_CHECKING:  # pragma: no cover
    from trackers.base import Tracker

TRACKER_ORDER: tuple[str, ...] = ("pf", "chfrj", "cpfrj", "chfrp", "cpfrp")
"""The trackers of the experiment, in the order of the paper's Fig. 4."""
EE_LEVELS: tuple[tuple[float, float], ...] = PAPER_EE_NOISE_MM_DEG
"""The paper's end-effector noise levels ``(sigma_ep [mm], sigma_eo [deg])``."""
KEYPOINT_LEVELS: tuple[float, ...] = PAPER_KEYPOINT_NOISE_PX
"""The paper's keypoint noise levels ``sigma_n`` (px)."""
REFERENCE = "reference"
"""The label of the batch-posterior row (:func:`run_reference`)."""

Row = dict[str, Any]
Level = tuple[float, float, float]
"""``(sigma_ep [mm], sigma_eo [deg], sigma_n [px])``."""


def _fov(where: str, value: Any) -> float:
    """A field of view (deg) in the open interval (0, 180)."""
    v = C.number(where, value)
    if not 0.0 < v < 180.0:
        raise C.ConfigError(f"{where} must lie strictly between 0 and 180 deg, got {v:g}")
    return v


def reference_problem(ee_noise: Sequence[tuple[float, float]], slip_step: int | None,
                      keypoint_noise_px: Sequence[float]) -> str | None:
    """Why the batch posterior (:func:`run_reference`) is no limit for these recordings, or
    ``None``: it assumes a static grasp (no slip), exact EE detections (with EE noise the
    detections alone do not fix the relative pose) and ``sigma_o`` = sigma_n > 0."""
    if any(ep > 0 or eo > 0 for ep, eo in ee_noise):
        return ("the batch posterior is the data's limit only with exact EE detections; "
                "with EE noise the detections do not fix the grasp (run it without EE noise)")
    if slip_step is not None:
        return "the batch posterior assumes a static grasp; it has no meaning with a slip"
    if any(kp <= 0 for kp in keypoint_noise_px):
        return "the batch posterior's sigma_o is the keypoint noise, which must be > 0 px"
    return None


@dataclass(frozen=True, kw_only=True)
class TrackingConfig(C.Config):
    """What the tracking experiment runs (defaults: the paper's keypoint-noise sweep)."""

    trackers: tuple[str, ...] = C.param(TRACKER_ORDER, C.sequence(C.string, min_length=1),
                                        "tracker rows: names of trackers.TRACKER_CONFIGS, "
                                        "optionally ':told' or ':untold' (the noise)")
    tracker_modules: tuple[str, ...] = tracker_modules_field()
    trials: int = C.param(20, C.integer(min=1), "trials per noise level")
    steps: int = C.param(100, C.integer(min=2), "steps per trial")
    keypoint_noise_px: tuple[float, ...] = keypoint_noise_field(KEYPOINT_LEVELS)
    ee_noise: tuple[tuple[float, float], ...] = ee_noise_field(EE_LEVELS[:1])
    n_particles: int | None = n_particles_field(None)
    seed: int = seed_field()
    slip_step: int | None = C.param(None, C.optional(C.integer(min=1)),
                                    "the needle slips in PSM1's jaws at this step (null: never)")
    keypoints: str = keypoints_field()
    ee_filter: str = ee_filter_field()
    needle_radius_mm: float = needle_radius_field()
    reference: bool = C.param(False, C.boolean,
                              "add the batch posterior of the static grasp (the data's limit; "
                              "not with EE noise or a slip)")
    camera_fov_deg: float | None = C.param(None, C.optional(_fov), "horizontal field of view "
                                           "(deg) of the camera (null: the default, 31.8 deg)")

    def __post_init__(self) -> None:
        super().__post_init__()
        import_tracker_modules("TrackingConfig.tracker_modules ('tracker_modules')",
                               self.tracker_modules)
        for label in self.trackers:
            tracker_spec(label, "TrackingConfig.trackers ('trackers')")
        if len(set(self.trackers)) != len(self.trackers):
            raise C.ConfigError(f"TrackingConfig.trackers ('trackers'): a row twice in "
                                f"{list(self.trackers)}")
        if self.slip_step is not None and min_steps_for_slip(self.slip_step) > self.steps:
            raise C.ConfigError(f"TrackingConfig.slip_step ('slip_step'): a slip at step "
                                f"{self.slip_step} needs steps >= "
                                f"{min_steps_for_slip(self.slip_step)} (re-acquired means "
                                f"{REACQUIRED_STEPS} consecutive steps within tolerance, the "
                                f"slip's the first), got steps {self.steps}")
        if self.reference:
            problem = reference_problem(self.ee_noise, self.slip_step, self.keypoint_noise_px)
            if problem:
                raise C.ConfigError(f"TrackingConfig.reference ('reference'): {problem}")

    def rows(self) -> tuple[str, ...]:
        """The row labels of the reports: the trackers, then ``reference`` if asked for."""
        return self.trackers + ((REFERENCE,) if self.reference else ())

    def camera(self) -> StereoCamera | None:
        """The camera of the recordings (``None``: the environment's default)."""
        return None if self.camera_fov_deg is None else StereoCamera.from_fov(self.camera_fov_deg)

    def levels(self) -> list[Level]:
        """Every noise level ``(sigma_ep, sigma_eo, sigma_n)``, EE noise outermost."""
        return [(ep, eo, kp) for ep, eo in self.ee_noise for kp in self.keypoint_noise_px]


@dataclass(frozen=True)
class Recording:
    """The perception and truth of one trial, replayable to any tracker.

    :param frames: the environment's :class:`~regrasp_env.perception.Measurement` per step
        (``n_steps + 1``, the reset first).
    :param truth: per step, the true needle pose in the camera frame ``H_c_n`` (4, 4) and relative
        to PSM1's end-effector ``H_e_n`` (4, 4).
    :param camera: the environment's stereo camera.
    :param needle_radius: the needle radius (m).
    :param box: the environment's feasible grasp box G.
    :param level: the recording's noise ``(sigma_ep [mm], sigma_eo [deg], sigma_n [px])``, what a
        tracker that is told the noise is told (:func:`build_tracker`).
    """

    frames: list[Any]
    truth: list[tuple[np.ndarray, np.ndarray]]
    camera: StereoCamera
    needle_radius: float
    box: GraspBox
    level: Level


def smooth_trajectory(rng: np.random.Generator, n_steps: int, pos_amp: float = 3e-3,
                      rot_amp: float = 0.15, n_waves: int = 3) -> np.ndarray:
    """Pose offsets from the start pose along a smooth, bounded random trajectory.

    Each of the 3 position and 3 rotation-vector coordinates is a sum of ``n_waves`` sinusoids
    (periods 30-120 steps, random phases), shifted to start at zero.

    :param rng: the generator of the periods, phases and amplitudes.
    :param n_steps: steps; the result has ``n_steps + 1`` poses, the first the identity.
    :param pos_amp: bound of each position coordinate's amplitude (m).
    :param rot_amp: bound of each rotation-vector coordinate's amplitude (rad).
    :param n_waves: sinusoids per coordinate.
    :return: offsets, shape ``(n_steps + 1, 4, 4)``.
    """
    t = np.arange(n_steps + 1)
    out = np.zeros((n_steps + 1, 4, 4))
    pos = np.zeros((n_steps + 1, 3))
    rot = np.zeros((n_steps + 1, 3))
    for _ in range(n_waves):
        period = rng.uniform(30, 120)
        phase = rng.uniform(0, 2 * np.pi, 6)
        amp = rng.uniform(0.5, 1.0, 6) / n_waves
        w = 2 * np.pi / period
        pos += pos_amp * amp[:3] * (np.sin(w * t[:, None] + phase[:3]) - np.sin(phase[:3]))
        rot += rot_amp * amp[3:] * (np.sin(w * t[:, None] + phase[3:]) - np.sin(phase[3:]))
    out[:, :3, :3] = Rotation.from_rotvec(rot).as_matrix()
    out[:, :3, 3] = pos
    out[:, 3, 3] = 1.0
    return out


def record_sequence(seed: int, n_steps: int, keypoint_noise_px: float, ee_pos_noise_mm: float,
                    ee_rot_noise_deg: float, slip_step: int | None = None,
                    keypoints: str = "projected", ee_filter: str = "none",
                    needle_radius_mm: float = DEFAULT_NEEDLE_RADIUS_MM,
                    camera: StereoCamera | None = None) -> Recording:
    """Run PSM1 along a :func:`smooth_trajectory` (PSM2 idle, open) and record every step.

    The recording stops early if the episode terminates.

    :param seed: the environment's reset seed; the trajectory uses ``[seed, 7]``.
    :param n_steps: steps after the reset.
    :param keypoint_noise_px: ``sigma_n`` (px).
    :param ee_pos_noise_mm: ``sigma_ep`` (mm).
    :param ee_rot_noise_deg: ``sigma_eo`` (deg).
    :param slip_step: the needle slips in PSM1's jaws at this step (``None``: never).
    :param keypoints: ``"projected"``, ``"rendered"`` or ``"detector"``.
    :param ee_filter: ``"none"`` or ``"kinematic"``.
    :param needle_radius_mm: needle radius (mm).
    :param camera: the environment's stereo camera (``None``: its default).
    """
    from regrasp_env import actions as act
    from regrasp_env import geometry as geo
    from regrasp_env.env import NeedleRegraspEnv

    kw: dict[str, Any] = {} if keypoints == "projected" else {"keypoints": keypoints}
    if ee_filter != "none":
        kw["ee_filter"] = ee_filter
    env = NeedleRegraspEnv(tracker=None, keypoint_noise_px=keypoint_noise_px,
                           ee_pos_noise_m=ee_pos_noise_mm * 1e-3,
                           ee_rot_noise_rad=math.radians(ee_rot_noise_deg),
                           max_episode_steps=n_steps + 1, slip_step=slip_step,
                           needle_radius=needle_radius_mm * 1e-3, camera=camera,
                           info_level="full", **kw)
    _, info = env.reset(seed=seed)
    traj = smooth_trajectory(np.random.default_rng([seed, 7]), n_steps)
    H0 = env.psms[0].H_c_e.copy()
    frames = [env.measurement]
    truth = [(info["needle_pose_c"], info["needle_pose_in_ee1"])]
    for k in range(n_steps):
        target = H0 @ traj[k + 1]
        delta = geo.invert_transform(env.psms[0].H_c_e) @ target
        a = np.zeros(act.ACTION_SIZE)
        a[act.motion(act.PSM1)] = act.motion_entries(
            delta[:3, 3], Rotation.from_matrix(delta[:3, :3]).as_rotvec())
        a[act.jaw(act.PSM1)] = act.CLOSE  # PSM1 holds
        a[act.jaw(act.PSM2)] = act.OPEN   # PSM2 open, idle
        _, _, term, _, info = env.step(np.clip(a, -1, 1))
        if info["failure_reason"] is not None:
            break                          # the trajectory left the scene (absorbing state)
        frames.append(env.measurement)
        truth.append((info["needle_pose_c"], info["needle_pose_in_ee1"]))
        if term:
            break
    env.close()
    return Recording(frames, truth, env.camera, env.needle_radius, env.box,
                     (float(ee_pos_noise_mm), float(ee_rot_noise_deg), float(keypoint_noise_px)))


def check_camera(cfg: TrackingConfig) -> None:
    """Check that the environment can lay its scene out in view of the experiment's camera
    (a reset at the first trial's seed; nothing to check for the default camera).

    :raises ValueError: it cannot (e.g. a field of view of a few degrees).
    """
    camera = cfg.camera()
    if camera is None:
        return
    from regrasp_env.env import NeedleRegraspEnv

    env = NeedleRegraspEnv(tracker=None, camera=camera, needle_radius=cfg.needle_radius_mm * 1e-3)
    try:
        env.reset(seed=cfg.seed)
    except RuntimeError as exc:
        raise ValueError(f"camera field of view {cfg.camera_fov_deg:g} deg: the environment "
                         f"cannot lay out its scene in view ({exc})") from None
    finally:
        env.close()


def build_tracker(label: str, recording: Recording, n_particles: int | None) -> Tracker:
    """A fresh tracker for a row label (:func:`experiments.grid.tracker_spec`) on the
    recording's camera, needle and box; told the recording's noise if the label says so.

    Told: the overrides of :func:`experiments.grid.told_noise`.

    :param label: row label (``"pf"``, ``"cpfrp_tuned"``, ``"cpfrp_tuned:untold"``, ...).
    :param recording: the trial's :func:`record_sequence`.
    :param n_particles: particles (``None``: the config's own).
    """
    from trackers import make_tracker

    name, told = tracker_spec(label)
    overrides: dict[str, Any] = {} if n_particles is None else {"n_particles": n_particles}
    if told:
        overrides.update(told_noise(name, *recording.level))
    return make_tracker(name, camera=recording.camera, radius=recording.needle_radius,
                        box=recording.box, **overrides)


MEAN_ERROR_KEYS: tuple[str, ...] = ("mean_rel_pos_mm", "mean_rel_rot_deg")
"""Row keys of the errors (mm, deg) of the mean of the tracker's relative estimates over frames
1..k (:func:`running_mean`; frame 0's own estimate at k = 0) against the relative truth: what a
consumer that averages the estimates (as the scripted planner does with raw EE detections) can
reach. Errors that come and go with the frames' noise average out of it; an error the tracker
keeps for the whole trial (a bias, a wrong mode) does not. Meaningful for a static grasp, i.e.
without a slip."""


def running_mean(n: int) -> EstimateSmoother:
    """The plain running mean of up to ``n`` poses: the policies' own estimate average
    (:class:`policies.base.EstimateSmoother`, the scripted planner's with raw EE detections)
    with a weight of ``max(1 / n, 1 / k)`` for the ``k``-th pose, i.e. ``1 / k``: positions
    averaged, rotations by the chordal mean of the averaged matrices."""
    return EstimateSmoother(1.0 / max(int(n), 1), running=True)


def mean_pose(H) -> np.ndarray:
    """The mean of poses ``(n, 4, 4)`` (:func:`running_mean`)."""
    H = np.asarray(H, dtype=float)
    if H.ndim != 3 or H.shape[1:] != (4, 4) or len(H) == 0:
        raise ValueError(f"poses must have shape (n, 4, 4) with n >= 1, got {H.shape}")
    m = running_mean(len(H))
    for h in H:
        out = m(h)
    return out


def _mean_errors(H_mean: np.ndarray, H_rel_true: np.ndarray) -> dict[str, float]:
    """:data:`MEAN_ERROR_KEYS` of a mean relative pose against the relative truth."""
    return {"mean_rel_pos_mm": 1e3 * float(np.linalg.norm(H_mean[:3, 3] - H_rel_true[:3, 3])),
            "mean_rel_rot_deg": math.degrees(float(rotation_angle(H_mean[:3, :3],
                                                                  H_rel_true[:3, :3])))}


def run_tracker(name: str, recording: Recording, seed: int, n_particles: int | None) -> list[Row]:
    """Replay a recording to a fresh tracker; one row per frame (see the module docstring).

    :param name: row label (``"pf"``, ``"cpfrp"``, ``"cpfrp_tuned"``, ...; :func:`build_tracker`).
    :param recording: the trial's :func:`record_sequence`.
    :param seed: the trial's seed; the tracker's generator is ``[seed, 11]``.
    :param n_particles: particles (``None``: the config's own).
    :raises regrasp_env.perception.TrackerError: the tracker returned an unusable estimate.
    """
    from regrasp_env.perception import TrackerError, check_estimate, tracking_errors

    tracker = build_tracker(name, recording, n_particles)
    rng = np.random.default_rng([seed, 11])
    rows = []
    rel_mean = running_mean(len(recording.frames))    # of frames 1..k (frame 0 alone at k = 0)
    for k, (frame, (H_true, H_rel_true)) in enumerate(
            zip(recording.frames, recording.truth, strict=True)):
        t0 = time.perf_counter()
        est = tracker.reset(frame, rng) if k == 0 else tracker.update(frame)
        ms = 1e3 * (time.perf_counter() - t0)
        try:
            check_estimate(est, name, k)
        except TrackerError as exc:
            raise TrackerError(f"{exc} (trial seed {seed})") from None
        errors = tracking_errors(est, H_true, H_rel_true, frame.H_c_e)
        if k == 1:
            rel_mean.reset()
        rows.append({"step": k, **to_display_units(errors),
                     **_mean_errors(rel_mean(est.H_e_n), H_rel_true),
                     "feasible": bool(est.feasible), "recovered": bool(est.recovered), "ms": ms})
    return rows


def run_reference(recording: Recording) -> list[Row]:
    """The ``reference`` row of a recording: per frame, the errors of the batch posterior of the
    static grasp given every frame so far (:func:`trackers.reference.reference_errors`, posterior
    mean, ``sigma_o`` = the recording's sigma_n), in the rows of :func:`run_tracker`.

    ``feasible`` is true (the posterior mean is a state of G, a contact grasp), ``recovered``
    false, and ``ms`` the batch computation's time divided by the frames. Meaningful for a
    recording without EE noise and without a slip (:func:`reference_problem`).

    :param recording: the trial's :func:`record_sequence`.
    """
    from trackers.reference import reference_errors

    t0 = time.perf_counter()
    errors = reference_errors(recording.frames, recording.truth, sigma_o=recording.level[2],
                              camera=recording.camera, radius=recording.needle_radius,
                              box=recording.box)
    ms = 1e3 * (time.perf_counter() - t0) / len(recording.frames)
    return [{"step": k, **to_display_units({key: float(v[k]) for key, v in errors.items()}),
             "feasible": True, "recovered": False, "ms": ms}
            for k in range(len(recording.frames))]


# ------------------------------------------------------------------------------------- slips
REACQUIRED_STEPS = 5
"""Consecutive steps within tolerance that count as re-acquired (:func:`reacquisition_steps`),
the slip's step the first that can count: a slip at step ``s`` can only be seen re-acquired in
a trial of at least ``s + REACQUIRED_STEPS - 1`` steps (:func:`min_steps_for_slip`)."""


def min_steps_for_slip(slip_step: int) -> int:
    """The fewest steps per trial in which a slip at ``slip_step`` can be re-acquired: the slip's
    step and the :data:`REACQUIRED_STEPS` - 1 after it."""
    return slip_step + REACQUIRED_STEPS - 1


def reacquisition_steps(rows: Sequence[Row], slip_step: int, pos_tol_mm: float,
                        rot_tol_deg: float) -> int | None:
    """Steps after the slip until the relative-pose error is back within tolerance for
    :data:`REACQUIRED_STEPS` consecutive steps.

    :param rows: one tracker's rows of one trial (``rel_pos_mm``, ``rel_rot_deg`` used).
    :param slip_step: the step at which the needle slipped.
    :param pos_tol_mm: relative position tolerance (mm).
    :param rot_tol_deg: relative orientation tolerance (deg).
    :return: the steps, or ``None`` if the error never settles within tolerance.
    """
    ok = [(r["rel_pos_mm"] <= pos_tol_mm and r["rel_rot_deg"] <= rot_tol_deg) for r in rows]
    for k in range(slip_step, len(ok) - REACQUIRED_STEPS + 1):
        if all(ok[k:k + REACQUIRED_STEPS]):
            return k - slip_step
    return None


def slip_result(rows: Sequence[Row], slip_step: int) -> dict[str, Any]:
    """Re-acquisition of one tracker in one trial: tolerances ``max(1 mm, 2x)`` and
    ``max(5 deg, 2x)`` the median relative error over the (up to) 20 steps before the slip.

    :param rows: one tracker's rows of one trial.
    :param slip_step: the step at which the needle slipped.
    :return: ``tol_mm``, ``tol_deg`` and ``steps`` (:func:`reacquisition_steps`).
    """
    pre = rows[max(1, slip_step - 20):slip_step]
    tol_p = max(1.0, 2 * float(np.median([r["rel_pos_mm"] for r in pre])))
    tol_r = max(5.0, 2 * float(np.median([r["rel_rot_deg"] for r in pre])))
    return {"tol_mm": tol_p, "tol_deg": tol_r,
            "steps": reacquisition_steps(rows, slip_step, tol_p, tol_r)}


# --------------------------------------------------------------------------------- experiment
@dataclass
class TrackingResult:
    """What :func:`run_experiment` measured.

    :param rows: every row of every tracker, trial and level.
    :param slips: per tracker and trial, :func:`slip_result` with ``tracker``, ``trial``,
        ``sigma_n`` and ``ee`` (empty without a slip).
    """

    rows: list[Row]
    slips: list[dict[str, Any]]


def run_experiment(cfg: TrackingConfig,
                   on_run: Callable[[], None] | None = None) -> TrackingResult:
    """Record every trial of every level once and replay it to every tracker (and the
    reference).

    :param cfg: the experiment.
    :param on_run: called after each tracker run (progress).
    """
    rows_all: list[Row] = []
    slips: list[dict[str, Any]] = []
    camera = cfg.camera()
    for ep, eo, kp in cfg.levels():
        for trial in range(cfg.trials):
            seed = cfg.seed + trial
            recording = record_sequence(seed, cfg.steps, kp, ep, eo, cfg.slip_step,
                                        cfg.keypoints, cfg.ee_filter, cfg.needle_radius_mm,
                                        camera)
            for name in cfg.rows():
                rows = (run_reference(recording) if name == REFERENCE
                        else run_tracker(name, recording, seed, cfg.n_particles))
                for r in rows:
                    r.update({"tracker": name, "trial": trial, "seed": seed,
                              "keypoint_noise_px": kp, "ee_pos_noise_mm": ep,
                              "ee_rot_noise_deg": eo})
                rows_all.extend(rows)
                if cfg.slip_step is not None:
                    slips.append({"tracker": name, "trial": trial, "sigma_n": kp, "ee": (ep, eo),
                                  **slip_result(rows, cfg.slip_step)})
                if on_run is not None:
                    on_run()
    return TrackingResult(rows_all, slips)


# ------------------------------------------------------------------------------------ reports
Summary = dict[tuple[str, float, float, float], dict[str, Any]]


def summarize(rows: Sequence[Row], trackers: Sequence[str], levels: Sequence[Level]) -> Summary:
    """Mean and std over trials of each trial's mean error (first frame excluded) and of each
    trial's median update time, and the share of feasible estimates.

    :param rows: rows of :func:`run_experiment`.
    :param trackers: tracker names to summarize.
    :param levels: noise levels to summarize.
    :return: ``{(tracker, sigma_ep, sigma_eo, sigma_n): {key: (mean, std), "feasible": share}}``
        for the :data:`~experiments.metrics.DISPLAY_ERROR_KEYS` and ``ms``, and for the
        :data:`MEAN_ERROR_KEYS` (over trials of their value at the trial's last frame: the error
        of the mean of all its estimates; rows without them, the reference's, left out); levels
        without rows left out.
    """
    out = {}
    for name in trackers:
        for lvl in levels:
            per_trial: dict[int, list[Row]] = {}
            for r in rows:
                if r["tracker"] == name and (r["ee_pos_noise_mm"], r["ee_rot_noise_deg"],
                                             r["keypoint_noise_px"]) == lvl:
                    per_trial.setdefault(r["trial"], []).append(r)
            if not per_trial:
                continue
            stats: dict[str, Any] = {}
            for key in (*DISPLAY_ERROR_KEYS, "ms"):
                means = [np.median([x[key] for x in v]) if key == "ms"
                         else np.mean([x[key] for x in v[1:]]) for v in per_trial.values()]
                stats[key] = (float(np.mean(means)), float(np.std(means)))
            for key in MEAN_ERROR_KEYS:      # the trial's mean estimate at its last frame
                last = [v[-1][key] for v in per_trial.values() if key in v[-1]]
                if last:
                    stats[key] = (float(np.mean(last)), float(np.std(last)))
            stats["feasible"] = float(np.mean([x["feasible"] for v in per_trial.values()
                                               for x in v]))
            cell = (name, *lvl)
            out[cell] = stats
    return out


def noise_note(cfg: TrackingConfig) -> str:
    """The sentence of ``summary.md`` that says which rows were told the noise (and what the
    ``reference`` row is)."""
    told = [t for t in cfg.trackers if tracker_spec(t)[1]]
    untold = [t for t in cfg.trackers if not tracker_spec(t)[1]]
    parts = []
    if told:
        parts.append("Told the recording's noise (keypoint_noise_px = sigma_n, ee_pos_noise_m = "
                     "sigma_ep, ee_rot_noise_rad = sigma_eo): " + ", ".join(told) + ".")
    if untold:
        parts.append(("Not told the noise: " if told else "No tracker was told the noise: ")
                     + ", ".join(untold) + ".")
    if cfg.reference:
        parts.append("reference: the batch posterior of the static grasp on the same detections "
                     "(trackers.reference, posterior mean, sigma_o = sigma_n), the data's limit; "
                     "its ms/frame is the batch computation's time per frame.")
    return " ".join(parts)


def trial_scenes_line(cfg: TrackingConfig) -> str:
    """The stamp of the scenes the experiment's trials start from
    (:func:`experiments.report.reset_scenes_line` of its seeds, needle and camera)."""
    from experiments.report import reset_scenes_line

    return reset_scenes_line(range(cfg.seed, cfg.seed + cfg.trials), cfg.needle_radius_mm,
                             cfg.camera_fov_deg)


def particles(cfg: TrackingConfig) -> dict[str, int]:
    """The particles each tracker row runs with (:func:`build_tracker`): the experiment's
    ``n_particles``, else its tracker config's own."""
    from trackers import load_config

    return {label: cfg.n_particles if cfg.n_particles is not None
            else int(load_config(tracker_spec(label)[0]).n_particles)
            for label in cfg.trackers}


def markdown(summary: Summary, cfg: TrackingConfig) -> str:
    """``summary.md``: per EE-noise level and error, a table of trackers x keypoint noise, and
    the update time and feasible share per tracker; the title gives the particles the trackers
    ran with (:func:`particles`; per tracker when they differ).

    :param summary: :func:`summarize` of the experiment.
    :param cfg: the experiment.
    """
    radius = ("" if cfg.needle_radius_mm == DEFAULT_NEEDLE_RADIUS_MM
              else f", needle radius {cfg.needle_radius_mm:g} mm")
    camera = cfg.camera()
    if camera is not None:
        radius += f", camera field of view {camera.fov_deg:g} deg (f = {camera.focal_px:.0f} px)"
    counts = particles(cfg)
    if len(set(counts.values())) == 1:
        n_text = f"{next(iter(counts.values()))} particles"
    else:
        n_text = "particles: " + " / ".join(f"{t} {n}" for t, n in counts.items())
    lines = [f"# Tracking errors ({cfg.trials} trials x {cfg.steps} steps, "
             f"{n_text}{radius}; mean +- std over trials of the "
             f"per-trial mean error, first frame excluded)", "", noise_note(cfg), ""]
    levels = cfg.levels()
    ee_levels = sorted({lvl[:2] for lvl in levels})
    kps = sorted({lvl[2] for lvl in levels})
    for ep, eo in ee_levels:
        tables = [(key, ERROR_TITLES[key]) for key in DISPLAY_ERROR_KEYS]
        if cfg.slip_step is None:     # the mean of the estimates: a static grasp only
            tables += [(key, f"{MEAN_ERROR_TITLES[key]}, frames 1-{cfg.steps} averaged")
                       for key in MEAN_ERROR_KEYS]
        for key, title in tables:
            lines += _level_table(summary, cfg, key, f"{title}; EE noise {ep:g} mm, {eo:g} deg",
                                  (ep, eo), kps)
    lines += ["**update time per stereo frame (ms, median) and share of feasible estimates**", "",
              "| tracker | ms/frame | feasible |", "|---|---|---|"]
    for name in cfg.rows():
        ss = [v for k, v in summary.items() if k[0] == name]
        if ss:
            lines.append(f"| {name} | {np.median([s['ms'][0] for s in ss]):.2f} | "
                         f"{np.mean([s['feasible'] for s in ss]):.2f} |")
    lines += ["", trial_scenes_line(cfg)]
    return "\n".join(lines) + "\n"


MEAN_ERROR_TITLES: dict[str, str] = {
    "mean_rel_pos_mm": "position error relative to the EE of the trial's mean estimate (mm)",
    "mean_rel_rot_deg": "orientation error relative to the EE of the trial's mean estimate (deg)",
}


def _level_table(summary: Summary, cfg: TrackingConfig, key: str, title: str,
                 ee: tuple[float, float], kps: Sequence[float]) -> list[str]:
    """The lines of one table of ``summary.md``: trackers x keypoint noise at EE-noise level
    ``ee``, each cell ``key``'s mean +- std ("-" where the cell or the key is missing)."""
    lines = [f"**{title}**", "",
             "| tracker | " + " | ".join(f"sigma_n {k:g} px" for k in kps) + " |",
             "|---|" + "---|" * len(kps)]
    for name in cfg.rows():
        cells = []
        for kp in kps:
            s = summary.get((name, *ee, kp), {}).get(key)
            cells.append("-" if s is None else f"{s[0]:.2f} +- {s[1]:.2f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines + [""]


_PLOT_LABELS = {"pos_mm": "position error (mm)", "rot_deg": "orientation error (deg)",
                "rel_pos_mm": "relative position error (mm)",
                "rel_rot_deg": "relative orientation error (deg)"}


def plot(path: pathlib.Path, summary: Summary, cfg: TrackingConfig) -> None:
    """``errors.png``: each error against keypoint noise (log scale), a row per EE-noise level.

    :param path: the image to write.
    :param summary: :func:`summarize` of the experiment.
    :param cfg: the experiment.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = cfg.levels()
    ee_levels = sorted({lvl[:2] for lvl in levels})
    kps = sorted({lvl[2] for lvl in levels})
    fig, axes = plt.subplots(len(ee_levels), 4, figsize=(16, 3.4 * len(ee_levels)),
                             squeeze=False)
    for i, (ep, eo) in enumerate(ee_levels):
        for j, key in enumerate(DISPLAY_ERROR_KEYS):
            ax = axes[i][j]
            for name in cfg.rows():
                ys = [summary.get((name, ep, eo, k)) for k in kps]
                x = [k for k, s in zip(kps, ys, strict=True) if s]
                m = np.array([s[key][0] for s in ys if s])
                e = np.array([s[key][1] for s in ys if s])
                # log axes: the lower bar stops short of zero
                ax.errorbar(x, m, yerr=[np.minimum(e, 0.9 * m), e], marker="o", capsize=3,
                            label=name)
            ax.set_yscale("log")
            ax.set_xlabel("keypoint noise sigma_n (px)")
            ax.set_ylabel(_PLOT_LABELS[key])
            ax.set_title(f"EE noise {ep:g} mm, {eo:g} deg")
            ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def slip_markdown(slips: Sequence[dict[str, Any]], cfg: TrackingConfig) -> str:
    """``slip.md``: per tracker, the trials that re-acquired the needle and the steps it took.

    :param slips: :attr:`TrackingResult.slips`.
    :param cfg: the experiment (with a ``slip_step``).
    """
    lines = [f"# Re-acquisition after a slip at step {cfg.slip_step}", "",
             "Steps until the relative-pose error is back within max(1 mm, 2x the pre-slip "
             f"median) and max(5 deg, 2x) for {REACQUIRED_STEPS} consecutive steps.", "",
             "| tracker | trials | re-acquired | median steps | max steps |",
             "|---|---|---|---|---|"]
    for name in cfg.trackers:
        rs = [r["steps"] for r in slips if r["tracker"] == name]
        ok = [s for s in rs if s is not None]
        lines.append(f"| {name} | {len(rs)} | {len(ok)} | "
                     f"{np.median(ok) if ok else float('nan'):.0f} | "
                     f"{max(ok) if ok else float('nan')} |")
    lines += ["", trial_scenes_line(cfg)]
    return "\n".join(lines) + "\n"


def write_steps_csv(path: pathlib.Path, rows: Sequence[Row]) -> None:
    """``steps.csv``: one line per row, columns in the rows' key order (a column a row lacks,
    such as the reference row's :data:`MEAN_ERROR_KEYS`, left empty).

    :param path: the file to write.
    :param rows: :attr:`TrackingResult.rows` (not empty).
    """
    fields = list(dict.fromkeys(k for r in rows for k in r))   # every row's keys, in order
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=fields, restval="")
        w.writeheader()
        w.writerows(rows)


def write_reports(out: pathlib.Path, cfg: TrackingConfig,
                  result: TrackingResult) -> tuple[str, str | None]:
    """Write ``steps.csv``, ``summary.md``, ``errors.png`` (and ``slip.md``) into ``out``, all
    or none: each under a temporary name, moved into place together when all are complete
    (:class:`experiments.store.Staging`), so a write stopped halfway (Ctrl-C, an error) leaves
    none of them and an earlier run's as they were.

    :param out: the output directory (made if needed).
    :param cfg: the experiment.
    :param result: :func:`run_experiment` of it.
    :return: the texts of ``summary.md`` and ``slip.md`` (``None`` without a slip).
    """
    summary = summarize(result.rows, cfg.rows(), cfg.levels())
    text = markdown(summary, cfg)
    slip_text = None if cfg.slip_step is None else slip_markdown(result.slips, cfg)
    with Staging() as stage:
        write_steps_csv(stage.file(out / "steps.csv"), result.rows)
        stage.file(out / "summary.md").write_text(text, encoding="utf-8")
        plot(stage.file(out / "errors.png"), summary, cfg)
        if slip_text is not None:
            stage.file(out / "slip.md").write_text(slip_text, encoding="utf-8")
        else:                     # an earlier run's with a slip is not this run's
            stage.remove(out / "slip.md")
    return text, slip_text


OUTPUT_FILES: tuple[str, ...] = ("steps.csv", "summary.md", "errors.png", "slip.md")
"""The files the experiment writes into its output directory."""
