"""Experiments: the evaluation grid (the paper's Table I), the tracking experiment (its Fig. 4),
the reconstruction figure (its Figs. 1 and 5) and the speed benchmarks, as importable library code.

Everything the command lines in ``scripts/`` run is to live here, documented and tested (the move
out of ``scripts/`` is under way):

* :mod:`experiments.grid`: :class:`~experiments.grid.Grid`, the evaluation grid config (trackers x
  end-effector noise x keypoint noise x trials), loaded from ``configs/experiments/*.yaml``.
* :mod:`experiments.stats`: Wilson score interval, McNemar's exact test.
* :mod:`experiments.metrics`: tracking errors in display units (mm, deg), the one key scheme
  shared by the grid's records and the tracking experiment's tables.

Units follow the paper's tables at this edge: noise in px, mm and deg, the needle radius in mm;
everything handed to the environment is converted to SI (m, rad) in one place per module.
"""
