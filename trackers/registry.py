"""The tracker registry: one table, filled by a class decorator, from which everything derives.

A tracker module declares its class with :func:`register_tracker`; the class names its method
(``name``) and its config dataclass (``config_class``). The list of methods
(:func:`tracker_names`), the config class of a method (:func:`config_class`), the class of a
method (:func:`tracker_class`) and :func:`make_tracker` all read this table, so adding a tracker
touches one place: its own module (imported by ``trackers/__init__.py``)::

    @register_tracker
    class MyTracker(FilterTracker):
        name = "mine"
        config_class = MyConfig          # a TrackerConfig subclass with method = "mine"

Trackers of your own: a module that registers a tracker (its class with a ``TrackerConfig``
subclass whose ``method`` is the tracker's name) makes it known everywhere once imported;
:func:`load_tracker_modules` imports such modules by dotted name or from a ``.py`` file, once
each (the evaluation grid's ``tracker_modules`` and ``--tracker-module`` use it, in every worker
process).

Named configurations: a name that is not a method but resolves to a committed YAML file under
``configs/trackers/`` (:data:`NAMED_CONFIGS`, e.g. ``'cpfrp_tuned'``: cPFrp with the options
beyond the paper; ``'cpfrp_robust'``: cPFrp with the outlier-tolerant likelihood), accepted
wherever a method name is (``make_tracker('cpfrp_tuned')``,
``gym.make('NeedleRegrasp-v0', tracker='cpfrp_tuned')``). :func:`config_names` lists both.

Loading a config (:func:`load_config`, :func:`config_from_dict`, :func:`load_yaml`) lives here,
beside the table it reads: the import graph is ``base -> registry -> config`` with no way back
(the config dataclasses know no registry; the registry knows the tracker classes only as types).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import zlib
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from regrasp_env.config import ConfigError, read_yaml
from regrasp_env.geometry import DEFAULT_BOX, DEFAULT_NEEDLE_RADIUS, GraspBox
from trackers.config import TrackerConfig

if TYPE_CHECKING:  # pragma: no cover  (types only: trackers.base imports this module)
    from regrasp_env.camera import StereoCamera
    from trackers.base import Tracker

_REGISTRY: dict[str, type[Tracker]] = {}

NAMED_CONFIGS: dict[str, str] = {
    "cpfrp_tuned": "cpfrp_tuned.yaml",
    "cpfrp_robust": "cpfrp_robust.yaml",
}
"""Named configurations: name -> YAML file in ``configs/trackers/`` (see the module docstring)."""


def named_config_path(name: str) -> Path:
    """The YAML file of a named configuration (the source checkout's ``configs/trackers/``, or
    the installed package data ``trackers.configs``)."""
    key = str(name).lower()
    if key not in NAMED_CONFIGS:
        raise ValueError(f"unknown named tracker configuration {name!r}; choose from "
                         f"{tuple(NAMED_CONFIGS)}")
    filename = NAMED_CONFIGS[key]
    path = Path(__file__).resolve().parent.parent / "configs" / "trackers" / filename
    if path.is_file():
        return path
    try:
        packaged = resources.files("trackers.configs") / filename
        if packaged.is_file():
            return Path(str(packaged))
    except ModuleNotFoundError:
        pass
    raise FileNotFoundError(f"tracker configuration {name!r} not found (looked at {path} and in "
                            "the package data trackers.configs)")


def config_names() -> tuple[str, ...]:
    """Every name a tracker can be built from: the methods, then the named configurations."""
    return tracker_names() + tuple(n for n in NAMED_CONFIGS if n not in _REGISTRY)


RESERVED_NAMES = {"oracle": "the environment's built-in oracle",
                  "none": "the environment without a tracker"}
"""Names the environment itself resolves (:meth:`regrasp_env.env.NeedleRegraspEnv.set_tracker`),
which no registered tracker may take."""


def register_tracker(cls: type[Tracker]) -> type[Tracker]:
    """Class decorator: register ``cls`` under ``cls.name`` with its ``config_class``."""
    name = str(getattr(cls, "name", "")).lower()
    cfg = getattr(cls, "config_class", None)
    if not name:
        raise ValueError(f"{cls.__name__} needs a non-empty class attribute 'name'")
    if name in RESERVED_NAMES:
        raise ValueError(f"{cls.__name__}.name {name!r} is taken: {RESERVED_NAMES[name]} "
                         f"(gym.make(..., tracker={name!r}) would never run it); choose another")
    if cfg is None or getattr(cfg, "method", None) != name:
        raise ValueError(f"{cls.__name__}.config_class must be a TrackerConfig whose method is "
                         f"{name!r}, got {cfg!r}")
    if name in _REGISTRY and _REGISTRY[name] is not cls:
        raise ValueError(f"tracker {name!r} is registered twice "
                         f"({_REGISTRY[name].__name__} and {cls.__name__})")
    _REGISTRY[name] = cls
    return cls


_LOADED: dict[str, ModuleType] = {}
"""The modules :func:`load_tracker_modules` imported, by dotted name or resolved file path."""


def load_tracker_modules(specs: Iterable[str]) -> list[ModuleType]:
    """Import modules that register trackers of the user's own (:func:`register_tracker`), once
    each, so that their names work wherever a tracker name does.

    :param specs: dotted module names importable from ``sys.path``, or paths of ``.py`` files
        (relative to the working directory).
    :return: the modules, in order.
    :raises ValueError: a module that cannot be imported (a missing file or module, an error
        while it runs, a tracker it registers wrongly), naming it and the reason.
    """
    out = []
    for spec in specs:
        text = str(spec)
        path = Path(text).expanduser().resolve() if text.endswith(".py") else None
        key = str(path) if path is not None else text
        if key not in _LOADED and path is not None:     # imported by name already (a script's
            for mod in list(sys.modules.values()):       # own import): the same module
                file = getattr(mod, "__file__", None)
                if file and Path(file).resolve() == path:
                    _LOADED[key] = mod
                    break
        if key in _LOADED:
            out.append(_LOADED[key])
            continue
        name = text
        try:
            if path is None:
                module = importlib.import_module(text)
            else:
                if not path.is_file():
                    raise FileNotFoundError(f"no such file {path}")
                name = f"_tracker_module_{path.stem}_{zlib.crc32(key.encode()):08x}"
                found = importlib.util.spec_from_file_location(name, path)
                if found is None or found.loader is None:
                    raise ImportError(f"cannot load {path} as a module")
                module = importlib.util.module_from_spec(found)
                sys.modules[name] = module
                found.loader.exec_module(module)
        except Exception as exc:
            if path is not None:
                sys.modules.pop(name, None)
            raise ValueError(f"tracker module {text!r}: {type(exc).__name__}: {exc}") from None
        _LOADED[key] = module
        out.append(module)
    return out


def tracker_names() -> tuple[str, ...]:
    """Registered method names, in registration order (the paper's comparison order)."""
    return tuple(_REGISTRY)


def tracker_class(name: str) -> type[Tracker]:
    """The tracker class registered as ``name`` (case-insensitive)."""
    key = str(name).lower()
    if key not in _REGISTRY:
        raise ValueError(f"unknown tracker {name!r}; choose from {tracker_names()}")
    return _REGISTRY[key]


def config_class(method: str) -> type[TrackerConfig]:
    """The config dataclass of a method name (case-insensitive)."""
    key = str(method).lower()
    if key not in _REGISTRY:
        raise ValueError(f"unknown tracker method {method!r}; choose from {tracker_names()}")
    return _REGISTRY[key].config_class


def make_tracker(name_or_config: str | os.PathLike | Mapping[str, Any] | TrackerConfig,
                 camera: StereoCamera | None = None, radius: float | None = None,
                 box: GraspBox | None = None, **overrides: Any) -> Tracker:
    """Build a tracker from a name (``'pf'``, ``'cPFrp'``, ...), a dict with a ``method`` key, a
    config object or a YAML path; ``overrides`` replace config fields (e.g. ``n_particles=500``).
    ``radius`` and ``box`` default to the package defaults.
    """
    cfg = load_config(name_or_config)
    if overrides:
        cfg = cfg.replace(**overrides)
    return tracker_class(cfg.method)(cfg, camera=camera,
                                     radius=DEFAULT_NEEDLE_RADIUS if radius is None else radius,
                                     box=DEFAULT_BOX if box is None else box)


# ------------------------------------------------------------------------------ loading configs
def config_from_dict(data: Mapping[str, Any], source: str | None = None) -> TrackerConfig:
    """Build a config from a mapping with a ``method`` key and any subset of the fields
    (``source``, a file name, prefixes every error)."""
    where = f"{source}: " if source else ""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}a tracker config must be a mapping, got {type(data).__name__}")
    data = dict(data)
    if "method" not in data:
        raise ConfigError(f"{where}a tracker config needs a 'method' key, one of "
                          + ", ".join(tracker_names()))
    try:
        cls = config_class(data.pop("method"))
    except ValueError as exc:
        raise ConfigError(f"{where}{exc}") from None
    return cls.from_dict(data, source=source)


