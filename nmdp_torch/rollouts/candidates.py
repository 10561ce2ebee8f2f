"""On-policy rollouts of a tilted policy on a continuous LMDP, by candidates (MATH.md §7).

Per step, for all B live rollouts at once: M candidate successors of each state through one
batched MuJoCo step (:meth:`~nmdp_torch.problems.pendulum_lmdp.PendulumLMDP.candidates`),
weights softmax(log P0-weight − f_θ(x')), the next state drawn from them, and the step's
KL(Π‖P0) estimated from the same weights. The candidates are kept: the Theorem 8 gradient
later reads them as each visited state's successor set, exactly as a tabular problem's
enumerated Next(x).

A rollout is a function of (policy, problem, generator): pass
``seeding.generator(seed, "rollout", rank, iteration)`` and the same trajectories come back.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..formulation import Formulation
from ..logger import progress as show_progress
from ..problems.successors import Successors
from .tabular import Trajectories


@dataclass
class CandidateTrajectories(Trajectories):
    """``states`` (B, L+1, n); per step t < L: the state cost, KL estimate, first-exit flag and
    the terminal cost paid on exit; ``succ`` the candidates of every *active* (b, t), sources
    ordered as ``active.nonzero()``."""

    q: torch.Tensor | None = None               # (B, L) q(x_t)
    kl: torch.Tensor | None = None              # (B, L) KL(Π(·|x_t) ‖ P0(·|x_t)) from the candidates
    terminal_next: torch.Tensor | None = None   # (B, L) x_{t+1} ∈ 𝒯 (first exit)
    exit_cost: torch.Tensor | None = None       # (B, L) terminal cost of x_{t+1} where it exits, else 0
    log_ratio: torch.Tensor | None = None       # (B, L) log Π/P0 of the drawn candidate (MATH.md §10)
    succ: Successors | None = None
    f_next: torch.Tensor | None = None          # f_θ at every candidate of ``succ`` (tilted policies),
                                                # the θ that drew them: the gradient's pass is not repeated

    @property
    def cost(self) -> torch.Tensor:
        """Expected per-step cost q(x_t) + KL at every step (B, L) (0 after an exit)."""
        return (self.q + self.kl) * self.active

    def source_weights(self, formulation: Formulation | str, gamma: float | None = None) -> torch.Tensor:
        """μ weight of each source of ``succ`` (Monte-Carlo visitation, see ``visit_weights``)."""
        return self.visit_weights(formulation, gamma)[self.active]


def sample_candidate_trajectories(problem, policy, num: int, horizon: int, formulation: Formulation | str,
                                  scheme: str, M: int, generator: torch.Generator | None = None, *,
                                  burn_in: int = 0, start: torch.Tensor | None = None,
                                  keep_candidates: bool = True, kl_nodes: int | None = None,
                                  progress: str | None = None) -> CandidateTrajectories:
    """``num`` rollouts of at most ``horizon`` steps from the problem's start (or ``start``).

    First exit stops a run on entering 𝒯 (and the batch once all have); IHD and IH run the
    full horizon. ``keep_candidates=False`` drops the candidate sets (evaluation);
    ``kl_nodes`` takes each step's KL from that many Gauss–Hermite nodes instead of from the
    sampling candidates (evaluation: an accurate KL whatever the sampling scheme).
    ``progress``: a label; the steps then show progress with ETA (evaluations take minutes).
    """
    fe = Formulation.of(formulation).first_exit
    x = problem.initial_states(num) if start is None else start.clone()
    live = ~problem.is_terminal(x) if fe else torch.ones(num, dtype=torch.bool)
    states, active, qs, kls, exits, exit_costs, nexts, bases, ratios = [x], [], [], [], [], [], [], [], []
    tilted = getattr(policy, "is_tilted", False)
    keep_f, fs = keep_candidates and tilted, []
    with torch.no_grad():
        steps = range(horizon) if progress is None else show_progress(range(horizon), horizon, progress)
        for _ in steps:
            if fe and not bool(live.any()):
                break
            succ = problem.candidates(x, scheme, M, generator)
            if tilted:      # = policy.log_prob(succ), with f kept for the gradient
                f = policy.f(succ.next)
                log_pi = dense_log_softmax(succ.log_base - f, num, M)
                if keep_f:
                    fs.append(f.reshape(num, M))
            else:
                log_pi = policy.log_prob(succ)
            kls.append(policy.kl(problem.candidates(x, "gauss_hermite", kl_nodes)) if kl_nodes
                       else (torch.exp(log_pi) * (log_pi - succ.log_base)).reshape(num, M).sum(1))
            qs.append(problem.q(x))
            pick = dense_sample(log_pi, num, M, generator)
            ratios.append(log_pi[pick] - succ.log_base[pick])
            nxt = problem.next_states(x, succ, pick, scheme, M, generator)
            if keep_candidates:
                nexts.append(succ.next.reshape(num, M, -1))
                bases.append(succ.log_base.reshape(num, M))
            hit = problem.is_terminal(nxt) & live if fe else torch.zeros(num, dtype=torch.bool)
            if fe:
                nxt = torch.where(live[:, None], nxt, x)
            active.append(live)
            exits.append(hit)
            exit_costs.append(torch.where(hit, problem.terminal_value(nxt), 0.0) if fe
                              else torch.zeros(num, dtype=torch.float64))
            states.append(nxt)
            x = nxt
            if fe:
                live = live & ~hit
    stack = lambda xs, dtype=torch.float64: (torch.stack(xs, 1) if xs else torch.zeros(num, 0, dtype=dtype))
    act = stack(active, torch.bool)
    succ = f_next = None
    if keep_candidates and nexts:
        mask = act                                             # (B, L): sources in active.nonzero() order
        nxt = torch.stack(nexts, 1)[mask]                      # (S, M, n)
        S = nxt.shape[0]
        succ = Successors(seg=torch.arange(S).repeat_interleave(M), log_base=torch.stack(bases, 1)[mask].reshape(-1),
                          next=nxt.reshape(S * M, -1), num_sources=S,
                          source=torch.stack(states[:-1], 1)[mask])
        f_next = torch.stack(fs, 1)[mask].reshape(-1) if keep_f else None
    return CandidateTrajectories(torch.stack(states, 1), act, burn_in=burn_in,
                                 exited=~live if fe else None, q=stack(qs), kl=stack(kls),
                                 terminal_next=stack(exits, torch.bool), exit_cost=stack(exit_costs), succ=succ,
                                 log_ratio=stack(ratios), f_next=f_next)


# ---------------------------------------------------------------------- dense candidate sets
# problem.candidates gives every source exactly M contiguous candidates, so the segment
# reductions of Successors are row reductions of an (num, M) view: one kernel instead of a
# scatter, a gather and an index_add per step (the same values, to rounding).
def dense_log_softmax(logits: torch.Tensor, num: int, M: int) -> torch.Tensor:
    """``Successors.log_softmax`` for ``num`` sources of M contiguous candidates each."""
    return torch.log_softmax(logits.reshape(num, M), 1).reshape(-1)


def dense_sample(log_probs: torch.Tensor, num: int, M: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``Successors.sample`` for ``num`` sources of M contiguous candidates each: flat indices of
    one draw per source, by inverse CDF on each row (the same uniform draws as ``segment_sample``)."""
    csum = torch.cumsum(torch.exp(log_probs.detach()).reshape(num, M), 1)
    u = torch.rand(num, generator=generator, dtype=csum.dtype, device=csum.device)
    idx = torch.searchsorted(csum, (u * csum[:, -1]).unsqueeze(1), right=True).squeeze(1).clamp_(max=M - 1)
    return torch.arange(num, device=csum.device) * M + idx
