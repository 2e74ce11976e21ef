"""The learned policy: checkpoint loading and its errors, the needle-radius warning, acting through
SB3's public API, its inputs and features, the committed checkpoints. (Training:
tests/test_training_*.py.)"""

import io
import json
import pathlib
import shutil
import subprocess
import sys
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th

import regrasp_env  # noqa: F401
from policies import load_policy
from policies.learned import (
    AUGMENTED_SIZE,
    DEFAULT_CHECKPOINT,
    RESIDUAL_PHASES,
    LearnedEnv,
    LearnedPolicy,
    PolicyInputs,
    RegraspFeatures,
    compose,
    constant_residual,
    trained_needle_radii,
)
from policies.scripted import PHASES, ScriptedPlanner
from regrasp_env import observation as ob

ROOT = pathlib.Path(__file__).resolve().parent.parent
RL_CANDIDATE = ROOT / "policies" / "checkpoints" / "residual_noisy" / "rl_model.zip"


@pytest.fixture(scope="module")
def env():
    e = gym.make("NeedleRegrasp-v0", tracker="oracle")
    yield e
    e.close()


def _episode_actions(env, policy, seed, steps=30):
    obs, _ = env.reset(seed=seed)
    policy.reset()
    actions = []
    for _ in range(steps):
        a = policy.act(obs)
        actions.append(a)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    return np.array(actions)


# ------------------------------------------------------------------ committed checkpoint
def test_committed_checkpoint_and_its_records_exist():
    checkpoint = DEFAULT_CHECKPOINT
    run = checkpoint.parent
    assert checkpoint.is_file()
    assert checkpoint.stat().st_size < 5e6, "the committed checkpoint must stay small"
    meta = json.loads((run / "meta.json").read_text())
    for key in ("command", "seed", "config", "versions", "evaluations", "wall_seconds"):
        assert key in meta
    assert meta["command"].startswith("python scripts/train.py")
    assert {"torch", "stable_baselines3", "gymnasium", "numpy"} <= set(meta["versions"])
    assert (run / "config.yaml").is_file() and (run / "curve.png").stat().st_size > 1000
    header = (run / "log.csv").read_text().splitlines()[0].split(",")
    assert "success_rate" in header and "env_steps" in header


def test_committed_checkpoint_acts_finite_in_range(env):
    policy = load_policy("learned", env)
    assert isinstance(policy, LearnedPolicy)
    acts = _episode_actions(env, policy, seed=3)
    assert acts.shape[1] == 14 and acts.dtype == np.float32
    assert np.all(np.isfinite(acts)) and np.all(np.abs(acts) <= 1.0)
    assert np.abs(acts[:, 7:13]).max() > 0.1, "PSM2 should move"
    # deterministic, and reset() forgets the episode
    again = _episode_actions(env, policy, seed=3)
    np.testing.assert_array_equal(acts, again)
    # its status (the episode records' policy_phase): PSM2 moved, so past settling
    assert policy.status()["phase"] in PHASES[1:] and policy.status()["failed_clamps"] >= 0


@pytest.mark.slow
def test_committed_checkpoint_succeeds_on_a_few_episodes(env):
    policy = load_policy(str(DEFAULT_CHECKPOINT), env)
    wins = 0
    for seed in range(2000, 2004):
        obs, _ = env.reset(seed=seed)
        policy.reset()
        while True:
            obs, _, term, trunc, info = env.step(policy.act(obs))
            if term or trunc:
                break
        wins += info["is_success"]
    assert wins >= 3


def test_load_policy_accepts_the_run_directory(env):
    policy = load_policy(str(DEFAULT_CHECKPOINT.parent), env)
    assert policy.path == DEFAULT_CHECKPOINT


# ------------------------------------------------------------------------------ errors
def test_missing_checkpoint_is_a_clear_error(tmp_path, env):
    missing = tmp_path / "nope" / "model.zip"
    with pytest.raises(FileNotFoundError, match="nope"):
        LearnedPolicy(missing)
    with pytest.raises(FileNotFoundError, match="nope"):
        load_policy(str(missing), env)


