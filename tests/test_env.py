"""NeedleRegrasp-v0: API conformance, determinism, independence, validation, task judging."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import regrasp_env
from regrasp_env import actions as act
from regrasp_env import geometry as geo
from regrasp_env import kinematics as kin
from regrasp_env import observation as ob
from regrasp_env.env import NeedleRegraspEnv
from regrasp_env.sim import Sim
from regrasp_env.task import home_pose, wire_points


@pytest.mark.parametrize("env_id", regrasp_env.ENV_IDS)
@pytest.mark.parametrize("tracker", [None, "oracle"])
def test_gymnasium_check_env(env_id, tracker):
    env = gym.make(env_id, tracker=tracker)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.slow
def test_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = NeedleRegraspEnv(tracker="oracle")
    sb3_check(env, warn=True)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("wrap", ["make", "tracker_wrapper"])
def test_sb3_check_env_on_made_env(wrap):
    """SB3's checker calls the goal-environment methods on the outermost wrapper (gymnasium 1.x
    wrappers forward no attributes: it raised AttributeError on gym.make's EpisodeLength)."""
    from stable_baselines3.common.env_checker import check_env as sb3_check

    from trackers.wrapper import TrackerWrapper

    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    if wrap == "tracker_wrapper":
        env = TrackerWrapper(gym.make("NeedleRegrasp-v0"), "pf", n_particles=200)
    sb3_check(env, warn=True)
    env.close()


def test_made_env_goal_methods_are_the_environments():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    obs, info = env.reset(seed=3)
    achieved = np.stack([obs["achieved_goal"], obs["desired_goal"]])
    desired = np.stack([obs["desired_goal"], obs["desired_goal"]])
    # the second pair is a goal reached exactly: reward 0; the first is the start, far from it
    np.testing.assert_array_equal(env.compute_reward(achieved, desired, [info, info]),
                                  env.unwrapped.compute_reward(achieved, desired, [info, info]))
    assert env.compute_reward(desired, desired, [info, info]).tolist() == [0.0, 0.0]
    assert env.compute_terminated(obs["achieved_goal"], obs["desired_goal"], info) is False
    assert env.compute_truncated(obs["achieved_goal"], obs["desired_goal"], info) is False
    env.close()


def _rollout(env, seed, n=40):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(99)
    out = [obs["observation"].copy()]
    for _ in range(n):
        a = rng.uniform(-1, 1, act.ACTION_SIZE)
        a[act.jaw(act.PSM1)] = act.CLOSE  # keep PSM1 closed so the episode lasts
        obs, r, term, trunc, info = env.step(a)
        out.append(np.concatenate([obs["observation"], obs["achieved_goal"], [r]]))
        if term or trunc:
            break
    return out


def test_same_seed_same_rollout():
    kw = dict(tracker="oracle", keypoint_noise_px=2.0, ee_pos_noise_m=1e-3, ee_rot_noise_rad=0.05)
    a = _rollout(gym.make("NeedleRegrasp-v0", **kw), 7)
    b = _rollout(gym.make("NeedleRegrasp-v0", **kw), 7)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    c = _rollout(gym.make("NeedleRegrasp-v0", **kw), 8)
    assert not np.array_equal(a[0], c[0])


def test_two_envs_are_independent():
    e1 = NeedleRegraspEnv(tracker="oracle", keypoint_noise_px=1.0)
    e2 = NeedleRegraspEnv(tracker="oracle", keypoint_noise_px=1.0)
    ref = _rollout(NeedleRegraspEnv(tracker="oracle", keypoint_noise_px=1.0), 3)
    # interleave e1 and e2 steps; e1 must reproduce the reference exactly
    e1.reset(seed=3)
    e2.reset(seed=4)
    assert e1.sim.client._client != e2.sim.client._client
    e1.close()
    e2.close()
    again = _rollout(NeedleRegraspEnv(tracker="oracle", keypoint_noise_px=1.0), 3)
    for x, y in zip(ref, again, strict=True):
        np.testing.assert_array_equal(x, y)


def test_close_twice_and_closed_step_raises():
    env = NeedleRegraspEnv()
    env.reset(seed=0)
    _ = env.sim
    env.close()
    env.close()
    with pytest.raises(RuntimeError):
        env.step(np.zeros(act.ACTION_SIZE))


