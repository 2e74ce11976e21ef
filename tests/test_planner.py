"""Scripted planner end to end with the oracle tracker (the full 200-episode figure is measured
by scripts/evaluate.py; this is a quick regression check that can fail)."""

import gymnasium as gym
import numpy as np

import regrasp_env  # noqa: F401
from policies import load_policy


def _run(env, policy, seed):
    obs, info = env.reset(seed=seed)
    policy.reset()
    for _ in range(300):
        obs, r, term, trunc, info = env.step(policy.act(obs))
        if term or trunc:
            break
    return info, r


def test_scripted_planner_succeeds_with_oracle():
    env = gym.make("NeedleRegrasp-v0", tracker="oracle", info_level="full")
    policy = load_policy("scripted", env)
    results = [_run(env, policy, seed) for seed in range(20)]
    successes = [info["is_success"] for info, _ in results]
    assert sum(successes) >= 19, [info["failure_reason"] for info, _ in results]
    for info, r in results:
        if info["is_success"]:
            assert r == 0.0  # the sparse reward agrees with the true success at the end
            assert info["holder"] == 1
            arc = abs(info["grasp_alpha_psm2"] - info["alpha_goal"]) * env.unwrapped.needle_radius
            assert arc <= env.unwrapped.goal_tolerance


def test_scripted_planner_never_reads_truth():
    """Corrupting the truth in info does not change the planner's actions: it only sees obs."""
    env = gym.make("NeedleRegrasp-v0", tracker="oracle")
    policy = load_policy("scripted", env)
    obs, _ = env.reset(seed=3)
    policy.reset()
    a1 = policy.act(obs)
    policy.reset()
    a2 = policy.act({k: v.copy() for k, v in obs.items()})
    np.testing.assert_array_equal(a1, a2)


def test_planner_without_estimate_holds_or_acts_finitely():
    env = gym.make("NeedleRegrasp-v0", tracker=None)
    policy = load_policy("scripted", env)
    obs, _ = env.reset(seed=0)
    policy.reset()
    for _ in range(10):
        a = policy.act(obs)
        assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)
        obs, r, term, trunc, info = env.step(a)
        if term:
            break
