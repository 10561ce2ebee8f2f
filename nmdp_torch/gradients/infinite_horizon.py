"""Infinite-horizon policy gradients: Theorems 5, 6, 7 (any parameterisation) and the
corrected Theorem 8 (tilted policies), MATH.md §4–5.

Every estimator takes the same inputs:

* ``succ``: the successors of a batch of source states x (enumerated on tables, drawn
  candidates on continuous problems), see :mod:`nmdp_torch.problems.successors`;
* ``mu``: one weight per source state — the visitation μ(x);
* ``v_next``: the critic's state value v(x') at every candidate (terminal values included);
* ``cost_next``: ℓ(x, x') at every candidate (NMDP costs only).

The two modes are two ways of filling ``mu``: **exact** — every state with its exact
visitation weight (:func:`exact_visitation`); **sampled** — the states visited by on-policy
rollouts with Monte-Carlo weights (:func:`sampled_visitation`). The expectation over Next(x)
is enumerated in both.

Each estimator is a surrogate whose autograd gradient is the estimate, so one backward
pass gives ∇_θ for any f_θ. ``g`` is the gradient of a *cost*: descend along −g.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from ..formulation import Formulation
from ..problems.successors import Successors


def _grad(surrogate: torch.Tensor, params: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    return list(torch.autograd.grad(surrogate, list(params), allow_unused=True, materialize_grads=True))


def state_value_gradient(policy, succ: Successors, mu: torch.Tensor, v_next: torch.Tensor,
                         gbar: float, params: Sequence[torch.Tensor], *, cost_type: str = "lmdp",
                         cost_next: torch.Tensor | None = None) -> list[torch.Tensor]:
    """The common form of Theorems 5–7 (MATH.md §4), for any parameterisation:

        g = Σ_x μ(x) Σ_{x'} ∇_θ Π_θ(x'|x) [ ḡ v(x') + log Π_θ(x'|x)/P0(x'|x) ]

    (NMDP: the bracket is ḡ v(x') + ℓ(x, x')). Only a state value is needed.
    """
    log_pi = policy.log_prob(succ)
    if cost_type == "lmdp":
        bracket = gbar * v_next + (log_pi - succ.log_base)
    else:
        bracket = gbar * v_next + cost_next
    surrogate = (mu[succ.seg] * torch.exp(log_pi) * bracket.detach()).sum()
    return _grad(surrogate, params)


def theorem5_ihd_gradient(policy, succ, mu, v_next, gamma: float, params, **cost) -> list[torch.Tensor]:
    """Theorem 5 (discounted): ḡ = γ, μ the *unnormalised* discounted visitation
    μ = μ0 + γ μΠ (MATH.md §4, §9.2)."""
    return state_value_gradient(policy, succ, mu, v_next, gamma, params, **cost)


def theorem6_fe_gradient(policy, succ, mu, v_next, params, **cost) -> list[torch.Tensor]:
    """Theorem 6 (first exit): ḡ = 1, μ the expected visits before exit, sources the
    non-terminal states only; v(x') = terminal value on terminal x'."""
    return state_value_gradient(policy, succ, mu, v_next, 1.0, params, **cost)


def theorem7_ih_gradient(policy, succ, mu, v_next, params, **cost) -> list[torch.Tensor]:
    """Theorem 7 (average cost): ḡ = 1, μ the stationary distribution, v the differential
    value (its constant is irrelevant because Σ_{x'} ∇Π(x'|x) = 0)."""
    return state_value_gradient(policy, succ, mu, v_next, 1.0, params, **cost)


def theorem8_gradient(policy, succ: Successors, mu: torch.Tensor, v_next: torch.Tensor,
                      gbar: float, params: Sequence[torch.Tensor], *, cost_type: str = "lmdp",
                      cost_next: torch.Tensor | None = None, f_next: torch.Tensor | None = None,
                      chunk: int | None = None) -> list[torch.Tensor]:
    """Theorem 8, corrected (MATH.md §5), for tilted policies Π_θ ∝ P0 exp(−f_θ):

        g = − Σ_x μ(x) Cov_{x'∼Π(·|x)}[ ∇_θ f_θ(x'), w(x') ]

    with w = ḡ v − f (LMDP) or w = ḡ v + ℓ (NMDP, state cost ℓ(x')), ḡ = γ (IHD) or 1
    (FE, IH) and μ the visitation of that formulation. Exact for every formulation; the
    surrogate −Σ_x μ(x) Σ_{x'} Π(x'|x) f_θ(x') (w(x') − Π[w](x)) has this gradient.

    ``f_next``: f_θ at every candidate, already computed at *this* θ (the rollouts drew from
    it), so only the differentiated pass is left. ``chunk``: candidates per forward/backward
    pass (the surrogate is linear in f_θ, so the per-chunk gradients add up to the same g;
    with ``f_next`` given). The coefficients are float64 whatever the network's dtype.
    """
    if f_next is None:
        f_diff = policy.f(succ.next)
        f_const = f_diff.detach()
    else:
        f_diff, f_const = None, f_next.detach()
    weight = theorem8_weights(succ, mu, v_next, gbar, f_const.to(torch.float64), cost_type, cost_next)
    surrogate = lambda w, f: -(w.to(f.dtype) * f).sum()
    if f_diff is not None:
        return _grad(surrogate(weight, f_diff), params)
    n = len(succ)
    step = n if not chunk else int(chunk)
    grads = None
    for lo in range(0, n, step):
        part = _grad(surrogate(weight[lo:lo + step], policy.f(succ.next[lo:lo + step])), params)
        grads = part if grads is None else [g.add_(p) for g, p in zip(grads, part)]
    return grads if grads is not None else _grad(policy.f(succ.next[:0]).sum(), params)


def theorem8_weights(succ: Successors, mu: torch.Tensor, v_next: torch.Tensor, gbar: float,
                     f_next: torch.Tensor, cost_type: str = "lmdp",
                     cost_next: torch.Tensor | None = None) -> torch.Tensor:
    """The per-candidate factor μ(x) Π(x'|x) (w(x') − Π[w](x)) of Theorem 8's surrogate
    (constants in θ: −Σ_i weight_i f_θ(x'_i) has the gradient g)."""
    log_pi = succ.log_softmax(succ.log_base - f_next)
    pi = torch.exp(log_pi)
    w = theorem8_w(f_next, v_next, gbar, cost_type, cost_next)
    w_centred = w - succ.expect(pi, w)[succ.seg]
    return (mu[succ.seg] * pi * w_centred).detach()


def theorem8_w(f_next: torch.Tensor, v_next: torch.Tensor, gbar: float, cost_type: str = "lmdp",
               cost_next: torch.Tensor | None = None) -> torch.Tensor:
    """w(x') of Theorem 8: ḡ v(x') − f(x') (LMDP) or ḡ v(x') + ℓ(x') (NMDP)."""
    return gbar * v_next + (-f_next if cost_type == "lmdp" else cost_next)


def theorem8_gradient_expanded(policy, problem, mu: torch.Tensor, nu: torch.Tensor, v: torch.Tensor,
                               gbar: float, params: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """The expanded (paper-style) form of Theorem 8 on a table, LMDP cost:

        g = Σ_x μ(x) Π[∇f](x) Π[w](x) − Σ_{x'} ν(x') ∇f(x') w(x'),   ν(x') = Σ_x μ(x) Π(x'|x)

    The right ν is (μ − μ0)/γ for IHD, m − μ0 (terminals included) for FE, μ for IH; the
    paper's "similar results hold" with γ = 1 gives wrong FE and IH gradients (MATH.md §9.1).
    Kept to demonstrate that in the tests; use :func:`theorem8_gradient`.
    """
    succ = problem.successors()
    f_all = policy.f(torch.arange(problem.n))
    log_pi = succ.log_softmax(succ.log_base - f_all.detach()[succ.next])
    pi = torch.exp(log_pi)
    w = (gbar * v - f_all).detach()
    Pi_w = succ.expect(pi, w[succ.next])
    Pi_f = succ.expect(pi, f_all[succ.next])      # differentiable: Π[∇f] by autograd
    surrogate = (mu * Pi_f * Pi_w).sum() - (nu * f_all * w).sum()
    return _grad(surrogate, params)


# ----------------------------------------------------------------------------- modes

@dataclass
class Visitation:
    """Source states and their weights μ(x) for an estimator."""

    states: torch.Tensor
    weights: torch.Tensor


def exact_visitation(problem, evaluation, formulation: Formulation | str) -> Visitation:
    """Every state with its exact μ (FE: non-terminal states only)."""
    states = problem.nonterminal if Formulation.of(formulation).first_exit else torch.arange(problem.n)
    return Visitation(states, evaluation.mu[states])


def sampled_visitation(traj, formulation: Formulation | str, gamma: float | None, n: int) -> Visitation:
    """Monte-Carlo μ from on-policy rollouts (:class:`~nmdp_torch.rollouts.tabular.Trajectories`):

    IHD: Σ_t γ^t 1[x_t = x] averaged over rollouts (unnormalised, as Theorem 5 needs);
    FE: visits to non-terminal states before exit, averaged over rollouts;
    IH: the fraction of post-burn-in steps spent in x.
    Visits are pooled per state, so each distinct state's successors are enumerated once.
    """
    w = Formulation.of(formulation, gamma).visit_weights(traj.active, traj.burn_in)
    mu = torch.zeros(n, dtype=w.dtype).index_add(0, traj.states[:, :-1].reshape(-1), w.reshape(-1))
    states = torch.nonzero(mu > 0).squeeze(-1)
    return Visitation(states, mu[states])


def tabular_gradient(estimator: str, policy, problem, visitation: Visitation, v: torch.Tensor,
                     formulation: Formulation | str, gamma: float | None, params,
                     succ: Successors | None = None) -> list[torch.Tensor]:
    """Wire a tabular problem into the estimators: enumerate Next(x) of the visited states
    and look up v and ℓ there."""
    form = Formulation.of(formulation, gamma)
    succ = problem.successors(visitation.states) if succ is None else succ
    v_next = v[succ.next]
    cost = dict(cost_type=problem.cost_type, cost_next=problem.q[succ.next])
    mu = visitation.weights
    if estimator == "theorem8":
        if not getattr(policy, "is_tilted", False):
            raise ValueError("estimator=theorem8 needs a tilted policy; use estimator=state_value")
        return theorem8_gradient(policy, succ, mu, v_next, form.gbar, params, **cost)
    if form.discounted:
        return theorem5_ihd_gradient(policy, succ, mu, v_next, form.gamma, params, **cost)
    if form.first_exit:
        return theorem6_fe_gradient(policy, succ, mu, v_next, params, **cost)
    return theorem7_ih_gradient(policy, succ, mu, v_next, params, **cost)
