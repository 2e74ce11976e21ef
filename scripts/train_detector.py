"""Train the needle-keypoint detector of keypoints="detector".

Usage: ``python scripts/train_detector.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.train_detector` and the work is done by the packages.
"""

import sys

from experiments.cli.train_detector import main

if __name__ == "__main__":
    sys.exit(main())
