"""The goal-env contract of NeedleRegrasp-v0: jaw commands, episode semantics, time limits,
HER-consistent observations, rewards, lean info, tool-tool collisions and bad input."""

import gc
import math
import pickle
import warnings
from fractions import Fraction

import gymnasium as gym
import numpy as np
import pytest

import regrasp_env  # noqa: F401
from policies import load_policy
from regrasp_env import actions as act
from regrasp_env import geometry as geo
from regrasp_env import observation as ob
from regrasp_env.env import NEEDLE_RADIUS_RANGE, NeedleRegraspEnv


def _episode(env, policy=None, seed=0, action=None, limit=400):
    obs, info = env.reset(seed=seed)
    if policy is not None:
        policy.reset()
    out = []
    for _ in range(limit):
        a = policy.act(obs) if policy is not None else action
        obs, r, term, trunc, info = env.step(a)
        out.append((obs, r, term, trunc, info))
        if term or trunc:
            break
    return out


# ------------------------------------------------------------------------ jaw commands
def test_zero_action_keeps_the_needle_for_the_whole_episode():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    steps = _episode(env, action=np.zeros(14, dtype=np.float32))
    obs, r, term, trunc, info = steps[-1]
    assert len(steps) == 150 and trunc and not term
    assert info["holds"] == (True, False) and info["failure_reason"] == "timeout"


@pytest.mark.slow
def test_random_actions_rarely_lose_the_needle_early():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle", info_level="full")
    env.action_space.seed(0)
    lost = 0
    for seed in range(200):
        env.reset(seed=seed)
        for _ in range(10):
            *_, info = env.step(env.action_space.sample())
            if info["failure_reason"] == "dropped":
                lost += 1
                break
    assert lost <= 20, lost                       # at most 10 % of 200 episodes


# ------------------------------------------------------------------- episode semantics
def test_failure_is_absorbing_until_the_time_limit():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle", max_episode_steps=40,
                   info_level="full")
    steps = _episode(env, action=act.make(jaw1=act.OPEN, jaw2=act.OPEN))
    assert len(steps) == 40
    fail_at = next(i for i, s in enumerate(steps) if s[4]["failure_reason"] is not None)
    assert steps[fail_at][4]["failure_reason"] == "dropped" and fail_at == 2
    assert steps[-1][4]["failed_at"] == fail_at + 1
    after = steps[fail_at:]
    assert all(s[1] == -1.0 and not s[2] for s in after)          # -1, never terminated
    assert all(s[4]["failure_reason"] == "dropped" for s in after)
    assert steps[-1][3]                                            # truncated at the limit
    for s in after[1:]:                                            # nothing moves any more
        for k in s[0]:
            np.testing.assert_array_equal(s[0][k], after[0][0][k])


def test_end_on_failure_ends_at_once():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle", end_on_failure=True)
    steps = _episode(env, action=act.make(jaw1=act.OPEN))
    assert len(steps) == 3 and steps[-1][2] and not steps[-1][3]
    assert steps[-1][4]["failure_reason"] == "dropped"


def test_no_failure_returns_more_than_a_success():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    policy = load_policy("scripted", env)
    success = [s[1] for s in _episode(env, policy, seed=1)]
    assert env.unwrapped.state.success and success[-1] == 0.0
    failure = [s[1] for s in _episode(env, action=act.make(jaw1=act.OPEN))]
    assert len(failure) == 150 and env.unwrapped.state.done_reason == "dropped"
    for gamma in (0.5, 0.9, 0.98, 0.999):
        # exact sums: at gamma 0.5 the two returns differ by ~gamma^len(success), below a
        # float's resolution for episodes longer than ~50 steps
        def ret(rs, g=Fraction(gamma)):
            return sum(Fraction(r) * g**t for t, r in enumerate(rs))
        assert ret(success) > ret(failure)


@pytest.mark.parametrize("limit", [30, 200, 300])
def test_episode_length_comes_from_the_spec(limit):
    env = gym.make("NeedleRegrasp-v0", tracker="oracle", max_episode_steps=limit)
    assert env.unwrapped.max_episode_steps == limit
    steps = _episode(env, action=np.zeros(14, dtype=np.float32), limit=1000)
    *_, term, trunc, info = steps[-1]
    assert len(steps) == limit and trunc and not term
    assert info["failure_reason"] == "timeout"


