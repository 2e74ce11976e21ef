"""Plain stable-baselines3 (TD3 + HER, the README's snippet) on NeedleRegrasp-v0.

Usage: ``python scripts/plain_sb3.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.plain_sb3` and the work is done by :mod:`experiments.plain_sb3`.
"""

import sys

from experiments.cli.plain_sb3 import main

if __name__ == "__main__":
    sys.exit(main())
