"""Tracking experiment: the paper's Fig. 4 in NeedleRegrasp-v0.

Usage: ``python scripts/track.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.track` and the work is done by the package :mod:`experiments`.
"""

import sys

try:
    from experiments.cli.track import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
