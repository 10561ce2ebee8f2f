"""A neural critic fitted to TD(λ) targets (MATH.md §6).

Each fit recomputes λ-returns with the current network (targets held fixed within a
pass) and regresses v_ψ(x_t) on them:

    G_t = c_t − ρ + ḡ [ (1 − λ) v(x_{t+1}) + λ G_{t+1} ],   G at an exit = terminal value,
    G after the last step = v(x_L) (bootstrap at truncation).

IH subtracts the batch average cost ρ and fixes the constant so that the visited states
average to zero. Gradients are averaged across ``torchrun`` workers.

Speed: the network may run in float32 (:meth:`TDCritic.cast`; targets, returns and values
stay float64), and ``warm_epochs`` passes replace ``epochs`` on every fit after the first:
the network already holds the previous policy's value, which moved little (a warm start).
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import nn

from .. import distributed
from .base import Critic, CriticBatch


class TDCritic(Critic):
    def __init__(self, net: nn.Module, featurize: Callable[[torch.Tensor], torch.Tensor],
                 formulation, gamma: float | None = None, lam: float = 0.9, lr: float = 3e-3,
                 epochs: int = 20, minibatch: int = 4096, generator: torch.Generator | None = None,
                 warm_epochs: int | None = None):
        super().__init__(formulation, gamma)
        self.net, self.featurize = net, featurize
        self.lam, self.epochs, self.minibatch = float(lam), int(epochs), int(minibatch)
        self.warm_epochs = self.epochs if warm_epochs is None else int(warm_epochs)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.offset = 0.0
        self.generator = generator
        self.fits = 0                 # fits so far: the first is cold (``epochs``), later ones warm

    @property
    def dtype(self) -> torch.dtype:
        return next(self.net.parameters()).dtype

    def cast(self, dtype: torch.dtype) -> "TDCritic":
        """Run the network in ``dtype`` (float32: about twice as fast on a CPU); before the first fit."""
        if self.fits:
            raise RuntimeError("TDCritic.cast() must come before the first fit (Adam's moments would mix dtypes)")
        self.net.to(dtype)
        return self

    def _v(self, states: torch.Tensor) -> torch.Tensor:
        return self._v_features(self.featurize(states))

    def to(self, device: torch.device) -> "TDCritic":
        """Run the network (and Adam) on ``device``; before the first fit. Features, returns and
        values stay where the rollouts hold them (:meth:`_v_features` is the boundary)."""
        if self.fits:
            raise RuntimeError("TDCritic.to() must come before the first fit (Adam's moments would mix devices)")
        self.net.to(device)
        return self

    def _v_features(self, feats: torch.Tensor) -> torch.Tensor:
        w = next(self.net.parameters())
        return self.net(feats.to(device=w.device, dtype=w.dtype)).squeeze(-1).to(feats.device)

    def values(self, states: torch.Tensor) -> torch.Tensor:
        """v at ``states`` in float64 (whatever the network's dtype)."""
        with torch.no_grad():
            return self._v(states).to(torch.float64) - self.offset

    @torch.no_grad()
    def lambda_returns(self, batch: CriticBatch, v_next: torch.Tensor | None = None) -> torch.Tensor:
        """λ-returns (B, L) in float64; ``v_next`` (B, L): v(x_{t+1}) if already computed."""
        g, lam = self.gbar, self.lam
        if v_next is None:
            v_next = self._v(batch.states[:, 1:])
        v_next = torch.where(batch.terminal_next, batch.terminal_value, v_next.to(torch.float64))
        B, L = batch.active.shape
        # G_t = a_t + b_t G_{t+1}: exits take the terminal value (b_t = 0), live steps bootstrap
        # with (1 − λ) v(x_{t+1}) + λ G_{t+1}; one fused step per t on contiguous rows (L, B).
        term = batch.terminal_next
        a = (batch.cost - self.rho + g * torch.where(term, v_next, (1 - lam) * v_next)).T.contiguous()
        b = ((~term).to(a.dtype) * (g * lam)).T.contiguous()
        G = torch.empty(L, B, dtype=a.dtype)
        nxt = v_next[:, -1] if L else None
        for t in range(L - 1, -1, -1):
            nxt = G[t] = torch.addcmul(a[t], b[t], nxt)   # rows inactive at t: masked out of the loss
        return G.T

    def fit(self, batch: CriticBatch, reuse: bool = True) -> dict[str, float]:
        if self.formulation.average_cost:
            self.rho = self.average_cost(batch)
        mask = batch.active
        # features of x_0..x_L once per fit, in the network's dtype (the states do not change)
        feats = self.featurize(batch.states).to(self.dtype)
        x = feats[:, :-1][mask]
        # The same number of minibatches on every torchrun worker (their collectives must pair up).
        n_max = torch.tensor([float(x.shape[0])])
        distributed.all_reduce_max([n_max])
        num_batches = max(1, math.ceil(float(n_max) / self.minibatch))
        total = 0.0
        for _ in range(self.epochs if self.fits == 0 else self.warm_epochs):
            with torch.no_grad():
                v_next = self._v_features(feats[:, 1:])
            target = self.lambda_returns(batch, v_next)[mask].to(self.dtype)
            perm = torch.randperm(x.shape[0], generator=self.generator)
            total = 0.0
            for idx in torch.tensor_split(perm, num_batches):
                if idx.numel() == 0:
                    idx = perm[:1]
                loss = ((self._v_features(x[idx]) - target[idx]) ** 2).mean()
                self.opt.zero_grad()
                loss.backward()
                distributed.all_reduce_mean([p.grad for p in self.net.parameters() if p.grad is not None])
                self.opt.step()
                total += float(loss.detach()) * idx.numel()
        self.fits += 1
        if self.formulation.average_cost:
            visited = batch.states[:, :-1][batch.stationary & batch.active]
            with torch.no_grad():
                t = torch.tensor([float(self._v(visited).sum()), float(visited.shape[0])], dtype=torch.float64)
            distributed.all_reduce_sum(t)
            self.offset = float(t[0] / t[1]) if t[1] > 0 else 0.0
        out = {"critic_td_loss": total / max(1, x.shape[0])}
        if self.formulation.average_cost:
            out["critic_rho"] = self.rho
        return out

    def state_dict(self) -> dict:
        state = {"net": self.net.state_dict(), "opt": self.opt.state_dict(),
                 "offset": self.offset, "rho": self.rho, "fits": self.fits}
        if self.generator is not None:   # the minibatch order: a resumed run repeats the uninterrupted one
            state["generator"] = self.generator.get_state()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.opt.load_state_dict(state["opt"])
        self.offset, self.rho = float(state["offset"]), float(state["rho"])
        self.fits = int(state.get("fits", 1))   # an older checkpoint: it was fitted, so warm
        if self.generator is not None and "generator" in state:
            self.generator.set_state(state["generator"])
