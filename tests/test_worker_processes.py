"""NeedleRegrasp-v0 in worker processes (SB3's SubprocVecEnv, a process pool): a fresh
interpreter knows the id only once ``regrasp_env`` is imported there, which the module-qualified
id ``regrasp_env:NeedleRegrasp-v0`` makes gymnasium do itself."""

import subprocess
import sys

import numpy as np
import pytest

QUALIFIED = "regrasp_env:NeedleRegrasp-v0"


def _make_in_fresh_interpreter(env_id):
    code = f"import gymnasium as gym; gym.make({env_id!r}).close()"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)


def test_a_fresh_interpreter_needs_the_qualified_id():
    plain = _make_in_fresh_interpreter("NeedleRegrasp-v0")
    assert plain.returncode != 0 and "NeedleRegrasp" in plain.stderr   # gymnasium's NameNotFound
    qualified = _make_in_fresh_interpreter(QUALIFIED)
    assert qualified.returncode == 0, qualified.stderr


@pytest.mark.slow
def test_subproc_vec_env_with_the_qualified_id():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = make_vec_env(QUALIFIED, n_envs=2, seed=3, vec_env_cls=SubprocVecEnv,
                        vec_env_kwargs={"start_method": "spawn"},
                        env_kwargs={"tracker": "cpfrp", "tracker_overrides": {"n_particles": 100}})
    try:
        obs = venv.reset()
        assert obs["observation"].shape == (2, 90)
        assert not np.array_equal(obs["observation"][0], obs["observation"][1])  # seeds 3, 4
        zero = np.zeros((2, *venv.action_space.shape), dtype=np.float32)
        obs, rewards, dones, infos = venv.step(zero)
        assert rewards.shape == (2,) and all("is_success" in i for i in infos)
        assert venv.get_attr("tracker_name") == ["cpfrp", "cpfrp"]
    finally:
        venv.close()
