"""The rig check: what the exact joints reveal of the arms' relative pose across episodes.

Usage: ``python scripts/rig.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.rig` and the work is done by :mod:`experiments.rig`.
"""

import sys

try:
    from experiments.cli.rig import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
