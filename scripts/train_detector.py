"""Train the needle-keypoint detector of keypoints="detector".

Usage: ``python scripts/train_detector.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.train_detector` and the work is done by the packages.
"""

import sys

try:
    from experiments.cli.train_detector import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
