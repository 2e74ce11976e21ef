"""Tracking errors in display units: the key scheme of every experiment's records and tables.

A tracker's errors against the truth are computed once, in SI units, by
:func:`regrasp_env.perception.tracking_errors` (the tracker wrapper puts them into
``info["tracking_error"]``); their keys are :data:`regrasp_env.perception.ERROR_KEYS`::

    pos_m        |b - b_true|, needle position in the camera frame (m), paper Eq. (20)
    rot_rad      |log(R R_true^T)|, needle orientation in the camera frame (rad)
    rel_pos_m    the same for the needle pose relative to the holding end-effector (m)
    rel_rot_rad  (rad)

The experiments print and store them in the paper's units, under the same base names with the
display unit as suffix (:data:`DISPLAY_ERROR_KEYS`): ``pos_mm``, ``rot_deg``, ``rel_pos_mm``,
``rel_rot_deg``. :func:`to_display_units` is the only place that converts (units change at the
edge), so the grid's episode records (:mod:`experiments.runner`), the tracking experiment's
``steps.csv`` (:mod:`experiments.tracking`) and the reconstruction figure's summary cannot drift
apart.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

from regrasp_env.perception import ERROR_KEYS

_UNITS: dict[str, tuple[str, Callable[[float], float]]] = {
    "m": ("mm", lambda v: 1e3 * v),
    "rad": ("deg", math.degrees),
}
"""SI unit suffix -> (display unit suffix, conversion)."""


def to_display_units(errors: Mapping[str, float]) -> dict[str, float]:
    """Convert SI-keyed errors (``<base>_m``, ``<base>_rad``) to display units (``<base>_mm``,
    ``<base>_deg``), keeping the order of the keys.

    Any subset of the keys may be given (e.g. only the means of the positions).

    :param errors: errors keyed ``<base>_m`` (metres) or ``<base>_rad`` (radians).
    :return: the same errors keyed ``<base>_mm`` (millimetres) or ``<base>_deg`` (degrees).
    :raises KeyError: a key without an ``_m`` or ``_rad`` suffix.
    """
    out: dict[str, float] = {}
    for key, value in errors.items():
        base, _, unit = key.rpartition("_")
        if not base or unit not in _UNITS:
            raise KeyError(f"tracking error {key!r} has no SI unit suffix (_m or _rad)")
        suffix, convert = _UNITS[unit]
        out[f"{base}_{suffix}"] = convert(float(value))
    return out


DISPLAY_ERROR_KEYS: tuple[str, ...] = tuple(to_display_units(dict.fromkeys(ERROR_KEYS, 0.0)))
"""Display-unit keys of the tracking errors, in the order of
:data:`regrasp_env.perception.ERROR_KEYS`: ``pos_mm``, ``rot_deg``, ``rel_pos_mm``,
``rel_rot_deg``."""

ERROR_TITLES: dict[str, str] = {
    "pos_mm": "needle position error, camera frame (mm)",
    "rot_deg": "needle orientation error, camera frame (deg)",
    "rel_pos_mm": "needle position error relative to the EE (mm)",
    "rel_rot_deg": "needle orientation error relative to the EE (deg)",
}
"""One-line titles of the :data:`DISPLAY_ERROR_KEYS` for tables."""
