"""Paired evaluation of learned-policy checkpoints on the same fresh episodes.

Usage: ``python scripts/compare_checkpoints.py --help``. This is a front end only: the command
line is :mod:`experiments.cli.compare_checkpoints` and the work is done by the packages.
"""

import sys

from experiments.cli.compare_checkpoints import main

if __name__ == "__main__":
    sys.exit(main())
