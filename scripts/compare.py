"""Paired comparison of two grid runs (scripts/evaluate.py --out directories).

Usage: ``python scripts/compare.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.compare` and the work is done by :mod:`experiments.compare`.
"""

import sys

from experiments.cli.compare import main

if __name__ == "__main__":
    sys.exit(main())