def test_bare_env_truncates_at_its_own_length():
    env = NeedleRegraspEnv(tracker="oracle", max_episode_steps=12)
    steps = _episode(env, action=np.zeros(14))
    assert len(steps) == 12 and steps[-1][3] and steps[-1][4]["failure_reason"] == "timeout"
    env = gym.make("NeedleRegrasp-v0", max_episode_steps=-1)   # no TimeLimit: the env's own
    assert env.unwrapped.max_episode_steps == 150


def test_step_outcome_equals_the_compute_methods():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    policy = load_policy("scripted", env)
    base = env.unwrapped
    for obs, r, term, trunc, info in _episode(env, policy, seed=2):
        ag, dg = obs["achieved_goal"], obs["desired_goal"]
        assert r == base.compute_reward(ag, dg, info)
        assert term == base.compute_terminated(ag, dg, info)
        assert trunc == base.compute_truncated(ag, dg, info)
    assert term and info["is_success"]


# ------------------------------------------------------------------- goals and reward
def test_observation_does_not_depend_on_the_goal():
    """The observation vector is the same for every goal; with goal_in_observation it is not."""
    env = NeedleRegraspEnv(tracker="oracle")
    env.reset(seed=3)
    base = dict(q=np.stack([p.q for p in env.psms]), jaws=np.array([p.jaw for p in env.psms]),
                jaw_setpoints=np.array([p.jaw_setpoint for p in env.psms]),
                measurement=env.measurement, estimate=env.estimate,
                prior_H_e1_n=env.box.centre_needle_pose(env.needle_radius),
                needle_radius=env.needle_radius, image_size=(256, 256), handover=False)
    a = ob.assemble(alpha_goal=2.5, **base)
    b = ob.assemble(alpha_goal=3.9, **base)
    np.testing.assert_array_equal(a["observation"], b["observation"])
    assert not np.allclose(a["desired_goal"], b["desired_goal"])
    ga = ob.assemble(alpha_goal=2.5, goal_in_observation=True, **base)
    gb = ob.assemble(alpha_goal=3.9, goal_in_observation=True, **base)
    assert not np.array_equal(ga["observation"], gb["observation"])
    # the goal's needle angle is recovered from the desired goal and the estimate
    assert ob.goal_angle(a["desired_goal"], env.estimate.H_e_n) == pytest.approx(2.5, abs=1e-5)


def test_relabelled_transitions_stay_consistent():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    policy = load_policy("scripted", env)
    base = env.unwrapped
    steps = _episode(env, policy, seed=4)
    ags = np.stack([s[0]["achieved_goal"] for s in steps])
    rng = np.random.default_rng(0)
    for t in range(len(steps)):
        future = rng.integers(t, len(steps))          # HER's "future" strategy
        new_goal = ags[future]
        r = base.compute_reward(steps[t][0]["achieved_goal"], new_goal, steps[t][4])
        if future == t:
            assert r == 0.0                           # its own achieved goal is reached
        # the relabelled goal is planned for: its angle is where that point sits on the needle
        o = ob.decode_dict({**steps[t][0], "desired_goal": new_goal})
        alpha = policy.planning.goal_angle(o)
        H = policy.planning.needle_estimate(o)
        p = H[:3, :3].T @ (new_goal[:3] - H[:3, 3])
        assert math.atan2(p[1], p[0]) % (2 * math.pi) == pytest.approx(alpha, abs=1e-6)
    batch = base.compute_reward(ags, ags[::-1], [s[4] for s in steps])
    assert batch.shape == (len(steps),)


