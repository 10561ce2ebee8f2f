"""Reference optima of MuJoCo NMDPs, found independently of the policy-gradient code:
multi-start open-loop trajectory optimisation on MuJoCo's own derivatives (docs/MATH.md §3).

The noiseless rollout of any deterministic policy is one open-loop command sequence, so the best
noiseless open-loop cost J* = min_{c_0..c_{T-1} in the command box} S bounds every policy's
noiseless cost from below. It is found by *shooting*:

* the gradient of S with respect to the commands by the adjoint recursion on the linearised
  dynamics A_t, B_t = ``mujoco.mjd_transitionFD`` (centred finite differences of mj_step),
  λ_T = ∇Φ(x_T), λ_t = dt ∇_x ℓ_t + A_tᵀ λ_{t+1}, ∇_{c_t} S = (dt ∇_u ℓ_t + B_tᵀ λ_{t+1}) du/dc;
  the cost's own derivatives by torch autograd;
* L-BFGS-B (scipy) within the command bounds, from many starts (zero, constant, random
  uniform, random smooth and bang-bang sequences): open-loop starts find local optima, so the
  number of starts and the number of distinct optima found are reported;
* the best sequence replayed through ``mj_step`` (``mujoco.rollout``) to confirm its cost.

    python -m nmdp_torch.exact.trajopt cartpole --starts 32        # writes assets/mujoco/cartpole_reference.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from importlib import resources
from typing import Optional

import mujoco
import numpy as np
import torch

from ..problems.mujoco_nmdp import MuJoCoNMDP

D = torch.float64


def shooting_gradient(problem: MuJoCoNMDP, commands: np.ndarray, eps: float = 1e-6) -> tuple[float, np.ndarray]:
    """S and ∇_c S (T, m) of the noiseless open-loop command sequence ``commands`` (T, m)."""
    model, T, m, nv = problem.model, problem.horizon, problem.m, problem.nv
    c = torch.as_tensor(commands, dtype=D).reshape(T, m)
    u = problem.apply(c)
    d = mujoco.MjData(model)
    d.qpos[:] = problem.init_qpos.numpy()
    d.qvel[:] = problem.init_qvel.numpy()
    nx = 2 * nv + model.na
    A = np.zeros((T, nx, nx))
    B = np.zeros((T, nx, m))
    qpos = np.zeros((T + 1, problem.nq))
    qvel = np.zeros((T + 1, nv))
    qpos[0], qvel[0] = d.qpos, d.qvel
    un = u.numpy()
    for t in range(T):
        d.ctrl[:] = un[t]
        mujoco.mjd_transitionFD(model, d, eps, True, A[t], B[t], None, None)
        mujoco.mj_step(model, d)
        qpos[t + 1], qvel[t + 1] = d.qpos, d.qvel
    q = torch.tensor(qpos, dtype=D, requires_grad=True)
    v = torch.tensor(qvel, dtype=D, requires_grad=True)
    uu = u.detach().clone().requires_grad_(True)
    S = problem.dt * problem.cost_fn(q[:T], v[:T], uu).sum()
    if problem.terminal_fn is not None:
        S = S + problem.terminal_fn(q[T], v[T])
    gq, gv, gu = (torch.zeros_like(x) if g is None else g
                  for g, x in zip(torch.autograd.grad(S, (q, v, uu), allow_unused=True), (q, v, uu)))
    lx = torch.cat([gq, gv], -1).numpy()                     # (T+1, 2nv): ∂S/∂x_t (direct)
    lam = lx[T]
    grad = np.zeros((T, m))
    gu = gu.numpy()
    for t in range(T - 1, -1, -1):
        grad[t] = gu[t] + B[t][:2 * nv].T @ lam
        lam = lx[t] + A[t][:2 * nv, :2 * nv].T @ lam
    if problem.u_max is not None:                            # tanh actuator: du/dc
        grad = grad * (1 - (u / problem.u_max) ** 2).numpy()
    return float(S.detach()), grad


def _starts(problem: MuJoCoNMDP, n: int, seed: int) -> list[np.ndarray]:
    """n initial command sequences (T, m) within the bounds: zero, then random constant, uniform,
    smooth (a few random sinusoids) and bang-bang ones in turn."""
    T, m = problem.horizon, problem.m
    lo, hi = problem.ctrl_low.numpy(), problem.ctrl_high.numpy()
    lo = np.where(np.isfinite(lo), lo, -10.0)
    hi = np.where(np.isfinite(hi), hi, 10.0)
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / T
    out = [np.clip(np.zeros((T, m)), lo, hi)]
    kinds = ["uniform", "smooth", "bang", "constant"]
    for i in range(1, n):
        kind = kinds[i % len(kinds)]
        if kind == "uniform":
            x = rng.uniform(lo, hi, (T, m))
        elif kind == "smooth":
            f = rng.uniform(0.5, 4.0, (3, m))
            ph = rng.uniform(0, 2 * np.pi, (3, m))
            a = rng.uniform(0.2, 1.0, (3, m))
            x = (a[None] * np.sin(2 * np.pi * f[None] * t[..., None] * T * problem.dt / 2 + ph[None])).sum(1)
            x = (lo + hi) / 2 + (hi - lo) / 2 * np.tanh(x)
        elif kind == "bang":
            switches = np.sort(rng.uniform(0, T, (rng.integers(2, 8),)))
            sign = np.where((np.searchsorted(switches, np.arange(T)) % 2) == 0, 1.0, -1.0)[:, None]
            x = np.where(sign > 0, hi, lo) * rng.uniform(0.5, 1.0, (1, m))
        else:
            x = np.full((T, m), 0.0) + rng.uniform(lo, hi, (1, m))
        out.append(np.clip(x, lo, hi))
    return out


def optimise(problem: MuJoCoNMDP, starts: int = 16, seed: int = 0, maxiter: int = 400,
             progress: bool = False) -> dict:
    """Multi-start L-BFGS-B shooting; returns the best sequence, its replayed cost and a summary."""
    from scipy.optimize import minimize

    T, m = problem.horizon, problem.m
    lo, hi = problem.ctrl_low.numpy(), problem.ctrl_high.numpy()
    bounds = [(None if not np.isfinite(lo[j]) else float(lo[j]), None if not np.isfinite(hi[j]) else float(hi[j]))
              for _ in range(T) for j in range(m)]
    results = []
    t0 = time.perf_counter()
    for i, x0 in enumerate(_starts(problem, starts, seed)):
        fun = lambda x: (lambda J, g: (J, g.reshape(-1)))(*shooting_gradient(problem, x.reshape(T, m)))
        r = minimize(fun, x0.reshape(-1), jac=True, method="L-BFGS-B", bounds=bounds,
                     options={"maxiter": maxiter, "maxfun": 2 * maxiter, "ftol": 1e-12, "gtol": 1e-7})
        results.append((float(r.fun), r.x.reshape(T, m), int(r.nit)))
        if progress:
            print(f"start {i}: S = {r.fun:.6f} ({r.nit} iterations, {time.perf_counter() - t0:.0f} s)", flush=True)
    costs = np.array([r[0] for r in results])
    best = int(np.argmin(costs))
    controls = results[best][1]
    replay = float(problem.open_loop_cost(torch.tensor(controls, dtype=D).unsqueeze(0))[0])
    return {"J_star": replay, "J_optimiser": float(costs[best]), "controls": controls.tolist(),
            "starts": int(starts), "seed": int(seed), "maxiter": int(maxiter),
            "start_costs": costs.tolist(), "distinct_optima": distinct_optima(costs),
            "projected_gradient": projected_gradient(problem, controls),
            "settings": problem.settings(), "wall_time_s": time.perf_counter() - t0}


def distinct_optima(costs, rel: float = 1e-3) -> int:
    """How many different local optima the starts reached (costs equal to ``rel`` count as one)."""
    vals = np.sort(np.asarray(costs, dtype=float))
    n, last = 0, None
    for v in vals:
        if last is None or abs(v - last) > rel * max(abs(last), 1e-12):
            n += 1
            last = v
    return n


def projected_gradient(problem: MuJoCoNMDP, controls) -> float:
    """max |∇S| over the commands not at an active bound (first-order optimality in the box)."""
    c = np.asarray(controls, dtype=float)
    _, g = shooting_gradient(problem, c)
    lo, hi = problem.ctrl_low.numpy(), problem.ctrl_high.numpy()
    free = ~(((c <= lo + 1e-9) & (g > 0)) | ((c >= hi - 1e-9) & (g < 0)))
    return float(np.abs(g[free]).max()) if free.any() else 0.0


# ---------------------------------------------------------------------- the cache
def reference_path(model_name: str) -> str:
    return str(resources.files("nmdp_torch") / "assets" / "mujoco" / f"{model_name}_reference.json")


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        if a is None or b is None:
            return a is b
        return math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=1e-12) or (
            math.isinf(float(a)) and float(a) == float(b))
    return a == b


def load_reference(problem: MuJoCoNMDP, path: Optional[str] = None) -> Optional[dict]:
    """The cached reference of this problem if its settings match, else None."""
    path = path or reference_path(problem.model_name)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        ref = json.load(f)
    mine = problem.settings()
    saved = ref.get("settings", {})
    if set(saved) != set(mine) or not all(_same(saved[k], mine[k]) for k in mine):
        return None
    return ref


def main(argv=None) -> None:
    from hydra import compose, initialize_config_dir

    from .. import config
    from ..problems.mujoco_nmdp import build_mujoco_problem

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task", help="a conf/problem yaml (cartpole, acrobot, arm2, ...)")
    ap.add_argument("overrides", nargs="*", help="problem.* overrides, e.g. problem.horizon=100")
    ap.add_argument("--starts", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--maxiter", type=int, default=400)
    ap.add_argument("--out", default=None, help="default: nmdp_torch/assets/mujoco/<model>_reference.json")
    args = ap.parse_args(argv)
    config.register()
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "conf")
    with initialize_config_dir(config_dir=root, version_base=None):
        cfg = compose("train", overrides=[f"problem={args.task}", *args.overrides])
    torch.set_num_threads(1)
    problem = build_mujoco_problem(cfg.problem)
    ref = optimise(problem, starts=args.starts, seed=args.seed, maxiter=args.maxiter, progress=True)
    out = args.out or reference_path(problem.model_name)
    with open(out, "w") as f:
        json.dump(ref, f, indent=1)
    print(f"J* = {ref['J_star']:.6f} (optimiser {ref['J_optimiser']:.6f}), {ref['distinct_optima']} distinct optima "
          f"over {ref['starts']} starts, projected gradient {ref['projected_gradient']:.2e}; wrote {out}")


if __name__ == "__main__":
    main()
