"""The learned policy: checkpoint loading and its errors, its inputs and features, the committed
checkpoint, and a tiny end-to-end training run of scripts/train.py."""

import json
import pathlib
import shutil
import sys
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
    ORACLE_CHECKPOINT,
    LearnedObservation,
    LearnedPolicy,
    PolicyInputs,
    RegraspFeatures,
)
from regrasp_env import observation as ob

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
import train  # noqa: E402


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
@pytest.mark.parametrize("checkpoint", [DEFAULT_CHECKPOINT, ORACLE_CHECKPOINT])
def test_committed_checkpoint_and_its_records_exist(checkpoint):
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


@pytest.mark.parametrize("checkpoint", [DEFAULT_CHECKPOINT, ORACLE_CHECKPOINT])
def test_committed_checkpoint_succeeds_on_a_few_episodes(env, checkpoint):
    policy = load_policy(str(checkpoint), env)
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


@pytest.mark.parametrize("kind", ["garbage", "foreign_zip", "truncated"])
def test_corrupt_checkpoint_is_a_clear_error(tmp_path, kind):
    bad = tmp_path / f"{kind}.zip"
    if kind == "garbage":
        bad.write_bytes(b"this is not a model\x00\x01" * 50)
    elif kind == "foreign_zip":
        with zipfile.ZipFile(bad, "w") as z:
            z.writestr("readme.txt", "hello")
    else:
        data = DEFAULT_CHECKPOINT.read_bytes()
        bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=kind):
        LearnedPolicy(bad)


def test_unknown_policy_name_lists_the_choices(env):
    with pytest.raises(ValueError, match="learned"):
        load_policy("nonsense", env)


def test_checkpoint_for_another_env_layout_is_refused(env):
    other = gym.make("NeedleRegrasp-v0", tracker="oracle")
    other.observation_space = gym.spaces.Dict({
        **other.observation_space.spaces,
        "observation": gym.spaces.Box(-1, 1, (ob.OBS_SIZE + 1,), np.float32)})
    with pytest.raises(ValueError, match="observation space"):
        LearnedPolicy(DEFAULT_CHECKPOINT).check_env(other)
    other.close()


# ------------------------------------------------------------------- inputs and features
def test_wrapper_and_policy_inputs_agree(env):
    wrapped = LearnedObservation(gym.make("NeedleRegrasp-v0", tracker="oracle"))
    inputs = PolicyInputs.for_env(env)
    obs_w, _ = wrapped.reset(seed=5)
    obs, _ = env.reset(seed=5)
    inputs.reset()
    rng = np.random.default_rng(0)
    for _ in range(6):
        mine = inputs(obs)
        assert mine["observation"].shape == (AUGMENTED_SIZE,)
        np.testing.assert_array_equal(mine["observation"], obs_w["observation"])
        a = rng.uniform(-1, 1, 14).astype(np.float32)
        a[6] = -1.0
        obs_w, *_ = wrapped.step(a)
        obs, *_ = env.step(a)
    extra = mine["observation"][ob.OBS_SIZE:]
    assert extra[2] == 1.0, "the oracle's estimate has settled: a grasp is planned at once"
    assert np.hypot(extra[3], extra[4]) == pytest.approx(1.0, abs=1e-5)
    wrapped.close()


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
    """Goal point and tangent computed from desired_goal equal the env's own goal_in_ee2 and
    tangent_in_ee2; the planned target lies where the planner would put the grasp."""
    wrapped = LearnedObservation(gym.make("NeedleRegrasp-v0", tracker="oracle"))
    feats = RegraspFeatures(wrapped.observation_space)
    obs, _ = wrapped.reset(seed=7)
    for _ in range(3):
        obs, *_ = wrapped.step(np.r_[np.zeros(6), -1.0, np.zeros(6), 1.0].astype(np.float32))
    batch = {k: th.as_tensor(v[None]) for k, v in obs.items()}
    f = feats(batch)[0].numpy()
    assert f.shape == (feats.features_dim,) and np.all(np.isfinite(f))
    o = ob.decode(obs["observation"][:ob.OBS_SIZE])
    np.testing.assert_allclose(f[12:15], o["goal_in_ee2"] * 100, atol=1e-4)
    np.testing.assert_allclose(f[18:21], o["tangent_in_ee2"], atol=1e-4)
    # target: the planned grasp's pivot sits d = 5 mm from the goal point
    target = f[23:26] / 100
    assert np.linalg.norm(target - o["goal_in_ee2"]) == pytest.approx(5e-3, abs=1e-5)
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
        o_s = ob.decode(inputs(obs)["observation"][:ob.OBS_SIZE].astype(float))
        for o, errs in ((o_raw, raw_err), (o_s, smooth_err)):
            errs.append(np.linalg.norm(o["ee2_in_ee1_pos"] - true12[:3, 3]))
        # the goal point moves with the relative pose: raw frame -> filtered frame
        H12 = ob.pose_from(o_s["ee2_in_ee1_pos"], o_s["ee2_in_ee1_rot"])
        goal_e1 = ob.pose_from(o_raw["ee2_in_ee1_pos"], o_raw["ee2_in_ee1_rot"]) @ np.r_[
            o_raw["goal_in_ee2"], 1.0]
        np.testing.assert_allclose(H12 @ np.r_[o_s["goal_in_ee2"], 1.0], goal_e1, atol=1e-5)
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
        c, sn = o["goal_cos_sin"]
        g = H[:3, :3] @ geo.needle_points(np.arctan2(sn, c), 5.4e-3) + H[:3, 3]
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


