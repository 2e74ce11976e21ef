"""Regrasping policies: the scripted planner and learned policies behind one interface."""

from __future__ import annotations

from policies.base import Policy


def load_policy(name: str, env=None, **kwargs) -> Policy:
    """A policy by name: ``"scripted"`` (needs ``env`` for its constants)."""
    key = str(name).lower()
    if key == "scripted":
        from policies.scripted import ScriptedPlanner

        return ScriptedPlanner.for_env(env, **kwargs) if env is not None else ScriptedPlanner(
            **kwargs)
    raise ValueError(f"unknown policy {name!r}; available: 'scripted'")


__all__ = ["Policy", "load_policy"]
