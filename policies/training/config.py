"""The training configuration: one frozen, validated dataclass, :class:`TrainConfig`.

It is built with the project's config mechanism (:mod:`regrasp_env.config`): every field has a
default, a validator and a one-line doc; values are checked and coerced on construction (lists
become tuples, mappings read-only); unknown keys are refused by name.

Files (``configs/train/*.yaml``) are keyed by environment id, as in rl-zoo3::

    default:                 # applies to every environment
      tracker: oracle
      demo_episodes: 2000
    NeedleRegrasp-v0:        # this environment's section overrides the default section
      bc_epochs: 40

A configuration is resolved in layers, each over the one before (:func:`resolve_config`):

1. the dataclass defaults (``configs/train/residual.yaml`` spells them all out),
2. the file's ``default`` section, then its section for the environment id,
3. ``--set key=value`` overrides (values parsed as YAML; ``env_kwargs.NAME=value`` sets one
   keyword argument of the environment),
4. the explicit flags of ``scripts/train.py`` (``--tracker``, ``--seed``, ...).

``env_kwargs`` merges key by key across the layers; every other key is replaced. Each layer is
checked on its own, so an error names the file and section (or the flag) and the key. Every
section of a file is checked, also those of other environments.

The needle radius is the key ``needle_radius_mm`` (the environment gets ``needle_radius`` in
metres, :attr:`TrainConfig.needle_radius`), so that the run record ``config.yaml`` beside each
checkpoint states it; ``env_kwargs.needle_radius`` is refused in favour of it.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import yaml

from regrasp_env import geometry as geo
from regrasp_env.config import (
    Config,
    ConfigError,
    FrozenDict,
    boolean,
    frozen,
    in_range,
    integer,
    mapping,
    nonneg,
    param,
    parse_yaml,
    positive,
    read_yaml,
    sequence,
    unit_interval,
)

DEFAULT_ENV_ID = "NeedleRegrasp-v0"
"""The environment id whose section of a config file applies when none is given."""

DEFAULT_NEEDLE_RADIUS_MM = round(geo.DEFAULT_NEEDLE_RADIUS * 1e3, 9)
"""The environment's default needle radius in mm (5.4, the paper's simulation)."""


_CHECKOUT_CONFIGS = pathlib.Path(__file__).resolve().parents[2] / "configs" / "train"
CONFIG_DIR = (_CHECKOUT_CONFIGS if _CHECKOUT_CONFIGS.is_dir()
              else pathlib.Path(__file__).resolve().parent / "configs")
"""Where the built-in training configs are (``residual``, ``residual_noisy``, ``tiny``): a
checkout's ``configs/train``, or in an installation the package data
``policies.training.configs`` beside this module (the same files)."""


def config_file(name_or_path: str | os.PathLike) -> pathlib.Path:
    """The training config file a command line's ``--config`` means.

    An existing file is itself; else a built-in config (:data:`CONFIG_DIR`) given by name
    (``tiny``, ``residual_noisy.yaml``) or by its path in a checkout
    (``configs/train/tiny.yaml``, which then works from any directory and from an installed
    package). Any other path is returned as given (reading it then says that there is no such
    file).
    """
    path = pathlib.Path(name_or_path)
    if path.is_file():
        return path
    if len(path.parts) == 1 or path.parts[-3:-1] == ("configs", "train"):
        name = path.name if path.suffix else f"{path.name}.yaml"
        if (CONFIG_DIR / name).is_file():
            return CONFIG_DIR / name
    return path


def builtin_configs() -> list[str]:
    """The names of the built-in training configs (:data:`CONFIG_DIR`)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


Layer = tuple[str, Mapping[str, Any]]
"""One layer of a configuration: where it comes from (for messages) and its keys."""


# ------------------------------------------------------------------------------ validators
def _tracker(where: str, value: Any) -> str | Mapping[str, Any] | None:
    """``null``, a tracker name (``none``, ``oracle``, ``cpfrp``, ...) or YAML path, or a tracker
    config mapping (checked when the environment is made)."""
    if value is None or (isinstance(value, str) and value):
        return value
    if isinstance(value, Mapping):
        return mapping(where, value)
    raise ConfigError(f"{where} must be a tracker name, a config path or a mapping, "
                      f"got {value!r}")


def _env_kwargs(where: str, value: Any) -> Mapping[str, Any]:
    """Keyword arguments of ``gym.make`` (checked when the environment is made); not the needle
    radius, which has its own key."""
    out = mapping(where, {} if value is None else value)
    if "needle_radius" in out:
        raise ConfigError(f"{where}: set the needle radius with the key needle_radius_mm "
                          "(mm), not env_kwargs.needle_radius")
    return out


