"""The parts of the training pipeline: the residual's composition, demonstrations of the planner
and behaviour cloning, the wrappers, TD3+BC's update schedule and its public bookkeeping."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv

import regrasp_env  # noqa: F401
from policies.learned import (
    AUGMENTED_SIZE,
    RESIDUAL_BOUND,
    RESIDUAL_SCALE,
    LearnedPolicy,
    compose,
)
from policies.scripted import ScriptedPlanner
from policies.training import (
    AbsorbingFailure,
    EnvVariants,
    TrainConfig,
    behaviour_clone,
    build_model,
    make_raw_env,
    make_train_env,
    prefill,
    rollout,
    save_model,
)
from policies.training.config import ConfigError

GAMMA = 0.98


@pytest.fixture(scope="module")
def env():
    e = make_raw_env(TrainConfig(tracker="oracle"))
    yield e
    e.close()


@pytest.fixture(scope="module")
def demos(env):
    return rollout(env, range(300, 303), None, 0.0, 0.0, np.random.default_rng(0))


def _planner_episode(seed):
    """The scripted planner alone in the same (training) environment: steps, success."""
    e = make_raw_env(TrainConfig(tracker="oracle"))
    planner = ScriptedPlanner.for_env(e)
    obs, _ = e.reset(seed=seed)
    planner.reset()
    n = 0
    while True:
        obs, _, term, trunc, info = e.step(planner.act(obs))
        n += 1
        if term or trunc:
            e.close()
            return n, info["is_success"]


# ------------------------------------------------------------------------------ residual
def test_compose_adds_the_scaled_residual_to_psm2_motion_only():
    planner = np.linspace(-0.9, 0.9, 14).astype(np.float32)
    residual = np.zeros(14, dtype=np.float32)
    residual[7:13] = [0.2, -0.1, 0.3, -0.2, 0.1, 0.3]  # well inside the bound in both groups
    residual[:7] = residual[13] = 1.0                    # entries the residual does not correct
    a = compose(planner, residual)
    assert a.dtype == np.float32
    np.testing.assert_array_equal(a[:7], planner[:7])            # PSM1 and its jaw
    assert a[13] == planner[13]                                   # PSM2's jaw
    np.testing.assert_allclose(a[7:13], planner[7:13] + RESIDUAL_SCALE * residual[7:13],
                               rtol=0, atol=1e-7)
    big = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=np.float32)
    near_edge = planner.copy()
    near_edge[7:13] = [0.95, 0.9, 0.9, 0.0, 0.0, 0.0]
    a = compose(near_edge, np.r_[np.zeros(7), big, 0.0])
    assert a[7] == 1.0 and np.all(a[10:13] == 0.0)               # clipped; no rotation to add
    np.testing.assert_array_equal(compose(planner, np.zeros(14)), planner)


def test_the_residual_is_bounded_by_the_planners_own_command():
    """In each motion group the correction is at most RESIDUAL_BOUND of the planner's command:
    where the planner's command vanishes (PSM2 at its waypoint) the residual vanishes, and the
    corrected command never points against the planner's."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        planner = rng.uniform(-1, 1, 14).astype(np.float32) * rng.choice([0.02, 0.3, 1.0])
        residual = rng.uniform(-1, 1, 14).astype(np.float32)
        a = compose(planner, residual)
        for group in (slice(7, 10), slice(10, 13)):
            p, d = planner[group], a[group] - planner[group]
            assert np.linalg.norm(d) <= RESIDUAL_BOUND * np.linalg.norm(p) + 1e-6
            assert float(a[group] @ p) > 0.0 or not np.any(p)
    # a correction larger than the bound keeps its direction and is cut to the bound
    planner = np.zeros(14, dtype=np.float32)
    planner[7:10] = [0.3, 0.0, 0.4]                                 # norm 0.5
    residual = np.zeros(14, dtype=np.float32)
    residual[7:10] = [0.0, 1.0, 0.0]                                # 0.3 added, bound 0.25
    residual[10:13] = [1.0, 1.0, 1.0]                               # no planned rotation
    a = compose(planner, residual)
    np.testing.assert_allclose(a[7:10], [0.3, RESIDUAL_BOUND * 0.5, 0.4], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(a[10:13], 0.0)
    np.testing.assert_array_equal(compose(np.zeros(14), residual), np.zeros(14))


def _servo_translation(start: np.ndarray, waypoint: np.ndarray, residual_of,
                       steps: int) -> np.ndarray:
    """PSM2's position after ``steps`` steps of the planner's straight-line servo (the whole
    remaining error each step, saturated at one step, :func:`regrasp_env.actions.step_toward`'s
    translation) with ``residual_of(command)`` composed onto it, the arm moving exactly as
    commanded (``MAX_STEP_M`` per unit)."""
    from regrasp_env import actions as act

    move, shift = act.motion(act.PSM2), act.translation(act.PSM2)
    x = start.astype(float).copy()
    for _ in range(steps):
        planner = np.zeros(act.ACTION_SIZE, dtype=np.float32)
        planner[move] = act.saturate(np.r_[(waypoint - x) / act.MAX_STEP_M, np.zeros(3)])
        residual = np.zeros(act.ACTION_SIZE, dtype=np.float32)
        residual[shift] = residual_of(planner[shift])
        x += compose(planner, residual, "approach")[shift] * act.MAX_STEP_M
    return x


def test_a_bounded_residual_shapes_the_path_but_keeps_the_planners_waypoint(monkeypatch):
    """The consequence of the bound in the loop: whatever the network outputs, PSM2 still
    converges to the planner's waypoint (the correction vanishes with the planner's command, and
    below the bound it cannot cancel it), so the residual can bend the path to a waypoint but
    not move it. Checked with full-scale residuals against the command, across it and at random;
    with a bound of 1 the residual against the command holds PSM2 short of the waypoint, which
    is what the bound below 1 rules out."""
    from policies import learned
    from regrasp_env.actions import MAX_STEP_M

    rng = np.random.default_rng(3)
    start, waypoint = np.zeros(3), np.array([6.0e-3, -4.0e-3, 9.0e-3])   # 11.5 mm away

    def against(c: np.ndarray) -> np.ndarray:
        return -c / max(float(np.linalg.norm(c)), 1e-12)

    def across(c: np.ndarray) -> np.ndarray:
        v = np.cross(c, [0.0, 0.0, 1.0])
        return v / max(float(np.linalg.norm(v)), 1e-12)

    def at_random(c: np.ndarray) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, 3)

    for residual_of in (against, across, at_random):
        x = _servo_translation(start, waypoint, residual_of, steps=200)
        assert np.linalg.norm(x - waypoint) < 1e-3 * MAX_STEP_M, residual_of.__name__
    monkeypatch.setattr(learned, "RESIDUAL_BOUND", 1.0)
    held = _servo_translation(start, waypoint, against, steps=200)
    assert np.linalg.norm(held - waypoint) > 0.1 * MAX_STEP_M


