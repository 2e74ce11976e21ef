"""Paired comparison of two grid runs (scripts/evaluate.py --out directories).

Usage: ``python scripts/compare.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.compare` and the work is done by :mod:`experiments.compare`.
"""

import sys

try:
    from experiments.cli.compare import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
