"""Regrasping policies: the scripted planner and learned policies behind one interface."""

from __future__ import annotations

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
    key = str(name).lower()
    if key == "scripted":
        from policies.scripted import ScriptedPlanner

        return ScriptedPlanner.for_env(env, **kwargs) if env is not None else ScriptedPlanner(
            **kwargs)
    if key == "learned" or _looks_like_path(name):
        from policies.learned import DEFAULT_CHECKPOINT, LearnedPolicy

        return LearnedPolicy(DEFAULT_CHECKPOINT if key == "learned" else name, env=env, **kwargs)
    raise ValueError(f"unknown policy {name!r}; available: 'scripted', 'learned', or the path of "
                     "a checkpoint written by scripts/train.py (a .zip, or its run directory)")


def _looks_like_path(name) -> bool:
    if isinstance(name, pathlib.Path):
        return True
    text = str(name)
    return text.endswith(".zip") or "/" in text or "\\" in text or pathlib.Path(text).exists()


__all__ = ["POLICY_NAMES", "Policy", "load_policy"]
