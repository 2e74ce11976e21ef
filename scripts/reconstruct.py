"""Needle reconstruction figure (the paper's Figs. 1 and 5): PF vs cPFrp against the truth.

Usage: ``python scripts/reconstruct.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.reconstruct` and the work is done by the package :mod:`experiments`.
"""

import sys

try:
    from experiments.cli.reconstruct import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