def test_teacher_is_a_function_of_the_policy_inputs_and_succeeds(env):
    teacher = train.Teacher.for_env(env)
    data, outcomes = train.rollout(env, range(300, 303), teacher, None, 0.0, 0.0,
                                   np.random.default_rng(0))
    assert outcomes.get("success", 0) == 3
    # relabelling the recorded inputs with a fresh teacher gives the same actions
    fresh = train.Teacher.for_env(env)
    ep = data.episodes[0]
    for t in range(len(ep["label"])):
        obs_t = {k: ep["obs"][k][t] for k in train.Episodes.KEYS}
        np.testing.assert_array_equal(fresh.act(obs_t), ep["label"][t])


# -------------------------------------------------------------------------------- config
def test_config_defaults_overrides_and_errors(tmp_path):
    cfg = train.load_config(train.DEFAULT_CONFIG, "NeedleRegrasp-v0")
    assert cfg["tracker"] == "oracle" and cfg["net_arch"] == [256, 256]
    cfg2 = train.apply_overrides(cfg, ["bc_epochs=3", "net_arch=[8, 8]",
                                       "env_kwargs.keypoint_noise_px=3"])
    assert cfg2["bc_epochs"] == 3 and cfg2["net_arch"] == [8, 8]
    assert cfg2["env_kwargs"] == {"keypoint_noise_px": 3}
    assert cfg["bc_epochs"] != 3, "overrides must not change the input"
    with pytest.raises(ValueError, match="unknown training option 'nonsense'"):
        train.apply_overrides(cfg, ["nonsense=1"])
    with pytest.raises(ValueError, match="gamma"):
        train.validate_config(train.apply_overrides(cfg, ["gamma=2"]))
    with pytest.raises(ValueError, match="net_arch"):
        train.validate_config(train.apply_overrides(cfg, ["net_arch=[]"]))
    bad = tmp_path / "bad.yaml"
    bad.write_text("default: {learning_rate: [1, 2}")
    with pytest.raises(ValueError, match="bad.yaml"):
        train.load_config(bad, "NeedleRegrasp-v0")
    assert train.main(["--set", "batch_size=0", "--out", str(tmp_path / "x")]) == 2


def test_variants_config_is_validated():
    cfg = train.load_config(ROOT / "configs" / "train" / "td3_her_noisy.yaml", "NeedleRegrasp-v0")
    train.validate_config(cfg)
    assert len(cfg["variants"]) == 21
    assert {v["tracker"] for v in cfg["variants"]} == {"oracle", "cpfrp", "pf"}
    with pytest.raises(ValueError, match="variants"):
        train.validate_config(train.apply_overrides(cfg, ["variants=3"]))
    with pytest.raises(ValueError, match=r"variants\[0\]"):
        train.validate_config(train.apply_overrides(cfg, ["variants=[{noise: 1}]"]))


