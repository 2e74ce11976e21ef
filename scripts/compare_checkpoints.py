"""Paired evaluation of learned-policy checkpoints on the same fresh episodes.

Usage: ``python scripts/compare_checkpoints.py --help``. This is a front end only: the command
line is :mod:`experiments.cli.compare_checkpoints` and the work is done by the packages.
"""

import sys

try:
    from experiments.cli.compare_checkpoints import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
