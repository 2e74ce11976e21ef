"""Write ``urdf/psm.urdf`` from :func:`regrasp_env.urdf_model.build_urdf` (our DH table).

    python scripts/make_psm_urdf.py            # (re)write urdf/psm.urdf
    python scripts/make_psm_urdf.py --check    # exit 1 if the committed file is out of date
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from regrasp_env.urdf_model import build_urdf

URDF_PATH = Path(__file__).resolve().parents[1] / "urdf" / "psm.urdf"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check that the file is current")
    ap.add_argument("--out", type=Path, default=URDF_PATH)
    args = ap.parse_args(argv)
    text = build_urdf()
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != text:
            print(f"{args.out} is out of date; run scripts/make_psm_urdf.py", file=sys.stderr)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
