"""Evaluate regrasping with a needle tracker in the loop: one cell, or the paper's Table I grid.

Single cell (prints a summary, or one JSON object with ``--json``)::

    python scripts/evaluate.py --policy scripted --tracker oracle --episodes 200 --seed 0 --json

Grid (trackers x end-effector noise x keypoint noise x trials), resumable, into ``--out DIR``::

    python scripts/evaluate.py --quick                          # small grid, under a minute
    python scripts/evaluate.py --grid paper --out runs/paper --jobs 2
    python scripts/evaluate.py --grid paper --out runs/abl \\
        --tracker-config configs/trackers/cpfrp.yaml --tracker-config my_cpfrp_500.yaml

Trial ``i`` uses seed ``seed + i`` in every cell, so every tracker (and noise level) is run on the
same initial scenes and noise streams: comparisons are paired. ``--out DIR`` receives
``episodes.jsonl`` (one line per finished episode, appended atomically), ``grid.json`` (the grid;
a rerun with another grid is refused), ``table.md`` (Table I layout with 95 % Wilson intervals and
McNemar's exact test of the first two trackers), ``results.csv`` and ``success.png``. Rerunning
with the same ``--out`` skips finished episodes; a killed run loses only the episodes in flight;
a truncated last line (a kill mid-write) is reported and set aside, never used.
"""

from __future__ import annotations

import argparse
import collections
import csv
import dataclasses
import json
import math
import os
import pathlib
import sys
import time
from typing import Any

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "configs" / "experiments"
FAILURE_REASONS = ("missed", "collision", "dropped", "timeout", "unreachable")


# ============================================================================ statistics
def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def mcnemar_exact(a: list[bool], b: list[bool]) -> dict[str, float]:
    """McNemar's exact (binomial) test on paired outcomes; two-sided p-value."""
    from scipy.stats import binom

    n01 = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
    n10 = sum(1 for x, y in zip(a, b, strict=True) if y and not x)
    n = n01 + n10
    p = 1.0 if n == 0 else min(1.0, 2.0 * float(binom.cdf(min(n01, n10), n, 0.5)))
    return {"only_first": n01, "only_second": n10, "p_value": p}


# ============================================================================ the grid
@dataclasses.dataclass(frozen=True)
class Grid:
    """An evaluation grid. ``trackers`` are names or config paths; ``ee_noise`` pairs are
    ``(sigma_ep [mm], sigma_eo [deg])``; ``keypoint_noise_px`` are ``sigma_n`` values."""

    name: str = "paper"
    policy: str = "learned"
    trackers: tuple[str, ...] = ("pf", "cpfrp")
    ee_noise: tuple[tuple[float, float], ...] = ((0.0, 0.0), (1.0, 5.0), (2.0, 10.0))
    keypoint_noise_px: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    trials: int = 30
    seed: int = 0
    n_particles: int | None = 2000
    max_steps: int = 150
    keypoints: str = "projected"
    ee_filter: str = "none"

    @classmethod
    def from_mapping(cls, data: dict[str, Any], source: str = "grid") -> Grid:
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {unknown}; allowed: {sorted(fields)}")
        kw = dict(data)
        try:
            if "trackers" in kw:
                kw["trackers"] = tuple(str(t) for t in kw["trackers"])
            if "ee_noise" in kw:
                kw["ee_noise"] = tuple((float(p), float(o)) for p, o in kw["ee_noise"])
            if "keypoint_noise_px" in kw:
                kw["keypoint_noise_px"] = tuple(float(x) for x in kw["keypoint_noise_px"])
            for key in ("trials", "seed", "max_steps"):
                if key in kw:
                    if isinstance(kw[key], bool) or int(kw[key]) != kw[key]:
                        raise ValueError(f"{key} must be an integer")
                    kw[key] = int(kw[key])
            if kw.get("n_particles") is not None:
                kw["n_particles"] = int(kw["n_particles"])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from exc
        grid = cls(**kw)
        grid.validate(source)
        return grid

    def validate(self, source: str = "grid") -> None:
        if not self.trackers:
            raise ValueError(f"{source}: trackers must not be empty")
        if self.trials < 1:
            raise ValueError(f"{source}: trials must be >= 1, got {self.trials}")
        if self.max_steps < 1:
            raise ValueError(f"{source}: max_steps must be >= 1, got {self.max_steps}")
        if self.keypoints not in ("projected", "rendered"):
            raise ValueError(f"{source}: keypoints must be 'projected' or 'rendered', "
                             f"got {self.keypoints!r}")
        if self.ee_filter not in ("none", "kinematic"):
            raise ValueError(f"{source}: ee_filter must be 'none' or 'kinematic', "
                             f"got {self.ee_filter!r}")
        if self.n_particles is not None and self.n_particles < 1:
            raise ValueError(f"{source}: n_particles must be >= 1, got {self.n_particles}")
        for name, values in (("keypoint_noise_px", self.keypoint_noise_px),
                             ("ee_noise", [v for pair in self.ee_noise for v in pair])):
            if not values:
                raise ValueError(f"{source}: {name} must not be empty")
            for v in values:
                if not math.isfinite(v) or v < 0:
                    raise ValueError(f"{source}: {name} values must be finite and >= 0, got {v}")
        labels = [tracker_label(t) for t in self.trackers]
        if len(set(labels)) != len(labels):
            raise ValueError(f"{source}: tracker labels must be unique, got {labels}")

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["trackers"] = list(self.trackers)
        d["ee_noise"] = [list(p) for p in self.ee_noise]
        d["keypoint_noise_px"] = list(self.keypoint_noise_px)
        return d

    def tasks(self) -> list[dict[str, Any]]:
        """Every episode of the grid, in a fixed order."""
        out = []
        for tracker in self.trackers:
            for ep, eo in self.ee_noise:
                for kp in self.keypoint_noise_px:
                    for trial in range(self.trials):
                        out.append({"tracker": tracker_label(tracker), "tracker_spec": tracker,
                                    "ee_pos_noise_mm": ep, "ee_rot_noise_deg": eo,
                                    "keypoint_noise_px": kp, "trial": trial,
                                    "seed": self.seed + trial, "policy": self.policy,
                                    "n_particles": self.n_particles,
                                    "max_steps": self.max_steps,
                                    "keypoints": self.keypoints,
                                    "ee_filter": self.ee_filter})
        return out


