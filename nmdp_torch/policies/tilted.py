"""Tilted policies Π_θ(x'|x) ∝ P0(x'|x) exp(−f_θ(x')) (MATH.md §1, Theorem 8).

The tilt f_θ is any differentiable map from states to reals: a table, or an MLP on state
features. Policies act on a :class:`~nmdp_torch.problems.successors.Successors` set, so the
same code serves enumerated tabular successors and drawn continuous candidates:

    log Π(x'|x) = log P0(x'|x) − f(x') − logsumexp_{x''}(log P0(x''|x) − f(x''))

computed per source state with a segment logsumexp (never exp(−f) directly).
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import nn

from ..problems.successors import Successors

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "silu": nn.SiLU}


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int = 1, activation: str = "tanh",
        dtype: torch.dtype = torch.float64) -> nn.Sequential:
    layers, d = [], in_dim
    for h in hidden:
        layers += [nn.Linear(d, h, dtype=dtype), ACTIVATIONS[activation]()]
        d = h
    layers.append(nn.Linear(d, out_dim, dtype=dtype))
    return nn.Sequential(*layers)


class TableTilt(nn.Module):
    """f(x) = θ_x, one parameter per state."""

    def __init__(self, n: int, init: float = 0.0, dtype: torch.dtype = torch.float64):
        super().__init__()
        self.f = nn.Parameter(torch.full((n,), float(init), dtype=dtype))

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.f[states]


class FeatureMLPTilt(nn.Module):
    """f(x) = MLP(φ(x)) with φ a fixed featuriser (a lookup table, or a function of a
    continuous state)."""

    def __init__(self, featurize: Callable[[torch.Tensor], torch.Tensor], in_dim: int,
                 hidden: Sequence[int] = (64, 64), activation: str = "tanh",
                 dtype: torch.dtype = torch.float64):
        super().__init__()
        self.featurize = featurize
        self.net = mlp(in_dim, hidden, 1, activation, dtype)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        # features in the network's dtype (a float32 network on float64 states) and on its
        # device: the states (and f, returned beside them) stay where the rollouts hold them,
        # only the network runs on the parameters' device
        feats = self.featurize(states)
        w = self.net[0].weight
        return self.net(feats.to(device=w.device, dtype=w.dtype)).squeeze(-1).to(feats.device)


class LookupFeatures(nn.Module):
    """φ(x) = features[x] for tabular states (a buffer, so it moves with the module)."""

    def __init__(self, features: torch.Tensor):
        super().__init__()
        self.register_buffer("table", features, persistent=False)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.table[states]


class SuccessorPolicy(nn.Module):
    """What every policy over a :class:`Successors` set offers, batched over its sources."""

    def log_prob(self, succ: Successors) -> torch.Tensor:
        raise NotImplementedError

    def expect(self, succ: Successors, h: torch.Tensor) -> torch.Tensor:
        """Π[h](x) = Σ_{x'} Π(x'|x) h(x') for every source x (``h`` given per candidate)."""
        return succ.expect(torch.exp(self.log_prob(succ)), h)

    def kl(self, succ: Successors) -> torch.Tensor:
        """KL(Π(·|x) ‖ P0(·|x)) for every source x (self-normalised on drawn candidates)."""
        log_pi = self.log_prob(succ)
        return succ.expect(torch.exp(log_pi), log_pi - succ.log_base)

    @torch.no_grad()
    def sample(self, succ: Successors, generator: torch.Generator | None = None) -> torch.Tensor:
        """One next state per source, drawn from Π."""
        return succ.next[succ.sample(self.log_prob(succ), generator)]


class TiltedPolicy(SuccessorPolicy):
    """Π_θ(x'|x) ∝ P0(x'|x) exp(−f_θ(x'))."""

    is_tilted = True

    def __init__(self, tilt: nn.Module):
        super().__init__()
        self.tilt = tilt

    def f(self, states: torch.Tensor) -> torch.Tensor:
        return self.tilt(states)

    def log_prob(self, succ: Successors) -> torch.Tensor:
        """log Π(x'|x) for every candidate of every source (differentiable in θ)."""
        return succ.log_softmax(succ.log_base - self.f(succ.next))

    forward = log_prob


class EdgeLogitPolicy(SuccessorPolicy):
    """Π_θ(x'|x) ∝ P0(x'|x) exp(−θ_{x→x'}): one logit per transition of a table.

    A policy that is *not* a state tilt, so Theorem 8 does not apply and Theorems 5–7
    (any parameterisation) must be used. θ = 0 is the passive dynamics.
    """

    is_tilted = False

    def __init__(self, nnz: int, dtype: torch.dtype = torch.float64):
        super().__init__()
        self.theta = nn.Parameter(torch.zeros(nnz, dtype=dtype))

    def log_prob(self, succ: Successors) -> torch.Tensor:
        if succ.edge is None:
            raise ValueError("EdgeLogitPolicy needs enumerated successors (tabular problems)")
        return succ.log_softmax(succ.log_base - self.theta[succ.edge])

    forward = log_prob
