"""The records of a training run: ``log.csv``, ``curve.png``, ``meta.json`` helpers.

``log.csv`` has one row per evaluation (:data:`LOG_FIELDS`): the stage (``init``, ``bc``,
``rl``), RL steps, environment steps so far (demonstrations + RL), gradient
steps of TD3 (:attr:`policies.training.td3bc.TD3BC.n_updates`), wall time, the evaluation's
success rate, successes, episodes, mean episode length and the count of each failure reason, the
paired comparison with the first row on the same episodes (``gained``: episodes this evaluation
succeeds in and the first failed, ``lost``: the reverse, ``mcnemar_p``: McNemar's exact
two-sided p; empty in the first row), and the mean losses since the previous row. Floats are
rounded to 6 decimals; a missing or NaN value is an empty cell. ``curve.png`` plots the success
rate over environment steps and states the last row's paired comparison.
"""

from __future__ import annotations

import csv
import math
import pathlib
import platform
from typing import Any

import numpy as np

from regrasp_env.task import FAILURE_REASONS

LOG_FIELDS = ("stage", "rl_steps", "env_steps", "gradient_steps", "wall_s", "success_rate",
              "successes", "episodes", "mean_steps", *FAILURE_REASONS, "gained", "lost",
              "mcnemar_p", "bc_loss", "critic_loss", "actor_loss")
"""The columns of ``log.csv``."""


class CsvLog:
    """``log.csv``, written row by row (the file is complete after every evaluation).

    :param path: the file; created with the header, replacing an existing one.
    """

    def __init__(self, path: pathlib.Path) -> None:
        self.path = path
        self.rows: list[dict[str, Any]] = []
        with open(path, "w", newline="") as f:
            csv.DictWriter(f, LOG_FIELDS).writeheader()

    def add(self, row: dict[str, Any]) -> None:
        """Append a row (keys outside :data:`LOG_FIELDS` are ignored)."""
        row = {k: row.get(k, "") for k in LOG_FIELDS}
        for k, v in row.items():
            if isinstance(v, float):
                row[k] = "" if math.isnan(v) else round(v, 6)
        self.rows.append(row)
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, LOG_FIELDS).writerow(row)


def plot_curve(log_path: pathlib.Path, png_path: pathlib.Path, title: str = "",
               note: str = "") -> None:
    """Plot the success rate of each row of ``log.csv`` over environment steps (nothing when
    there is no row); with more than one row, a note gives the last row's episodes gained and
    lost against the first and McNemar's p; ``note`` (the fresh check's outcome) goes below
    it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_path) as f:
        rows = [r for r in csv.DictReader(f) if r["success_rate"] != ""]
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    x = [int(r["env_steps"]) for r in rows]
    y = [float(r["success_rate"]) for r in rows]
    ax.plot(x, y, color="0.6", lw=1, zorder=1)
    for stage, marker in (("bc", "s"), ("rl", "o")):
        pts = [(xi, yi) for xi, yi, r in zip(x, y, rows, strict=True) if r["stage"] == stage]
        if pts:
            label = {"bc": "planner (zero residual)", "rl": "residual RL"}[stage]
            ax.scatter(*zip(*pts, strict=True), marker=marker, label=label, zorder=2)
    ax.set_xlabel("environment steps (demonstrations + RL)")
    ax.set_ylabel(f"success rate ({rows[0]['episodes']} eval episodes)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    if len(rows) > 1 and rows[-1].get("gained", "") != "":
        last, first = rows[-1], rows[0]
        text = (f"last evaluation against the first ({first['stage']}), same "
                f"episodes:\n+{last['gained']} / -{last['lost']}, McNemar p = "
                f"{float(last['mcnemar_p']):.2g}")
        ax.text(0.02, 0.04, text + (f"\n{note}" if note else ""), transform=ax.transAxes,
                fontsize=8, va="bottom")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)


def library_versions() -> dict[str, str]:
    """Versions of Python and the libraries a result depends on (for ``meta.json``)."""
    import gymnasium
    import pybullet  # noqa: F401
    import stable_baselines3
    import torch

    out = {"python": platform.python_version(), "numpy": np.__version__,
           "torch": torch.__version__, "gymnasium": gymnasium.__version__,
           "stable_baselines3": stable_baselines3.__version__}
    try:
        from importlib.metadata import version

        out["pybullet"] = version("pybullet")
        out["needle-regrasp"] = version("needle-regrasp")
    except Exception:  # pragma: no cover (not installed as a distribution)
        pass
    return out


def json_default(o: Any) -> Any:
    """``json.dumps`` fallback: numpy scalars and arrays as numbers and lists, else ``str``."""
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


__all__ = ["LOG_FIELDS", "CsvLog", "json_default", "library_versions", "plot_curve"]
