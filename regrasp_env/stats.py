"""Statistics of success rates: the Wilson score interval and McNemar's exact test.

They sit at the foundation of the package graph because two layers use them: the evaluation's
tables (:mod:`experiments.report`, :mod:`experiments.compare`) and the trainer's fresh check
of an RL phase against behaviour cloning (:mod:`policies.training`), which must not import
:mod:`experiments`.

* :func:`wilson_interval`: for ``k`` successes in ``n`` Bernoulli trials, the score interval
  (Wilson 1927) ``(p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` with ``p = k/n``;
  unlike the normal (Wald) interval it stays inside [0, 1] and is sensible at ``k = 0`` or ``n``.
* :func:`mcnemar_exact`: for two methods run on the same episodes (paired seeds), only the
  discordant pairs carry information; under the null hypothesis (equal success probability) the
  count of pairs in which only the first method succeeded is ``Binomial(n_discordant, 1/2)``.
  The two-sided p-value is ``min(1, 2 P(X <= min(n01, n10)))``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for the default ``z``).

    :param k: number of successes, ``0 <= k <= n``.
    :param n: number of trials; ``n = 0`` gives the uninformative ``(0, 1)``.
    :param z: standard-normal quantile of the interval (1.959964 for 95 %).
    :return: ``(low, high)``, clipped to [0, 1].
    """
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # at k = 0 and k = n the bound is exactly 0 or 1 (centre -+ half cancel analytically)
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return (low, high)


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> dict[str, float]:
    """McNemar's exact (binomial) test on paired outcomes.

    :param a: outcomes (success) of the first method, one per paired episode.
    :param b: outcomes of the second method on the same episodes (same length as ``a``).
    :return: ``only_first`` (pairs where only ``a`` succeeded), ``only_second`` and the two-sided
        ``p_value`` (1.0 without discordant pairs).
    """
    from scipy.stats import binom

    n01 = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
    n10 = sum(1 for x, y in zip(a, b, strict=True) if y and not x)
    n = n01 + n10
    p = 1.0 if n == 0 else min(1.0, 2.0 * float(binom.cdf(min(n01, n10), n, 0.5)))
    return {"only_first": n01, "only_second": n10, "p_value": p}
