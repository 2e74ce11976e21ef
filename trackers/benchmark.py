"""Per-frame update time of each tracker on synthetic data (not a test).

``benchmark_trackers`` runs every tracker of :data:`trackers.TRACKER_CONFIGS` (the methods and the
named configurations, e.g. ``cpfrp_tuned``) over the same synthetic sequence
(:func:`trackers.synthetic.make_sequence`, 2 px keypoint noise, 1 mm / 5 deg EE noise) and returns
the median wall time of ``update`` per frame in milliseconds. ``reset`` (which for cHFrj includes
the one-off, cached pre-collection, and for ``cpfrp_tuned`` its oversampled initialisation) is
not timed.

Timings on a shared machine move by 2-5x with the load, so compare figures from one run: the
trackers take turns in blocks of frames, so that a change of speed during the run affects all of
them alike, and :func:`timing_table` reports each tracker's time as a ratio to the others'.

* ``numpy=True`` also times every tracker with the compiled kernels switched off
  (:mod:`trackers.kernels`: the numpy code, i.e. the implementation before the kernels), under the
  name ``<name>/numpy``, in the same blocks;
* ``extra`` adds callables timed in the same blocks, e.g. another implementation to compare
  with: ``extra={"reference_pf": step}`` where ``step(measurement)`` runs one frame of it;
* ``clock="cpu"`` measures the CPU time of the calling thread (``time.thread_time``) instead of
  wall time: on a machine shared with other work it leaves out the time the process waits for a
  core, so it approaches the idle machine's figure (wall time includes the waiting).

::

    python -m trackers.benchmark            # or: from trackers.benchmark import benchmark_trackers
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping

import numpy as np

from regrasp_env.noise import NoiseModel
from regrasp_env.perception import Measurement
from trackers import TRACKER_CONFIGS, kernels, make_tracker
from trackers.synthetic import make_sequence


def benchmark_trackers(n_frames: int = 100, n_particles: int = 2000, seed: int = 0,
                       names: tuple[str, ...] = TRACKER_CONFIGS, block: int = 10,
                       numpy: bool = False,
                       extra: Mapping[str, Callable[[Measurement], object]] | None = None,
                       clock: str = "wall") -> dict[str, float]:
    """Median ``update`` time (ms per frame) per tracker name (module docstring).

    The trackers take turns in blocks of ``block`` frames (each runs the block's frames
    back to back, with warm caches), so that a change of machine speed during the run (a busy
    neighbour, frequency scaling) affects all of them alike and their ratios stay meaningful.
    """
    if clock not in ("wall", "cpu"):
        raise ValueError(f"clock must be 'wall' or 'cpu', got {clock!r}")
    now = time.perf_counter if clock == "wall" else time.thread_time
    seq = make_sequence(np.random.default_rng(seed), n_steps=n_frames + 1,
                        noise=NoiseModel(2.0, 1.0e-3, math.radians(5.0)))
    frames = seq.measurements[1:]
    runs: dict[str, tuple[Callable[[Measurement], object], bool]] = {}
    variants = (True, False) if numpy and kernels.AVAILABLE else (kernels.ENABLED,)
    for compiled in variants:
        for name in names:
            old = kernels.use_numba(compiled)
            try:
                tracker = make_tracker(name, n_particles=n_particles)
                tracker.reset(seq.measurements[0], np.random.default_rng(seed + 1))
                tracker.update(frames[0])  # warm (compilation, caches)
            finally:
                kernels.use_numba(old)
            label = name if compiled or len(variants) == 1 else f"{name}/numpy"
            runs[label] = (tracker.update, compiled)
    for label, step in (extra or {}).items():
        step(frames[0])
        runs[label] = (step, kernels.ENABLED)
    times: dict[str, list[float]] = {label: [] for label in runs}
    for start in range(0, len(frames), block):
        for label, (step, compiled) in runs.items():
            old = kernels.use_numba(compiled)
            try:
                for m in frames[start:start + block]:
                    t0 = now()
                    step(m)
                    times[label].append(now() - t0)
            finally:
                kernels.use_numba(old)
    return {label: 1e3 * float(np.median(t)) for label, t in times.items()}


def timing_table(ms: Mapping[str, float], baseline: str | None = None) -> str:
    """A markdown table of ``ms`` (from :func:`benchmark_trackers`) with each entry's ratio to
    ``baseline`` (default: ``reference_pf`` if timed, else ``pf``) and, for ``<name>/numpy``
    entries, the speed-up of the compiled kernels."""
    if baseline is None:
        baseline = "reference_pf" if "reference_pf" in ms else ("pf" if "pf" in ms else None)
    lines = ["| tracker | ms/frame | x " + (baseline or "-") + " | kernel speed-up |",
             "|---|---|---|---|"]
    for name, t in ms.items():
        if name.endswith("/numpy"):
            continue
        ratio = f"{t / ms[baseline]:.3f}" if baseline else "-"
        slow = ms.get(f"{name}/numpy")
        speedup = f"{slow / t:.1f}x" if slow else "-"
        lines.append(f"| {name} | {t:.3f} | {ratio} | {speedup} |")
    for name, t in ms.items():
        if name.endswith("/numpy"):
            ratio = f"{t / ms[baseline]:.3f}" if baseline else "-"
            lines.append(f"| {name} | {t:.3f} | {ratio} | 1.0x |")
    return "\n".join(lines)


def main() -> None:
    results = benchmark_trackers(numpy=True)
    print("median of 100 updates per stereo frame, 2000 particles; "
          f"compiled kernels {'on' if kernels.ENABLED else 'off'}")
    print(timing_table(results))


if __name__ == "__main__":
    main()
