"""Reports of a grid run: per-cell summary, the Table I markdown, a CSV and a plot.

:func:`summarize` turns the episode records (keyed by :func:`experiments.grid.task_key`) into

``labels``
    tracker labels in grid order;
``cells``
    ``{(label, sigma_ep, sigma_eo, sigma_n): cell}`` for every cell of the grid, each with ``n``
    episodes, ``successes``, success ``rate`` (NaN without episodes), its ``wilson95`` interval,
    the count of each failure reason (:data:`regrasp_env.task.FAILURE_REASONS`), the medians of the
    relative tracking errors at the grasp (``rel_pos_mm``, ``rel_rot_deg``) and of ``ms_per_step``;
``oracle``
    ``{(sigma_ep, sigma_eo): cell}``: the oracle row (:attr:`experiments.grid.Grid.oracle_row`),
    the policy with the true needle pose, the ceiling of each row;
``tests``
    per end-effector noise level, McNemar's exact test of the first two trackers over the row's
    paired episodes (only with two or more trackers);
``scenes``
    ``{seed: scene}``, the initial scene each seed reset to (the same in every cell: the scene
    depends on the seed and the needle, not on the tracker, the noise or the policy), from which
    :func:`scene_fingerprint` stamps the table, so that a report can be checked against the
    environment of a later version (``tests/test_results_current.py``).

:func:`markdown_table` (``table.md``), :func:`write_csv` (``results.csv``) and :func:`plot`
(``success.png``) render it. Where a cell is one of the paper's Table I (PF or cPFrp at its noise
levels, :data:`PAPER_TABLE_I`), the table shows ``ours / paper`` and the plot marks the paper's
value; :func:`single_cell` is the one-cell result of the command line's
``--json``. :data:`REPORT_FILES` names the files a grid run writes besides the store's
(``failures.md``, where the episodes failed, is :mod:`experiments.failures`'s).
"""

from __future__ import annotations

import collections
import csv
import hashlib
import json
import pathlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from experiments.grid import ORACLE_LABEL, Grid, TaskKey, tracker_label
from regrasp_env.stats import mcnemar_exact, wilson_interval
from regrasp_env.task import FAILURE_REASONS

Records = dict[TaskKey, dict[str, Any]]
Summary = dict[str, Any]

REPORT_FILES: tuple[str, ...] = ("table.md", "results.csv", "success.png", "failures.md")
"""The report files of a grid run in its output directory."""

PAPER_TABLE_I: dict[tuple[str, float, float], tuple[float, ...]] = {
    ("pf", 0.0, 0.0): (0.9, 0.77, 0.6, 0.6, 0.43),
    ("cpfrp", 0.0, 0.0): (0.97, 0.87, 0.97, 0.87, 0.77),
    ("pf", 1.0, 5.0): (0.67, 0.6, 0.6, 0.37, 0.4),
    ("cpfrp", 1.0, 5.0): (0.83, 0.9, 0.9, 0.87, 0.87),
    ("pf", 2.0, 10.0): (0.0, 0.07, 0.03, 0.0, 0.0),
    ("cpfrp", 2.0, 10.0): (0.63, 0.67, 0.6, 0.57, 0.73),
}
"""The paper's Table I (Chiu et al., ICRA 2023): regrasp success rates of its learned policy
with PF and cPFrp, 30 trials per cell, keyed by ``(tracker, sigma_ep [mm], sigma_eo [deg])``,
one value per ``sigma_n`` = 1, 2, 3, 4, 5 px."""


def paper_value(label: str, ep: float, eo: float, kp: float) -> float | None:
    """The paper's success rate of a cell, or ``None`` where the paper has none (another
    tracker, noise level or keypoint noise)."""
    row = PAPER_TABLE_I.get((label, float(ep), float(eo)))
    if row is None or kp not in (1.0, 2.0, 3.0, 4.0, 5.0):
        return None
    return row[int(kp) - 1]


def initial_scene(info: Mapping[str, Any]) -> dict[str, Any]:
    """The initial scene as the records keep it, from a reset's full ``info``: PSM1's grasp state
    and the goal needle angle, ``{"grasp_state": [4 floats], "alpha_goal": float}``."""
    return {"grasp_state": [float(x) for x in info["true_grasp_state"]],
            "alpha_goal": float(info["alpha_goal"])}


def scene_fingerprint(scenes: Mapping[int, Mapping[str, Any]]) -> str:
    """A short hash of the initial scenes of some seeds (``{seed: {"grasp_state": [4 floats],
    "alpha_goal": float}}``, as the episode records carry them), rounded to 1e-9: equal for two
    environments exactly when they reset those seeds to the same scenes (up to rounding)."""
    canon = [[int(seed), [round(float(x), 9) for x in sc["grasp_state"]],
              round(float(sc["alpha_goal"]), 9)] for seed, sc in sorted(scenes.items())]
    return hashlib.sha256(json.dumps(canon).encode()).hexdigest()[:16]