def _variant(where: str, value: Any) -> Mapping[str, Any]:
    """One entry of ``variants``: a mapping with the keys ``tracker`` and/or ``env_kwargs``."""
    if not isinstance(value, Mapping) or set(value) - {"tracker", "env_kwargs"}:
        raise ConfigError(f"{where} must be a mapping with keys tracker and/or env_kwargs, "
                          f"got {value!r}")
    out: dict[str, Any] = {}
    if "tracker" in value:
        out["tracker"] = _tracker(f"{where}.tracker", value["tracker"])
    if "env_kwargs" in value:
        out["env_kwargs"] = _env_kwargs(f"{where}.env_kwargs", value["env_kwargs"])
    return frozen(out)


_int0, _int1 = integer(min=0), integer(min=1)


# ------------------------------------------------------------------------------ the config
@dataclass(frozen=True, kw_only=True)
class TrainConfig(Config):
    """Every option of the training pipeline (:func:`policies.training.pipeline.train`).

    Stages and the keys that drive them: demonstrations of the planner (``demo_*``), behaviour
    cloning of the zero residual (``bc_*``), TD3 with the TD3+BC actor loss (``net_arch`` to
    ``clip_return``), evaluations (``eval_*``). ``demo_episodes = 0`` skips the first two
    stages, ``total_timesteps = 0`` the last; not both. Residual units: a residual of 1 moves
    PSM2 by :data:`policies.learned.RESIDUAL_SCALE` of a full-scale step.
    """

    # the environment
    tracker: str | Mapping[str, Any] | None = param(
        "oracle", _tracker, "none, oracle, or a tracker name/config for the tracker wrapper")
    seed: int = param(0, _int0, "seeds SB3/torch/numpy and the training environment")
    max_episode_steps: int = param(150, _int1, "episode length (steps)")
    needle_radius_mm: float = param(DEFAULT_NEEDLE_RADIUS_MM, in_range(1.0, 50.0),
                                    "needle radius (mm; the environment's needle_radius in m)")
    env_kwargs: Mapping[str, Any] = param(frozen(), _env_kwargs,
                                          "extra gym.make kwargs (noise levels, ...)")
    variants: tuple[Mapping[str, Any], ...] = param(
        (), sequence(_variant), "per-episode [{tracker, env_kwargs}, ...] (EnvVariants)")
    # demonstrations, behaviour cloning
    demo_episodes: int = param(400, _int0, "episodes of the planner (seeds demo_seed + i)")
    demo_seed: int = param(100000, _int0, "seed of the first demonstration")
    demo_noise: float = param(0.5, nonneg, "std of the exploration noise of the residual "
                                           "(residual units) while PSM2 heads for the far "
                                           "pre-grasp ...")
    demo_noise_fraction: float = param(0.5, unit_interval,
                                       "... in this fraction of the demonstrations")
    bc_epochs: int = param(3, _int0, "behaviour-cloning epochs (of the zero residual)")
    bc_batch_size: int = param(256, _int1, "behaviour-cloning minibatch size")
    bc_learning_rate: float = param(1e-3, positive, "behaviour-cloning Adam learning rate")
    # TD3
    net_arch: tuple[int, ...] = param((256, 256), sequence(_int1, min_length=1),
                                      "hidden layer sizes of the actor and the critics")
    total_timesteps: int = param(30000, _int0,
                                 "environment steps of TD3 (0: behaviour cloning only)")
    learning_rate: float = param(1e-4, positive, "TD3 learning rate (actor and critics)")
    buffer_size: int = param(300000, _int1, "replay buffer size (transitions)")
    batch_size: int = param(256, _int1, "TD3 minibatch size")
    gamma: float = param(0.98, unit_interval, "discount factor")
    tau: float = param(0.005, unit_interval, "target network (Polyak) update rate")
    train_freq: int = param(1, _int1, "environment steps between updates")
    gradient_steps: int = param(1, _int1, "gradient steps per update")
    policy_delay: int = param(2, _int1, "critic updates per actor update")
    action_noise_std: float = param(0.3, nonneg, "std of the Gaussian exploration noise "
                                                 "(residual units)")
    target_policy_noise: float = param(0.05, nonneg, "std of the target policy smoothing noise")
    target_noise_clip: float = param(0.1, nonneg, "clip of the target policy smoothing noise")
    critic_warmup_steps: int = param(
        3000, _int0, "gradient steps with the actor frozen (the critic learns its value)")
    critic_pretrain_steps: int = param(
        3000, _int0, "critic-only gradient steps on the pre-filled buffer before RL")
    rl_weight: float = param(0.5, nonneg,
                             "TD3+BC: actor loss = -rl_weight Q / mean|Q| + bc_weight BC")
    bc_weight: float = param(1.0, nonneg, "TD3+BC: weight of the behaviour-cloning term (pulls "
                                          "the residual toward 0: toward the planner)")
    q_filter: bool = param(False, boolean, "BC term only where the planner's action (zero "
                                           "residual) has the higher Q")
    clip_return: bool = param(True, boolean,
                              "clip TD targets to [-1/(1-gamma), 0], the returns -1/0 allows")
    # evaluations
    eval_freq: int = param(5000, _int1, "RL steps between evaluations")
    eval_episodes: int = param(100, _int1, "episodes per evaluation (seeds eval_seed + i)")
    eval_seed: int = param(500000, _int0, "seed of the first evaluation episode")
    # the fresh check of the RL phase against behaviour cloning
    confirm_episodes: int = param(
        500, _int0, "fresh paired episodes (seeds confirm_seed + i) on which the best RL "
                    "evaluation must beat behaviour cloning to become model.zip (0: no check, "
                    "model.zip is the best evaluation)")
    confirm_seed: int = param(700000, _int0, "seed of the first episode of the fresh check")
    confirm_alpha: float = param(0.05, in_range(1e-6, 1.0),
                                 "the RL policy ships if it gains more episodes than it loses "
                                 "and McNemar's exact p is below this")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.demo_episodes == 0 and self.total_timesteps == 0:
            raise ConfigError("nothing to train: demo_episodes and total_timesteps are both 0")
        for name, first, n in (("demo", self.demo_seed, self.demo_episodes),
                               ("eval", self.eval_seed, self.eval_episodes)):
            if self.confirm_episodes and n and (first < self.confirm_seed + self.confirm_episodes
                                                and self.confirm_seed < first + n):
                raise ConfigError(
                    f"confirm_seed: the fresh check's seeds {self.confirm_seed}.."
                    f"{self.confirm_seed + self.confirm_episodes - 1} overlap the {name} seeds "
                    f"{first}..{first + n - 1}; its episodes must be ones the training never saw")
        if self.clip_return and self.gamma >= 1.0:
            raise ConfigError("clip_return needs gamma < 1 (the returns are clipped to "
                              "[-1/(1-gamma), 0]); got gamma 1")

    @property
    def needle_radius(self) -> float:
        """The needle radius in metres (the environment's ``needle_radius``)."""
        return self.needle_radius_mm / 1000.0

    @property
    def tracker_label(self) -> str:
        """The tracker as a short name (``custom`` for a config mapping)."""
        return "custom" if isinstance(self.tracker, Mapping) else str(self.tracker).lower()

    def env_specs(self) -> list[tuple[Any, dict[str, Any]]]:
        """``(tracker, gym.make kwargs)`` of each environment variant: one without ``variants``,
        else one per variant, its tracker and ``env_kwargs`` over the base config's."""
        parts = self.variants or (frozen(),)
        return [(v.get("tracker", self.tracker),
                 {**self.env_kwargs, **v.get("env_kwargs", {}),
                  "needle_radius": self.needle_radius}) for v in parts]

    # ----------------------------------------------------------------------- files
    @classmethod
    def from_yaml(cls, path: str | os.PathLike, env_id: str = DEFAULT_ENV_ID) -> TrainConfig:
        """Load a config file keyed by environment id (its ``default`` section, then its
        ``env_id`` section; see the module docstring), or a run record ``config.yaml``."""
        return cls.from_layers(file_layers(path, env_id))

    def save_yaml(self, path: str | os.PathLike, env_id: str = DEFAULT_ENV_ID) -> None:
        """Write every field under ``env_id`` (the file format :meth:`from_yaml` reads; the
        ``config.yaml`` record of a run)."""
        with open(path, "w", encoding="utf-8") as fh:
            yaml.safe_dump({env_id: self.to_dict()}, fh, sort_keys=False)

    # ----------------------------------------------------------------------- layers
    @classmethod
    def check_layer(cls, part: Any, source: str) -> None:
        """Raise :class:`~regrasp_env.config.ConfigError` naming ``source`` unless ``part`` is a
        mapping of known keys whose values pass their fields' validators (the checks between
        fields run on the resolved config)."""
        if not isinstance(part, Mapping):
            raise ConfigError(f"{source}: must be a mapping of training options, "
                              f"got {type(part).__name__}")
        cls.reject_unknown(part, source)
        checks = {f.name: f.metadata.get("check") for f in dataclasses.fields(cls)}
        for key, value in part.items():
            check = checks[key]
            if check is not None:
                try:
                    check(f"{cls.__name__}.{key} ('{key}')", value)
                except ConfigError as exc:
                    raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def from_layers(cls, layers: Iterable[Layer]) -> TrainConfig:
        """The defaults with each layer applied over the one before (``env_kwargs`` merged key
        by key).

        :param layers: ``(source, mapping)`` pairs, the source naming the layer in messages.
        :raises ConfigError: naming the layer's source and the key.
        """
        values: dict[str, Any] = {}
        sources = []
        for source, part in layers:
            cls.check_layer(part, source)
            sources.append(source)
            for key, value in part.items():
                if key == "env_kwargs":
                    value = {**values.get(key, {}), **(value or {})}
                values[key] = value
        try:
            return cls(**values)
        except ConfigError as exc:
            raise ConfigError(f"training config ({', '.join(sources) or 'defaults'}): "
                              f"{exc}") from None


