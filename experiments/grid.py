"""Evaluation grids: which episodes an evaluation runs (by default the paper's Table I).

A :class:`Grid` is the product ``trackers x ee_noise x keypoint_noise_px x trials``. Each element
is one *task* (one episode, a plain dict, see :meth:`Grid.tasks`); trial ``i`` uses the seed
``seed + i`` in every cell, so every tracker and noise level meets the same initial scenes and
noise streams and comparisons between them are paired.

Units are those of the paper's table, converted to SI where the environment is built
(:mod:`experiments.runner`): ``ee_noise`` pairs ``(sigma_ep [mm], sigma_eo [deg])``,
``keypoint_noise_px`` ``sigma_n`` in pixels, ``needle_radius_mm`` in millimetres. The defaults are
the paper's grid; its noise levels come from :mod:`regrasp_env.noise`, the one place they are
written.

A grid is a :class:`regrasp_env.config.Config`: validated on construction, unknown keys refused by
name, loaded from strict YAML (``configs/experiments/<name>.yaml``; see :func:`load_grid`)::

    grid = load_grid("quick")                    # or a path; Grid.from_yaml(path); Grid(trials=5)
    grid = grid.replace(seed=100)                # a validated copy
    for task in grid.tasks(): ...

A task's identity within a grid is its :func:`task_key`
``(tracker label, sigma_ep, sigma_eo, sigma_n, trial)``.

``planner`` holds keyword options of the scripted planner
(:class:`policies.scripted.ScriptedPlanner`, e.g. ``max_settle_steps: 60``) for grids that
study the policy rather than the trackers; only with ``policy: scripted`` (a learned policy's
planner is part of what it was trained with). Its tasks carry the options as the optional field
:data:`OPTIONAL_TASK_FIELDS` ``planner``; a grid without options writes records as before.
"""

from __future__ import annotations

import contextvars
import functools
import math
import pathlib
from dataclasses import dataclass
from typing import Any

from regrasp_env import config as C
from regrasp_env.geometry import DEFAULT_NEEDLE_RADIUS
from regrasp_env.noise import (
    EE_POS_NOISE_MAX,
    EE_ROT_NOISE_MAX,
    KEYPOINT_NOISE_MAX,
    PAPER_EE_NOISE_MM_DEG,
    PAPER_KEYPOINT_NOISE_PX,
)
from regrasp_env.task import MAX_BASE_JITTER_ROT

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
"""The checkout holding this package, where the named grids and the default output directory
live (:data:`GRID_DIR`, :func:`default_runs_dir`); for an installed package the directory it is
installed in, which has neither."""


IN_CHECKOUT = (REPO_ROOT / "configs" / "experiments").is_dir()
"""Whether this package runs from a source checkout (else from an installation, a wheel)."""

GRID_DIR = (REPO_ROOT / "configs" / "experiments" if IN_CHECKOUT
            else pathlib.Path(__file__).resolve().parent / "configs")
"""Where :func:`load_grid` looks up grids given by name: the checkout's ``configs/experiments``,
or in an installation the package data ``experiments.configs`` beside this module (the same
files)."""


def default_runs_dir() -> pathlib.Path:
    """Where the command lines write when given no ``--out``: the checkout's ``runs/`` (whatever
    the working directory), or, for an installed package, ``runs/`` in the working directory
    (never inside the installation)."""
    return REPO_ROOT / "runs" if IN_CHECKOUT else pathlib.Path("runs")


DEFAULT_NEEDLE_RADIUS_MM = round(DEFAULT_NEEDLE_RADIUS * 1e3, 9)
"""The environment's default needle radius (mm), 5.4 (the paper's simulation)."""

Task = dict[str, Any]
"""One episode of a grid: the keys of :data:`TASK_FIELDS` (and those of
:data:`OPTIONAL_TASK_FIELDS` the grid sets; nothing else)."""
TaskKey = tuple[str, float, float, float, int]
"""``(tracker label, sigma_ep [mm], sigma_eo [deg], sigma_n [px], trial)``."""

