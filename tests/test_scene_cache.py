"""The reset scene cache (``regrasp_env.task.SCENE_CACHE``): a kept scene is the one a fresh
search draws from the same generator state on the same rig, and leaves the generator where the
search would; another rig, seed or needle searches again."""

import gymnasium as gym
import numpy as np
import pytest

import regrasp_env  # noqa: F401  (registers the environment)
from regrasp_env import task
from regrasp_env.env import NeedleRegraspEnv


def _reset(seed, **kwargs):
    """An episode's start on a new environment: the scene, the first observation and the
    generator's next draw (which depends on where the scene search left it)."""
    env = gym.make("NeedleRegrasp-v0", tracker="cpfrp", info_level="full", **kwargs)
    obs, info = env.reset(seed=seed)
    u = env.unwrapped
    out = (info["needle_pose_in_ee1"].copy(), info["alpha_goal"], obs["observation"].copy(),
           obs["desired_goal"].copy(), u.np_random.random(), u.psms[1].q.copy())
    env.close()
    return out


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.fixture
def cold(monkeypatch):
    """An empty cache, and a count of the searches made."""
    monkeypatch.setattr(task, "SCENE_CACHE", task.OrderedDict())
    searches = []
    draw = task.SceneSampler._draw

    def counted(self, *args):
        searches.append(1)
        return draw(self, *args)

    monkeypatch.setattr(task.SceneSampler, "_draw", counted)
    return searches


def test_kept_scene_is_the_searched_one(cold):
    first = _reset(3)
    again = _reset(3)
    assert len(cold) == 1                          # the second reset did not search
    assert _same(first, again)
    task.SCENE_CACHE.clear()
    assert _same(_reset(3), first) and len(cold) == 2


def test_a_kept_scene_is_not_shared_with_the_caller(cold):
    env = NeedleRegraspEnv(tracker="oracle")
    env.reset(seed=5)
    env.unwrapped.state.H_c_n[:3, 3] += 1.0        # an episode moves its needle
    before = env.unwrapped.state.H_c_n.copy()
    env.reset(seed=5)
    assert not np.array_equal(env.unwrapped.state.H_c_n, before)
    env.close()


def test_another_needle_searches_again(cold):
    fixed = _reset(4)
    other = _reset(4, needle_radius=7.0e-3)
    assert len(cold) == 2 and len(task.SCENE_CACHE) == 2
    assert not np.array_equal(fixed[0], other[0])


def test_another_rig_searches_again(cold):
    """The same generator state with PSM2's base moved by 2 mm is another search."""
    env = NeedleRegraspEnv(tracker="oracle")
    u = env.unwrapped
    psm1, psm2 = u.psms
    first = u.sampler.sample(np.random.default_rng(6), psm1, psm2, u._home_q2)
    base = psm2.H_c_base.copy()
    moved = base.copy()
    moved[:3, 3] += 2e-3
    psm2.set_base(moved)
    u.sampler.sample(np.random.default_rng(6), psm1, psm2, u._home_q2)
    assert len(cold) == 2
    u.sampler.sample(np.random.default_rng(6), psm1, psm2, u._home_q2)
    assert len(cold) == 2                           # that rig's scene, kept
    psm2.set_base(base)
    kept = u.sampler.sample(np.random.default_rng(6), psm1, psm2, u._home_q2)
    assert len(cold) == 2 and np.array_equal(kept.H_c_n, first.H_c_n)
    env.close()


def test_other_seeds_search_and_the_cache_is_bounded(cold, monkeypatch):
    monkeypatch.setattr(task, "SCENE_CACHE_SIZE", 2)
    scenes = [_reset(s) for s in (0, 1, 2)]
    assert len(cold) == 3 and len(task.SCENE_CACHE) == 2
    assert _same(_reset(2), scenes[2]) and len(cold) == 3      # kept
    assert _same(_reset(0), scenes[0]) and len(cold) == 4      # dropped, searched again


def test_generator_states_are_told_apart_exactly():
    """Two MT19937 states that differ in one word of their 624-word key are two keys, whatever
    numpy's print options (under which an array's repr may elide its middle)."""
    a = np.random.Generator(np.random.MT19937(1)).bit_generator.state
    b = np.random.Generator(np.random.MT19937(1)).bit_generator.state
    b["state"]["key"] = b["state"]["key"].copy()
    b["state"]["key"][300] ^= 1
    with np.printoptions(threshold=100):
        assert repr(a) == repr(b)                   # what a repr-based key would confuse
    assert task._exact(a) != task._exact(b)
    again = np.random.Generator(np.random.MT19937(1)).bit_generator.state
    assert task._exact(a) == task._exact(again)
