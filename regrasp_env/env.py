"""``NeedleRegrasp-v0``: bimanual PSM needle handover with noisy perception (Gymnasium API).

PSM1 holds a suture needle at an unknown grasp in G; PSM2 must grasp it at a goal needle point and
PSM1 must release it. The policy sees exact joint states, *detected* (noisy) camera-frame
end-effector poses, noisy stereo keypoints and a needle estimate filled by a tracker; the true
needle pose appears only in ``info`` (see :mod:`regrasp_env.observation` for the layout and
:mod:`regrasp_env.task` for how success is judged).

Actions (14 values in [-1, 1]), per arm (PSM1 first, then PSM2): translation of the tool tip in
its own end-effector frame (3, times ``MAX_STEP_M`` = 1 mm), rotation about its own axes (3, an
axis-angle vector times ``MAX_STEP_RAD`` = 0.08 rad), jaw command (1: < 0 close, >= 0 open; the
jaw moves at ``JAW_SPEED`` = 0.2 rad per step toward 0 or ``JAW_OPEN`` = 40 deg). Ego-centric
motion is exact (joint encoders); a pose the arm cannot reach leaves it where it is
(``info["ik_failed"]``).

Keypoints (``keypoints=``): ``"projected"`` (default, the fast path) projects the 5 needle points
analytically (visible = in front of the camera and inside the image); ``"rendered"`` takes them
from the stereo pair rendered by PyBullet's CPU renderer: the needle's segmentation mask per
image, its centreline from the per-link mask centroids, and visibility from occlusion (a jaw or
the tool in front) and the image border (see :mod:`regrasp_env.render`). Points not detected are
flagged invisible and are NaN in :class:`SensorFrame` (0 in the observation, as in the projected
mode). Both modes then add the same pixel noise from the same generator.

Rendering (``render_mode="rgb_array"``): :meth:`NeedleRegraspEnv.render` returns the stereo pair,
left and right side by side, ``(H, 2 W, 3)`` uint8, as of the last reset or step;
``render_overlay`` draws the detected keypoints (green; filled if visible, hollow if flagged
invisible), the tracker's estimated needle (magenta) and, on request, the true needle (amber).
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.spatial.transform import Rotation

from regrasp_env import geometry as geo
from regrasp_env import observation as ob
from regrasp_env import render as rd
from regrasp_env.camera import StereoCamera
from regrasp_env.ee_filter import KinematicEEFilter
from regrasp_env.noise import NoiseModel
from regrasp_env.psm import Psm
from regrasp_env.task import (
    EpisodeState,
    GraspCandidates,
    SceneLayout,
    feasible_psm2_grasps,
    wire_in_jaws,
    wire_points,
)

MAX_STEP_M = 1.0e-3
MAX_STEP_RAD = 0.08
JAW_SPEED = 0.2
JAW_OPEN = math.radians(40.0)
ACTION_SIZE = 14
MAX_RESET_TRIES = 512
RESET_BATCH = 16
KEYPOINT_MODES = ("projected", "rendered")
EE_FILTERS = ("none", "kinematic")
_NEUTRAL_Q = np.zeros(6)


class SensorFrame:
    """What the robot's perception delivers at one step (input of a tracker).

    :ivar H_c_e: detected camera-frame poses of both end-effectors, (2, 4, 4).
    :ivar keypoints: (2, K, 2) pixels ``[camera, point tail->tip, (u, v)]`` (noisy).
    :ivar visible: (2, K) visibility flags.
    :ivar holder: index of the arm that holds the needle (the tracker's reference).
    """

    __slots__ = ("H_c_e", "keypoints", "visible", "holder")

    def __init__(self, H_c_e, keypoints, visible, holder=0):
        self.H_c_e = H_c_e
        self.keypoints = keypoints
        self.visible = visible
        self.holder = holder


class Estimator(Protocol):
    """The tracker hook: anything with these two methods fills the needle-estimate block."""

    def reset(self, frame: SensorFrame, rng: np.random.Generator) -> ob.NeedleEstimate: ...

    def update(self, frame: SensorFrame) -> ob.NeedleEstimate: ...


def _check_nonneg(name: str, value, positive: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(v) or v < 0 or (positive and v == 0):
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, "
                         f"got {value!r}")
    return v


def _exp_so3(w: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(w).as_matrix()


class NeedleRegraspEnv(gym.Env):
    """Bimanual needle regrasp. See the module docstring; constructor arguments are validated.

    :param needle_radius: needle radius (m).
    :param keypoint_noise_px: ``sigma_n`` (px).
    :param ee_pos_noise_m: ``sigma_ep`` (m).
    :param ee_rot_noise_rad: ``sigma_eo`` (rad).
    :param tracker: ``None`` (estimate block zero, flagged invalid), ``"oracle"`` (true relative
        pose), or an :class:`Estimator` (what the tracker wrapper installs).
    :param max_episode_steps: episode length; the registered env adds a ``TimeLimit`` of the same.
    :param goal_tolerance: success tolerance (m of arc) between PSM2's grasp and the goal point.
    :param reward_tolerance: distance (m) under which achieved and desired goals match.
    :param slip_step: if set, the needle slips in PSM1's jaws at this step to a new grasp in G.
    :param render_mode: ``None`` or ``"rgb_array"`` (:meth:`render` returns the stereo pair).
    :param keypoints: ``"projected"`` (analytic, default) or ``"rendered"`` (from the rendered
        images' segmentation; see the module docstring).
    :param render_overlay: what :meth:`render` draws over the images: ``False``, ``True``
        (detected keypoints and the tracker's estimated needle), or layer names from
        ``("keypoints", "estimate", "truth")`` (``"all"``: all three).
    :param ee_filter: ``"none"`` (default, the paper's setting: every step reports a fresh noisy
        detection of each end-effector) or ``"kinematic"``: each arm's base (RCM) is fixed in the
        camera frame and its joints are read exactly, so every detection is a sample of the base
        pose; the reported detection is the running estimate of the base composed with
        ``fk(q)`` (:class:`regrasp_env.ee_filter.KinematicEEFilter`). Its error shrinks with the
        episode's length; trackers and policies see it instead of the raw detection.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, needle_radius: float = geo.DEFAULT_NEEDLE_RADIUS,
                 keypoint_noise_px: float = 0.0, ee_pos_noise_m: float = 0.0,
                 ee_rot_noise_rad: float = 0.0, tracker: Any = None,
                 max_episode_steps: int = 150, goal_tolerance: float = 2.5e-3,
                 reward_tolerance: float = 2.5e-3, wire_radius: float = 0.2e-3,
                 slip_step: int | None = None, box: geo.GraspBox | None = None,
                 camera: StereoCamera | None = None, layout: SceneLayout | None = None,
                 render_mode: str | None = None, keypoints: str = "projected",
                 render_overlay: Any = False, ee_filter: str = "none") -> None:
        super().__init__()
        self.needle_radius = _check_nonneg("needle_radius", needle_radius, positive=True)
        if not 1e-3 <= self.needle_radius <= 0.05:
            raise ValueError(f"needle_radius must be between 1 mm and 50 mm, got {needle_radius}")
        self.noise = NoiseModel(_check_nonneg("keypoint_noise_px", keypoint_noise_px),
                                _check_nonneg("ee_pos_noise_m", ee_pos_noise_m),
                                _check_nonneg("ee_rot_noise_rad", ee_rot_noise_rad))
        if not isinstance(max_episode_steps, (int, np.integer)) or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive integer, "
                             f"got {max_episode_steps!r}")
        self.max_episode_steps = int(max_episode_steps)
        self.goal_tolerance = _check_nonneg("goal_tolerance", goal_tolerance, positive=True)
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
        if not isinstance(keypoints, str) or keypoints not in KEYPOINT_MODES:
            raise ValueError(f"keypoints must be one of {KEYPOINT_MODES}, got {keypoints!r}")
        self.keypoints_mode = keypoints
        if ee_filter not in EE_FILTERS:
            raise ValueError(f"ee_filter must be one of {EE_FILTERS}, got {ee_filter!r}")
        self.ee_filter = ee_filter
        self._ee_filter = KinematicEEFilter(2)
        self.render_layers = rd.parse_overlay(render_overlay)
        self.box = box or geo.DEFAULT_BOX
        self.camera = camera or StereoCamera()
        self.layout = layout or SceneLayout()
        self.candidates = GraspCandidates()
        self.estimator: Estimator | None = None
        self.tracker_name = "none"
        self.set_tracker(tracker)

        H1, H2 = self.layout.bases(self.camera)
        self.psms = (Psm("psm1", H1), Psm("psm2", H2))
        self._wire_g, self._wire_n = wire_points(self.needle_radius)
        self._kp_angles = geo.keypoint_angles(5)
        self._kp_n = geo.needle_points(self._kp_angles, self.needle_radius)
        self._home_q2 = self._home_configuration()
        self._sim = None  # PyBullet scene, created on first use (rendering, URDF checks)
        self._gl = None  # (view matrices, projection matrix) for the renderer, built on first use
        self._images = None  # (sense count, (2, H, W, 3) uint8) images of the last rendered frame
        self._sense_count = 0

        lo, hi = ob.bounds()
        glo, ghi = ob.goal_bounds()
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(lo, hi, dtype=np.float32),
            "achieved_goal": spaces.Box(glo, ghi, dtype=np.float32),
            "desired_goal": spaces.Box(glo, ghi, dtype=np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_SIZE,), dtype=np.float32)
        self.state = EpisodeState()
        self.H_c_n = np.eye(4)
        self._frame: SensorFrame | None = None
        self._estimate: ob.NeedleEstimate | None = None
        self._closed = False

    # ---------------------------------------------------------------------------- config
    def set_tracker(self, tracker: Any) -> None:
        """Install the needle estimator: None, "oracle", or an :class:`Estimator`."""
        if tracker is None or (isinstance(tracker, str) and tracker.lower() == "none"):
            self.estimator, self.tracker_name = None, "none"
        elif isinstance(tracker, str) and tracker.lower() == "oracle":
            self.estimator, self.tracker_name = _Oracle(self), "oracle"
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

    @property
    def sim(self):
        """The PyBullet scene (one ``BulletClient`` in DIRECT mode), synchronised on access."""
        if self._closed:
            raise RuntimeError("environment is closed")
        if self._sim is None:
            from regrasp_env.sim import Sim

            self._sim = Sim()
            for psm in self.psms:
                self._sim.load_psm(psm.name, psm.H_c_base)
            self._sim.load_needle(self.needle_radius, self.wire_radius)
        for psm in self.psms:
            self._sim.set_psm(psm.name, psm.q, psm.jaw)
        self._sim.set_pose("needle", self.H_c_n)
        return self._sim

    def _home_configuration(self) -> np.ndarray:
        psm2 = self.psms[1]
        target = self.layout.center(self.camera) + np.asarray(self.layout.psm2_home_offset)
        rcm = psm2.H_c_base[:3, 3]
        y = target - rcm
        y /= np.linalg.norm(y)
        x = np.cross(y, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        H = geo.make_transform(np.column_stack([x, y, np.cross(x, y)]), target)
        res = psm2.solve(H)
        if not res.success:
            raise RuntimeError(f"PSM2 home pose unreachable: {res.reason}")
        return res.q

    # ----------------------------------------------------------------------------- reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        psm1, psm2 = self.psms
        center = self.layout.center(self.camera)
        jitter = np.asarray(self.layout.center_jitter)
        min_sep = 4.5e-3 / self.needle_radius
        lo, hi = self.box.alpha_min + 0.15, self.box.alpha_max - 0.15
        found = None
        for _ in range(MAX_RESET_TRIES // RESET_BATCH):
            # a batch of candidate scenes; the cheap vectorised checks first
            s1b = self.box.sample(rng, RESET_BATCH)
            tilt_axis = rng.normal(size=(RESET_BATCH, 3))
            tilt_axis[:, 2] = 0.0
            tilt_axis /= np.linalg.norm(tilt_axis, axis=1, keepdims=True)
            tilt = rng.uniform(0.0, self.layout.max_tilt, RESET_BATCH)
            spin = rng.uniform(-np.pi, np.pi, RESET_BATCH)
            offset = rng.uniform(-jitter, jitter, (RESET_BATCH, 3))
            alpha_goal_b = rng.uniform(lo, hi, RESET_BATCH)
            R = (Rotation.from_rotvec(tilt_axis * tilt[:, None])
                 * Rotation.from_matrix(np.diag([1.0, -1.0, -1.0]))
                 * Rotation.from_rotvec(np.outer(spin, [0.0, 0.0, 1.0]))).as_matrix()
            H_c_nb = geo.make_transform(R, center + offset)
            kp = np.einsum("bij,kj->bki", R, self._kp_n) + H_c_nb[:, None, :3, 3]
            ok = self.camera.visible(kp).all(axis=(1, 2))
            ok &= np.abs(alpha_goal_b - s1b[:, 0]) >= min_sep
            if not ok.any():
                continue
            H_n_e1b = geo.state_to_pose(s1b[ok], self.needle_radius)
            for s1, H_c_n, H_n_e1, alpha_goal in zip(s1b[ok], H_c_nb[ok], H_n_e1b,
                                                     alpha_goal_b[ok], strict=True):
                H_c_e1 = H_c_n @ H_n_e1
                res1 = psm1.solve(H_c_e1, q_ref=_NEUTRAL_Q)  # not the last episode's joints
                if not res1.success:
                    continue
                psm1.set_state(res1.q, 0.0)
                psm2.set_state(self._home_q2, self.layout.psm2_home_jaw)
                # PSM1's fingers may touch the wire only at the clamp
                H_e1_n = geo.invert_transform(H_n_e1)
                far = np.abs(self._wire_g - s1[0]) * self.needle_radius > 1.5e-3
                wire_e1 = self._wire_n[far] @ H_e1_n[:3, :3].T + H_e1_n[:3, 3]
                if psm1.finger_penetration(wire_e1, self.wire_radius, jaw_angle=0.0).max() > 0:
                    continue
                if not feasible_psm2_grasps(H_c_n, alpha_goal, self.needle_radius,
                                            self.wire_radius, psm2, H_c_e1, self.candidates,
                                            max_results=1):
                    continue
                found = (s1, H_c_n, H_e1_n, float(alpha_goal), res1)
                break
            if found is not None:
                break
        if found is None:
            raise RuntimeError("could not sample a feasible regrasp scene; check the layout")
        s1, H_c_n, H_e1_n, alpha_goal, res1 = found
        jaw_contact = self._contact_angle(geo.state_to_params(s1)[1])
        psm1.set_state(res1.q, jaw_contact)
        self.state = EpisodeState(alpha_goal=float(alpha_goal), holder=0,
                                  H_e_n=[H_e1_n, None], holds=[True, False],
                                  grasp_alpha=[float(s1[0]), math.nan])
        self.true_grasp_state = s1
        self.H_c_n = H_c_n
        self._ee_filter.reset()
        self._frame = self._sense()
        if self.estimator is not None:
            est_rng = np.random.default_rng(int(rng.integers(0, 2**63 - 1)))
            self._estimate = self.estimator.reset(self._frame, est_rng)
        else:
            self._estimate = None
        obs = self._observation()
        info = self._info(ik_failed=(False, False))
        return obs, info

    # ------------------------------------------------------------------------------ step
    def step(self, action):
        if self._closed:
            raise RuntimeError("environment is closed")
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (ACTION_SIZE,):
            raise ValueError(f"action must have {ACTION_SIZE} entries, got shape "
                             f"{np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError("action contains NaN or inf")
        a = np.clip(a, -1.0, 1.0)
        st = self.state
        st.steps += 1
        ik_failed = [False, False]
        for k, psm in enumerate(self.psms):
            u = a[7 * k:7 * k + 7]
            if np.any(u[:6] != 0.0):
                delta = np.eye(4)
                delta[:3, :3] = _exp_so3(u[3:6] * MAX_STEP_RAD)
                delta[:3, 3] = u[:3] * MAX_STEP_M
                ik_failed[k] = not psm.move_to(psm.H_c_e @ delta).success
        if ik_failed[1]:
            st.ik_failures += 1
        # slip: the needle turns in PSM1's jaws to a new grasp in G
        if self.slip_step is not None and st.steps == self.slip_step and st.holds[0]:
            s = self.box.sample(self.np_random)
            st.H_e_n[0] = geo.invert_transform(geo.state_to_pose(s, self.needle_radius))
            st.grasp_alpha[0] = float(s[0])
            self.true_grasp_state = s
            self.psms[0].jaw = self._contact_angle(geo.state_to_params(s)[1])
        self._update_needle_pose()
        for k, psm in enumerate(self.psms):
            self._jaw_step(k, psm, a[7 * k + 6] < 0.0)
        self._check_second_grasp_drift()
        self._update_needle_pose()
        self._check_collision()
        self._frame = self._sense()
        if self.estimator is not None:
            self._estimate = self.estimator.update(self._frame)
        obs = self._observation()
        terminated = st.done_reason is not None or st.success
        if not terminated and st.steps >= self.max_episode_steps:
            if st.ik_failures > 0.2 * st.steps:
                st.done_reason = "unreachable"
            elif st.missed_close or st.holds[1]:
                st.done_reason = "missed"
            else:
                st.done_reason = "timeout"
            terminated_now = False
        else:
            terminated_now = terminated
        info = self._info(ik_failed=tuple(ik_failed))
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        return obs, reward, bool(terminated_now), False, info

    # -------------------------------------------------------------------------- physics
    def _contact_angle(self, y_contact: float) -> float:
        """Jaw angle at which both fingers touch a wire at distance ``y_contact`` from the pivot."""
        return 2.0 * math.atan2(self.wire_radius, max(y_contact, 1e-4))

    def _update_needle_pose(self) -> None:
        st = self.state
        if st.holder is not None:
            self.H_c_n = self.psms[st.holder].H_c_e @ st.H_e_n[st.holder]

    def _contact(self, psm: Psm, H_e_n: np.ndarray):
        wire_e = self._wire_n @ H_e_n[:3, :3].T + H_e_n[:3, 3]
        return wire_in_jaws(self._wire_g, wire_e, psm.jaw, psm.jaw_geometry.length,
                            psm.jaw_geometry.width, self.wire_radius)

    def _relative_needle(self, k: int) -> np.ndarray:
        return geo.invert_transform(self.psms[k].H_c_e) @ self.H_c_n

    def _jaw_step(self, k: int, psm: Psm, close: bool) -> None:
        st = self.state
        if st.done_reason is not None or st.success:
            return
        if close:
            if st.holds[k]:
                return  # already clamped on the wire
            new = max(0.0, psm.jaw - JAW_SPEED)
            hit = None
            if st.holder is not None:
                H_e_n = self._relative_needle(k)
                hit = self._contact(psm, H_e_n)
            if hit is None or new > hit.stop_angle:
                if new == 0.0 and psm.jaw > 0.0 and k == 1:
                    st.missed_close = True
                psm.jaw = new
                return
            params = geo.pose_to_params(geo.invert_transform(H_e_n))
            if (not 0.0 < params[1] <= psm.jaw_geometry.length
                    or abs(params[0] - hit.g) * self.needle_radius > 1.5e-3):
                # the fingers pinch the wire too far from their axis to seat it: not a stable
                # grasp; they stay on the wire
                if k == 1:
                    st.missed_close = True
                psm.jaw = hit.stop_angle
                return
            st.holds[k] = True
            st.grasp_alpha[k] = float(params[0])
            st.H_e_n[k] = geo.invert_transform(geo.params_to_pose(params, self.needle_radius))
            psm.jaw = hit.stop_angle
            if st.holder is None:
                st.holder = k
        else:
            new = min(JAW_OPEN, psm.jaw + JAW_SPEED)
            if st.holds[k]:
                st.holds[k] = False
                if st.holder == k:
                    other = 1 - k
                    if st.holds[other]:
                        st.holder = other
                        self._update_needle_pose()
                        if k == 0:
                            arc = abs(st.grasp_alpha[1] - st.alpha_goal) * self.needle_radius
                            if arc <= self.goal_tolerance:
                                st.success = True
                            else:
                                st.done_reason = "missed"
                    else:
                        st.holder = None
                        st.done_reason = "dropped"
            psm.jaw = new

    def _check_second_grasp_drift(self) -> None:
        """While both arms hold, PSM2's clamp slips off if PSM2 moves relative to the needle."""
        st = self.state
        if st.holds[0] and st.holds[1] and st.holder == 0:
            H_c_n2 = self.psms[1].H_c_e @ st.H_e_n[1]
            H_c_n1 = self.psms[0].H_c_e @ st.H_e_n[0]
            dp = np.linalg.norm(H_c_n2[:3, 3] - H_c_n1[:3, 3])
            dr = geo.rotation_angle(H_c_n2[:3, :3], H_c_n1[:3, :3])
            if dp > 1.5e-3 or dr > 0.2:
                st.holds[1] = False
                st.missed_close = True

    def _check_collision(self) -> None:
        st = self.state
        if st.done_reason is not None or st.success or st.holder is None:
            return
        for k in (1,):
            if st.holds[k]:
                continue
            psm = self.psms[k]
            H_e_n = self._relative_needle(k)
            wire_e = self._wire_n @ H_e_n[:3, :3].T + H_e_n[:3, 3]
            depth = psm.finger_penetration(wire_e, self.wire_radius)
            if depth.max() <= 0.0:
                continue
            # wire between the fingers is clamped by closing jaws, not penetrated
            hit = self._contact(psm, H_e_n)
            if hit is not None:
                depth = depth[~hit.between]
            if depth.size and depth.max() > 0.0:
                st.done_reason = "collision"

    # --------------------------------------------------------------------------- sensors
    @property
    def sensor_frame(self) -> SensorFrame | None:
        """The perception of the last reset or step (detected EE poses, noisy keypoints): what a
        tracker consumes. Offline tracking experiments replay these."""
        return self._frame

    def _sense(self) -> SensorFrame:
        rng = self.np_random
        self._sense_count += 1
        H_true = np.stack([self.psms[0].H_c_e, self.psms[1].H_c_e])
        H_det = self.noise.ee_pose(H_true, rng)
        if self.ee_filter == "kinematic":
            H_det = self._ee_filter.update(H_det, np.stack([psm.q for psm in self.psms]))
        if self.keypoints_mode == "rendered":
            uv, vis = self._rendered_keypoints()  # (2, 5, 2) NaN where not detected, (2, 5)
            uv = self.noise.keypoints(uv, rng)
        else:
            kp_c = self._kp_n @ self.H_c_n[:3, :3].T + self.H_c_n[:3, 3]
            uv, vis = self.camera.project_with_visibility(kp_c)  # (5, 2, 2), (5, 2)
            uv = self.noise.keypoints(np.swapaxes(uv, 0, 1), rng)
            vis = np.swapaxes(vis, 0, 1).copy()
        holder = 0 if self.state.holder is None else self.state.holder
        return SensorFrame(H_det, uv, vis, holder)

    # ------------------------------------------------------------------------- rendering
    def _gl_matrices(self):
        if self._gl is None:
            views = [rd.gl_list(rd.gl_view_matrix(self.camera, i)) for i in range(2)]
            self._gl = (views, rd.gl_list(rd.gl_projection_matrix(self.camera)))
        return self._gl

    def _render_images(self, segmentation: bool):
        """Render both cameras: ``(rgb (2, H, W, 3) uint8, depth (2, H, W) m or None,
        segmentation (2, H, W) or None)``."""
        sim = self.sim
        views, proj = self._gl_matrices()
        cam = self.camera
        rgbs, depths, segs = [], [], []
        for view in views:
            rgb, buf, seg = sim.render(view, proj, cam.width, cam.height,
                                       segmentation=segmentation)
            rgb[buf >= 1.0] = rd.BACKGROUND_RGB  # nothing rendered there (far plane)
            rgbs.append(rgb)
            if segmentation:
                depths.append(rd.linear_depth(buf, cam.near, rd.DEFAULT_FAR))
                segs.append(seg)
        if not segmentation:
            return np.stack(rgbs), None, None
        return np.stack(rgbs), np.stack(depths), np.stack(segs)

    def _rendered_keypoints(self) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints ``(2, K, 2)`` (NaN where not detected) and visibility ``(2, K)`` from the
        rendered stereo pair; keeps the images for :meth:`render`."""
        rgb, depth, seg = self._render_images(segmentation=True)
        sim = self.sim
        n_links = sim.n_needle_links
        bounds = rd.keypoint_boundaries(self._kp_angles, n_links)
        uv = np.full((2, len(bounds), 2), np.nan)
        vis = np.zeros((2, len(bounds)), dtype=bool)
        for i in range(2):
            uv[i], vis[i] = rd.extract_keypoints(seg[i], depth[i], sim.bodies["needle"],
                                                 n_links, bounds)
        self._images = (self._sense_count, rgb)
        return uv, vis

    def _estimated_pose_c(self) -> np.ndarray | None:
        """Camera-frame needle pose of the last estimate (the tracker's own if it has one)."""
        last = getattr(self.estimator, "last", None)
        H = getattr(last, "H_c_n", None)
        if H is not None:
            return np.asarray(H, dtype=float)
        est, f = self._estimate, self._frame
        if est is None or not est.valid or f is None:
            return None
        return f.H_c_e[f.holder] @ est.H_e_n

    def render(self):
        """The stereo pair of the last reset/step, left | right, ``(H, 2 W, 3)`` uint8, with the
        overlays of ``render_overlay``; ``None`` (with a warning) when ``render_mode`` is None."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass "
                            "render_mode='rgb_array' to the constructor")
            return None
        if self._closed:
            raise RuntimeError("environment is closed")
        if self._images is not None and self._images[0] == self._sense_count:
            images = self._images[1].copy()  # already rendered for this frame
        else:
            images = self._render_images(segmentation=False)[0]
            self._images = (self._sense_count, images.copy())
        f = self._frame
        for layer in self.render_layers:
            color = rd.COLORS[layer]
            if layer == "keypoints":
                if f is None:
                    continue
                for i in range(2):
                    rd.draw_keypoints(images[i], f.keypoints[i], f.visible[i], color)
                continue
            H = self.H_c_n if layer == "truth" else self._estimated_pose_c()
            if H is None:
                continue
            uv, ok = rd.needle_arc_pixels(self.camera, H, self.needle_radius)
            for i in range(2):
                rd.draw_curve(images[i], uv[i], ok[i], color)
        return np.concatenate([images[0], images[1]], axis=1)

    def _prior_estimate(self) -> np.ndarray:
        """Needle pose relative to PSM1 at the centre of G (used when no tracker runs)."""
        if getattr(self, "_prior", None) is None:
            centre = 0.5 * (self.box.s_min + self.box.s_max)
            self._prior = geo.invert_transform(geo.state_to_pose(centre, self.needle_radius))
        return self._prior

    def _observation(self) -> dict[str, np.ndarray]:
        f = self._frame
        psm1, psm2 = self.psms
        o = np.zeros(ob.OBS_SIZE)
        L = ob.LAYOUT
        o[L["q1"]], o[L["jaw1"]] = psm1.q, psm1.jaw
        o[L["q2"]], o[L["jaw2"]] = psm2.q, psm2.jaw
        H1, H2 = f.H_c_e[0], f.H_c_e[1]
        o[L["ee1_pos"]], o[L["ee1_rot"]] = H1[:3, 3], ob.rot6(H1)
        o[L["ee2_pos"]], o[L["ee2_rot"]] = H2[:3, 3], ob.rot6(H2)
        H12 = geo.invert_transform(H1) @ H2
        o[L["ee2_in_ee1_pos"]], o[L["ee2_in_ee1_rot"]] = H12[:3, 3], ob.rot6(H12)
        size = np.array([self.camera.width, self.camera.height], dtype=float)
        kp = np.where(f.visible[..., None], f.keypoints / size, 0.0)
        o[L["keypoints"]] = np.clip(kp, -1.0, 2.0).ravel()
        o[L["visible"]] = f.visible.ravel()
        est = self._estimate
        if est is not None and est.valid:
            o[slice(L["est_pos"].start, L["est_valid"].stop)] = est.block()
            H_e1_n = est.H_e_n
        else:
            H_e1_n = self._prior_estimate()
        ag = self.state.alpha_goal
        o[L["goal_cos_sin"]] = math.cos(ag), math.sin(ag)
        goal_n = geo.needle_points(ag, self.needle_radius)
        tangent_n = geo.needle_tangents(ag)
        goal_e1 = H_e1_n[:3, :3] @ goal_n + H_e1_n[:3, 3]
        o[L["goal_in_ee2"]], o[L["tangent_in_ee2"]], grasp_pt = ob.goal_entries(
            goal_e1, H_e1_n[:3, :3] @ tangent_n, H12)
        lo, hi = self.observation_space["observation"].low, self.observation_space[
            "observation"].high
        # handover flag: PSM2's jaw rests on the wire (its encoder reads closed-but-not-shut)
        # while PSM1's jaw has opened
        handover = float(self.state.holds[1] and not self.state.holds[0])
        achieved = np.concatenate([grasp_pt, [handover]])
        desired = np.concatenate([goal_e1, [1.0]])
        glo, ghi = ob.goal_bounds()
        return {
            "observation": np.clip(o, lo, hi).astype(np.float32),
            "achieved_goal": np.clip(achieved, glo, ghi).astype(np.float32),
            "desired_goal": np.clip(desired, glo, ghi).astype(np.float32),
        }

    def _info(self, ik_failed) -> dict[str, Any]:
        st = self.state
        H_e1_n_true = self._relative_needle(0)
        info = {
            "is_success": bool(st.success),
            "failure_reason": st.done_reason,
            "needle_pose_c": self.H_c_n.copy(),
            "needle_pose_in_ee1": H_e1_n_true,
            "true_grasp_state": np.array(self.true_grasp_state, dtype=float),
            "alpha_goal": st.alpha_goal,
            "holder": -1 if st.holder is None else int(st.holder),
            "holds": tuple(st.holds),
            "grasp_alpha_psm2": -1.0 if math.isnan(st.grasp_alpha[1]) else st.grasp_alpha[1],
            "ik_failed": ik_failed,
            "steps": st.steps,
            "tracker": self.tracker_name,
        }
        if self._estimate is not None:
            info["estimate"] = self._estimate.as_dict()
        return info

    # --------------------------------------------------------------------------- reward
    def compute_reward(self, achieved_goal, desired_goal, info) -> np.ndarray | float:
        """Sparse reward, batched and pure: 0 when PSM2's grasp point is within
        ``reward_tolerance`` of the goal and the handover flag meets the desired one, else -1."""
        a = np.asarray(achieved_goal, dtype=float)
        d = np.asarray(desired_goal, dtype=float)
        dist = np.linalg.norm(a[..., :3] - d[..., :3], axis=-1)
        ok = (dist < self.reward_tolerance) & (a[..., 3] >= d[..., 3] - 0.5)
        return -(~ok).astype(np.float32)

    # ---------------------------------------------------------------------------- close
    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None
        self._closed = True


class _Oracle:
    """The true needle pose relative to PSM1's end-effector (an upper bound for trackers)."""

    name = "oracle"

    def __init__(self, env: NeedleRegraspEnv) -> None:
        self.env = env

    def _estimate(self) -> ob.NeedleEstimate:
        env = self.env
        H_e_n = env._relative_needle(0)
        s = env.true_grasp_state if env.state.holds[0] else None
        s_norm = None if s is None else env.box.normalize(s)
        return ob.NeedleEstimate(H_e_n=H_e_n, state_normalized=s_norm)

    def reset(self, frame: SensorFrame, rng: np.random.Generator) -> ob.NeedleEstimate:
        return self._estimate()

    def update(self, frame: SensorFrame) -> ob.NeedleEstimate:
        return self._estimate()