TASK_FIELDS: tuple[str, ...] = (
    "tracker", "tracker_spec", "ee_pos_noise_mm", "ee_rot_noise_deg", "keypoint_noise_px",
    "trial", "seed", "policy", "n_particles", "max_steps", "keypoints", "ee_filter",
    "needle_radius_mm")
"""The keys of a task; every episode record repeats them."""

OPTIONAL_TASK_FIELDS: tuple[str, ...] = ("planner", "tracker_modules", "base_jitter")
"""Keys a task (and its records) has only when the grid sets them: ``planner``, the scripted
planner's options (a plain dict); ``tracker_modules``, the modules that register the user's
trackers (imported wherever the task's environment is made); ``base_jitter``, the rig drawn
anew at every reset (the record's environment is the task's, so a resumed run can reset it)."""

PLANNER_FROM_ENV = ("needle_radius", "wire_radius", "box", "candidates", "goal_tolerance",
                    "ee_noise", "ee_filter", "max_retries")
"""Scripted-planner arguments a grid cannot set: the environment gives them (``ee_filter`` is
the grid's own ``ee_filter``; ``max_retries`` is the legacy name of ``max_attempts``)."""


def _planner_options(where: str, value: Any) -> Any:
    """A mapping of :class:`policies.scripted.ScriptedPlanner` keyword options, checked by
    building a planner with them."""
    import inspect

    from policies.scripted import ScriptedPlanner

    options = C.mapping(where, value)
    allowed = sorted(k for k in inspect.signature(ScriptedPlanner.__init__).parameters
                     if k != "self" and k not in PLANNER_FROM_ENV)
    given = sorted(set(options) & set(PLANNER_FROM_ENV))
    if given:
        raise C.ConfigError(f"{where}: scripted-planner option(s) {given} come from the "
                            f"environment (the grid's ee_filter and noise levels), not from "
                            f"planner:")
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise C.ConfigError(f"{where}: unknown scripted-planner option(s) {unknown}; the options "
                            f"are {allowed}")
    try:
        ScriptedPlanner(**C.plain(options))
    except (TypeError, ValueError) as exc:
        raise C.ConfigError(f"{where}: {exc}") from None
    return options


def _ee_pair(where: str, value: Any) -> tuple[float, ...]:
    """``(sigma_ep [mm], sigma_eo [deg])``, within the environment's maxima
    (:data:`regrasp_env.noise.EE_POS_NOISE_MAX`, :data:`~regrasp_env.noise.EE_ROT_NOISE_MAX`)."""
    pos, rot = C.sequence(C.nonneg, length=2)(where, value)
    top_mm, top_deg = EE_POS_NOISE_MAX * 1e3, math.degrees(EE_ROT_NOISE_MAX)
    if pos > top_mm or rot > top_deg + 1e-9:
        raise C.ConfigError(f"{where} must be at most ({top_mm:g} mm, {top_deg:g} deg) (past "
                            f"it the noise is most likely in another unit), got {list(value)}")
    return pos, rot


def _keypoint_level(where: str, value: Any) -> float:
    v = C.nonneg(where, value)
    if v > KEYPOINT_NOISE_MAX:
        raise C.ConfigError(f"{where} must be at most {KEYPOINT_NOISE_MAX:g} px (past it the "
                            f"keypoints no longer tell the needle's pose), got {value!r}")
    return v


# ------------------------------------------------- settings every experiment's config shares
def ee_noise_field(default: tuple[tuple[float, float], ...]) -> Any:
    """Config field: end-effector noise levels ``(sigma_ep [mm], sigma_eo [deg])``."""
    return C.param(default, C.sequence(_ee_pair, min_length=1, unique=True),
                   "end-effector noise levels, pairs (sigma_ep [mm], sigma_eo [deg])")


