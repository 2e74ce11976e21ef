"""Benchmarks of the environment (and trackers, where available). Prints figures; asserts nothing.

    python scripts/bench.py            # readable table
    python scripts/bench.py --json     # one JSON object

``env_steps_per_s`` times ``step`` alone under uniformly random actions (resets excluded; random
actions open PSM1's jaws within a few steps, so episodes are short); ``env_steps_per_s_with_resets``
includes the resets; ``env_reset_ms`` is the median reset time. ``render_ms`` is the median time of
one ``env.render()`` (the stereo pair, PyBullet's CPU renderer, no overlay) and
``env_steps_per_s_rendered`` the step rate with ``keypoints="rendered"`` (two rendered images with
segmentation per step; tracker None), PSM1's jaw kept closed.

Trackers (``tracker_ms``): the median ``update`` time per stereo frame of every tracker and named
configuration at 2000 particles (:func:`trackers.benchmark.benchmark_trackers`, interleaved in
blocks so that ratios from one run hold under a changing load), ``tracker_ratio_to_pf`` the same
divided by PF's; ``--tracker-numpy`` also times each with the compiled kernels off (the numpy
code, ``<name>/numpy``); ``--reference MODULE:FUNC`` times another implementation in the same
blocks as ``reference_pf`` (``FUNC()`` returns a callable that runs one frame given a
:class:`regrasp_env.perception.Measurement`; the module is yours, on ``PYTHONPATH``), and the
ratios are then also given to it (``tracker_ratio_to_reference``); ``--tracker-clock cpu`` times
the thread's CPU time instead of wall time (closer to an idle machine's figure when the machine is
shared). ``--trackers-only`` skips the environment figures.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import gymnasium as gym
import numpy as np

import regrasp_env  # noqa: F401  (registers the env)


def bench_reset(tracker, n: int) -> float:
    env = gym.make("NeedleRegrasp-v0", tracker=tracker)
    env.reset(seed=0)
    times = []
    for seed in range(1, n + 1):
        t0 = time.perf_counter()
        env.reset(seed=seed)
        times.append(time.perf_counter() - t0)
    env.close()
    return 1e3 * statistics.median(times)


def bench_steps(tracker, n: int, keep_psm1_closed: bool = False,
                **env_kwargs) -> tuple[float, float]:
    """Steps/s of ``step`` alone and including resets, under uniformly random actions."""
    env = gym.make("NeedleRegrasp-v0", tracker=tracker, **env_kwargs)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (n, 14)).astype(np.float32)
    if keep_psm1_closed:
        actions[:, 6] = -1.0
    env.reset(seed=0)
    step_time = 0.0
    t_all = time.perf_counter()
    for a in actions:
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        step_time += time.perf_counter() - t0
        if term or trunc:
            env.reset()
    total = time.perf_counter() - t_all
    env.close()
    return n / step_time, n / total


def bench_render(n: int) -> float:
    env = gym.make("NeedleRegrasp-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.render()  # builds the PyBullet scene
    a = np.zeros(14, dtype=np.float32)
    a[6] = -1.0
    times = []
    for _ in range(n):
        env.step(a)  # a new frame each time: render() must not reuse images
        t0 = time.perf_counter()
        env.render()
        times.append(time.perf_counter() - t0)
    env.close()
    return 1e3 * statistics.median(times)


def bench_rendered_steps(n: int) -> float:
    return bench_steps(None, n, True, keypoints="rendered")[0]


def bench_full_grid(policy: str | None) -> float:
    """Wall time (s) of ``scripts/evaluate.py --grid paper --jobs 2`` into a fresh directory."""
    import pathlib
    import subprocess
    import tempfile

    script = pathlib.Path(__file__).resolve().parent / "evaluate.py"
    with tempfile.TemporaryDirectory(prefix="regrasp_grid_") as tmp:
        cmd = [sys.executable, str(script), "--grid", "paper", "--out", tmp, "--jobs", "2",
               "--no-progress"]
        if policy:
            cmd += ["--policy", policy]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--steps", type=int, default=5000, help="steps per throughput figure")
    ap.add_argument("--resets", type=int, default=200, help="resets for the reset figure")
    ap.add_argument("--tracker-frames", type=int, default=50, help="frames per tracker timing")
    ap.add_argument("--full-grid", action="store_true",
                    help="also time the full default evaluation grid (900 episodes, --jobs 2, "
                         "minutes) as eval_full_grid_s")
    ap.add_argument("--grid-policy", default=None,
                    help="policy for --full-grid (default: the grid's own)")
    ap.add_argument("--renders", type=int, default=None,
                    help="render() calls for render_ms (default: steps / 50, at least 10)")
    ap.add_argument("--rendered-steps", type=int, default=None,
                    help="steps for env_steps_per_s_rendered (default: steps / 10, at least 20)")
    ap.add_argument("--tracker-numpy", action="store_true",
                    help="also time every tracker with the compiled kernels off")
    ap.add_argument("--reference", default=None, metavar="MODULE:FUNC",
                    help="time another tracker implementation in the same run (reference_pf)")
    ap.add_argument("--trackers-only", action="store_true", help="skip the environment figures")
    ap.add_argument("--tracker-clock", choices=("wall", "cpu"), default="wall",
                    help="tracker timings in wall time (default) or the thread's CPU time")
    args = ap.parse_args(argv)
    out: dict = {"machine": {"python": platform.python_version(), "platform": platform.platform(),
                             "load_average": list(_load_average())}}
    if args.trackers_only:
        _bench_trackers(args, out)
        _print(out, args.json)
        return 0
    out["env_reset_ms"] = bench_reset(None, args.resets)
    out["env_steps_per_s"], out["env_steps_per_s_with_resets"] = bench_steps(None, args.steps)
    out["env_steps_per_s_oracle"], _ = bench_steps("oracle", args.steps)
    out["env_steps_per_s_oracle_psm1_closed"], _ = bench_steps("oracle", args.steps, True)
    n_render = args.renders if args.renders is not None else max(10, args.steps // 50)
    n_rendered = (args.rendered_steps if args.rendered_steps is not None
                  else max(20, args.steps // 10))
    out["render_ms"] = bench_render(n_render)
    out["env_steps_per_s_rendered"] = bench_rendered_steps(n_rendered)
    try:
        import trackers.benchmark  # noqa: F401
    except ImportError:
        pass
    else:
        _bench_trackers(args, out)
        try:
            out["env_steps_per_s_cpfrp"], _ = bench_steps("cpfrp", max(200, args.steps // 10),
                                                          True)
        except Exception as exc:  # the tracker wrapper may not be installed yet
            out["env_steps_per_s_cpfrp"] = f"unavailable: {exc}"
    if args.full_grid:
        out["eval_full_grid_s"] = bench_full_grid(args.grid_policy)
    _print(out, args.json)
    return 0


def _load_average() -> tuple[float, ...]:
    import os

    try:
        return tuple(round(x, 2) for x in os.getloadavg())
    except OSError:  # pragma: no cover - not on every platform
        return ()


def _bench_trackers(args, out: dict) -> None:
    from trackers.benchmark import benchmark_trackers, timing_table

    extra = {}
    if args.reference:
        import importlib

        module, _, func = args.reference.partition(":")
        extra["reference_pf"] = getattr(importlib.import_module(module), func or "make_step")()
    ms = benchmark_trackers(n_frames=args.tracker_frames, numpy=args.tracker_numpy, extra=extra,
                            clock=args.tracker_clock)
    out["tracker_clock"] = args.tracker_clock
    out["tracker_ms"] = ms
    out["tracker_ratio_to_pf"] = {k: v / ms["pf"] for k, v in ms.items()}
    if "reference_pf" in ms:
        out["tracker_ratio_to_reference"] = {k: v / ms["reference_pf"] for k, v in ms.items()}
    out["tracker_table"] = timing_table(ms)
    out["load_average_after_trackers"] = list(_load_average())


def _print(out: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(out))
        return
    for k, v in out.items():
        if k == "tracker_table":
            print(v)
        elif isinstance(v, float):
            print(f"{k:36s} {v:10.3f}")
        else:
            print(f"{k:36s} {v}")


if __name__ == "__main__":
    sys.exit(main())
