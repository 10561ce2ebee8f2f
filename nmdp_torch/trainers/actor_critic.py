"""Infinite-horizon actor-critic on tabular LMDPs/NMDPs (IHD, FE, IH; Theorems 5–8).

One iteration, read top to bottom in :meth:`ActorCriticTrainer.train_step`:

1. the policy's log-probabilities on every edge of P0;
2. on-policy rollouts (seeded by (seed, rank, iteration)) — or, with ``critic=exact``,
   the exact visitation μ instead;
3. the critic's state value v of the current policy;
4. the policy gradient (Theorem 8's covariance form, or Theorems 5–7), averaged across
   ``torchrun`` workers;
5. a step: by default the natural gradient F⁻¹g (closed form for tables, see
   :mod:`nmdp_torch.gradients.natural`), line-searched on the exact J with ``critic=exact``;
   or Adam/SGD, or L-BFGS with exact gradients.

Every iteration also evaluates the policy exactly, so TensorBoard shows the true
objective, the gap to the optimum J* and the critic's error.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import torch

from .. import distributed
from ..config import value
from ..critics import CriticBatch, build_tabular_critic
from ..errors import ConfigError
from ..exact import lmdp, nmdp
from ..formulation import Formulation
from ..exact.evaluation import EvaluationCache, NumericalError, escape_probability, evaluate_policy, step_cost
from ..gradients.infinite_horizon import (exact_visitation, sampled_visitation, tabular_gradient,
                                         theorem8_w)
from ..gradients.natural import natural_direction
from ..logger import say
from ..policies import build_tabular_policy
from ..problems import TABULAR, build_tabular_problem
from ..problems.successors import Successors
from ..rollouts.certificate import tabular_certificate_metrics
from ..rollouts.tabular import Trajectories, sample_trajectories
from ..seeding import generator
from .base import Trainer, relative_gap


@dataclass
class GradientStep:
    """The policy gradient of one iteration and what it was computed from."""

    grads: list[torch.Tensor]
    succ: Successors
    mu: torch.Tensor
    w: torch.Tensor | None           # Theorem 8's w at every state (table natural steps)
    objective: float | None          # the exact J, when the critic is exact
    info: dict[str, float]


CONVERGED = 1e-14   # exact gradients: a step that lowers J by less than this (relative) is rounding


TRUNCATION_PATIENCE = 10     # iterations of mostly unexited rollouts before the warning


class TruncationWarning:
    """Say once when most first-exit rollouts are cut at algo.horizon: the critic then fits
    truncated returns, biased low by the unseen rest of the path, and the sampled gradient can
    point uphill (measured on a table: a ring whose states stay put 10³–10⁶ steps went from
    J = 1.2e9 to 3.2e11 with 0 of 64 rollouts exiting). Shared by the tabular and the candidate
    actor-critic."""

    def __init__(self, horizon: int, enabled: bool, hint: str = ""):
        self.horizon, self.enabled, self.hint = horizon, enabled, hint
        self.run, self.warned = 0, False

    def update(self, exit_fraction: float) -> None:
        # only when it persists: early rollouts of the passive policy are often cut short (the
        # default grid's exit 20 % within 200 steps at first) and training fixes that itself
        self.run = self.run + 1 if exit_fraction < 0.5 else 0
        if self.run == TRUNCATION_PATIENCE and not self.warned and self.enabled:
            self.warned = True
            say(f"warning: for {TRUNCATION_PATIENCE} iterations at most half of the rollouts reached a terminal "
                f"state within algo.horizon={self.horizon} steps ({exit_fraction:.0%} in the last): "
                f"the critic sees truncated returns; raise algo.horizon" + (f" ({self.hint})" if self.hint else ""))


class ActorCriticTrainer(Trainer):
    problems = TABULAR
    formulations = ("fe", "ihd", "ih")
    progress_keys = ("objective", "relative_gap", "grad_norm", "critic_error")
    cpu_only = "tabular: every iteration's exact policy evaluation is a scipy sparse solve on the CPU"

    def __init__(self, cfg, run_dir):
        super().__init__(cfg, run_dir)
        self.formulation = Formulation.from_config(cfg.formulation)
        self.problem = build_tabular_problem(cfg.problem, cfg.formulation)
        self.optimum = self._solve_optimum()
        torch.manual_seed(cfg.seed)                      # MLP initialisation
        self.policy = build_tabular_policy(cfg.policy, self.problem)
        self.params = list(self.policy.parameters())
        self.critic = build_tabular_critic(cfg.critic, self.problem, self.formulation, cfg.seed)
        # every exact evaluation goes through one cache (shared with an exact critic): the log,
        # the critic and the line search ask for the same policies, each solved once
        self.evaluations = getattr(self.critic, "evaluations", None) or EvaluationCache(self.problem,
                                                                                         self.formulation)
        self.estimator = value(cfg.algo.estimator)
        if self.estimator == "theorem8" and not getattr(self.policy, "is_tilted", False):
            raise ConfigError(f"policy={cfg.policy.name} is not a tilt of P0, so Theorem 8 does not apply; "
                              f"use algo.estimator=state_value (Theorems 5–7)")
        self.optimizer_name = value(cfg.algo.optimizer)
        if self.optimizer_name == "lbfgs" and not self.critic.exact:
            raise ConfigError("algo.optimizer=lbfgs needs deterministic gradients: use critic=exact")
        self.optimizer = {
            "lbfgs": lambda: torch.optim.LBFGS(self.params, lr=1.0, max_iter=1, history_size=50,
                                               line_search_fn="strong_wolfe",
                                               tolerance_grad=0.0, tolerance_change=0.0),
            "adam": lambda: torch.optim.Adam(self.params, lr=cfg.algo.lr),
            "sgd": lambda: torch.optim.SGD(self.params, lr=cfg.algo.lr),
            "natural": lambda: None,
        }[self.optimizer_name]()
        self.all_successors = self.problem.successors()
        self.last_step_kl = math.inf   # KL of the previous policy step (critic memory reuse)
        self._last_objective, self._last_objective_iteration = math.nan, -1
        self.truncation = TruncationWarning(int(cfg.algo.horizon), self.rank == 0, "or use critic=exact to check")

    def _solve_optimum(self):
        p = self.problem
        if p.cost_type == "lmdp":
            return lmdp.solve(p, self.formulation)
        return nmdp.solve(p, self.formulation)   # the infimum over tilts (not attained)

    # ------------------------------------------------------------------ one iteration
    def train_step(self, iteration: int) -> dict[str, float]:
        log_pi = self.edge_log_probs()
        scalars = self.exact_scalars(log_pi) if iteration % max(1, self.cfg.algo.eval_every) == 0 else {}
        if self.optimizer_name == "lbfgs":
            return {**scalars, **self.lbfgs_step(iteration)}
        step = self.policy_gradient(log_pi, iteration)          # rollouts -> critic -> gradient
        a = self.cfg.algo
        if self.optimizer_name == "natural" and self.critic.exact:
            # exact J: the natural step, line-searched on J itself
            with torch.no_grad():
                before = self.policy.log_prob(step.succ)
            direction, cg_iters = natural_direction(self.policy, step.succ, step.mu, step.grads, step.w)
            eta, J_new = self.line_search(direction, step.grads, step.objective)
            step.info.update(cg_iterations=float(cg_iters), step_size=eta,
                             relative_decrease=(step.objective - J_new) / max(abs(J_new), 1e-300),
                             step_kl=self.step_kl(step, before))
        else:
            # the step the candidate actor-critic takes too, guarded against traps the exact J shows
            refuse = self.trap_guard(log_pi) if self.optimizer_name == "natural" else None
            step.info.update(tilted_policy_step(self.policy, self.params, step.succ, step.mu, step.grads,
                                                optimizer=self.optimizer, lr=float(a.lr), max_kl=a.max_kl,
                                                w=step.w, refuse=refuse, grad_clip=a.grad_clip))
        self.last_step_kl = step.info["step_kl"]
        return {**scalars, **step.info}

    def step_kl(self, step: GradientStep, before: torch.Tensor) -> float:
        """How far the policy just moved: the μ-averaged KL(Π_old ‖ Π_new) over visited states."""
        return mean_step_kl(self.policy, step.succ, step.mu, before)

    def edge_log_probs(self) -> torch.Tensor:
        with torch.no_grad():
            return self.policy.log_prob(self.all_successors)

    def policy_gradient(self, log_pi: torch.Tensor, iteration: int) -> GradientStep:
        """Theorem 8 (or 5–7) at the current policy, exact or from this iteration's rollouts."""
        info: dict[str, float] = {}
        objective = None
        if self.critic.exact:
            ev = self.critic.evaluate(log_pi)
            visitation, v, objective = exact_visitation(self.problem, ev, self.formulation), ev.v, ev.objective
        else:
            traj = self.collect(log_pi, iteration)
            self.samples += traj.num_transitions
            reuse = self.last_step_kl <= float(self.cfg.critic.get("memory_max_kl", math.inf))
            info.update(self.critic.fit(self.critic_batch(traj, log_pi), reuse=reuse))
            visitation = sampled_visitation(traj, self.formulation, None, self.problem.n)
            v = self.value_table()
            if self.formulation.first_exit:
                info["exit_fraction"] = float(traj.exited.double().mean())
                self.truncation.update(info["exit_fraction"])
        succ = self.problem.successors(visitation.states)
        grads = tabular_gradient(self.estimator, self.policy, self.problem, visitation, v,
                                 self.formulation, None, self.params, succ=succ)
        distributed.all_reduce_mean(grads)
        wd = float(self.cfg.algo.weight_decay)
        if wd:
            grads = [g + wd * p.detach() for g, p in zip(grads, self.params)]
            if objective is not None:
                objective += 0.5 * wd * sum(float((p.detach() ** 2).sum()) for p in self.params)
        w = None   # the table closed form F⁻¹g = −w holds without a penalty only
        if getattr(self.policy, "is_tilted", False) and not wd:
            with torch.no_grad():
                w = theorem8_w(self.policy.f(torch.arange(self.problem.n)), v, self.formulation.gbar,
                               self.problem.cost_type, self.problem.q)
        info["grad_norm"] = math.sqrt(sum(float((g * g).sum()) for g in grads))
        return GradientStep(grads, succ, visitation.weights, w, objective, info)

    def collect(self, log_pi: torch.Tensor, iteration: int) -> Trajectories:
        a = self.cfg.algo
        gen = generator(self.cfg.seed, "rollout", self.rank, iteration)
        return sample_trajectories(self.problem, log_pi, a.num_trajectories, a.horizon, self.formulation,
                                   gen, burn_in=self.formulation.burn_in(a.burn_in))

    def critic_batch(self, traj: Trajectories, log_pi: torch.Tensor) -> CriticBatch:
        """Per-step costs: the exact expected cost c_Π(x_t) of each visited state (MATH.md §6:
        same mean as the sampled cost, less variance)."""
        p = self.problem
        c = step_cost(p, log_pi)
        x, x_next = traj.states[:, :-1], traj.states[:, 1:]
        term = self.formulation.exits(p.terminal[x_next]) & traj.active
        L = traj.active.shape[1]
        stationary = (torch.arange(L) >= traj.burn_in).expand_as(traj.active)
        return CriticBatch(traj.states, traj.active, c[x], term, p.terminal_value()[x_next], stationary)

    def value_table(self) -> torch.Tensor:
        """v at every state, with the known terminal value on first-exit terminals."""
        v = self.critic.values(torch.arange(self.problem.n))
        if self.formulation.first_exit:
            v = torch.where(self.problem.terminal, self.problem.terminal_value(), v)
        return v

    # ------------------------------------------------------------------ steps
    def move(self, direction: list[torch.Tensor], eta: float) -> None:
        with torch.no_grad():
            for p, d in zip(self.params, direction):
                p.sub_(eta * d)

    def trap_guard(self, log_pi: torch.Tensor):
        """A check that refuses steps into traps (None if both guards are off).

        * ``algo.min_escape`` (first exit): no non-terminal state may be made nearly absorbing,
          i.e. get an escape probability 1 − Π(x|x) below it (and below what it had). It reads
          only the policy, and a nearly absorbing state is never optimal where q > 0.
        * ``algo.max_objective_ratio``: the exact J after the step may not exceed this many
          times the J before (nor be +inf). A safety net of the tabular harness, which knows J
          exactly; it catches the traps that no single state shows (a nearly closed cluster).
        """
        a, p = self.cfg.algo, self.problem
        min_escape = a.min_escape if self.formulation.first_exit else None
        ratio = a.max_objective_ratio
        if min_escape is None and ratio is None:
            return None
        N = p.nonterminal
        escape_before = escape_probability(p, log_pi)[N]
        J_before = None
        if ratio is not None:
            J_before = self._last_objective if self._last_objective_iteration == self.iteration else \
                self.evaluations(log_pi, visitation=False).objective

        def refuse() -> bool:
            new = self.edge_log_probs()
            if min_escape is not None:
                esc = escape_probability(p, new)[N]
                if bool(((esc < min_escape) & (esc < escape_before)).any()):
                    return True
            if ratio is not None:
                try:
                    J = self.evaluations(new, visitation=False).objective
                except NumericalError:
                    return True
                if not math.isfinite(J) or J > J_before + (ratio - 1.0) * max(abs(J_before), 1e-12):
                    return True
            return False

        return refuse

    def line_search(self, direction: list[torch.Tensor], grads: list[torch.Tensor], J: float,
                    c1: float = 1e-4, max_halvings: int = 30) -> tuple[float, float]:
        """Backtracking (Armijo) on the exact objective, from the unit natural step.
        Returns the step taken and the new objective."""
        start = [p.detach().clone() for p in self.params]
        slope = sum(float((g * d).sum()) for g, d in zip(grads, direction))
        eta = 1.0
        for _ in range(max_halvings):
            with torch.no_grad():
                for p, p0, d in zip(self.params, start, direction):
                    p.copy_(p0 - eta * d)
            try:
                J_new = self.exact_objective()
            except NumericalError:      # e.g. a step that breaks the average cost's unichain: refuse it
                J_new = math.inf
            if J_new <= J - c1 * eta * slope:
                return eta, J_new
            eta *= 0.5
        with torch.no_grad():   # no decrease found (at the optimum to rounding): stay
            for p, p0 in zip(self.params, start):
                p.copy_(p0)
        return 0.0, J

    def exact_objective(self) -> float:
        # with visits: the accepted candidate is the next iteration's policy (one solve for both)
        J = self.evaluations(self.edge_log_probs()).objective
        wd = float(self.cfg.algo.weight_decay)
        return J + 0.5 * wd * sum(float((p.detach() ** 2).sum()) for p in self.params) if wd else J

    def lbfgs_step(self, iteration: int) -> dict[str, float]:
        info: dict[str, float] = {}

        def closure():
            step = self.policy_gradient(self.edge_log_probs(), iteration)
            for p, g in zip(self.params, step.grads):
                p.grad = g
            info.update(step.info)
            return torch.tensor(step.objective, dtype=torch.float64)

        self.optimizer.step(closure)
        return info

    # ------------------------------------------------------------------ exact monitoring
    def exact_scalars(self, log_pi: torch.Tensor) -> dict[str, float]:
        ev = self.evaluations(log_pi)
        out = {"objective": ev.objective, "relative_gap": self.relative_gap(ev.objective)}
        mu = ev.mu / ev.mu.sum()
        out["kl_per_step"] = float(mu @ (ev.cost - (self.problem.q if self.problem.cost_type == "lmdp" else 0)))
        if not self.critic.exact and self.iteration > 0:
            v_c, v_x = self.value_table(), ev.v
            if self.formulation.average_cost:  # differential values: compare up to the constant
                v_c = v_c - mu @ v_c
            out["critic_error"] = float(torch.sqrt(mu @ (v_c - v_x) ** 2))
        # J ≥ J* for every policy: a logged objective below the optimum is a bug, not news
        J_star = self.optimum.objective
        if ev.objective < J_star - 1e-9 * max(1.0, abs(J_star)):
            raise NumericalError(f"exact evaluation gave J = {ev.objective!r} below the optimum J* = {J_star!r} "
                                 f"at iteration {self.iteration}")
        self._last_objective, self._last_objective_iteration = ev.objective, self.iteration
        return out

    def relative_gap(self, J: float) -> float:
        return relative_gap(J, self.optimum.objective)

    def should_stop(self, scalars: dict[str, float]) -> bool:
        """Stop at the target gap, or (exact gradients) once no step decreases J any more."""
        target = self.cfg.algo.target_gap
        if target is not None and scalars.get("relative_gap", math.inf) <= target:
            return True
        return self.critic.exact and scalars.get("relative_decrease", 1.0) <= CONVERGED

    def final_metrics(self) -> dict[str, Any]:
        ev = self.evaluations(self.edge_log_probs())
        out = {"objective": ev.objective, "optimum": self.optimum.objective,
               "relative_gap": self.relative_gap(ev.objective), "formulation": self.formulation.name,
               "problem": self.problem.name, "num_states": self.problem.n,
               "cost_type": self.problem.cost_type,
               "optimum_attained_by_family": self.problem.cost_type == "lmdp"}
        a = self.cfg.algo
        if self.formulation.first_exit and self.problem.cost_type == "lmdp" and a.certificate_rollouts:
            # Ĵ* from rollouts of the final policy, beside the exact J (MATH.md §10)
            out.update(tabular_certificate_metrics(self.problem, self.edge_log_probs(), ev.objective,
                                                   a.certificate_rollouts, max(a.horizon, 1000),
                                                   generator(self.cfg.seed, "certificate")))
        return out

    # ------------------------------------------------------------------ checkpoints
    def parameters(self) -> list[torch.Tensor]:
        return self.params

    def named_parameters(self) -> list[tuple[str, torch.Tensor]]:
        return [(f"policy.{n}", p) for n, p in self.policy.named_parameters()]

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "critic": self.critic.state_dict(),
                "optimizer": self.optimizer.state_dict() if self.optimizer else {},
                "last_step_kl": self.last_step_kl}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.last_step_kl = float(state["last_step_kl"])
        if self.optimizer:
            self.optimizer.load_state_dict(state["optimizer"])

    # ------------------------------------------------------------------ evaluate.py
    def evaluate(self, eval_cfg, out_dir: str) -> dict[str, Any]:
        from ..plotting import plot_tabular_evaluation
        from ..rollouts.tabular import sample_trajectories
        p, f = self.problem, self.formulation
        log_pi = self.edge_log_probs()
        ev = evaluate_policy(p, log_pi, f)
        gen = generator(eval_cfg.seed, "eval")
        a = self.cfg.algo
        horizon = max(a.horizon, 1000) if f.first_exit else a.horizon
        traj = sample_trajectories(p, log_pi, eval_cfg.num_rollouts, horizon, f, gen, burn_in=f.burn_in(a.burn_in))
        mc, se = monte_carlo_objective(p, traj, log_pi, f)
        metrics = {"objective": ev.objective, "optimum": self.optimum.objective,
                   "relative_gap": self.relative_gap(ev.objective),
                   "objective_monte_carlo": mc, "objective_monte_carlo_stderr": se,
                   "num_rollouts": int(eval_cfg.num_rollouts), "formulation": f.name}
        if f.first_exit:
            metrics["exit_fraction"] = float(traj.exited.double().mean())
        best = None   # an NMDP's infimum is attained by no tilted policy: nothing to sample
        if hasattr(self.optimum, "log_pi"):
            best = sample_trajectories(p, self.optimum.log_pi, 8, horizon, f, generator(eval_cfg.seed, "eval"))
        path = plot_tabular_evaluation(p, ev, self.optimum, traj, f, os.path.join(out_dir, "evaluation.png"),
                                       optimal_traj=best)
        if path:
            metrics["figure"] = path
        return metrics