def keypoint_noise_field(default: tuple[float, ...]) -> Any:
    """Config field: keypoint noise levels ``sigma_n`` (px)."""
    return C.param(default, C.sequence(_keypoint_level, min_length=1, unique=True),
                   "keypoint noise levels sigma_n (px)")


def n_particles_field(default: int | None,
                      doc: str = "particles per tracker (null: each config's own)") -> Any:
    """Config field: particles per tracker (``None``: each tracker config's own)."""
    return C.param(default, C.optional(C.integer(min=1)), doc)


def tracker_modules_field() -> Any:
    """Config field: modules that register trackers of the user's own."""
    return C.param((), C.sequence(C.string),
                   "modules that register trackers of your own (trackers.register_tracker): "
                   "dotted names on the Python path or .py files (relative to the working "
                   "directory), imported before the trackers are looked up")


def import_tracker_modules(where: str, modules: tuple[str, ...]) -> None:
    """Import ``modules`` (:func:`trackers.registry.load_tracker_modules`).

    :raises ConfigError: one that cannot be imported, named with ``where``.
    """
    from trackers.registry import load_tracker_modules

    try:
        load_tracker_modules(modules)
    except ValueError as exc:
        raise C.ConfigError(f"{where}: {exc}") from None


def seed_field() -> Any:
    """Config field: the seed of trial (episode) 0; trial ``i`` uses ``seed + i``."""
    return C.param(0, C.integer(min=0), "seed of trial 0; trial i uses seed + i")


def keypoints_field(default: str = "projected") -> Any:
    """Config field: keypoints from the analytic projection, the rendered images' segmentation
    or the learned detector on the rendered images."""
    return C.param(default, C.choice("projected", "rendered", "detector"),
                   "keypoints: projected (analytic), rendered (segmentation) or detector "
                   "(learned detector on the rendered images)")


def ee_filter_field() -> Any:
    """Config field: end-effector detections raw each step (the paper's) or filtered."""
    return C.param("none", C.choice("none", "kinematic"),
                   "EE detections raw each step (the paper's) or kinematically filtered")


def needle_radius_field() -> Any:
    """Config field: needle radius (mm); the environment owns (and checks) its valid range."""
    return C.param(DEFAULT_NEEDLE_RADIUS_MM, C.positive,
                   "needle radius (mm); the environment checks its range")


_RECORDED: contextvars.ContextVar[bool] = contextvars.ContextVar("grid_recorded", default=False)
"""Set while :meth:`Grid.recorded` builds a finished run's grid."""


