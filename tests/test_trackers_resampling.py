"""Resampling schemes and log-weight helpers: statistical facts with fixed seeds."""

import numpy as np
import pytest

from trackers import resampling as rs

SCHEMES = sorted(rs.RESAMPLERS)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_resampling_preserves_the_weighted_distribution(scheme):
    rng = np.random.default_rng(0)
    n = 20_000
    x = rng.normal(0.0, 1.0, n)
    log_w = -0.5 * (x - 0.7) ** 2 / 0.5**2  # reweight N(0,1) toward N(0.56, 0.447^2)
    w = rs.weights_from_log(log_w)
    mean = w @ x
    var = w @ (x - mean) ** 2
    idx = rs.resample(log_w, rng, scheme)
    assert idx.shape == (n,) and idx.dtype.kind == "i"
    y = x[idx]
    n_eff = rs.ess(log_w)
    # standard errors of the mean / variance of n_eff draws (multinomial is the noisiest)
    assert abs(y.mean() - mean) < 5 * np.sqrt(var / n_eff)
    assert abs(y.var() - var) < 5 * var * np.sqrt(2.0 / n_eff)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_resampling_counts_have_the_right_expectation(scheme):
    rng = np.random.default_rng(1)
    w = np.array([0.05, 0.3, 0.0, 0.15, 0.22, 0.08, 0.2])
    n, reps = w.size, 4000
    resampler = rs.get_resampler(scheme)
    counts = np.stack([np.bincount(resampler(w, rng), minlength=n) for _ in range(reps)])
    expected = n * w
    se = np.sqrt(np.maximum(counts.var(axis=0), 1e-12) / reps)
    assert np.all(np.abs(counts.mean(axis=0) - expected) < 5 * se + 1e-12)
    assert np.all(counts[:, 2] == 0)  # zero weight is never drawn
    assert np.all(counts.sum(axis=1) == n)
    if scheme == "systematic":  # each count is floor or ceil of N w
        assert np.all((counts >= np.floor(expected)) & (counts <= np.ceil(expected)))


def test_resampling_handles_extreme_weights():
    rng = np.random.default_rng(2)
    log_w = np.full(100, -np.inf)
    log_w[17] = -1e5
    for scheme in SCHEMES:
        assert np.all(rs.resample(log_w, rng, scheme) == 17)


def test_ess_and_normalisation():
    assert rs.ess(np.zeros(50)) == pytest.approx(50.0)
    one_hot = np.full(50, -np.inf)
    one_hot[3] = 0.0
    assert rs.ess(one_hot) == pytest.approx(1.0)
    log_w = np.log(np.array([1.0, 1.0, 2.0]))
    assert rs.ess(log_w + 1234.0) == pytest.approx(1.0 / ((0.25**2) * 2 + 0.5**2))
    norm, log_z = rs.normalize_log_weights(np.array([-1000.0, -1000.0, -np.inf]))
    np.testing.assert_allclose(np.exp(norm), [0.5, 0.5, 0.0])
    assert log_z == pytest.approx(-1000.0 + np.log(2.0))
    uniform, log_z = rs.normalize_log_weights(np.full(4, -np.inf))
    np.testing.assert_allclose(np.exp(uniform), 0.25)
    assert log_z == -np.inf


def test_scheme_names():
    assert rs.get_resampler("Stratified") is rs.stratified
    with pytest.raises(ValueError, match="unknown resampling scheme"):
        rs.get_resampler("residual")