def tracker_label(spec: str) -> str:
    """Short label of a tracker spec: a name as is, a config path by its file stem."""
    s = str(spec)
    if s.endswith((".yaml", ".yml", ".toml", ".json")):
        return pathlib.Path(s).stem
    return s.lower()


def task_key(t: dict[str, Any]) -> tuple:
    return (t["tracker"], float(t["ee_pos_noise_mm"]), float(t["ee_rot_noise_deg"]),
            float(t["keypoint_noise_px"]), int(t["trial"]))


def load_grid(name_or_path: str) -> Grid:
    import yaml

    path = pathlib.Path(name_or_path)
    if not path.suffix:
        path = EXPERIMENTS / f"{name_or_path}.yaml"
    if not path.is_file():
        avail = sorted(p.stem for p in EXPERIMENTS.glob("*.yaml"))
        raise FileNotFoundError(f"experiment config {name_or_path!r} not found (looked at {path});"
                                f" built-in grids: {avail}")
    with open(path, encoding="utf-8") as fh:
        data = yaml.safe_load(fh) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: must be a mapping of grid keys")
    return Grid.from_mapping(data, source=str(path))


# ============================================================================ one episode
_ENV_CACHE: dict[tuple, Any] = {}


def _make_env_and_policy(task: dict[str, Any]):
    import gymnasium as gym

    import regrasp_env  # noqa: F401
    from policies import load_policy

    key = (task["tracker_spec"], task["ee_pos_noise_mm"], task["ee_rot_noise_deg"],
           task["keypoint_noise_px"], task["policy"], task.get("n_particles"),
           task["max_steps"], task.get("keypoints", "projected"),
           task.get("ee_filter", "none"))
    if key not in _ENV_CACHE:
        while len(_ENV_CACHE) >= 4:
            _, (old_env, _) = _ENV_CACHE.popitem()
            old_env.close()
        spec = task["tracker_spec"]
        spec = None if str(spec).lower() == "none" else spec
        kwargs = {}
        if task.get("n_particles") and spec is not None and str(spec).lower() != "oracle":
            kwargs["tracker_overrides"] = {"n_particles": int(task["n_particles"])}
        if task.get("keypoints", "projected") != "projected":
            kwargs["keypoints"] = task["keypoints"]
        if task.get("ee_filter", "none") != "none":
            kwargs["ee_filter"] = task["ee_filter"]
        env = gym.make("NeedleRegrasp-v0", tracker=spec,
                       keypoint_noise_px=task["keypoint_noise_px"],
                       ee_pos_noise_m=task["ee_pos_noise_mm"] * 1e-3,
                       ee_rot_noise_rad=math.radians(task["ee_rot_noise_deg"]),
                       max_episode_steps=task["max_steps"], **kwargs)
        _ENV_CACHE[key] = (env, load_policy(task["policy"], env))
    return _ENV_CACHE[key]


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """Run one episode of the grid and return its record (pure function of the task)."""
    env, policy = _make_env_and_policy(task)
    obs, info = env.reset(seed=task["seed"])
    scene = {"grasp_state": [float(x) for x in info["true_grasp_state"]],
             "alpha_goal": float(info["alpha_goal"])}
    policy.reset()
    t0 = time.perf_counter()
    steps = 0
    at_grasp = None
    errors = []
    while True:
        obs, reward, term, trunc, info = env.step(policy.act(obs))
        steps += 1
        err = info.get("tracking_error")
        if err is not None:
            errors.append(err)
            if at_grasp is None and info["holds"][1]:
                at_grasp = err
        if term or trunc:
            break
    seconds = time.perf_counter() - t0
    reason = None if info["is_success"] else (info.get("failure_reason") or "timeout")
    rec = {k: task[k] for k in ("tracker", "tracker_spec", "ee_pos_noise_mm",
                                "ee_rot_noise_deg", "keypoint_noise_px", "trial", "seed",
                                "policy", "n_particles", "max_steps", "keypoints",
                                "ee_filter")}
    rec.update({"success": bool(info["is_success"]), "failure_reason": reason, "steps": steps,
                "seconds": seconds, "ms_per_step": 1e3 * seconds / steps, "scene": scene})
    if errors:
        last = at_grasp if at_grasp is not None else errors[-1]
        rec["error_at_grasp"] = {"pos_mm": 1e3 * last["pos_m"],
                                 "rot_deg": math.degrees(last["rot_rad"]),
                                 "rel_pos_mm": 1e3 * last["rel_pos_m"],
                                 "rel_rot_deg": math.degrees(last["rel_rot_rad"]),
                                 "grasped": at_grasp is not None}
        rec["mean_error"] = {"pos_mm": 1e3 * float(np.mean([e["pos_m"] for e in errors])),
                             "rel_pos_mm": 1e3 * float(np.mean([e["rel_pos_m"] for e in errors]))}
    return rec


