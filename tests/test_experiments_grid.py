"""experiments.grid: the grid config, its YAML files and its tasks."""

import math
import pathlib

import pytest

from experiments.grid import GRID_DIR, Grid, default_runs_dir, load_grid, task_key, tracker_label
from regrasp_env.config import ConfigError

ROOT = pathlib.Path(__file__).resolve().parent.parent
GRID_FILES = sorted((ROOT / "configs" / "experiments").glob("*.yaml"))


def test_grid_dir_is_the_repos():
    assert GRID_DIR == ROOT / "configs" / "experiments"
    assert {p.stem for p in GRID_FILES} >= {"paper", "quick"}


def test_default_runs_dir_is_the_checkouts_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert default_runs_dir() == ROOT / "runs"


@pytest.mark.parametrize("path", GRID_FILES, ids=[p.stem for p in GRID_FILES])
def test_every_committed_grid_loads(path):
    grid = load_grid(str(path))
    assert grid.tasks()
    assert load_grid(path.stem) == grid  # by name too


def test_paper_grid_is_the_default_and_the_papers_table():
    paper = load_grid("paper")
    assert paper == Grid()
    # the paper's Table I (Sec. III): sigma_n 1..5 px; (0 mm, 0 deg), (1, 5), (2, 10)
    assert paper.keypoint_noise_px == (1.0, 2.0, 3.0, 4.0, 5.0)
    assert paper.ee_noise == ((0.0, 0.0), (1.0, 5.0), (2.0, 10.0))
    assert paper.trackers == ("pf", "cpfrp") and paper.n_particles == 2000
    assert paper.needle_radius_mm == 5.4
    assert len(paper.tasks()) == 2 * 3 * 5 * 30 + 3 * 30        # + the oracle row
    oracle = [t for t in paper.tasks() if t["tracker"] == "oracle"]
    assert {(t["ee_pos_noise_mm"], t["keypoint_noise_px"]) for t in oracle} == {
        (0.0, 0.0), (1.0, 0.0), (2.0, 0.0)}
    assert paper.replace(oracle_row=False).tasks() == paper.tasks()[:900]


def test_tasks_are_paired_and_keyed():
    grid = Grid(trackers=("pf", "configs/trackers/cpfrp.yaml"), ee_noise=[[0, 0], [2, 10]],
                keypoint_noise_px=[1], trials=3, seed=7, oracle_row=False)
    tasks = grid.tasks()
    assert len(tasks) == 2 * 2 * 1 * 3
    assert {t["tracker"] for t in tasks} == {"pf", "cpfrp"}
    assert sorted({t["seed"] for t in tasks}) == [7, 8, 9]
    keys = [task_key(t) for t in tasks]
    assert len(set(keys)) == len(keys)
    assert keys[0] == ("pf", 0.0, 0.0, 1.0, 0)
    assert all(t["needle_radius_mm"] == 5.4 for t in tasks)


def test_tracker_labels():
    assert tracker_label("cPFrp") == "cpfrp"
    assert tracker_label("configs/trackers/my_Abl.yaml") == "my_Abl"


@pytest.mark.parametrize("data, word", [
    ({"trackers": ["pf"], "particles": 3}, "particles"),
    ({"trials": 0}, "trials"),
    ({"seed": -1}, "seed"),
    ({"keypoint_noise_px": [-1]}, "keypoint_noise_px"),
    ({"keypoint_noise_px": []}, "keypoint_noise_px"),
    ({"ee_noise": [[1, 2, 3]]}, "ee_noise"),
    ({"ee_noise": [[math.inf, 0]]}, "ee_noise"),
    ({"trackers": []}, "trackers"),
    ({"trackers": ["pf", "PF"]}, "unique"),
    ({"n_particles": 0}, "n_particles"),
    ({"keypoints": "drawn"}, "keypoints"),
    ({"needle_radius_mm": 0}, "needle_radius_mm"),
    ({"base_jitter": [10]}, "base_jitter"),
    ({"base_jitter": [-1, 0]}, "base_jitter"),
    ({"base_jitter": [10, 60]}, "base_jitter"),
])
def test_invalid_grids_are_refused_by_key(data, word):
    with pytest.raises(ConfigError, match=word):
        Grid.from_dict(data, source="g.yaml")


def _write(tmp_path, text):
    path = tmp_path / "g.yaml"
    path.write_text(text)
    return path