def _bad_checkpoint(tmp_path, kind):
    """A file (or directory) that a new user might pass as a checkpoint by mistake."""
    bad = tmp_path / f"{kind}.zip"
    good = DEFAULT_CHECKPOINT.read_bytes()
    if kind == "garbage":
        bad.write_bytes(b"this is not a model\x00\x01" * 50)
    elif kind == "empty_zip":
        zipfile.ZipFile(bad, "w").close()
    elif kind == "random_files_zip":
        with zipfile.ZipFile(bad, "w") as z:
            z.writestr("readme.txt", "hello")
            z.writestr("weights.bin", bytes(range(256)))
    elif kind == "data_not_json":
        with zipfile.ZipFile(bad, "w") as z:
            z.writestr("data", b"\x80\x04 not json at all")
            z.writestr("policy.pth", b"")
    elif kind == "data_json_list":
        with zipfile.ZipFile(bad, "w") as z:
            z.writestr("data", "[1, 2, 3]")
    elif kind == "no_weights":
        with zipfile.ZipFile(DEFAULT_CHECKPOINT) as src, zipfile.ZipFile(bad, "w") as z:
            z.writestr("data", src.read("data"))
    elif kind == "truncated":
        bad.write_bytes(good[: len(good) // 2])
    elif kind == "damaged_member":  # intact directory, corrupted compressed weights
        with zipfile.ZipFile(DEFAULT_CHECKPOINT) as src, \
                zipfile.ZipFile(bad, "w", zipfile.ZIP_DEFLATED) as z:
            for name in src.namelist():
                z.writestr(name, src.read(name))
        raw = bytearray(bad.read_bytes())
        with zipfile.ZipFile(bad) as z:
            info = z.getinfo("policy.pth")
        mid = info.header_offset + 100 + info.compress_size // 2
        raw[mid:mid + 64] = bytes(64)
        bad.write_bytes(bytes(raw))
    elif kind == "other_weights":  # a valid zip whose weights belong to another network
        buf = io.BytesIO()
        th.save({"w": th.zeros(3)}, buf)
        with zipfile.ZipFile(DEFAULT_CHECKPOINT) as src, zipfile.ZipFile(bad, "w") as z:
            for name in src.namelist():
                z.writestr(name, buf.getvalue() if name == "policy.pth" else src.read(name))
    elif kind == "weights_not_tensors":  # policy.pth that torch's safe loader refuses
        with zipfile.ZipFile(DEFAULT_CHECKPOINT) as src, zipfile.ZipFile(bad, "w") as z:
            for name in src.namelist():
                z.writestr(name, b"garbage" if name == "policy.pth" else src.read(name))
    elif kind == "dir_without_model":
        bad = tmp_path / kind
        bad.mkdir()
        (bad / "notes.txt").write_text("no model here")
    return bad


BAD_CHECKPOINTS = {
    "garbage": "not a zip archive",
    "empty_zip": "no 'data' entry",
    "random_files_zip": "no 'data' entry",
    "data_not_json": "'data' entry is not JSON",
    "data_json_list": "'data' entry is not a JSON object",
    "no_weights": "no policy weights",
    "truncated": "not a zip archive",
    "damaged_member": "damaged zip archive",
    "other_weights": "weights do not fit",
    "dir_without_model": "holds no model.zip",
    "weights_not_tensors": "policy.pth is not plain tensors",
}


@pytest.mark.parametrize("kind", BAD_CHECKPOINTS)
def test_bad_checkpoint_is_one_clear_line_naming_the_file(tmp_path, kind):
    bad = _bad_checkpoint(tmp_path, kind)
    with pytest.raises(ValueError) as info:
        LearnedPolicy(bad)
    msg = str(info.value)
    assert str(bad) in msg and BAD_CHECKPOINTS[kind] in msg
    assert "\n" not in msg and "NoneType" not in msg
    # torch's advice to load with weights_only=False (which would run the file's code) is
    # not passed on as a way out
    assert "will likely succeed" not in msg


def test_directory_of_run_directories_names_them():
    with pytest.raises(ValueError, match="residual_noisy"):
        LearnedPolicy(DEFAULT_CHECKPOINT.parent.parent)


@pytest.mark.slow
def test_bad_checkpoint_on_the_command_line_is_one_line_exit_2(tmp_path):
    """What a user of scripts/evaluate.py sees: one line naming the file, no traceback."""
    bad = _bad_checkpoint(tmp_path, "empty_zip")
    out = subprocess.run([sys.executable, "scripts/evaluate.py", "--policy", str(bad),
                          "--episodes", "1", "--no-progress"], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "no 'data' entry" in lines[0]


def test_unknown_policy_name_lists_the_choices(env):
    with pytest.raises(ValueError, match="learned"):
        load_policy("nonsense", env)


def test_checkpoint_for_another_env_layout_is_refused(env):
    other = gym.make("NeedleRegrasp-v0", tracker="oracle")
    other.observation_space = gym.spaces.Dict({
        **other.observation_space.spaces,
        "observation": gym.spaces.Box(-1, 1, (ob.OBS_SIZE + 1,), np.float32)})
    with pytest.raises(ValueError, match=r"observation vector has shape \(91,\), not the "
                                         r"NeedleRegrasp-v0 layout"):
        LearnedPolicy(DEFAULT_CHECKPOINT).check_env(other)
    other.close()


# ------------------------------------------------------------------- inputs and features
def test_wrapper_and_policy_inputs_agree(env):
    """LearnedEnv (training) sees what LearnedPolicy's inputs see, and steps the environment
    with the planner's action plus the scaled residual."""
    wrapped = LearnedEnv(gym.make("NeedleRegrasp-v0", tracker="oracle"))
    inputs = PolicyInputs.for_env(env)
    obs_w, _ = wrapped.reset(seed=5)
    obs, _ = env.reset(seed=5)
    inputs.reset()
    rng = np.random.default_rng(0)
    planned = []
    for _ in range(inputs.planner.sweep_steps() + 8):    # the needle sweep, then it plans
        mine = inputs(obs)
        assert mine["observation"].shape == (AUGMENTED_SIZE,)
        assert wrapped.observation_space["observation"].contains(mine["observation"])
        np.testing.assert_array_equal(mine["observation"], obs_w["observation"])
        planned.append(mine["observation"][ob.OBS_SIZE + 2])
        residual = rng.uniform(-1, 1, 14).astype(np.float32)
        obs_w, *_ = wrapped.step(residual)
        obs, *_ = env.step(compose(inputs.planner_action, residual, inputs.planner.phase))
    extra = mine["observation"][ob.OBS_SIZE:]
    assert planned[-1] == 1.0, "the oracle's estimate is exact: a grasp is planned"
    assert np.hypot(extra[3], extra[4]) == pytest.approx(1.0, abs=1e-5)
    # the planner's action and phase ride along: its action is the one composed with the residual
    np.testing.assert_array_equal(extra[7:21], inputs.planner_action)
    assert extra[21:].sum() == 1.0
    wrapped.close()


def test_policy_action_is_the_planner_action_plus_the_residual(env):
    policy = LearnedPolicy(DEFAULT_CHECKPOINT, env)
    obs, _ = env.reset(seed=8)
    policy.reset()
    shadow = PolicyInputs.for_env(env)
    phases = set()
    for _ in range(80):
        a = policy.act(obs)
        aug = shadow(obs)
        phase = shadow.planner.phase
        phases.add(phase)
        np.testing.assert_array_equal(a, compose(shadow.planner_action,
                                                 policy.act_augmented(aug), phase))
        if phase not in RESIDUAL_PHASES:          # PSM2 holds still as the planner says
            np.testing.assert_array_equal(a, shadow.planner_action)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    assert phases & set(RESIDUAL_PHASES) and phases - set(RESIDUAL_PHASES)


def test_network_runs_only_where_its_residual_is_used(env):
    """Outside the residual phases :func:`compose` discards the network's output, so the policy
    does not compute it there (the action is the planner's either way, as tested above). The
    RL candidate, whose output layer is not zero: the shipped network's residual is constant
    and never computed (below)."""
    policy = LearnedPolicy(RL_CANDIDATE, env)
    assert policy.constant is None
    calls = []
    network = policy.act_augmented
    policy.act_augmented = lambda aug: calls.append(1) or network(aug)
    obs, _ = env.reset(seed=8)
    policy.reset()
    used = 0
    for _ in range(80):
        obs, _, term, trunc, _ = env.step(policy.act(obs))
        used += policy.inputs.planner.phase in RESIDUAL_PHASES
        assert len(calls) == used
        if term or trunc:
            break
    assert 0 < used < 80


def test_a_zero_output_layer_is_a_constant_residual(env):
    """An actor whose last Linear layer has all-zero weights outputs tanh(its bias) for every
    observation: the shipped network (behaviour cloning's zero residual) is such a one, the RL
    candidate is not; with a bias the constant is tanh of it, equal to what the network
    computes on the observations of an episode."""
    shipped = LearnedPolicy(DEFAULT_CHECKPOINT, env)
    np.testing.assert_array_equal(constant_residual(shipped.policy), np.zeros(14, np.float32))
    np.testing.assert_array_equal(shipped.constant, np.zeros(14, np.float32))
    assert constant_residual(LearnedPolicy(RL_CANDIDATE, env).policy) is None
    biased = LearnedPolicy(DEFAULT_CHECKPOINT, env)
    head = biased.policy.actor.mu[-2]
    with th.no_grad():
        head.bias.copy_(th.linspace(-2.0, 2.0, 14))
    c = constant_residual(biased.policy)
    np.testing.assert_allclose(c, np.tanh(np.linspace(-2.0, 2.0, 14)), rtol=0, atol=1e-6)
    obs, _ = env.reset(seed=4)
    biased.reset()
    for _ in range(10):
        aug = biased.inputs(obs)
        np.testing.assert_array_equal(_eager_actor(biased, aug), c)
        obs, *_ = env.step(compose(biased.inputs.planner_action, c))
    with th.no_grad():
        head.weight[3, 7] = 1e-3                 # one weight off zero: not constant any more
    assert constant_residual(biased.policy) is None
    assert constant_residual(object()) is None


def test_a_constant_network_acts_as_when_it_is_computed():
    """With a constant residual the policy skips the network and its inputs; it acts exactly
    as the same policy computing them, step by step through two noisy episodes (cPFrp, 2 mm /
    10 deg, where the planner is told the noise at each episode's start), and the computing
    one did run its network there."""
    e = gym.make("NeedleRegrasp-v0", tracker="cpfrp", keypoint_noise_px=3,
                 ee_pos_noise_m=2e-3, ee_rot_noise_rad=0.17)
    fast = LearnedPolicy(DEFAULT_CHECKPOINT, e)
    slow = LearnedPolicy(DEFAULT_CHECKPOINT, e)
    slow.constant = None
    calls = []
    network = slow.act_augmented
    slow.act_augmented = lambda aug: calls.append(1) or network(aug)
    for seed in (2, 5):
        obs, _ = e.reset(seed=seed)
        fast.reset()
        slow.reset()
        for _ in range(150):
            a = fast.act(obs)
            np.testing.assert_array_equal(a, slow.act(obs))
            assert fast.status() == slow.status()
            obs, _, term, trunc, _ = e.step(a)
            if term or trunc:
                break
    e.close()
    assert calls


def test_jaw_history_is_the_previous_step(env):
    inputs = PolicyInputs.for_env(env)
    obs, _ = env.reset(seed=1)
    inputs.reset()
    first = inputs(obs)["observation"]
    jaw2 = ob.LAYOUT["jaw2"].start
    assert first[ob.OBS_SIZE + 1] == first[jaw2]      # at reset: the current angle
    a = np.zeros(14, dtype=np.float32)
    a[6], a[13] = -1.0, -1.0                          # close PSM2's jaw
    obs, *_ = env.step(a)
    second = inputs(obs)["observation"]
    assert second[jaw2] < first[jaw2]
    assert second[ob.OBS_SIZE + 1] == pytest.approx(first[jaw2])


def test_features_reproduce_the_environment_geometry(env):
    """The goal point and tangent in PSM2's frame that the features compute (torch, from
    desired_goal) equal the numpy geometry of the observation; the planned target lies where the
    planner would put the grasp."""
    from regrasp_env import geometry as geo

    wrapped = LearnedEnv(gym.make("NeedleRegrasp-v0", tracker="oracle"))
    feats = RegraspFeatures(wrapped.observation_space)
    obs, _ = wrapped.reset(seed=7)
    for _ in range(ScriptedPlanner().sweep_steps() + 3):    # the needle sweep, then it plans
        obs, *_ = wrapped.step(np.zeros(14, dtype=np.float32))
    batch = {k: th.as_tensor(v[None]) for k, v in obs.items()}
    f = feats(batch)[0].numpy()
    assert f.shape == (feats.features_dim,) and np.all(np.isfinite(f))
    o = ob.decode_dict({**obs, "observation": obs["observation"][:ob.OBS_SIZE]})
    H12 = ob.pose_from(o["ee2_in_ee1_pos"], o["ee2_in_ee1_rot"])
    H1n = ob.pose_from(o["est_pos"], o["est_rot"])
    goal_e2 = H12[:3, :3].T @ (o["desired_goal"][:3] - H12[:3, 3])
    alpha = ob.goal_angle(o["desired_goal"], H1n)
    tangent_e2 = H12[:3, :3].T @ H1n[:3, :3] @ geo.needle_tangents(alpha)
    np.testing.assert_allclose(f[12:15], goal_e2 * 100, atol=1e-4)
    np.testing.assert_allclose(f[18:21], tangent_e2, atol=1e-4)
    # target: the planned grasp's pivot sits d = 6 mm (the grasp depth) from the goal point
    target = f[23:26] / 100
    assert np.linalg.norm(target - goal_e2) == pytest.approx(6e-3, abs=1e-5)
    R = f[29:38].reshape(3, 3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
    wrapped.close()


def _arm_steps(env_kwargs, seed, steps=25):
    """Observations of one episode in which PSM1 holds still and PSM2 moves."""
    e = gym.make("NeedleRegrasp-v0", tracker="oracle", **env_kwargs)
    obs, info = e.reset(seed=seed)
    out = [(obs, e.unwrapped.psms[0].H_c_e, e.unwrapped.psms[1].H_c_e)]
    a = np.zeros(14, dtype=np.float32)
    a[6], a[13], a[7], a[11] = -1.0, 1.0, 0.3, 0.2
    for _ in range(steps - 1):
        obs, *_ = e.step(a)
        out.append((obs, e.unwrapped.psms[0].H_c_e, e.unwrapped.psms[1].H_c_e))
    e.close()
    return out


def test_smoothed_inputs_equal_the_raw_ones_without_noise():
    """With exact detections the kinematic filter's samples are all the same base-to-base pose,
    so the smoothed policy inputs are the raw ones."""
    smooth, raw = PolicyInputs(smoothing="kinematic"), PolicyInputs(smoothing="none")
    for obs, *_ in _arm_steps({}, seed=3):
        a, b = smooth(obs), raw(obs)
        np.testing.assert_allclose(a["observation"], b["observation"], atol=2e-6)
        np.testing.assert_allclose(a["achieved_goal"], b["achieved_goal"], atol=2e-6)


def test_smoothed_relative_pose_converges_to_the_truth_under_ee_noise():
    """Under 1 mm / 5 deg detection noise the filtered relative pose of the arms approaches the
    true one (~1/sqrt(n)), while the raw single-frame pose keeps its noise."""
    from regrasp_env import geometry as geo

    inputs = PolicyInputs(smoothing="kinematic")
    raw_err, smooth_err = [], []
    for obs, H1, H2 in _arm_steps({"ee_pos_noise_m": 1e-3, "ee_rot_noise_rad": np.radians(5)},
                                  seed=4, steps=40):
        true12 = geo.invert_transform(H1) @ H2
        o_raw = ob.decode(obs["observation"].astype(float))
        out = inputs(obs)
        o_s = ob.decode(out["observation"][:ob.OBS_SIZE].astype(float))
        for o, errs in ((o_raw, raw_err), (o_s, smooth_err)):
            errs.append(np.linalg.norm(o["ee2_in_ee1_pos"] - true12[:3, 3]))
        # PSM2's grasp point (the achieved goal) moves with the filtered relative pose
        H12 = ob.pose_from(o_s["ee2_in_ee1_pos"], o_s["ee2_in_ee1_rot"])
        np.testing.assert_allclose(out["achieved_goal"][:3],
                                   H12[:3, 3] + 6e-3 * H12[:3, 1], atol=1e-6)
    raw_late, smooth_late = np.mean(raw_err[20:]), np.mean(smooth_err[20:])
    assert raw_late > 1.0e-3                # two independent 1 mm / 5 deg detections
    assert smooth_late < 0.35 * raw_late    # a mean of 20-40 samples: ~1/sqrt(30) of it
    with pytest.raises(ValueError, match="smoothing"):
        PolicyInputs(smoothing="kalman")


def test_estimate_smoothing_is_an_exponential_moving_average():
    """Position: the EMA of the tracker's estimates (an analytic recursion); a constant estimate
    (the oracle's) and an invalid one (no tracker) pass unchanged; the goal follows the
    smoothed estimate; bad weights are refused."""
    from regrasp_env import geometry as geo

    e = gym.make("NeedleRegrasp-v0", tracker="cpfrp", keypoint_noise_px=3,
                 ee_pos_noise_m=2e-3, ee_rot_noise_rad=0.17)
    inputs = PolicyInputs(estimate_smoothing=0.3, smoothing="none")
    obs, _ = e.reset(seed=2)
    a = np.zeros(14, dtype=np.float32)
    a[6], a[13] = -1.0, 1.0
    ema = None
    raw_jit, smooth_jit, prev = [], [], None
    for _ in range(25):
        o = ob.decode(obs["observation"].astype(float))
        ema = o["est_pos"] if ema is None else ema + 0.3 * (o["est_pos"] - ema)
        out = inputs(obs)
        s_ = ob.decode(out["observation"][:ob.OBS_SIZE].astype(float))
        np.testing.assert_allclose(s_["est_pos"], ema, atol=1e-6)
        # the desired goal is the goal point on the smoothed needle
        H = ob.pose_from(s_["est_pos"], s_["est_rot"])
        alpha = ob.goal_angle(obs["desired_goal"], ob.pose_from(o["est_pos"], o["est_rot"]))
        g = H[:3, :3] @ geo.needle_points(alpha, 5.4e-3) + H[:3, 3]
        np.testing.assert_allclose(out["desired_goal"][:3], g, atol=1e-6)
        if prev is not None:
            raw_jit.append(np.linalg.norm(o["est_pos"] - prev[0]))
            smooth_jit.append(np.linalg.norm(s_["est_pos"] - prev[1]))
        prev = (o["est_pos"], s_["est_pos"])
        obs, *_ = e.step(a)
    assert np.median(smooth_jit) < 0.6 * np.median(raw_jit)
    e.close()
    for tracker in ("oracle", None):
        e = gym.make("NeedleRegrasp-v0", tracker=tracker)
        smooth, plain = PolicyInputs(), PolicyInputs(estimate_smoothing=1.0)
        obs, _ = e.reset(seed=4)
        for _ in range(5):
            x, y = smooth(obs), plain(obs)
            np.testing.assert_allclose(x["observation"], y["observation"], atol=2e-6)
            np.testing.assert_allclose(x["desired_goal"], y["desired_goal"], atol=2e-6)
            obs, *_ = e.step(a)
        e.close()
    for bad in (0.0, 1.5, True):
        with pytest.raises(ValueError, match="estimate_smoothing"):
            PolicyInputs(estimate_smoothing=bad)


@pytest.mark.parametrize("planner", [{}, {"smoothing": "none"}, {"estimate_smoothing": 0.3}])
def test_smoothed_inputs_are_the_filter_and_average_of_the_observations(planner):
    """The policy's smoothed relative pose and estimate are the kinematic filter and the moving
    average of the observations so far (both recomputed here, independently of the policy),
    whether the planner it corrects smooths as it does (it then reuses the planner's) or not."""
    from policies.base import ArmsRelativeFilter, EstimateSmoother

    e = gym.make("NeedleRegrasp-v0", tracker="cpfrp", keypoint_noise_px=3,
                 ee_pos_noise_m=2e-3, ee_rot_noise_rad=0.17)
    inputs = PolicyInputs(planner=planner)
    arms, ema = ArmsRelativeFilter(), EstimateSmoother(inputs.estimate_smoothing)
    obs, _ = e.reset(seed=5)
    inputs.reset()
    for _ in range(30):
        o = ob.decode_dict(obs)
        H12 = arms(o)
        out = inputs(obs)
        s_ = ob.decode(out["observation"][:ob.OBS_SIZE].astype(float))
        np.testing.assert_allclose(s_["ee2_in_ee1_pos"], H12[:3, 3], rtol=0, atol=1e-7)
        if o["est_valid"][0] > 0.5:
            S = ema(ob.pose_from(o["est_pos"], o["est_rot"]))
            np.testing.assert_allclose(s_["est_pos"], S[:3, 3], rtol=0, atol=1e-7)
            np.testing.assert_allclose(s_["est_rot"], ob.rot6(S), rtol=0, atol=1e-6)
        obs, *_ = e.step(compose(inputs.planner_action, np.zeros(14)))
    e.close()


# --------------------------------------------------------------------- SB3's public API
def _eager_actor(policy, aug):
    """The SB3 actor's output for one augmented observation, run eagerly in Python."""
    batch = {k: th.as_tensor(np.asarray(v, dtype=np.float32)[None]) for k, v in aug.items()}
    with th.no_grad():
        return policy.policy.actor(batch)[0].numpy()


def test_actions_are_the_actor_network_output_through_the_public_api(env):
    """act_augmented returns the deterministic actor's tanh output as is (the committed Table I
    depends on these exact bits); SB3's predict() agrees up to float32 rounding at 1 (its
    unscale_action for the [-1, 1] box)."""
    policy = LearnedPolicy(DEFAULT_CHECKPOINT, env)
    obs, _ = env.reset(seed=3)
    policy.reset()
    for _ in range(5):
        aug = policy.inputs(obs)
        a = policy.act_augmented(aug)
        np.testing.assert_array_equal(a, _eager_actor(policy, aug))
        predicted, _ = policy.policy.predict(aug, deterministic=True)
        np.testing.assert_allclose(predicted, a, rtol=0, atol=2.0 ** -23)
        obs, *_ = env.step(a)


def test_traced_actor_computes_the_network_bit_for_bit():
    """A loaded checkpoint acts through its TorchScript-traced actor, which gives the eager
    network's output bit for bit (the committed Table I depends on these bits) on the
    observations of a noisy episode; a policy handed in memory (training, its weights change)
    runs eagerly and follows a change of its weights."""
    e = gym.make("NeedleRegrasp-v0", tracker="cpfrp", keypoint_noise_px=3,
                 ee_pos_noise_m=2e-3, ee_rot_noise_rad=0.17)
    policy = LearnedPolicy(DEFAULT_CHECKPOINT, e)
    assert policy._actor is not None
    obs, _ = e.reset(seed=1)
    policy.reset()
    for _ in range(60):
        aug = policy.inputs(obs)
        np.testing.assert_array_equal(policy.act_augmented(aug), _eager_actor(policy, aug))
        a = policy.act_augmented(aug)
        obs, _, term, trunc, _ = e.step(compose(policy.inputs.planner_action, a))
        if term or trunc:
            break
    training = LearnedPolicy(env=e, sb3_policy=policy.policy)
    assert training._actor is None
    assert training.constant is None      # its weights change: never taken as constant
    aug = training.inputs(obs)
    before = training.act_augmented(aug)
    with th.no_grad():
        last = policy.policy.actor.mu[-2]
        last.bias.add_(1.0)
    try:
        assert not np.array_equal(training.act_augmented(aug), before)
    finally:
        with th.no_grad():
            last.bias.sub_(1.0)
    e.close()


# ------------------------------------------------------------------------- needle radius
def _run_dir(tmp_path, record=None, name="config.yaml"):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(DEFAULT_CHECKPOINT, run / "model.zip")
    if record is not None:
        (run / name).write_text(record)
    return run


def _radius_warnings(run, radius):
    e = gym.make("NeedleRegrasp-v0", tracker="oracle", needle_radius=radius)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        policy = LearnedPolicy(run, e)
        policy.check_env(e)                     # a second check does not warn again
    e.close()
    return [str(w.message) for w in caught if "needle radius" in str(w.message)]


def test_committed_checkpoints_were_trained_at_the_default_radius():
    radii, record = trained_needle_radii(DEFAULT_CHECKPOINT)
    assert radii == (5.4e-3,) and record == DEFAULT_CHECKPOINT.parent / "config.yaml"


def test_radius_mismatch_warns_once_naming_both_radii(tmp_path):
    run = _run_dir(tmp_path)                    # no record: trained at the default 5.4 mm
    assert _radius_warnings(run, 5.4e-3) == []
    found = _radius_warnings(run, 7e-3)
    assert len(found) == 1 and "5.4 mm" in found[0] and "7 mm" in found[0]


@pytest.mark.parametrize("record, name", [
    ("NeedleRegrasp-v0:\n  needle_radius_mm: 7.0\n", "config.yaml"),
    ("NeedleRegrasp-v0:\n  env_kwargs: {needle_radius: 0.007}\n", "config.yaml"),
    ('{"config": {"needle_radius_mm": 7.0}}', "meta.json"),
])
def test_radius_is_read_from_the_run_record(tmp_path, record, name):
    run = _run_dir(tmp_path, record, name)
    assert trained_needle_radii(run / "model.zip") == ((7e-3,), run / name)
    assert _radius_warnings(run, 7e-3) == []
    found = _radius_warnings(run, 5.4e-3)
    assert len(found) == 1 and "7 mm" in found[0] and "5.4 mm" in found[0]
    assert str(run / name) in found[0]


def test_variants_with_their_own_radii_are_all_trained_radii(tmp_path):
    run = _run_dir(tmp_path, "NeedleRegrasp-v0:\n  needle_radius_mm: 7.0\n  variants:\n"
                   "  - {tracker: oracle}\n  - {env_kwargs: {needle_radius: 0.0115}}\n")
    assert trained_needle_radii(run / "model.zip")[0] == (7e-3, 11.5e-3)
    assert _radius_warnings(run, 11.5e-3) == []
    assert "7 or 11.5 mm" in _radius_warnings(run, 5.4e-3)[0]


def test_unreadable_record_is_a_warning_and_the_default(tmp_path):
    run = _run_dir(tmp_path, "NeedleRegrasp-v0: {needle_radius_mm: [7\n")
    with pytest.warns(UserWarning, match="config.yaml"):
        assert trained_needle_radii(run / "model.zip") == ((5.4e-3,), None)


def test_plain_sb3_loads_the_committed_checkpoint():
    """``TD3.load(path, env=LearnedEnv(...))`` (plain stable-baselines3, no warning) gives the
    committed policy: its predictions are LearnedPolicy's residuals, and stepping the wrapped
    environment with them is acting with LearnedPolicy."""
    from stable_baselines3 import TD3

    env = LearnedEnv(gym.make("NeedleRegrasp-v0", tracker="oracle"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = TD3.load(DEFAULT_CHECKPOINT, env=env)
    policy = LearnedPolicy(DEFAULT_CHECKPOINT, env.env)     # it checks the raw environment
    obs, _ = env.reset(seed=12)
    for _ in range(10):
        residual, _ = model.predict(obs, deterministic=True)
        np.testing.assert_allclose(residual, policy.act_augmented(obs), rtol=0, atol=2.0 ** -23)
        obs, *_ = env.step(residual)
    env.close()