SCENES_LINE = ("Initial scenes (seeds {first}..{last}, needle radius {radius:g} mm{camera}): "
               "fingerprint `{fingerprint}` (`experiments.report.scene_fingerprint`; for the "
               "reports in docs/results, `tests/test_results_current.py` checks it against the "
               "current environment).")
"""A report's last line, stamping the scenes its episodes started from (``camera``: empty for
the environment's default camera, else ``", camera field of view F deg"``)."""


def reset_scenes_line(seeds: range, radius_mm: float, camera_fov_deg: float | None = None) -> str:
    """:func:`scenes_line` of the scenes the current environment resets ``seeds`` to (for
    experiments whose records keep no scenes): with the default camera, or one of
    ``camera_fov_deg``. The scene depends only on the seed, the needle and the camera, not on
    the sensor noise, a slip or the episode length."""
    from regrasp_env.camera import StereoCamera
    from regrasp_env.env import NeedleRegraspEnv

    camera = None if camera_fov_deg is None else StereoCamera.from_fov(camera_fov_deg)
    env = NeedleRegraspEnv(needle_radius=radius_mm * 1e-3, camera=camera, info_level="full")
    scenes = {}
    try:
        for seed in seeds:
            scenes[seed] = initial_scene(env.reset(seed=seed)[1])
    finally:
        env.close()
    return scenes_line(scenes, radius_mm, camera_fov_deg)


def scenes_line(scenes: Mapping[int, Mapping[str, Any]], radius_mm: float,
                camera_fov_deg: float | None = None) -> str:
    """:data:`SCENES_LINE` for these scenes."""
    camera = "" if camera_fov_deg is None else f", camera field of view {camera_fov_deg:g} deg"
    return SCENES_LINE.format(first=min(scenes), last=max(scenes), radius=radius_mm,
                              camera=camera, fingerprint=scene_fingerprint(scenes))


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def record_scenes(records: Mapping[Any, Mapping[str, Any]]) -> dict[int, Any]:
    """``{seed: scene}``: the initial scene each seed of the records reset to (records of older
    versions keep none)."""
    scenes: dict[int, Any] = {}
    for r in records.values():
        if "scene" in r:
            scenes.setdefault(int(r["seed"]), r["scene"])
    return scenes


def summarize(grid: Grid, records: Records) -> Summary:
    """Per-cell statistics and paired tests of a grid's records (see the module docstring).

    :param grid: the grid the records belong to.
    :param records: finished episodes keyed by :func:`experiments.grid.task_key`.
    """
    labels = [tracker_label(t) for t in grid.trackers]
    by_cell: dict[tuple[str, float, float, float], list[dict[str, Any]]] = \
        collections.defaultdict(list)
    for k, r in records.items():
        by_cell[k[:4]].append(r)
    cells, oracle = {}, {}
    scenes = record_scenes(records)
    for label, _, ep, eo, kp in grid.cells():
        recs = by_cell.get((label, float(ep), float(eo), float(kp)), [])
        k_succ = sum(r["success"] for r in recs)
        n = len(recs)
        reasons = collections.Counter(r["failure_reason"] for r in recs if not r["success"])
        errs = [r["error_at_grasp"] for r in recs if "error_at_grasp" in r]
        cell = {
            "n": n, "successes": k_succ, "rate": k_succ / n if n else float("nan"),
            "wilson95": wilson_interval(k_succ, n),
            "reasons": {r: reasons.get(r, 0) for r in FAILURE_REASONS},
            "rel_pos_mm": _median([e["rel_pos_mm"] for e in errs]),
            "rel_rot_deg": _median([e["rel_rot_deg"] for e in errs]),
            "ms_per_step": _median([r["ms_per_step"] for r in recs]),
        }
        cells[(label, ep, eo, kp)] = cell
        if label == ORACLE_LABEL and label not in labels:
            oracle[(ep, eo)] = cell
    tests = {}
    if len(labels) >= 2:
        a_lab, b_lab = labels[0], labels[1]
        for ep, eo in grid.ee_noise:
            pa, pb = [], []
            for kp in grid.keypoint_noise_px:
                for trial in range(grid.trials):
                    ka = (a_lab, float(ep), float(eo), float(kp), trial)
                    kb = (b_lab, float(ep), float(eo), float(kp), trial)
                    if ka in records and kb in records:
                        pa.append(records[ka]["success"])
                        pb.append(records[kb]["success"])
            tests[(ep, eo)] = {**mcnemar_exact(pa, pb), "pairs": len(pa)}
    return {"labels": labels, "cells": cells, "oracle": oracle, "tests": tests,
            "scenes": scenes}