# ============================================================================ the store
class EpisodeStore:
    """``episodes.jsonl`` in ``out``: append-only, one JSON line per episode, fsynced."""

    def __init__(self, out: pathlib.Path, grid: Grid, log=print) -> None:
        self.out = out
        self.path = out / "episodes.jsonl"
        self.grid_path = out / "grid.json"
        out.mkdir(parents=True, exist_ok=True)
        self._check_grid(grid)
        self.records: dict[tuple, dict[str, Any]] = {}
        self._load(log)

    def _check_grid(self, grid: Grid) -> None:
        spec = grid.as_dict()
        if self.grid_path.exists():
            old = json.loads(self.grid_path.read_text(encoding="utf-8"))
            if old != spec:
                diff = {k: (old.get(k), spec.get(k)) for k in sorted(set(old) | set(spec))
                        if old.get(k) != spec.get(k)}
                raise SystemExit(
                    f"error: {self.out} holds results of another grid; refusing to mix them.\n"
                    f"  differences (existing, requested): {diff}\n"
                    f"  use a new --out directory, or the same grid to resume")
        else:
            tmp = self.grid_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(spec, indent=2), encoding="utf-8")
            os.replace(tmp, self.grid_path)

    def _load(self, log) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        lines = data.split(b"\n")
        good_end = 0
        for i, raw in enumerate(lines):
            last = i == len(lines) - 1
            if last and raw == b"":
                break  # the file ends with a newline: nothing after it
            try:
                if last:
                    raise ValueError("no trailing newline (write interrupted)")
                rec = json.loads(raw)
                key = task_key(rec)
            except (ValueError, KeyError, TypeError) as exc:
                if last:
                    bad = self.path.with_suffix(".jsonl.corrupt")
                    with open(bad, "ab") as fh:
                        fh.write(raw + b"\n")
                    with open(self.path, "r+b") as fh:
                        fh.truncate(good_end)
                        fh.flush()
                        os.fsync(fh.fileno())
                    log(f"warning: the last line of {self.path} was incomplete or corrupt "
                        f"({exc}); set aside in {bad.name}; that episode will be run again")
                    break
                raise SystemExit(f"error: line {i + 1} of {self.path} is corrupt ({exc}); "
                                 f"it is not the last line, so the file was damaged: fix or "
                                 f"remove it") from exc
            if key in self.records:
                raise SystemExit(f"error: line {i + 1} of {self.path} duplicates episode {key}")
            self.records[key] = rec
            good_end += len(raw) + 1

    def append(self, rec: dict[str, Any]) -> None:
        key = task_key(rec)
        if key in self.records:
            return
        line = (json.dumps(rec, sort_keys=True) + "\n").encode()
        with open(self.path, "ab") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self.records[key] = rec


