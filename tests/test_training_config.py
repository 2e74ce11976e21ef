"""The training config (policies.training.config): the committed files, layering, and errors that
name the file or flag and the key."""

import dataclasses
import json
import pathlib

import pytest
import yaml

from policies.learned import CHECKPOINT_DIR
from policies.training.config import (
    ConfigError,
    TrainConfig,
    file_layers,
    load_train_config,
    override_layer,
    resolve_config,
)
from regrasp_env import geometry as geo

ROOT = pathlib.Path(__file__).resolve().parent.parent
CONFIGS = sorted((ROOT / "configs" / "train").glob("*.yaml"))
ENV = "NeedleRegrasp-v0"


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_committed_config_loads(path):
    cfg = load_train_config(path, ENV)
    assert isinstance(cfg, TrainConfig)
    assert cfg.env_specs(), "it makes at least one environment"


def test_residual_yaml_spells_out_the_defaults():
    path = ROOT / "configs" / "train" / "residual.yaml"
    assert load_train_config(path, ENV) == TrainConfig()
    raw = yaml.safe_load(path.read_text())
    assert set(raw) == {"default", ENV}
    assert list(raw["default"]) == [f.name for f in dataclasses.fields(TrainConfig)]


def test_noisy_config_trains_over_the_table_i_conditions():
    cfg = load_train_config(ROOT / "configs" / "train" / "residual_noisy.yaml", ENV)
    assert len(cfg.variants) == 27
    specs = cfg.env_specs()
    filtered = [(t, k) for t, k in specs if k.get("ee_filter", "none") == "kinematic"]
    assert len(filtered) == 6 and all(k["ee_pos_noise_m"] > 0.0 for _, k in filtered)
    assert {t for t, _ in specs} == {"oracle", "cpfrp", "pf"}
    levels = {(k.get("keypoint_noise_px", 0.0), k.get("ee_pos_noise_m", 0.0)) for _, k in specs}
    assert {(px, 0.002) for px in (1.0, 3.0, 5.0)} <= levels        # the paper's grid corners
    assert all(k["needle_radius"] == 5.4e-3 for _, k in specs)


@pytest.mark.parametrize("run", sorted(p.parent for p in CHECKPOINT_DIR.glob("*/config.yaml")),
                         ids=lambda p: p.name)
def test_committed_run_records_load_as_the_config_they_record(run):
    """config.yaml beside a checkpoint loads and is the configuration meta.json recorded, at
    the default radius."""
    got = load_train_config(run / "config.yaml", ENV).to_dict()
    recorded = json.loads((run / "meta.json").read_text())["config"]
    assert got == recorded and got["needle_radius_mm"] == 5.4


def test_needle_radius_key_is_millimetres_for_the_env_in_metres():
    assert TrainConfig().needle_radius_mm == 5.4
    assert TrainConfig().needle_radius == geo.DEFAULT_NEEDLE_RADIUS == 5.4e-3
    cfg = TrainConfig(needle_radius_mm=11.5, variants=[{"tracker": "pf"}, {}])
    assert [k["needle_radius"] for _, k in cfg.env_specs()] == [0.0115, 0.0115]
    for bad in (0.5, 60.0, "7"):
        with pytest.raises(ConfigError, match="needle_radius_mm"):
            TrainConfig(needle_radius_mm=bad)
    for where in ({"env_kwargs": {"needle_radius": 0.007}},
                  {"variants": [{"env_kwargs": {"needle_radius": 0.007}}]}):
        with pytest.raises(ConfigError, match="needle_radius_mm"):
            TrainConfig(**where)


