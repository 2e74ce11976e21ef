"""Per-frame update time of each tracker on synthetic data (not a test).

``benchmark_trackers`` runs every tracker of :data:`trackers.TRACKERS` over the same synthetic
sequence (:func:`trackers.synthetic.make_sequence`, 2 px keypoint noise, 1 mm / 5 deg EE noise)
and returns the median wall time of ``update`` per frame in milliseconds. ``reset`` (which for
cHFrj includes the one-off, cached pre-collection) is not timed. Run it on an otherwise idle
machine::

    python -m trackers.benchmark            # or: python -c "from trackers.benchmark import *; ..."
"""

from __future__ import annotations

import math
import time

import numpy as np

from regrasp_env.noise import NoiseModel
from trackers import TRACKERS, make_tracker
from trackers.synthetic import make_sequence


def benchmark_trackers(n_frames: int = 100, n_particles: int = 2000, seed: int = 0,
                       names: tuple[str, ...] = TRACKERS, block: int = 10) -> dict[str, float]:
    """Median ``update`` time (ms per frame) per tracker name.

    The trackers take turns in blocks of ``block`` frames (each runs the block's frames
    back to back, with warm caches), so that a change of machine speed during the run (a busy
    neighbour, frequency scaling) affects all of them alike and their ratios stay meaningful.
    """
    seq = make_sequence(np.random.default_rng(seed), n_steps=n_frames + 1,
                        noise=NoiseModel(2.0, 1.0e-3, math.radians(5.0)))
    trackers = {name: make_tracker(name, n_particles=n_particles) for name in names}
    for tracker in trackers.values():
        tracker.reset(seq.measurements[0], np.random.default_rng(seed + 1))
    times: dict[str, list[float]] = {name: [] for name in names}
    frames = seq.measurements[1:]
    for start in range(0, len(frames), block):
        for name, tracker in trackers.items():
            for m in frames[start:start + block]:
                t0 = time.perf_counter()
                tracker.update(m)
                times[name].append(time.perf_counter() - t0)
    return {name: 1e3 * float(np.median(t)) for name, t in times.items()}


def main() -> None:
    results = benchmark_trackers()
    print(f"{'tracker':8s} {'ms/frame':>9s}  (median of 100 updates, 2000 particles)")
    for name, ms in results.items():
        print(f"{name:8s} {ms:9.3f}")


if __name__ == "__main__":
    main()
