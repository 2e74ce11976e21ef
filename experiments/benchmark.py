"""Speed figures of the environment (and the trackers, and optionally the full evaluation grid).

* :func:`bench_reset`: median ``reset`` time (ms).
* :func:`bench_steps`: ``step`` throughput under uniformly random actions (steps/s), of ``step``
  alone (resets excluded) and including the resets.
* :func:`bench_tool_collisions`: the cost of judging tool-tool collisions (PyBullet closest
  points between the two arms' collision shapes): ``reset`` and ``step`` times with the check on
  and off, on the same seeds, under the scripted planner (whose episodes bring the tools
  together, so the check's broad phase does not skip it), and the PyBullet queries per step.
* :func:`bench_render`: median time of one ``env.render()`` (ms; the stereo pair, PyBullet's CPU
  renderer, no overlay); :func:`bench_rendered_steps`: steps/s with ``keypoints="rendered"`` (two
  rendered images with segmentation per step; tracker None), PSM1's jaw kept closed.
* :func:`bench_detector`: median time (ms) of the committed keypoint detector on one rendered
  stereo pair (``regrasp_env.detector``, batch 2, after the first calls);
  :func:`bench_detector_steps`: steps/s with ``keypoints="detector"`` (a stereo render and the
  detector per step; tracker None), PSM1's jaw kept closed.
* :func:`bench_policies`: the scripted planner's and the learned policy's time per ``act`` call
  (ms, the environment's step excluded) in the hardest cell of the paper grid (cPFrp, 2 mm /
  10 deg EE noise, 3 px), where they plan most: the planning's share of an evaluation.
* :func:`bench_full_grid`: wall time (s) of the paper grid with two worker processes.
* :func:`bench_trackers`: the median ``update`` time per stereo frame of every tracker and named
  configuration at 2000 particles (:func:`trackers.benchmark.benchmark_trackers`, interleaved in
  blocks so that ratios from one run hold under a changing load), their ratios to PF's, with the
  compiled kernels off too on request (``<name>/numpy``), and another implementation timed in the
  same blocks (``reference_pf``: ``--reference MODULE:FUNC``, where ``FUNC()`` returns a callable
  that runs one frame given a :class:`regrasp_env.perception.Measurement`; the module is yours,
  on ``PYTHONPATH``), with the ratios also to it; wall time, or the thread's CPU time (closer to an
  idle machine's figure when the machine is shared).
* :func:`run_benchmarks`: all of them as one mapping (what ``scripts/bench.py`` prints), with the
  machine's load average before and after the tracker timings.

Figures only: nothing is asserted. Run on an otherwise idle machine.
"""

from __future__ import annotations

import platform
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from regrasp_env import actions as act


def _make(tracker: str | None = None, **kwargs: Any) -> Any:
    import gymnasium as gym

    import regrasp_env  # noqa: F401  (registers the environment)

    return gym.make("NeedleRegrasp-v0", tracker=tracker, **kwargs)


def bench_reset(tracker: str | None, n: int) -> float:
    """Median ``reset`` time (ms) over ``n`` seeds after a first reset.

    :param tracker: the environment's tracker (``None``, ``"oracle"``, a name).
    :param n: number of timed resets.
    """
    env = _make(tracker)
    env.reset(seed=0)
    times = []
    for seed in range(1, n + 1):
        t0 = time.perf_counter()
        env.reset(seed=seed)
        times.append(time.perf_counter() - t0)
    env.close()
    return 1e3 * statistics.median(times)


def bench_steps(tracker: str | None, n: int, keep_psm1_closed: bool = False,
                **env_kwargs: Any) -> tuple[float, float]:
    """Steps/s of ``step`` alone and including resets, under uniformly random actions.

    :param tracker: the environment's tracker.
    :param n: number of steps.
    :param keep_psm1_closed: hold PSM1's jaw closed (the needle stays held, episodes run long).
    :param env_kwargs: further arguments of the environment.
    """
    env = _make(tracker, **env_kwargs)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (n, act.ACTION_SIZE)).astype(np.float32)
    if keep_psm1_closed:
        actions[:, act.jaw(act.PSM1)] = act.CLOSE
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


