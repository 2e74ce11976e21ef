"""``NeedleRegrasp-v0``: bimanual PSM needle handover with noisy perception (Gymnasium API).

PSM1 holds a suture needle at an unknown grasp in G; PSM2 must grasp it at a goal needle point and
PSM1 must release it. The policy sees exact joint states, *detected* (noisy) camera-frame
end-effector poses, noisy stereo keypoints and a needle estimate filled by a tracker; the true
needle pose appears only in ``info``.

The environment is a composition of parts, each with a narrow interface (panda-gym's
``RobotTaskEnv`` shape):

==============================================  ===============================================
part                                            role
==============================================  ===============================================
:class:`regrasp_env.psm.Psm` (two)              exact kinematic arms (dVRK kinematics), jaws
:class:`regrasp_env.task.SceneSampler`          the reset scene (grasp, needle pose, goal)
:class:`regrasp_env.task.GraspJudge`            clamps, collisions, success, failure reasons
:class:`regrasp_env.sensor.Sensor`              detected EE poses and stereo keypoints
                                                (a :class:`~regrasp_env.perception.Measurement`)
an estimator (``tracker=``)                     the needle estimate (a tracker or the oracle)
:func:`regrasp_env.observation.assemble`        the observation dict (its layout is defined
                                                there)
:class:`regrasp_env.scene.StereoScene`          PyBullet, for rendering and rendered keypoints
==============================================  ===============================================

:meth:`NeedleRegraspEnv.step` is a template (Gymnasium-Robotics' ``RobotEnv.step``): check the
action -> set it (arm motion) -> simulate (slip, needle carried) -> judge (jaws, clamp drift,
collisions) -> sense and track -> observe -> outcome -> reward. Actions are laid out in
:mod:`regrasp_env.actions`; the observation in :mod:`regrasp_env.observation`; the rules of the
task in :mod:`regrasp_env.task`.

Rendering (``render_mode="rgb_array"``): :meth:`NeedleRegraspEnv.render` returns the stereo pair,
left and right side by side, ``(H, 2 W, 3)`` uint8, as of the last reset or step;
``render_overlay`` draws the detected keypoints (green; filled if visible, hollow if flagged
invisible), the tracker's estimated needle (magenta) and, on request, the true needle (amber).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from regrasp_env import actions as act
from regrasp_env import geometry as geo
from regrasp_env import observation as ob
from regrasp_env import render as rd
from regrasp_env.camera import StereoCamera
from regrasp_env.config import ConfigError
from regrasp_env.noise import NOISE_MAXIMA, NoiseModel
from regrasp_env.perception import (
    Estimator,
    Measurement,
    NeedleEstimate,
    check_estimate,
    tracking_errors,
)
from regrasp_env.psm import Psm
from regrasp_env.scene import StereoScene, ToolModel
from regrasp_env.sensor import EE_FILTERS, KEYPOINT_MODES, Sensor
from regrasp_env.task import (
    JAW_SETPOINT_MIN,
    EpisodeState,
    GraspCandidates,
    GraspJudge,
    JudgeConfig,
    SceneLayout,
    SceneSampler,
    home_configuration,
)

__all__ = ["NeedleRegraspEnv", "Oracle", "EE_FILTERS", "KEYPOINT_MODES"]


NEEDLE_RADIUS_RANGE = (3.0e-3, 30.0e-3)
"""Needle radii (m) for which reset finds scenes: below 3 mm the two tools cannot both reach
the short arc without touching; above 30 mm the needle no longer fits the camera's view."""
WIRE_RADIUS_MAX = 0.5e-3
"""Largest wire radius (m): PSM1's shut fingers must keep clear of the wire beside its clamp, and
with the shipped jaw reset stops finding such scenes for the default needle between 0.6 and
0.65 mm (and for a 3 mm needle already below 0.5 mm in some seeds)."""
COPY_REFUSED = ("NeedleRegraspEnv cannot be copied or pickled: it owns PyBullet connections, "
                "which a copy would share (closing or collecting either disconnects both); make "
                "another one instead: gym.make(env.spec) or NeedleRegraspEnv(**the same kwargs)")
BASE_DRAWS = 16
"""Draws of jittered arm bases per reset before it gives up (``SceneLayout.base_jitter_*``)."""
REWARD_TYPES = ("sparse", "dense")
INFO_LEVELS = ("lean", "full")


