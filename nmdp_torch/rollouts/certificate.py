"""The first-exit optimality certificate: J* estimated from rollouts of any policy (MATH.md §10).

For a first-exit LMDP the desirability z = exp(−v*) is an expectation over passive paths,
z(x0) = E_P0[exp(−Σ_t q(x_t) − q_𝒯(x_τ))], and re-weighting those paths to any policy Π with
P0 ≪ Π gives z(x0) = E_Π[exp(−S_Π)], S_Π the path's cost with each step's KL replaced by the
realised log-ratio log Π(x'|x)/P0(x'|x). So every batch of rollouts of any policy estimates
the optimum J* = Σ μ0 v*(x0) beside its own J(Π) = E_Π[S_Π]:

* :func:`optimum_estimate` — per-path S (and start ids) → Ĵ*, its standard error, the
  paired gap; logsumexp-shifted float64 throughout;
* :func:`tabular_path_costs` / :func:`tabular_optimum_estimate` — S from tabular rollouts,
  one stratum of paths per start state of μ0 (:func:`tabular_certificate_metrics`: the
  metrics.json entries);
* :func:`candidate_path_costs` — S from candidate rollouts of a continuous LMDP, whose
  per-step log-ratio the rollout records (exact for the ``cells`` and ``random`` schemes,
  MATH.md §10).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from ..errors import ConfigError
from ..problems.tabular import TabularProblem
from .tabular import Trajectories, sample_trajectories


@dataclass(frozen=True)
class OptimumEstimate:
    """Ĵ* with its standard error, and J(Π) and the gap J(Π) − Ĵ* from the same paths."""

    estimate: float        # Ĵ* = Σ_x0 μ0(x0) (−log mean exp(−S)): biased upward, O(1/N)
    stderr: float          # delta method: √(Σ μ0² Var(w)/(n w̄²)) per start
    objective: float       # Σ μ0 mean(cost): the same paths' estimate of J(Π)
    objective_stderr: float
    gap: float             # objective − estimate (≥ 0 by Jensen on every sample)
    gap_stderr: float      # delta method on the pair (mean cost, mean w)
    paths: int
    unexited: int          # paths cut at the horizon: weight 0 (biases Ĵ* upward)
    ess: float             # smallest per-start effective sample size (Σw)²/Σw²
    bias: float            # second-order estimate of the upward bias, Σ μ0 se(x0)²/2
    starts: int

    def metrics(self, objective: float | None = None) -> dict[str, float]:
        """The metrics.json entries. ``objective``: an exact J(Π) (tabular), whose gap to Ĵ*
        then has Ĵ*'s standard error; else the paired gap from the same paths. Where some start
        had no exited path there is no estimate: the entries are None."""
        gap, gap_se = (self.gap, self.gap_stderr) if objective is None else (objective - self.estimate, self.stderr)
        known = lambda x: x if math.isfinite(x) else None      # no path exited: no estimate (JSON null)
        # below MIN_ESS effective paths the delta method's standard errors describe a handful of
        # paths, not the estimate (one exited path of n gives se = 1 nat whatever n): null
        reliable = self.ess >= MIN_ESS
        se = known if reliable else (lambda x: None)
        return {"optimum_estimate": known(self.estimate), "optimum_estimate_se": se(self.stderr),
                "estimated_gap": known(gap), "estimated_gap_se": se(gap_se),
                "certificate": {**{k: v for k, v in asdict(self).items()
                                   if k not in ("estimate", "stderr", "gap", "gap_stderr")},
                                "reliable": bool(reliable)}}


#: the smallest effective sample size at which the certificate's standard errors are reported
MIN_ESS = 5


def optimum_estimate(S: torch.Tensor, exited: torch.Tensor | None = None, start: torch.Tensor | None = None,
                     mu0: torch.Tensor | None = None, cost: torch.Tensor | None = None) -> OptimumEstimate:
    """The path-integral estimate of the first-exit optimum (MATH.md §10).

    ``S`` (N,): each path's cost with realised log-ratios, terminal cost included; ``exited``
    (N,) bool: paths that reached 𝒯 (others are weighted 0); ``start`` (N,) long and ``mu0``
    (n,): the start state of each path and the start distribution the objective averages
    over (every state with μ0 > 0 needs at least 2 paths), or both None for one start;
    ``cost`` (N,): the per-path cost J(Π) is estimated from (default ``S``; the trainers'
    expected-KL cost has the same mean and less variance).
    """
    S = torch.as_tensor(S, dtype=torch.float64).reshape(-1)
    N = S.numel()
    exited = torch.ones(N, dtype=torch.bool) if exited is None else torch.as_tensor(exited).reshape(-1).bool()
    cost = S if cost is None else torch.as_tensor(cost, dtype=torch.float64).reshape(-1)
    if exited.numel() != N or cost.numel() != N:
        raise ValueError(f"optimum_estimate: S, exited and cost must have one entry per path ({N})")
    if not bool(torch.isfinite(S[exited]).all()) or not bool(torch.isfinite(cost).all()):
        raise ValueError("optimum_estimate: a path cost is not finite")
    if (start is None) != (mu0 is None):
        raise ValueError("optimum_estimate: give both start and mu0, or neither")
    if start is None:
        if N < 2:
            raise ValueError(f"optimum_estimate: at least 2 paths are needed for a standard error, got {N}")
        groups, weights = torch.zeros(N, dtype=torch.long), torch.ones(1, dtype=torch.float64)
    else:
        start = torch.as_tensor(start).reshape(-1)
        mu0 = torch.as_tensor(mu0, dtype=torch.float64)
        support = torch.nonzero(mu0 > 0).squeeze(-1)
        counts = torch.bincount(start, minlength=mu0.numel())
        short = support[counts[support] < 2]
        if short.numel():
            raise ValueError(f"optimum_estimate: start state {int(short[0])} has μ0 > 0 but "
                             f"{int(counts[short[0]])} paths (at least 2 are needed)")
        index = torch.full((mu0.numel(),), -1, dtype=torch.long)
        index[support] = torch.arange(support.numel())
        groups, weights = index[start], mu0[support] / mu0[support].sum()
        if bool((groups < 0).any()):
            raise ValueError("optimum_estimate: a path starts where μ0 = 0")
    G = weights.numel()
    n = torch.zeros(G, dtype=torch.float64).index_add_(0, groups, torch.ones(N, dtype=torch.float64))
    # logsumexp shift per start: w = exp(−(S − m)) ≤ 1 with m the start's cheapest exited path
    S_in = torch.where(exited, S, torch.full_like(S, math.inf))
    m = torch.full((G,), math.inf, dtype=torch.float64).scatter_reduce(0, groups, S_in, "amin")
    m_fin = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
    w = torch.where(exited, torch.exp(-(S_in - m_fin[groups])), torch.zeros_like(S))
    wbar = torch.zeros(G, dtype=torch.float64).index_add_(0, groups, w) / n
    cbar = torch.zeros(G, dtype=torch.float64).index_add_(0, groups, cost) / n
    J_g = m_fin - torch.log(wbar)                                   # +inf where nothing exited
    # delta method: influence of path b on −log w̄ is −(w_b − w̄)/w̄, on the gap c̄ + log w̄ it is
    # (c_b − c̄) + (w_b − w̄)/w̄; the variance of a mean is Var/n, with n − 1 in the variance
    per_start = lambda x: torch.zeros(G, dtype=torch.float64).index_add_(0, groups, x)
    r = (w - wbar[groups]) / wbar[groups]
    dc = cost - cbar[groups]
    var_J = per_start(r * r) / (n - 1) / n
    var_gap = per_start((dc + r) ** 2) / (n - 1) / n
    var_c = per_start(dc * dc) / (n - 1) / n
    sw2 = per_start(w * w)
    ess = (wbar * n) ** 2 / sw2
    nothing = wbar == 0
    if bool(nothing.any()):
        var_J = torch.where(nothing, torch.full_like(var_J, math.inf), var_J)
        var_gap = torch.where(nothing, torch.full_like(var_gap, math.inf), var_gap)
        ess = torch.where(nothing, torch.zeros_like(ess), ess)
    estimate = float(weights @ J_g) if not bool(nothing.any()) else math.inf
    objective = float(weights @ cbar)
    return OptimumEstimate(
        estimate=estimate, stderr=math.sqrt(float(weights ** 2 @ var_J)) if math.isfinite(estimate) else math.inf,
        objective=objective, objective_stderr=math.sqrt(float(weights ** 2 @ var_c)), gap=objective - estimate,
        gap_stderr=math.sqrt(float(weights ** 2 @ var_gap)) if math.isfinite(estimate) else math.inf,
        paths=N, unexited=int((~exited).sum()), ess=float(ess.min()), starts=G,
        bias=float(weights @ var_J) / 2 if math.isfinite(estimate) else math.inf)


# ---------------------------------------------------------------------- tabular LMDPs
def tabular_path_costs(problem: TabularProblem, traj: Trajectories, log_pi: torch.Tensor) -> torch.Tensor:
    """S_Π of every first-exit rollout (B,): Σ_t [q(x_t) + log Π(x_{t+1}|x_t)/P0(x_{t+1}|x_t)]
    over the live steps, plus q_𝒯 at the exit (paths cut at the horizon: no terminal cost)."""
    if problem.cost_type != "lmdp":
        raise ConfigError("the first-exit certificate needs an LMDP cost (cost_type=lmdp): an NMDP's "
                          "optimum has no path-integral form")
    x, x_next = traj.states[:, :-1], traj.states[:, 1:]
    edge = problem.edge_index(x, x_next)                # after an exit: the terminal's self-loop
    c = (problem.q[x] + (log_pi[edge] - problem.log_p0[edge])) * traj.active
    return c.sum(1) + problem.terminal_value()[traj.states[:, -1]] * traj.exited


def stratified_starts(problem: TabularProblem, num: int) -> torch.Tensor:
    """``num`` path starts split evenly over μ0's support (at least 2 per start state)."""
    support = torch.nonzero(problem.mu0 > 0).squeeze(-1)
    per = max(2, -(-int(num) // support.numel()))
    return support.repeat_interleave(per)


def tabular_optimum_estimate(problem: TabularProblem, log_pi: torch.Tensor, num: int, horizon: int,
                             generator: torch.Generator | None = None) -> OptimumEstimate:
    """Ĵ* of a first-exit tabular LMDP from ≈ ``num`` rollouts of the policy with edge
    log-probabilities ``log_pi`` (any policy with P0's support), stratified over μ0's starts."""
    start = stratified_starts(problem, num)
    traj = sample_trajectories(problem, log_pi.detach(), start.numel(), horizon, "fe", generator, start=start)
    S = tabular_path_costs(problem, traj, log_pi.detach())
    return optimum_estimate(S, traj.exited, start, problem.mu0)


def tabular_certificate_metrics(problem: TabularProblem, log_pi: torch.Tensor, objective: float, num: int,
                                horizon: int, generator: torch.Generator | None = None) -> dict:
    """The metrics.json entries of the certificate for a policy whose exact J is ``objective``;
    skipped (with the reason) when ``num`` paths cannot give every start of μ0 at least 2."""
    starts = int((problem.mu0 > 0).sum())
    if num < 2 * starts:
        return {"certificate": f"skipped: μ0 has {starts} start states, and algo.certificate_rollouts={num} "
                               f"gives fewer than 2 paths each (set it to at least {2 * starts})"}
    return tabular_optimum_estimate(problem, log_pi, num, horizon, generator).metrics(objective=objective)


# ---------------------------------------------------------------------- continuous LMDPs
def candidate_path_costs(traj) -> torch.Tensor:
    """S_Π of every first-exit candidate rollout (B,): Σ_t [q(x_t) + log-ratio_t] over the
    live steps plus the exit cost paid (the pendulum's is 0), the log-ratio as the rollout
    recorded it."""
    if traj.log_ratio is None:
        raise ValueError("these candidate trajectories carry no per-step log-ratio")
    S = ((traj.q + traj.log_ratio) * traj.active).sum(1)
    return S if getattr(traj, "exit_cost", None) is None else S + traj.exit_cost.sum(1)
