"""Ground truth for the pendulum: the optimal noiseless cost J* (docs/MATH.md §3).

Two stages:

1. **Dynamic programming** on an (α, ω) grid, time-varying (T value functions), noise-free:
   V_T = 0,  V_t(x) = min_u dt[(1 + cos α) + c u²] + V_{t+1}(f(x, u)),  u on a grid in
   [−u_max, u_max], f the exact Euler step, V_{t+1} read by bilinear interpolation (periodic in α,
   clamped in ω). A greedy forward pass through the V_t gives an open-loop control sequence.
2. **Open-loop shooting**: the T controls refined by L-BFGS-B (L-BFGS with the box
   |u_t| <= u_max) on the exact noiseless cost (autograd through the analytic Euler step,
   float64), started from the DP sequence. The result is checked by a MuJoCo rollout and by
   its first-order (KKT) residual.

Any policy's noiseless rollout is one open-loop control sequence of this deterministic system, so
J* is a lower bound on every policy's noiseless cost (up to L-BFGS finding the global optimum,
which the DP start is there to make likely).

The result is cached in ``nmdp_torch/assets/pendulum_reference.json`` (keyed on the problem
settings it depends on); recompute with

    python -m nmdp_torch.exact.pendulum_dp            # ~1 min on one core
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import torch

from ..problems.pendulum import PendulumProblem, asset_path, euler_step

REFERENCE_FILE = "pendulum_reference.json"


# ---------------------------------------------------------------------- the grid DP
class Grid:
    """A periodic-α × clamped-ω grid with bilinear interpolation."""

    def __init__(self, n_alpha: int, n_omega: int, omega_max: float):
        self.n_alpha, self.n_omega, self.omega_max = n_alpha, n_omega, omega_max
        self.alpha = -math.pi + 2 * math.pi * torch.arange(n_alpha, dtype=torch.float64) / n_alpha
        self.omega = torch.linspace(-omega_max, omega_max, n_omega, dtype=torch.float64)
        self.da = 2 * math.pi / n_alpha
        self.dw = 2 * omega_max / (n_omega - 1)

    def interp(self, V: torch.Tensor, alpha: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """V (n_alpha, n_omega) at arbitrary (α, ω) of one shape."""
        fa = torch.remainder(alpha + math.pi, 2 * math.pi) / self.da
        ia = torch.floor(fa)
        ta = fa - ia
        ia = ia.long() % self.n_alpha
        ib = (ia + 1) % self.n_alpha
        fw = ((omega.clamp(-self.omega_max, self.omega_max) + self.omega_max) / self.dw)
        iw = torch.floor(fw).clamp(0, self.n_omega - 2)
        tw = fw - iw
        iw = iw.long()
        Vf = V.reshape(-1)
        n = self.n_omega
        v00, v01 = Vf[ia * n + iw], Vf[ia * n + iw + 1]
        v10, v11 = Vf[ib * n + iw], Vf[ib * n + iw + 1]
        return (1 - ta) * ((1 - tw) * v00 + tw * v01) + ta * ((1 - tw) * v10 + tw * v11)


def step_cost(problem: PendulumProblem, alpha, u):
    return problem.dt * ((1 + torch.cos(alpha)) + problem.control_cost * u * u)


def solve_dp(problem: PendulumProblem, n_alpha: int = 256, n_omega: int = 241, omega_max: float = 12.0,
             n_u: int = 41, progress: bool = True) -> tuple[Grid, list[torch.Tensor]]:
    """Backward DP: the list V_0..V_T on the grid."""
    grid = Grid(n_alpha, n_omega, omega_max)
    A, W = torch.meshgrid(grid.alpha, grid.omega, indexing="ij")
    U = torch.linspace(-problem.u_max, problem.u_max, n_u, dtype=torch.float64)
    a, w, u = A.unsqueeze(-1), W.unsqueeze(-1), U
    a2, w2 = euler_step(a, w, u, problem.dt, problem.sim.inertia, problem.sim.mgl)
    cost = step_cost(problem, a, u)
    V = [torch.zeros(n_alpha, n_omega, dtype=torch.float64)]
    for t in reversed(range(problem.horizon)):
        Q = cost + grid.interp(V[0], a2, w2)
        V.insert(0, Q.min(-1).values)
        if progress and t % 20 == 0:
            print(f"  dp: t={t} V_t(x0)={float(grid.interp(V[0], torch.tensor(problem.alpha0), torch.tensor(problem.omega0))):.4f}",
                  file=sys.stderr, flush=True)
    return grid, V


def greedy_controls(problem: PendulumProblem, grid: Grid, V: list[torch.Tensor], n_u: int = 401) -> torch.Tensor:
    """Forward pass: u_t = argmin over a fine control grid of ℓ + V_{t+1}(f(x, u))."""
    U = torch.linspace(-problem.u_max, problem.u_max, n_u, dtype=torch.float64)
    a = torch.tensor(problem.alpha0, dtype=torch.float64)
    w = torch.tensor(problem.omega0, dtype=torch.float64)
    out = []
    for t in range(problem.horizon):
        a2, w2 = euler_step(a, w, U, problem.dt, problem.sim.inertia, problem.sim.mgl)
        q = step_cost(problem, a, U) + grid.interp(V[t + 1], a2, w2)
        u = U[int(torch.argmin(q))]
        out.append(u)
        a, w = euler_step(a, w, u, problem.dt, problem.sim.inertia, problem.sim.mgl)
    return torch.stack(out)


# ---------------------------------------------------------------------- shooting
def open_loop_cost(problem: PendulumProblem, u: torch.Tensor) -> torch.Tensor:
    """Exact noiseless cost of open-loop controls u (..., T) by the analytic Euler step (differentiable)."""
    a = torch.full(u.shape[:-1], problem.alpha0, dtype=torch.float64)
    w = torch.full(u.shape[:-1], problem.omega0, dtype=torch.float64)
    total = torch.zeros(u.shape[:-1], dtype=torch.float64)
    for t in range(problem.horizon):
        total = total + step_cost(problem, a, u[..., t])
        a, w = euler_step(a, w, u[..., t], problem.dt, problem.sim.inertia, problem.sim.mgl)
    return total


def refine_by_shooting(problem: PendulumProblem, u0: torch.Tensor, iterations: int = 20000) -> torch.Tensor:
    """L-BFGS-B (L-BFGS with the box |u_t| <= u_max) on the T open-loop controls, from u0,
    with exact gradients by autograd through the analytic Euler step."""
    from scipy.optimize import minimize

    def f(x):
        u = torch.tensor(x, dtype=torch.float64, requires_grad=True)
        loss = open_loop_cost(problem, u)
        loss.backward()
        return float(loss.detach()), u.grad.numpy().copy()

    x, best = u0.numpy(), float("inf")
    for _ in range(50):   # L-BFGS-B stops on a relative-reduction test long before KKT: restart
        res = minimize(f, x, jac=True, method="L-BFGS-B",
                       bounds=[(-problem.u_max, problem.u_max)] * problem.horizon,
                       options={"maxiter": iterations, "maxfun": 4 * iterations, "ftol": 1e-16,
                                "gtol": 1e-11, "maxcor": 50})
        x = res.x
        if best - res.fun < 1e-13:
            break
        best = res.fun
    return torch.tensor(x, dtype=torch.float64)


def kkt_residual(problem: PendulumProblem, u: torch.Tensor) -> float:
    """Largest violation of the box-constrained first-order conditions at u: |∂S/∂u_t| for
    interior controls, max(0, ∂S/∂u_t · sign u_t) for controls at the bound."""
    u = u.clone().requires_grad_(True)
    open_loop_cost(problem, u).backward()
    g = u.grad
    at_bound = u.detach().abs() >= problem.u_max - 1e-9
    inner = g[~at_bound].abs().max() if (~at_bound).any() else torch.tensor(0.0)
    outer = (g * torch.sign(u.detach()))[at_bound].clamp_min(0).max() if at_bound.any() else torch.tensor(0.0)
    return float(torch.maximum(inner, outer))


def mujoco_cost(problem: PendulumProblem, u: torch.Tensor) -> float:
    """The noiseless cost of open-loop controls by a MuJoCo rollout (torque recovered from states)."""
    alpha, omega = problem.sim.open_loop(problem.alpha0, problem.omega0, u.reshape(1, -1))
    torque = problem.recover_torque(alpha, omega)
    return float(problem.step_costs(alpha, torque).sum())


def compute_reference(problem: PendulumProblem, n_alpha: int = 256, n_omega: int = 241,
                      omega_max: float = 12.0, n_u: int = 41, progress: bool = True) -> dict:
    t0 = time.perf_counter()
    grid, V = solve_dp(problem, n_alpha, n_omega, omega_max, n_u, progress)
    J_grid = float(grid.interp(V[0], torch.tensor(problem.alpha0), torch.tensor(problem.omega0)))
    u_dp = greedy_controls(problem, grid, V)
    J_dp = float(open_loop_cost(problem, u_dp))
    u_star = refine_by_shooting(problem, u_dp)
    J_star = float(open_loop_cost(problem, u_star))
    J_mj = mujoco_cost(problem, u_star)
    residual = kkt_residual(problem, u_star)
    return {"settings": problem.settings(),
            "grid": {"n_alpha": n_alpha, "n_omega": n_omega, "omega_max": omega_max, "n_u": n_u},
            "J_dp_grid": J_grid, "J_dp_rollout": J_dp, "J_star": J_star, "J_star_mujoco": J_mj,
            "kkt_residual": residual,
            "controls": u_star.tolist(), "seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------------- the cache
def _matches(settings: dict, problem: PendulumProblem) -> bool:
    mine = problem.settings()
    return set(settings) == set(mine) and all(abs(float(settings[k]) - float(mine[k])) < 1e-12 for k in mine)


def load_reference(problem: PendulumProblem, path: str | None = None) -> dict | None:
    """The cached reference for these problem settings, or None (other settings: recompute)."""
    path = path or asset_path(REFERENCE_FILE)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        ref = json.load(f)
    return ref if _matches(ref["settings"], problem) else None


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-alpha", type=int, default=256)
    p.add_argument("--n-omega", type=int, default=241)
    p.add_argument("--omega-max", type=float, default=12.0)
    p.add_argument("--n-u", type=int, default=41)
    p.add_argument("--dt", type=float, default=0.05)
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--u-max", type=float, default=5.0)
    p.add_argument("--control-cost", type=float, default=0.01)
    p.add_argument("--out", default=asset_path(REFERENCE_FILE))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    problem = PendulumProblem(dt=args.dt, horizon=args.horizon, u_max=args.u_max,
                              control_cost=args.control_cost)
    ref = compute_reference(problem, args.n_alpha, args.n_omega, args.omega_max, args.n_u)
    with open(args.out, "w") as f:
        json.dump(ref, f, indent=1)
    print(f"J* = {ref['J_star']:.6f} (DP grid {ref['J_dp_grid']:.4f}, DP rollout {ref['J_dp_rollout']:.4f}, "
          f"MuJoCo check {ref['J_star_mujoco']:.6f}, KKT residual {ref['kkt_residual']:.1e}) in {ref['seconds']:.0f} s -> {args.out}")


if __name__ == "__main__":
    main()