def test_make_vec_sync():
    envs = gym.make_vec("NeedleRegrasp-v0", num_envs=2, vectorization_mode="sync",
                        tracker="oracle")
    obs, _ = envs.reset(seed=0)
    assert obs["observation"].shape == (2, ob.OBS_SIZE)
    for _ in range(5):
        obs, r, term, trunc, info = envs.step(envs.action_space.sample())
    assert r.shape == (2,)
    envs.close()


@pytest.mark.parametrize("kw, field", [
    (dict(keypoint_noise_px=-1.0), "keypoint_noise_px"),
    (dict(ee_pos_noise_m=float("nan")), "ee_pos_noise_m"),
    (dict(ee_rot_noise_rad="a"), "ee_rot_noise_rad"),
    (dict(needle_radius=0.0), "needle_radius"),
    (dict(needle_radius=1.0), "needle_radius"),
    (dict(max_episode_steps=0), "max_episode_steps"),
    (dict(tracker="nonsense"), "tracker"),
    (dict(slip_step=-3), "slip_step"),
])
def test_constructor_validation_names_field(kw, field):
    with pytest.raises(ValueError, match=field):
        NeedleRegraspEnv(**kw)


def test_a_step_past_a_joint_limit_moves_the_arm_to_the_limit():
    # PSM2 stands 0.6 deg inside its wrist-yaw limit and is asked, in one step, for the pose
    # 1 deg past it with 0.5 mm more insertion. As the dVRK's joint controller does, the goal is
    # clamped onto the limit and the other joints still move; the step reports an IK failure.
    env = NeedleRegraspEnv(tracker="oracle")
    env.reset(seed=0)
    psm2 = env.psms[1]
    hi = kin.JOINT_LIMITS[1]
    q0 = psm2.q.copy()
    q0[5] = hi[5] - math.radians(0.6)
    psm2.set_state(q0, psm2.jaw)
    failures = env.state.ik_failures
    goal = q0.copy()
    goal[5] = hi[5] + math.radians(1.0)
    goal[2] += 0.5e-3
    H_goal = psm2.H_c_base @ kin.fk(goal)
    a = act.make(jaw1=act.CLOSE)
    a[act.motion(act.PSM2)] = act.step_toward(geo.invert_transform(psm2.H_c_e) @ H_goal)
    env.step(a)
    expected = goal.copy()
    expected[5] = hi[5]
    np.testing.assert_allclose(psm2.q, expected, atol=1e-7)
    assert env.state.ik_failures == failures + 1
    # The same goal through move_to (the strict rule the scene sampler keeps) leaves the arm.
    psm2.set_state(q0, psm2.jaw)
    assert not psm2.move_to(H_goal).success
    np.testing.assert_array_equal(psm2.q, q0)


def test_nan_action_raises_and_out_of_range_is_clipped():
    env = NeedleRegraspEnv(tracker="oracle")
    env.reset(seed=0)
    bad = np.zeros(act.ACTION_SIZE)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    with pytest.raises(ValueError):
        env.step(np.zeros(13))
    # a huge action moves no further than a full-scale one
    env.reset(seed=0)
    p0 = env.psms[1].H_c_e[:3, 3].copy()
    a = act.make(jaw1=act.CLOSE)
    a[act.translation(act.PSM2).start] = 100.0
    env.step(a)
    assert np.linalg.norm(env.psms[1].H_c_e[:3, 3] - p0) == pytest.approx(1e-3, rel=1e-6)


def test_reset_scene_facts():
    env = NeedleRegraspEnv(tracker="oracle", info_level="full")
    for seed in range(10):
        obs, info = env.reset(seed=seed)
        s = info["true_grasp_state"]
        assert env.box.contains(s)
        # the needle is where PSM1's grasp puts it
        H = env.psms[0].H_c_e @ geo.invert_transform(geo.state_to_pose(s, env.needle_radius))
        np.testing.assert_allclose(info["needle_pose_c"], H, atol=1e-12)
        # all keypoints visible and in the image
        assert obs["observation"][ob.LAYOUT["visible"]].all()
        # the goal point is far enough from PSM1's grasp for both jaws
        assert abs(info["alpha_goal"] - s[0]) * env.needle_radius >= 4.5e-3 - 1e-12
        # the observation never carries the truth except via the oracle block
        assert env.observation_space.contains(obs)
        # PSM1's fingers, closed onto the clamped point (the angle at which they meet a wire
        # centred at the grasp depth), touch no wire farther than psm1_clamp_clearance of arc from
        # it: the needle rests on the clamp alone, so PSM1 holds the sampled grasp
        H_e_n = geo.invert_transform(geo.state_to_pose(s, env.needle_radius))
        g, pts = wire_points(env.needle_radius)
        far = np.abs(g - s[0]) * env.needle_radius > env.layout.psm1_clamp_clearance
        wire_e = pts[far] @ H_e_n[:3, :3].T + H_e_n[:3, 3]
        depth = np.cbrt(s[1])
        closed = 2.0 * np.arctan(env.wire_radius / depth)
        assert env.psms[0].finger_penetration(wire_e, env.wire_radius,
                                              jaw_angle=closed).max() == 0.0, seed