def test_grid_yaml_is_strict(tmp_path):
    with pytest.raises(ConfigError, match=r"g\.yaml:\d+:\d+: not valid YAML"):
        load_grid(str(_write(tmp_path, "trials: 3\ntrackers: [pf\n")))
    with pytest.raises(ConfigError, match=r"g\.yaml.*duplicate key 'trials'"):
        load_grid(str(_write(tmp_path, "trials: 3\ntrials: 4\n")))
    with pytest.raises(ConfigError, match=r"g\.yaml.*colour"):
        load_grid(str(_write(tmp_path, "colour: red\n")))
    # 1e-1 without a dot is a number (PyYAML alone reads it as a string)
    assert load_grid(str(_write(tmp_path, "keypoint_noise_px: [1e-1]\n"))).keypoint_noise_px \
        == (0.1,)
    # an empty file is the default grid
    assert load_grid(str(_write(tmp_path, ""))) == Grid()
    with pytest.raises(ConfigError, match="not found.*built-in grids"):
        load_grid("no_such_grid")


# ------------------------------------------------------------------ told trackers in a grid
def _kwargs(tracker, **grid):
    from experiments.runner import env_kwargs

    g = Grid(trackers=(tracker,), ee_noise=((2.0, 10.0),), keypoint_noise_px=(3.0,), trials=1,
             oracle_row=False, **grid)
    return env_kwargs(g.tasks()[0])


def test_a_named_configuration_is_told_the_cells_noise():
    import math

    kw = _kwargs("cpfrp_tuned")
    assert kw["tracker"] == "cpfrp_tuned"
    o = kw["tracker_overrides"]
    assert o["keypoint_noise_px"] == 3.0 and o["n_particles"] == 2000
    assert o["ee_pos_noise_m"] == pytest.approx(2e-3)
    assert o["ee_rot_noise_rad"] == pytest.approx(math.radians(10.0))
    # the environment is built with the same noise it is told
    assert kw["ee_pos_noise_m"] == o["ee_pos_noise_m"] and kw["keypoint_noise_px"] == 3.0


def test_untold_and_the_papers_methods_get_no_noise():
    for spec, name in (("cpfrp_tuned:untold", "cpfrp_tuned"), ("cpfrp", "cpfrp"), ("PF", "pf")):
        kw = _kwargs(spec)
        assert kw["tracker"] == name
        assert kw["tracker_overrides"] == {"n_particles": 2000}
    # told what it uses: the EE noise (the paper's fixed sigma_o reads no keypoint noise)
    told = _kwargs("cpfrp:told")["tracker_overrides"]
    assert "keypoint_noise_px" not in told and told["ee_pos_noise_m"] == pytest.approx(2e-3)


def test_an_unknown_tracker_name_is_refused_with_the_grid():
    from regrasp_env.config import ConfigError

    with pytest.raises(ConfigError, match="unknown tracker 'cpfrp_tunde'"):
        Grid(trackers=("cpfrp_tunde",))
    with pytest.raises(ConfigError, match="unknown tracker 'cpfrp:maybe'"):
        Grid(trackers=("cpfrp:maybe",))
    Grid(trackers=("oracle", "none", "configs/trackers/cpfrp.yaml"))     # passed through


def test_a_jittered_grid_builds_jittered_environments_and_others_stay_as_they_were():
    kw = _kwargs("cpfrp", base_jitter=(10.0, 10.0))
    assert kw["base_jitter_pos_m"] == pytest.approx(0.01)
    assert kw["base_jitter_rot_rad"] == pytest.approx(math.radians(10.0))
    # a grid without it: the tasks (and so their keys in a stored run) carry no jitter entry
    plain = Grid(trackers=("cpfrp",), trials=1).tasks()[0]
    assert "base_jitter" not in plain
    assert "base_jitter_pos_m" not in _kwargs("cpfrp")


def test_a_grid_noise_level_past_the_environments_maxima_is_refused_with_the_grid():
    from regrasp_env.config import ConfigError

    with pytest.raises(ConfigError, match=r"ee_noise.*must be at most \(20 mm, 45 deg\)"):
        Grid(ee_noise=((30.0, 0.0),))                    # 30 mm: metres read as mm?
    with pytest.raises(ConfigError, match=r"ee_noise.*got \[0.0, 60.0\]"):
        Grid(ee_noise=((0.0, 60.0),))
    with pytest.raises(ConfigError, match="keypoint_noise_px.*must be at most 50 px"):
        Grid(keypoint_noise_px=(100.0,))
    Grid(ee_noise=((20.0, 45.0),), keypoint_noise_px=(50.0,))
