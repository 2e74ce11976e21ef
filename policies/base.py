"""The policy interface shared by the scripted planner and learned policies.

A policy maps a ``NeedleRegrasp-v0`` observation (the goal-conditioned dict) to an action in
``[-1, 1]^14``; ``reset()`` is called at the start of every episode. Policies see only the
policy-facing observation: the tracker's needle estimate, never the true needle pose.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class Policy(ABC):
    name: str = "policy"

    def reset(self) -> None:  # noqa: B027 (optional hook, no-op by default)
        """Forget any per-episode state."""

    @abstractmethod
    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """Action (14,) float32 in [-1, 1] for one (unbatched) observation."""
