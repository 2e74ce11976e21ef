"""Experiments: the evaluation grid (the paper's Table I), the tracking experiment (its Fig. 4),
the reconstruction figure (its Figs. 1 and 5) and the speed benchmarks, as importable library code.

The command lines in ``scripts/`` are thin front ends over :mod:`experiments.cli`; everything
they run lives here, documented and tested:

* :mod:`experiments.grid`: :class:`~experiments.grid.Grid`, the evaluation grid config (trackers x
  end-effector noise x keypoint noise x trials), loaded from ``configs/experiments/*.yaml``.
* :mod:`experiments.runner`: one episode (:func:`~experiments.runner.run_task`), the per-process
  environment/policy cache, and the serial, process-pool and Ray backends.
* :mod:`experiments.store`: :class:`~experiments.store.EpisodeStore`, the resumable, append-only
  ``episodes.jsonl`` of a grid run.
* the tables' statistics (Wilson score interval, McNemar's exact test) are
  :mod:`regrasp_env.stats`, which the trainer's fresh check (:mod:`policies.training`) uses too.
* :mod:`experiments.report`: per-cell summaries, the Table I markdown, CSV and plot.
* :mod:`experiments.metrics`: tracking errors in display units (mm, deg), the one key scheme
  shared by the grid's records and the tracking experiment's tables.
* :mod:`experiments.tracking`: the tracking experiment (recorded perception replayed to every
  tracker, error summaries, slip re-acquisition).
* :mod:`experiments.reconstruction`: the reconstruction figure.
* :mod:`experiments.benchmark`: environment speed figures.
* :mod:`experiments.tolerance`: the tolerance curve (success against a fixed estimate error).

Units follow the paper's tables at this edge: noise in px, mm and deg, the needle radius in mm;
everything handed to the environment is converted to SI (m, rad) in one place per module.
"""