def test_dense_reward_is_minus_the_distance():
    env = NeedleRegraspEnv(reward_type="dense")
    ag = np.array([[0.0, 0.0, 0.0, 1.0], [0.003, 0.004, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    dg = np.array([[0.0, 0.0, 0.0, 1.0]] * 3)
    np.testing.assert_allclose(env.compute_reward(ag, dg, {}),
                               [0.0, -0.005, -env.reward_tolerance], atol=1e-7)
    with pytest.raises(ValueError, match="reward_type"):
        NeedleRegraspEnv(reward_type="shaped")


# ------------------------------------------------------------------------------ info
def test_lean_info_is_small_and_full_info_has_the_truth():
    lean = gym.make("NeedleRegrasp-v0", tracker="cpfrp", tracker_overrides={"n_particles": 100})
    full = gym.make("NeedleRegrasp-v0", tracker="cpfrp", tracker_overrides={"n_particles": 100},
                    info_level="full")
    _, li = lean.reset(seed=0)
    _, fi = full.reset(seed=0)
    *_, li = lean.step(np.zeros(14, dtype=np.float32))
    *_, fi = full.step(np.zeros(14, dtype=np.float32))
    assert len(pickle.dumps(li)) < 1000
    assert {"is_success", "failure_reason", "steps"} <= set(li)
    assert "needle_pose_c" not in li and "estimate" not in li
    for key in ("needle_pose_c", "needle_pose_in_ee1", "true_grasp_state", "estimate",
                "tracking_error", "alpha_goal"):
        assert key in fi
    with pytest.raises(ValueError, match="info_level"):
        NeedleRegraspEnv(info_level="verbose")


# --------------------------------------------------------------------- tool collisions
def _psm2_tip_at_psm1(env):
    """PSM2's joints with its tool tip on PSM1's jaw pivot (PSM2's own orientation)."""
    psm1, psm2 = env.psms
    H = psm2.H_c_e.copy()
    H[:3, 3] = psm1.H_c_e[:3, 3] - 3e-3 * psm1.H_c_e[:3, 1]   # at PSM1's wrist
    res = psm2.solve(H)
    assert res.success, res.reason
    return res.q


def test_tools_touching_is_a_collision():
    env = NeedleRegraspEnv(tracker="oracle")
    env.reset(seed=0)
    q = _psm2_tip_at_psm1(env)
    psm1, psm2 = env.psms
    psm2.set_state(q, act.JAW_OPEN)
    assert env.tools.distance(psm1.q, psm1.jaw, psm2.q, psm2.jaw) < 0.0
    *_, info = env.step(np.zeros(14))
    assert info["failure_reason"] == "collision"
    # without the rule the same step is no failure
    env = NeedleRegraspEnv(tracker="oracle", tool_collisions=False)
    env.reset(seed=0)
    env.psms[1].set_state(q, act.JAW_OPEN)
    *_, info = env.step(np.zeros(14))
    assert info["failure_reason"] is None


def test_tool_distance_matches_the_geometry():
    """Two identical arms side by side, their bases ``gap`` apart across the shaft: the 8 mm
    shafts (radius 4 mm, the URDF's collision cylinders) leave ``gap - 8 mm`` between them."""
    from regrasp_env import kinematics as kin
    from regrasp_env.scene import ToolModel

    q = np.array([0.1, -0.2, 0.12, 0.3, 0.0, 0.0])
    H_c_b = geo.make_transform(np.eye(3), [0.0, 0.0, 0.3])
    z_e = (H_c_b @ kin.fk(q))[:3, 2]
    for gap, expected in ((12e-3, 4e-3), (10e-3, 2e-3), (9e-3, 1e-3)):
        shifted = H_c_b.copy()
        shifted[:3, 3] += gap * z_e
        tools = ToolModel((H_c_b, shifted))
        d = tools.distance(q, 0.0, q, 0.0, margin=10e-3)
        assert d == pytest.approx(expected, abs=0.05e-3), (gap, d)
        tools.close()
    # far apart: the broad phase answers without PyBullet
    far = H_c_b.copy()
    far[:3, 3] += [0.2, 0.0, 0.0]
    tools = ToolModel((H_c_b, far))
    assert tools.distance(q, 0.0, q, 0.0) == math.inf and tools.queries == 0


def test_tool_distance_does_not_depend_on_the_queries_before():
    """The tool model keeps PSM1's joints between queries where they stay: alternating PSM1's
    and PSM2's joints and jaws, every distance equals that of a fresh model."""
    from regrasp_env import kinematics as kin
    from regrasp_env.scene import ToolModel

    q = np.array([0.1, -0.2, 0.12, 0.3, 0.0, 0.0])
    H_c_b = geo.make_transform(np.eye(3), [0.0, 0.0, 0.3])
    other = H_c_b.copy()
    other[:3, 3] += 11e-3 * (H_c_b @ kin.fk(q))[:3, 2]
    near = q + [0.0, 0.0, 0.0, 0.0, 0.4, 0.3]
    queries = [(q, 0.0, q, 0.0), (q, 0.0, near, 0.5), (near, 0.6, q, 0.0), (near, 0.6, q, 0.6),
               (q, 0.0, q, 0.6), (q, 0.6, q, 0.6)]
    kept = ToolModel((H_c_b, other))
    seen = set()
    for query in queries * 2:
        fresh = ToolModel((H_c_b, other))
        d = kept.distance(*query, margin=10e-3)
        assert d == fresh.distance(*query, margin=10e-3)
        seen.add(round(d, 6))
        fresh.close()
    assert len(seen) >= 3          # the queries do differ
    kept.close()


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("key, value", [
    ("keypoint_noise_px", "1"), ("keypoint_noise_px", True), ("ee_pos_noise_m", 1j),
    ("needle_radius", "0.005"), ("reward_tolerance", False), ("goal_tolerance", "x"),
    ("max_episode_steps", 10.0), ("max_episode_steps", True), ("slip_step", 2.5),
    ("end_on_failure", 1), ("goal_in_observation", "yes"),
])
def test_numeric_and_flag_kwargs_reject_other_types_naming_the_kwarg(key, value):
    with pytest.raises(ValueError, match=key):
        NeedleRegraspEnv(**{key: value})


@pytest.mark.parametrize("radius", [1.0e-3, 2.9e-3, 31e-3, 50e-3])
def test_radius_outside_the_resettable_range_is_refused(radius):
    with pytest.raises(ValueError, match="needle_radius must be between 3 mm and 30 mm") as e:
        NeedleRegraspEnv(needle_radius=radius)
    assert f"got {radius:g} m" in str(e.value)  # the argument's own unit, metres, too


@pytest.mark.parametrize("radius", NEEDLE_RADIUS_RANGE)
def test_radius_at_the_ends_of_the_range_resets(radius):
    env = NeedleRegraspEnv(needle_radius=radius)
    for seed in range(5):
        env.reset(seed=seed)


@pytest.mark.parametrize("action", [
    np.zeros((2, 7)), np.zeros((1, 14)), np.zeros(13), np.zeros(14, dtype=complex),
    np.array(["0"] * 14), np.array([None] * 14),
])
def test_actions_of_the_wrong_shape_or_type_raise(action):
    env = NeedleRegraspEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)


def test_reset_after_close_raises():
    env = NeedleRegraspEnv()
    env.reset(seed=0)
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.reset(seed=0)
    env.close()  # closing twice is fine


def _rss_mb():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096 / 1e6


@pytest.mark.slow
def test_no_memory_growth_over_200_open_render_close_cycles():
    def cycle(i):
        env = NeedleRegraspEnv(render_mode="rgb_array", keypoints="rendered", tracker="oracle")
        env.reset(seed=i)
        env.render()
        env.step(np.zeros(14))
        env.close()

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for i in range(20):                       # warm up caches
            cycle(i)
        gc.collect()
        before = _rss_mb()
        for i in range(200):
            cycle(i)
        gc.collect()
    assert _rss_mb() - before < 10.0, (before, _rss_mb())


# ------------------------------------------------------------- copies, order, aliasing
def test_copying_or_pickling_the_env_is_refused_and_the_original_runs_on():
    """A copy would share the PyBullet connections (BulletClient copies its id): collecting or
    closing it disconnected the original ('Not connected to physics server' on its next
    step)."""
    import copy

    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    env.reset(seed=0)
    for attempt in (copy.deepcopy, copy.copy, pickle.dumps):
        with pytest.raises(TypeError, match="cannot be copied or pickled"):
            attempt(env.unwrapped)
    with pytest.raises(TypeError, match="cannot be copied or pickled"):
        copy.deepcopy(env)                        # through gymnasium's wrappers too
    gc.collect()
    for _ in range(3):
        env.step(np.zeros(act.ACTION_SIZE, dtype=np.float32))
    env.reset(seed=1)
    env.close()


def test_step_before_the_first_reset_names_reset():
    env = NeedleRegraspEnv()
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step(np.zeros(act.ACTION_SIZE, dtype=np.float32))
    env.reset(seed=0)
    env.step(np.zeros(act.ACTION_SIZE, dtype=np.float32))  # then it runs
    env.close()


def test_changing_a_returned_observation_changes_no_later_one():
    """The observations of the absorbing failed state repeat the failure step's; a caller that
    edits what it was handed must not edit what the environment returns later."""
    env = NeedleRegraspEnv(tracker="oracle")
    obs, _ = env.reset(seed=0)
    first = {k: v.copy() for k, v in obs.items()}
    for v in obs.values():
        v[...] = 0.0
    open_jaw = act.make(jaw1=act.OPEN)            # PSM1 opens, nobody else holding: dropped
    out = []
    for _ in range(4):
        obs, _, _, _, info = env.step(open_jaw)
        out.append({k: v.copy() for k, v in obs.items()})
        for v in obs.values():
            v[...] = 0.0
        if info["failure_reason"] == "dropped":
            break
    assert info["failure_reason"] == "dropped"
    later, _, _, _, _ = env.step(open_jaw)
    for k in later:
        np.testing.assert_array_equal(later[k], out[-1][k])
    assert np.abs(later["desired_goal"]).max() > 0.0
    np.testing.assert_array_equal(env.reset(seed=0)[0]["desired_goal"], first["desired_goal"])
    env.close()


# --------------------------------------------------------- batched terminated / truncated
def test_terminated_and_truncated_take_a_batch_of_infos():
    env = NeedleRegraspEnv(tracker="oracle", end_on_failure=True, max_episode_steps=5)
    g = np.zeros(4)
    infos = [{"is_success": True, "failure_reason": None, "steps": 3},
             {"is_success": False, "failure_reason": "collision", "steps": 2},
             {"is_success": False, "failure_reason": "timeout", "steps": 5},
             {"is_success": False, "failure_reason": None, "steps": 4}]
    # by the rules: success, an early failure (end_on_failure), the length, neither
    expected_term = np.array([True, True, False, False])
    expected_trunc = np.array([False, False, True, False])
    for batch in (infos, np.array(infos, dtype=object)):
        term = env.compute_terminated(np.tile(g, (4, 1)), np.tile(g, (4, 1)), batch)
        trunc = env.compute_truncated(np.tile(g, (4, 1)), np.tile(g, (4, 1)), batch)
        np.testing.assert_array_equal(term, expected_term)
        np.testing.assert_array_equal(trunc, expected_trunc)
    grid = np.array(infos, dtype=object).reshape(2, 2)       # HER's (batch, k) shapes
    assert env.compute_terminated(None, None, grid).shape == (2, 2)
    for info, t, u in zip(infos, expected_term, expected_trunc, strict=True):
        assert env.compute_terminated(g, g, info) is bool(t)
        assert env.compute_truncated(g, g, info) is bool(u)
    env.close()


# ----------------------------------------------------------------------- bad arguments
@pytest.mark.parametrize("kwargs, message", [
    ({"box": "x"}, "box must be a regrasp_env.geometry.GraspBox"),
    ({"camera": "x"}, "camera must be a regrasp_env.camera.StereoCamera"),
    ({"wire_radius": 1.0}, "wire_radius must be at most 0.5 mm"),
    ({"wire_radius": 0.6e-3}, "wire_radius must be at most 0.5 mm"),
])
def test_objects_of_the_wrong_kind_and_a_wire_too_thick_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        NeedleRegraspEnv(**kwargs)


def test_the_thickest_wire_allowed_resets():
    from regrasp_env.env import WIRE_RADIUS_MAX

    env = NeedleRegraspEnv(wire_radius=WIRE_RADIUS_MAX)
    for seed in range(5):
        env.reset(seed=seed)
    env.close()


def test_gym_make_refuses_two_trackers_and_a_bool_episode_length():
    with pytest.raises(ValueError, match="give the tracker once"):
        gym.make("NeedleRegrasp-v0", tracker="pf", tracker_config="cpfrp")
    with pytest.raises(ValueError, match="max_episode_steps must be an integer"):
        gym.make("NeedleRegrasp-v0", max_episode_steps=True)   # was a 1-step episode
