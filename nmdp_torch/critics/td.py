"""A neural critic fitted to TD(λ) targets (MATH.md §6).

Each fit recomputes λ-returns with the current network (targets held fixed within a
pass) and regresses v_ψ(x_t) on them:

    G_t = c_t − ρ + ḡ [ (1 − λ) v(x_{t+1}) + λ G_{t+1} ],   G at an exit = terminal value,
    G after the last step = v(x_L) (bootstrap at truncation).

IH subtracts the batch average cost ρ and fixes the constant so that the visited states
average to zero. Gradients are averaged across ``torchrun`` workers.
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
                 epochs: int = 20, minibatch: int = 4096, generator: torch.Generator | None = None):
        super().__init__(formulation, gamma)
        self.net, self.featurize = net, featurize
        self.lam, self.epochs, self.minibatch = float(lam), int(epochs), int(minibatch)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.offset = 0.0
        self.generator = generator

    def _v(self, states: torch.Tensor) -> torch.Tensor:
        return self.net(self.featurize(states)).squeeze(-1)

    def values(self, states: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self._v(states) - self.offset

    @torch.no_grad()
    def lambda_returns(self, batch: CriticBatch) -> torch.Tensor:
        g, lam = self.gbar, self.lam
        v_next = self._v(batch.states[:, 1:])
        v_next = torch.where(batch.terminal_next, batch.terminal_value, v_next)
        B, L = batch.active.shape
        G = torch.zeros(B, L, dtype=v_next.dtype)
        nxt = v_next[:, -1] if L else None
        for t in reversed(range(L)):
            # G_{t+1} is only used where x_{t+1} is live: exits take the terminal value.
            boot = torch.where(batch.terminal_next[:, t], v_next[:, t], (1 - lam) * v_next[:, t] + lam * nxt)
            G[:, t] = batch.cost[:, t] - self.rho + g * boot
            nxt = G[:, t]  # rows inactive at t come after an exit: masked out of the loss
        return G

    def fit(self, batch: CriticBatch, reuse: bool = True) -> dict[str, float]:
        if self.formulation.average_cost:
            self.rho = self.average_cost(batch)
        mask = batch.active
        x = batch.states[:, :-1][mask]
        # The same number of minibatches on every torchrun worker (their collectives must pair up).
        n_max = torch.tensor([float(x.shape[0])])
        distributed.all_reduce_max([n_max])
        num_batches = max(1, math.ceil(float(n_max) / self.minibatch))
        total = 0.0
        for _ in range(self.epochs):
            target = self.lambda_returns(batch)[mask]
            perm = torch.randperm(x.shape[0], generator=self.generator)
            total = 0.0
            for idx in torch.tensor_split(perm, num_batches):
                if idx.numel() == 0:
                    idx = perm[:1]
                loss = ((self._v(x[idx]) - target[idx]) ** 2).mean()
                self.opt.zero_grad()
                loss.backward()
                distributed.all_reduce_mean([p.grad for p in self.net.parameters() if p.grad is not None])
                self.opt.step()
                total += float(loss.detach()) * idx.numel()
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
                 "offset": self.offset, "rho": self.rho}
        if self.generator is not None:   # the minibatch order: a resumed run repeats the uninterrupted one
            state["generator"] = self.generator.get_state()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.opt.load_state_dict(state["opt"])
        self.offset, self.rho = float(state["offset"]), float(state["rho"])
        if self.generator is not None and "generator" in state:
            self.generator.set_state(state["generator"])
