"""Finite-horizon estimators (MATH.md §3): NMDP-REINFORCE (Theorem 1) and its relatives.

* gradients are written as *surrogates*: a scalar whose autograd gradient with respect to θ is
  the estimate, so one backward pass serves any parameterisation —
  :func:`theorem1_surrogate` (NMDP-REINFORCE), :func:`remark1_reinforce_surrogate` (classical);
* the others take per-rollout scores ∇_θ log Π_θ(X_k) (K, P) and return a direction —
  :func:`theorem2_gauss_newton_step`, :func:`theorem4_pi2_paper_direction`,
  :func:`pi2_reference_direction` (basis activations instead of scores).

Costs are costs (lower is better): g is ∇ of an expected cost and descent is θ − η g; PI²
directions are updates to *add*.
"""

from __future__ import annotations

import math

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


def remark1_reinforce_surrogate(action_log_prob: torch.Tensor, step_cost: torch.Tensor,
                                final_cost: torch.Tensor | None = None, *, baseline: str = "loo",
                                causal: bool = True) -> torch.Tensor:
    """Classical (state–action) REINFORCE, the contrast of Remark 1 (MATH.md §3):

        g = E_{X,U}[ S(X) Σ_{t<T} ∇_θ log π_θ(u_t | x_t, t) ]

    ``action_log_prob`` (K, T) holds log π_θ(a_t|x_t) of the stochastic policy's own actions;
    the system's noise is not in the score, it only adds variance to S. Same baselines and
    causality as :func:`theorem1_surrogate` (the weighting is identical, the score is not).
    """
    return theorem1_surrogate(action_log_prob, step_cost, final_cost, baseline=baseline, causal=causal)


def theorem2_gauss_newton_matrix(scores: torch.Tensor, costs: torch.Tensor) -> torch.Tensor:
    """Theorem 2 (MATH.md §3): the Gauss–Newton Hessian approximation

        H ≈ E_X[ S(X) ∇_θ log Π_θ(X) ∇_θ log Π_θ(X)ᵀ ],   ∇ log Π_θ(X) = Σ_t ∇ log Π_θ(x_{t+1}|x_t, t),

    estimated as (1/K) Σ_k S_k s_k s_kᵀ from per-rollout scores ``scores`` (K, P) and costs
    ``costs`` (K,). Positive semi-definite whenever S ≥ 0 (a sum of S_k s_k s_kᵀ).
    Dense (P, P): for small P and for tests; training uses :func:`theorem2_gauss_newton_step`.
    """
    if (costs < 0).any():
        raise ValueError("Theorem 2 needs S(X) >= 0")
    w = costs / costs.shape[0]
    return (scores * w.unsqueeze(1)).T @ scores


def theorem2_gauss_newton_step(scores: torch.Tensor, costs: torch.Tensor, grad: torch.Tensor,
                               damping: float) -> tuple[torch.Tensor, float]:
    """(H + λI)⁻¹ g for Theorem 2's H = AᵀA, A = diag(√(S/K)) · scores, without forming H:
    (AᵀA + λI)⁻¹ g = (g − Aᵀ (AAᵀ + λI)⁻¹ A g) / λ  (a K×K solve, any number of parameters P).

    λ = ``damping`` · tr(H)/P (relative damping, so it is scale-free). Returns (step, λ).
    """
    if (costs < 0).any():
        raise ValueError("Theorem 2 needs S(X) >= 0")
    K, P = scores.shape
    A = scores * torch.sqrt(costs / K).unsqueeze(1)
    lam = float(damping) * float((A * A).sum()) / P
    lam = max(lam, torch.finfo(scores.dtype).tiny)
    small = A @ A.T + lam * torch.eye(K, dtype=A.dtype, device=A.device)
    inner = torch.linalg.solve(small, A @ grad)
    return (grad - A.T @ inner) / lam, lam


def pi2_weights(costs: torch.Tensor, lam: float) -> torch.Tensor:
    """w_k = exp(−S_k/λ) / Σ_j exp(−S_j/λ), by a softmax (logsumexp-stable)."""
    return torch.softmax(-costs / lam, 0)


def risk_seeking_objective(costs: torch.Tensor, lam: float) -> torch.Tensor:
    """The sample estimate of Theorem 4's objective −λ log E[exp(−S(X)/λ)]:
    −λ (logsumexp_k(−S_k/λ) − log K)."""
    K = costs.shape[0]
    return -lam * (torch.logsumexp(-costs / lam, 0) - math.log(K))


def theorem4_pi2_paper_direction(scores: torch.Tensor, costs: torch.Tensor, lam: float,
                                 noise_var: float) -> torch.Tensor:
    """PI², *paper form* (Theorem 3; MATH.md §3): θ_t ← θ_t + Σ_k w_k ε_{t,k}, w = softmax(−S/λ).

    Written for any policy through the Theorem 3 score ∇_θ log Π_θ(X_k) = Σ_t (∂u_c/∂θ)ᵀ ε_{t,k}/Var(ε):
    the direction is Var(ε) · Σ_k w_k ∇_θ log Π_θ(X_k), which for the open-loop
    parameterisation u_c = θ_t is exactly Σ_k w_k ε_{t,k}. ``scores`` (K, P) per-rollout,
    ``noise_var`` = Var(ε) = σ²/dt.

    Theorem 4: λ Σ_k w_k ∇log Π(X_k) is the (self-normalised) estimate of −∇_θ of the
    risk-seeking objective −λ log E[exp(−S/λ)], so this direction is −∇ of it up to the scale
    Var(ε)/λ. As λ → ∞, λ(Σ_k w_k s_k − s̄) → −(1/K) Σ_k (S_k − S̄) s_k: the NMDP-REINFORCE
    estimate with a mean baseline (s̄, the mean score, has expectation zero).
    """
    return noise_var * (pi2_weights(costs, lam).unsqueeze(1) * scores).sum(0)


