"""Tracker configs (validation, YAML files) and the registry."""

import dataclasses
import math
import pathlib

import pytest
import yaml

from regrasp_env.camera import StereoCamera
from regrasp_env.config import ConfigError
from trackers import TRACKERS, config_class, make_tracker, registry, tracker_class
from trackers import config as cfgmod

ROOT = pathlib.Path(__file__).resolve().parent.parent
CONFIG_DIR = ROOT / "configs" / "trackers"


@pytest.mark.parametrize("method", TRACKERS)
def test_yaml_file_loads_and_equals_the_dataclass_defaults(method):
    path = CONFIG_DIR / f"{method}.yaml"
    raw = yaml.safe_load(path.read_text())
    assert raw["method"] == method
    cfg = registry.load_config(path)
    default = config_class(method)()
    assert cfg == default
    # every field is spelled out in the file (hand-editable, nothing hidden)
    assert set(raw) - {"method"} == {f.name for f in dataclasses.fields(default)}


@pytest.mark.parametrize("method", TRACKERS)
def test_to_dict_round_trip_and_save(method, tmp_path):
    cfg = config_class(method)(n_particles=123)
    assert registry.config_from_dict(cfg.to_dict()) == cfg
    path = tmp_path / "c.yaml"
    cfgmod.save_yaml(cfg, path)
    assert registry.load_config(path) == cfg


def test_unknown_key_is_named():
    with pytest.raises(ValueError, match="n_particle"):
        registry.config_from_dict({"method": "cpfrp", "n_particle": 10})
    with pytest.raises(ValueError, match="kernel_std"):  # valid for chfrp, not for cpfrp
        registry.config_from_dict({"method": "cpfrp", "kernel_std": 0.1})
    with pytest.raises(ValueError, match="method"):
        registry.config_from_dict({"n_particles": 10})
    with pytest.raises(ValueError, match="unknown tracker method"):
        registry.config_from_dict({"method": "kalman"})


@pytest.mark.parametrize("key, value", [
    ("n_particles", 0), ("n_particles", -5), ("n_particles", 2.5), ("n_particles", "10"),
    ("n_particles", True), ("sigma_o", -1.0), ("sigma_o", 0.0), ("sigma_o", math.nan),
    ("sigma_o", "3"), ("resample_threshold", 0.0), ("resample_threshold", 1.5),
    ("resample_threshold", math.nan), ("resampling", "residual"), ("recovery_loglik", 1.0),
    ("motion_std", [0.1, 0.1, 0.1]), ("motion_std", [0.1, -0.1, 0.1, 0.1]),
    ("motion_std", [0.1, math.inf, 0.1, 0.1]), ("motion_std", "abcd"),
    ("feasible_pos_tol", -1e-3),
])
def test_invalid_values_raise_naming_the_key(key, value):
    with pytest.raises(ValueError, match=key):
        registry.config_from_dict({"method": "cpfrp", key: value})


@pytest.mark.parametrize("method, key, value", [
    ("pf", "motion_pos_std", -1.0), ("pf", "init_rot_std", math.nan),
    ("chfrp", "kernel_std", 0.0), ("cpfrj", "max_rounds", 0), ("chfrj", "collection_seed", -1),
    ("chfrj", "max_proposals", 0), ("chfrj", "kernel_rot_std", -0.1), ("pf", "init_fit", "pnp"),
    ("cpfrj", "init_fit", None),
])
def test_method_specific_validation(method, key, value):
    with pytest.raises(ValueError, match=key):
        registry.config_from_dict({"method": method, key: value})


def test_valid_coercions():
    cfg = registry.config_from_dict({"method": "CPFrp", "sigma_o": 2, "n_particles": 100.0,
                                   "resampling": "Systematic"})
    assert cfg.sigma_o == 2.0 and isinstance(cfg.sigma_o, float)
    assert cfg.n_particles == 100 and isinstance(cfg.n_particles, int)
    assert cfg.resampling == "systematic"
    assert cfg.replace(n_particles=7).n_particles == 7
    with pytest.raises(ValueError, match="n_particles"):
        cfg.replace(n_particles=0)
    with pytest.raises(ValueError, match="bogus"):
        cfg.replace(bogus=1)