# ------------------------------------------------------------------------------ sources
def file_layers(path: str | os.PathLike, env_id: str = DEFAULT_ENV_ID) -> list[Layer]:
    """The ``default`` section and the ``env_id`` section of a config file, as layers.

    Every section is checked (:meth:`TrainConfig.check_layer`), also other environments'; a
    section whose name is close to ``default`` or a registered id but is neither is refused.

    :param path: a YAML file keyed by environment id.
    :param env_id: the environment whose section applies.
    :raises ConfigError: the file is missing or malformed (naming its line), is not keyed by
        environment id, or a section holds an unknown key or an invalid value (naming both).
    """
    import difflib

    import gymnasium as gym

    import regrasp_env  # noqa: F401  (registers the environments)

    p = os.fspath(path)
    raw = read_yaml(p)
    if raw is None:
        raw = {}
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{p}: a training config is a mapping keyed by environment id (with a "
                          f"'default' section), got {type(raw).__name__}")
    known = ["default", *gym.registry]
    sections: dict[str, Mapping[str, Any]] = {}
    for name, part in raw.items():
        # a section named like a known one but not it is a typo: its keys would apply to no run
        near = difflib.get_close_matches(str(name), known, n=1, cutoff=0.85)
        if str(name) not in known and near:
            raise ConfigError(f"{p}: section {name!r} is neither 'default' nor a registered "
                              f"environment id (its keys would apply to no run); did you mean "
                              f"{near[0]!r}?")
        part = {} if part is None else part
        TrainConfig.check_layer(part, f"{p}, section {name!r}")
        sections[str(name)] = part
    return [(f"{p}, section {name!r}", sections.get(name, {})) for name in ("default", env_id)]


