"""Accuracy of the needle-keypoint detector on held-out frames.

Usage: ``python scripts/eval_detector.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.eval_detector` and the work is done by the packages.
"""

import sys

from experiments.cli.eval_detector import main

if __name__ == "__main__":
    sys.exit(main())