def mean_step_kl(policy, succ: Successors, mu: torch.Tensor, before: torch.Tensor) -> float:
    """The μ-averaged KL(Π_old ‖ Π_new) over the sources of ``succ`` (``before``: old log Π),
    pooled over ``torchrun`` workers."""
    with torch.no_grad():
        after = policy.log_prob(succ)
    weights = mu / mu.sum()
    return distributed.all_reduce_mean_scalar(float(weights @ succ.expect(torch.exp(before), before - after)))


def tilted_policy_step(policy, params: list[torch.Tensor], succ: Successors, mu: torch.Tensor,
                       grads: list[torch.Tensor], *, optimizer=None, lr: float, max_kl: float | None,
                       w: torch.Tensor | None = None, refuse=None, grad_clip: float | None = None,
                       **cg) -> dict[str, float]:
    """The policy step of both actor-critics (tables and MuJoCo candidates) from a sampled
    gradient ``grads``, over the visited states' successors ``succ`` weighted by ``mu``.

    ``optimizer=None``: the natural direction d = F⁻¹ g (the table closed form −w given ``w``, else
    conjugate gradients with Fisher-vector products; ``cg``: their max_iter, damping), then
    θ ← θ − η d with η = ``lr`` halved until the step's mean KL is at most ``max_kl`` and
    ``refuse()`` (a trap check, if given) has no objection (:func:`trust_region_step`).
    Otherwise the optimizer's step on g (gradient norm clipped to ``grad_clip`` if set).
    Returns the step's cg_iterations, step_size and step_kl (μ-averaged KL(Π_old ‖ Π_new))."""
    with torch.no_grad():
        before = policy.log_prob(succ)
    info: dict[str, float] = {}
    if optimizer is None:
        direction, cg_iters = natural_direction(policy, succ, mu, grads, w, **cg)
        info["cg_iterations"] = float(cg_iters)
        info["step_size"] = trust_region_step(params, direction, lr, max_kl,
                                              lambda: mean_step_kl(policy, succ, mu, before), refuse=refuse)
    else:
        for p, g in zip(params, grads):
            p.grad = g
        if grad_clip:
            torch.nn.utils.clip_grad_norm_(params, grad_clip)
        optimizer.step()
    info["step_kl"] = mean_step_kl(policy, succ, mu, before)
    return info


