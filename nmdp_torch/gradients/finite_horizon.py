"""Finite-horizon estimators (MATH.md §3): NMDP-REINFORCE (Theorem 1) and its relatives.

Every estimator here is written as a *surrogate*: a scalar whose autograd gradient with
respect to θ is the estimate, so one backward pass serves any parameterisation.
"""

from __future__ import annotations

import torch


def cost_to_go(step_cost: torch.Tensor, final_cost: torch.Tensor | None = None) -> torch.Tensor:
    """C_t = Σ_{s ≥ t} ℓ_s + ℓ_f for every t: (K, T) from step costs (K, T) and final costs (K,)."""
    c = torch.flip(torch.cumsum(torch.flip(step_cost, [1]), 1), [1])
    return c if final_cost is None else c + final_cost.unsqueeze(1)


def baseline_subtract(c: torch.Tensor, baseline: str) -> torch.Tensor:
    """Subtract a per-time-step baseline across the K rollouts (dim 0).

    ``"loo"``: leave-one-out mean (unbiased); ``"mean"``: batch mean (bias O(1/K));
    ``"none"``: nothing.
    """
    K = c.shape[0]
    if baseline == "none" or K < 2:
        return c
    if baseline == "mean":
        return c - c.mean(0, keepdim=True)
    if baseline == "loo":
        return c - (c.sum(0, keepdim=True) - c) / (K - 1)
    raise ValueError(f"unknown baseline {baseline!r} (loo, mean, none)")


def theorem1_surrogate(log_prob: torch.Tensor, step_cost: torch.Tensor,
                       final_cost: torch.Tensor | None = None, *, baseline: str = "loo",
                       causal: bool = True) -> torch.Tensor:
    """NMDP-REINFORCE, Theorem 1: ∇_θ of this scalar is the estimate of

        g = E_X[ S(X) Σ_{t<T} ∇_θ log Π_θ(x_{t+1} | x_t, t) ]

    from K sampled *state* trajectories: ``log_prob`` (K, T) holds log Π_θ(x_{t+1}|x_t, t),
    differentiable in θ; ``step_cost`` (K, T) holds ℓ_t(x_t, x_{t+1}) and ``final_cost`` (K,)
    ℓ_f(x_T) (both treated as constants). With ``causal`` the score at t multiplies only
    the cost from t on (unbiased: earlier costs are independent of later scores); the
    baseline is subtracted per time step.
    """
    if causal:
        weight = cost_to_go(step_cost, final_cost)
    else:
        total = step_cost.sum(1) + (0.0 if final_cost is None else final_cost)
        weight = total.unsqueeze(1).expand_as(step_cost)
    weight = baseline_subtract(weight.detach(), baseline)
    return (weight * log_prob).sum(1).mean(0)
