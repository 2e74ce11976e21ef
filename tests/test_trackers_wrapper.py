"""The tracker wrapper inside NeedleRegrasp-v0."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import regrasp_env  # noqa: F401
from policies import load_policy
from regrasp_env import observation as ob
from trackers import TRACKERS
from trackers.wrapper import TrackerWrapper

FAST = {"n_particles": 200}


@pytest.mark.parametrize("name", TRACKERS)
def test_make_with_tracker_passes_check_env(name):
    env = gym.make("NeedleRegrasp-v0", tracker=name, tracker_overrides=FAST,
                   keypoint_noise_px=1.0, info_level="full")
    assert env.unwrapped.tracker_name == name
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    o = ob.decode(obs["observation"])
    assert o["est_valid"][0] == 1.0
    assert np.all(np.isfinite(obs["observation"]))
    assert "tracking_error" in info and info["estimate"].n_particles == 200
    env.close()


def test_tracker_rollouts_are_deterministic_and_seed_dependent():
    def roll(seed):
        env = gym.make("NeedleRegrasp-v0", tracker="cpfrp", tracker_overrides=FAST,
                       keypoint_noise_px=2.0, ee_pos_noise_m=1e-3, ee_rot_noise_rad=0.05)
        policy = load_policy("scripted", env)
        obs, _ = env.reset(seed=seed)
        policy.reset()
        out = [obs["observation"]]
        for _ in range(30):
            obs, r, term, trunc, info = env.step(policy.act(obs))
            out.append(obs["observation"])
            if term or trunc:
                break
        return np.array(out)

    a, b, c = roll(4), roll(4), roll(5)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_config_path_and_dict_are_accepted(tmp_path):
    import pathlib

    cfg = pathlib.Path(__file__).resolve().parent.parent / "configs" / "trackers" / "cpfrp.yaml"
    env = gym.make("NeedleRegrasp-v0", tracker=str(cfg), tracker_overrides=FAST)
    env.reset(seed=0)
    env2 = gym.make("NeedleRegrasp-v0", tracker={"method": "pf", "n_particles": 100},
                    info_level="full")
    _, info = env2.reset(seed=0)
    assert info["estimate"].n_particles == 100
    with pytest.raises(ValueError):
        gym.make("NeedleRegrasp-v0", tracker={"method": "cpfrp", "n_particlez": 5})


@pytest.mark.parametrize("name", ["pf", "cpfrp"])
def test_scripted_planner_runs_unchanged_on_trackers(name):
    env = gym.make("NeedleRegrasp-v0", tracker=name, tracker_overrides={"n_particles": 500},
                   keypoint_noise_px=1.0, info_level="full")
    policy = load_policy("scripted", env)
    successes = 0
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        policy.reset()
        while True:
            obs, r, term, trunc, info = env.step(policy.act(obs))
            err = info["tracking_error"]
            assert np.isfinite(list(err.values())).all()
            if term or trunc:
                break
        successes += info["is_success"]
        assert info["is_success"] or info["failure_reason"] in (
            "missed", "collision", "dropped", "timeout", "unreachable")
    assert successes >= 1  # 1 px keypoint noise, no EE noise: the trackers are usable


def test_wrapper_installs_a_tracker_on_a_bare_env():
    from regrasp_env.env import NeedleRegraspEnv

    env = TrackerWrapper(NeedleRegraspEnv(info_level="full"), "cpfrp", **FAST)
    _, info = env.reset(seed=0)
    assert env.unwrapped.estimator is env.tracker and info["estimate"].n_particles == 200
    assert info["tracking_error"]["pos_m"] < 0.02
    with pytest.raises(TypeError, match="NeedleRegrasp"):
        TrackerWrapper(gym.make("CartPole-v1"), "cpfrp")


def test_a_built_tracker_for_another_needle_or_camera_is_refused():
    """A tracker object is built for one needle and camera; in an environment with others it
    weighed the keypoints with the wrong geometry (6.3 mm of error against 1.3 mm)."""
    from regrasp_env.camera import StereoCamera
    from trackers import make_tracker

    with pytest.raises(ValueError, match=r"needle radius 5.4 mm, the environment's 11.5 mm"):
        gym.make("NeedleRegrasp-v0", needle_radius=11.5e-3, tracker=make_tracker("cpfrp"))
    wide = StereoCamera.from_fov(65.0)
    with pytest.raises(ValueError, match="camera StereoCamera"):
        gym.make("NeedleRegrasp-v0", camera=wide, tracker=make_tracker("pf"))
    built = make_tracker("cpfrp", camera=wide, radius=11.5e-3)
    env = gym.make("NeedleRegrasp-v0", needle_radius=11.5e-3, camera=wide, tracker=built)
    assert env.unwrapped.estimator is built
    env.reset(seed=0)
    env.close()


def test_one_tracker_object_runs_in_one_open_environment():
    """A second open environment given the same tracker object refuses it: its resets
    re-initialised the first environment's tracker (the first step's error 0.76 -> 2.21 mm).
    Once the first is closed, the object may move on."""
    from trackers import make_tracker

    tracker = make_tracker("pf", n_particles=100)
    a = gym.make("NeedleRegrasp-v0", tracker=tracker)
    with pytest.raises(ValueError, match="already runs in another open NeedleRegrasp-v0"):
        gym.make("NeedleRegrasp-v0", tracker=tracker)
    with pytest.raises(ValueError, match="already runs in another open"):
        TrackerWrapper(gym.make("NeedleRegrasp-v0"), tracker)
    a.unwrapped.set_tracker(tracker)             # the same environment again: fine
    a.close()
    b = gym.make("NeedleRegrasp-v0", tracker=tracker)
    assert b.unwrapped.estimator is tracker
    b.reset(seed=0)
    b.close()


def test_the_tracker_label_of_a_named_configuration_or_a_config_file(tmp_path):
    """info['tracker'] names what runs: a named configuration in any case by its name, a
    config file by its stem (as a grid's row); before, both reported 'cpfrp', the label of
    the paper's method."""
    import pathlib

    tuned = pathlib.Path(__file__).resolve().parent.parent / "configs" / "trackers" / (
        "cpfrp_tuned.yaml")
    mine = tmp_path / "my_cpfrp_500.yaml"
    mine.write_text("method: cpfrp\nn_particles: 500\n")
    for spec, label in (("CPFRP_TUNED", "cpfrp_tuned"), (str(tuned), "cpfrp_tuned"),
                        (mine, "my_cpfrp_500"), ("cpfrp", "cpfrp"),
                        ({"method": "pf", "n_particles": 100}, "pf")):
        env = gym.make("NeedleRegrasp-v0", tracker=spec, tracker_overrides=FAST)
        _, info = env.reset(seed=0)
        assert info["tracker"] == label, spec
        env.close()


def test_bad_tracker_arguments_are_one_clear_line():
    from trackers import make_tracker, register_tracker
    from trackers.config import PFConfig
    from trackers.pf import PF

    with pytest.raises(TypeError, match="tracker_overrides must be a mapping"):
        gym.make("NeedleRegrasp-v0", tracker="pf", tracker_overrides=["n_particles", 5])
    for radius in ("5.4e-3", True):
        with pytest.raises(TypeError, match="radius must be a number"):
            make_tracker("cpfrp", radius=radius)
    with pytest.raises(ValueError, match=r"radius must be between 1 mm and 50 mm .*got 5.4"):
        make_tracker("cpfrp", radius=5.4)                 # millimetres given as metres
    with pytest.raises(TypeError, match="camera must be a regrasp_env.camera.StereoCamera"):
        make_tracker("pf", camera="left")
    assert make_tracker("pf", radius=np.float32(7e-3)).radius == pytest.approx(7e-3)

    class OracleConfig(PFConfig):
        method = "oracle"

    class MyOracle(PF):
        name = "oracle"
        config_class = OracleConfig

    with pytest.raises(ValueError, match="'oracle' is taken: the environment's built-in"):
        register_tracker(MyOracle)
