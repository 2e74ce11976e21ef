"""``python -m experiments.cli``: list the command lines of the package, one line each.

Each runs as ``python -m experiments.cli.NAME`` (from a checkout also as ``python
scripts/NAME.py``); ``--help`` of each gives its flags. The list is :data:`COMMANDS`.
"""

from __future__ import annotations

import sys

COMMANDS: dict[str, str] = {
    "evaluate": "regrasping with a tracker in the loop: one cell, or a grid such as Table I",
    "compare": "two grid runs, episode by episode (paired)",
    "track": "the tracking experiment (the paper's Fig. 4)",
    "tolerance": "success rate against a fixed estimate error",
    "rollout": "one episode as a video (.gif or .mp4)",
    "reconstruct": "the needle reconstruction figure",
    "rig": "what the exact joints reveal of the arms' relative pose",
    "bench": "benchmarks of the environment, the trackers and the policies",
    "plain_sb3": "plain stable-baselines3 TD3 + HER on the environment",
    "train": "train the learned policy (behaviour cloning of the planner, then a TD3 residual)",
    "compare_checkpoints": "learned-policy checkpoints on the same fresh episodes (paired)",
    "train_detector": "train the needle-keypoint detector",
    "eval_detector": "the keypoint detector's accuracy on held-out frames",
}
"""Every command line of :mod:`experiments.cli`, with what it does."""


def main(argv: list[str] | None = None) -> int:
    """Print the command lines; return 0 (2 for any argument: this lists, it runs nothing)."""
    args = sys.argv[1:] if argv is None else argv
    width = max(map(len, COMMANDS))
    lines = ["usage: python -m experiments.cli.NAME [--help] ...", "", "command lines:"]
    lines += [f"  {name:<{width}}  {what}" for name, what in COMMANDS.items()]
    if args and args[0] not in ("-h", "--help"):
        name = args[0] if args[0] in COMMANDS else "NAME"
        print(f"error: python -m experiments.cli takes no arguments (got {args[0]!r}); run "
              f"python -m experiments.cli.{name}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
