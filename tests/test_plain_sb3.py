"""Plain stable-baselines3 on the environment: the README's snippet runs as written (with fewer
steps) without a warning, and the baseline's evaluation reports episodes that no longer end at
step 1."""

import pathlib
import re
import warnings

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _readme_snippet() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("### Learning with plain stable-baselines3"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
def test_readme_snippet_runs_without_a_warning():
    code = _readme_snippet()
    assert "HerReplayBuffer" in code and "total_timesteps=20_000" in code
    code = code.replace("total_timesteps=20_000", "total_timesteps=400")
    code = code.replace("learning_starts=1000", "learning_starts=300")
    import torch

    torch.set_num_threads(1)     # the suite shares the cores (see experiments.plain_sb3.run)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scope: dict = {}
        exec(compile(code, "README.md", "exec"), scope)
    assert scope["model"].num_timesteps == 400
    scope["env"].close()


@pytest.mark.slow
def test_baseline_reports_full_length_episodes():
    from experiments.plain_sb3 import run

    result = run(320, eval_episodes=2)
    ev = result["evaluation"]
    assert result["steps"] == 320 and ev["episodes"] == 2
    # an untrained learner neither succeeds nor drops the needle at once: failures are absorbing,
    # episodes run to the time limit
    assert ev["mean_episode_length"] == 150.0
    assert result["train_episodes_mean_length"] == 150.0
    assert ev["mean_failure_step"] is None or ev["mean_failure_step"] > 1


@pytest.mark.slow
def test_fewer_steps_than_two_episodes_train_without_a_crash():
    """HER samples only from finished episodes: learning started at steps // 2 = 100, before
    the first 150-step episode ended (SB3's 'Unable to sample before the end of the first
    episode')."""
    from experiments.plain_sb3 import run

    result = run(200, eval_episodes=1)
    assert result["steps"] == 200
