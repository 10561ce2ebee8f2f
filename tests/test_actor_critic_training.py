"""The infinite-horizon trainer reaches the known optimum (MATH.md §2 ground truth)."""

from __future__ import annotations

import pytest

from conftest import compose
from nmdp_torch.trainers import build_trainer


def train(tmp_path, *overrides):
    cfg = compose(*overrides, "progress=false", "checkpoint_every=100000")
    trainer = build_trainer(cfg, str(tmp_path))
    return trainer.fit()


@pytest.mark.parametrize("form", ["fe", "ihd", "ih"])
@pytest.mark.parametrize("problem", ["problem=random_graph", "problem=grid problem.layout=rooms"])
def test_exact_critic_reaches_the_optimum_from_zero(tmp_path, form, problem):
    m = train(tmp_path, *problem.split(), f"formulation={form}", "critic=exact", "algo.iterations=40")
    assert m["relative_gap"] <= 1e-6, m
    assert m["iterations"] < 40   # stops early at the optimum (the line search finds no decrease)


@pytest.mark.parametrize("form", ["fe", "ihd"])
def test_sampled_lstd_reaches_one_percent_on_a_10x10_grid(tmp_path, form):
    """The default budget (conf/algo/actor_critic.yaml) from f = 0."""
    m = train(tmp_path, "problem=grid", f"formulation={form}", "critic=lstd")
    assert m["relative_gap"] <= 0.01, m
    assert m["samples"] > 0


def test_lbfgs_with_exact_gradients_improves_but_stalls_on_plateaus(tmp_path):
    """Documented behaviour: L-BFGS on the table tilt makes fast initial progress, then
    softmax plateaus leave it percent-level short (the natural gradient does not stall)."""
    m = train(tmp_path, "critic=exact", "algo.optimizer=lbfgs", "algo.iterations=60")
    assert 1e-4 < m["relative_gap"] < 0.1


def test_mlp_tilt_with_exact_critic_approaches_the_optimum(tmp_path):
    m = train(tmp_path, "problem=random_graph", "formulation=ihd", "policy=mlp", "critic=exact",
              "algo.iterations=25")
    assert m["relative_gap"] < 0.02, m


def test_state_value_estimator_trains_an_edge_policy(tmp_path):
    m = train(tmp_path, "problem=random_graph", "formulation=ihd", "policy=edge", "critic=exact",
              "algo.estimator=state_value", "algo.optimizer=adam", "algo.lr=0.3", "algo.iterations=60")
    assert m["relative_gap"] < 0.05, m


def test_nmdp_cost_with_weight_decay_approaches_the_infimum(tmp_path):
    """With only a state cost the tilted family does not attain its infimum (MATH.md §5);
    an L2 penalty keeps f bounded and the gap small but positive."""
    gaps = []
    for wd in (1e-2, 1e-3):
        m = train(tmp_path, "problem=random_graph", "problem.cost_type=nmdp", "formulation=ihd",
                  "critic=exact", f"algo.weight_decay={wd}", "algo.optimizer=adam", "algo.lr=0.5",
                  "algo.iterations=100")
        assert m["optimum_attained_by_family"] is False
        gaps.append(m["relative_gap"])
    assert 0 < gaps[1] < gaps[0] and gaps[1] < 0.06, gaps
