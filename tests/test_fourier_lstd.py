"""LSTD(λ) on random Fourier features of the observation: a linear critic for any continuous
model (no grid over the state)."""

import math

import pytest
import torch

from conftest import compose
from nmdp_torch.critics.lstd import FourierFeatures
from nmdp_torch.trainers import build_trainer

torch.set_num_threads(1)


def test_fourier_features_approximate_the_gaussian_kernel_and_are_seeded():
    g = torch.Generator().manual_seed(0)
    o = torch.randn(40, 5, generator=g, dtype=torch.float64)
    phi = FourierFeatures(lambda s: s, 5, 40000, 0.7, seed=3)
    f = phi(o)
    assert f.shape == (40, 40001) and torch.equal(f[:, -1], torch.ones(40, dtype=torch.float64))
    K = f[:, :-1] @ f[:, :-1].T
    exact = torch.exp(-0.5 * 0.7 ** 2 * torch.cdist(o, o) ** 2)
    assert (K - exact).abs().max() < 0.03
    assert torch.equal(FourierFeatures(lambda s: s, 5, 100, 0.7, seed=3)(o),
                       FourierFeatures(lambda s: s, 5, 100, 0.7, seed=3)(o))
    with pytest.raises(ValueError):
        FourierFeatures(lambda s: s, 5, 0, 0.7)


def test_lstd_on_fourier_features_trains_a_model_the_rbf_grid_refuses(tmp_path):
    """cart-pole LMDP (4 state dimensions, which critic.features=rbf refuses): the Fourier LSTD
    critic is built and fitted, and the run ends with a finite objective."""
    cfg = compose("problem=cartpole_lmdp", "critic=lstd", "critic.features=fourier", "critic.fourier_features=200",
                  "algo.iterations=4", "algo.horizon=60", "algo.num_trajectories=8", "algo.eval_rollouts=4",
                  "algo.eval_candidates=9", "progress=false", "checkpoint_every=100000")
    trainer = build_trainer(cfg, str(tmp_path))
    assert trainer.critic.w.shape == (201,)
    m = trainer.fit()
    assert math.isfinite(m["objective"]) and m["objective"] > 0
    assert float(trainer.critic.w.abs().sum()) > 0
