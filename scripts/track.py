"""Tracking experiment: the paper's Fig. 4 in NeedleRegrasp-v0.

Usage: ``python scripts/track.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.track` and the work is done by the package :mod:`experiments`.
"""

import sys

from experiments.cli.track import main

if __name__ == "__main__":
    sys.exit(main())