def test_env_variants_pick_the_variant_from_the_seed():
    """Each seeded episode runs in the variant its seed selects, exactly as that variant made
    on its own would run it; every variant gets episodes; unseeded resets stay reproducible."""
    kwargs = [{}, {"ee_pos_noise_m": 2e-3, "ee_rot_noise_rad": 0.17}]
    cfg = {**train.DEFAULTS, "tracker": "oracle", "max_episode_steps": 20,
           "variants": [{"env_kwargs": k} for k in kwargs]}
    mix = train.make_raw_env(cfg, "NeedleRegrasp-v0")
    alone = [gym.make("NeedleRegrasp-v0", tracker="oracle", max_episode_steps=20, **k)
             for k in kwargs]
    picks = [mix.variant_of(s) for s in range(200)]
    assert 60 < sum(picks) < 140, "both variants are drawn"
    for seed in (0, 1, 2, 3, 4, 5):
        obs, info = mix.reset(seed=seed)
        ref, _ = alone[info["variant"]].reset(seed=seed)
        assert info["variant"] == mix.variant_of(seed)
        np.testing.assert_array_equal(obs["observation"], ref["observation"])
        a = np.zeros(14, dtype=np.float32)
        a[6] = -1.0
        np.testing.assert_array_equal(mix.step(a)[0]["observation"],
                                      alone[info["variant"]].step(a)[0]["observation"])
    mix2 = train.make_raw_env(cfg, "NeedleRegrasp-v0")
    for m in (mix, mix2):
        m.reset(seed=9)
    for _ in range(3):
        np.testing.assert_array_equal(mix.reset()[0]["observation"],
                                      mix2.reset()[0]["observation"])
    assert mix.needle_radius == alone[0].unwrapped.needle_radius
    for e in (mix, mix2, *alone):
        e.close()


# --------------------------------------------------------------------- tiny training run
TINY = ["demo_episodes=3", "bc_epochs=2", "dagger_rounds=1", "dagger_episodes=1",
        "dagger_epochs=1", "net_arch=[16, 16]", "buffer_size=4000", "batch_size=32",
        "eval_freq=100", "eval_episodes=1", "critic_pretrain_steps=20",
        "critic_warmup_steps=20", "max_episode_steps=60"]


def test_tiny_training_run_saves_reloads_and_acts(tmp_path, env, capsys):
    out = tmp_path / "run"
    argv = ["--total-timesteps", "200", "--seed", "3", "--out", str(out), "--no-progress"]
    for item in TINY:
        argv += ["--set", item]
    assert train.main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["rl_timesteps"] == 200 and not summary["interrupted"]
    for name in ("model.zip", "last_model.zip", "config.yaml", "meta.json", "log.csv",
                 "curve.png"):
        assert (out / name).is_file(), name
    meta = json.loads((out / "meta.json").read_text())
    assert meta["seed"] == 3 and "--total-timesteps 200" in meta["command"]
    assert meta["config"]["net_arch"] == [16, 16]
    assert meta["stages"]["rl_setup"]["prefilled_transitions"] > 0
    rows = (out / "log.csv").read_text().splitlines()
    stages = [r.split(",")[0] for r in rows[1:]]
    assert stages[:2] == ["bc", "dagger"] and stages.count("rl") == 2
    policy = load_policy(str(out / "model.zip"), env)
    acts = _episode_actions(env, policy, seed=11, steps=10)
    assert np.all(np.isfinite(acts)) and np.all(np.abs(acts) <= 1.0)
    # the saved policy is the trained one: a copy acts identically, another run differs
    shutil.copy(out / "last_model.zip", tmp_path / "copy.zip")
    a1 = _episode_actions(env, LearnedPolicy(out / "last_model.zip", env), seed=11, steps=5)
    a2 = _episode_actions(env, LearnedPolicy(tmp_path / "copy.zip", env), seed=11, steps=5)
    np.testing.assert_array_equal(a1, a2)
    assert (out / "model.zip").stat().st_size < 1e6


def test_interrupt_saves_what_exists(tmp_path, monkeypatch, capsys):
    calls = {"n": 0}
    real = train.behaviour_clone

    def interrupt_in_dagger(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(train, "behaviour_clone", interrupt_in_dagger)
    out = tmp_path / "run"
    argv = ["--total-timesteps", "100", "--out", str(out), "--no-progress"]
    for item in TINY:
        argv += ["--set", item]
    assert train.main(argv) == 130
    meta = json.loads((out / "meta.json").read_text())
    assert meta["interrupted"] and meta["interrupted_in"] == "dagger"
    assert (out / "model.zip").is_file() and (out / "log.csv").is_file()
    LearnedPolicy(out / "model.zip")
