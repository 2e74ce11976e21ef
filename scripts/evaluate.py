"""Evaluate regrasping with a needle tracker in the loop: one cell, or the paper's Table I grid.

Usage: ``python scripts/evaluate.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.evaluate` and the work is done by the package :mod:`experiments`.
"""

import sys

try:
    from experiments.cli.evaluate import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
