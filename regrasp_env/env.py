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
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.spatial.transform import Rotation

from regrasp_env import actions as act
from regrasp_env import geometry as geo
from regrasp_env import observation as ob
from regrasp_env import render as rd
from regrasp_env.camera import StereoCamera
from regrasp_env.noise import NoiseModel
from regrasp_env.perception import Estimator, Measurement, NeedleEstimate
from regrasp_env.psm import Psm
from regrasp_env.scene import StereoScene
from regrasp_env.sensor import EE_FILTERS, KEYPOINT_MODES, Sensor
from regrasp_env.task import (
    EpisodeState,
    GraspCandidates,
    GraspJudge,
    JudgeConfig,
    SceneLayout,
    SceneSampler,
    home_configuration,
)

__all__ = ["NeedleRegraspEnv", "Oracle", "EE_FILTERS", "KEYPOINT_MODES"]


def _check_nonneg(name: str, value: Any, positive: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(v) or v < 0 or (positive and v == 0):
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, "
                         f"got {value!r}")
    return v


class NeedleRegraspEnv(gym.Env):
    """Bimanual needle regrasp. See the module docstring; constructor arguments are validated.

    :param needle_radius: needle radius (m).
    :param keypoint_noise_px: ``sigma_n`` (px).
    :param ee_pos_noise_m: ``sigma_ep`` (m).
    :param ee_rot_noise_rad: ``sigma_eo`` (rad).
    :param tracker: ``None`` (estimate block zero, flagged invalid), ``"oracle"`` (true relative
        pose), or an :class:`~regrasp_env.perception.Estimator` (a tracker, as the tracker
        wrapper installs it).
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
                 detector: Any = None) -> None:
        super().__init__()
        # ------------------------------------------------------------ validated settings
        self.needle_radius = _check_nonneg("needle_radius", needle_radius, positive=True)
        if not 1e-3 <= self.needle_radius <= 0.05:
            raise ValueError(f"needle_radius must be between 1 mm and 50 mm, got {needle_radius}")
        noise = NoiseModel(_check_nonneg("keypoint_noise_px", keypoint_noise_px),
                           _check_nonneg("ee_pos_noise_m", ee_pos_noise_m),
                           _check_nonneg("ee_rot_noise_rad", ee_rot_noise_rad))
        if not isinstance(max_episode_steps, (int, np.integer)) or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive integer, "
                             f"got {max_episode_steps!r}")
        self.max_episode_steps = int(max_episode_steps)
        judge_cfg = judge or JudgeConfig()
        if not isinstance(judge_cfg, JudgeConfig):
            raise ValueError(f"judge must be a regrasp_env.task.JudgeConfig, got {judge!r}")
        if goal_tolerance is not None:
            judge_cfg = judge_cfg.replace(
                goal_tolerance=_check_nonneg("goal_tolerance", goal_tolerance, positive=True))
        self.reward_tolerance = _check_nonneg("reward_tolerance", reward_tolerance, positive=True)
        self.wire_radius = _check_nonneg("wire_radius", wire_radius, positive=True)
        if slip_step is not None and (not isinstance(slip_step, (int, np.integer))
                                      or slip_step < 1):
            raise ValueError(f"slip_step must be None or a positive integer, got {slip_step!r}")
        self.slip_step = slip_step
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.render_layers = rd.parse_overlay(render_overlay)
        self.box = box or geo.DEFAULT_BOX
        self.camera = camera or StereoCamera()
        self.layout = layout or SceneLayout()
        self.candidates = GraspCandidates()

        # ------------------------------------------------------------------------ parts
        H1, H2 = self.layout.bases(self.camera)
        self.psms = (Psm("psm1", H1), Psm("psm2", H2))
        self.scene = StereoScene(self.camera, self.psms, self.needle_radius, self.wire_radius)
        self.sensor = Sensor(self.camera, noise, self.needle_radius, keypoints, ee_filter,
                             scene=self.scene, detector=detector)
        self.sampler = SceneSampler(self.layout, self.box, self.camera, self.needle_radius,
                                    self.wire_radius, self.candidates)
        self.judge = GraspJudge(judge_cfg, self.needle_radius, self.wire_radius)
        self._home_q2 = home_configuration(self.layout, self.camera, self.psms[1])
        self._prior = self.box.centre_needle_pose(self.needle_radius)
        self.estimator: Estimator | None = None
        self.tracker_name = "none"
        self.set_tracker(tracker)

        lo, hi = ob.bounds()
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
        self._closed = False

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
                "trackers.TrackerWrapper for particle-filter trackers")
        elif hasattr(tracker, "reset") and hasattr(tracker, "update"):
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
        super().reset(seed=seed)
        psm1, psm2 = self.psms
        scene = self.sampler.sample(self.np_random, psm1, psm2, self._home_q2)
        psm1.set_state(scene.q1, self.judge.contact_angle(geo.state_to_params(
            scene.grasp_state)[1]))
        self.state = EpisodeState(alpha_goal=scene.alpha_goal, holder=0,
                                  H_e_n=[scene.H_e1_n, None], holds=[True, False],
                                  grasp_alpha=[float(scene.grasp_state[0]), math.nan],
                                  H_c_n=scene.H_c_n, grasp_state=scene.grasp_state)
        self.sensor.reset()
        self._measurement = self._sense()
        if self.estimator is not None:
            est_rng = np.random.default_rng(int(self.np_random.integers(0, 2**63 - 1)))
            self._estimate = self.estimator.reset(self._measurement, est_rng)
        else:
            self._estimate = None
        return self._get_obs(), self._info(ik_failed=(False, False))

    # ------------------------------------------------------------------------------ step
    def step(self, action):
        if self._closed:
            raise RuntimeError("environment is closed")
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (act.ACTION_SIZE,):
            raise ValueError(f"action must have {act.ACTION_SIZE} entries, got shape "
                             f"{np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError("action contains NaN or inf")
        a = np.clip(a, -1.0, 1.0)
        st = self.state
        st.steps += 1
        ik_failed = self._set_action(a)
        self._simulate()
        self._judge(a)
        self._measurement = self._sense()
        if self.estimator is not None:
            self._estimate = self.estimator.update(self._measurement)
        obs = self._get_obs()
        terminated = st.over
        if not terminated and st.steps >= self.max_episode_steps:
            st.done_reason = self.judge.classify_end(st)
            terminated_now = False
        else:
            terminated_now = terminated
        info = self._info(ik_failed=ik_failed)
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        return obs, reward, bool(terminated_now), False, info

    # ------------------------------------------------------------------- step callbacks
    def _set_action(self, a: np.ndarray) -> tuple[bool, bool]:
        """Move each arm by its ego-centric motion (exact; unreachable poses leave it)."""
        ik_failed = [False, False]
        for k, psm in enumerate(self.psms):
            u = a[act.motion(k)]
            if np.any(u != 0.0):
                delta = np.eye(4)
                delta[:3, :3] = Rotation.from_rotvec(u[3:6] * act.MAX_STEP_RAD).as_matrix()
                delta[:3, 3] = u[:3] * act.MAX_STEP_M
                ik_failed[k] = not psm.move_to(psm.H_c_e @ delta).success
        if ik_failed[1]:
            self.state.ik_failures += 1
        return ik_failed[0], ik_failed[1]

    def _simulate(self) -> None:
        """The world's own motion: an optional slip in PSM1's jaws, the needle carried along."""
        st = self.state
        if self.slip_step is not None and st.steps == self.slip_step and st.holds[0]:
            s = self.box.sample(self.np_random)
            st.H_e_n[0] = geo.invert_transform(geo.state_to_pose(s, self.needle_radius))
            st.grasp_alpha[0] = float(s[0])
            st.grasp_state = s
            self.psms[0].jaw = self.judge.contact_angle(geo.state_to_params(s)[1])
        st.carry_needle(self.psms)

    def _judge(self, a: np.ndarray) -> None:
        """Jaws, clamps, handover, clamp drift and collisions on the true state."""
        st = self.state
        for k in range(act.N_ARMS):
            self.judge.jaw_step(st, self.psms, k, act.closes(a, k))
        self.judge.check_second_grasp_drift(st, self.psms)
        st.carry_needle(self.psms)
        self.judge.check_collision(st, self.psms)

    def _sense(self) -> Measurement:
        holder = 0 if self.state.holder is None else self.state.holder
        return self.sensor.sense(self.psms, self.state.H_c_n, holder, self.np_random)

    def _get_obs(self) -> dict[str, np.ndarray]:
        st = self.state
        m = self._measurement
        assert m is not None
        return ob.assemble(np.stack([p.q for p in self.psms]),
                           np.array([p.jaw for p in self.psms]), m, self._estimate,
                           self._prior, st.alpha_goal, self.needle_radius,
                           (self.camera.width, self.camera.height),
                           handover=bool(st.holds[1] and not st.holds[0]))

    def _info(self, ik_failed: tuple[bool, bool]) -> dict[str, Any]:
        st = self.state
        info = {
            "is_success": bool(st.success),
            "failure_reason": st.done_reason,
            "needle_pose_c": st.H_c_n.copy(),
            "needle_pose_in_ee1": self.relative_needle(0),
            "true_grasp_state": np.array(st.grasp_state, dtype=float),
            "alpha_goal": st.alpha_goal,
            "holder": -1 if st.holder is None else int(st.holder),
            "holds": tuple(st.holds),
            "grasp_alpha_psm2": -1.0 if math.isnan(st.grasp_alpha[1]) else st.grasp_alpha[1],
            "ik_failed": ik_failed,
            "steps": st.steps,
            "tracker": self.tracker_name,
        }
        if self._estimate is not None:
            info["estimate"] = self._estimate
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
        """Sparse reward, batched and pure: 0 when PSM2's grasp point is within
        ``reward_tolerance`` of the goal and the handover flag meets the desired one, else -1.
        The invariant: ``reward == compute_reward(achieved_goal, desired_goal, info)``."""
        a = np.asarray(achieved_goal, dtype=float)
        d = np.asarray(desired_goal, dtype=float)
        dist = np.linalg.norm(a[..., :3] - d[..., :3], axis=-1)
        ok = (dist < self.reward_tolerance) & (a[..., 3] >= d[..., 3] - 0.5)
        return -(~ok).astype(np.float32)

    # ---------------------------------------------------------------------------- close
    def close(self) -> None:
        self.scene.close()
        self._closed = True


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