def override_layer(item: str) -> Layer:
    """The layer of one ``--set key=value`` (the value parsed as YAML; ``env_kwargs.NAME=value``
    sets one keyword argument of the environment).

    :raises ConfigError: naming the flag and the key.
    """
    if "=" not in item:
        raise ConfigError(f"--set expects key=value, got {item!r}")
    key, text = (s.strip() for s in item.split("=", 1))
    source = f"--set {key}"
    value = parse_yaml(text, source)
    if "." in key:
        head, name = key.split(".", 1)
        if head != "env_kwargs" or not name:
            raise ConfigError(f"{source}: only env_kwargs takes a dotted key "
                              "(env_kwargs.NAME=value)")
        return source, {"env_kwargs": {name: value}}
    return source, {key: value}


def resolve_config(path: str | os.PathLike | None, env_id: str = DEFAULT_ENV_ID,
                   overrides: Sequence[str] = (),
                   flags: Mapping[str, tuple[str, Any]] | None = None) -> TrainConfig:
    """The configuration of a run: defaults, then the file, then ``--set`` items, then flags.

    :param path: the config file (``None``: the defaults alone).
    :param env_id: the environment whose section of the file applies.
    :param overrides: ``key=value`` items (``--set``).
    :param flags: ``{flag: (key, value)}`` of explicit command-line flags (``None`` values are
        skipped), e.g. ``{"--seed": ("seed", 3)}``.
    :raises ConfigError: naming the file or flag and the key.
    """
    layers: list[Layer] = file_layers(path, env_id) if path is not None else []
    layers += [override_layer(item) for item in overrides]
    for flag, (key, value) in (flags or {}).items():
        if value is not None:
            layers.append((flag, {key: value}))
    return TrainConfig.from_layers(layers)


def load_train_config(path: str | os.PathLike, env_id: str = DEFAULT_ENV_ID) -> TrainConfig:
    """The configuration in a file (defaults, its ``default`` section, its ``env_id`` section);
    the same as :meth:`TrainConfig.from_yaml`.

    Also reads the ``config.yaml`` records beside trained checkpoints (keyed by env id); a
    record without ``needle_radius_mm`` (written before the key existed) gets the default.
    """
    return TrainConfig.from_yaml(path, env_id)


__all__ = ["CONFIG_DIR", "DEFAULT_ENV_ID", "DEFAULT_NEEDLE_RADIUS_MM", "ConfigError",
           "FrozenDict", "TrainConfig", "builtin_configs", "config_file", "file_layers",
           "load_train_config", "override_layer", "resolve_config"]
