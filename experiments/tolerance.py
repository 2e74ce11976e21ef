"""Tolerance curve: how accurate does a needle estimate have to be for regrasping to succeed?

The policy acts on the *oracle's* estimate (the true needle pose relative to PSM1) corrupted by a
fixed error, one kind at a time, with no sensor noise:

* ``pos``: the estimated needle centre is moved by ``level`` (m) in a random direction of
  PSM1's end-effector frame;
* ``rot``: the estimated needle is turned by ``level`` (rad) about a random axis through its
  centre (body frame).

The direction is drawn once per episode from the episode's seed (``[seed, 13]``), so trial ``i``
meets the same scene and the same error direction at every level (paired). The success rate per
level tells a tracker author how accurate a tracker has to be: the curve's value at a tracker's
error is about the best that tracker can do in the loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from policies.base import run_episode as play_episode
from regrasp_env import geometry as geo
from regrasp_env.perception import Measurement, NeedleEstimate

KINDS: tuple[str, ...] = ("pos", "rot")
"""Error kinds: position (m) and rotation (rad)."""


def error_direction(seed: int) -> np.ndarray:
    """The unit direction ``(3,)`` of the error of the episode with ``seed``."""
    v = np.random.default_rng([int(seed), 13]).normal(size=3)
    return v / np.linalg.norm(v)


def corrupt(H_e_n: np.ndarray, kind: str, level: float, direction: np.ndarray) -> np.ndarray:
    """``H_e_n`` with a fixed error: its centre moved by ``level`` along ``direction`` (``pos``)
    or its rotation right-multiplied by ``exp(level [direction]x)`` (``rot``)."""
    H = np.array(H_e_n, dtype=float)
    if kind == "pos":
        H[:3, 3] += level * direction
    elif kind == "rot":
        H[:3, :3] = H[:3, :3] @ Rotation.from_rotvec(level * direction).as_matrix()
    else:
        raise ValueError(f"unknown error kind {kind!r}; choose from {KINDS}")
    return H


class OffsetOracle:
    """An estimator: the oracle's needle pose relative to PSM1 with a fixed error (see
    :func:`corrupt`); the grasp state is the corrupted pose's projection."""

    def __init__(self, env: Any, kind: str, level: float, direction: np.ndarray) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown error kind {kind!r}; choose from {KINDS}")
        self.env = env
        self.kind, self.level, self.direction = kind, float(level), np.asarray(direction)
        self.name = f"oracle+{kind}{level:g}"

    def _estimate(self) -> NeedleEstimate:
        env = self.env
        H_e_n = corrupt(env.relative_needle(0), self.kind, self.level, self.direction)
        state = None
        try:
            state = geo.pose_to_state(geo.invert_transform(H_e_n), env.box)
        except ValueError:
            pass
        unit = None if state is None else env.box.normalize(state)
        return NeedleEstimate(H_e_n=H_e_n, state=state, state_unit=unit)

    def reset(self, measurement: Measurement, rng: np.random.Generator) -> NeedleEstimate:
        return self._estimate()

    def update(self, measurement: Measurement) -> NeedleEstimate:
        return self._estimate()


@dataclass(frozen=True)
class ToleranceResult:
    """Outcomes per (kind, level): success flags, failure reasons, steps (in trial order)."""

    levels: dict[str, tuple[float, ...]]
    success: dict[tuple[str, float], list[bool]]
    reasons: dict[tuple[str, float], list[str | None]]
    steps: dict[tuple[str, float], list[int]]

    def rate(self, kind: str, level: float) -> float:
        s = self.success[(kind, level)]
        return sum(s) / len(s) if s else math.nan


def run_episode(env: Any, policy: Any, seed: int, kind: str, level: float) -> dict[str, Any]:
    """One episode of ``policy`` on ``env`` (a ``NeedleRegrasp-v0`` without a tracker) with the
    oracle corrupted by ``(kind, level)``; returns success, failure reason and steps."""
    base = env.unwrapped
    base.set_tracker(OffsetOracle(base, kind, level, error_direction(seed)))
    info, steps = play_episode(policy, env, seed)
    return {"success": bool(info["is_success"]), "failure_reason": info.get("failure_reason"),
            "steps": steps}