def bench_tool_collisions(episodes: int) -> dict[str, float]:
    """Reset and step times (ms) with ``tool_collisions`` on and off, the scripted planner
    acting with the oracle on the same seeds (planner time excluded), and PyBullet queries per
    step with the check on.

    :param episodes: episodes per setting (seeds ``0 .. episodes - 1``).
    """
    from policies import load_policy

    out: dict[str, float] = {}
    for on in (True, False):
        env = _make("oracle", tool_collisions=on)
        policy = load_policy("scripted", env)
        tools = env.unwrapped.tools
        resets, step_s, n, queries = [], 0.0, 0, 0
        for seed in range(episodes):
            t0 = time.perf_counter()
            obs, _ = env.reset(seed=seed)
            resets.append(time.perf_counter() - t0)
            policy.reset()
            while True:
                a = policy.act(obs)
                q0, t0 = tools.queries, time.perf_counter()
                obs, _, term, trunc, _ = env.step(a)
                step_s += time.perf_counter() - t0
                queries += tools.queries - q0
                n += 1
                if term or trunc:
                    break
        key = "on" if on else "off"
        out[f"reset_ms_{key}"] = 1e3 * statistics.median(resets)
        out[f"step_ms_{key}"] = 1e3 * step_s / n
        if on:
            out["queries_per_step"] = queries / n
        env.close()
    out["step_ms_cost"] = out["step_ms_on"] - out["step_ms_off"]
    out["reset_ms_cost"] = out["reset_ms_on"] - out["reset_ms_off"]
    return out


def bench_render(n: int) -> float:
    """Median time (ms) of one ``env.render()``, a new frame each time.

    :param n: number of timed renders.
    """
    env = _make(render_mode="rgb_array")
    env.reset(seed=0)
    env.render()  # builds the PyBullet scene
    a = act.make()  # nothing moves: PSM1 holds, PSM2 open
    times = []
    for _ in range(n):
        env.step(a)  # a new frame each time: render() must not reuse images
        t0 = time.perf_counter()
        env.render()
        times.append(time.perf_counter() - t0)
    env.close()
    return 1e3 * statistics.median(times)


def bench_rendered_steps(n: int) -> float:
    """Steps/s with rendered keypoints (no tracker, PSM1's jaw closed).

    :param n: number of steps.
    """
    return bench_steps(None, n, True, keypoints="rendered")[0]


def bench_detector(n: int) -> float:
    """Median time (ms) of ``Detector.detect`` on a rendered stereo pair (a new frame each
    time; the first calls, which trace the network, are not timed).

    :param n: number of timed detections.
    """
    from regrasp_env.detector import load_detector

    detector = load_detector()
    env = _make(render_mode="rgb_array")
    env.reset(seed=0)
    a = act.make()
    pairs = []
    for _ in range(min(n, 10)):
        env.step(a)
        img = env.render()
        pairs.append(np.stack(np.split(img, 2, axis=1)))
    env.close()
    for pair in pairs[:3]:
        detector.detect(pair)
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        detector.detect(pairs[i % len(pairs)])
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def bench_detector_steps(n: int) -> float:
    """Steps/s with detector keypoints (no tracker, PSM1's jaw closed).

    :param n: number of steps.
    """
    return bench_steps(None, n, True, keypoints="detector")[0]


POLICY_CELL = ("cpfrp", 2.0, 3.0)
"""The cell of :func:`bench_policies` in the paper grid (tracker, sigma_ep in mm, sigma_n in px):
the one with the most re-planning."""


def bench_policies(episodes: int) -> dict[str, float]:
    """Time per ``act`` call (ms) of the scripted planner and of the learned policy (which runs
    the planner and its network; only the planner when the network's residual is constant,
    :func:`policies.learned.constant_residual`), over the same ``episodes`` seeds of
    :data:`POLICY_CELL`, and the steps timed.

    :param episodes: episodes per policy (seeds ``0 .. episodes - 1``).
    """
    import gymnasium as gym

    import regrasp_env  # noqa: F401  (registers the environment)
    from experiments.grid import load_grid
    from experiments.runner import env_kwargs
    from policies import load_policy

    task = next(t for t in load_grid("paper").tasks()
                if (t["tracker"], t["ee_pos_noise_mm"], t["keypoint_noise_px"]) == POLICY_CELL)
    out: dict[str, float] = {}
    for name in ("scripted", "learned"):
        env = gym.make("NeedleRegrasp-v0", **env_kwargs(task))   # the evaluation's own
        policy = load_policy(name, env)
        act_s, n = 0.0, 0
        for seed in range(episodes):
            obs, _ = env.reset(seed=seed)
            policy.reset()
            while True:
                t0 = time.perf_counter()
                a = policy.act(obs)
                act_s += time.perf_counter() - t0
                obs, _, term, trunc, _ = env.step(a)
                n += 1
                if term or trunc:
                    break
        out[f"policy_ms_{name}"] = 1e3 * act_s / n
        out[f"policy_steps_{name}"] = float(n)
        env.close()
    return out


def bench_full_grid(policy: str | None) -> float:
    """Wall time (s) of ``scripts/evaluate.py --grid paper --jobs 2`` into a fresh directory.

    :param policy: the policy (``None``: the grid's own).
    """
    with tempfile.TemporaryDirectory(prefix="regrasp_grid_") as tmp:
        cmd = [sys.executable, "-m", "experiments.cli.evaluate", "--grid", "paper", "--out", tmp,
               "--jobs", "2", "--no-progress"]
        if policy:
            cmd += ["--policy", policy]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - t0


