"""Command lines of the experiments, the trainers and the detector (``scripts/*.py`` call these
``main`` functions; each also runs as ``python -m experiments.cli.NAME``).

Each module has ``main(argv: list[str] | None) -> int``: argument parsing and printing only, the
work is done by the library modules (:mod:`experiments`; :mod:`policies.training` for the policy's
trainer, :mod:`regrasp_env.detector_training` and ``detector_eval`` for the detector's). Every
problem with the input is one line on stderr naming the flag or the file, and return code 2,
before anything is written:

* :class:`Parser` reports argparse errors (a bad value of a flag) in one line;
* the flag types below check numbers where they are parsed;
* :func:`fail` prints any other problem (an invalid config file, an unusable output directory).

A ``--json`` output is one line of standard JSON (:func:`print_json`: a number that is not
finite is ``null``).

Ctrl-C during a run that writes its outputs at the end is one line, ``interrupted: nothing
written``, and return code 130 (:func:`interrupted`); the grid (which keeps the episodes that
ended), the trainings and ``compare_checkpoints.py`` (which finish with what they have) say what
they kept. A Ctrl-C while a ``scripts/`` front end imports its command line (the libraries
take seconds) is one line, ``interrupted while loading: nothing run``, and 130.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn, TypeVar

from experiments.store import StoreError
from regrasp_env.config import json_ready

T = TypeVar("T")

USAGE_ERRORS: tuple[type[Exception], ...] = (ValueError, StoreError, OSError, ImportError)
"""What the command lines report as one line with return code 2 while they set up a run:
invalid configs (:class:`~regrasp_env.config.ConfigError` is a ``ValueError``), unknown trackers
or policies, missing files, unusable output directories, a backend that is not installed."""


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line (``prog: error: ... (see --help)``)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def fail(exc: BaseException | str) -> int:
    """Print a problem as one line ``error: ...`` on stderr and return 2.

    :param exc: the exception (or message); line breaks in it are folded.
    """
    text = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    print(f"error: {text or type(exc).__name__}", file=sys.stderr)
    return 2


def interrupted(*bars: Any) -> int:
    """Close the progress ``bars`` (``None`` allowed), print ``interrupted: nothing written`` on
    stderr and return 130 (the shell's code for Ctrl-C)."""
    for bar in bars:
        if bar is not None:
            bar.close()
    print("interrupted: nothing written", file=sys.stderr)
    return 130


def print_json(obj: Any) -> None:
    """Print ``obj`` as one line of standard JSON: numbers that are not finite as ``null``
    (:func:`regrasp_env.config.json_ready`; ``NaN`` is not JSON), NumPy values as numbers."""
    print(json.dumps(json_ready(obj)))


def command_line(name: str, argv: Sequence[str] | None) -> str:
    """How to run a command line again, for a run's record: ``python -m experiments.cli.NAME
    ARGS`` when it was run so (``sys.argv[0]`` is this package's module) or outside a checkout
    (an installation has no ``scripts/``), else ``python scripts/NAME.py ARGS``.

    :param name: the command line's module name in this package (``"train"``).
    :param argv: its arguments (``None``: the process's, ``sys.argv[1:]``).
    """
    import pathlib

    from experiments.grid import IN_CHECKOUT

    args = list(sys.argv[1:] if argv is None else argv)
    module_file = pathlib.Path(__file__).resolve().parent / f"{name}.py"
    as_module = argv is None and bool(sys.argv) and (
        pathlib.Path(sys.argv[0]).resolve() == module_file)
    head = ["python", f"scripts/{name}.py"] if IN_CHECKOUT and not as_module else [
        "python", "-m", f"experiments.cli.{name}"]
    return shlex.join([*head, *args])


def flag_type(parse: Callable[[str], T], ok: Callable[[T], bool], what: str) -> Callable[[str], T]:
    """An argparse ``type=``: ``parse`` the text, and accept it only if ``ok`` (else the error
    names ``what`` the flag must be, and the text given).

    :param parse: text to value (``int``, ``float``); a ``ValueError`` refuses the text.
    :param ok: whether a parsed value is acceptable.
    :param what: what the value must be, e.g. ``"an integer >= 1"``.
    """

    def convert(text: str) -> T:
        try:
            value = parse(text)
        except ValueError:
            value = None
        if value is None or not ok(value):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    convert.__name__ = what  # argparse's name for the type
    return convert


positive_int = flag_type(int, lambda v: v >= 1, "an integer >= 1")
nonneg_int = flag_type(int, lambda v: v >= 0, "an integer >= 0")
nonneg_float = flag_type(float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")
positive_float = flag_type(float, lambda v: math.isfinite(v) and v > 0, "a finite number > 0")


def add_noise_flags(ap: argparse.ArgumentParser, keypoint_px: float | None = None,
                    ee_pos_mm: float | None = None, ee_rot_deg: float | None = None) -> None:
    """Add ``--keypoint-noise-px``, ``--ee-pos-noise-mm`` and ``--ee-rot-noise-deg`` (the paper's
    sigma_n, sigma_ep, sigma_eo) with these defaults."""
    ap.add_argument("--keypoint-noise-px", type=nonneg_float, default=keypoint_px,
                    help="sigma_n (px)")
    ap.add_argument("--ee-pos-noise-mm", type=nonneg_float, default=ee_pos_mm,
                    help="sigma_ep (mm)")
    ap.add_argument("--ee-rot-noise-deg", type=nonneg_float, default=ee_rot_deg,
                    help="sigma_eo (deg)")


def add_needle_radius(ap: argparse.ArgumentParser) -> None:
    """Add ``--needle-radius MM`` (default: the environment's, 5.4 mm)."""
    ap.add_argument("--needle-radius", type=positive_float, default=None, metavar="MM",
                    help="needle radius in mm (default: the environment's 5.4 mm; the paper's "
                         "real needles are 7 and 11.5 mm)")