def grid_options(grid: Grid) -> list[str]:
    """What a grid sets beyond its trackers and noise levels, for report titles: the planner
    options (``key=value``), and the keypoint mode and EE filter where not the defaults."""
    parts = [f"{k}={v}" for k, v in sorted(grid.planner.items())]
    if grid.keypoints != "projected":
        parts.append(f"keypoints {grid.keypoints}")
    if grid.ee_filter != "none":
        parts.append(f"EE filter {grid.ee_filter}")
    return parts


def title_details(grid: Grid) -> str:
    """What a report's title says of the run after the grid's name: ``policy P, options..., N
    trials per cell, paired seeds a..b`` (:func:`grid_options`)."""
    options = "".join(f", {part}" for part in grid_options(grid))
    last = grid.seed + grid.trials - 1
    return (f"policy {grid.policy}{options}, {grid.trials} trials per cell, paired seeds "
            f"{grid.seed}..{last}")


def markdown_table(grid: Grid, summary: Summary) -> str:
    """Table I: one table per end-effector noise level, a row per tracker, a column per keypoint
    noise level, cells ``rate [Wilson 95 %]`` (``/ paper`` where the paper has the cell), the
    oracle row, the failure reasons per tracker, and the row's McNemar test.

    :param grid: the grid.
    :param summary: :func:`summarize` of its records.
    """
    labels = summary["labels"]
    kps = grid.keypoint_noise_px
    lines = [f"# Regrasp success rate: {grid.name} ({title_details(grid)})", ""]
    for ep, eo in grid.ee_noise:
        lines.append(f"**sigma_ep = {ep:g} mm, sigma_eo = {eo:g} deg**")
        lines.append("")
        lines.append("| sigma_n (px) | " + " | ".join(f"{k:g}" for k in kps) + " |")
        lines.append("|---|" + "---|" * len(kps))
        for label in labels:
            row = []
            for kp in kps:
                c = summary["cells"][(label, ep, eo, kp)]
                paper = paper_value(label, ep, eo, kp)
                if c["n"] == 0:
                    text = "-"
                else:
                    lo, hi = c["wilson95"]
                    text = f"{c['rate']:.2f} [{lo:.2f}, {hi:.2f}]"
                row.append(text if paper is None else f"{text} / {paper:.2f}")
            lines.append(f"| {label} | " + " | ".join(row) + " |")
        o = summary.get("oracle", {}).get((ep, eo))
        if o is not None and o["n"]:
            lo, hi = o["wilson95"]
            lines.append(f"| oracle (ceiling, any sigma_n) | {o['rate']:.2f} [{lo:.2f}, "
                         f"{hi:.2f}] |" + " |" * (len(kps) - 1))
        lines.append("")
        fails = []
        for label in labels + ([ORACLE_LABEL] if o is not None else []):
            cells = ([summary["cells"][(label, ep, eo, kp)] for kp in kps]
                     if label in labels else [o])
            counts = {r: sum(c["reasons"][r] for c in cells) for r in FAILURE_REASONS}
            failed = ", ".join(f"{r} {k}" for r, k in counts.items() if k) or "none"
            fails.append(f"{label}: {failed}")
        lines.append("Failures in this row: " + "; ".join(fails) + ".")
        t = summary["tests"].get((ep, eo))
        if t is not None:
            lines.append("")
            lines.append(f"McNemar exact test, {labels[0]} vs {labels[1]} over the "
                         f"{t['pairs']} paired episodes of this row: only {labels[0]} "
                         f"succeeded {t['only_first']}, only {labels[1]} {t['only_second']}, "
                         f"p = {t['p_value']:.3g}")
        lines.append("")
    has_paper = any(paper_value(lab, ep, eo, kp) is not None for lab in labels
                    for ep, eo in grid.ee_noise for kp in kps)
    lines.append("Cells: success rate [95 % Wilson interval]"
                 + (" / the paper's Table I (Chiu et al., ICRA 2023: its learned policy, 30 "
                    "trials per cell)." if has_paper else "."))
    scenes = summary.get("scenes")
    if scenes:
        lines += ["", scenes_line(scenes, grid.needle_radius_mm)]
    return "\n".join(lines) + "\n"


