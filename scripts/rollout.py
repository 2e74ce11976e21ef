"""Rollout video: one episode of a policy, rendered with the tracker's estimate and its error.

Usage: ``python scripts/rollout.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.rollout` and the work is done by :mod:`experiments.rollout`.
"""

import sys

try:
    from experiments.cli.rollout import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
