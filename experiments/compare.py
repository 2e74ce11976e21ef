"""Paired comparison of two grid runs (two ``scripts/evaluate.py --out`` directories).

Two runs of the same cells on the same seeds (say a planner option on and off, or two tracker
configurations under one label) are compared episode by episode: an episode of run A and one of
run B are a pair when they share the tracker label, the noise levels and the seed. For every
cell both runs have, the report gives the two success rates; for every tracker and EE-noise
level, the totals, the discordant pairs and McNemar's exact test
(:func:`regrasp_env.stats.mcnemar_exact`), and the failure reasons of each run.

A pair is only a pair if its two episodes started from the same scene: the records keep their
initial scene (:func:`experiments.report.initial_scene`), and two runs whose shared seeds start
from different scenes (made by different versions of the environment, or with another needle)
are refused. The report ends with the scene stamp of the shared seeds, as a grid report does.
"""

from __future__ import annotations

import json
import pathlib
import sys
from collections import Counter
from collections.abc import Mapping
from typing import Any

from experiments.grid import ORACLE_LABEL, Grid
from experiments.report import finish_panels, grid_options, scene_fingerprint, scenes_line
from experiments.store import EpisodeStore, StoreError
from regrasp_env.stats import mcnemar_exact

PairKey = tuple[str, float, float, float, int]
"""``(tracker label, sigma_ep [mm], sigma_eo [deg], sigma_n [px], seed)``."""


class CompareError(ValueError):
    """Two runs that cannot be compared (the message names the directory and the reason)."""


def load_run(out: pathlib.Path) -> tuple[Grid, dict[PairKey, dict[str, Any]]]:
    """The grid and the finished episodes of a run directory, keyed for pairing.

    :param out: a directory written by ``scripts/evaluate.py --out``; read only (an unreadable
        last line of ``episodes.jsonl``, a run interrupted mid-write, is skipped with a warning
        on stderr and left in the file).
    :raises CompareError: not a run directory, or no finished episode in it.
    :raises StoreError: a damaged ``grid.json`` or ``episodes.jsonl`` (the message names it).
    """
    out = pathlib.Path(out)
    grid_file = out / "grid.json"
    if not grid_file.is_file():
        raise CompareError(f"{out} is not a run directory (no grid.json; make one with "
                           f"scripts/evaluate.py --out)")
    try:
        data = json.loads(grid_file.read_text(encoding="utf-8"))
        grid = Grid.recorded(data, source=str(grid_file))   # the user's modules not needed
    except (ValueError, UnicodeDecodeError) as exc:
        raise StoreError(f"{grid_file} is not a readable grid ({exc})") from None
    store = EpisodeStore(out, grid, log=lambda msg: print(msg, file=sys.stderr),
                         check_inputs=False, read_only=True)
    runs: dict[PairKey, dict[str, Any]] = {}
    for r in store.records.values():
        runs[(str(r["tracker"]), float(r["ee_pos_noise_mm"]), float(r["ee_rot_noise_deg"]),
              float(r["keypoint_noise_px"]), int(r["seed"]))] = r
    if not runs:
        raise CompareError(f"{out / 'episodes.jsonl'} holds no finished episode")
    return grid, runs


def describe(grid: Grid) -> str:
    """One line naming what a run varies: grid name, policy, planner options, keypoints, filter."""
    return ", ".join([f"grid {grid.name}", f"policy {grid.policy}", *grid_options(grid)])


def pair(a: Mapping[PairKey, Mapping[str, Any]], b: Mapping[PairKey, Mapping[str, Any]],
         names: tuple[str, str] = ("A", "B")) -> list[PairKey]:
    """The keys both runs have, sorted, after checking that their scenes agree.

    :raises CompareError: nothing in common, or a shared seed that started from two scenes.
    """
    keys = sorted(set(a) & set(b))
    if not keys:
        raise CompareError(f"runs {names[0]} and {names[1]} share no episode (same tracker "
                           f"labels, noise levels and seeds are needed)")
    for k in keys:
        sa, sb = a[k].get("scene"), b[k].get("scene")
        if sa is None or sb is None:
            continue            # records of an older version keep no scene: cannot check
        if scene_fingerprint({0: sa}) != scene_fingerprint({0: sb}):
            raise CompareError(f"seed {k[4]} started from different scenes in {names[0]} and "
                               f"{names[1]} (another environment version or needle): the "
                               f"episodes are not paired")
    return keys