def trust_region_step(params: list[torch.Tensor], direction: list[torch.Tensor], eta: float,
                      max_kl: float | None, step_kl, max_halvings: int = 20, refuse=None) -> float:
    """θ ← θ − η d, halving η until ``step_kl()`` (the mean KL of the step) is at most
    ``max_kl`` (a TRPO-style trust region: one bad critic fit cannot throw the policy far)
    and ``refuse()`` (a trap check, if given) has no objection. Returns the step size taken;
    0 (the policy unchanged) if every step was refused or none got inside the trust region.

    ``max_halvings`` bounds the trap checks (each may be an exact evaluation); the KL test is
    cheap, and a direction of any size (costs of 1e12 give gradients of 1e12) is halved until it
    passes, up to 2^-200."""
    start = [p.detach().clone() for p in params]
    checks = 0
    for k in range(200):
        eta = eta if k == 0 else 0.5 * eta
        with torch.no_grad():
            for p, p0, d in zip(params, start, direction):
                p.copy_(p0 - eta * d)
        if max_kl is None or step_kl() <= max_kl:
            if refuse is None or not refuse():
                return eta
            checks += 1
            if checks >= max_halvings:
                break
    # the smallest step still walks into a trap, or leaves the trust region: stay
    with torch.no_grad():
        for p, p0 in zip(params, start):
            p.copy_(p0)
    return 0.0


def monte_carlo_objective(problem, traj: Trajectories, log_pi: torch.Tensor, formulation: Formulation | str,
                          gamma: float | None = None) -> tuple[float, float]:
    """J estimated from sampled trajectories alone, with its standard error.

    Per-step cost: q(x) + log Π/P0 of the sampled transition (LMDP), q(x') (NMDP); each run's
    objective from them by :meth:`Formulation.per_run_cost` (FE: plus the terminal value reached).
    """
    x, x_next = traj.states[:, :-1], traj.states[:, 1:]
    edge = problem.edge_index(x, x_next)
    if problem.cost_type == "lmdp":
        c = problem.q[x] + (log_pi[edge] - problem.log_p0[edge])
    else:
        c = problem.q[x_next]
    c = c * traj.active
    form = Formulation.of(formulation, gamma)
    terminal = problem.terminal_value()[traj.states[:, -1]] * traj.exited if form.first_exit else None
    per_run = form.per_run_cost(c, traj.burn_in, terminal)
    return float(per_run.mean()), float(per_run.std() / math.sqrt(c.shape[0]))