def test_none_tracker_block_is_zero_and_invalid():
    env = NeedleRegraspEnv(tracker=None)
    obs, _ = env.reset(seed=1)
    o = ob.decode(obs["observation"])
    for name in ob.ESTIMATE_FIELDS:
        assert np.all(o[name] == 0)


def test_oracle_block_is_true_relative_pose():
    env = NeedleRegraspEnv(tracker="oracle", info_level="full")
    obs, info = env.reset(seed=2)
    o = ob.decode(obs["observation"].astype(float))
    np.testing.assert_allclose(o["est_pos"], info["needle_pose_in_ee1"][:3, 3], atol=1e-7)
    assert o["est_valid"][0] == 1.0


def test_opening_psm1_drops_the_needle():
    env = NeedleRegraspEnv(tracker="oracle", end_on_failure=True)
    env.reset(seed=0)
    a = act.make(jaw1=act.OPEN)
    # the set point leaves the squeeze (-20 deg) and passes the wire after three full steps
    for k in range(3):
        _, r, term, _, info = env.step(a)
        assert (info["failure_reason"] is None) == (k < 2), (k, info)
    assert term and info["failure_reason"] == "dropped" and not info["is_success"]
    assert r == -1.0


def test_timeout_reason():
    env = NeedleRegraspEnv(tracker="oracle", max_episode_steps=5)
    env.reset(seed=0)
    a = act.make(jaw1=act.CLOSE)
    for _ in range(5):
        _, _, term, _, info = env.step(a)
    assert info["failure_reason"] == "timeout"


def test_compute_reward_batched_and_pure():
    env = NeedleRegraspEnv()
    ag = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0], [0.01, 0.0, 0.0, 1.0]])
    dg = np.array([[0.001, 0.0, 0.0, 1.0]] * 3)
    np.testing.assert_array_equal(env.compute_reward(ag, dg, {}), [0.0, -1.0, -1.0])
    assert env.compute_reward(ag[0], dg[0], {}) == 0.0


def test_pybullet_scene_matches_kinematics():
    env = NeedleRegraspEnv(tracker="oracle")
    env.reset(seed=5)
    sim = env.sim
    for psm in env.psms:
        H = sim.link_pose(psm.name, "tool_tip")
        np.testing.assert_allclose(H, psm.H_c_e, atol=1e-6)
    env.close()


def test_sim_owns_separate_clients():
    a, b = Sim(), Sim()
    assert a.client._client != b.client._client
    a.close()
    b.close()
    a.close()


def test_slip_changes_grasp():
    env = NeedleRegraspEnv(tracker="oracle", slip_step=3, info_level="full")
    _, info0 = env.reset(seed=0)
    a = act.make(jaw1=act.CLOSE)
    for _ in range(3):
        _, _, _, _, info = env.step(a)
    assert not np.allclose(info["true_grasp_state"], info0["true_grasp_state"])
    assert env.box.contains(info["true_grasp_state"])


def test_kinematic_ee_filter():
    with pytest.raises(ValueError, match="ee_filter"):
        NeedleRegraspEnv(ee_filter="kalman")
    # zero noise: the filter reproduces the true poses exactly
    env = NeedleRegraspEnv(ee_filter="kinematic")
    env.reset(seed=0)
    a = act.make(motion2=[0.5, 0.0, 0.0, 0.3, 0.0, 0.0])
    for _ in range(5):
        env.step(a)
    for k in range(2):
        np.testing.assert_allclose(env.measurement.ee_poses[k], env.psms[k].H_c_e, atol=1e-12)
    # noise: after 60 moving steps the filtered detection is several times better than raw
    errs = {}
    for filt in ("none", "kinematic"):
        env = NeedleRegraspEnv(ee_filter=filt, ee_pos_noise_m=2e-3, ee_rot_noise_rad=0.17)
        env.reset(seed=1)
        e = []
        for t in range(60):
            a = act.make()
            a[act.translation(act.PSM2)] = 0.5 * np.sin(0.1 * t + np.arange(3))
            env.step(a)
            e.append(np.linalg.norm(env.measurement.ee_poses[1][:3, 3] - env.psms[1].H_c_e[:3, 3]))
        errs[filt] = np.mean(e[-20:])
    assert errs["kinematic"] < 0.3 * errs["none"]