def load_average() -> list[float]:
    """The machine's 1, 5 and 15 minute load averages (empty where the platform has none)."""
    import os

    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover - not on every platform
        return []


def bench_trackers(tracker_frames: int = 200, numpy: bool = False, reference: str | None = None,
                   clock: str = "wall") -> dict[str, Any]:
    """Tracker timings (see the module docstring): ``tracker_ms``, ``tracker_ratio_to_pf``,
    ``tracker_ratio_to_reference`` (with ``reference``), ``tracker_table`` (markdown).

    :param tracker_frames: frames per tracker timing.
    :param numpy: also time every tracker with the compiled kernels off.
    :param reference: ``"MODULE:FUNC"`` of another implementation to time alongside.
    :param clock: ``"wall"`` or ``"cpu"`` (the thread's CPU time).
    """
    from trackers.benchmark import benchmark_trackers, timing_table

    extra = {}
    if reference:
        import importlib

        module, _, func = reference.partition(":")
        extra["reference_pf"] = getattr(importlib.import_module(module), func or "make_step")()
    ms = benchmark_trackers(n_frames=tracker_frames, numpy=numpy, extra=extra, clock=clock)
    out: dict[str, Any] = {"tracker_clock": clock, "tracker_ms": ms,
                           "tracker_ratio_to_pf": {k: v / ms["pf"] for k, v in ms.items()}}
    if "reference_pf" in ms:
        out["tracker_ratio_to_reference"] = {k: v / ms["reference_pf"] for k, v in ms.items()}
    out["tracker_table"] = timing_table(ms)
    return out


def run_benchmarks(steps: int = 5000, resets: int = 200, tracker_frames: int = 200,
                   renders: int | None = None, rendered_steps: int | None = None,
                   full_grid: bool = False, grid_policy: str | None = None,
                   trackers_only: bool = False, tracker_numpy: bool = False,
                   reference: str | None = None, tracker_clock: str = "wall",
                   detector_frames: int | None = None, policy_episodes: int | None = None,
                   policies_only: bool = False) -> dict[str, Any]:
    """Every figure of the module docstring, keyed by name (plus the machine).

    :param steps: steps per throughput figure.
    :param resets: resets for the reset figure.
    :param tracker_frames: frames per tracker timing
        (:func:`trackers.benchmark.benchmark_trackers`).
    :param renders: ``render()`` calls (default: ``steps / 50``, at least 10).
    :param rendered_steps: steps with rendered keypoints (default: ``steps / 10``, at least 20).
    :param detector_frames: detections for ``detector_ms`` (default: ``steps / 50``, at least
        10); steps with detector keypoints: as ``rendered_steps``.
    :param full_grid: also time the full paper grid (minutes).
    :param grid_policy: the policy of the full grid (``None``: the grid's own).
    :param trackers_only: only the tracker timings.
    :param policy_episodes: episodes per policy for :func:`bench_policies` (default: ``steps /
        500``, at least 5).
    :param policies_only: only the policy figures (and the full grid with ``full_grid``).
    :param tracker_numpy, reference, tracker_clock: see :func:`bench_trackers`.
    """
    out: dict[str, Any] = {"machine": {"python": platform.python_version(),
                                       "platform": platform.platform(),
                                       "load_average": load_average()}}

    def trackers() -> None:
        out.update(bench_trackers(tracker_frames, tracker_numpy, reference, tracker_clock))
        out["load_average_after_trackers"] = load_average()

    if trackers_only:
        trackers()
        return out
    n_policy = policy_episodes if policy_episodes is not None else max(5, steps // 500)
    if policies_only:
        out.update(bench_policies(n_policy))
        if full_grid:
            out["eval_full_grid_s"] = bench_full_grid(grid_policy)
        return out
    out["env_reset_ms"] = bench_reset(None, resets)
    out["env_steps_per_s"], out["env_steps_per_s_with_resets"] = bench_steps(None, steps)
    out["env_steps_per_s_oracle"], _ = bench_steps("oracle", steps)
    out["env_steps_per_s_oracle_psm1_closed"], _ = bench_steps("oracle", steps, True)
    n_render = renders if renders is not None else max(10, steps // 50)
    n_rendered = rendered_steps if rendered_steps is not None else max(20, steps // 10)
    out["render_ms"] = bench_render(n_render)
    out["env_steps_per_s_rendered"] = bench_rendered_steps(n_rendered)
    n_detect = detector_frames if detector_frames is not None else max(10, steps // 50)
    out["detector_ms"] = bench_detector(n_detect)
    out["env_steps_per_s_detector"] = bench_detector_steps(n_rendered)
    trackers()
    out["env_steps_per_s_cpfrp"], _ = bench_steps("cpfrp", max(200, steps // 10), True)
    out["tool_collisions"] = bench_tool_collisions(max(5, steps // 250))
    out.update(bench_policies(n_policy))
    if full_grid:
        out["eval_full_grid_s"] = bench_full_grid(grid_policy)
    return out
