"""Reference optima of MuJoCo NMDPs, found independently of the policy-gradient code:
multi-start open-loop trajectory optimisation on MuJoCo's own derivatives (docs/MATH.md §3).

The noiseless rollout of any deterministic policy is one open-loop command sequence, so the best
noiseless open-loop cost J* = min_{c_0..c_{T-1} in the command box} S bounds every policy's
noiseless cost from below. It is found by *shooting*:

* the gradient of S with respect to the commands by the adjoint recursion on the linearised
  dynamics A_t, B_t = ``mujoco.mjd_transitionFD`` (centred finite differences of mj_step),
  λ_T = ∇Φ(x_T), λ_t = dt ∇_x ℓ_t + A_tᵀ λ_{t+1}, ∇_{c_t} S = (dt ∇_u ℓ_t + B_tᵀ λ_{t+1}) du/dc;
  the cost's own derivatives by torch autograd;
* iLQR (:func:`ilqr`: the same A_t, B_t, the cost's exact Hessians, commands kept in the box
  by c = mid + h tanh(w)) from many starts (near zero, constant, random uniform, random smooth
  and bang-bang sequences), the best few polished by L-BFGS-B shooting with the adjoint
  gradient within the box: open-loop starts find local optima, so the number of starts and the
  number of distinct optima found are reported;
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
        transition_derivatives(model, d, eps, A[t], B[t])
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


class _Squash:
    """c = mid + h tanh(w) per actuator (bounded commands; identity where unbounded)."""

    def __init__(self, problem: MuJoCoNMDP):
        lo, hi = problem.ctrl_low.numpy(), problem.ctrl_high.numpy()
        self.bounded = np.isfinite(lo) & np.isfinite(hi)
        self.mid = np.where(self.bounded, (lo + hi) / 2, 0.0)
        self.h = np.where(self.bounded, (hi - lo) / 2, 1.0)

    def c(self, w):
        return np.where(self.bounded, self.mid + self.h * np.tanh(w), w)

    def w(self, c):
        z = np.clip((c - self.mid) / self.h, -1 + 1e-9, 1 - 1e-9)
        return np.where(self.bounded, np.arctanh(z), c)


def transition_derivatives(model, d, eps: float, A: np.ndarray, B: np.ndarray) -> None:
    """A = ∂x'/∂x, B = ∂x'/∂u of one mj_step at d's state and ctrl: MuJoCo's ``mjd_transitionFD``
    (centred), or our own central differences under RK4, which it refuses."""
    if model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
        _transition_fd_rk4(model, d, eps, A, B)
    else:
        mujoco.mjd_transitionFD(model, d, eps, True, A, B, None, None)


def _transition_fd_rk4(model, d, eps: float, A: np.ndarray, B: np.ndarray) -> None:
    """A = ∂x'/∂x, B = ∂x'/∂u of one mj_step by central differences (``mjd_transitionFD`` refuses
    RK4). Hinge and slide joints only (the problem layer's models), so qpos is its own tangent."""
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
    saved = np.empty(mujoco.mj_stateSize(model, full))
    mujoco.mj_getState(model, d, saved, full)
    ctrl = d.ctrl.copy()
    scratch = mujoco.MjData(model)
    nq, nv = model.nq, model.nv

    def step(dx=None, du=None):
        mujoco.mj_setState(model, scratch, saved, full)
        scratch.ctrl[:] = ctrl if du is None else ctrl + du
        if dx is not None:
            scratch.qpos[:] += dx[:nq]
            scratch.qvel[:] += dx[nq:]
        mujoco.mj_step(model, scratch)
        return np.concatenate([scratch.qpos, scratch.qvel])

    for i in range(nq + nv):
        e = np.zeros(nq + nv)
        e[i] = eps
        A[:, i] = (step(dx=e) - step(dx=-e)) / (2 * eps)
    for j in range(model.nu):
        e = np.zeros(model.nu)
        e[j] = eps
        B[:, j] = (step(du=e) - step(du=-e)) / (2 * eps)


def _rollout(problem: MuJoCoNMDP, d, w, sq, derivatives: bool, x_ref=None, K=None, eps: float = 1e-6):
    """Simulate T steps from the start with commands c(w_t) (+ K_t (x_t − x_ref_t) if given);
    returns states (T+1, n), the w used (T, m), and A, B (w.r.t. the applied input) if asked."""
    model, T, m, nq, nv = problem.model, problem.horizon, problem.m, problem.nq, problem.nv
    mujoco.mj_resetData(model, d)
    d.qpos[:] = problem.init_qpos.numpy()
    d.qvel[:] = problem.init_qvel.numpy()
    x = np.zeros((T + 1, nq + nv))
    x[0, :nq], x[0, nq:] = d.qpos, d.qvel
    ws = np.array(w, dtype=float, copy=True)
    nx = 2 * nv + model.na
    A = np.zeros((T, nx, nx)) if derivatives else None
    B = np.zeros((T, nx, m)) if derivatives else None
    for t in range(T):
        if K is not None:
            ws[t] = w[t] + K[t] @ (x[t] - x_ref[t])
        c = torch.as_tensor(sq.c(ws[t]), dtype=D)
        d.ctrl[:] = problem.apply(c).numpy()
        if derivatives:
            transition_derivatives(model, d, eps, A[t], B[t])
        mujoco.mj_step(model, d)
        x[t + 1, :nq], x[t + 1, nq:] = d.qpos, d.qvel
    return x, ws, A, B


def _cost_terms(problem: MuJoCoNMDP, sq: _Squash, x: np.ndarray, w: np.ndarray, second: bool):
    """Total S and, if asked, per-step gradients/Hessians of ℓ_t(x, w) and of Φ(x_T) (torch.func)."""
    from torch.func import grad, hessian, vmap
    nq, dt = problem.nq, problem.dt
    mid, h, bounded = (torch.tensor(a, dtype=D) for a in (sq.mid, sq.h, sq.bounded.astype(float)))

    def step(xt, wt):
        c = torch.where(bounded > 0, mid + h * torch.tanh(wt), wt)
        return dt * problem.cost_fn(xt[:nq], xt[nq:], problem.apply(c))

    def final(xT):
        return problem.terminal_fn(xT[:nq], xT[nq:]) if problem.terminal_fn is not None else (xT * 0).sum()

    X, W = torch.tensor(x, dtype=D), torch.tensor(w, dtype=D)
    T = W.shape[0]
    S = float(vmap(step)(X[:T], W).sum() + final(X[T]))
    if not second:
        return S, None
    gx, gw = vmap(grad(step, argnums=(0, 1)))(X[:T], W)
    H = vmap(hessian(step, argnums=(0, 1)))(X[:T], W)
    fx, fxx = grad(final)(X[T]), hessian(final)(X[T])
    return S, (gx.numpy(), gw.numpy(), H[0][0].numpy(), H[1][1].numpy(), H[1][0].numpy(), fx.numpy(), fxx.numpy())


def ilqr(problem: MuJoCoNMDP, c0: np.ndarray, iterations: int = 200, tol: float = 1e-9) -> tuple[float, np.ndarray, int]:
    """iLQR (Gauss–Newton on the dynamics: A_t, B_t from ``mjd_transitionFD``, the cost's exact
    Hessians) on the bounded commands c = mid + h tanh(w), Levenberg–Marquardt regularised,
    backtracking on the true cost. Returns (S, commands (T, m), iterations)."""
    T, m, nv = problem.horizon, problem.m, problem.nv
    sq = _Squash(problem)
    d = mujoco.MjData(problem.model)
    w = sq.w(np.asarray(c0, dtype=float).reshape(T, m))
    x, w, A, B = _rollout(problem, d, w, sq, True)
    S, terms = _cost_terms(problem, sq, x, w, True)
    mu, it = 1e-6, 0
    for it in range(1, iterations + 1):
        gx, gw, lxx, lww, lwx, fx, fxx = terms
        dudw = np.zeros((T, m))
        for t in range(T):                          # chain rule: the dynamics take the applied input
            c = torch.as_tensor(sq.c(w[t]), dtype=D).requires_grad_(True)
            dc = np.where(sq.bounded, sq.h * (1 - np.tanh(w[t]) ** 2), 1.0)
            du = (1 - (problem.apply(c) / problem.u_max) ** 2).detach().numpy() if problem.u_max is not None else 1.0
            dudw[t] = dc * du
        Bw = B[:, :2 * nv, :] * dudw[:, None, :]
        Ax = A[:, :2 * nv, :2 * nv]
        while True:
            Vx, Vxx = fx.copy(), fxx.copy()
            kk, KK, ok, dV = np.zeros((T, m)), np.zeros((T, m, 2 * nv)), True, 0.0
            for t in range(T - 1, -1, -1):
                Qx = gx[t] + Ax[t].T @ Vx
                Qu = gw[t] + Bw[t].T @ Vx
                Qxx = lxx[t] + Ax[t].T @ Vxx @ Ax[t]
                Quu = lww[t] + Bw[t].T @ Vxx @ Bw[t] + mu * np.eye(m)
                Qux = lwx[t] + Bw[t].T @ Vxx @ Ax[t]
                try:
                    L = np.linalg.cholesky(Quu)
                except np.linalg.LinAlgError:
                    ok = False
                    break
                kk[t] = -np.linalg.solve(Quu, Qu)
                KK[t] = -np.linalg.solve(Quu, Qux)
                dV += float(Qu @ kk[t])
                Vx = Qx + KK[t].T @ Quu @ kk[t] + KK[t].T @ Qu + Qux.T @ kk[t]
                Vxx = Qxx + KK[t].T @ Quu @ KK[t] + KK[t].T @ Qux + Qux.T @ KK[t]
                Vxx = (Vxx + Vxx.T) / 2
            if ok:
                break
            mu = max(mu * 10, 1e-6)
            if mu > 1e10:
                return S, sq.c(w), it
        accepted = False
        for alpha in (1.0, 0.5, 0.25, 0.1, 0.03, 0.01):
            xn, wn, _, _ = _rollout(problem, d, w + alpha * kk, sq, False, x_ref=x, K=KK)
            Sn, _ = _cost_terms(problem, sq, xn, wn, False)
            if Sn < S:
                accepted = True
                break
        if not accepted:
            mu = max(mu * 10, 1e-6)
            if mu > 1e10:
                break
            continue
        mu = max(mu / 3, 1e-9)
        improvement = S - Sn
        x, w, A, B = _rollout(problem, d, wn, sq, True)
        S, terms = _cost_terms(problem, sq, x, w, True)
        if improvement < tol * max(1.0, abs(S)):
            break
    return S, sq.c(w), it


def _starts(problem: MuJoCoNMDP, n: int, seed: int) -> list[np.ndarray]:
    """n initial command sequences (T, m) within the bounds: zero, then random constant, uniform,
    smooth (a few random sinusoids) and bang-bang ones in turn."""
    T, m = problem.horizon, problem.m
    lo, hi = problem.ctrl_low.numpy(), problem.ctrl_high.numpy()
    lo = np.where(np.isfinite(lo), lo, -10.0)
    hi = np.where(np.isfinite(hi), hi, 10.0)
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / T
    out = [np.clip(rng.normal(0.0, 0.05, (T, m)) * (hi - lo), lo, hi)]   # near zero (not exactly: an equilibrium)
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


def optimise(problem: MuJoCoNMDP, starts: int = 16, seed: int = 0, maxiter: int = 300,
             polish: int = 3, progress: bool = False) -> dict:
    """Multi-start iLQR, the ``polish`` best then refined by L-BFGS-B shooting in the command
    box; returns the best sequence, its cost replayed through mj_step, and a summary."""
    from scipy.optimize import minimize

    T, m = problem.horizon, problem.m
    lo, hi = problem.ctrl_low.numpy(), problem.ctrl_high.numpy()
    bounds = [(None if not np.isfinite(lo[j]) else float(lo[j]), None if not np.isfinite(hi[j]) else float(hi[j]))
              for _ in range(T) for j in range(m)]
    results = []
    t0 = time.perf_counter()
    for i, x0 in enumerate(_starts(problem, starts, seed)):
        S, c, it = ilqr(problem, x0, iterations=maxiter)
        results.append([S, c, it])
        if progress:
            print(f"start {i}: iLQR S = {S:.6f} ({it} iterations, {time.perf_counter() - t0:.0f} s)", flush=True)
    order = np.argsort([r[0] for r in results])
    for i in order[:polish]:
        fun = lambda x: (lambda J, g: (J, g.reshape(-1)))(*shooting_gradient(problem, x.reshape(T, m)))
        r = minimize(fun, results[i][1].reshape(-1), jac=True, method="L-BFGS-B", bounds=bounds,
                     options={"maxiter": 500, "maxfun": 1000, "ftol": 1e-13, "gtol": 1e-8})
        if r.fun < results[i][0]:
            results[i][0], results[i][1] = float(r.fun), r.x.reshape(T, m)
        if progress:
            print(f"polished start {i}: S = {results[i][0]:.6f}", flush=True)
    costs = np.array([r[0] for r in results])
    best = int(np.argmin(costs))
    controls = np.asarray(results[best][1])
    replay = float(problem.open_loop_cost(torch.tensor(controls, dtype=D).unsqueeze(0))[0])
    return {"J_star": replay, "J_optimiser": float(costs[best]), "controls": controls.tolist(),
            "method": f"multi-start iLQR ({maxiter} iterations max) + L-BFGS-B polish of the best {polish}",
            "starts": int(starts), "seed": int(seed), "maxiter": int(maxiter),
            "start_costs": costs.tolist(), "distinct_optima": distinct_optima(costs),
            "best_count": int((costs <= costs[best] * (1 + 1e-3)).sum()),
            "projected_gradient": projected_gradient(problem, controls),
            "settings": problem.settings(), "wall_time_s": time.perf_counter() - t0}


def merge(problem: MuJoCoNMDP, refs: list[dict], polish_iterations: int = 3000) -> dict:
    """Several runs of :func:`optimise` (other seeds) as one: all their starts, the best sequence
    polished again by L-BFGS-B (``polish_iterations``) and replayed through mj_step."""
    from scipy.optimize import minimize

    T, m = problem.horizon, problem.m
    for r in refs:
        if r["settings"] != problem.settings():
            raise ValueError("merge: the runs were made for other settings")
    best = min(refs, key=lambda r: r["J_star"])
    lo, hi = problem.ctrl_low.numpy(), problem.ctrl_high.numpy()
    bounds = [(float(lo[j]) if np.isfinite(lo[j]) else None, float(hi[j]) if np.isfinite(hi[j]) else None)
              for _ in range(T) for j in range(m)]
    fun = lambda x: (lambda J, g: (J, g.reshape(-1)))(*shooting_gradient(problem, x.reshape(T, m)))
    r = minimize(fun, np.asarray(best["controls"]).reshape(-1), jac=True, method="L-BFGS-B", bounds=bounds,
                 options={"maxiter": polish_iterations, "maxfun": 2 * polish_iterations, "ftol": 1e-15, "gtol": 1e-9})
    controls = r.x.reshape(T, m) if r.fun < best["J_optimiser"] else np.asarray(best["controls"])
    costs = np.concatenate([np.asarray(x["start_costs"]) for x in refs])
    J = float(problem.open_loop_cost(torch.tensor(controls, dtype=D).unsqueeze(0))[0])
    costs[np.argmin(costs)] = min(J, costs.min())
    return {**best, "J_star": J, "J_optimiser": float(min(r.fun, best["J_optimiser"])), "controls": controls.tolist(),
            "starts": int(sum(x["starts"] for x in refs)), "seed": [x["seed"] for x in refs],
            "start_costs": costs.tolist(), "distinct_optima": distinct_optima(costs),
            "best_count": int((costs <= J * (1 + 1e-3)).sum()),
            "projected_gradient": projected_gradient(problem, controls),
            "wall_time_s": float(sum(x["wall_time_s"] for x in refs))}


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
def reference_path(model_name: str, actuator: str = "linear") -> str:
    """Where the reference of a shipped model ships: ``<model>_reference.json``, and
    ``<model>_<actuator>_reference.json`` for another actuator (the tanh motor's optimum differs)."""
    tag = "" if actuator == "linear" else f"_{actuator}"
    return str(resources.files("nmdp_torch") / "assets" / "mujoco" / f"{model_name}{tag}_reference.json")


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
    path = path or reference_path(problem.model_name, problem.actuator)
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
    ap.add_argument("--maxiter", type=int, default=300)
    ap.add_argument("--merge", nargs="+", default=None, help="combine earlier runs' JSON files (no new starts)")
    ap.add_argument("--out", default=None, help="default: nmdp_torch/assets/mujoco/<model>_reference.json")
    args = ap.parse_args(argv)
    config.register()
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "conf")
    with initialize_config_dir(config_dir=root, version_base=None):
        cfg = compose("train", overrides=[f"problem={args.task}", *args.overrides])
    torch.set_num_threads(1)
    problem = build_mujoco_problem(cfg.problem)
    if args.merge:
        refs = []
        for f in args.merge:
            with open(f) as fh:
                refs.append(json.load(fh))
        ref = merge(problem, refs)
    else:
        ref = optimise(problem, starts=args.starts, seed=args.seed, maxiter=args.maxiter, progress=True)
    out = args.out or reference_path(problem.model_name, problem.actuator)
    with open(out, "w") as f:
        json.dump(ref, f, indent=1)
    print(f"J* = {ref['J_star']:.6f} (optimiser {ref['J_optimiser']:.6f}), {ref['distinct_optima']} distinct optima "
          f"over {ref['starts']} starts, projected gradient {ref['projected_gradient']:.2e}; wrote {out}")


if __name__ == "__main__":
    main()
