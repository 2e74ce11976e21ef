"""Tolerance curve: success rate of a policy on the oracle's estimate with a fixed error.

Usage: ``python scripts/tolerance.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.tolerance` and the work is done by :mod:`experiments.tolerance`.
"""

import sys

try:
    from experiments.cli.tolerance import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
