"""The rig check (experiments.rig): the probe learns what the joints determine, and only that."""

import numpy as np
import pytest

from experiments import rig
from regrasp_env.env import NeedleRegraspEnv


def test_the_probe_network_fits_a_known_smooth_map():
    """On a known function of 12 inputs it generalises to held-out points (an independent
    fact: the map, not the code's own output)."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-1.0, 1.0, (900, 12))
    y = np.c_[np.sin(x[:, 0]) + x[:, 1] * x[:, 2], np.cos(x[:, 3]) * x[:, 4], x[:, 5] ** 2]
    pred = rig.fit_predict(x[:700], y[:700], x[700:], epochs=1500)
    rms = np.sqrt(np.mean((pred - y[700:]) ** 2, axis=0))
    assert np.all(rms < 0.25 * y[700:].std(axis=0))


def test_collect_records_the_true_relative_position():
    env = NeedleRegraspEnv(tracker="oracle", ee_pos_noise_m=1e-3)
    q, true, det, ep = rig.collect(env, episodes=2, steps=2, seed=0)
    assert q.shape == (4, 12) and true.shape == det.shape == (4, 3)
    np.testing.assert_array_equal(ep, [0, 0, 1, 1])
    # the detection differs from the truth by the noise, the truth is a real relative position
    assert 0.0 < np.abs(det - true).max() < 20.0
    assert np.all(np.linalg.norm(true, axis=1) > 5.0)
    env.close()


@pytest.mark.slow
def test_the_joints_give_away_the_fixed_rig_and_not_a_jittered_one():
    fixed = NeedleRegraspEnv(tracker="oracle", ee_pos_noise_m=2e-3, ee_rot_noise_rad=0.1745)
    moved = NeedleRegraspEnv(tracker="oracle", ee_pos_noise_m=2e-3, ee_rot_noise_rad=0.1745,
                             base_jitter_pos_m=0.01, base_jitter_rot_rad=0.1745)
    a = rig.calibration_probe(fixed, "fixed", episodes=120, steps=5, epochs=2000)
    b = rig.calibration_probe(moved, "jittered", episodes=120, steps=5, epochs=2000)
    # 480 training samples: on the fixed rig the error is already well below the jittered
    # rig's, whose joints say little (docs/results/rig.md: 1,600 samples take the fixed rig
    # under one frame's detection)
    assert rig.rms_norm(a.learned_rms) < 0.6 * rig.rms_norm(b.learned_rms)
    fixed.close()
    moved.close()


def test_an_interrupted_rig_check_writes_nothing(tmp_path, monkeypatch, capsys):
    from experiments.cli import rig as cli_rig

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(rig, "calibration_probe", interrupt)
    assert cli_rig.main(["--episodes", "2", "--out", str(tmp_path), "--no-progress"]) == 130
    assert "interrupted: nothing written" in capsys.readouterr().err
    assert not (tmp_path / "rig.md").exists()


def test_one_episode_is_refused(capsys):
    """With one episode the test set took it and the probe learned from none (NaN mm rms)."""
    from experiments.cli import rig as cli_rig

    with pytest.raises(SystemExit) as e:
        cli_rig.main(["--episodes", "1", "--no-progress"])
    assert e.value.code == 2
    assert "argument --episodes: at least 2" in capsys.readouterr().err
