"""The TD critic's value normalisation (Pop-Art) and its Monte Carlo first fit (critics/td.py)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from nmdp_torch.critics import CriticBatch, TDCritic
from nmdp_torch.policies.tilted import LookupFeatures, mlp
from nmdp_torch.seeding import generator

from tests.test_critics import _Batches


def _critic(p, form, gamma, **kw):
    torch.manual_seed(0)
    return TDCritic(mlp(p.features.shape[1], [32, 32]), LookupFeatures(p.features), form, gamma,
                    lam=0.7, lr=1e-2, epochs=20, minibatch=8192, generator=generator(0, "critic"), **kw)


class _Scaled:
    """A critic's values divided by k (to compare with the unscaled problem's exact v)."""

    def __init__(self, critic, k):
        self.critic, self.k = critic, k

    def values(self, states):
        return self.critic.values(states) / self.k


def _scaled(batch: CriticBatch, k: float) -> CriticBatch:
    return dataclasses.replace(batch, cost=batch.cost * k, terminal_value=batch.terminal_value * k)


def test_renormalise_keeps_every_value():
    data = _Batches("ihd")
    p = data.problem
    critic = _critic(p, "ihd", 0.9, normalize=True)
    states = torch.arange(p.n)
    before = critic.values(states)
    critic.renormalise(torch.randn(500, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 30 + 800)
    assert critic.mu == pytest.approx(800, abs=5) and critic.sigma == pytest.approx(30, rel=0.2)
    assert torch.allclose(critic.values(states), before, rtol=0, atol=1e-9)


@pytest.mark.parametrize("form", ["fe", "ihd", "ih"])
def test_normalised_critic_is_scale_equivariant(form):
    """Costs ×1000 give values ×1000: the normalised fit is the same fit in units of the returns'
    spread, so it is as good at values ~10⁴ as at ~10 (up to the untrained network's output, ~0.1
    in v's units before the first fit, the first bootstrap targets); the plain critic is not (Adam
    moves its output by a roughly fixed amount per step whatever the targets' scale)."""
    data = _Batches(form)
    p = data.problem
    batches = [data.batch(k, 96) for k in range(4)]
    unit, big, plain_big = (_critic(p, form, data.gamma, normalize=True),
                            _critic(p, form, data.gamma, normalize=True), _critic(p, form, data.gamma))
    for b in batches:
        unit.fit(b)
        big.fit(_scaled(b, 1000.0))
        plain_big.fit(_scaled(b, 1000.0))
    assert data.error(unit) < 0.25 * float(data.exact.v.abs().max())
    # the same four fits leave the plain critic far below values ~10⁴ (error > 4 × the normalised one's)
    plain = _Scaled(plain_big, 1000.0)
    assert data.error(_Scaled(big, 1000.0)) < 1.5 * data.error(unit)
    assert data.error(plain) > 4 * data.error(unit)


def test_normalised_critic_learns_the_value():
    """The plain critic's own test (test_critics.py) holds for the normalised one."""
    data = _Batches("ihd")
    critic = _critic(data.problem, "ihd", 0.9, normalize=True)
    before = data.error(critic)
    for k in range(5):
        critic.fit(data.batch(k, 96))
    assert data.error(critic) < 0.25 * before


def _chain_batch(L: int = 40, B: int = 3) -> tuple[CriticBatch, torch.Tensor]:
    """B copies of a deterministic chain 0 → 1 → … → L (terminal, value 2), cost 1 + t/L at step t;
    returns the batch and its Monte Carlo returns (the exact first-exit values, FE: no discount)."""
    states = torch.arange(L + 1).expand(B, L + 1)
    cost = (1 + torch.arange(L, dtype=torch.float64) / L).expand(B, L).clone()
    term = torch.zeros(B, L, dtype=torch.bool)
    term[:, -1] = True
    tv = torch.full((B, L), 2.0, dtype=torch.float64)
    act = torch.ones(B, L, dtype=torch.bool)
    mc = torch.flip(torch.cumsum(torch.flip(cost[0], [0]), 0), [0]) + 2.0
    return CriticBatch(states, act, cost, term, tv, act.clone()), mc


@pytest.mark.parametrize("normalize", [False, True])
def test_first_fit_on_monte_carlo_returns(normalize):
    """first_lam = 1: the first fit regresses on the Monte Carlo returns (no bootstrap on a chain
    that ends in the target set), so v is right after one fit; with λ = 0 it is still ~0 far from
    the exit (one bootstrap step per pass)."""
    L = 40
    batch, mc = _chain_batch(L)
    feats = torch.eye(L + 1, dtype=torch.float64)

    def make(first_lam):
        torch.manual_seed(0)
        return TDCritic(mlp(L + 1, [32], activation="tanh"), LookupFeatures(feats), "fe", lam=0.0, lr=3e-2,
                        epochs=300, minibatch=1024, generator=generator(0, "critic"), normalize=normalize,
                        first_lam=first_lam)
    mc_critic = make(1.0)
    assert torch.allclose(mc_critic.lambda_returns(batch, lam=1.0)[0], mc, atol=1e-12)   # any network
    mc_critic.fit(batch)
    v = mc_critic.values(torch.arange(L))
    assert float((v - mc).abs().max()) < 0.05 * float(mc.max())
    td0 = make(None)
    td0.epochs = 10
    td0.fit(batch)
    assert float((td0.values(torch.arange(L)) - mc).abs().max()) > 0.3 * float(mc.max())
    # later fits use the critic's own λ again
    assert mc_critic.fits == 1 and mc_critic.lam == 0.0


def test_first_lam_out_of_range():
    with pytest.raises(ValueError, match="first_lam"):
        TDCritic(mlp(2, [4]), lambda s: s, "fe", first_lam=1.5)