def write_csv(path: pathlib.Path, summary: Summary) -> None:
    """``results.csv``: one row per cell (counts, rate, interval, failure reasons, medians).

    :param path: the file to write.
    :param summary: :func:`summarize` of the records.
    """
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["tracker", "ee_pos_noise_mm", "ee_rot_noise_deg", "keypoint_noise_px",
                    "episodes", "successes", "success_rate", "wilson_lo", "wilson_hi",
                    *FAILURE_REASONS, "median_rel_pos_err_mm_at_grasp",
                    "median_rel_rot_err_deg_at_grasp", "median_ms_per_step"])
        for (label, ep, eo, kp), c in summary["cells"].items():
            w.writerow([label, ep, eo, kp, c["n"], c["successes"], c["rate"], *c["wilson95"],
                        *(c["reasons"][r] for r in FAILURE_REASONS), c["rel_pos_mm"],
                        c["rel_rot_deg"], c["ms_per_step"]])


def plot(path: pathlib.Path, grid: Grid, summary: Summary) -> None:
    """``success.png``: success rate against keypoint noise with Wilson error bars, one panel per
    end-effector noise level.

    :param path: the image to write.
    :param grid: the grid.
    :param summary: :func:`summarize` of its records.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(grid.ee_noise)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), sharey=True, squeeze=False)
    for ax, (ep, eo) in zip(axes[0], grid.ee_noise, strict=True):
        for label in summary["labels"]:
            x, y, lo, hi = [], [], [], []
            for kp in grid.keypoint_noise_px:
                c = summary["cells"][(label, ep, eo, kp)]
                if c["n"]:
                    x.append(kp)
                    y.append(c["rate"])
                    lo.append(max(0.0, c["rate"] - c["wilson95"][0]))
                    hi.append(max(0.0, c["wilson95"][1] - c["rate"]))
            line = ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label=label)
            paper = [(kp, paper_value(label, ep, eo, kp)) for kp in grid.keypoint_noise_px]
            paper = [(kp, v) for kp, v in paper if v is not None]
            if paper:
                ax.plot([p[0] for p in paper], [p[1] for p in paper], linestyle=":",
                        marker="x", color=line[0].get_color(), label=f"{label} (paper)")
        o = summary.get("oracle", {}).get((ep, eo))
        if o is not None and o["n"]:
            ax.axhline(o["rate"], color="0.3", linestyle="--", linewidth=1,
                       label="oracle (ceiling)")
    finish_panels(fig, axes, grid.ee_noise, "success rate (95 % Wilson)", path)


def finish_panels(fig: Any, axes: Any, ee_noise: Any, ylabel: str, path: pathlib.Path) -> None:
    """Label one row of success-rate panels (one per EE-noise level, keypoint noise on x),
    write the figure to ``path`` and close it."""
    import matplotlib.pyplot as plt

    for ax, (ep, eo) in zip(axes[0], ee_noise, strict=True):
        ax.set_title(f"EE noise {ep:g} mm, {eo:g} deg")
        ax.set_xlabel("keypoint noise sigma_n (px)")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(ylabel)
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_reports(out: pathlib.Path, grid: Grid, summary: Summary) -> str:
    """Write :data:`REPORT_FILES` but ``failures.md`` (:func:`experiments.failures.write_failures`)
    into ``out``; return the markdown table.

    :param out: the output directory.
    :param grid: the grid.
    :param summary: :func:`summarize` of its records.
    """
    table = markdown_table(grid, summary)
    (out / "table.md").write_text(table, encoding="utf-8")
    write_csv(out / "results.csv", summary)
    plot(out / "success.png", grid, summary)
    return table


def single_cell(grid: Grid, records: Records, seconds: float) -> dict[str, Any]:
    """The result of a one-cell grid (one tracker, one noise level) as one flat mapping.

    :param grid: a grid with one tracker, one EE-noise and one keypoint-noise level.
    :param records: its finished episodes.
    :param seconds: wall time of the run (s).
    """
    c = next(iter(summarize(grid, records)["cells"].values()))
    recs = list(records.values())
    return {
        "policy": grid.policy, "tracker": grid.trackers[0], "episodes": c["n"],
        "seed": grid.seed, "keypoint_noise_px": grid.keypoint_noise_px[0],
        "ee_pos_noise_mm": grid.ee_noise[0][0], "ee_rot_noise_deg": grid.ee_noise[0][1],
        "needle_radius_mm": grid.needle_radius_mm, "success_rate": c["rate"],
        "successes": c["successes"],
        "wilson95": list(c["wilson95"]), "failure_reasons": c["reasons"],
        "failed_seeds": sorted(r["seed"] for r in recs if not r["success"]),
        "mean_steps": float(np.mean([r["steps"] for r in recs])), "seconds": seconds,
    }
