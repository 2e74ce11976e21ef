"""Plain stable-baselines3 (TD3 + HER, the README's snippet) on NeedleRegrasp-v0.

Usage: ``python scripts/plain_sb3.py --help``. This is a front end only: the command line is
:mod:`experiments.cli.plain_sb3` and the work is done by :mod:`experiments.plain_sb3`.
"""

import sys

try:
    from experiments.cli.plain_sb3 import main
except KeyboardInterrupt:  # Ctrl-C while the libraries load (seconds): nothing has run
    print("interrupted while loading: nothing run", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