def compare(a: Mapping[PairKey, Mapping[str, Any]], b: Mapping[PairKey, Mapping[str, Any]],
            names: tuple[str, str] = ("A", "B")) -> dict[str, Any]:
    """Per cell and per row statistics of the paired episodes (see the module docstring).

    :return: ``cells``: ``{(label, ep, eo, kp): (successes A, successes B, n)}``; ``rows``:
        ``{(label, ep, eo): {"a", "b", "n", "only_first", "only_second", "p_value",
        "failures_a", "failures_b"}}``; ``scenes``: ``{seed: scene}`` of the shared seeds;
        ``labels``, ``ee_noise``, ``keypoint_noise_px``: the sorted values that occur.
    """
    keys = pair(a, b, names)
    cells: dict[tuple[str, float, float, float], list[int]] = {}
    by_row: dict[tuple[str, float, float], list[PairKey]] = {}
    for k in keys:
        c = cells.setdefault(k[:4], [0, 0, 0])
        c[0] += bool(a[k]["success"])
        c[1] += bool(b[k]["success"])
        c[2] += 1
        by_row.setdefault(k[:3], []).append(k)
    rows = {}
    for row, ks in by_row.items():
        sa = [bool(a[k]["success"]) for k in ks]
        sb = [bool(b[k]["success"]) for k in ks]
        fa = Counter(str(a[k].get("failure_reason")) for k in ks if not a[k]["success"])
        fb = Counter(str(b[k].get("failure_reason")) for k in ks if not b[k]["success"])
        rows[row] = {"a": sum(sa), "b": sum(sb), "n": len(ks), **mcnemar_exact(sa, sb),
                     "failures_a": dict(fa), "failures_b": dict(fb)}
    scenes = {k[4]: a[k]["scene"] for k in keys if a[k].get("scene") is not None}
    labels = sorted({k[0] for k in keys}, key=lambda s: (s == ORACLE_LABEL, s))
    kps = sorted({k[3] for k in keys if k[0] != ORACLE_LABEL}) or [0.0]
    return {"cells": {k: tuple(v) for k, v in cells.items()}, "rows": rows, "scenes": scenes,
            "labels": labels, "ee_noise": sorted({k[1:3] for k in keys}),
            "keypoint_noise_px": kps, "names": names}


def _row_cells(result: Mapping[str, Any], label: str, ep: float,
               eo: float) -> list[tuple[float, tuple[int, int, int]] | None]:
    """The cells of a row in the keypoint-noise columns; the oracle row (its episodes run at no
    keypoint noise: the estimate is the truth) has its one cell in the first column."""
    kps = result["keypoint_noise_px"]
    if label == ORACLE_LABEL:
        c = result["cells"].get((label, ep, eo, 0.0))
        return [None if c is None else (kps[0], c)] + [None] * (len(kps) - 1)
    out: list[tuple[float, tuple[int, int, int]] | None] = []
    for kp in kps:
        c = result["cells"].get((label, ep, eo, kp))
        out.append(None if c is None else (kp, c))
    return out


def _failures(f: Mapping[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(f.items())) or "none"


def markdown(result: Mapping[str, Any], descriptions: tuple[str, str],
             radius_mm: float | None = None) -> str:
    """The comparison as markdown: cells ``A / B``, then per row the totals and the test."""
    na, nb = result["names"]
    lines = [f"# Paired comparison: {na} / {nb}", "",
             f"- **{na}**: {descriptions[0]}", f"- **{nb}**: {descriptions[1]}", "",
             f"Cells: success rate {na} / {nb} over the episodes both runs have (paired by "
             f"tracker, noise levels and seed). Rows: successes of 'n' pairs, pairs where only "
             f"one succeeded, McNemar's exact test.", ""]
    kps = result["keypoint_noise_px"]
    for ep, eo in result["ee_noise"]:
        lines += [f"**sigma_ep = {ep:g} mm, sigma_eo = {eo:g} deg**", "",
                  "| sigma_n (px) | " + " | ".join(f"{k:g}" for k in kps)
                  + f" | {na} | {nb} | only {na} | only {nb} | McNemar p |",
                  "|---|" + "---|" * (len(kps) + 5)]
        for label in result["labels"]:
            row = result["rows"].get((label, ep, eo))
            if row is None:
                continue
            cells = ["" if x is None else f"{x[1][0] / x[1][2]:.2f} / {x[1][1] / x[1][2]:.2f}"
                     for x in _row_cells(result, label, ep, eo)]
            name = "oracle (any sigma_n)" if label == ORACLE_LABEL else label
            lines.append(f"| {name} | " + " | ".join(cells)
                         + f" | {row['a']}/{row['n']} | {row['b']}/{row['n']} | "
                           f"{row['only_first']} | {row['only_second']} | "
                           f"{row['p_value']:.3g} |")
        lines.append("")
        for label in result["labels"]:
            row = result["rows"].get((label, ep, eo))
            if row is not None:
                lines.append(f"Failures, {label}: {na}: {_failures(row['failures_a'])}; "
                             f"{nb}: {_failures(row['failures_b'])}.")
        lines.append("")
    if result["scenes"] and radius_mm is not None:
        lines.append(scenes_line(result["scenes"], radius_mm))
    return "\n".join(lines).rstrip() + "\n"


def plot(path: pathlib.Path, result: Mapping[str, Any]) -> None:
    """Success rate against keypoint noise, run A solid and run B dashed, one panel per
    EE-noise level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    na, nb = result["names"]
    levels = result["ee_noise"]
    fig, axes = plt.subplots(1, len(levels), figsize=(4.2 * len(levels), 3.4), sharey=True,
                             squeeze=False)
    for ax, (ep, eo) in zip(axes[0], levels, strict=True):
        for label in result["labels"]:
            if label == ORACLE_LABEL:
                c = result["cells"].get((label, ep, eo, 0.0))
                if c is not None:
                    ax.axhline(c[0] / c[2], color="0.3", linewidth=1, label=f"oracle {na}")
                    ax.axhline(c[1] / c[2], color="0.3", linewidth=1, linestyle="--",
                               label=f"oracle {nb}")
                continue
            pts = [x for x in _row_cells(result, label, ep, eo) if x is not None]
            if not pts:
                continue
            x = [p[0] for p in pts]
            line, = ax.plot(x, [c[0] / c[2] for _, c in pts], marker="o", label=f"{label} {na}")
            ax.plot(x, [c[1] / c[2] for _, c in pts], marker="x", linestyle="--",
                    color=line.get_color(), label=f"{label} {nb}")
    finish_panels(fig, axes, levels, "success rate", path)