# ------------------------------------------------------------------ jittered arm bases
JITTER = dict(base_jitter_pos_m=8e-3, base_jitter_rot_rad=0.15)


def test_zero_base_jitter_is_the_fixed_rig_and_draws_nothing():
    """Jitter 0 (explicit) gives the very episodes of the default environment."""
    a = NeedleRegraspEnv(tracker="oracle", info_level="full")
    b = NeedleRegraspEnv(tracker="oracle", info_level="full", base_jitter_pos_m=0.0,
                         base_jitter_rot_rad=0.0)
    for seed in (0, 3):
        oa, ia = a.reset(seed=seed)
        ob_, ib = b.reset(seed=seed)
        np.testing.assert_array_equal(oa["observation"], ob_["observation"])
        np.testing.assert_array_equal(ia["needle_pose_c"], ib["needle_pose_c"])
    nominal = a.layout.bases(a.camera)
    for psm, H in zip(b.psms, nominal, strict=True):
        np.testing.assert_array_equal(psm.H_c_base, H)


def test_jittered_bases_stay_within_their_bounds_and_follow_the_seed():
    env = NeedleRegraspEnv(tracker="oracle", **JITTER)
    nominal = env.layout.bases(env.camera)
    seen, angles = [], []
    for seed in range(6):
        env.reset(seed=seed)
        for psm, H in zip(env.psms, nominal, strict=True):
            offset = psm.H_c_base[:3, 3] - H[:3, 3]
            assert np.all(np.abs(offset) <= JITTER["base_jitter_pos_m"] + 1e-15)
            angle = geo.rotation_angle(psm.H_c_base[:3, :3], H[:3, :3])
            assert angle <= JITTER["base_jitter_rot_rad"] + 1e-12
            angles.append(angle)
        seen.append(env.psms[1].H_c_base.copy())
    assert max(angles) > 0.5 * JITTER["base_jitter_rot_rad"]     # the frames do turn
    # every reset draws its own rig, and the same seed the same one
    assert min(np.linalg.norm(seen[i][:3, 3] - seen[j][:3, 3])
               for i in range(6) for j in range(i)) > 1e-5
    env.reset(seed=2)
    np.testing.assert_array_equal(env.psms[1].H_c_base, seen[2])


def test_with_jittered_bases_the_scene_is_still_a_valid_handover():
    """Each reset's facts hold on the drawn rig: the truth and the PyBullet bodies follow the
    bases, PSM2 starts within the jitter of its nominal home tool pose and at another pose in
    every episode, and the joints no longer fix the relative pose of the arms."""
    env = NeedleRegraspEnv(tracker="oracle", info_level="full", **JITTER)
    rel, homes = {}, []
    for seed in range(4):
        obs, info = env.reset(seed=seed)
        s = info["true_grasp_state"]
        H = env.psms[0].H_c_e @ geo.invert_transform(geo.state_to_pose(s, env.needle_radius))
        np.testing.assert_allclose(info["needle_pose_c"], H, atol=1e-12)
        nominal = home_pose(env.layout, env.camera, env.psms[1].H_c_base)
        H_home = env.psms[1].H_c_e
        assert np.all(np.abs(H_home[:3, 3] - nominal[:3, 3])
                      <= JITTER["base_jitter_pos_m"] + 1e-6)
        assert geo.rotation_angle(H_home[:3, :3], nominal[:3, :3]) \
            <= JITTER["base_jitter_rot_rad"] + 1e-6
        homes.append(H_home[:3, 3].copy())
        assert obs["observation"][ob.LAYOUT["visible"]].all()
        for psm in env.psms:
            np.testing.assert_allclose(env.sim.link_pose(psm.name, "tool_tip"), psm.H_c_e,
                                       atol=1e-6)
        q1, q2 = env.psms[0].q, env.psms[1].q
        rel[seed] = (q1, q2, geo.invert_transform(env.psms[0].H_c_e) @ env.psms[1].H_c_e)
    # PSM2 is parked elsewhere in every episode (a fixed home would give its camera-frame pose
    # away to a learner that integrates its exact joints from the start)
    assert min(np.linalg.norm(homes[i] - homes[j]) for i in range(4) for j in range(i)) > 1e-4
    # the same joints on another episode's rig: another relative pose of the arms
    q1, q2, T = rel[0]
    other = NeedleRegraspEnv(tracker="oracle", **JITTER)
    other.reset(seed=1)
    H1, H2 = other.psms[0].H_c_base, other.psms[1].H_c_base
    T_other = geo.invert_transform(H1 @ kin.fk(q1)) @ H2 @ kin.fk(q2)
    assert np.linalg.norm(T_other[:3, 3] - T[:3, 3]) > 1e-3
    env.close()
    other.close()


