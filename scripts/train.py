"""Train the learned regrasp policy (behaviour cloning of the planner, then a TD3 residual).

Usage: ``python scripts/train.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.train` and the work is done by the packages.
"""

import sys

from experiments.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
