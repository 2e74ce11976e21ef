"""Where a grid's episodes failed: the failure reasons of each row by the policy's phase.

``table.md`` counts the failure reasons of each row (:mod:`experiments.report`); this report says
where in the policy's procedure each failure happened and what the retries did, from the
episode records' ``policy_phase`` and ``failed_clamps`` (written by
:func:`experiments.runner.run_task` for the planner-based policies):

* per end-effector noise level and tracker (and the oracle row), the successes and how many of
  them came on a retry (after the verification rejected at least one clamp);
* per failure reason, its count and the phases the episodes ended in (``insert 30, approach 8``:
  30 collided while PSM2 slid onto the goal point, ...), with how many of them were on a retry;
* the collisions that were tool against tool (``failure_detail``) rather than a finger in the
  wire;
* the tracker's error at the grasp (``error_at_grasp``: the needle relative to PSM1 when PSM2
  first holds it, else at the episode's end), median position and rotation error of the
  successes and of each failure reason: whether the failures of a row are the estimate's.

Records without the fields (runs of older versions, policies without a status) count as phase
``unrecorded``. :func:`failure_report` returns the markdown, :func:`write_failures` writes it as a
grid run's ``failures.md``.
"""

from __future__ import annotations

import collections
import pathlib
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from experiments.grid import ORACLE_LABEL, Grid, TaskKey, tracker_label
from experiments.report import record_scenes, scenes_line, title_details
from regrasp_env.task import FAILURE_REASONS

UNRECORDED = "unrecorded"
"""The phase of a record that does not carry ``policy_phase``."""
TOOL_CONTACT = "the tools touch"
"""``failure_detail`` of a tool-tool collision (:class:`regrasp_env.env.NeedleRegraspEnv`)."""


def _retried(rec: Mapping[str, Any]) -> bool:
    return int(rec.get("failed_clamps", 0) or 0) > 0


def _phases(recs: Iterable[Mapping[str, Any]]) -> str:
    """``"insert 30, approach 8"``: the phases the records ended in, most frequent first (ties
    by name), with how many were on a retry."""
    recs = list(recs)
    counts = collections.Counter(str(r.get("policy_phase", UNRECORDED)) for r in recs)
    text = ", ".join(f"{p} {k}" for p, k in sorted(counts.items(), key=lambda x: (-x[1], x[0])))
    retried = sum(_retried(r) for r in recs)
    return text + (f"; {retried} on a retry" if retried else "")


def row_summary(recs: list[Mapping[str, Any]]) -> dict[str, Any]:
    """The counts of one tracker's row: ``n``, ``successes``, ``retry_successes``, ``reasons``
    ``{reason: [records]}`` and ``tool_contacts``."""
    reasons: dict[str, list[Mapping[str, Any]]] = collections.defaultdict(list)
    for r in recs:
        if not r["success"]:
            reasons[str(r.get("failure_reason") or "timeout")].append(r)
    return {
        "n": len(recs),
        "successes": sum(bool(r["success"]) for r in recs),
        "retry_successes": sum(bool(r["success"]) and _retried(r) for r in recs),
        "reasons": dict(reasons),
        "tool_contacts": sum(r.get("failure_detail") == TOOL_CONTACT for r in recs
                             if not r["success"]),
    }


def error_summary(recs: Iterable[Mapping[str, Any]]) -> str:
    """``"success 0.8 mm / 9 deg (40), collision 2.1 mm / 31 deg (5)"``: the median tracking
    error at the grasp (needle relative to PSM1) of the successes and of each failure reason
    (most frequent first), with how many episodes; ``""`` when no record has the error."""
    groups: dict[str, list[Mapping[str, Any]]] = collections.defaultdict(list)
    for r in recs:
        e = r.get("error_at_grasp")
        if not e or "rel_pos_mm" not in e or "rel_rot_deg" not in e:
            continue
        groups["success" if r["success"] else str(r.get("failure_reason") or "timeout")].append(e)
    order = sorted(groups, key=lambda g: (g != "success", -len(groups[g]), g))
    return ", ".join(
        f"{g} {float(np.median([e['rel_pos_mm'] for e in groups[g]])):.1f} mm / "
        f"{float(np.median([e['rel_rot_deg'] for e in groups[g]])):.0f} deg ({len(groups[g])})"
        for g in order)


def failure_report(grid: Grid, records: Mapping[TaskKey, Mapping[str, Any]]) -> str:
    """The markdown report (see the module docstring), titled like the grid's ``table.md`` and
    ending with the same scene stamp.

    :param grid: the grid the records belong to.
    :param records: finished episodes keyed by :func:`experiments.grid.task_key`.
    """
    labels = [tracker_label(t) for t in grid.trackers]
    rows: dict[tuple[str, float, float], list[Mapping[str, Any]]] = collections.defaultdict(list)
    for k, r in records.items():
        rows[(k[0], float(k[1]), float(k[2]))].append(r)
    if grid.oracle_row and ORACLE_LABEL not in labels:
        labels = labels + [ORACLE_LABEL]
    lines = [f"# Where the episodes failed: {grid.name} ({title_details(grid)})", "",
             "Per row, each tracker's successes (and how many came on a retry, after the "
             "policy's verification rejected a clamp), then each failure reason with the phases "
             "of the policy the failed episodes ended in (`policies/scripted.py`: settle, "
             "approach_far, approach, insert = sliding onto the goal point, close, verify, "
             "release, reopen, back_off, hold = after the last attempt).", ""]
    reasons = list(FAILURE_REASONS)
    for ep, eo in grid.ee_noise:
        lines += [f"**sigma_ep = {ep:g} mm, sigma_eo = {eo:g} deg**", "",
                  "| tracker | successes | " + " | ".join(reasons) + " |",
                  "|---|---|" + "---|" * len(reasons)]
        tools, errors = [], []
        for label in labels:
            recs = rows.get((label, float(ep), float(eo)), [])
            if not recs:
                continue
            s = row_summary(recs)
            succ = f"{s['successes']}/{s['n']}"
            if s["retry_successes"]:
                succ += f" ({s['retry_successes']} on a retry)"
            cells = []
            for reason in reasons:
                failed = s["reasons"].get(reason, [])
                cells.append(f"{len(failed)}: {_phases(failed)}" if failed else "0")
            lines.append(f"| {label} | {succ} | " + " | ".join(cells) + " |")
            if s["tool_contacts"]:
                tools.append(f"{label} {s['tool_contacts']}")
            err = error_summary(recs) if label != ORACLE_LABEL else ""
            if err:
                errors.append(f"{label}: {err}")
        lines.append("")
        lines.append("Collisions of tool against tool (the rest: a finger in the wire): "
                     + (", ".join(tools) if tools else "none") + ".")
        lines.append("")
        if errors:
            lines.append("The tracker's error at the grasp (the needle relative to PSM1 when PSM2 "
                         "first holds it, else at the episode's end; median position / rotation "
                         "error, episodes): " + "; ".join(errors) + ".")
            lines.append("")
    scenes = record_scenes(records)
    if scenes:
        lines += [scenes_line(scenes, grid.needle_radius_mm), ""]
    return "\n".join(lines)


def write_failures(out: pathlib.Path, grid: Grid,
                   records: Mapping[TaskKey, Mapping[str, Any]]) -> None:
    """Write :func:`failure_report` as ``out / "failures.md"``."""
    (pathlib.Path(out) / "failures.md").write_text(failure_report(grid, records),
                                                   encoding="utf-8")
