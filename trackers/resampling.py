"""Log-weight helpers and particle resampling schemes (all vectorised, no loop over particles).

Weights live in the log domain everywhere in :mod:`trackers`. A particle set with log-weights
``log_w`` (shape ``(N,)``, any additive constant) has normalised weights
``w_i = exp(log_w_i - logsumexp(log_w))``. :func:`normalize_log_weights` returns the normalised
log-weights and the log normaliser; :func:`ess` the effective sample size
``N_eff = 1 / sum_i w_i^2`` (Kong, Liu and Wong 1994), in ``[1, N]``.

Resampling draws ``N`` ancestor indices ``a_1..a_N`` with ``E[#{j: a_j = i}] = N w_i``. All three
schemes below are inverse-CDF lookups (``np.searchsorted`` on the cumulative weights) and differ
only in the uniforms ``u_j`` they look up (Douc, Cappe and Moulines 2005):

* ``multinomial``: ``u_j ~ U[0, 1)`` i.i.d. (highest variance).
* ``stratified`` (Kitagawa 1996, the paper's choice, Algorithm 1): ``u_j = (j + U_j) / N`` with
  independent ``U_j ~ U[0, 1)``: one draw per stratum.
* ``systematic``: ``u_j = (j + U) / N`` with a single ``U``; each count is ``floor(N w_i)`` or
  ``ceil(N w_i)``.

Every scheme has the signature ``scheme(weights, rng, n=None) -> indices`` and is chosen by name
through :func:`get_resampler` (names in :data:`RESAMPLERS`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from trackers import kernels

Resampler = Callable[[np.ndarray, np.random.Generator, "int | None"], np.ndarray]


def normalize_log_weights(log_w: np.ndarray) -> tuple[np.ndarray, float]:
    """Normalise log-weights with log-sum-exp.

    :param log_w: ``(N,)`` log-weights; ``-inf`` entries are allowed (zero weight).
    :return: ``(log_w - logsumexp(log_w), logsumexp(log_w))``. If no entry is finite the
        normaliser is ``-inf`` and the returned log-weights are uniform ``-log N``.
    """
    log_w = np.asarray(log_w, dtype=float)
    m = log_w.max()
    if not np.isfinite(m):
        return np.full(log_w.shape, -np.log(log_w.size)), -np.inf
    log_z = m + np.log(np.exp(log_w - m).sum())
    return log_w - log_z, float(log_z)


def weights_from_log(log_w: np.ndarray) -> np.ndarray:
    """Normalised linear weights ``(N,)`` from (possibly unnormalised) log-weights."""
    log_w = np.asarray(log_w, dtype=float)
    m = log_w.max()
    if not np.isfinite(m):
        return np.full(log_w.shape, 1.0 / log_w.size)
    w = np.exp(log_w - m)
    w /= w.sum()
    return w


def ess(log_w: np.ndarray) -> float:
    """Effective sample size ``1 / sum w_i^2`` of (unnormalised) log-weights, in ``[1, N]``."""
    w = weights_from_log(log_w)
    return float(1.0 / np.dot(w, w))


def _inverse_cdf(weights: np.ndarray, u: np.ndarray, u_sorted: bool = False) -> np.ndarray:
    cum = np.cumsum(weights)
    cum /= cum[-1]  # exact 1 at the end despite rounding
    if u_sorted and kernels.ENABLED:
        idx = kernels.sorted_search(cum, u)  # a linear merge: the same indices
    else:
        idx = np.searchsorted(cum, u, side="right")
    return np.minimum(idx, weights.size - 1)


def multinomial(weights: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Multinomial resampling: ``n`` i.i.d. draws from the categorical distribution ``weights``."""
    n = weights.size if n is None else int(n)
    return _inverse_cdf(weights, rng.random(n))


def stratified(weights: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Stratified resampling: one uniform per stratum ``[j/n, (j+1)/n)``."""
    n = weights.size if n is None else int(n)
    if kernels.ENABLED and weights.size:
        return kernels.stratified_kernel(weights, rng, n)  # the same uniforms and indices
    u = (np.arange(n) + rng.random(n)) / n
    return _inverse_cdf(weights, u, u_sorted=True)


def systematic(weights: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Systematic resampling: one uniform offset shared by all strata."""
    n = weights.size if n is None else int(n)
    u = (np.arange(n) + rng.random()) / n
    return _inverse_cdf(weights, u, u_sorted=True)


RESAMPLERS: dict[str, Resampler] = {
    "stratified": stratified,
    "systematic": systematic,
    "multinomial": multinomial,
}
"""Resampling schemes by name."""


def get_resampler(name: str) -> Resampler:
    """The resampling function called ``name`` (case-insensitive); ``ValueError`` if unknown."""
    key = str(name).lower()
    if key not in RESAMPLERS:
        raise ValueError(f"unknown resampling scheme {name!r}; choose from {sorted(RESAMPLERS)}")
    return RESAMPLERS[key]


def resample(log_w: np.ndarray, rng: np.random.Generator, scheme: str = "stratified",
             n: int | None = None) -> np.ndarray:
    """Ancestor indices ``(n,)`` drawn from log-weights ``log_w`` with the named scheme."""
    return get_resampler(scheme)(weights_from_log(log_w), rng, n)
