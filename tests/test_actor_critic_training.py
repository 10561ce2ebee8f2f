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


def _logged(tmp_path, tag):
    import glob

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    ea = EventAccumulator(glob.glob(str(tmp_path / "**" / "events.out.tfevents*"), recursive=True)[0]
                          .rsplit("/", 1)[0])
    ea.Reload()
    return [e.value for e in ea.Scalars(tag)]


@pytest.mark.parametrize("seed", [1, 4])
def test_default_run_never_logs_an_objective_below_the_optimum_or_walks_into_a_trap(tmp_path, seed):
    """The trap of docs/MATH.md §2a: seed 1 of the default run once stepped into a nearly absorbing corner
    (J = 2.4e5, and −7.5e19 from the old evaluator). Every logged J is ≥ J*, and none
    above the starting policy's."""
    m = train(tmp_path, f"seed={seed}")
    J = _logged(tmp_path, "objective")
    gap = _logged(tmp_path, "relative_gap")
    assert min(gap) >= -1e-12 and max(J) <= J[0] * (1 + 1e-9), (min(gap), max(J))
    assert m["relative_gap"] <= 0.01


def test_without_the_trap_guards_the_trap_is_reached_and_valued_honestly(tmp_path):
    """The guards are what keeps seed 1 out of the trap; without them the exact evaluation
    still reports the trapped policy's true, large J (never one below J*)."""
    train(tmp_path, "seed=1", "algo.min_escape=null", "algo.max_objective_ratio=null", "algo.iterations=12")
    J, gap = _logged(tmp_path, "objective"), _logged(tmp_path, "relative_gap")
    assert max(J) > 1e3 and min(gap) >= -1e-12


@pytest.mark.parametrize("form", ["fe", "ihd", "ih"])
def test_a_state_costing_1e12_does_not_stall_or_trap_the_trainer(tmp_path, form):
    """A 50-state ring with one absorbing state and one state of cost 1e12: the sampled
    gradient is ~1e12, so the natural step needs ~40 halvings to enter the trust region (it used
    to stop at 20 and take the too-long step unchecked: on the average cost it made a state never
    return, and the next exact evaluation raised; on IHD it ended 18 × J*)."""
    import numpy as np
    import scipy.sparse as sp
    n = 50
    P = sp.lil_matrix((n, n))
    P[0, 0] = 1.0
    for i in range(1, n):
        P[i, i - 1], P[i, (i + 1) % n], P[i, i] = 0.4, 0.4, 0.2
    P = P.tocsr()
    q = np.linspace(0.1, 1.0, n)
    q[9] = 1e12
    path = tmp_path / "ring.npz"
    np.savez(path, P0_indptr=P.indptr, P0_indices=P.indices, P0_data=P.data, q=q, mu0=np.full(n, 1 / n),
             terminal=np.arange(n) == 0)
    m = train(tmp_path, "problem=lmdp_file", f"problem.path={path}", f"formulation={form}", "algo.iterations=5")
    assert m["relative_gap"] < 1e-6
