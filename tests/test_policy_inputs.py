"""What a policy is given: the environment, its arguments, its observations (one clear line for
each mistake a user makes from Python)."""

import math
import pathlib

import gymnasium as gym
import numpy as np
import pytest

import regrasp_env  # noqa: F401
from policies import load_policy
from policies.base import run_episode
from policies.scripted import ScriptedPlanner
from regrasp_env import observation as ob
from regrasp_env.config import ConfigError


@pytest.fixture(scope="module")
def env():
    e = gym.make("NeedleRegrasp-v0", tracker="oracle")
    yield e
    e.close()


@pytest.fixture(scope="module")
def obs(env):
    o, _ = env.reset(seed=0)
    return o


@pytest.mark.parametrize("name", ["scripted", "learned"])
def test_an_observation_that_is_not_one_observation_dict_is_one_line(env, obs, name):
    """A vector environment's batch failed inside numpy's matmul (the planner) or was called a
    wrong length (the learned policy, 'must have 90 entries, got shape (2, 90)'); the
    (obs, info) pair and the bare vector failed with IndexError / TypeError."""
    policy = load_policy(name, env)
    policy.reset()
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    with pytest.raises(ValueError, match="got a batch of 2 .*its own policy"):
        policy.act(batch)
    with pytest.raises(ValueError, match=r"got a tuple \(pass obs, not the \(obs, info\)"):
        policy.act((obs, {}))
    with pytest.raises(ValueError, match="acts on the observation dict with keys"):
        policy.act(obs["observation"])
    short = dict(obs, desired_goal=obs["desired_goal"][:3])
    with pytest.raises(ValueError, match=r"observation\['desired_goal'\] must have 4 entries"):
        policy.act(short)
    policy.act(obs)                                    # the real one still works


@pytest.mark.parametrize("field", ["jaw2", "est_valid", "est_rot"])
def test_an_observation_with_nan_names_its_field(env, obs, field):
    """NaN in jaw2 ran the episode to 'missed', in est_valid it read as 'no estimate', in
    est_rot it failed as 'SVD did not converge'."""
    policy = load_policy("scripted", env)
    policy.reset()
    vec = obs["observation"].copy()
    vec[ob.LAYOUT[field]] = np.nan
    with pytest.raises(ValueError, match=f"the observation has NaN or inf in {field}$"):
        policy.act(dict(obs, observation=vec))
    with pytest.raises(ValueError, match="NaN or inf in achieved_goal"):
        policy.act(dict(obs, achieved_goal=np.full(4, np.inf, np.float32)))


def test_load_policy_takes_a_path_as_a_path_and_refuses_what_is_not_a_policy(tmp_path,
                                                                           monkeypatch):
    """Path('learned') loaded the committed checkpoint, not ./learned/model.zip; '' loaded
    ./model.zip from the working directory."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "learned").mkdir()
    with pytest.raises(ValueError, match="holds no model.zip"):
        load_policy(pathlib.Path("learned"))              # the directory, which is empty
    with pytest.raises(ValueError, match="policy name is empty"):
        load_policy("")
    with pytest.raises(TypeError, match="env must be a NeedleRegrasp-v0 environment .*CartPole"):
        load_policy("scripted", gym.make("CartPole-v1"))
    with pytest.raises(TypeError, match="env must be a NeedleRegrasp-v0 environment .*str"):
        load_policy("learned", "NeedleRegrasp-v0")
    flat = gym.wrappers.FlattenObservation(gym.make("NeedleRegrasp-v0"))
    with pytest.raises(TypeError, match="a wrapper changes it"):
        load_policy("scripted", flat)
    flat.close()


def test_the_environment_gives_the_planner_its_constants(env):
    with pytest.raises(TypeError, match=r"the environment gives needle_radius; leave it out"):
        load_policy("scripted", env, needle_radius=7e-3)
    assert load_policy("scripted", env, sweep="never").sweep == "never"


@pytest.mark.parametrize("kwargs, match", [
    ({"wire_radius": -1.0}, r"wire_radius \(m\) must lie in \[0, 0.0005\]"),
    ({"wire_radius": math.nan}, r"wire_radius \(m\)"),
    ({"wire_radius": 0.05}, r"wire_radius \(m\) must lie in"),
    ({"wire_radius": 0.0}, r"wire_radius \(m\) must be positive"),
    ({"needle_radius": 1.0}, r"needle_radius \(m\) must lie in \[0.003, 0.03\]"),
    ({"needle_radius": True}, r"needle_radius \(m\)"),
    ({"needle_radius": "x"}, r"needle_radius \(m\)"),
])
def test_the_planners_geometry_is_checked(kwargs, match):
    """A wire radius of -1 m, NaN or 5 cm, and a needle of 1 m, were accepted: every episode
    timed out, or each plan took 23 s."""
    with pytest.raises(ConfigError, match=match):
        ScriptedPlanner(**kwargs)


def test_the_planners_objects_and_attempts_are_checked():
    with pytest.raises(TypeError, match="box must be a regrasp_env.geometry.GraspBox, got str"):
        ScriptedPlanner(box="x")
    with pytest.raises(TypeError, match="candidates must be a regrasp_env.task.GraspCandidates"):
        ScriptedPlanner(candidates="x")                  # failed at step 21 inside str.replace
    with pytest.raises(ValueError, match="max_attempts or its legacy name max_retries, not both"):
        ScriptedPlanner(max_attempts=5, max_retries=0)  # max_retries won silently
    assert ScriptedPlanner().max_attempts == 3
    assert ScriptedPlanner(max_retries=0).max_attempts == 1
    assert ScriptedPlanner(max_attempts=5).max_attempts == 5


@pytest.mark.parametrize("seed", [1.7, True, "1", None])
def test_run_episode_takes_an_integer_seed(env, seed):
    """1.7, True and '1' ran seed 1 silently; None was int()'s TypeError."""
    with pytest.raises(TypeError, match="seed must be an integer"):
        run_episode(load_policy("scripted", env), env, seed)


@pytest.mark.filterwarnings("ignore:learned policy .* was trained with needle radius")
@pytest.mark.parametrize("name", ["scripted", "learned"])
def test_a_policy_built_for_another_needle_is_refused_where_it_meets_the_environment(name):
    """Built without the environment (the default 5.4 mm needle), a policy failed every episode
    of a 10 mm environment (0 of 4 against 4 of 4 built for it), without a word."""
    big = gym.make("NeedleRegrasp-v0", tracker="oracle", needle_radius=10e-3)
    policy = load_policy(name)
    with pytest.raises(ValueError, match=r"built for another set-up \(needle radius 5.4 mm, "
                                         r"the environment's 10 mm\)"):
        run_episode(policy, big, 0)
    info, _ = run_episode(load_policy(name, big), big, 0)
    assert info["is_success"]
    big.close()


def test_a_learned_policy_names_goal_in_observation():
    """The message was 2,300 characters of the whole Dict space, without the cause."""
    goal = gym.make("NeedleRegrasp-v0", tracker="oracle", goal_in_observation=True)
    with pytest.raises(ValueError) as err:
        load_policy("learned", goal)
    text = str(err.value)
    assert "goal_in_observation=True" in text and "\n" not in text and len(text) < 300
    goal.close()
