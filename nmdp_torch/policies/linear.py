"""Linear feedback u_t = K_t x_t on a linear dynamical system (paper §5.2).

The free entries of K_t sit on a :class:`~nmdp_torch.problems.lds.GainPattern` (the problem's
decentralisation mask, or every entry); the gains are time-varying, ``values`` (T, nnz), or
shared over time, (1, nnz). The policy is deterministic: the exploration is the actuator
noise ε_t, so the transition density Π_θ(x_{t+1} | x_t) is that of ε_t recovered from the
states (MATH.md §3, inverse dynamics).
"""

from __future__ import annotations

import torch

from ..errors import ConfigError
from ..problems.lds import DTYPE, LDSProblem


class LinearGains(torch.nn.Module):
    def __init__(self, problem: LDSProblem, *, shared: bool = False, masked: bool = True, init: float = 0.0):
        super().__init__()
        self.pattern = problem.gain_pattern(masked)
        self.shared = bool(shared)
        self.horizon = problem.horizon
        rows = 1 if shared else problem.horizon
        self.values = torch.nn.Parameter(torch.full((rows, self.pattern.nnz), float(init), dtype=DTYPE))

    def dense(self) -> torch.Tensor:
        """The gains as dense matrices (T or 1, p, n)."""
        return self.pattern.dense(self.values)

    def gain(self, t: int) -> torch.Tensor:
        return self.dense()[0 if self.shared else t]

    def commanded(self, xs: torch.Tensor) -> torch.Tensor:
        """u_t = K_t x_t for states xs (num, T+1, n): (num, T, p), differentiable in the gains."""
        K = self.dense().expand(self.horizon, -1, -1)
        return torch.einsum("tpn,btn->btp", K, xs[:, :-1])


def check_inverse_dynamics(problem: LDSProblem) -> None:
    """The sampled estimator needs ε recoverable from (x_t, x_{t+1}) and a density for it."""
    if int(torch.linalg.matrix_rank(problem.B)) < problem.p:
        raise ConfigError("the sampled estimator needs B of full column rank (inverse dynamics)")
    if int(torch.linalg.cholesky_ex(problem.Sigma)[1]) != 0:
        raise ConfigError("the sampled estimator needs a positive definite Sigma (a transition density)")


def transition_log_prob(problem: LDSProblem, policy: LinearGains, xs: torch.Tensor) -> torch.Tensor:
    """log Π_θ(x_{t+1} | x_t) for sampled states xs (num, T+1, n), up to a θ-free constant: (num, T).

    ε̂_t = B⁺(x_{t+1} − A x_t) − K_t x_t is the actuator noise that produced the step (B must
    have full column rank, Σ must be positive definite), and log Π_θ = log N(ε̂_t; 0, Σ) + const;
    its gradient is the Theorem 1 score ∂(K_t x_t)/∂θ · Σ⁻¹ ε̂_t.
    """
    B = problem.B
    chol = torch.linalg.cholesky(problem.Sigma)
    applied = torch.linalg.lstsq(B, (xs[:, 1:] - xs[:, :-1] @ problem.A.T).reshape(-1, problem.n).T).solution
    applied = applied.T.reshape(xs.shape[0], problem.horizon, problem.p).detach()   # K_t x_t + ε_t
    eps = applied - policy.commanded(xs)
    z = torch.linalg.solve_triangular(chol, eps.unsqueeze(-1), upper=False).squeeze(-1)
    return -0.5 * (z ** 2).sum(-1)
