"""The parts of the training pipeline: teacher, rollouts and behaviour cloning, the wrappers,
TD3+BC's update schedule and its public bookkeeping."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv

import regrasp_env  # noqa: F401
from policies.learned import AUGMENTED_SIZE
from policies.training import (
    EnvVariants,
    Episodes,
    FailureAsTimeout,
    Teacher,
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


@pytest.fixture(scope="module")
def env():
    e = gym.make("NeedleRegrasp-v0", tracker="oracle")
    yield e
    e.close()


@pytest.fixture(scope="module")
def demos(env):
    teacher = Teacher.for_env(env)
    return rollout(env, range(300, 303), teacher, None, 0.0, 0.0, np.random.default_rng(0))


# ------------------------------------------------------------------------------ teacher
def test_teacher_is_a_function_of_the_policy_inputs_and_succeeds(env, demos):
    data, outcomes = demos
    assert outcomes.get("success", 0) == 3
    # relabelling the recorded inputs with a fresh teacher gives the same actions
    fresh = Teacher.for_env(env)
    ep = data.episodes[0]
    for t in range(len(ep["label"])):
        obs_t = {k: ep["obs"][k][t] for k in Episodes.KEYS}
        np.testing.assert_array_equal(fresh.act(obs_t), ep["label"][t])


def test_teacher_refuses_the_raw_observation(env):
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="PolicyInputs"):
        Teacher.for_env(env).act(obs)


# ------------------------------------------------------------------------------ data
def test_recorded_episodes_are_consistent(demos):
    data, _ = demos
    assert len(data) == sum(len(e["label"]) for e in data.episodes)
    for e in data.episodes:
        T = len(e["label"])
        assert e["obs"]["observation"].shape == (T, AUGMENTED_SIZE) and e["action"].shape == (T, 14)
        np.testing.assert_array_equal(e["action"], e["label"])   # no DART noise asked for
        assert e["success"] and e["terminated"][-1] and not e["terminated"][:-1].any()
        np.testing.assert_array_equal(e["reward"][:-1], -1.0)      # the sparse -1/0 reward
        assert e["reward"][-1] == 0.0
    obs, labels = data.bc_tensors()
    assert labels.shape == (len(data), 14) and obs["desired_goal"].shape == (len(data), 4)


def test_dart_noise_changes_the_executed_motion_only(env):
    teacher = Teacher.for_env(env)
    data, _ = rollout(env, [300], teacher, None, 0.3, 1.0, np.random.default_rng(1))
    e = data.episodes[0]
    moved = np.abs(e["action"] - e["label"]).max(axis=0)
    assert moved[7:13].max() > 0.01 and moved[:7].max() == 0.0 and moved[13] == 0.0
    assert np.abs(e["action"]).max() <= 1.0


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
    obs, labels = data.bc_tensors()

    def mse():
        with th.no_grad():
            return float(((actor(obs) - labels.clamp(-0.98, 0.98)) ** 2).mean())

    before = mse()
    last = behaviour_clone(actor, data, 30, 64, 1e-2, np.random.default_rng(0))
    assert mse() < 0.5 * before and last == pytest.approx(mse(), rel=0.5)
    assert not actor.training
    assert math.isnan(behaviour_clone(actor, data, 0, 64, 1e-2, np.random.default_rng(0)))


# ------------------------------------------------------------------------------ wrappers
class _EndsOnFailure(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (1,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def __init__(self, success):
        self.success = success

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), -1.0, True, False, {"is_success": self.success}


@pytest.mark.parametrize("success", [True, False])
def test_failure_is_a_time_out_success_terminates(success):
    env = FailureAsTimeout(_EndsOnFailure(success))
    env.reset()
    _, _, terminated, truncated, _ = env.step(np.zeros(1))
    assert (terminated, truncated) == ((True, False) if success else (False, True))


def test_env_variants_pick_the_variant_from_the_seed():
    """Each seeded episode runs in the variant its seed selects, exactly as that variant made
    on its own would run it; every variant gets episodes; unseeded resets stay reproducible."""
    kwargs = [{}, {"ee_pos_noise_m": 2e-3, "ee_rot_noise_rad": 0.17}]
    cfg = TrainConfig(tracker="oracle", max_episode_steps=20,
                      variants=[{"env_kwargs": k} for k in kwargs])
    mix = make_raw_env(cfg)
    assert isinstance(mix, EnvVariants)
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
