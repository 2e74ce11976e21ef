"""regrasp_env.stats and experiments.metrics against hand-computed values."""

import math

import pytest

from experiments.metrics import DISPLAY_ERROR_KEYS, ERROR_TITLES, to_display_units
from regrasp_env.stats import mcnemar_exact, wilson_interval


def test_wilson_interval_known_values():
    # 8/10: p = 0.8, z = 1.96: centre (0.8 + 0.19208) / 1.38415 = 0.71677,
    # half 1.96 sqrt(0.016 + 0.009604) / 1.38415 = 0.22655
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    # k = 0: the interval is [0, z^2 / (n + z^2)] = [0, 3.8415 / 8.8415]
    lo, hi = wilson_interval(0, 5)
    assert lo == 0.0 and hi == pytest.approx(0.43448, abs=1e-4)
    # k = n mirrors k = 0
    assert wilson_interval(5, 5)[0] == pytest.approx(1 - 0.43448, abs=1e-4)
    assert wilson_interval(5, 5)[1] == 1.0 and wilson_interval(30, 30)[1] == 1.0   # exactly
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_mcnemar_exact_known_values():
    # 6 discordant pairs all one way: p = 2 * 0.5**6
    a = [True] * 6 + [False] * 4
    b = [False] * 10
    r = mcnemar_exact(a, b)
    assert r["only_first"] == 6 and r["only_second"] == 0
    assert r["p_value"] == pytest.approx(2 * 0.5**6)
    # 1 vs 5 discordant: p = 2 P(X <= 1), X ~ Bin(6, 1/2) = 2 * 7 / 64
    a = [True] + [False] * 5 + [True] * 3
    b = [False] + [True] * 5 + [True] * 3
    r = mcnemar_exact(a, b)
    assert (r["only_first"], r["only_second"]) == (1, 5)
    assert r["p_value"] == pytest.approx(14 / 64)
    assert mcnemar_exact(a, a)["p_value"] == 1.0
    with pytest.raises(ValueError):
        mcnemar_exact([True], [True, False])


def test_display_units_convert_si_errors():
    si = {"pos_m": 0.002, "rot_rad": math.pi / 2, "rel_pos_m": 1.5e-4, "rel_rot_rad": math.pi}
    shown = to_display_units(si)
    assert list(shown) == list(DISPLAY_ERROR_KEYS)
    assert shown["pos_mm"] == pytest.approx(2.0)
    assert shown["rot_deg"] == pytest.approx(90.0)
    assert shown["rel_pos_mm"] == pytest.approx(0.15)
    assert shown["rel_rot_deg"] == pytest.approx(180.0)
    assert to_display_units({"rel_pos_m": 0.001}) == {"rel_pos_mm": pytest.approx(1.0)}
    with pytest.raises(KeyError, match="pos_mm"):
        to_display_units({"pos_mm": 1.0})
    assert DISPLAY_ERROR_KEYS == ("pos_mm", "rot_deg", "rel_pos_mm", "rel_rot_deg")
    assert set(ERROR_TITLES) == set(DISPLAY_ERROR_KEYS)