def test_registry_by_name_dict_config_and_path(tmp_path):
    cam = StereoCamera(focal_px=500.0)
    for name in TRACKERS:
        t = make_tracker(name.upper(), camera=cam, radius=7e-3)
        assert t.name == name and t.camera is cam and t.radius == 7e-3
        assert isinstance(t, tracker_class(name))
    t = make_tracker({"method": "chfrp", "kernel_std": 0.1})
    assert t.config.kernel_std == 0.1
    t = make_tracker(cfgmod.PFConfig(n_particles=10))
    assert t.n_particles == 10
    path = tmp_path / "mine.yaml"
    path.write_text("method: cpfrj\nmax_rounds: 3\n")
    t = make_tracker(path, n_particles=50)
    assert t.name == "cpfrj" and t.config.max_rounds == 3 and t.n_particles == 50
    t = make_tracker(str(path))
    assert t.config.max_rounds == 3
    with pytest.raises(ValueError, match="unknown tracker"):
        make_tracker("kalman")
    with pytest.raises(ValueError, match="cpfrp"):
        tracker_class("cpfrp")(cfgmod.PFConfig())  # wrong config for the class


@pytest.mark.parametrize("text, match", [
    ("method: cpfrp\nsigma_o: [1, 2\n", r"bad\.yaml:\d+:\d+: not valid YAML"),
    ("method: cpfrp\nsigma_o: 2.0\nsigma_o: 3.0\n", r"bad\.yaml: line 3: duplicate key 'sigma_o'"),
    ("method: cpfrp\nsigma_oo: 2.0\n", r"bad\.yaml: unknown key\(s\) \['sigma_oo'\]"),
    ("method: cpfrp\nn_particles: -3\n", r"bad\.yaml: .*n_particles.* must be >= 1"),
    ("method: kalman\n", r"bad\.yaml: unknown tracker method 'kalman'"),
    ("", r"bad\.yaml: empty tracker config"),
])
def test_bad_tracker_yaml_gives_one_line_naming_the_file(tmp_path, text, match):
    import gymnasium as gym

    import regrasp_env  # noqa: F401

    path = tmp_path / "bad.yaml"
    path.write_text(text)
    for build in (lambda: registry.load_config(path),
                  lambda: gym.make("NeedleRegrasp-v0", tracker=str(path))):
        with pytest.raises(ValueError, match=match) as info:
            build()
        assert "\n" not in str(info.value)