def tolerance_curve(make_env: Callable[[], Any], make_policy: Callable[[Any], Any],
                    levels: Mapping[str, Iterable[float]], episodes: int, seed: int = 0,
                    progress: Callable[[int], None] | None = None) -> ToleranceResult:
    """Success per error level: ``episodes`` paired trials (seeds ``seed + i``) per level.

    :param make_env: builds the environment (no tracker, no sensor noise).
    :param make_policy: builds the policy for that environment.
    :param levels: ``{"pos": metres, "rot": radians}``, either may be missing.
    :param progress: called with 1 after every episode (a progress bar's ``update``).
    """
    env = make_env()
    policy = make_policy(env)
    lv = {k: tuple(float(x) for x in v) for k, v in levels.items()}
    for k in lv:
        if k not in KINDS:
            raise ValueError(f"unknown error kind {k!r}; choose from {KINDS}")
    success: dict[tuple[str, float], list[bool]] = {}
    reasons: dict[tuple[str, float], list[str | None]] = {}
    steps: dict[tuple[str, float], list[int]] = {}
    try:
        for kind, values in lv.items():
            for level in values:
                key = (kind, level)
                success[key], reasons[key], steps[key] = [], [], []
                for i in range(episodes):
                    rec = run_episode(env, policy, seed + i, kind, level)
                    success[key].append(rec["success"])
                    reasons[key].append(rec["failure_reason"])
                    steps[key].append(rec["steps"])
                    if progress is not None:
                        progress(1)
    finally:
        env.close()
    return ToleranceResult(lv, success, reasons, steps)


# ------------------------------------------------------------------------------ reports
UNITS = {"pos": ("mm", 1e3), "rot": ("deg", 180.0 / math.pi)}
"""Display unit and factor from SI per kind."""


def summary(result: ToleranceResult) -> dict[str, dict[str, float]]:
    """``{"pos_mm": {level: rate}, "rot_deg": {level: rate}}`` (levels in display units)."""
    out: dict[str, dict[str, float]] = {}
    for kind, values in result.levels.items():
        unit, f = UNITS[kind]
        out[f"{kind}_{unit}"] = {f"{v * f:g}": result.rate(kind, v) for v in values}
    return out


def markdown(result: ToleranceResult, title: str) -> str:
    """The curve as markdown tables (one per kind) with 95 % Wilson intervals and reasons."""
    from regrasp_env.stats import wilson_interval

    lines = [f"# {title}", ""]
    for kind, values in result.levels.items():
        unit, f = UNITS[kind]
        name = "position" if kind == "pos" else "rotation"
        lines += [f"**fixed {name} error of the estimate**", "",
                  f"| error ({unit}) | success | 95 % Wilson | failures |", "|---|---|---|---|"]
        for v in values:
            s = result.success[(kind, v)]
            lo, hi = wilson_interval(sum(s), len(s))
            fails = [r or "timeout" for r, ok in zip(result.reasons[(kind, v)], s, strict=True)
                     if not ok]
            counts = ", ".join(f"{r} {fails.count(r)}" for r in sorted(set(fails))) or "-"
            lines.append(f"| {v * f:g} | {sum(s)}/{len(s)} = {result.rate(kind, v):.2f} | "
                         f"[{lo:.2f}, {hi:.2f}] | {counts} |")
        lines.append("")
    return "\n".join(lines)


def write_csv(path: Any, result: ToleranceResult) -> None:
    import csv

    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["kind", "level", "unit", "episodes", "successes", "success_rate"])
        for kind, values in result.levels.items():
            unit, f = UNITS[kind]
            for v in values:
                s = result.success[(kind, v)]
                w.writerow([kind, f"{v * f:g}", unit, len(s), sum(s), result.rate(kind, v)])


def plot(path: Any, result: ToleranceResult, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from regrasp_env.stats import wilson_interval

    kinds = list(result.levels)
    fig, axes = plt.subplots(1, len(kinds), figsize=(4.4 * len(kinds), 3.4), sharey=True,
                             squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=True):
        unit, f = UNITS[kind]
        xs, ys, lo, hi = [], [], [], []
        for v in result.levels[kind]:
            s = result.success[(kind, v)]
            r = result.rate(kind, v)
            a, b = wilson_interval(sum(s), len(s))
            xs.append(v * f)
            ys.append(r)
            lo.append(r - a)
            hi.append(b - r)
        ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3)
        ax.set_xlabel(f"fixed {'position' if kind == 'pos' else 'rotation'} error ({unit})")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate (95 % Wilson)")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
