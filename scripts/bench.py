"""Benchmarks of the environment and the trackers. Prints figures; asserts nothing.

Usage: ``python scripts/bench.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.bench` and the work is done by the package :mod:`experiments`.
"""

import sys

try:
    from experiments.cli.bench import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