def test_exponent_floats_in_tracker_yaml(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("method: cpfrp\nfeasible_pos_tol: 1e-4\nmotion_std: [0.03, 7e-9, 5e-3, 2e-3]\n")
    cfg = registry.load_config(path)
    assert cfg.feasible_pos_tol == 1e-4 and cfg.motion_std[1] == 7e-9


def test_named_configuration_file_spells_out_every_field():
    from trackers import NAMED_CONFIGS, TRACKER_CONFIGS
    from trackers.registry import named_config_path

    assert TRACKER_CONFIGS == TRACKERS + tuple(NAMED_CONFIGS)
    for name in NAMED_CONFIGS:
        path = named_config_path(name)
        assert path.parent == CONFIG_DIR and path.name == f"{name}.yaml"
        raw = yaml.safe_load(path.read_text())
        cfg = registry.load_config(name)
        assert cfg == registry.load_config(path) and cfg.method == raw["method"]
        assert set(raw) - {"method"} == {f.name for f in dataclasses.fields(cfg)}
        assert cfg != config_class(cfg.method)()  # a named configuration is not the defaults
    with pytest.raises(ValueError, match="cpfrp_tuned"):
        registry.load_config("cpfrp_tunned")


def _imports_of_trackers_modules():
    """``{module: {trackers modules it imports when it runs}}`` for every module of the package
    (module-level and function-level imports; blocks under ``if TYPE_CHECKING`` left out)."""
    import ast

    root = pathlib.Path(cfgmod.__file__).resolve().parent
    modules = {p.stem for p in root.glob("*.py") if p.stem != "__init__"}
    graph = {}
    for name in modules:
        tree = ast.parse((root / f"{name}.py").read_text())
        type_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                     and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
        deps = set()
        for node in ast.walk(tree):
            if id(node) in type_only:
                continue
            if isinstance(node, ast.ImportFrom) and node.module:
                if node.module == "trackers":
                    deps |= {a.name for a in node.names if a.name in modules}
                elif node.module.startswith("trackers."):
                    deps.add(node.module.split(".")[1])
            elif isinstance(node, ast.Import):
                deps |= {a.name.split(".")[1] for a in node.names
                         if a.name.startswith("trackers.")}
        graph[name] = deps - {name}
    return graph


def test_the_trackers_import_graph_is_acyclic():
    graph = _imports_of_trackers_modules()
    # the loading of configs lives in the registry: config knows neither registry nor base
    assert {"registry", "base"}.isdisjoint(graph["config"])
    assert "base" not in graph["registry"] and "config" in graph["registry"]
    assert "registry" in graph["base"]
    state = dict.fromkeys(graph, 0)   # 0 unseen, 1 on the path, 2 done

    def visit(node, path):
        state[node] = 1
        for dep in sorted(graph[node]):
            assert state[dep] != 1, f"import cycle {' -> '.join([*path, node, dep])}"
            if state[dep] == 0:
                visit(dep, [*path, node])
        state[node] = 2

    for node in sorted(graph):
        if state[node] == 0:
            visit(node, [])


def test_a_relative_config_path_that_is_not_there_names_the_directory_and_the_names(
        tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)          # the README's path is relative to a checkout's root
    from regrasp_env.config import ConfigError

    with pytest.raises(ConfigError, match="relative to the current directory") as e:
        registry.load_config("configs/trackers/cpfrp.yaml")
    assert str(tmp_path) in str(e.value) and "cpfrp_tuned" in str(e.value)
    assert registry.load_config("cpfrp_tuned").method == "cpfrp"       # by name, from anywhere


def test_a_told_noise_the_tracker_would_not_use_is_refused():
    """Told values that change nothing were accepted and ignored (bit-identical estimates): the
    keypoint noise under the paper's fixed sigma_o, the EE noise by PF, cPFrj and cHFrj."""
    from regrasp_env.config import ConfigError

    with pytest.raises(ConfigError, match=r"keypoint_noise_px is not used with sigma_o_mode "
                                          r"'fixed' \(sigma_o is fixed\)"):
        make_tracker("cpfrp", keypoint_noise_px=3.0)
    with pytest.raises(ConfigError, match="sigma_o_mode 'online'"):
        make_tracker("pf", keypoint_noise_px=3.0, sigma_o_mode="online")
    told = make_tracker("cpfrp", keypoint_noise_px=3.0, sigma_o_mode="keypoint_noise")
    assert told.config.keypoint_noise_px == 3.0
    for name in ("pf", "cpfrj", "chfrj"):
        with pytest.raises(ValueError, match="does not weigh the EE-detection noise"):
            make_tracker(name, n_particles=50, ee_pos_noise_m=1e-3)
        assert not tracker_class(name).weighs_ee_noise
    for name in ("cpfrp", "chfrp"):
        assert make_tracker(name, n_particles=50, ee_rot_noise_rad=0.087).weighs_ee_noise


def test_told_rows_are_told_what_their_tracker_uses():
    from experiments.grid import told_noise, tracker_spec
    from regrasp_env.config import ConfigError

    assert set(told_noise("cpfrp", 2.0, 10.0, 3.0)) == {"ee_pos_noise_m", "ee_rot_noise_rad"}
    tuned = told_noise("cpfrp_tuned", 2.0, 10.0, 3.0)
    assert tuned == {"keypoint_noise_px": 3.0, "ee_pos_noise_m": 2e-3,
                     "ee_rot_noise_rad": pytest.approx(math.radians(10.0))}
    make_tracker("cpfrp_tuned", **tuned)                 # every told value taken
    make_tracker("cpfrp", **told_noise("cpfrp", 2.0, 10.0, 3.0))
    for name in ("pf", "cpfrj", "chfrj"):                # fixed sigma_o, no EE-noise model
        with pytest.raises(ConfigError, match=f"'{name}:told' would be told nothing"):
            tracker_spec(f"{name}:told")
        assert tracker_spec(name) == (name, False)


def test_a_grids_told_suffix_outside_a_grid_says_how_to_tell_the_tracker():
    import gymnasium as gym

    import regrasp_env  # noqa: F401  (registers the environment)

    with pytest.raises(ConfigError, match=r"'cpfrp:told'.*grid's notation.*give 'cpfrp'.*"
                                          r"tracker_overrides"):
        make_tracker("cpfrp:told")
    with pytest.raises(ConfigError, match=r"'cpfrp_tuned:untold'.*give 'cpfrp_tuned'"):
        make_tracker("cpfrp_tuned:untold")
    with pytest.raises(ConfigError, match=r"'cpfrp:told'.*grid's notation"):
        gym.make("NeedleRegrasp-v0", tracker="cpfrp:told")
    for text in ("kalman:told", "cpfrp:maybe"):       # not a name, or not a suffix: as before
        with pytest.raises(ConfigError, match=rf"unknown tracker '{text}': not a name in"):
            make_tracker(text)
    # what the message says works: the paper's cPFrp told the EE noise through the overrides
    t = make_tracker("cpfrp", ee_pos_noise_m=0.002, ee_rot_noise_rad=0.1745)
    assert (t.config.ee_pos_noise_m, t.config.ee_rot_noise_rad) == (0.002, 0.1745)


def test_init_particles_at_or_below_n_particles_is_refused():
    """It draws that many states and resamples down to n_particles: 500 of 2000 was accepted
    and did nothing (estimates identical to 0)."""
    from regrasp_env.config import ConfigError

    for n in (500, 2000):
        with pytest.raises(ConfigError, match=f"init_particles {n} is not above n_particles 2000"):
            make_tracker("cpfrp", init_particles=n)
    assert make_tracker("cpfrp", init_particles=2001).config.init_particles == 2001
    assert make_tracker("cpfrp", init_particles=0).config.init_particles == 0


def test_a_particle_count_past_any_use_is_one_line():
    """10^12 particles failed inside numpy (MemoryError: 29.1 TiB) at the first reset."""
    from regrasp_env.config import ConfigError
    from trackers.config import MAX_PARTICLES

    for field in ("n_particles", "init_particles"):
        with pytest.raises(ConfigError, match=rf"{field}.*must be <= 10,000,000 \(more takes "
                                              r"several GB.*got 1,000,000,000,000"):
            make_tracker("cpfrp", **{field: 10**12})
    assert make_tracker("pf", n_particles=MAX_PARTICLES).n_particles == MAX_PARTICLES


@pytest.mark.parametrize("method, key, value, match", [
    # millimetres given as metres: PF's 0.5 mm random walk as 0.5 built a 0.5 m walk whose
    # estimate was kilometres off, silently
    ("pf", "motion_pos_std", 0.5, r"<= 0\.05 \(50 mm; millimetres given as metres\?\)"),
    ("pf", "init_pos_std", 3.0, r"<= 0\.05"), ("cpfrj", "motion_pos_std", 1.0, r"<= 0\.05"),
    ("chfrj", "proposal_pos_std", 4.0, r"<= 0\.05"), ("chfrj", "kernel_pos_std", 1.0, r"<= 0\.05"),
    # degrees given as radians
    ("pf", "motion_rot_std", 2.0 * math.pi, r"<= 3\.14159 \(pi rad is a uniform rotation"),
    ("pf", "init_rot_std", 17.0, r"<= 3\.14159"), ("chfrj", "proposal_rot_std", 34.0, "3.14159"),
    ("chfrj", "kernel_rot_std", 5.7, r"<= 3\.14159"),
    ("cpfrp", "ee_rot_noise_rad", 10.0, r"<= 0\.785398 \(the environment's maximum; deg"),
    ("cpfrp", "ee_pos_noise_m", 2.0, r"<= 0\.02 \(the environment's maximum; mm given as m"),
    # pixels past any use: a sigma_o of 1e300 weighed no detection, silently
    ("cpfrp", "sigma_o", 1e300, r"<= 50 \(twice the needle's image radius"),
    ("pf", "sigma_o_min", 51.0, r"<= 50"),
    ("chfrp", "kernel_std", 1.5, r"<= 1 \(the box's width"),
    ("chfrj", "max_proposals", 10**12, r"<= 1,000,000,000 \(about 8 min of sampling\)"),
])
def test_a_spread_past_any_use_is_refused_naming_the_unit(method, key, value, match):
    with pytest.raises(ConfigError, match=rf"{key}.*{match}"):
        registry.config_from_dict({"method": method, key: value})


@pytest.mark.parametrize("key, value, match", [
    # a w = d^3 step given as a depth step in metres: 1 mm is 10^-3 m^3, a cube 10 cm wide
    ("motion_std", [0.0314, 1e-3, 0.005, 0.00233], r"motion_std\[1\] \(w = d\^3 \[m\^3\]\) must "
                                                 r"be <= 0\.000125"),
    ("motion_std", [1e9, 7.21e-9, 0.005, 0.00233], r"motion_std\[0\] \(alpha \[rad\]\) must be "
                                                 r"<= 3\.14159"),
    ("motion_std", [0.0314, 7.21e-9, 1.8, 0.00233], r"motion_std\[2\].*<= 1 "),
    ("motion_std", [0.0314, 7.21e-9, 0.005, 2.0], r"motion_std\[3\].*<= 1 "),
    ("motion_std_params", [0.0314, 7.0e-5, 1.8, 0.00785], None),  # 1.8 rad: a valid step
    ("motion_std_params", [0.0314, 0.07, 0.0314, 0.00785], r"motion_std_params\[1\] \(d \[m\]\) "
                                                          r"must be <= 0\.05 \(50 mm"),
    ("motion_std_params", [0.0314, 7.0e-5, 0.0314, 15.0], r"motion_std_params\[3\] \(phi \[rad\]\)"
                                                         r" must be <= 3\.14159 \(pi rad"),
])
def test_a_cpfrp_step_past_any_use_is_refused_naming_the_component(key, value, match):
    """A step of 1e9 in any of cPFrp's state components clipped every particle to G's faces,
    silently; past the bounds a step redraws the state anywhere in G."""
    if match is None:
        assert registry.config_from_dict({"method": "cpfrp", key: value}).__dict__[key] == \
            tuple(value)
        return
    with pytest.raises(ConfigError, match=match):
        registry.config_from_dict({"method": "cpfrp", key: value})


def test_cpfrp_steps_and_kernel_cutoffs_at_their_maxima_are_taken():
    from trackers.config import MAX_KERNEL_CUTOFF, MAX_STATE_STEP

    assert registry.config_from_dict(
        {"method": "cpfrp", "motion_std": list(MAX_STATE_STEP)}).motion_std == MAX_STATE_STEP
    assert MAX_STATE_STEP[1] == pytest.approx(0.05 ** 3)
    for method in ("chfrp", "chfrj"):
        assert registry.config_from_dict(
            {"method": method, "kernel_cutoff": MAX_KERNEL_CUTOFF}).kernel_cutoff == 39.0
        with pytest.raises(ConfigError, match=r"kernel_cutoff.*<= 39 \(past it the kernel's "
                                              r"weights underflow to zero\)"):
            registry.config_from_dict({"method": method, "kernel_cutoff": 1e9})


def test_the_kernel_cutoff_bound_is_where_the_weights_underflow():
    """Past MAX_KERNEL_CUTOFF stds the Gaussian weight is exactly 0.0 in float64, before it not."""
    import numpy as np

    from trackers.config import MAX_KERNEL_CUTOFF

    assert np.exp(-0.5 * MAX_KERNEL_CUTOFF ** 2) == 0.0
    assert np.exp(-0.5 * (MAX_KERNEL_CUTOFF - 0.5) ** 2) > 0.0


def test_spreads_at_their_maxima_are_taken():
    from trackers.config import MAX_POS_STD, MAX_PROPOSALS, MAX_ROT_STD, MAX_SIGMA_O

    cfg = registry.config_from_dict({"method": "pf", "motion_pos_std": MAX_POS_STD,
                                     "init_rot_std": MAX_ROT_STD, "sigma_o": MAX_SIGMA_O})
    assert (cfg.motion_pos_std, cfg.init_rot_std, cfg.sigma_o) == (0.05, math.pi, 50.0)
    assert registry.config_from_dict(
        {"method": "chfrj", "max_proposals": MAX_PROPOSALS}).max_proposals == 10**9
    told = {"method": "cpfrp", "sigma_o_mode": "keypoint_noise", "keypoint_noise_px": 50.0}
    assert registry.config_from_dict(told).keypoint_noise_px == 50.0
    with pytest.raises(ConfigError, match="keypoint_noise_px.*<= 50"):
        registry.config_from_dict({**told, "keypoint_noise_px": 50.5})


def test_a_rejection_round_past_any_use_is_one_line():
    """copies_per_round 10^7 failed inside numpy (MemoryError: 149 GiB) at the first step."""
    with pytest.raises(ConfigError, match=r"copies_per_round 10,000,000 x n_particles 2,000 "
                                          r"proposals a round must be <= 10,000,000"):
        registry.config_from_dict({"method": "cpfrj", "copies_per_round": 10**7})
    assert registry.config_from_dict(
        {"method": "cpfrj", "copies_per_round": 5000}).copies_per_round == 5000
