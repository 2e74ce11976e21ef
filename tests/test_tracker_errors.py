"""A tracker that returns an unusable estimate (NaN, a sheared "rotation", not an estimate at
all) is stopped where it enters the environment, with one line naming the tracker and the frame;
the evaluation keeps the episodes finished before it and the command lines exit 1 with that line,
never a traceback from deep inside the planner."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrasp_env.env import NeedleRegraspEnv
from regrasp_env.perception import NeedleEstimate, TrackerError, check_estimate


def _pose(rotvec, t=(0.001, -0.002, 0.003)):
    H = np.eye(4)
    H[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    H[:3, 3] = t
    return H


def test_a_finite_rigid_estimate_passes_unchanged():
    est = NeedleEstimate(H_e_n=_pose([0.3, -0.2, 1.1]), H_c_n=_pose([2.0, 0.1, 0.0]),
                         state_unit=np.array([0.2, 0.5, 0.5, 1.0]), pos_std=1e-3, ess=37.0)
    assert check_estimate(est, "mine", 4) is est
    assert check_estimate(NeedleEstimate(H_e_n=np.eye(4)), "mine", 0) is not None  # Nones allowed


def test_round_off_of_many_composed_rigid_transforms_is_accepted():
    H = np.eye(4)
    step = _pose([0.011, 0.023, -0.017], t=(1e-4, 0.0, -2e-4))
    for _ in range(2000):
        H = H @ step
    check_estimate(NeedleEstimate(H_e_n=H), "mine", 1)


@pytest.mark.parametrize("frame, where", [(0, "at reset"), (7, "at step 7")])
def test_nan_in_the_pose_names_the_tracker_and_the_frame(frame, where):
    H = _pose([0.1, 0.0, 0.0])
    H[1, 3] = np.nan
    with pytest.raises(TrackerError, match=f"tracker 'mine' {where} .*H_e_n contains NaN"):
        check_estimate(NeedleEstimate(H_e_n=H), "mine", frame)


def test_a_mean_of_rotation_matrices_is_not_a_rotation():
    # the element-wise mean of Rz(0) and Rz(90 deg) scales the x-y plane by cos(45 deg):
    # R^T R has 0.5 on two diagonal entries, far beyond round-off
    H = 0.5 * (_pose([0.0, 0.0, 0.0]) + _pose([0.0, 0.0, np.pi / 2]))
    with pytest.raises(TrackerError, match="H_e_n is not a rigid transform"):
        check_estimate(NeedleEstimate(H_e_n=H), "mine", 2)


def test_a_reflection_is_not_a_rotation():
    H = np.diag([1.0, 1.0, -1.0, 1.0])           # orthonormal, determinant -1
    with pytest.raises(TrackerError, match="determinant"):
        check_estimate(NeedleEstimate(H_e_n=np.eye(4), H_c_n=H), "mine", 2)


def test_every_problem_is_listed_on_one_line():
    H = np.eye(4)
    H[3] = (0.0, 0.0, 0.1, 1.0)                  # not the last row of a rigid transform
    est = NeedleEstimate(H_e_n=H, pos_std=float("nan"), state_unit=np.array([0, 1, np.inf, 0]))
    with pytest.raises(TrackerError) as info:
        check_estimate(est, "mine", 3)
    text = str(info.value)
    assert "\n" not in text
    assert all(p in text for p in ("H_e_n is not a rigid", "pos_std is not finite",
                                   "state_unit is not finite"))


def test_something_else_than_an_estimate_is_refused():
    with pytest.raises(TrackerError, match="returned dict, not a .*NeedleEstimate"):
        check_estimate({"H_e_n": np.eye(4)}, "mine", 1)
    with pytest.raises(TrackerError, match=r"shape \(3, 3\)"):
        check_estimate(NeedleEstimate(H_e_n=np.eye(3)), "mine", 1)


class _BreaksAtStep:
    """An estimator whose estimate turns NaN at one step (identity pose before)."""

    name = "breaks"

    def __init__(self, step):
        self.step, self.frames = step, 0

    def reset(self, measurement, rng):
        self.frames = 0
        return NeedleEstimate(H_e_n=np.eye(4))

    def update(self, measurement):
        self.frames += 1
        H = np.eye(4)
        if self.frames == self.step:
            H[0, 3] = np.nan
        return NeedleEstimate(H_e_n=H)


def test_the_environment_stops_at_the_step_the_tracker_breaks():
    env = NeedleRegraspEnv(max_episode_steps=10)
    try:
        env.set_tracker(_BreaksAtStep(3))
        env.reset(seed=0)
        hold = np.zeros(env.action_space.shape, dtype=np.float32)
        env.step(hold)
        env.step(hold)
        with pytest.raises(TrackerError, match="tracker 'breaks' at step 3 .*H_e_n contains NaN"):
            env.step(hold)
    finally:
        env.close()


USER_MODULE = '''
from dataclasses import dataclass, replace

import numpy as np

from trackers.config import CPFrpConfig
from trackers.constrained import CPFrp
from trackers.registry import register_tracker


def broken(est):
    """The estimate with its position NaN (an estimate's arrays are read-only: a new one)."""
    H = est.H_e_n.copy()
    H[:3, 3] = np.nan
    return replace(est, H_e_n=H)


@dataclass(frozen=True, kw_only=True)
class SecondBreaksConfig(CPFrpConfig):
    method: str = "second_breaks"


@register_tracker
class SecondBreaks(CPFrp):
    """Fine in this process's first episode; NaN from the first update of every later one."""

    name = "second_breaks"
    config_class = SecondBreaksConfig
    episodes = 0

    def reset(self, measurement, rng):
        type(self).episodes += 1
        return super().reset(measurement, rng)

    def update(self, measurement):
        est = super().update(measurement)
        if type(self).episodes > 1:
            return broken(est)
        return est


@dataclass(frozen=True, kw_only=True)
class AlwaysBreaksConfig(CPFrpConfig):
    method: str = "always_breaks"


@register_tracker
class AlwaysBreaks(CPFrp):
    """NaN from its first update, in any process."""

    name = "always_breaks"
    config_class = AlwaysBreaksConfig

    def update(self, measurement):
        return broken(super().update(measurement))
'''


@pytest.fixture(scope="module")
def _module_file(tmp_path_factory):
    """The user's module, imported by name once per test process (a tracker registers once)."""
    root = tmp_path_factory.mktemp("breaking")
    path = root / "second_breaks.py"
    path.write_text(USER_MODULE)
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(root))
        yield path


@pytest.fixture
def breaking_module(_module_file):
    from trackers.registry import load_tracker_modules

    (module,) = load_tracker_modules([str(_module_file)])
    module.SecondBreaks.episodes = 0
    yield _module_file
    module.SecondBreaks.episodes = 0


def test_the_evaluation_stops_in_one_line_and_keeps_the_finished_episodes(
        breaking_module, tmp_path, capsys):
    from experiments.cli.evaluate import main

    out = tmp_path / "out"
    argv = ["--tracker", "second_breaks", "--tracker-module", str(breaking_module),
            "--policy", "scripted", "--episodes", "2", "--keypoint-noise-px", "1",
            "--ee-pos-noise-mm", "0", "--no-oracle-row", "--max-steps", "5",
            "--n-particles", "200", "--out", str(out), "--no-progress"]
    assert main(argv) == 1
    err = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert len(err) == 1 and err[0].startswith("error: tracker 'second_breaks' at step 1 ")
    assert "seed 1" in err[0] and "1 finished episode saved" in err[0]
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in records] == [0]          # the first episode is kept
    assert main(argv) == 1                             # resuming runs only seed 1, which breaks
    assert "1 finished episode saved" in capsys.readouterr().err
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 1


def test_the_tracking_experiment_stops_in_one_line(breaking_module, tmp_path, capsys):
    from experiments.cli import track
    from trackers.registry import tracker_class

    tracker_class("second_breaks").episodes = 1        # broken from its first run
    assert track.main(["--quick", "--trackers", "second_breaks", "--tracker-module",
                       str(breaking_module), "--out", str(tmp_path / "t"), "--no-progress"]) == 1
    err = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert len(err) == 1 and "tracker 'second_breaks' at step 1" in err[0]
    assert err[0].endswith("nothing written")
    assert not (tmp_path / "t" / "summary.md").exists()


def test_on_ray_the_error_is_the_trackers_line_not_rays_dump(breaking_module, tmp_path, capsys):
    pytest.importorskip("ray")
    from experiments.cli.evaluate import main

    argv = ["--tracker", "always_breaks", "--tracker-module", str(breaking_module),
            "--policy", "scripted", "--episodes", "1", "--keypoint-noise-px", "1",
            "--ee-pos-noise-mm", "0", "--no-oracle-row", "--max-steps", "5",
            "--n-particles", "200", "--out", str(tmp_path / "out"), "--no-progress",
            "--backend", "ray", "--jobs", "1"]
    assert main(argv) == 1
    err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("error:")]
    assert len(err) == 1
    assert err[0].startswith("error: tracker 'always_breaks' at step 1 returned an unusable")
    assert "ray::" not in err[0] and "File " not in err[0] and "seed 0" in err[0]
