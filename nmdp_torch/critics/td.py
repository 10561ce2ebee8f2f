"""A neural critic fitted to TD(λ) targets (MATH.md §6).

Each fit recomputes λ-returns with the current network (targets held fixed within a
pass) and regresses v_ψ(x_t) on them:

    G_t = c_t − ρ + ḡ [ (1 − λ) v(x_{t+1}) + λ G_{t+1} ],   G at an exit = terminal value,
    G after the last step = v(x_L) (bootstrap at truncation).

IH subtracts the batch average cost ρ and fixes the constant so that the visited states
average to zero. Gradients are averaged across ``torchrun`` workers.

Scale (``normalize``): the network predicts the *normalised* value, v = m + s · net(x), with m
and s the mean and standard deviation of the current λ-returns, re-estimated before every pass
while the function v is kept exactly (the last linear layer absorbs the change: Pop-Art, van
Hasselt et al. 2016). The class of functions and each pass's least-squares minimiser are those
of the plain critic (the loss is the plain one divided by s²), so the TD fixed point is the
same; what changes is that Adam's steps, which move the output by a roughly fixed amount whatever
the targets' scale, now move it in units of s. Without it the former acrobot_lmdp (values ~800)
gained ~30 per fit of 160 steps (docs/mujoco_lmdp.md). ``first_lam``: the λ of
the first fit only (1.0: Monte Carlo returns of the initial policy, bootstrapped only where a
rollout is cut), a warm start that does not wait for TD's contraction (γ(1−λ)/(1−γλ) = 0.95 per
pass at γ = 0.995, λ = 0.9) to carry the values in from the bootstrap.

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
                 warm_epochs: int | None = None, normalize: bool = False, first_lam: float | None = None):
        super().__init__(formulation, gamma)
        self.net, self.featurize = net, featurize
        self.lam, self.epochs, self.minibatch = float(lam), int(epochs), int(minibatch)
        self.warm_epochs = self.epochs if warm_epochs is None else int(warm_epochs)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.offset = 0.0
        self.generator = generator
        self.fits = 0                 # fits so far: the first is cold (``epochs``), later ones warm
        self.normalize = bool(normalize)
        self.first_lam = None if first_lam is None else float(first_lam)
        if self.first_lam is not None and not 0.0 <= self.first_lam <= 1.0:
            raise ValueError(f"first_lam must be in [0, 1], got {first_lam}")
        self.mu, self.sigma = 0.0, 1.0     # v = mu + sigma · net (normalize), else v = net
        if self.normalize:
            self._last = [m for m in self.net.modules() if isinstance(m, nn.Linear)][-1]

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
        out = self._net_out(feats)
        return self.mu + self.sigma * out.to(torch.float64) if self.normalize else out

    def _net_out(self, feats: torch.Tensor) -> torch.Tensor:
        """What the regression fits: v itself, or (normalize) the normalised (v − m)/s. The
        network runs on its own device; features and outputs stay where the rollouts hold them."""
        w = next(self.net.parameters())
        return self.net(feats.to(device=w.device, dtype=w.dtype)).squeeze(-1).to(feats.device)

    @torch.no_grad()
    def renormalise(self, targets: torch.Tensor) -> None:
        """Set (m, s) to the mean and std of ``targets`` keeping v(x) = m + s · net(x) unchanged
        at every x: the last layer's weights scale by s_old/s_new, its bias takes the shift."""
        t = torch.stack([targets.sum(), (targets * targets).sum(), targets.new_tensor(float(targets.numel()))])
        distributed.all_reduce_sum(t)   # every torchrun worker keeps the same (m, s)
        n = max(float(t[2]), 1.0)
        mu = float(t[0]) / n
        var = max(float(t[1]) / n - mu * mu, 0.0)
        sigma = max(math.sqrt(var), 1e-6 * max(1.0, abs(mu)), 1e-12)
        W, b = self._last.weight, self._last.bias
        W.mul_(self.sigma / sigma)
        b.copy_(((self.sigma * b.to(torch.float64) + self.mu - mu) / sigma).to(b.dtype))
        self.mu, self.sigma = mu, sigma

    def values(self, states: torch.Tensor) -> torch.Tensor:
        """v at ``states`` in float64 (whatever the network's dtype)."""
        with torch.no_grad():
            return self._v(states).to(torch.float64) - self.offset

    @torch.no_grad()
    def lambda_returns(self, batch: CriticBatch, v_next: torch.Tensor | None = None,
                       lam: float | None = None) -> torch.Tensor:
        """λ-returns (B, L) in float64; ``v_next`` (B, L): v(x_{t+1}) if already computed;
        ``lam``: this λ instead of the critic's."""
        g, lam = self.gbar, (self.lam if lam is None else float(lam))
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
        lam = self.first_lam if self.fits == 0 and self.first_lam is not None else self.lam
        for _ in range(self.epochs if self.fits == 0 else self.warm_epochs):
            with torch.no_grad():
                v_next = self._v_features(feats[:, 1:])
            target = self.lambda_returns(batch, v_next, lam)[mask]
            if self.normalize:       # regress net on (G − m)/s; v itself is unchanged by the update
                self.renormalise(target)
                target = (target - self.mu) / self.sigma
            target = target.to(self.dtype)
            perm = torch.randperm(x.shape[0], generator=self.generator)
            total = 0.0
            for idx in torch.tensor_split(perm, num_batches):
                if idx.numel() == 0:
                    idx = perm[:1]
                loss = ((self._net_out(x[idx]) - target[idx]) ** 2).mean()
                self.opt.zero_grad()
                loss.backward()
                distributed.all_reduce_mean([p.grad for p in self.net.parameters() if p.grad is not None])
                self.opt.step()
                total += float(loss.detach()) * idx.numel() * self.sigma ** 2   # in v's units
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
                 "offset": self.offset, "rho": self.rho, "fits": self.fits, "mu": self.mu, "sigma": self.sigma}
        if self.generator is not None:   # the minibatch order: a resumed run repeats the uninterrupted one
            state["generator"] = self.generator.get_state()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.opt.load_state_dict(state["opt"])
        self.offset, self.rho = float(state["offset"]), float(state["rho"])
        self.mu, self.sigma = float(state.get("mu", 0.0)), float(state.get("sigma", 1.0))
        self.fits = int(state.get("fits", 1))   # an older checkpoint: it was fitted, so warm
        if self.generator is not None and "generator" in state:
            self.generator.set_state(state["generator"])