def test_layers_apply_in_order_and_env_kwargs_merge(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("default: {bc_epochs: 5, env_kwargs: {keypoint_noise_px: 1}}\n"
                    f"{ENV}: {{bc_epochs: 6, env_kwargs: {{ee_pos_noise_m: 1e-3}}}}\n"
                    "OtherEnv-v0: {bc_epochs: 7}\n")
    assert load_train_config(path, ENV).bc_epochs == 6
    assert load_train_config(path, "OtherEnv-v0").bc_epochs == 7
    cfg = resolve_config(path, ENV, ["bc_epochs=8", "env_kwargs.keypoint_noise_px=3",
                                     "net_arch=[8, 8]", "learning_rate=1e-9"],
                         {"--seed": ("seed", 4), "--tracker": ("tracker", None)})
    assert cfg.bc_epochs == 8 and cfg.seed == 4 and cfg.tracker == "oracle"
    assert dict(cfg.env_kwargs) == {"keypoint_noise_px": 3, "ee_pos_noise_m": 1e-3}
    assert cfg.net_arch == (8, 8) and cfg.learning_rate == 1e-9
    assert resolve_config(path, ENV, [], {"--seed": ("seed", 9)}).seed == 9


def test_later_layers_may_repair_an_earlier_one(tmp_path):
    """Checks between fields run on the resolved config, not on each layer."""
    path = tmp_path / "c.yaml"
    path.write_text("default: {demo_episodes: 0, total_timesteps: 0}\n")
    cfg = resolve_config(path, ENV, [], {"--total-timesteps": ("total_timesteps", 100)})
    assert cfg.total_timesteps == 100
    with pytest.raises(ConfigError, match="nothing to train"):
        load_train_config(path, ENV)


def test_written_record_round_trips(tmp_path):
    cfg = TrainConfig(tracker={"method": "cpfrp", "n_particles": 50}, seed=3,
                      variants=[{"env_kwargs": {"keypoint_noise_px": 2.0}}])
    path = tmp_path / "config.yaml"
    cfg.save_yaml(path)
    assert yaml.safe_load(path.read_text())[ENV]["tracker"] == {"method": "cpfrp",
                                                               "n_particles": 50}
    assert load_train_config(path, ENV) == cfg == TrainConfig.from_yaml(path)


# ------------------------------------------------------------------------------ errors
@pytest.mark.parametrize("text, pattern", [
    ("default: {learning_rate: [1, 2}\n", r"c\.yaml:1:\d+: not valid YAML"),
    ("default:\n  seed: 1\n  seed: 2\n", r"c\.yaml: line 3: duplicate key 'seed'"),
    ("default: {bc_epoch: 3}\n", r"c\.yaml, section 'default': unknown key\(s\) \['bc_epoch'\]"),
    ("OtherEnv-v0: {bogus: 1}\n", r"section 'OtherEnv-v0': unknown key\(s\) \['bogus'\]"),
    (f"{ENV}: {{gamma: 2}}\n", rf"section '{ENV}': .*'gamma'.* \[0, 1\]"),
    ("default: {net_arch: []}\n", r"c\.yaml.*'net_arch'"),
    ("default: {variants: [{noise: 1}]}\n", r"c\.yaml.*'variants'\)\[0\] must be a mapping"),
    ("default: {variants: 3}\n", r"c\.yaml.*'variants'"),
    ("default: [1, 2]\n", r"c\.yaml, section 'default': must be a mapping"),
    ("- 1\n- 2\n", r"c\.yaml: a training config is a mapping keyed by environment id"),
    # a typo in the environment id: its keys applied to no run, silently
    ("NeedleRegrsp-v0: {bc_epochs: 1}\n",
     r"c\.yaml: section 'NeedleRegrsp-v0' is neither 'default' nor a registered environment "
     r"id.*did you mean 'NeedleRegrasp-v0'"),
    ("defualt: {bc_epochs: 1}\n", r"section 'defualt'.*did you mean 'default'"),
])
def test_bad_file_names_the_file_and_the_key(tmp_path, text, pattern):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=pattern) as info:
        load_train_config(path, ENV)
    assert "\n" not in str(info.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.yaml: no such file"):
        load_train_config(tmp_path / "nope.yaml")


@pytest.mark.parametrize("item, pattern", [
    ("batch_size=0", r"--set batch_size: .*'batch_size'.* >= 1"),
    ("batch_size=abc", r"--set batch_size: .*must be an integer"),
    ("nonsense=1", r"--set nonsense: unknown key\(s\) \['nonsense'\]"),
    ("q_filter=1", r"--set q_filter: .*true or false"),
    ("net_arch=[8, 8", r"--set net_arch:1:\d+: not valid YAML"),
    ("seed.x=1", r"--set seed.x: only env_kwargs takes a dotted key"),
    ("batch_size", r"--set expects key=value"),
    ("demo_noise_fraction=1.5", r"--set demo_noise_fraction: .*in \[0, 1\], got 1.5"),
])
def test_bad_override_names_the_flag_and_the_key(item, pattern):
    with pytest.raises(ConfigError, match=pattern):
        resolve_config(None, ENV, [item])


def test_checks_between_fields():
    with pytest.raises(ConfigError, match="nothing to train"):
        TrainConfig(demo_episodes=0, total_timesteps=0)
    with pytest.raises(ConfigError, match="clip_return needs gamma < 1"):
        TrainConfig(gamma=1.0)
    assert TrainConfig(gamma=1.0, clip_return=False).gamma == 1.0
    # the fresh check's seeds must be fresh: touching the evaluation or demonstration range by
    # one seed is refused, one seed past it is not, and no check means no constraint
    with pytest.raises(ConfigError, match=r"confirm_seed: .* 500099\.\.500198 overlap the eval "
                                          r"seeds 500000\.\.500099"):
        TrainConfig(confirm_seed=500099, confirm_episodes=100)
    with pytest.raises(ConfigError, match=r"overlap the demo seeds 100000\.\.100399"):
        TrainConfig(confirm_seed=99901, confirm_episodes=100)
    assert TrainConfig(confirm_seed=500100, confirm_episodes=100).confirm_seed == 500100
    assert TrainConfig(confirm_seed=99900, confirm_episodes=100).confirm_seed == 99900
    assert TrainConfig(confirm_seed=500000, confirm_episodes=0).confirm_episodes == 0
    assert override_layer("env_kwargs.keypoint_noise_px=2") == (
        "--set env_kwargs.keypoint_noise_px", {"env_kwargs": {"keypoint_noise_px": 2}})
    assert file_layers(ROOT / "configs" / "train" / "residual.yaml", "Unlisted-v0")[1][1] == {}
