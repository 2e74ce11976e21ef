"""Train the learned regrasp policy (behaviour cloning of the planner, then a TD3 residual).

Usage: ``python scripts/train.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.train` and the work is done by the packages.
"""

import sys

try:
    from experiments.cli.train import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
