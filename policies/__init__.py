"""Regrasping policies: the scripted planner and learned policies behind one interface."""

from __future__ import annotations

import os
import pathlib

from policies.base import Policy

POLICY_NAMES = ("scripted", "learned")


def load_policy(name: str | pathlib.Path, env=None, **kwargs) -> Policy:
    """A policy by name or checkpoint path.

    * ``"scripted"``: the scripted planner (``env`` gives it the needle/wire constants);
    * ``"learned"``: the committed learned policy (:data:`policies.learned.DEFAULT_CHECKPOINT`);
    * a path: a learned-policy checkpoint written by ``scripts/train.py`` (its ``model.zip``, or
      the run directory holding it).

    With ``env``, a learned policy takes the environment's needle and wire constants (for its
    grasp planning) and is checked against its spaces.

    :raises ValueError: an unknown name, or an unreadable or incompatible checkpoint.
    :raises FileNotFoundError: a checkpoint path that does not exist.
    """
    _check_env(env)
    if isinstance(name, str) and not name.strip():
        raise ValueError("policy name is empty; available: 'scripted', 'learned', or the path "
                         "of a checkpoint written by scripts/train.py")
    key = "" if isinstance(name, os.PathLike) else str(name).lower()   # a Path is a path
    if key == "scripted":
        from policies.scripted import ScriptedPlanner

        if env is None:
            return ScriptedPlanner(**kwargs)
        given = sorted(set(kwargs) & set(ENV_CONSTANTS))
        if given:
            raise TypeError(f"load_policy('scripted', env, {', '.join(given)}=...): the "
                            f"environment gives {', '.join(given)}; leave "
                            f"{'them' if len(given) > 1 else 'it'} out, or pass no env")
        return ScriptedPlanner.for_env(env, **kwargs)
    if key == "learned" or _looks_like_path(name):
        from policies.learned import DEFAULT_CHECKPOINT, LearnedPolicy

        return LearnedPolicy(DEFAULT_CHECKPOINT if key == "learned" else name, env=env, **kwargs)
    raise ValueError(f"unknown policy {name!r}; available: 'scripted', 'learned', or the path of "
                     "a checkpoint written by scripts/train.py (a .zip, or its run directory)")


ENV_CONSTANTS = ("needle_radius", "wire_radius", "box")
"""The scripted planner's arguments an environment gives it (:meth:`ScriptedPlanner.for_env`)."""


def _check_env(env) -> None:
    if env is None:
        return
    from regrasp_env.env import NeedleRegraspEnv

    base = getattr(env, "unwrapped", None)
    if not isinstance(base, NeedleRegraspEnv):
        raise TypeError(f"env must be a NeedleRegrasp-v0 environment (gymnasium.make("
                        f"'NeedleRegrasp-v0', ...)), got {type(base or env).__name__}")
    if env.observation_space != base.observation_space:
        raise TypeError(f"env must give NeedleRegrasp-v0's observation dict, but a wrapper "
                        f"changes it ({type(env).__name__}): a policy reads that dict")


def _looks_like_path(name) -> bool:
    if isinstance(name, pathlib.Path):
        return True
    text = str(name)
    return text.endswith(".zip") or "/" in text or "\\" in text or pathlib.Path(text).exists()


__all__ = ["POLICY_NAMES", "Policy", "load_policy"]