@dataclass(frozen=True, kw_only=True)
class Grid(C.Config):
    """An evaluation grid (see the module docstring). Trackers are names or config paths."""

    name: str = C.param("paper", C.string,
                        "name of the grid (table titles, default output dir)")
    policy: str = C.param("learned", C.string,
                          "policy: learned, scripted, or the path of a learned checkpoint")
    trackers: tuple[str, ...] = C.param(("pf", "cpfrp"), C.sequence(C.string, min_length=1),
                                        "tracker names or tracker config paths")
    tracker_modules: tuple[str, ...] = tracker_modules_field()
    ee_noise: tuple[tuple[float, float], ...] = ee_noise_field(PAPER_EE_NOISE_MM_DEG)
    keypoint_noise_px: tuple[float, ...] = keypoint_noise_field(PAPER_KEYPOINT_NOISE_PX)
    trials: int = C.param(30, C.integer(min=1), "trials (episodes) per cell")
    seed: int = seed_field()
    n_particles: int | None = n_particles_field(
        2000, "particles per tracker given by name (a tracker config file keeps its own "
              "n_particles; null: every tracker its own)")
    max_steps: int = C.param(150, C.integer(min=1), "episode length (steps)")
    keypoints: str = keypoints_field()
    ee_filter: str = ee_filter_field()
    needle_radius_mm: float = needle_radius_field()
    base_jitter: tuple[float, float] = C.param(
        (0.0, 0.0), C.sequence(C.nonneg, length=2),
        "the rig (arm bases, PSM2's parked tool pose) drawn anew at every reset: (offset [mm] "
        "per axis, rotation [deg]) at most (NeedleRegrasp-v0's base_jitter_pos_m / "
        "base_jitter_rot_rad); [0, 0]: the fixed rig of the paper's setting")
    oracle_row: bool = C.param(True, C.boolean,
                               "also run the policy with the oracle at every EE-noise level (the "
                               "ceiling of the table; keypoint noise does not reach the oracle)")
    planner: Any = C.param(C.frozen(), _planner_options,
                           "scripted-planner options (policies.scripted.ScriptedPlanner keyword "
                           "arguments, e.g. max_settle_steps: 60); only with policy: scripted")

    @classmethod
    def recorded(cls, data: Any, source: str | None = None) -> Grid:
        """The grid of a finished run (its ``grid.json``), for reading its results: the user's
        tracker modules are not imported and the trackers' names not looked up (the run
        checked them; a reader may be elsewhere, without the modules)."""
        token = _RECORDED.set(True)
        try:
            return cls.from_dict(data, source=source)
        finally:
            _RECORDED.reset(token)

    def __post_init__(self) -> None:
        super().__post_init__()
        # a user's trackers, before their names are checked (every task carries them too, so
        # that each worker process imports them where it makes the task's environment)
        recorded = _RECORDED.get()
        if not recorded:
            import_tracker_modules("Grid.tracker_modules ('tracker_modules')",
                                   self.tracker_modules)
        for t in self.trackers:
            where = "Grid.trackers ('trackers')"
            if str(t).lower().endswith(".toml"):
                raise C.ConfigError(f"{where}: {t}: tracker configs are YAML files (.yaml, "
                                    f"or .json), not TOML")
            if is_config_path(t) and tracker_label(t).lower() in RESERVED_LABELS:
                raise C.ConfigError(f"{where}: the tracker config {t} would be labelled "
                                    f"{tracker_label(t)!r}, which names "
                                    f"{RESERVED_LABELS[tracker_label(t).lower()]}; rename the "
                                    f"file")
            if not recorded:
                tracker_name(t)     # an unknown name or suffix is refused here, naming it
        if self.planner and self.policy.lower() != "scripted":
            raise C.ConfigError(f"Grid.planner ('planner') sets options of the scripted planner; "
                                f"it needs policy: scripted, got policy {self.policy!r} (a learned "
                                f"policy's planner is part of its training)")
        if self.base_jitter[1] > math.degrees(MAX_BASE_JITTER_ROT):
            raise C.ConfigError(f"Grid.base_jitter ('base_jitter') rotates the bases by at most "
                                f"{math.degrees(MAX_BASE_JITTER_ROT):g} deg, got "
                                f"{self.base_jitter[1]:g}")
        labels = [tracker_label(t) for t in self.trackers]
        if len(set(labels)) != len(labels):
            raise C.ConfigError(f"Grid.trackers ('trackers') must have unique labels (a config "
                              f"path is labelled by its file stem), got {labels}")

    def cells(self) -> list[tuple[str, str, float, float, float]]:
        """Every cell ``(label, tracker spec, sigma_ep, sigma_eo, sigma_n)`` in order: the
        trackers' (tracker, EE noise, keypoint noise), then with :attr:`oracle_row` the oracle's
        (:data:`ORACLE_LABEL`, one cell per EE-noise level at keypoint noise 0)."""
        out = [(tracker_label(t), t, ep, eo, kp) for t in self.trackers
               for ep, eo in self.ee_noise for kp in self.keypoint_noise_px]
        if self.oracle_row and ORACLE_LABEL not in (c[0] for c in out):
            out += [(ORACLE_LABEL, ORACLE_LABEL, ep, eo, 0.0) for ep, eo in self.ee_noise]
        return out

    def tasks(self) -> list[Task]:
        """Every episode of the grid, in a fixed order (the :meth:`cells`, then the trial)."""
        extra: dict[str, Any] = {"planner": C.plain(self.planner)} if self.planner else {}
        if any(self.base_jitter):
            extra["base_jitter"] = list(self.base_jitter)
        if self.tracker_modules:
            extra["tracker_modules"] = list(self.tracker_modules)
        return [{"tracker": label, "tracker_spec": spec, "ee_pos_noise_mm": ep,
                 "ee_rot_noise_deg": eo, "keypoint_noise_px": kp, "trial": trial,
                 "seed": self.seed + trial, "policy": self.policy,
                 "n_particles": None if is_config_path(spec) else self.n_particles,
                 "max_steps": self.max_steps,
                 "keypoints": self.keypoints, "ee_filter": self.ee_filter,
                 "needle_radius_mm": self.needle_radius_mm, **extra}
                for label, spec, ep, eo, kp in self.cells() for trial in range(self.trials)]


