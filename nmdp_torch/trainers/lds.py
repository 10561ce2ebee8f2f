"""Trainers for linear dynamical systems (paper §5.2, ``docs/MATH.md`` §8).

* ``algo=analytic``: L-BFGS with a strong-Wolfe line search (the paper used minFunc) on the
  exact expected cost J(K) of :class:`~nmdp_torch.exact.lds.ExactLDS`; its autograd gradient
  is the analytic NMDP-REINFORCE gradient. One train step is one L-BFGS iteration, so the
  cost and gradient norm of every iteration reach TensorBoard.
* ``algo=nmdp_reinforce_lds``: the sampled NMDP-REINFORCE of Theorem 1 on the same problem,
  for comparison: K rollouts, the Theorem 1 surrogate, an Adam (or SGD) step; the exact cost
  of the current gains is logged, so both algorithms are judged by the same number.

Both report ``objective`` (the exact J of the final gains), ``optimum`` (the Riccati cost
when it is the optimum: quadratic cost, no mask, time-varying gains; else null),
``relative_gap``, and for quadratic costs with masked or shared gains the centralised
Riccati cost as a lower bound (``riccati_lower_bound``, ``gap_to_riccati``).
"""

from __future__ import annotations

import math
import os
from typing import Any

import torch
from omegaconf import DictConfig

from .. import distributed
from ..config import value
from ..errors import ConfigError
from ..exact.lds import ExactLDS, riccati
from ..gradients.finite_horizon import theorem1_surrogate
from ..policies.linear import LinearGains, check_inverse_dynamics, transition_log_prob
from ..problems.lds import build_problem, sample_trajectories, state_costs
from ..seeding import generator
from .base import Trainer