# ============================================================================ runners
def _run_serial(tasks, on_result):
    for t in tasks:
        on_result(run_task(t))


def _run_pool(tasks, on_result, jobs: int):
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # a fresh PyBullet client per worker process
    with ctx.Pool(jobs, initializer=_worker_init) as pool:
        for rec in pool.imap_unordered(run_task, tasks, chunksize=1):
            on_result(rec)


def _worker_init() -> None:
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def _run_ray(tasks, on_result, address: str | None, jobs: int):
    try:
        import ray
    except ImportError as exc:
        raise SystemExit("error: --backend ray needs Ray: pip install 'needle-regrasp[ray]'") \
            from exc
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False)
        started = True
    remote = ray.remote(num_cpus=1)(run_task)
    pending = [remote.remote(t) for t in tasks]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                on_result(ray.get(ref))
    finally:
        for ref in pending:
            ray.cancel(ref)
        if started:
            ray.shutdown()


# ============================================================================ reports
def summarize(grid: Grid, records: dict[tuple, dict[str, Any]]) -> dict[str, Any]:
    labels = [tracker_label(t) for t in grid.trackers]
    cells = {}
    for label in labels:
        for ep, eo in grid.ee_noise:
            for kp in grid.keypoint_noise_px:
                recs = [records[k] for k in records
                        if k[:4] == (label, float(ep), float(eo), float(kp))]
                k_succ = sum(r["success"] for r in recs)
                n = len(recs)
                reasons = collections.Counter(r["failure_reason"] for r in recs
                                              if not r["success"])
                errs = [r["error_at_grasp"] for r in recs if "error_at_grasp" in r]
                cells[(label, ep, eo, kp)] = {
                    "n": n, "successes": k_succ, "rate": k_succ / n if n else float("nan"),
                    "wilson95": wilson_interval(k_succ, n),
                    "reasons": {r: reasons.get(r, 0) for r in FAILURE_REASONS},
                    "rel_pos_mm": float(np.median([e["rel_pos_mm"] for e in errs]))
                    if errs else float("nan"),
                    "rel_rot_deg": float(np.median([e["rel_rot_deg"] for e in errs]))
                    if errs else float("nan"),
                    "ms_per_step": float(np.median([r["ms_per_step"] for r in recs]))
                    if recs else float("nan"),
                }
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
    return {"labels": labels, "cells": cells, "tests": tests}


def markdown_table(grid: Grid, summary: dict[str, Any]) -> str:
    labels = summary["labels"]
    kps = grid.keypoint_noise_px
    lines = [f"# Regrasp success rate: {grid.name} (policy {grid.policy}, {grid.trials} trials "
             f"per cell, paired seeds {grid.seed}..{grid.seed + grid.trials - 1})", ""]
    for ep, eo in grid.ee_noise:
        lines.append(f"**sigma_ep = {ep:g} mm, sigma_eo = {eo:g} deg**")
        lines.append("")
        lines.append("| sigma_n (px) | " + " | ".join(f"{k:g}" for k in kps) + " |")
        lines.append("|---|" + "---|" * len(kps))
        for label in labels:
            row = []
            for kp in kps:
                c = summary["cells"][(label, ep, eo, kp)]
                if c["n"] == 0:
                    row.append("-")
                else:
                    lo, hi = c["wilson95"]
                    row.append(f"{c['rate']:.2f} [{lo:.2f}, {hi:.2f}]")
            lines.append(f"| {label} | " + " | ".join(row) + " |")
        t = summary["tests"].get((ep, eo))
        if t is not None:
            lines.append("")
            lines.append(f"McNemar exact test, {labels[0]} vs {labels[1]} over the "
                         f"{t['pairs']} paired episodes of this row: only {labels[0]} "
                         f"succeeded {t['only_first']}, only {labels[1]} {t['only_second']}, "
                         f"p = {t['p_value']:.3g}")
        lines.append("")
    lines.append("Cells: success rate [95 % Wilson interval].")
    return "\n".join(lines) + "\n"