CONFIG_SUFFIXES = (".yaml", ".yml", ".json")
"""A grid's tracker entry ending in one of these is a config path (YAML, or JSON, which YAML
reads), else a name."""


def is_config_path(spec: Any) -> bool:
    """Whether a grid's tracker entry is a config path (:data:`CONFIG_SUFFIXES`)."""
    return str(spec).lower().endswith(CONFIG_SUFFIXES)

ORACLE_LABEL = "oracle"
"""The label (and tracker) of the oracle row."""
RESERVED_LABELS = {ORACLE_LABEL: "the oracle's row", "none": "the run without a tracker"}
"""Row labels a tracker config's file stem may not take."""


def tracker_label(spec: str) -> str:
    """Short label of a tracker spec: a name in lower case, a config path by its file stem.

    :param spec: a tracker name (``"cPFrp"``) or a config path (``"configs/trackers/a.yaml"``).
    """
    s = str(spec)
    if is_config_path(s):
        return pathlib.Path(s).stem
    return s.lower()


TOLD, UNTOLD = "told", "untold"
"""Suffixes of a row label (``"cpfrp_tuned:untold"``): the tracker is told the recording's noise
or not (:func:`tracker_spec`)."""


def tracker_spec(label: str, where: str = "tracker") -> tuple[str, bool]:
    """The tracker configuration a row label names, and whether it is told the noise.

    :param label: ``NAME`` (any of :data:`trackers.TRACKER_CONFIGS`) or
        ``NAME:told`` / ``NAME:untold``. Without a suffix, named configurations
        (:data:`trackers.NAMED_CONFIGS`, e.g. ``cpfrp_tuned``, whose ``sigma_o`` and
        EE-noise model read the told noise) are told and the paper's methods are not.
    :param where: what the label came from, for the error.
    :return: ``(name, told)``.
    :raises ConfigError: an unknown name or suffix.
    """
    from trackers.registry import NAMED_CONFIGS, config_names

    names = config_names()      # the registry now: a user's registered trackers included
    name, sep, suffix = str(label).partition(":")
    if name not in names or (sep and suffix not in (TOLD, UNTOLD)):
        raise C.ConfigError(f"{where}: unknown tracker {label!r}; choose from "
                            f"{list(names)}, optionally with ':{TOLD}' or ':{UNTOLD}'")
    told = suffix == TOLD if sep else name in NAMED_CONFIGS
    if told:
        cfg, weighs_ee = _told_parts(name)
        if not (cfg.reads_keypoint_noise or weighs_ee):
            raise C.ConfigError(
                f"{where}: {label!r} would be told nothing: {name} takes no keypoint noise "
                f"(sigma_o_mode '{cfg.sigma_o_mode}') and does not weigh the EE noise (cPFrp "
                f"and cHFrp do); write {name!r}, or a config file with sigma_o_mode: auto")
    return name, told


