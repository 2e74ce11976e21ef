"""The batch posterior of a static grasp (the data's limit) on synthetic sequences."""

import math

import numpy as np
import pytest

from regrasp_env import geometry as G
from regrasp_env.noise import NoiseModel
from trackers.reference import batch_posterior, reference_errors
from trackers.synthetic import make_sequence

COARSE = {"grid": (18, 8, 14, 4)}  # a coarse level 0 (4032 cells) keeps the tests quick


@pytest.mark.parametrize("seed", [0, 1])
def test_batch_posterior_converges_to_the_true_grasp(seed):
    seq = make_sequence(np.random.default_rng(seed), n_steps=30, noise=NoiseModel(1.0))
    truth = [(H, seq.H_e_n) for H in seq.H_c_n]
    err = reference_errors(seq.measurements, truth, sigma_o=1.0, levels=4, **COARSE)
    assert set(err) == {"pos_m", "rot_rad", "rel_pos_m", "rel_rot_rad"}
    assert all(v.shape == (30,) for v in err.values())
    assert err["rel_rot_rad"][-5:].mean() < math.radians(2.0)
    assert err["rel_pos_m"][-5:].mean() < 0.3e-3
    # more frames, more information: the last frames beat the first
    assert err["rel_rot_rad"][-5:].mean() < err["rel_rot_rad"][:2].mean()


def test_refinement_concentrates_cells_where_the_posterior_is():
    seq = make_sequence(np.random.default_rng(2), n_steps=12, noise=NoiseModel(1.0))
    post = batch_posterior(seq.measurements, 1.0, levels=3, **COARSE)
    assert post.n_cells[-1] > post.n_cells[0] >= 4032
    H = post.H_e_n_map[-1]  # the most probable cell is near the truth
    assert G.rotation_angle(H[:3, :3], seq.H_e_n[:3, :3]) < math.radians(4.0)
    assert np.linalg.norm(H[:3, 3] - seq.H_e_n[:3, 3]) < 0.5e-3
    assert np.all(G.DEFAULT_BOX.contains(post.mean_states))


def test_estimate_choice_is_validated():
    seq = make_sequence(np.random.default_rng(3), n_steps=2)
    with pytest.raises(ValueError, match="mean"):
        reference_errors(seq.measurements, [(H, seq.H_e_n) for H in seq.H_c_n], 1.0,
                         estimate="median", **COARSE)