def write_csv(path: pathlib.Path, summary: dict[str, Any]) -> None:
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


def plot(path: pathlib.Path, grid: Grid, summary: dict[str, Any]) -> None:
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
                    lo.append(c["rate"] - c["wilson95"][0])
                    hi.append(c["wilson95"][1] - c["rate"])
            ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label=label)
        ax.set_title(f"EE noise {ep:g} mm, {eo:g} deg")
        ax.set_xlabel("keypoint noise sigma_n (px)")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate (95 % Wilson)")
    axes[0][-1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ============================================================================ CLI
def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Evaluate regrasping with a tracker in the loop.")
    ap.add_argument("--policy", default=None,
                    help="policy: scripted, learned or a checkpoint path (single cell: scripted)")
    ap.add_argument("--tracker", default=None,
                    help="tracker: none, oracle, a name or a config (single cell: oracle)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes / trials per cell")
    ap.add_argument("--seed", type=int, default=None, help="seed of the first trial")
    ap.add_argument("--keypoint-noise-px", type=float, default=None, help="sigma_n (px)")
    ap.add_argument("--ee-pos-noise-mm", type=float, default=None, help="sigma_ep (mm)")
    ap.add_argument("--ee-rot-noise-deg", type=float, default=None, help="sigma_eo (deg)")
    ap.add_argument("--max-steps", type=int, default=None, help="episode length (default 150)")
    ap.add_argument("--n-particles", type=int, default=None, help="particles per tracker")
    ap.add_argument("--keypoints", choices=("projected", "rendered"), default=None,
                    help="keypoints from the analytic projection (default) or rendered images")
    ap.add_argument("--ee-filter", choices=("none", "kinematic"), default=None,
                    help="EE detections raw each step (default, the paper's) or filtered "
                         "through the exact kinematics")
    ap.add_argument("--json", action="store_true", help="single cell: print one JSON object")
    ap.add_argument("--grid", default=None,
                    help="grid: a name in configs/experiments (paper, quick) or a YAML path")
    ap.add_argument("--quick", action="store_true", help="the small 'quick' grid")
    ap.add_argument("--tracker-config", action="append", default=None, metavar="PATH",
                    help="a tracker config (repeatable); replaces the grid's trackers")
    ap.add_argument("--out", default=None, help="output directory (grid mode)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1, serial)")
    ap.add_argument("--backend", choices=("local", "ray"), default="local")
    ap.add_argument("--ray-address", default=None, help="address of an existing Ray cluster")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        ap.error("--episodes must be >= 1")
    if args.jobs < 1:
        ap.error("--jobs must be >= 1")
    for name in ("keypoint_noise_px", "ee_pos_noise_mm", "ee_rot_noise_deg"):
        v = getattr(args, name)
        if v is not None and (not math.isfinite(v) or v < 0):
            ap.error(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    return args


def grid_from_args(args) -> Grid:
    single = not (args.grid or args.quick or args.out or args.tracker_config)
    if single:
        grid = Grid(name="single", policy="scripted", trackers=("oracle",),
                    ee_noise=((0.0, 0.0),), keypoint_noise_px=(0.0,), trials=200, seed=0,
                    n_particles=None)
    else:
        grid = load_grid("quick" if args.quick and not args.grid else (args.grid or "paper"))
    kw: dict[str, Any] = {}
    if args.policy is not None:
        kw["policy"] = args.policy
    if args.tracker is not None:
        kw["trackers"] = (args.tracker,)
    if args.tracker_config:
        kw["trackers"] = tuple(args.tracker_config)
    if args.episodes is not None:
        kw["trials"] = args.episodes
    if args.seed is not None:
        kw["seed"] = args.seed
    if args.keypoint_noise_px is not None:
        kw["keypoint_noise_px"] = (args.keypoint_noise_px,)
    if args.ee_pos_noise_mm is not None or args.ee_rot_noise_deg is not None:
        kw["ee_noise"] = ((args.ee_pos_noise_mm or 0.0, args.ee_rot_noise_deg or 0.0),)
    if args.max_steps is not None:
        kw["max_steps"] = args.max_steps
    if args.n_particles is not None:
        kw["n_particles"] = args.n_particles
    if args.keypoints is not None:
        kw["keypoints"] = args.keypoints
    if args.ee_filter is not None:
        kw["ee_filter"] = args.ee_filter
    grid = dataclasses.replace(grid, **kw)
    grid.validate("command line")
    return grid


def _check_setup(grid: Grid) -> None:
    """Build each distinct env/policy once in this process, so bad input fails fast."""
    for t in {(t["tracker_spec"]): t for t in grid.tasks()}.values():
        env, _ = _make_env_and_policy(t)


def main(argv=None) -> int:
    args = parse_args(argv)
    single = not (args.grid or args.quick or args.out or args.tracker_config)
    try:
        grid = grid_from_args(args)
        _check_setup(grid)
    except (ValueError, FileNotFoundError, ImportError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    def log(msg: str) -> None:
        print(msg, file=sys.stderr)

    out = pathlib.Path(args.out) if args.out else (None if single else
                                                    ROOT / "runs" / grid.name)
    store = EpisodeStore(out, grid, log=log) if out is not None else None
    records: dict[tuple, dict[str, Any]] = {} if store is None else store.records
    tasks = [t for t in grid.tasks() if task_key(t) not in records]
    if store is not None and len(records):
        log(f"resuming {out}: {len(records)} episodes done, {len(tasks)} to run")
    bar = None
    if not args.no_progress and tasks:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc="episodes", unit="ep", file=sys.stderr)
    successes = [0]

    def on_result(rec):
        if store is not None:
            store.append(rec)
        else:
            records[task_key(rec)] = rec
        successes[0] += rec["success"]
        if bar is not None:
            bar.update(1)
            bar.set_postfix(successes=successes[0])

    t0 = time.perf_counter()
    try:
        if args.backend == "ray":
            _run_ray(tasks, on_result, args.ray_address, args.jobs)
        elif args.jobs > 1 and len(tasks) > 1:
            _run_pool(tasks, on_result, args.jobs)
        else:
            _run_serial(tasks, on_result)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        log(f"interrupted: {len(records)} episodes are saved"
            + (f" in {store.path}; rerun the same command to resume" if store else ""))
        return 130
    if bar is not None:
        bar.close()
    elapsed = time.perf_counter() - t0
    summary = summarize(grid, records)
    if single:
        c = next(iter(summary["cells"].values()))
        recs = list(records.values())
        result = {
            "policy": grid.policy, "tracker": grid.trackers[0], "episodes": c["n"],
            "seed": grid.seed, "keypoint_noise_px": grid.keypoint_noise_px[0],
            "ee_pos_noise_mm": grid.ee_noise[0][0], "ee_rot_noise_deg": grid.ee_noise[0][1],
            "success_rate": c["rate"], "successes": c["successes"],
            "wilson95": list(c["wilson95"]), "failure_reasons": c["reasons"],
            "failed_seeds": sorted(r["seed"] for r in recs if not r["success"]),
            "mean_steps": float(np.mean([r["steps"] for r in recs])), "seconds": elapsed,
        }
        if args.json:
            print(json.dumps(result))
        else:
            lo, hi = c["wilson95"]
            print(f"policy {grid.policy}, tracker {grid.trackers[0]}, noise: "
                  f"{grid.keypoint_noise_px[0]:g} px, {grid.ee_noise[0][0]:g} mm, "
                  f"{grid.ee_noise[0][1]:g} deg")
            print(f"success rate {c['successes']}/{c['n']} = {c['rate']:.3f}  "
                  f"(95% Wilson interval {lo:.3f}-{hi:.3f})")
            print("failures: " + (", ".join(f"{r} {n}" for r, n in c["reasons"].items() if n)
                                  or "none"))
            print(f"mean episode length {result['mean_steps']:.1f} steps, "
                  f"{elapsed:.1f} s in all")
        return 0
    table = markdown_table(grid, summary)
    (out / "table.md").write_text(table, encoding="utf-8")
    write_csv(out / "results.csv", summary)
    plot(out / "success.png", grid, summary)
    print(table)
    print(f"{len(records)} episodes in {out} ({elapsed:.1f} s this run): episodes.jsonl, "
          f"table.md, results.csv, success.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