def load_yaml(path: str | os.PathLike) -> TrackerConfig:
    """Load a tracker config from a YAML file (errors name the file)."""
    data = read_yaml(path)
    if data is None:
        raise ConfigError(f"{os.fspath(path)}: empty tracker config")
    return config_from_dict(data, source=os.fspath(path))


def load_config(source: str | os.PathLike | Mapping[str, Any] | TrackerConfig) -> TrackerConfig:
    """A config from a method name, a named configuration, a mapping, a config object or a YAML
    path."""
    if isinstance(source, TrackerConfig):
        return source
    if isinstance(source, Mapping):
        return config_from_dict(source)
    if isinstance(source, (str, os.PathLike)):
        text = os.fspath(source)
        if isinstance(source, str) and text.lower() in tracker_names():
            return config_class(text)()
        if isinstance(source, str) and text.lower() in NAMED_CONFIGS:
            return load_yaml(named_config_path(text))
        if text.lower().endswith((".yaml", ".yml")) or os.path.isfile(text):
            if not os.path.isabs(text) and not os.path.exists(text):
                raise ConfigError(f"{text}: no such file (relative to the current directory "
                                  f"{os.getcwd()}); the shipped configs are also given by "
                                  f"name, from anywhere: {', '.join(config_names())}")
            return load_yaml(text)
        name, _, suffix = text.partition(":")
        if name.lower() in config_names() and suffix.lower() in ("told", "untold"):
            how = ("tell it the noise in tracker_overrides, e.g. {'ee_pos_noise_m': 0.002, "
                   "'ee_rot_noise_rad': 0.1745}" if suffix.lower() == "told" else
                   "it is told nothing that tracker_overrides do not tell it")
            raise ConfigError(f"tracker {source!r}: ':{suffix}' is a grid's notation (a grid "
                              f"tells its tracker each cell's noise, or not); outside a grid "
                              f"give {name!r}: {how} (README, Trackers)")
        raise ConfigError(f"unknown tracker {source!r}: not a name in {config_names()} "
                          "and not a YAML file")
    raise ConfigError(f"cannot build a tracker config from {type(source).__name__}")
