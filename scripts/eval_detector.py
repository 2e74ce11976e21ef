"""Accuracy of the needle-keypoint detector on held-out frames.

Usage: ``python scripts/eval_detector.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.eval_detector` and the work is done by the packages.
"""

import sys

try:
    from experiments.cli.eval_detector import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