def test_the_residual_acts_only_where_the_planner_moves_psm2():
    from policies.learned import RESIDUAL_PHASES
    from policies.scripted import PHASES

    planner = np.linspace(-0.9, 0.9, 14).astype(np.float32)
    residual = np.full(14, 0.5, dtype=np.float32)
    assert set(RESIDUAL_PHASES) == {"approach_far", "approach", "insert", "back_off"}
    for phase in PHASES:
        a = compose(planner, residual, phase)
        if phase in RESIDUAL_PHASES:
            np.testing.assert_array_equal(a, compose(planner, residual))
            assert not np.array_equal(a, planner)
        else:                     # waiting, or the jaw on or around the wire: PSM2 holds still
            np.testing.assert_array_equal(a, planner)


# ------------------------------------------------------------------------------ demonstrations
def test_demonstrations_are_the_planner_acting_alone(demos):
    """Zero residual: the recorded episodes have the lengths and outcomes of the scripted
    planner run on its own in the same environment."""
    data, outcomes = demos
    assert outcomes == {"success": 3}
    for seed, e in zip(range(300, 303), data.episodes, strict=True):
        assert (len(e["label"]), e["success"]) == _planner_episode(seed)


def test_recorded_episodes_are_consistent(demos):
    data, _ = demos
    assert len(data) == sum(len(e["label"]) for e in data.episodes)
    for e in data.episodes:
        T = len(e["label"])
        assert e["obs"]["observation"].shape == (T, AUGMENTED_SIZE) and e["action"].shape == (T, 14)
        assert not e["label"].any() and not e["action"].any()     # zero residual, no noise
        assert e["success"] and e["terminated"][-1] and not e["terminated"][:-1].any()
        np.testing.assert_array_equal(e["reward"][:-1], -1.0)      # the sparse -1/0 reward
        assert e["reward"][-1] == 0.0
        assert e["final_obs"]["observation"].shape == (AUGMENTED_SIZE,)
    obs, labels = data.bc_tensors()
    assert labels.shape == (len(data), 14) and obs["desired_goal"].shape == (len(data), 4)