def pi2_reference_direction(basis: torch.Tensor, noise: torch.Tensor, cost_to_go: torch.Tensor,
                            h: float = 10.0, time_invariant: bool = True) -> torch.Tensor:
    """PI², *reference form* (Theodorou et al. 2010 / Schaal's code; MATH.md §3).

    ``basis`` (K, T, B): g_{t,k} = ∂u_c/∂θ at (x_{t,k}, t) over the B weights in use at t
    (the basis activations); ``noise`` (K, T): the exploration ε_{t,k} in torque space;
    ``cost_to_go`` (K, T): S_{t,k}, the cost from t on of rollout k.

    * P_{t,k} = softmax_k(−h (S_{t,k} − min_k S_{t,k}) / (max_k S_{t,k} − min_k S_{t,k}));
    * projected noise: M_t ε with M_t = R⁻¹ g gᵀ/(gᵀR⁻¹g), R = I; torque noise ε acts on θ as
      the minimum-norm parameter perturbation g ε / (gᵀg), so δθ_t = Σ_k P_{t,k} g_{t,k} ε_{t,k}/(g_{t,k}ᵀ g_{t,k});
    * time-invariant θ: δθ_j = Σ_t (T − t) ḡ_{t,j} δθ_{t,j} / Σ_t (T − t) ḡ_{t,j}, the time
      weighting times the (probability-weighted) activation ḡ_{t,j} = Σ_k P_{t,k} g_{t,k,j},
      normalised per basis function. Time-varying θ: δθ_t itself, shape (T, B).

    Returns the update to *add* to θ (PI² steps with η = 1).
    """
    K, T, B = basis.shape
    lo = cost_to_go.min(0, keepdim=True).values
    hi = cost_to_go.max(0, keepdim=True).values
    span = torch.where(hi - lo > 0, hi - lo, torch.ones_like(hi))
    P = torch.softmax(-h * (cost_to_go - lo) / span, 0)                      # (K, T)
    gg = (basis * basis).sum(-1).clamp_min(torch.finfo(basis.dtype).tiny)   # (K, T)
    dtheta_t = (P.unsqueeze(-1) * basis * (noise / gg).unsqueeze(-1)).sum(0)  # (T, B)
    if not time_invariant:
        return dtheta_t
    g_bar = (P.unsqueeze(-1) * basis).sum(0)                                  # (T, B)
    w = (T - torch.arange(T, dtype=basis.dtype, device=basis.device)).unsqueeze(1) * g_bar
    return (w * dtheta_t).sum(0) / w.sum(0).clamp_min(torch.finfo(basis.dtype).tiny)


def pi2_reference_direction_general(jacobian: torch.Tensor, noise: torch.Tensor, cost_to_go: torch.Tensor,
                                    h: float = 10.0) -> torch.Tensor:
    """PI², reference form, for any differentiable policy with m inputs and shared θ (MATH.md §3).

    ``jacobian`` (K, T, m, P): g_{t,k} = ∂u_c/∂θ at (x_{t,k}, t); ``noise`` (K, T, m): ε_{t,k};
    ``cost_to_go`` (K, T). The same steps as :func:`pi2_reference_direction` with the basis
    activations replaced by the policy's Jacobian:

    * P_{t,k} = softmax_k(−h (S_{t,k} − min_k S_{t,k}) / (max_k − min_k));
    * the input noise as the minimum-norm parameter perturbation δθ_{t,k} = gᵀ (g gᵀ)⁻¹ ε
      (for m = 1: g ε/(gᵀg), the reference form's projection);
    * δθ_t = Σ_k P_{t,k} δθ_{t,k}, averaged over t with weights (T − t) ḡ_{t,j},
      ḡ_{t,j} = Σ_k P_{t,k} Σ_i |g_{t,k,i,j}| (the activation of parameter j; for the RBF
      policy, whose activations are positive, the reference form's own weighting).

    Returns the update to *add* to θ (P,).
    """
    K, T, m, Pn = jacobian.shape
    lo = cost_to_go.min(0, keepdim=True).values
    hi = cost_to_go.max(0, keepdim=True).values
    span = torch.where(hi - lo > 0, hi - lo, torch.ones_like(hi))
    P = torch.softmax(-h * (cost_to_go - lo) / span, 0)                            # (K, T)
    G = jacobian @ jacobian.transpose(-1, -2)                                        # (K, T, m, m)
    tiny = torch.finfo(jacobian.dtype).eps * G.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(1e-300)
    G = G + tiny[..., None, None] * torch.eye(m, dtype=jacobian.dtype, device=jacobian.device)
    z = torch.linalg.solve(G, noise.unsqueeze(-1)).squeeze(-1)                      # (K, T, m)
    delta = (jacobian * z.unsqueeze(-1)).sum(-2)                                      # (K, T, P)
    dtheta_t = (P.unsqueeze(-1) * delta).sum(0)                                      # (T, P)
    g_bar = (P.unsqueeze(-1) * jacobian.abs().sum(-2)).sum(0)                        # (T, P)
    w = (T - torch.arange(T, dtype=jacobian.dtype, device=jacobian.device)).unsqueeze(1) * g_bar
    return (w * dtheta_t).sum(0) / w.sum(0).clamp_min(torch.finfo(jacobian.dtype).tiny)
