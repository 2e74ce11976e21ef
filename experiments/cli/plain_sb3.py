"""Plain stable-baselines3 (TD3 + HER, the README's snippet) on ``NeedleRegrasp-v0``: train, then
evaluate deterministically (see :mod:`experiments.plain_sb3`).

    python scripts/plain_sb3.py --steps 20000          # prints one JSON object

The JSON holds the evaluation's success rate, mean episode length and failure reasons, and the
training episodes' mean length.
"""

from __future__ import annotations

import sys

from experiments import cli


def main(argv: list[str] | None = None) -> int:
    ap = cli.Parser(prog="plain_sb3.py", description="Plain SB3 TD3 + HER on NeedleRegrasp-v0.")
    ap.add_argument("--steps", type=cli.positive_int, default=20000,
                    help="training steps (default: 20000)")
    ap.add_argument("--seed", type=cli.nonneg_int, default=0, help="the model's seed")
    ap.add_argument("--eval-episodes", type=cli.positive_int, default=50,
                    help="deterministic evaluation episodes (default: 50)")
    ap.add_argument("--tracker", default="oracle", help="the environment's tracker (oracle)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from experiments import plain_sb3

    bar = tqdm(total=args.steps, desc="TD3+HER", unit="step", file=sys.stderr,
               disable=args.no_progress)
    tracker = None if args.tracker.lower() == "none" else args.tracker
    try:
        result = plain_sb3.run(args.steps, args.seed, args.eval_episodes, progress=bar.update,
                               tracker=tracker)
    except cli.USAGE_ERRORS as exc:
        bar.close()
        return cli.fail(exc)
    except KeyboardInterrupt:
        return cli.interrupted(bar)
    bar.close()
    cli.print_json(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
