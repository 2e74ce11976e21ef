"""Print the shell command of a fenced block after a `<!-- NAME -->` marker in README.md."""

import pathlib
import re
import sys


def command(name: str, readme: pathlib.Path) -> str:
    text = readme.read_text(encoding="utf-8")
    m = re.search(rf"<!-- {re.escape(name)} -->\s*```(?:bash|sh)?\n(.*?)\n```", text, re.S)
    if not m or not m.group(1).strip():
        raise SystemExit(f"README.md has no command block after <!-- {name} -->")
    return m.group(1).strip()


if __name__ == "__main__":
    root = pathlib.Path(__file__).resolve().parent.parent
    print(command(sys.argv[1], root / "README.md"))