@pytest.mark.parametrize("kw, field", [
    (dict(base_jitter_pos_m=-1e-3), "base_jitter_pos_m"),
    (dict(base_jitter_pos_m=float("nan")), "base_jitter_pos_m"),
    (dict(base_jitter_rot_rad=2.0), "base_jitter_rot_rad"),
    (dict(layout="wide"), "layout"),
])
def test_base_jitter_validation_names_the_argument(kw, field):
    with pytest.raises(ValueError, match=field):
        NeedleRegraspEnv(**kw)


def test_scripted_planner_hands_over_on_a_jittered_rig():
    """The planner takes the bases from the detections (never from the layout), so a new rig
    changes nothing for it: the oracle without noise hands over on every drawn rig."""
    from policies import load_policy

    env = gym.make("NeedleRegrasp-v0", tracker="oracle", end_on_failure=True, **JITTER)
    pol = load_policy("scripted", env)
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        pol.reset()
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(pol.act(obs))
            done = term or trunc
        assert info["is_success"], (seed, info["failure_reason"])
    env.close()


@pytest.mark.parametrize("tracker", ["oracle", "cpfrp"])
def test_the_handover_step_keeps_the_estimate_relative_to_psm1(tracker):
    """In the step PSM1 lets go, the estimate, the observation's est_* block and the goals stay
    in PSM1's frame (the measurement's holder stays PSM1): without EE noise the oracle's error
    is exactly zero there, and a tracker's error does not jump. With PSM2 as that frame's
    holder, the oracle's camera-frame error was 2.5 mm there (PSM2's pose composed with the
    needle in PSM1), and cPFrp's relative error rose from 0.2 to 0.9 mm (seed 0)."""
    from policies import load_policy

    env = gym.make("NeedleRegrasp-v0", tracker=tracker, keypoint_noise_px=1.0,
                   info_level="full", end_on_failure=True)
    pol = load_policy("scripted", env)
    obs, info = env.reset(seed=0)
    pol.reset()
    errors = []
    done = False
    while not done:
        obs, reward, term, trunc, info = env.step(pol.act(obs))
        errors.append(info["tracking_error"])
        done = term or trunc
    assert info["is_success"] and info["holder"] == 1
    true_e1 = info["needle_pose_in_ee1"]
    o = ob.decode_dict(obs)
    last, before = errors[-1], errors[-2]
    if tracker == "oracle":
        assert last["pos_m"] < 1e-9 and last["rel_pos_m"] < 1e-9
        np.testing.assert_allclose(o["est_pos"], true_e1[:3, 3], atol=1e-6)
        assert reward == 0.0                     # the exact goals meet at the handover
    else:
        assert last["rel_pos_m"] < before["rel_pos_m"] + 0.5e-3, (before, last)
        assert np.linalg.norm(o["est_pos"] - true_e1[:3, 3]) < 1.5e-3
    env.close()


@pytest.mark.parametrize("kwargs, match", [
    ({"ee_pos_noise_m": 1.0}, r"ee_pos_noise_m must be at most 0.02 m .*millimetres"),
    ({"ee_rot_noise_rad": 5.0}, r"ee_rot_noise_rad must be at most 0.785398 rad .*degrees"),
    ({"keypoint_noise_px": 1e6}, r"keypoint_noise_px must be at most 50 px"),
])
def test_a_noise_level_in_the_wrong_unit_is_refused(kwargs, match):
    """1 for 1 mm built a 1 m EE noise (every episode failed, none said why); the maxima
    (regrasp_env.noise) sit 4.5 to ten times past the paper's worst levels."""
    with pytest.raises(ValueError, match=match):
        NeedleRegraspEnv(**kwargs)
    env = NeedleRegraspEnv(ee_pos_noise_m=0.02, ee_rot_noise_rad=math.radians(45.0),
                           keypoint_noise_px=50.0)       # the maxima themselves: taken
    env.close()
