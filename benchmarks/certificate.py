#!/usr/bin/env python
"""The first-exit certificate (docs/MATH.md §10) against exact and discretised optima.

    python benchmarks/certificate.py [--parts tabular bias pendulum] [--reps 200]
                                     [--pendulum-rollouts 512] [--checkpoint CKPT] [--name certificate]

* ``tabular``: on first-exit grid worlds and random graphs, Ĵ* ± se from 10⁴ stratified rollouts
  of policies Π ∝ P0 exp(−λ f*) (λ = 0 is P0, λ = 1 is Π*) against the exact J*; ESS and the
  estimated against the true gap J(Π) − J*.
* ``bias``: one start state; the mean of Ĵ* over ``--reps`` repetitions at N = 10 … 10⁴ paths,
  its bias against J* (with the standard error of that mean) next to the second-order
  prediction se²/2, for several λ: the bias shrinks as O(1/N) and as Π → Π*.
* ``pendulum``: the pendulum LMDP (first exit) with tilts f = λ v*_grid (v* of the Δω = 0.2
  discretisation, bilinearly interpolated), the passive dynamics, and (``--checkpoint``) a
  trained policy; Ĵ* ± se from the ``cells`` evaluation rollouts against the discretised
  J* = 18.693 (Δω = 0.1); the trained policy at 512, 2048 and 8192 rollouts.
* ``cartpole`` (needs ``--cartpole-checkpoint``, any ``problem=cartpole_lmdp`` checkpoint, e.g. the
  IHD run that balances): cart-pole first exit into the upright set, where no discretisation is
  feasible. Any policy with P0's support is a proposal, so the trained tilt scaled by λ
  (``--lambdas``) certifies the FE optimum; Ĵ* ± se, ESS, exit fraction and J of each.
* ``grid_check`` (needs ``--checkpoint``): the trained tilt on the Δω = 0.2 discretisation, a table
  with exact J*, certified from 512 … 32 768 tabular rollouts (no candidates involved).

Prints tables and writes benchmarks/results/NAME.json.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from benchmarks._common import table, write_results  # noqa: E402
from nmdp_torch.exact import lmdp  # noqa: E402
from nmdp_torch.exact.evaluation import evaluate_policy  # noqa: E402
from nmdp_torch.problems.gridworld import grid_world  # noqa: E402
from nmdp_torch.problems.random_graph import random_graph  # noqa: E402
from nmdp_torch.rollouts.certificate import tabular_optimum_estimate, tabular_path_costs  # noqa: E402
from nmdp_torch.rollouts.tabular import sample_trajectories  # noqa: E402
from nmdp_torch.seeding import generator  # noqa: E402

TABULAR = {
    "grid10x10": lambda: grid_world(10, 10, formulation="fe"),
    "rooms11x11": lambda: grid_world(11, 11, layout="rooms", formulation="fe"),
    "random_graph200": lambda: random_graph(200, 4, seed=0, formulation="fe"),
}
LAMBDAS = (0.0, 0.3, 0.5, 0.7, 0.9, 1.0)


def show(rows: list[dict]) -> str:
    """The table with 5 significant digits (the shared printer keeps 3: too few for Ĵ* ± se)."""
    fmt = lambda v: (f"{v:.5g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}") if isinstance(v, float) else v
    return table([{k: fmt(v) for k, v in r.items()} for r in rows], list(rows[0]))


def tabular_part(num: int) -> list[dict]:
    rows = []
    for name, make in TABULAR.items():
        p = make().validate("fe")
        sol = lmdp.solve(p, "fe")
        for lam in LAMBDAS:
            log_pi = lmdp.tilted_log_pi(p, lam * sol.tilt)
            J = evaluate_policy(p, log_pi, "fe", None).objective
            t0 = time.perf_counter()
            est = tabular_optimum_estimate(p, log_pi, num, 100000, generator(0, "certificate", name, str(lam)))
            rows.append({"problem": name, "lambda": lam, "J_star": sol.objective, "estimate": est.estimate,
                         "se": est.stderr, "z": (est.estimate - sol.objective) / est.stderr if est.stderr > 1e-12 else None,
                         "ess_min": est.ess, "J": J, "gap_true": J - sol.objective,
                         "gap_est": J - est.estimate, "paths": est.paths, "unexited": est.unexited,
                         "seconds": time.perf_counter() - t0})
            print(show(rows[-1:]), flush=True)
    return rows


def bias_part(reps: int, Ns=(10, 100, 1000, 10000)) -> list[dict]:
    """Bias of Ĵ*(x0) from a single start, over ``reps`` independent repetitions per N."""
    rows = []
    for name, make in (("grid10x10_corner", lambda: grid_world(10, 10, formulation="fe", start="corner")),
                       ("random_graph200", lambda: random_graph(200, 4, seed=0, formulation="fe"))):
        p = make().validate("fe")
        sol = lmdp.solve(p, "fe")
        x0 = int(torch.nonzero(p.mu0)[0])
        for lam in (0.3, 0.5, 0.7, 0.9, 1.0):
            log_pi = lmdp.tilted_log_pi(p, lam * sol.tilt)
            for N in Ns:
                R = max(20, min(reps, 400_000 // N))
                g = generator(0, "bias", name, str(lam), N)
                J_hat, se = [], []
                chunk = max(1, 200_000 // N)
                for r0 in range(0, R, chunk):
                    k = min(chunk, R - r0)
                    traj = sample_trajectories(p, log_pi, N * k, 100000, "fe", g, start=torch.full((N * k,), x0))
                    S = tabular_path_costs(p, traj, log_pi).reshape(k, N)
                    m = S.min(1, keepdim=True).values
                    w = torch.exp(-(S - m))
                    wbar = w.mean(1)
                    J_hat.append(m.squeeze(1) - torch.log(wbar))
                    se.append(w.std(1) / math.sqrt(N) / wbar)
                J_hat, se = torch.cat(J_hat), torch.cat(se)
                bias = float(J_hat.mean()) - float(sol.v[x0])
                rows.append({"problem": name, "lambda": lam, "N": N, "reps": R, "J_star_x0": float(sol.v[x0]),
                             "bias": bias, "bias_se": float(J_hat.std()) / math.sqrt(R),
                             "predicted_bias": float((se ** 2).mean()) / 2,
                             "mean_se": float(se.mean()), "sd_of_estimate": float(J_hat.std()),
                             "coverage_2se": float(((J_hat - sol.v[x0]).abs() < 2 * se).double().mean())})
                print(show(rows[-1:]), flush=True)
    return rows


# ---------------------------------------------------------------------- pendulum
class GridTilt(torch.nn.Module):
    """f(x) = λ v*(x), v* of a discretised pendulum LMDP bilinearly interpolated
    (periodic in α, clamped in ω)."""

    def __init__(self, grid, lam: float):
        super().__init__()
        tab = grid.problem
        self.alphas = torch.as_tensor(tab.extras["alphas"])
        self.omegas = torch.as_tensor(tab.extras["omegas"])
        self.v = lam * grid.solution.v.reshape(tab.grid_shape)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        na, nw = self.v.shape
        da = float(self.alphas[1] - self.alphas[0])
        dw = float(self.omegas[1] - self.omegas[0])
        ua = (states[..., 0] - float(self.alphas[0])) / da
        uw = ((states[..., 1] - float(self.omegas[0])) / dw).clamp(0, nw - 1 - 1e-9)
        i0, j0 = torch.floor(ua), torch.floor(uw)
        ta, tw = ua - i0, uw - j0
        i0 = i0.long() % na
        i1, j0 = (i0 + 1) % na, j0.long()
        j1 = (j0 + 1).clamp(max=nw - 1)
        v = self.v
        return ((1 - ta) * ((1 - tw) * v[i0, j0] + tw * v[i0, j1]) + ta * ((1 - tw) * v[i1, j0] + tw * v[i1, j1]))


class ZeroTilt(torch.nn.Module):
    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return torch.zeros(states.shape[:-1], dtype=torch.float64)


def pendulum_part(num: int, checkpoint: str | None, lambdas=(1.0, 0.9, 0.7, 0.5, 0.0),
                  candidates: int = 128, trained_rollouts=(512, 2048, 8192)) -> list[dict]:
    from nmdp_torch.exact import pendulum_lmdp as ground_truth
    from nmdp_torch.policies import TiltedPolicy
    from nmdp_torch.problems.pendulum_lmdp import PendulumLMDP
    from nmdp_torch.trainers.candidates import monte_carlo_objective
    problem = PendulumLMDP()
    J_ref = float(ground_truth.reference(problem, "fe", None)["optimum_discretised"])
    t0 = time.perf_counter()
    grid = ground_truth.solve_on_grid(problem, "fe", None, 0.2)
    print(f"v* on the Δω = 0.2 grid: J* = {grid.solution.objective:.4f} ({time.perf_counter() - t0:.1f} s)")
    policies = [(f"lambda={lam} v*_grid" if lam else "passive", TiltedPolicy(GridTilt(grid, lam) if lam else ZeroTilt()))
                for lam in lambdas]
    if checkpoint:
        from omegaconf import OmegaConf
        from nmdp_torch.checkpoint import load_checkpoint
        from nmdp_torch.trainers import build_trainer
        ckpt = load_checkpoint(checkpoint)
        trainer = build_trainer(OmegaConf.create(ckpt["config"]), tempfile.mkdtemp())
        trainer.restore(ckpt)
        label = f"trained ({os.path.basename(os.path.dirname(checkpoint))}, it {trainer.iteration})"
        policies += [(label, trainer.policy, n) for n in trained_rollouts]
    rows = []
    for label, policy, n in [(l, p, max(64, num // 4) if l == "passive" else num) for l, p in policies[:len(lambdas)]] \
            + policies[len(lambdas):]:
        t0 = time.perf_counter()
        mc = monte_carlo_objective(problem, policy, "fe", None, n, candidates, 32, generator(0, "eval", label, n),
                                   scheme="cells")
        c = mc["certificate"]
        rows.append({"policy": label, "rollouts": n, "J_discretised": J_ref, "estimate": c["optimum_estimate"],
                     "se": c["optimum_estimate_se"], "rel_dev": c["optimum_estimate"] / J_ref - 1,
                     "J": mc["objective"], "J_se": mc["stderr"], "gap_est": c["estimated_gap"],
                     "gap_se": c["estimated_gap_se"], "ess": c["certificate"]["ess"],
                     "exit_fraction": mc["exit_fraction"], "seconds": time.perf_counter() - t0})
        print(show(rows[-1:]), flush=True)
    return rows


class ScaledTilt(torch.nn.Module):
    """f = λ f_θ of a trained tilted policy (the proposal family of the cart-pole part)."""

    def __init__(self, policy, lam: float):
        super().__init__()
        self.policy, self.lam = policy, lam

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.lam * self.policy.f(states)


def cartpole_part(checkpoint: str, num: int, lambdas=(1.0, 1.5, 2.0), candidates: int = 128) -> list[dict]:
    """Ĵ* of cart-pole first exit from the rollouts of a trained cart-pole tilt scaled by λ."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf
    from nmdp_torch import config
    from nmdp_torch.checkpoint import load_checkpoint
    from nmdp_torch.policies import TiltedPolicy
    from nmdp_torch.trainers import build_trainer
    from nmdp_torch.trainers.candidates import monte_carlo_objective
    ckpt = load_checkpoint(checkpoint)
    trained = build_trainer(OmegaConf.create(ckpt["config"]), tempfile.mkdtemp())
    trained.restore(ckpt)
    config.register()
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
    with initialize_config_dir(config_dir=root, version_base=None):
        cfg = compose("train", overrides=["problem=cartpole_lmdp", "formulation=fe", "progress=false"])
    problem = build_trainer(cfg, tempfile.mkdtemp()).problem
    label0 = f"{trained.cfg.problem.name} {trained.formulation.name}, it {trained.iteration}"
    rows = []
    for lam in [0.0, *lambdas]:
        t0 = time.perf_counter()
        policy = TiltedPolicy(ScaledTilt(trained.policy, lam) if lam else ZeroTilt())
        n = num if lam else max(64, num // 4)
        mc = monte_carlo_objective(problem, policy, "fe", None, n, candidates, 32, generator(0, "eval", "cartpole", str(lam), n),
                                   scheme="cells")
        c = mc["certificate"]
        rows.append({"policy": f"{lam} × f ({label0})" if lam else "passive", "rollouts": n,
                     "estimate": c["optimum_estimate"], "se": c["optimum_estimate_se"], "J": mc["objective"],
                     "J_se": mc["stderr"], "gap_est": c["estimated_gap"], "ess": c["certificate"]["ess"],
                     "reliable": c["certificate"].get("reliable"), "exit_fraction": mc["exit_fraction"],
                     "seconds": time.perf_counter() - t0})
        print(show(rows[-1:]), flush=True)
    return rows


def grid_check_part(checkpoint: str, Ns=(512, 2048, 8192, 32768)) -> list[dict]:
    """The trained tilt f_θ on the Δω = 0.2 discretisation (a table with exact J*): its exact J
    there and Ĵ* from N tabular rollouts, against Π*'s — the proposal's quality without candidates."""
    from omegaconf import OmegaConf
    from nmdp_torch.checkpoint import load_checkpoint
    from nmdp_torch.exact import pendulum_lmdp as ground_truth
    from nmdp_torch.trainers import build_trainer
    ckpt = load_checkpoint(checkpoint)
    trainer = build_trainer(OmegaConf.create(ckpt["config"]), tempfile.mkdtemp())
    trainer.restore(ckpt)
    grid = ground_truth.solve_on_grid(trainer.problem, "fe", None, 0.2)
    tab, J_star = grid.problem, grid.solution.objective
    with torch.no_grad():
        f = trainer.policy.f(tab.extras["states"])
    rows = []
    for label, log_pi in (("trained", lmdp.tilted_log_pi(tab, f)), ("optimal", grid.solution.log_pi)):
        J = evaluate_policy(tab, log_pi, "fe", None).objective
        for N in (Ns if label == "trained" else Ns[:1]):
            t0 = time.perf_counter()
            est = tabular_optimum_estimate(tab, log_pi, N, 2000, generator(0, "grid_check", label, N))
            rows.append({"policy": label, "N": N, "J_star_grid": J_star, "J_grid": J, "estimate": est.estimate,
                         "se": est.stderr, "ess": est.ess, "unexited": est.unexited,
                         "seconds": time.perf_counter() - t0})
            print(show(rows[-1:]), flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", nargs="+", default=["tabular", "bias", "pendulum"],
                    choices=["tabular", "bias", "pendulum", "grid_check", "cartpole"])
    ap.add_argument("--rollouts", type=int, default=10000, help="tabular part: paths per problem and policy")
    ap.add_argument("--reps", type=int, default=200, help="bias part: repetitions per N")
    ap.add_argument("--pendulum-rollouts", type=int, default=512)
    ap.add_argument("--checkpoint", default=None, help="a problem=pendulum_lmdp formulation=fe checkpoint")
    ap.add_argument("--cartpole-checkpoint", default=None, help="a problem=cartpole_lmdp checkpoint (IHD or FE)")
    ap.add_argument("--cartpole-rollouts", type=int, default=256)
    ap.add_argument("--lambdas", nargs="+", type=float, default=[1.0, 1.5, 2.0], help="cartpole part: f = λ f_θ")
    ap.add_argument("--name", default="certificate")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = {"args": vars(args)}
    if "tabular" in args.parts:
        out["tabular"] = tabular_part(args.rollouts)
    if "bias" in args.parts:
        out["bias"] = bias_part(args.reps)
    if "pendulum" in args.parts:
        out["pendulum"] = pendulum_part(args.pendulum_rollouts, args.checkpoint)
    if "grid_check" in args.parts:
        if not args.checkpoint:
            sys.exit("--parts grid_check needs --checkpoint")
        out["grid_check"] = grid_check_part(args.checkpoint)
    if "cartpole" in args.parts:
        if not args.cartpole_checkpoint:
            sys.exit("--parts cartpole needs --cartpole-checkpoint")
        out["cartpole"] = cartpole_part(args.cartpole_checkpoint, args.cartpole_rollouts, args.lambdas)
    for part in ("tabular", "bias", "pendulum", "grid_check", "cartpole"):
        if part in out:
            print(f"\n{part}\n" + show(out[part]))
    print("wrote", write_results(args.name, out))


if __name__ == "__main__":
    main()