def told_noise(name: str, ee_pos_noise_mm: float, ee_rot_noise_deg: float,
               keypoint_noise_px: float) -> dict[str, float]:
    """The overrides that tell tracker configuration ``name`` the noise it will see, those it
    uses: ``keypoint_noise_px`` = sigma_n (at 0 px the config's ``sigma_o_min``, the smallest
    value a told ``sigma_o`` takes anyway) when its ``sigma_o_mode`` reads it
    (``keypoint_noise``, ``auto``), ``ee_pos_noise_m`` = sigma_ep and ``ee_rot_noise_rad`` =
    sigma_eo when its tracker weighs them (cPFrp, cHFrp). The tracking experiment
    (:func:`experiments.tracking.build_tracker`) and the evaluation grids
    (:func:`experiments.runner.env_kwargs`) both use it."""
    out: dict[str, float] = {}
    cfg, weighs_ee = _told_parts(name)
    if cfg.reads_keypoint_noise:
        out["keypoint_noise_px"] = max(keypoint_noise_px, cfg.sigma_o_min)
    if weighs_ee:
        out["ee_pos_noise_m"] = ee_pos_noise_mm * 1e-3
        out["ee_rot_noise_rad"] = math.radians(ee_rot_noise_deg)
    return out


@functools.cache
def _told_parts(name: str) -> tuple[Any, bool]:
    """Tracker configuration ``name`` and whether its tracker weighs a told EE noise (read
    once per process: a named configuration's file is package data, and the runner asks for
    every episode)."""
    from trackers import load_config
    from trackers.registry import tracker_class

    cfg = load_config(name)
    return cfg, tracker_class(cfg.method).weighs_ee_noise


def tracker_name(spec: Any) -> tuple[str | None, bool]:
    """The tracker configuration a grid's tracker entry names, and whether it is told the noise
    (:func:`tracker_spec`: named configurations such as ``cpfrp_tuned`` are
    told unless written ``NAME:untold``, the paper's methods are not unless ``NAME:told``).

    :return: ``(name, told)``; ``(None, False)`` for ``None``, ``"none"``, ``"oracle"`` and
        config paths (passed to the environment as they are).
    :raises ConfigError: an unknown name or suffix.
    """
    s = None if spec is None else str(spec)
    if s is None or s.lower() in ("none", "oracle") or is_config_path(s):
        return None, False
    return tracker_spec(s.lower(), "grid tracker")


def task_key(task: dict[str, Any]) -> TaskKey:
    """The identity of a task or episode record within its grid.

    :param task: a task or a record (any mapping with the task's keys).
    :raises KeyError, TypeError, ValueError: ``task`` lacks the keys or holds wrong types.
    """
    return (str(task["tracker"]), float(task["ee_pos_noise_mm"]),
            float(task["ee_rot_noise_deg"]), float(task["keypoint_noise_px"]),
            int(task["trial"]))


def grid_path(name_or_path: str) -> pathlib.Path:
    """The YAML file of a grid: a name (no suffix) in :data:`GRID_DIR`, else the path itself.

    :raises ConfigError: no such file (the message lists the built-in grids).
    """
    path = pathlib.Path(name_or_path)
    if not path.suffix:
        path = GRID_DIR / f"{name_or_path}.yaml"
    if not path.is_file():
        avail = sorted(p.stem for p in GRID_DIR.glob("*.yaml"))
        raise C.ConfigError(f"experiment config {name_or_path!r} not found (looked at {path}); "
                          f"built-in grids: {avail}")
    return path


def load_grid(name_or_path: str) -> Grid:
    """Load a grid by name (``"paper"``, ``"quick"``, ...) or YAML path.

    The YAML is read strictly (:func:`regrasp_env.config.read_yaml`): malformed files, duplicate
    keys, unknown keys and invalid values are :class:`~regrasp_env.config.ConfigError` naming the
    file; keys left out take the defaults of :class:`Grid`.
    """
    return Grid.from_yaml(grid_path(name_or_path))
