"""Natural policy gradient for infinite-horizon problems: d = F⁻¹ g.

F = Σ_x μ(x) E_{x'∼Π(·|x)}[ ∇log Π(x'|x) ∇log Π(x'|x)ᵀ ] is the Fisher information of the
policy under the same visitation μ that weights the gradient; for a tilt it equals
Σ_x μ(x) Cov_Π[∇f].

* Any parameterisation: conjugate gradients on F d = g with Fisher-vector products (one
  forward-mode JVP and one backward pass each), as in natural actor-critic and TRPO.
* A table tilt: Theorem 8 reads g = −F w with w = ḡ v − f (LMDP) or ḡ v + ℓ (NMDP), so
  F⁻¹ g = −w on every state some visited state can move to (up to the constants that do
  not change Π). No solve is needed, and for the LMDP the unit natural step f ← f + w =
  ḡ v_f is exactly soft policy iteration, which converges quadratically.

Why it matters: plain gradient steps stall on softmax plateaus. A state whose tilt is far
too high is never entered, so its gradient vanishes with its probability; L-BFGS and Adam
from f = 0 stop percent-level short of J* on a 10×10 grid (README, "How the infinite-horizon
trainer learns, and what it reaches": "Natural gradient, not plain gradient").
"""

from __future__ import annotations

import warnings
from typing import Sequence

import torch
from torch.func import functional_call, jvp

from .. import distributed
from ..policies.tilted import TableTilt
from ..problems.successors import Successors

# torch's forward-mode AD registers its decompositions through torch.jit.script, which warns.
warnings.filterwarnings("ignore", message="`torch.jit.script` is deprecated", category=FutureWarning)


def _dot(a: Sequence[torch.Tensor], b: Sequence[torch.Tensor]) -> torch.Tensor:
    return sum((x * y).sum() for x, y in zip(a, b))


def fisher_vector_product(policy, succ: Successors, mu: torch.Tensor, vec: Sequence[torch.Tensor],
                          damping: float = 0.0) -> list[torch.Tensor]:
    """(F + damping·I) v for the policy's Fisher information under visitation ``mu``."""
    names = [n for n, _ in policy.named_parameters()]
    params = [p for _, p in policy.named_parameters()]

    def log_prob(*ps):
        return functional_call(policy, dict(zip(names, ps)), (succ,))

    log_pi, a = jvp(log_prob, tuple(p.detach() for p in params), tuple(vec))   # a = ∇log Πᵀ v
    weight = (mu[succ.seg] * torch.exp(log_pi) * a).detach()
    lp = policy.log_prob(succ)
    Fv = torch.autograd.grad((weight * lp).sum(), params, allow_unused=True, materialize_grads=True)
    return [f + damping * v for f, v in zip(Fv, vec)]


def conjugate_gradient_direction(policy, succ: Successors, mu: torch.Tensor, grads: Sequence[torch.Tensor], *,
                                 damping: float = 1e-6, max_iter: int = 50,
                                 rtol: float = 1e-10) -> tuple[list[torch.Tensor], int]:
    """Solve (F + damping·Σμ·I) d = g by conjugate gradients; returns (d, iterations).

    Under ``torchrun`` each Fisher-vector product is averaged across workers (as ``grads``
    already are), so every rank solves the same system and takes the same step.
    """
    damp = damping * float(distributed.all_reduce_mean_scalar(float(mu.sum())))
    x = [torch.zeros_like(g) for g in grads]
    r = [g.clone() for g in grads]
    p = [g.clone() for g in grads]
    rr = _dot(r, r)
    stop = (rtol ** 2) * rr
    it = 0
    while it < max_iter and rr > stop and rr > 0:
        Ap = fisher_vector_product(policy, succ, mu, p, damp)
        distributed.all_reduce_mean(Ap)
        alpha = rr / _dot(p, Ap)
        x = [xi + alpha * pi for xi, pi in zip(x, p)]
        r = [ri - alpha * ai for ri, ai in zip(r, Ap)]
        rr_new = _dot(r, r)
        p = [ri + (rr_new / rr) * pi for ri, pi in zip(r, p)]
        rr = rr_new
        it += 1
    return x, it


def table_natural_direction(w: torch.Tensor, support: torch.Tensor) -> list[torch.Tensor]:
    """F⁻¹ g for a table tilt in closed form: −w on the ``support`` (the states some visited
    state can move to; elsewhere F is zero and the direction is 0).

    ``w`` (n,) is Theorem 8's w at every state; w(x') depends on x' alone.
    """
    return [torch.where(support, -w.detach(), torch.zeros_like(w))]


def natural_direction(policy, succ: Successors, mu: torch.Tensor, grads: Sequence[torch.Tensor],
                      w: torch.Tensor | None = None, **cg) -> tuple[list[torch.Tensor], int]:
    """The natural gradient direction F⁻¹ g (closed form for table tilts given ``w``, else CG).

    Under ``torchrun`` the workers' successor sets are pooled, so every rank takes the same step.
    """
    if w is not None and isinstance(getattr(policy, "tilt", None), TableTilt):
        support = torch.zeros(w.shape[0], dtype=w.dtype)
        support[succ.next] = 1.0
        distributed.all_reduce_max([support])
        return table_natural_direction(w, support > 0), 0
    return conjugate_gradient_direction(policy, succ, mu, grads, **cg)