def test_exploration_noise_moves_psm2_during_the_far_approach_only(env):
    data, _ = rollout(env, [300], None, 0.5, 1.0, np.random.default_rng(1))
    e = data.episodes[0]
    moved = np.abs(e["action"]).max(axis=0)
    assert moved[7:13].min() > 0.05 and moved[:7].max() == 0.0 and moved[13] == 0.0
    assert np.abs(e["action"]).max() <= 1.0
    # the noisy steps are the far approach: the planner's phase is the one-hot after the action
    phase = e["obs"]["observation"][:, -10:]
    from policies.scripted import PHASES
    noisy = np.abs(e["action"]).max(axis=1) > 0
    assert noisy.any() and np.all(phase[noisy, PHASES.index("approach_far")] == 1.0)
    assert not e["label"].any()                                   # the target stays zero
    none, _ = rollout(env, [300], None, 0.5, 0.0, np.random.default_rng(1))
    assert not none.episodes[0]["action"].any()                   # fraction 0: no noise


class _Linear(th.nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = th.nn.Linear(AUGMENTED_SIZE, 14)

    def forward(self, obs):
        return th.tanh(self.lin(obs["observation"]))


def test_behaviour_cloning_fits_the_labels(demos):
    data, _ = demos
    th.manual_seed(0)
    actor = _Linear()
    with th.no_grad():
        actor.lin.bias.fill_(0.5)                                 # far from the zero labels
    obs, labels = data.bc_tensors()

    def mse():
        with th.no_grad():
            return float(((actor(obs) - labels.clamp(-0.98, 0.98)) ** 2).mean())

    before = mse()
    last = behaviour_clone(actor, data, 30, 64, 1e-2, np.random.default_rng(0))
    assert mse() < 0.2 * before and last == pytest.approx(mse(), rel=1.0, abs=1e-3)
    assert not actor.training
    assert math.isnan(behaviour_clone(actor, data, 0, 64, 1e-2, np.random.default_rng(0)))


# ------------------------------------------------------------------------------ wrappers
class _OneStep(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (1,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def __init__(self, terminated, truncated, success):
        self.out = (terminated, truncated, success)

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, np.float32), {}

    def step(self, action):
        term, trunc, success = self.out
        return np.zeros(1, np.float32), (0.0 if success else -1.0), term, trunc, \
            {"is_success": success}


@pytest.mark.parametrize("terminated, truncated, success, reward", [
    (True, False, False, -1.0 / (1.0 - GAMMA)),    # a failure: the absorbing state's value
    (True, False, True, 0.0),                      # a success passes
    (False, True, False, -1.0),                    # a time-out passes (TD3 bootstraps there)
    (False, False, False, -1.0),                   # an ordinary step passes
])
def test_absorbing_failure_rewards_the_failed_state_value(terminated, truncated, success,
                                                          reward):
    env = AbsorbingFailure(_OneStep(terminated, truncated, success), GAMMA)
    env.reset()
    _, r, term, trunc, _ = env.step(np.zeros(1))
    assert r == pytest.approx(reward) and (term, trunc) == (terminated, truncated)
    with pytest.raises(ValueError, match="gamma"):
        AbsorbingFailure(_OneStep(True, False, False), 1.0)


def test_training_envs_end_a_failed_episode_at_once():
    """Opening PSM1's jaw drops the needle: the training environment ends the episode there
    (end_on_failure) with the absorbing value, where the evaluation environment runs on."""
    e = make_raw_env(TrainConfig(tracker="oracle", gamma=GAMMA))
    e.reset(seed=3)
    a = np.zeros(14, dtype=np.float32)
    a[6] = 1.0                                                    # open PSM1's jaw
    for _ in range(40):
        _, r, term, trunc, info = e.step(a)
        if term or trunc:
            break
    assert term and not trunc and info["failure_reason"] == "dropped"
    assert r == pytest.approx(-1.0 / (1.0 - GAMMA))
    e.close()


def test_env_variants_pick_the_variant_from_the_seed():
    """Each seeded episode runs in the variant its seed selects, exactly as that variant made
    on its own would run it; every variant gets episodes; unseeded resets stay reproducible."""
    kwargs = [{}, {"ee_pos_noise_m": 2e-3, "ee_rot_noise_rad": 0.17}]
    cfg = TrainConfig(tracker="oracle", max_episode_steps=20,
                      variants=[{"env_kwargs": k} for k in kwargs])
    mix = make_raw_env(cfg)
    assert isinstance(mix, EnvVariants)
    alone = [gym.make("NeedleRegrasp-v0", tracker="oracle", max_episode_steps=20,
                      end_on_failure=True, **k) for k in kwargs]
    picks = [mix.variant_of(s) for s in range(200)]
    assert 60 < sum(picks) < 140, "both variants are drawn"
    for seed in (0, 1, 2, 3, 4, 5):
        obs, info = mix.reset(seed=seed)
        ref, _ = alone[info["variant"]].reset(seed=seed)
        assert info["variant"] == mix.variant_of(seed)
        np.testing.assert_array_equal(obs["observation"], ref["observation"])
        assert mix.noise.ee_pos_m == kwargs[info["variant"]].get("ee_pos_noise_m", 0.0)
        a = np.zeros(14, dtype=np.float32)
        a[6] = -1.0
        np.testing.assert_array_equal(mix.step(a)[0]["observation"],
                                      alone[info["variant"]].step(a)[0]["observation"])
    mix2 = make_raw_env(cfg)
    for m in (mix, mix2):
        m.reset(seed=9)
    for _ in range(3):
        np.testing.assert_array_equal(mix.reset()[0]["observation"],
                                      mix2.reset()[0]["observation"])
    assert mix.needle_radius == alone[0].unwrapped.needle_radius
    for e in (mix, mix2, *alone):
        e.close()


def test_configured_env_has_the_configured_radius_and_refusals_are_named():
    e = make_raw_env(TrainConfig(needle_radius_mm=7.0, tracker="none"))
    assert e.unwrapped.needle_radius == 7e-3 and e.unwrapped.estimator is None
    e.close()
    with pytest.raises(ConfigError, match="training environment.*bogus"):
        make_raw_env(TrainConfig(env_kwargs={"bogus": 1}))
    with pytest.raises(ConfigError, match="training environment.*nonsense"):
        make_raw_env(TrainConfig(tracker="nonsense"))


# ------------------------------------------------------------------------------ TD3+BC
def test_untrained_model_is_the_planner(demos, env):
    """The actor's output layer starts at zero: the untrained learned policy's actions are the
    scripted planner's, bit for bit."""
    cfg = TrainConfig(net_arch=(16, 16), buffer_size=2000, batch_size=16)
    venv = DummyVecEnv([lambda: make_train_env(cfg)])
    model = build_model(cfg, venv)
    learned = LearnedPolicy(None, env, sb3_policy=model.policy)
    planner = ScriptedPlanner.for_env(env)
    obs, _ = env.reset(seed=301)
    learned.reset()
    planner.reset()
    for _ in range(60):
        a = learned.act(obs)
        np.testing.assert_array_equal(a, planner.act(obs))
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    venv.close()


def test_td3bc_update_schedule_and_bookkeeping(demos, tmp_path):
    """Critic pre-training leaves the actor and the counter alone; train() counts its critic
    updates, keeps the actor frozen through the warm-up, then updates it every policy_delay;
    the losses reach SB3's logger and dump_losses averages them since the last dump."""
    data, _ = demos
    cfg = TrainConfig(net_arch=(16, 16), buffer_size=2000, batch_size=16, policy_delay=2,
                      critic_warmup_steps=4, max_episode_steps=60)
    venv = DummyVecEnv([lambda: make_train_env(cfg)])
    model = build_model(cfg, venv)
    assert isinstance(model.logger, Logger) and model.logger.output_formats == []
    assert prefill(model.replay_buffer, data) == len(data) == model.replay_buffer.size()
    model.set_demonstrations(*data.bc_tensors())

    def actor_params():
        return [p.detach().clone() for p in model.actor.parameters()]

    def same(a, b):
        return all(th.equal(x, y) for x, y in zip(a, b, strict=True))

    a0 = actor_params()
    c0 = [p.detach().clone() for p in model.critic.parameters()]
    assert math.isfinite(model.train_critic(3, 16))
    assert model.n_updates == 0 and same(a0, actor_params())
    assert not same(c0, [p.detach() for p in model.critic.parameters()])
    model.train(4, 16)                       # updates 1-4: within the warm-up
    assert model.n_updates == 4 and same(a0, actor_params())
    losses = model.dump_losses()
    assert math.isfinite(losses["critic_loss"]) and math.isnan(losses["actor_loss"])
    model.train(4, 16)                       # updates 5-8: actor at 6 and 8
    assert model.n_updates == 8 and not same(a0, actor_params())
    counts = dict(model.logger.name_to_count)
    assert counts["train/critic_loss"] == 4 and counts["train/actor_loss"] == 2
    assert counts["train/bc_loss"] == 2
    losses = model.dump_losses()
    assert all(math.isfinite(v) for v in losses.values())
    assert "train/critic_loss" not in model.logger.name_to_value     # dumped
    # saving drops the optimisers' moments in the file but keeps them in memory
    state = model.actor.optimizer.state_dict()["state"]
    assert state
    save_model(model, tmp_path / "m.zip")
    assert model.actor.optimizer.state_dict()["state"].keys() == state.keys()
    venv.close()


def test_prefill_marks_time_outs_and_terminals(demos):
    """The last transition of an episode is done; terminal (no bootstrap) where the episode
    terminated, a time-out (bootstrap) where it was cut."""

    class _Buffer:
        def __init__(self):
            self.rows = []

        def add(self, obs, nxt, action, reward, done, infos):
            self.rows.append((bool(done[0]), infos[0]["TimeLimit.truncated"]))

    data, _ = demos
    cut = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.episodes[0].items()}
    T = len(cut["label"]) // 2
    for k in ("label", "action", "reward", "terminated", "truncated"):
        cut[k] = cut[k][:T]
    cut["obs"] = {k: v[:T] for k, v in cut["obs"].items()}
    from policies.training.data import Episodes
    both = Episodes()
    both.episodes = [data.episodes[0], cut]
    buf = _Buffer()
    assert prefill(buf, both) == len(data.episodes[0]["label"]) + T
    n0 = len(data.episodes[0]["label"])
    assert buf.rows[n0 - 1] == (True, False)               # terminated by the success
    assert buf.rows[-1] == (True, True)                    # cut: a time-out
    assert not any(d for d, _ in buf.rows[:n0 - 1])
