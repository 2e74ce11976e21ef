"""Compare two grid runs episode by episode (paired by tracker, noise levels and seed).

::

    python scripts/compare.py runs/filter_wait runs/filter_nowait --names wait,no-wait \\
        --out runs/filter_compare

Writes ``compare.md`` (cells ``A / B``, per row the totals, the discordant pairs and McNemar's
exact test, the failure reasons, the scene stamp of the shared seeds) and ``compare.png`` into
``--out`` and prints the markdown. Two runs whose shared seeds started from different scenes are
refused. Problems are one line on stderr and return code 2, before anything is written.
"""

from __future__ import annotations

import pathlib
import sys

from experiments import cli
from experiments.compare import compare, describe, load_run, markdown, plot
from experiments.store import check_writable


def main(argv: list[str] | None = None) -> int:
    ap = cli.Parser(description="Paired comparison of two scripts/evaluate.py runs.")
    ap.add_argument("run_a", type=pathlib.Path, help="first run directory (evaluate.py --out)")
    ap.add_argument("run_b", type=pathlib.Path, help="second run directory")
    ap.add_argument("--names", default="A,B",
                    help="two comma-separated names for the runs in the report (default A,B)")
    ap.add_argument("--out", type=pathlib.Path, default=None,
                    help="directory for compare.md and compare.png (default: print only)")
    args = ap.parse_args(argv)
    names = tuple(n.strip() for n in args.names.split(","))
    if len(names) != 2 or not all(names) or names[0] == names[1]:
        return cli.fail(f"--names must be two different non-empty names, got {args.names!r}")
    try:
        grid_a, a = load_run(args.run_a)
        grid_b, b = load_run(args.run_b)
        if args.out is not None:
            check_writable(args.out, ("compare.md", "compare.png"))
        result = compare(a, b, (names[0], names[1]))
    except cli.USAGE_ERRORS as exc:
        return cli.fail(exc)
    text = markdown(result, (describe(grid_a), describe(grid_b)), grid_a.needle_radius_mm)
    print(text, end="")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "compare.md").write_text(text, encoding="utf-8")
        plot(args.out / "compare.png", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
