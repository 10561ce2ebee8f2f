"""The Formulation object: each formulation's weights and per-run costs against the formulas
of docs/MATH.md §1, §4 written out here independently, and its coercion rules."""

from __future__ import annotations

import math

import pytest
import torch

from nmdp_torch.formulation import Formulation

GAMMA = 0.9


def _runs(B=5, L=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    cost = torch.rand(B, L, generator=g, dtype=torch.float64)
    active = torch.ones(B, L, dtype=torch.bool)
    active[1, 4:] = False           # one run exits early (FE)
    return cost * active, active


def test_gbar_and_flags():
    assert Formulation("ihd", GAMMA).gbar == GAMMA
    for name in ("fe", "ih", "fh"):
        assert Formulation(name, GAMMA).gbar == 1.0 and Formulation(name, GAMMA).gamma is None
    f = Formulation("fe")
    assert f.first_exit and not (f.discounted or f.average_cost or f.finite_horizon)
    assert Formulation("ih").average_cost and Formulation("fh").finite_horizon
    with pytest.raises(ValueError, match="needs gamma"):
        Formulation("ihd").gbar


def test_visit_weights_match_the_formulas():
    _, active = _runs()
    B, L = active.shape
    a = active.double()
    t = torch.arange(L, dtype=torch.float64)
    assert torch.allclose(Formulation("ihd", GAMMA).visit_weights(active), a * GAMMA ** t / B, rtol=1e-15, atol=0)
    assert torch.equal(Formulation("fe").visit_weights(active), a / B)
    burn = 3
    expect = a * (t >= burn) / (B * (L - burn))
    assert torch.allclose(Formulation("ih").visit_weights(active, burn), expect, rtol=1e-15, atol=0)
    # IH weights are a distribution over the stationary visits of full-length runs
    full = torch.ones(B, L, dtype=torch.bool)
    assert math.isclose(float(Formulation("ih").visit_weights(full, burn).sum()), 1.0, rel_tol=1e-14)


def test_per_run_cost_matches_the_formulas():
    cost, _ = _runs()
    B, L = cost.shape
    terminal = torch.arange(B, dtype=torch.float64)
    disc = sum(GAMMA ** k * cost[:, k] for k in range(L))
    assert torch.allclose(Formulation("ihd", GAMMA).per_run_cost(cost), disc, rtol=1e-15, atol=0)
    assert torch.allclose(Formulation("fe").per_run_cost(cost, terminal=terminal), cost.sum(1) + terminal,
                          rtol=1e-15, atol=0)
    assert torch.allclose(Formulation("fe").per_run_cost(cost), cost.sum(1), rtol=1e-15, atol=0)
    assert torch.allclose(Formulation("ih").per_run_cost(cost, 2), cost[:, 2:].mean(1), rtol=1e-14, atol=0)


def test_exits_and_burn_in():
    arrivals = torch.tensor([True, False, True])
    assert torch.equal(Formulation("fe").exits(arrivals), arrivals)
    for f in (Formulation("ihd", GAMMA), Formulation("ih")):
        assert not bool(f.exits(arrivals).any())
    assert Formulation("ih").burn_in(30) == 30 and Formulation("fe").burn_in(30) == 0
    assert Formulation("ihd", 0.99).horizon_for(1e-3) == math.ceil(math.log(1e-3) / math.log(0.99))


def test_coercion():
    f = Formulation("ihd", GAMMA)
    assert Formulation.of(f) is f and Formulation.of(f, GAMMA) is f
    assert Formulation.of("ihd", GAMMA) == f and Formulation.of("fe", GAMMA) == Formulation("fe")
    with pytest.raises(ValueError, match="disagrees"):
        Formulation.of(f, 0.5)
    with pytest.raises(ValueError, match="unknown formulation 'xyz'"):
        Formulation.of("xyz")
    from nmdp_torch.config.formulations import FormulationName
    assert Formulation(FormulationName.ih).name == "ih" and str(Formulation("ih")) == "ih"


def test_a_leftover_string_comparison_fails_loudly():
    with pytest.raises(TypeError, match="attributes"):
        Formulation("fe") == "fe"   # noqa: B015
