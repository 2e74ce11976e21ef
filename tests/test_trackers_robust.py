"""The outlier-tolerant likelihood option (TrackerConfig.outlier_fraction): off by default and
then the paper's model bit for bit; a wild point costs a bounded amount; the robust cPFrp keeps
its accuracy when one of five keypoints per image is a random pixel."""

import dataclasses
import math

import numpy as np
import pytest

from experiments.tracking import record_sequence, run_tracker
from regrasp_env.camera import StereoCamera
from regrasp_env.config import ConfigError
from trackers import load_config, make_tracker
from trackers.likelihood import (
    log_likelihood,
    log_likelihood_axes,
    log_likelihood_robust,
    prepare_keypoints,
    residual_matrix,
)
from trackers.poses import matrices_to_axes

CAM = StereoCamera()
R = 0.0054


def _frame(seed=0):
    rec = record_sequence(seed, 0, 0.0, 0.0, 0.0)
    return rec.frames[0], rec.truth[0][0]


def _poses(H, n, rng, pos=2e-3):
    out = np.repeat(H[None], n, axis=0)
    out[:, :3, 3] += rng.normal(0.0, pos, (n, 3))
    return out


def test_default_is_off_and_every_committed_paper_config_keeps_it_off():
    for name in ("pf", "chfrj", "cpfrj", "chfrp", "cpfrp", "cpfrp_tuned"):
        assert load_config(name).outlier_fraction == 0.0
    assert load_config("cpfrp_robust").outlier_fraction > 0.0


def test_robust_model_with_eps_zero_limit_and_bounded_outlier_cost():
    m, H = _frame()
    rng = np.random.default_rng(0)
    Hs = _poses(H, 50, rng)
    obs = prepare_keypoints(m.keypoints, m.visible, CAM)
    F = matrices_to_axes(Hs)
    gauss = log_likelihood_axes(F, obs, CAM, R, 3.0)
    # a tiny outlier share is the Gaussian model (up to the mixture's tiny correction)
    # (where no point is far enough off for the uniform floor, log(1e-12 kappa) ~ -35, to matter)
    tiny = log_likelihood_robust(F, obs, CAM, R, 3.0, 1e-12)
    near = gauss > -20.0
    assert near.sum() >= 5
    np.testing.assert_allclose(tiny[near], gauss[near], rtol=1e-6, atol=1e-6)
    assert np.all(tiny >= gauss - 1e-6)
    # the truth is a perfect match: 0 in both models
    exact = log_likelihood_robust(matrices_to_axes(H[None]), obs, CAM, R, 3.0, 0.2)
    assert exact[0] == pytest.approx(0.0, abs=1e-9)
    # one wild point: the Gaussian model's cost grows with its distance, the robust one's is
    # bounded (by -log(1 + (1 - eps) / (eps kappa)) per point)
    kp = m.keypoints.copy()
    kp[0, 0] = kp[0, 0] + [120.0, 90.0]
    g = log_likelihood(H[None], kp, m.visible, CAM, R, 3.0)
    r = log_likelihood(H[None], kp, m.visible, CAM, R, 3.0, outlier_fraction=0.2)
    assert g[0] < -1000.0
    bound = -math.log1p(0.8 / (0.2 * 2 * math.pi * 9.0 / (CAM.width * CAM.height)))
    assert bound - 1e-9 <= r[0] < 0.0
    # the residual rows are what both models read
    Rm, ok = residual_matrix(F, obs, CAM, R)
    assert Rm.shape[1] == 50 and ok.all()


def test_default_trackers_do_not_take_the_robust_path(monkeypatch):
    """outlier_fraction 0 never reaches the numpy mixture (the compiled kernel stays in use)."""
    import trackers.likelihood as lik

    def boom(*a, **k):
        raise AssertionError("robust path taken")

    monkeypatch.setattr(lik, "log_likelihood_robust", boom)
    m, _ = _frame()
    for name in ("pf", "cpfrp", "cpfrj"):
        tr = make_tracker(name, camera=CAM, n_particles=200)
        tr.reset(m, np.random.default_rng(0))
        tr.update(m)


def test_bad_outlier_fraction_is_one_line_naming_the_key():
    with pytest.raises(ConfigError, match="outlier_fraction"):
        load_config("cpfrp").replace(outlier_fraction=1.0)
    with pytest.raises(ConfigError, match="outlier_fraction"):
        load_config("cpfrp").replace(outlier_fraction=-0.1)


def _corrupt(rec, seed):
    """One of the five keypoints of each image replaced by a uniformly random pixel (flagged
    visible) in every frame."""
    rng = np.random.default_rng(seed)
    frames = []
    for m in rec.frames:
        kp, vis = m.keypoints.copy(), m.visible.copy()
        for c in range(2):
            k = int(rng.integers(0, kp.shape[1]))
            kp[c, k] = rng.uniform([0.0, 0.0], [CAM.width, CAM.height])
            vis[c, k] = True
        frames.append(dataclasses.replace(m, keypoints=kp, visible=vis))
    return dataclasses.replace(rec, frames=frames)


def _mean_pos_error(rows):
    return float(np.mean([r["pos_mm"] for r in rows[1:]]))


def test_robust_cpfrp_keeps_its_accuracy_with_one_wild_point_in_five():
    errs: dict[str, list[float]] = {"clean": [], "wild": [], "plain clean": [], "plain wild": []}
    for seed in (0, 1, 2, 3):
        rec = record_sequence(seed, 40, 1.0, 0.0, 0.0)
        wild = _corrupt(rec, seed)
        errs["clean"].append(_mean_pos_error(run_tracker("cpfrp_robust", rec, seed, 1000)))
        errs["wild"].append(_mean_pos_error(run_tracker("cpfrp_robust", wild, seed, 1000)))
        errs["plain clean"].append(_mean_pos_error(run_tracker("cpfrp", rec, seed, 1000)))
        errs["plain wild"].append(_mean_pos_error(run_tracker("cpfrp", wild, seed, 1000)))
    mean = {k: float(np.mean(v)) for k, v in errs.items()}
    print("mean position error (mm):", {k: round(v, 3) for k, v in mean.items()})
    assert mean["wild"] <= 1.5 * mean["clean"]
    assert mean["plain wild"] > 2.0 * mean["wild"]  # the paper's model is hurt by them


@pytest.mark.parametrize("name", ["pf", "chfrj", "cpfrj", "chfrp", "cpfrp"])
def test_every_tracker_takes_the_robust_option(name):
    rec = record_sequence(4, 5, 1.0, 0.0, 0.0)
    wild = _corrupt(rec, 4)
    tr = make_tracker(name, camera=CAM, n_particles=300, outlier_fraction=0.2,
                      lost_loglik_per_point=-4.0)
    rng = np.random.default_rng(0)
    for k, m in enumerate(wild.frames):
        est = tr.reset(m, rng) if k == 0 else tr.update(m)
    assert np.all(np.isfinite(est.H_e_n))


def test_robust_option_with_told_ee_noise():
    rec = record_sequence(2, 10, 1.0, 1.0, 5.0)
    wild = _corrupt(rec, 2)
    rows = run_tracker("cpfrp_robust:told", wild, 2, 500)
    assert np.isfinite(_mean_pos_error(rows))
