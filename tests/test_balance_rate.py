"""The price of balancing (nmdp_torch/exact/balance.py, docs/MATH.md §11): the Riccati average cost of a
linear-Gaussian LMDP against the project's exact tabular solver, its floor, and the shipped tasks."""

import math

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.stats import norm

from nmdp_torch.exact.evaluation import NumericalError
from nmdp_torch.exact import lmdp as exact_lmdp
from nmdp_torch.errors import UserError
from nmdp_torch.exact.balance import balance_rate, gaussian_lmdp_rate
from nmdp_torch.problems import lmdp_tasks
from nmdp_torch.problems.mujoco_nmdp import load_mjcf
from nmdp_torch.problems.tabular import make_problem


def scalar_rate(a: float, Qs: float, w: float) -> float:
    """Closed form for x' = a x + ε, ε ~ N(0, w), q = ½ Qs x²: P solves w P² + (1 − Qs w − a²) P − Qs = 0."""
    b = 1 - Qs * w - a * a
    P = (-b + math.sqrt(b * b + 4 * w * Qs)) / (2 * w)
    return 0.5 * math.log1p(w * P)


def grid_lmdp_rate(a: float, Qs: float, w: float, L: float = 6.0, n: int = 1201) -> float:
    """c* of the average-cost LMDP x' = a x + ε on a fine grid (cell probabilities of N(a x, w)),
    solved by the exact tabular solver: an independent route to the same number."""
    x = np.linspace(-L, L, n)
    h = x[1] - x[0]
    edges = np.concatenate([[-np.inf], (x[:-1] + x[1:]) / 2, [np.inf]])
    s = math.sqrt(w)
    z = (edges[None, :] - a * x[:, None]) / s
    # each cell's mass from the near tail (Φ's difference near 1 would round the far cells to 0 and
    # leave the grid's ends absorbing: two closed classes, no single average cost)
    P = np.where(z[:, :-1] > 0, norm.sf(z[:, :-1]) - norm.sf(z[:, 1:]), norm.cdf(z[:, 1:]) - norm.cdf(z[:, :-1]))
    P[P < 1e-300] = 0.0
    P /= P.sum(1, keepdims=True)
    prob = make_problem(sp.csr_matrix(P), 0.5 * Qs * x ** 2, np.full(n, 1.0 / n), np.zeros(n, dtype=bool))
    sol = exact_lmdp.solve(prob, "ih")
    assert h < 0.02
    return float(sol.rho)


@pytest.mark.parametrize("a, Qs, w", [(1.08, 0.1, 0.02), (0.9, 1.0, 0.05), (1.2, 0.1, 0.02)])
def test_the_riccati_rate_is_the_exact_tabular_optimum_of_the_discretised_lmdp(a, Qs, w):
    rate = gaussian_lmdp_rate(np.array([[a]]), np.array([[1.0]]), np.array([[Qs]]), np.array([[w]]))
    assert rate.rho == pytest.approx(scalar_rate(a, Qs, w), rel=1e-10)
    assert rate.rho == pytest.approx(grid_lmdp_rate(a, Qs, w), rel=5e-4)      # the grid's own error


def test_holding_an_unstable_equilibrium_costs_at_least_its_unstable_exponents_however_small_q():
    rng = np.random.default_rng(0)
    A = np.diag([1.15, 1.05, 0.8]) + 0.05 * rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 2))
    W = np.diag([0.3, 0.1])
    floor = float(np.log(np.abs(np.linalg.eigvals(A))[np.abs(np.linalg.eigvals(A)) > 1]).sum())
    rates = [gaussian_lmdp_rate(A, B, s * np.eye(3), W) for s in (1.0, 1e-2, 1e-4, 1e-7)]
    assert all(r.kl_floor == pytest.approx(floor) for r in rates)
    assert all(r.rho >= floor - 1e-9 for r in rates)
    assert [r.rho for r in rates] == sorted([r.rho for r in rates], reverse=True)
    assert rates[-1].rho == pytest.approx(floor, abs=1e-4)
    assert rates[0].rho > floor + 0.05


def test_an_equilibrium_the_actuators_cannot_reach_is_refused():
    A = np.diag([1.1, 1.2])
    B = np.array([[1.0], [0.0]])           # the second unstable mode is not actuated
    with pytest.raises(NumericalError, match="cannot be held"):
        gaussian_lmdp_rate(A, B, np.eye(2), np.array([[1.0]]))


def test_shipped_cartpole_balances_for_less_than_it_costs_to_hang_or_swing_over():
    # docs/mujoco_lmdp.md: at the shipped q balancing costs ~0.11 per step, hanging 0.8 and the
    # learned swing-over of the q/4 task ~0.39 at this scale (its measured 0.093 state + 0.017 KL)
    rate = balance_rate(load_mjcf("cartpole"), lmdp_tasks.cartpole_q, [0.0, math.pi], 1.5)
    assert rate.kl_floor == pytest.approx(0.0794, abs=2e-3)     # the pole's unstable exponent × dt
    assert rate.kl_floor < rate.rho < 0.15
    assert rate.rho < 0.5 * float(lmdp_tasks.cartpole_q(*_state([0.0, 0.0])))


def test_acrobot_upright_costs_a_tenth_of_its_folded_pose():
    # the learner's plateau (lower link balanced on the hanging upper one) pays q = 1 per step in
    # state cost alone; holding both links up costs ~0.10 (docs/mujoco_lmdp.md): a local optimum
    model = load_mjcf("acrobot")
    up = balance_rate(model, lmdp_tasks.acrobot_q, [math.pi, 0.0], 0.4, dt=0.01)
    assert model.opt.timestep == 0.02          # the caller's model is left as it was
    fold_q = float(lmdp_tasks.acrobot_q(*_state([0.0, math.pi])))
    assert fold_q == pytest.approx(1.0)
    assert up.kl_floor < up.rho < 0.15 * fold_q


def _state(qpos):
    import torch
    return torch.tensor([qpos], dtype=torch.float64), torch.zeros(1, len(qpos), dtype=torch.float64)



def test_a_point_that_is_not_an_equilibrium_or_a_state_beyond_qpos_qvel_is_refused(tmp_path):
    # made-up inputs: the pole held sideways (gravity pulls it at once), and a model whose actuator
    # has an activation state (the linearisation's state would not be (qpos, qvel))
    with pytest.raises(UserError, match="not an equilibrium"):
        balance_rate(load_mjcf("cartpole"), lmdp_tasks.cartpole_q, [0.0, math.pi / 2], 1.5)
    xml = tmp_path / "act.xml"
    xml.write_text('<mujoco><worldbody><body><joint name="j" type="hinge" axis="0 1 0"/>'
                   '<geom type="capsule" fromto="0 0 0 0 0 -1" size=".05"/></body></worldbody>'
                   '<actuator><general joint="j" dyntype="filter" dynprm="0.1"/></actuator></mujoco>')
    with pytest.raises(UserError, match="activations"):
        balance_rate(load_mjcf(str(xml)), lambda q, v: (q ** 2).sum(-1), [0.0], 1.0)