def _real(name: str, value: Any) -> float:
    """A real number (ints and floats, numpy's included; not bools, strings or complex)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {value!r} "
                         f"({type(value).__name__})")
    return float(value)


def _check_nonneg(name: str, value: Any, positive: bool = False) -> float:
    v = _real(name, value)
    if not math.isfinite(v) or v < 0 or (positive and v == 0):
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, "
                         f"got {value!r}")
    return v


def _check_noise(name: str, value: Any) -> float:
    v = _check_nonneg(name, value)
    top = NOISE_MAXIMA[name]
    if v > top:
        unit, why = {"keypoint_noise_px": ("px", "the keypoints no longer tell the needle's pose"),
                     "ee_pos_noise_m": ("m", "the value is most likely in millimetres"),
                     "ee_rot_noise_rad": ("rad", "the value is most likely in degrees")}[name]
        raise ValueError(f"{name} must be at most {top:g} {unit} (regrasp_env.noise; past it "
                         f"{why}), got {value!r}")
    return v


def _check_int(name: str, value: Any, low: int = 1) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) \
            or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _check_flag(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def _copy_obs(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in obs.items()}


def _per_info(info: Any, fn: Callable[[dict], bool]) -> Any:
    """``fn(info)`` of one step's info dict, or a bool array of ``fn`` over a batch of them (a
    sequence or an object array of dicts, as HER hands ``compute_reward``), of the batch's
    shape."""
    if isinstance(info, dict):
        return fn(info)
    infos = np.asarray(info, dtype=object)
    return np.vectorize(fn, otypes=[bool])(infos) if infos.size else np.zeros(infos.shape, bool)


class NeedleRegraspEnv(gym.Env):
    """Bimanual needle regrasp. See the module docstring; constructor arguments are validated.

    :param needle_radius: needle radius (m).
    :param keypoint_noise_px: ``sigma_n`` (px).
    :param ee_pos_noise_m: ``sigma_ep`` (m).
    :param ee_rot_noise_rad: ``sigma_eo`` (rad).
    :param tracker: ``None`` (estimate block zero, flagged invalid), ``"oracle"`` (true relative
        pose), or an :class:`~regrasp_env.perception.Estimator` (a tracker, as the tracker
        wrapper installs it). Every estimate it returns is checked
        (:func:`regrasp_env.perception.check_estimate`): ``reset`` and ``step`` raise
        :class:`~regrasp_env.perception.TrackerError` on one that is not a finite rigid pose
        (the episode cannot go on: ``reset`` before the next step).
    :param max_episode_steps: episode length; the registered env adds a ``TimeLimit`` of the same.
    :param goal_tolerance: success tolerance (m of arc) between PSM2's grasp and the goal point
        (:attr:`regrasp_env.task.JudgeConfig.goal_tolerance`; overrides ``judge``'s).
    :param reward_tolerance: distance (m) under which achieved and desired goals match.
    :param wire_radius: radius of the needle's wire (m).
    :param slip_step: if set, the needle slips in PSM1's jaws at this step to a new grasp in G.
    :param box: the grasp box G.
    :param camera: the stereo endoscope.
    :param layout: the scene layout (:class:`regrasp_env.task.SceneLayout`).
    :param judge: the judge's thresholds (:class:`regrasp_env.task.JudgeConfig`).
    :param render_mode: ``None`` or ``"rgb_array"`` (:meth:`render` returns the stereo pair).
    :param keypoints: ``"projected"`` (analytic, default), ``"rendered"`` (from the rendered
        images' segmentation) or ``"detector"`` (the learned detector on the rendered images);
        see :mod:`regrasp_env.sensor`.
    :param render_overlay: what :meth:`render` draws over the images: ``False``, ``True``
        (detected keypoints and the tracker's estimated needle), or layer names from
        ``("keypoints", "estimate", "truth")`` (``"all"``: all three).
    :param ee_filter: ``"none"`` (default, the paper's setting: every step reports a fresh noisy
        detection of each end-effector) or ``"kinematic"``: each arm's base (RCM) is fixed in the
        camera frame and its joints are read exactly, so every detection is a sample of the base
        pose; the reported detection is the running estimate of the base composed with
        ``fk(q)`` (:class:`regrasp_env.ee_filter.KinematicEEFilter`). Its error shrinks with the
        episode's length; trackers and policies see it instead of the raw detection.
    :param detector: with ``keypoints="detector"``: a detector checkpoint path or a
        :class:`regrasp_env.detector.Detector` (``None``: the committed checkpoint).
    :param reward_type: ``"sparse"`` (default: 0 when the achieved goal meets the desired one,
        else -1) or ``"dense"`` (minus the distance between the goal points, minus the reward
        tolerance while the handover flag is missing).
    :param end_on_failure: ``False`` (default): a failure leaves the episode in an absorbing
        failed state (nothing moves, reward -1) until its length; ``True``: the failure ends it
        (``terminated``), for evaluation runs.
    :param info_level: ``"lean"`` (default: ``is_success``, ``failure_reason``, ``steps``,
        ``holder``, ``holds``, ``tracker``) or ``"full"`` (also the true poses, the estimate and
        its tracking errors, for evaluation).
    :param goal_in_observation: append the goal copies to the observation vector
        (:data:`regrasp_env.observation.LAYOUT_WITH_GOAL`); off by default (HER relabels goals).
    :param tool_collisions: judge contacts between the two tools (PyBullet closest points on
        the URDF's collision shapes) as collisions (default ``True``).
    :param base_jitter_pos_m: if set, overrides ``layout.base_jitter_pos``: every reset moves
        each arm's remote centre of motion, and PSM2's home tool tip, by a uniform offset within
        this (m) per axis.
    :param base_jitter_rot_rad: if set, overrides ``layout.base_jitter_rot``: every reset also
        turns each arm's base frame, and PSM2's home tool pose, about a random axis by up to
        this (rad) (:meth:`regrasp_env.task.SceneLayout.jittered_rig`). Both default to 0
        (the same rig in every episode, the setting of the paper and of Table I). With the rig
        fixed, the exact joints determine the arms' relative pose across episodes, so a policy
        that learns over many episodes can learn the camera-to-arm calibration instead of
        relying on the detections; a jittered rig takes that away, as a new set-up of the arms
        does on a real dVRK (``docs/results/rig.md``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, needle_radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                 keypoint_noise_px: float = 0.0, ee_pos_noise_m: float = 0.0,
                 ee_rot_noise_rad: float = 0.0, tracker: Any = None,
                 max_episode_steps: int = 150, goal_tolerance: float | None = None,
                 reward_tolerance: float = 2.5e-3, wire_radius: float = geo.WIRE_RADIUS,
                 slip_step: int | None = None, box: geo.GraspBox | None = None,
                 camera: StereoCamera | None = None, layout: SceneLayout | None = None,
                 judge: JudgeConfig | None = None,
                 render_mode: str | None = None, keypoints: str = "projected",
                 render_overlay: Any = False, ee_filter: str = "none",
                 reward_type: str = "sparse", end_on_failure: bool = False,
                 info_level: str = "lean", goal_in_observation: bool = False,
                 tool_collisions: bool = True, detector: Any = None,
                 base_jitter_pos_m: float | None = None,
                 base_jitter_rot_rad: float | None = None) -> None:
        super().__init__()
        # ------------------------------------------------------------ validated settings
        self.needle_radius = _check_nonneg("needle_radius", needle_radius, positive=True)
        lo_r, hi_r = NEEDLE_RADIUS_RANGE
        if not lo_r <= self.needle_radius <= hi_r:
            raise ValueError(f"needle_radius must be between {lo_r * 1e3:g} mm and "
                             f"{hi_r * 1e3:g} mm (the range in which reset finds scenes; the "
                             f"argument is in metres: {lo_r:g} to {hi_r:g}), got "
                             f"{self.needle_radius:g} m = {self.needle_radius * 1e3:g} mm")
        noise = NoiseModel(_check_noise("keypoint_noise_px", keypoint_noise_px),
                           _check_noise("ee_pos_noise_m", ee_pos_noise_m),
                           _check_noise("ee_rot_noise_rad", ee_rot_noise_rad))
        self.max_episode_steps = _check_int("max_episode_steps", max_episode_steps)
        if reward_type not in REWARD_TYPES:
            raise ValueError(f"reward_type must be one of {REWARD_TYPES}, got {reward_type!r}")
        self.reward_type = reward_type
        if info_level not in INFO_LEVELS:
            raise ValueError(f"info_level must be one of {INFO_LEVELS}, got {info_level!r}")
        self.info_level = info_level
        self.end_on_failure = _check_flag("end_on_failure", end_on_failure)
        self.goal_in_observation = _check_flag("goal_in_observation", goal_in_observation)
        self.tool_collisions = _check_flag("tool_collisions", tool_collisions)
        judge_cfg = judge or JudgeConfig()
        if not isinstance(judge_cfg, JudgeConfig):
            raise ValueError(f"judge must be a regrasp_env.task.JudgeConfig, got {judge!r}")
        if goal_tolerance is not None:
            judge_cfg = judge_cfg.replace(
                goal_tolerance=_check_nonneg("goal_tolerance", goal_tolerance, positive=True))
        self.reward_tolerance = _check_nonneg("reward_tolerance", reward_tolerance, positive=True)
        self.wire_radius = _check_nonneg("wire_radius", wire_radius, positive=True)
        if self.wire_radius > WIRE_RADIUS_MAX:
            raise ValueError(f"wire_radius must be at most {WIRE_RADIUS_MAX * 1e3:g} mm (the "
                             f"argument is in metres: {WIRE_RADIUS_MAX:g}), got "
                             f"{self.wire_radius:g} m = {self.wire_radius * 1e3:g} mm")
        self.slip_step = None if slip_step is None else _check_int("slip_step", slip_step)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.render_layers = rd.parse_overlay(render_overlay)
        self.box = geo.DEFAULT_BOX if box is None else box
        if not isinstance(self.box, geo.GraspBox):
            raise ValueError(f"box must be a regrasp_env.geometry.GraspBox, got {box!r}")
        self.camera = StereoCamera() if camera is None else camera
        if not isinstance(self.camera, StereoCamera):
            raise ValueError(f"camera must be a regrasp_env.camera.StereoCamera, got {camera!r}")
        self.layout = layout or SceneLayout()
        if not isinstance(self.layout, SceneLayout):
            raise ValueError(f"layout must be a regrasp_env.task.SceneLayout, got {layout!r}")
        for kwarg, field_name, value in (
                ("base_jitter_pos_m", "base_jitter_pos", base_jitter_pos_m),
                ("base_jitter_rot_rad", "base_jitter_rot", base_jitter_rot_rad)):
            if value is not None:
                try:
                    self.layout = self.layout.replace(**{field_name: value})
                except ConfigError as e:
                    raise ValueError(f"{kwarg}: {e}") from None
        # the PSM2 grasps a reset scene must admit (at the scene depth, not the planner's)
        self.scene_candidates = GraspCandidates(d=geo.SCENE_GRASP_DEPTH)

        # ------------------------------------------------------------------------ parts
        H1, H2 = self.layout.bases(self.camera)
        self.psms = (Psm("psm1", H1), Psm("psm2", H2))
        self.scene = StereoScene(self.camera, self.psms, self.needle_radius, self.wire_radius)
        self.tools = ToolModel((H1, H2))
        self.sensor = Sensor(self.camera, noise, self.needle_radius, keypoints, ee_filter,
                             scene=self.scene, detector=detector)
        self.sampler = SceneSampler(self.layout, self.box, self.camera, self.needle_radius,
                                    self.wire_radius, self.scene_candidates,
                                    tools=self.tools if self.tool_collisions else None)
        self.judge = GraspJudge(judge_cfg, self.needle_radius, self.wire_radius)
        self._home_q2 = home_configuration(self.layout, self.camera, self.psms[1])
        self._prior = self.box.centre_needle_pose(self.needle_radius)
        self.estimator: Estimator | None = None
        self.tracker_name = "none"
        try:
            self.set_tracker(tracker)
        except BaseException:
            self.close()                      # the PyBullet connections opened above
            raise

        lo, hi = ob.bounds(self.goal_in_observation)
        glo, ghi = ob.goal_bounds()
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(lo, hi, dtype=np.float32),
            "achieved_goal": spaces.Box(glo, ghi, dtype=np.float32),
            "desired_goal": spaces.Box(glo, ghi, dtype=np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, shape=(act.ACTION_SIZE,), dtype=np.float32)
        self.state = EpisodeState()
        self._measurement: Measurement | None = None
        self._estimate: NeedleEstimate | None = None
        self._last_obs: dict[str, np.ndarray] | None = None
        self._closed = False

    def set_max_episode_steps(self, steps: int) -> None:
        """Set the episode length (the env truncates there; ``gym.make(..., max_episode_steps=
        N)`` calls this with ``N``, see :mod:`regrasp_env.registration`)."""
        self.max_episode_steps = _check_int("max_episode_steps", steps)

    # ---------------------------------------------------------------------------- config
    @property
    def noise(self) -> NoiseModel:
        return self.sensor.noise

    @property
    def keypoints_mode(self) -> str:
        return self.sensor.keypoints_mode

    @property
    def ee_filter(self) -> str:
        return self.sensor.ee_filter

    @property
    def goal_tolerance(self) -> float:
        return self.judge.config.goal_tolerance

    def set_tracker(self, tracker: Any) -> None:
        """Install the needle estimator: None, "oracle", or an
        :class:`~regrasp_env.perception.Estimator` (e.g. a :class:`trackers.Tracker`)."""
        if tracker is None or (isinstance(tracker, str) and tracker.lower() == "none"):
            self.estimator, self.tracker_name = None, "none"
        elif isinstance(tracker, str) and tracker.lower() == "oracle":
            self.estimator, self.tracker_name = Oracle(self), "oracle"
        elif isinstance(tracker, str):
            raise ValueError(
                f"tracker {tracker!r}: NeedleRegraspEnv itself knows only None and 'oracle'; "
                "use gymnasium.make('NeedleRegrasp-v0', tracker=...) or "
                "trackers.wrapper.TrackerWrapper for particle-filter trackers")
        elif hasattr(tracker, "reset") and hasattr(tracker, "update"):
            _claim(tracker, self)
            self.estimator = tracker
            self.tracker_name = getattr(tracker, "name", type(tracker).__name__)
        else:
            raise ValueError(f"tracker must be None, 'oracle' or an estimator, got {tracker!r}")

    # ---------------------------------------------------------------------------- state
    @property
    def H_c_n(self) -> np.ndarray:
        """True needle pose in the camera frame."""
        return self.state.H_c_n

    @property
    def true_grasp_state(self) -> np.ndarray:
        """True grasp state of PSM1 (changes only with a slip)."""
        return self.state.grasp_state

    @property
    def measurement(self) -> Measurement | None:
        """The perception of the last reset or step (detected EE poses, noisy keypoints): what a
        tracker consumes. Offline tracking experiments replay these."""
        return self._measurement

    @property
    def estimate(self) -> NeedleEstimate | None:
        """The needle estimate of the last reset or step (``None`` without a tracker)."""
        return self._estimate

    @property
    def sim(self):
        """The PyBullet scene (one ``BulletClient`` in DIRECT mode), synchronised on access."""
        if self._closed:
            raise RuntimeError("environment is closed")
        return self.scene.sync(self.state.H_c_n)

    def relative_needle(self, k: int) -> np.ndarray:
        """True needle pose relative to arm ``k``'s end-effector."""
        return self.state.needle_in(self.psms[k])

    # ----------------------------------------------------------------------------- reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self._closed:
            raise RuntimeError("environment is closed; make a new one")
        super().reset(seed=seed)
        psm1, psm2 = self.psms
        if self.layout.jitters_bases:
            self._place_bases()
        scene = self.sampler.sample(self.np_random, psm1, psm2, self._home_q2)
        clamp = self.judge.rest_angle(psm1, scene.H_e1_n)
        psm1.set_state(scene.q1, clamp, jaw_setpoint=JAW_SETPOINT_MIN)  # squeezing the wire
        self.state = EpisodeState(alpha_goal=scene.alpha_goal, holder=0,
                                  H_e_n=[scene.H_e1_n, None], clamp_ref=[scene.H_e1_n, None],
                                  clamp_angle=[clamp, math.nan], holds=[True, False],
                                  grasp_alpha=[float(scene.grasp_state[0]), math.nan],
                                  H_c_n=scene.H_c_n, grasp_state=scene.grasp_state)
        self.sensor.reset()
        self._measurement = self._sense()
        if self.estimator is not None:   # (tracker=None draws nothing: see regrasp_env.sensor)
            est_rng = np.random.default_rng(int(self.np_random.integers(0, 2**63 - 1)))
            self._estimate = check_estimate(self.estimator.reset(self._measurement, est_rng),
                                            self.tracker_name, 0)
        else:
            self._estimate = None
        obs = self._get_obs()
        self._last_obs = _copy_obs(obs)       # the caller may change what it is handed
        return obs, self._info(ik_failed=(False, False))

    def _place_bases(self) -> None:
        """Draw this episode's rig (``layout.base_jitter_pos`` / ``base_jitter_rot``: the arms'
        bases and PSM2's home tool pose) and move the arms and their collision model there; a
        draw from which PSM2 cannot reach its home is drawn again."""
        for _ in range(BASE_DRAWS):
            H1, H2, H_home = self.layout.jittered_rig(self.camera, self.np_random)
            self.psms[0].set_base(H1)
            self.psms[1].set_base(H2)
            try:
                self._home_q2 = home_configuration(self.layout, self.camera, self.psms[1],
                                                   H_home)
            except RuntimeError:
                continue
            self.tools.set_bases(H1, H2)
            self.scene.place_arms()
            return
        raise RuntimeError(f"PSM2 reached its home in none of {BASE_DRAWS} jittered rigs; "
                           f"reduce base_jitter_pos_m / base_jitter_rot_rad")

    # ------------------------------------------------------------------------------ step
    def step(self, action):
        """One step (Gymnasium-Robotics' template): check the action -> set it -> simulate ->
        judge -> sense and track -> observe -> outcome -> reward.

        A failure (collision, drop, handover at the wrong point) leaves the episode in an
        absorbing failed state: nothing moves any more, the observation stays the last one and
        the reward is -1, until the episode's length (``truncated``), unless ``end_on_failure``
        ends it at once. Only a success terminates."""
        if self._closed:
            raise RuntimeError("environment is closed; make a new one")
        if self._last_obs is None:
            raise RuntimeError("call reset() before step(): the environment has no episode yet")
        a = self._check_action(action)
        st = self.state
        st.steps += 1
        ik_failed = (False, False)
        if st.over:                                  # absorbing: the failed state stays
            obs = _copy_obs(self._last_obs)
        else:
            ik_failed = self._set_action(a)
            self._simulate()
            self._judge(a)
            self._measurement = self._sense()
            if self.estimator is not None:
                self._estimate = check_estimate(self.estimator.update(self._measurement),
                                                self.tracker_name, st.steps)
            obs = self._get_obs()
            self._last_obs = _copy_obs(obs)
        if st.steps >= self.max_episode_steps and not st.over:
            st.fail(self.judge.classify_end(st))     # the episode's length is reached
        info = self._info(ik_failed=ik_failed)
        terminated = self.compute_terminated(obs["achieved_goal"], obs["desired_goal"], info)
        truncated = self.compute_truncated(obs["achieved_goal"], obs["desired_goal"], info)
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        return obs, reward, terminated, truncated, info

    @staticmethod
    def _check_action(action: Any) -> np.ndarray:
        arr = np.asarray(action)
        if arr.shape != (act.ACTION_SIZE,):
            raise ValueError(f"action must have shape ({act.ACTION_SIZE},), got shape "
                             f"{arr.shape}")
        if arr.dtype.kind not in "fiu":
            raise ValueError(f"action must be real numbers, got dtype {arr.dtype}")
        a = arr.astype(float)
        if not np.all(np.isfinite(a)):
            raise ValueError("action contains NaN or inf")
        return np.clip(a, -1.0, 1.0)

    # ------------------------------------------------------------------- step callbacks
    def _set_action(self, a: np.ndarray) -> tuple[bool, bool]:
        """Move each arm by its ego-centric motion (exact; a goal beyond a joint limit is clamped
        onto it, see :meth:`Psm.servo`; such a step counts as an IK failure: its pose is not
        reached)."""
        ik_failed = [False, False]
        for k, psm in enumerate(self.psms):
            u = a[act.motion(k)]
            if np.any(u != 0.0):
                ik_failed[k] = not psm.servo(psm.H_c_e @ act.displacement(u)).success
        if ik_failed[1]:
            self.state.ik_failures += 1
        return ik_failed[0], ik_failed[1]

    def _simulate(self) -> None:
        """The world's own motion: an optional slip in PSM1's jaws, the needle carried along."""
        st = self.state
        if self.slip_step is not None and st.steps == self.slip_step and st.holds[0]:
            s = self.box.sample(self.np_random)
            st.H_e_n[0] = geo.invert_transform(geo.state_to_pose(s, self.needle_radius))
            st.clamp_ref[0] = st.H_e_n[0]
            st.grasp_alpha[0] = float(s[0])
            st.grasp_state = s
            st.clamp_angle[0] = self.judge.rest_angle(self.psms[0], st.H_e_n[0])
            self.psms[0].jaw = st.clamp_angle[0]
        st.carry_needle(self.psms)

    def _judge(self, a: np.ndarray) -> None:
        """Jaws, clamps, handover, clamp drift, wire and tool collisions on the true state."""
        st = self.state
        for k in range(act.N_ARMS):
            self.judge.jaw_step(st, self.psms, k, act.jaw_rate(a, k))
        self.judge.check_second_grasp_drift(st, self.psms)
        st.carry_needle(self.psms)
        self.judge.check_collision(st, self.psms)
        if self.tool_collisions and not st.over:
            p1, p2 = self.psms
            if (self.tools.distance(p1.q, p1.jaw, p2.q, p2.jaw)
                    < self.judge.config.tool_contact_tol):
                st.fail("collision", "the tools touch")

    def _sense(self) -> Measurement:
        """This step's measurement, with PSM1 as its holder in every step: the estimate is the
        needle relative to PSM1 for the whole episode, as the observation's ``est_*`` block,
        both goals and the oracle take it. The episode is over in the step PSM1 lets go (a
        handover, or a failure), and in that last frame the needle is where PSM1 let go of it,
        settled in PSM2's seat within the second clamp's drift limits
        (:meth:`regrasp_env.task.GraspJudge.check_second_grasp_drift`). Measured with PSM2 as the
        holder there, a tracker would weigh its grasp in PSM1's jaw against PSM2's pose, and the
        observation would give that estimate as relative to PSM1."""
        return self.sensor.sense(self.psms, self.state.H_c_n, 0, self.np_random)

    def _get_obs(self) -> dict[str, np.ndarray]:
        st = self.state
        m = self._measurement
        assert m is not None
        handover = bool(st.holds[1] and not st.holds[0]) and st.done_reason is None
        return ob.assemble(np.stack([p.q for p in self.psms]),
                           np.array([p.jaw for p in self.psms]),
                           np.array([p.jaw_setpoint for p in self.psms]), m, self._estimate,
                           self._prior, st.alpha_goal, self.needle_radius,
                           (self.camera.width, self.camera.height), handover=handover,
                           goal_in_observation=self.goal_in_observation)

    def _info(self, ik_failed: tuple[bool, bool]) -> dict[str, Any]:
        st = self.state
        info: dict[str, Any] = {
            "is_success": bool(st.success),
            "failure_reason": st.done_reason,
            "steps": st.steps,
            "holder": -1 if st.holder is None else int(st.holder),
            "holds": tuple(st.holds),
            "tracker": self.tracker_name,
        }
        if self.info_level == "lean":
            return info
        info.update({
            "failed_at": st.failed_at,
            "failure_detail": st.failure_detail,
            "needle_pose_c": st.H_c_n.copy(),
            "needle_pose_in_ee1": self.relative_needle(0),
            "true_grasp_state": np.array(st.grasp_state, dtype=float),
            "alpha_goal": st.alpha_goal,
            "grasp_alpha_psm2": -1.0 if math.isnan(st.grasp_alpha[1]) else st.grasp_alpha[1],
            "ik_failed": ik_failed,
        })
        if self._estimate is not None and self._measurement is not None:
            info["estimate"] = self._estimate
            info["tracking_error"] = tracking_errors(
                self._estimate, info["needle_pose_c"], info["needle_pose_in_ee1"],
                H_c_e=self._measurement.H_c_e)
        return info

    # ------------------------------------------------------------------------- rendering
    def render(self):
        """The stereo pair of the last reset/step, left | right, ``(H, 2 W, 3)`` uint8, with the
        overlays of ``render_overlay``; ``None`` (with a warning) when ``render_mode`` is None."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass "
                            "render_mode='rgb_array' to the constructor")
            return None
        if self._closed:
            raise RuntimeError("environment is closed")
        if self._last_obs is None:
            raise RuntimeError("call reset() before render(): the environment has no episode "
                               "yet, so there is no scene to draw")
        images = self.scene.images(self.state.H_c_n, self.sensor.frames)
        m = self._measurement
        estimate_pose = None
        if self._estimate is not None and m is not None:
            estimate_pose = self._estimate.camera_pose(m.H_c_e)
        rd.draw_overlays(images, self.render_layers, self.camera, self.needle_radius, m,
                         estimate_pose, self.state.H_c_n)
        return np.concatenate([images[0], images[1]], axis=1)

    # --------------------------------------------------------------------------- reward
    def compute_reward(self, achieved_goal, desired_goal, info) -> np.ndarray | float:
        """Reward, batched and pure (``info`` is not used): ``sparse``: 0 when PSM2's grasp
        point is within ``reward_tolerance`` of the goal and the handover flag meets the desired
        one, else -1; ``dense``: minus the distance between the points (m), minus
        ``reward_tolerance`` while the flag falls short. The invariant (Gymnasium-Robotics'
        ``GoalEnv``): ``reward == compute_reward(achieved_goal, desired_goal, info)``."""
        a = np.asarray(achieved_goal, dtype=float)
        d = np.asarray(desired_goal, dtype=float)
        dist = np.linalg.norm(a[..., :3] - d[..., :3], axis=-1)
        flag_ok = a[..., 3] >= d[..., 3] - 0.5
        if self.reward_type == "dense":
            return -(dist + self.reward_tolerance * (~flag_ok)).astype(np.float32)
        ok = (dist < self.reward_tolerance) & flag_ok
        return -(~ok).astype(np.float32)

    def compute_terminated(self, achieved_goal, desired_goal, info) -> bool | np.ndarray:
        """Only a success terminates (or, with ``end_on_failure``, a failure before the
        episode's length). Success is judged on the true state (``info["is_success"]``), so the
        goals are not used; ``info`` is one step's dict (a bool) or a batch of them (a bool
        array of the batch's shape)."""
        def one(i: dict) -> bool:
            return bool(i["is_success"] or (self.end_on_failure and i["failure_reason"] is not None
                                            and i["steps"] < self.max_episode_steps))
        return _per_info(info, one)

    def compute_truncated(self, achieved_goal, desired_goal, info) -> bool | np.ndarray:
        """Truncated when the episode reaches its length without a success (``info`` as in
        :meth:`compute_terminated`)."""
        def one(i: dict) -> bool:
            return bool(not i["is_success"] and i["steps"] >= self.max_episode_steps)
        return _per_info(info, one)

    def __reduce_ex__(self, protocol):
        raise TypeError(COPY_REFUSED)

    # ---------------------------------------------------------------------------- close
    def close(self) -> None:
        self.scene.close()
        self.tools.close()
        self._closed = True


def setup_mismatches(env: Any, needle_radius: float | None = None,
                     wire_radius: float | None = None, camera: Any = None,
                     box: Any = None) -> list[str]:
    """What of a set-up an object was built for differs from ``env``'s (``None``: not
    compared), each as ``"<what> <its>, the environment's <env's>"``: for the checks of a
    tracker or a planner given to the environment already built."""
    u = env.unwrapped
    out = []
    for what, attr, mine in (("needle radius", "needle_radius", needle_radius),
                             ("wire radius", "wire_radius", wire_radius),
                             ("camera", "camera", camera), ("grasp box", "box", box)):
        if mine is None:
            continue
        theirs = getattr(u, attr)
        if attr.endswith("radius"):
            if not math.isclose(mine, theirs, rel_tol=1e-9):
                out.append(f"{what} {mine * 1e3:g} mm, the environment's {theirs * 1e3:g} mm")
        elif mine != theirs:
            out.append(f"{what} {mine}, the environment's {theirs}")
    return out


_RUNS_IN: dict[int, weakref.ref] = {}
"""The environment each installed tracker object runs in, by the object's ``id``."""


def _claim(tracker: Any, env: NeedleRegraspEnv) -> None:
    """Record that ``env`` runs ``tracker``; ``ValueError`` if another open environment runs
    that object: its state is one episode's, and each environment's reset would re-initialise
    it for the other (one object given to two ``gym.make`` calls, as a vector environment's
    closure over it does)."""
    for key in [k for k, ref in _RUNS_IN.items() if ref() is None]:
        del _RUNS_IN[key]
    ref = _RUNS_IN.get(id(tracker))
    owner = ref() if ref is not None else None
    if (owner is not None and owner is not env and not owner._closed
            and owner.estimator is tracker):
        raise ValueError(f"this {type(tracker).__name__} object already runs in another open "
                         "NeedleRegrasp-v0 environment, whose resets would re-initialise it "
                         "for both: give each environment its own tracker (a name or config, "
                         "built for each) or close the other environment first")
    _RUNS_IN[id(tracker)] = weakref.ref(env)


class Oracle:
    """The true needle pose relative to PSM1's end-effector (an upper bound for trackers)."""

    name = "oracle"

    def __init__(self, env: NeedleRegraspEnv) -> None:
        self.env = env

    def _estimate(self) -> NeedleEstimate:
        env = self.env
        H_e_n = env.relative_needle(0)
        s = env.true_grasp_state if env.state.holds[0] else None
        s_unit = None if s is None else env.box.normalize(s)
        return NeedleEstimate(H_e_n=H_e_n, state=None if s is None else np.array(s),
                              state_unit=s_unit)

    def reset(self, measurement: Measurement, rng: np.random.Generator) -> NeedleEstimate:
        return self._estimate()

    def update(self, measurement: Measurement) -> NeedleEstimate:
        return self._estimate()