class LDSTrainer(Trainer):
    """What both LDS algorithms share: the problem, the gains, the exact cost, the report."""

    problems = ("lds", "lds_ring", "lds_file")
    formulations = ("fh",)
    progress_keys = ("cost", "grad_norm", "relative_gap", "gap_to_riccati")
    cpu_only = "the LDS gains are tiny matrices scored by the exact Riccati cost, nothing for a GPU to do"

    def __init__(self, cfg: DictConfig, run_dir: str):
        super().__init__(cfg, run_dir)
        if value(cfg.critic.name) != "none":
            raise ConfigError(f"problem={cfg.problem.name} needs no critic: use critic=none")
        if str(cfg.device) != "cpu":
            raise ConfigError(f"problem={cfg.problem.name} runs on the CPU: use device=cpu")
        if cfg.policy.name != "gains":
            raise ConfigError(f"problem={cfg.problem.name} takes linear gains: use policy=gains")
        self.problem = build_problem(cfg.problem)
        pc = cfg.policy
        self.policy = LinearGains(self.problem, shared=pc.shared, masked=pc.masked, init=pc.init)
        self.exact = ExactLDS(self.problem, self.policy.pattern, backend=value(cfg.algo.backend))
        self.riccati = riccati(self.problem)               # None unless the cost is quadratic
        unconstrained = self.policy.pattern.is_full and not self.policy.shared
        self.optimum = self.riccati.cost if self.riccati is not None and unconstrained else None
        if pc.riccati_init:
            if self.riccati is None:
                raise ConfigError("policy.riccati_init needs a quadratic cost (no Riccati solution here)")
            K = self.riccati.K.mean(0, keepdim=True) if self.policy.shared else self.riccati.K
            with torch.no_grad():       # truncate the centralised gains to the mask
                self.policy.values.copy_(self.policy.pattern.values(K))
        self.last_cost = math.nan
        self.last_grad_norm = math.nan

    def parameters(self) -> list[torch.Tensor]:
        return [self.policy.values]

    def named_parameters(self) -> list[tuple[str, torch.Tensor]]:
        return [("policy.gains", self.policy.values)]

    def gap_scalars(self, cost: float) -> dict[str, float]:
        out = {}
        if self.optimum is not None:
            out["relative_gap"] = (cost - self.optimum) / abs(self.optimum)
        elif self.riccati is not None:
            out["gap_to_riccati"] = (cost - self.riccati.cost) / abs(self.riccati.cost)
        return out

    # ------------------------------------------------------------ report
    def final_metrics(self) -> dict[str, Any]:
        cost, grad = self.exact.cost_and_grad(self.policy.values)
        pb, pattern = self.problem, self.policy.pattern
        metrics = {
            "objective": cost,
            "optimum": self.optimum,
            "relative_gap": None if self.optimum is None else (cost - self.optimum) / abs(self.optimum),
            "grad_norm": float(grad.norm()),
            "grad_max": float(grad.abs().max()),
            "n": pb.n, "p": pb.p, "horizon": pb.horizon,
            "num_parameters": self.policy.values.numel(),
            "masked": not pattern.is_full, "shared_gains": self.policy.shared,
            "backend": self.exact.backend,
        }
        if self.riccati is not None:
            metrics["riccati_lower_bound"] = self.riccati.cost
            metrics["gap_to_riccati"] = (cost - self.riccati.cost) / abs(self.riccati.cost)
            if self.optimum is not None:
                metrics["gain_error_max"] = float((self.policy.dense().detach() - self.riccati.K).abs().max())
        if pb.n * pb.p == 1:                                   # the scalar example: report θ_t
            offset = float(pb.extras.get("gain_offset", 0.0))
            metrics["theta"] = [offset + float(k) for k in self.policy.values.detach().reshape(-1)]
        return metrics

    # ------------------------------------------------------------ evaluate.py
    def evaluate(self, eval_cfg: DictConfig, out_dir: str) -> dict[str, Any]:
        pb = self.problem
        values = self.policy.values.detach()
        cost = float(self.exact.cost(values))
        # Monte Carlo check of the exact cost with the evaluation seed, in chunks (n may be large).
        gen = generator(int(eval_cfg.seed), "eval")
        num = int(eval_cfg.num_rollouts)
        chunk = max(1, min(num, 10_000_000 // (pb.n * (pb.horizon + 1))))
        totals, shown = [], None
        with torch.no_grad():
            for start in range(0, num, chunk):
                xs = sample_trajectories(pb, self.policy.dense(), min(chunk, num - start), gen)
                totals.append(sampled_total_cost(pb, self.policy, xs))
                shown = xs[:20] if shown is None else shown
        total = torch.cat(totals)
        mc, se = float(total.mean()), float(total.std() / math.sqrt(num))
        means, stds = self.exact.moments(values)
        plot_state_band(os.path.join(out_dir, "state.png"), pb, means, stds, shown)
        plot_gains(os.path.join(out_dir, "gains.png"), pb, self.policy,
                   self.riccati.K if self.riccati is not None else None)
        out = {"objective": cost, "optimum": self.optimum, "mc_cost": mc, "mc_stderr": se,
               "mc_z": (mc - cost) / se if se > 0 else 0.0, "num_rollouts": num}
        if self.optimum is not None:
            out["relative_gap"] = (cost - self.optimum) / abs(self.optimum)
        if self.riccati is not None:
            out["riccati_lower_bound"] = self.riccati.cost
            out["gap_to_riccati"] = (cost - self.riccati.cost) / abs(self.riccati.cost)
        return out


def sampled_total_cost(problem, policy: LinearGains, xs: torch.Tensor) -> torch.Tensor:
    """The whole trajectory cost S(X) of sampled states (num,), including u_tᵀRu_t and the penalty."""
    running, final = state_costs(problem, xs)
    total = running.sum(1) + final + control_costs(problem, policy, xs).sum(1)
    return total + gain_penalty(problem, policy)


def control_costs(problem, policy: LinearGains, xs: torch.Tensor) -> torch.Tensor:
    """u_tᵀ R u_t with u_t = K_t x_t the commanded control: (num, T), differentiable in the gains."""
    if problem.R is None:
        return xs.new_zeros(xs.shape[0], problem.horizon)
    u = policy.commanded(xs)
    return ((u @ problem.R) * u).sum(-1)


def gain_penalty(problem, policy: LinearGains) -> torch.Tensor:
    scale = problem.horizon if policy.shared else 1
    return problem.gain_penalty * scale * (policy.values ** 2).sum()


def theorem1_gradient(problem, policy: LinearGains, xs: torch.Tensor, *, baseline: str = "loo",
                      causal: bool = True) -> torch.Tensor:
    """The sampled NMDP-REINFORCE estimate of ∇J from state trajectories xs (num, T+1, n).

    Theorem 1's score term (``theorem1_surrogate``) covers the costs that depend on θ only
    through the states; u_tᵀRu_t (u_t = K_t x_t) and the gain penalty also depend on θ
    directly, so their pathwise derivative at fixed states is added. Step t's cost is
    ℓ_t = u_tᵀRu_t + cost(x_{t+1}); the terminal cost is the final cost; x_0's cost is a
    constant and dropped.
    """
    running, final = state_costs(problem, xs)
    control = control_costs(problem, policy, xs)
    step_cost = control.detach() + torch.cat([running[:, 1:], running.new_zeros(xs.shape[0], 1)], 1)
    surrogate = theorem1_surrogate(transition_log_prob(problem, policy, xs), step_cost, final,
                                   baseline=baseline, causal=causal)
    surrogate = surrogate + control.sum(1).mean() + gain_penalty(problem, policy)
    (grad,) = torch.autograd.grad(surrogate, policy.values)
    return grad


STALL_ITERATIONS = 3


class AnalyticLDSTrainer(LDSTrainer):
    """algo=analytic: one L-BFGS (strong Wolfe) iteration on the exact J per train step.

    Stops when max |∂J/∂K| ≤ ``tolerance_grad``, or when J has changed by less than
    ``tolerance_change`` × max(1, |J|) for 3 iterations running."""

    def __init__(self, cfg: DictConfig, run_dir: str):
        super().__init__(cfg, run_dir)
        a = cfg.algo
        self.optimizer = torch.optim.LBFGS(
            [self.policy.values], lr=a.lr, max_iter=1, max_eval=a.max_eval, history_size=a.history_size,
            tolerance_grad=a.tolerance_grad, tolerance_change=1e-30, line_search_fn="strong_wolfe")
        self.function_evals = 0
        self.stalled = 0                # consecutive iterations that barely changed J
        self.converged = False
        self.stop_reason = "iterations"
        self._cache: list[tuple[torch.Tensor, float, torch.Tensor]] = []

    def closure(self) -> torch.Tensor:
        """J and ∇J at the current gains. L-BFGS asks again for the point its line search just
        accepted, so the last few evaluations are remembered."""
        values = self.policy.values
        for x, J, g in self._cache:
            if torch.equal(x, values.data):
                values.grad = g.clone()
                return torch.tensor(J, dtype=values.dtype)
        J, g = self.exact.cost_and_grad(values)
        self.function_evals += 1
        self._cache = (self._cache + [(values.data.clone(), J, g)])[-4:]
        values.grad = g.clone()
        return torch.tensor(J, dtype=values.dtype)

    def train_step(self, iteration: int) -> dict[str, float]:
        before = self.policy.values.detach().clone()
        cost_before = float(self.closure()) if math.isnan(self.last_cost) else self.last_cost
        self.optimizer.step(self.closure)                   # one iteration: direction + line search
        cost = float(self.closure())                        # cached: the accepted point
        grad = self.policy.values.grad
        self.last_cost, self.last_grad_norm = cost, float(grad.norm())
        grad_max = float(grad.abs().max())
        stalled = abs(cost_before - cost) <= self.cfg.algo.tolerance_change * max(1.0, abs(cost))
        self.stalled = self.stalled + 1 if stalled else 0
        if grad_max <= self.cfg.algo.tolerance_grad:
            self.converged, self.stop_reason = True, "tolerance_grad"
        elif self.stalled >= STALL_ITERATIONS:      # one tiny step can be a short line search
            self.converged, self.stop_reason = True, "tolerance_change"
        return {"cost": cost, "grad_norm": self.last_grad_norm, "grad_max": grad_max,
                "step_norm": float((self.policy.values.detach() - before).norm()),
                "function_evals": float(self.function_evals), **self.gap_scalars(cost)}

    def should_stop(self, scalars: dict[str, float]) -> bool:
        return self.converged

    def final_metrics(self) -> dict[str, Any]:
        return {**super().final_metrics(), "function_evals": self.function_evals,
                "converged": self.converged, "stop_reason": self.stop_reason}

    def state_dict(self) -> dict[str, Any]:
        return {"values": self.policy.values.detach().clone(), "optimizer": self.optimizer.state_dict(),
                "function_evals": self.function_evals, "last_cost": self.last_cost, "stalled": self.stalled,
                "converged": self.converged, "stop_reason": self.stop_reason}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            self.policy.values.copy_(state["values"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.function_evals = int(state["function_evals"])
        self.last_cost = float(state["last_cost"])
        self.stalled = int(state["stalled"])
        self.converged = bool(state["converged"])
        self.stop_reason = str(state["stop_reason"])


class SampledLDSTrainer(LDSTrainer):
    """algo=nmdp_reinforce_lds: Theorem 1 from sampled state trajectories, then an optimiser step."""

    def __init__(self, cfg: DictConfig, run_dir: str):
        super().__init__(cfg, run_dir)
        a = cfg.algo
        check_inverse_dynamics(self.problem)
        opt = torch.optim.Adam if value(a.optimizer) == "adam" else torch.optim.SGD
        self.optimizer = opt([self.policy.values], lr=a.lr)

    def train_step(self, iteration: int) -> dict[str, float]:
        a = self.cfg.algo
        gen = generator(int(self.cfg.seed), "rollout", self.rank, iteration)
        with torch.no_grad():
            xs = sample_trajectories(self.problem, self.policy.dense(), int(a.num_rollouts), gen)
        grad = theorem1_gradient(self.problem, self.policy, xs, baseline=value(a.baseline), causal=a.causal)
        distributed.all_reduce_mean([grad])
        self.optimizer.zero_grad()
        self.policy.values.grad = grad
        self.optimizer.step()
        self.samples += int(a.num_rollouts) * self.problem.horizon
        scalars = {"grad_estimate_norm": float(grad.norm())}
        if iteration % max(1, int(a.eval_every)) == 0 or iteration + 1 == self.total_iterations:
            cost, exact_grad = self.exact.cost_and_grad(self.policy.values)
            self.last_cost, self.last_grad_norm = cost, float(exact_grad.norm())
            scalars.update({"cost": cost, "grad_norm": self.last_grad_norm, **self.gap_scalars(cost)})
        return scalars

    def state_dict(self) -> dict[str, Any]:
        return {"values": self.policy.values.detach().clone(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            self.policy.values.copy_(state["values"])
        self.optimizer.load_state_dict(state["optimizer"])


# ---------------------------------------------------------------------- pictures
MAX_BANDS = 6        # state coordinates drawn as mean ± std bands
HEATMAP_ABOVE = 16   # gain matrices with more entries than this are drawn as heat maps


def plot_state_band(path: str, problem, means: torch.Tensor, stds: torch.Tensor, samples: torch.Tensor) -> None:
    """Mean ± one standard deviation of the state over time (exact moments), a few sampled
    trajectories behind; large systems show evenly spaced agents."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, T = problem.n, problem.horizon
    shown = torch.linspace(0, n - 1, min(n, MAX_BANDS)).round().long().unique().tolist()
    t = torch.arange(T + 1).numpy()
    fig, ax = plt.subplots(figsize=(7, 4))
    for k, i in enumerate(shown):
        color = f"C{k % 10}"
        for traj in samples[:, :, i]:
            ax.plot(t, traj.numpy(), color=color, lw=0.5, alpha=0.25)
        m, s = means[:, i].numpy(), stds[:, i].numpy()
        ax.fill_between(t, m - s, m + s, color=color, alpha=0.25)
        ax.plot(t, m, color=color, lw=2, label=f"x[{i}]" if n > 1 else "x")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("t")
    ax.set_ylabel("state")
    what = f"{len(shown)} of {n} agents" if len(shown) < n else "state"
    ax.set_title(f"{problem.name}: {what}, exact mean ± std (thin: samples)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_gains(path: str, problem, policy: LinearGains, riccati_gains: torch.Tensor | None) -> None:
    """The learned gains: lines over time for small systems (θ_t for the scalar example), heat
    maps (symmetric log colour scale) of K_0 and of the centralised Riccati K_0 beside it, when
    known, for large ones."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    K = policy.dense().detach()                          # (T or 1, p, n)
    p, n = problem.p, problem.n
    if p * n <= HEATMAP_ABOVE:
        offset = float(problem.extras.get("gain_offset", 0.0))
        label = problem.extras.get("gain_label", "K_t")
        fig, ax = plt.subplots(figsize=(7, 4))
        t = torch.arange(problem.horizon).numpy()
        for a in range(p):
            for j in range(n):
                series = K[:, a, j].expand(problem.horizon) + offset
                ax.plot(t, series.numpy(), marker="o", ms=3, label=f"K[{a},{j}]" if p * n > 1 else label)
                if riccati_gains is not None:
                    ax.plot(t, riccati_gains[:, a, j].numpy() + offset, "k--", lw=0.8)
        ax.set_xlabel("t")
        ax.set_ylabel(label)
        ax.set_title("learned gains" + (" (dashed: Riccati)" if riccati_gains is not None else ""))
        ax.legend(loc="best", fontsize=8)
    else:
        panels = [("learned K_0" + (" (shared)" if policy.shared else ""), K[0])]
        if riccati_gains is not None:
            panels.append(("centralised Riccati K_0", riccati_gains[0]))
        fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.5), squeeze=False)
        from matplotlib.colors import SymLogNorm
        vmax = max(float(M.abs().max()) for _, M in panels) or 1.0
        norm = SymLogNorm(linthresh=1e-3 * vmax, vmin=-vmax, vmax=vmax)   # shows the small far-off entries
        for ax, (title, M) in zip(axes[0], panels):
            im = ax.imshow(M.numpy(), cmap="RdBu_r", norm=norm, aspect="auto", interpolation="nearest")
            ax.set_title(title)
            ax.set_xlabel("state j")
            ax.set_ylabel("actuator a")
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
