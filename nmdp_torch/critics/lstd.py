"""LSTD(λ) with linear features and a ridge (Boyan 2002; MATH.md §6).

    A = Σ_t e_t (φ(x_t) − ḡ φ(x_{t+1}))ᵀ,  b = Σ_t e_t c_t,  e_t = ḡλ e_{t−1} + φ(x_t),
    w = (A/N + τI)⁻¹ (b/N + τ w_prev),     v(x) = φ(x)ᵀ w

* First exit: at an arrival in 𝒯, φ(x_{t+1}) is replaced by 0 and the terminal value is
  added to c_t; traces end with the episode.
* Average cost: the average cost ρ is solved *jointly* with w (LSTD for average cost),
  from e_t (φ_tᵀw + ρ − φ_{t+1}ᵀw − c_t) summed to zero, with the free constant fixed by
  ψᵀw = 0 (ψ the mean feature over stationary visits). A ρ taken from the sample mean
  instead is inconsistent with rollouts that start away from stationarity, and that
  inconsistency lands in v.
* The ridge pulls toward the previous fit rather than toward 0, so a state that this
  batch never visited keeps its last estimate.
* With ``memory`` β > 0 the statistics are running sums, β × the previous ones plus this
  batch's, as long as the policy moves slowly enough for older transitions to be nearly
  on-policy (the trainer passes ``reuse=False`` after a large step); β = 0 is textbook
  LSTD on this batch alone.
* Under ``torchrun`` the statistics are summed over workers, so every rank fits the same critic.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

from .. import distributed
from .base import Critic, CriticBatch

MAX_FEATURES = 5000


class LSTDCritic(Critic):
    def __init__(self, features: torch.Tensor | Callable[[torch.Tensor], torch.Tensor], formulation,
                 gamma: float | None = None, lam: float = 0.9, ridge: float = 1e-3, memory: float = 0.0,
                 dim: int | None = None):
        """``features``: an (n, d) table of φ(x) for every tabular state, or a function from
        states (..., state dims) to (..., d) for continuous states (then give ``dim`` = d)."""
        super().__init__(formulation, gamma)
        if callable(features) and not isinstance(features, torch.Tensor):
            self.phi, d = features, int(dim)
        else:
            table = features.to(torch.float64)
            self.phi, d = (lambda s: table[s]), table.shape[1]
        if d > MAX_FEATURES:
            raise ValueError(f"LSTD with {d} features needs a dense {d}² "
                             f"matrix; use critic=td or critic=exact (or fewer features)")
        self.lam, self.ridge, self.memory = float(lam), float(ridge), float(memory)
        self.w = torch.zeros(d, dtype=torch.float64)
        zeros = lambda *s: torch.zeros(*s, dtype=torch.float64)
        # Running statistics A, b, z = Σ e_t, ψ-sums and counts.
        self.stats = {"A": zeros(d, d), "b": zeros(d), "z": zeros(d), "psi": zeros(d),
                      "N": zeros(1), "Ns": zeros(1)}

    def batch_statistics(self, batch: CriticBatch) -> dict[str, torch.Tensor]:
        g, lam = self.gbar, self.lam
        d = self.w.shape[0]
        A = torch.zeros(d, d, dtype=torch.float64)
        b = torch.zeros(d, dtype=torch.float64)
        z = torch.zeros(d, dtype=torch.float64)
        B, L = batch.active.shape
        e = torch.zeros(B, d, dtype=torch.float64)
        for t in range(L):
            act = batch.active[:, t]
            if not bool(act.any()):
                break
            phi_t = self.phi(batch.states[:, t]) * act[:, None]
            exit_ = batch.terminal_next[:, t]
            phi_next = self.phi(batch.states[:, t + 1]) * (act & ~exit_)[:, None]
            c = (batch.cost[:, t] + g * torch.where(exit_, batch.terminal_value[:, t], 0.0)) * act
            e = (g * lam) * e * act[:, None] + phi_t
            A += e.T @ (phi_t - g * phi_next)
            b += e.T @ c
            z += e.sum(0)
            e = e * (act & ~exit_)[:, None]       # traces end with the episode
        stationary = batch.states[:, :-1][batch.stationary & batch.active]
        return {"A": A, "b": b, "z": z, "psi": self.phi(stationary).sum(0),
                "N": torch.tensor([float(batch.num)], dtype=torch.float64),
                "Ns": torch.tensor([float(stationary.shape[0])], dtype=torch.float64)}

    def fit(self, batch: CriticBatch, reuse: bool = True) -> dict[str, float]:
        """Fit to ``batch``; with ``reuse`` (and memory > 0) keep the discounted older statistics."""
        new = self.batch_statistics(batch)
        for t in new.values():
            distributed.all_reduce_sum(t)
        m = self.memory if reuse else 0.0
        self.stats = {k: m * self.stats[k] + new[k] for k in new}
        S = self.stats
        N = max(float(S["N"]), 1.0)
        d = self.w.shape[0]
        A = S["A"] / N + self.ridge * torch.eye(d, dtype=torch.float64)
        rhs = S["b"] / N + self.ridge * self.w
        if not self.formulation.average_cost:
            self.w = torch.linalg.solve(A, rhs)
            return {}
        psi = S["psi"] / max(float(S["Ns"]), 1.0)
        M = torch.zeros(d + 1, d + 1, dtype=torch.float64)
        M[:d, :d], M[:d, d], M[d, :d] = A, S["z"] / N, psi
        sol = torch.linalg.solve(M, torch.cat([rhs, rhs.new_zeros(1)]))
        self.w, self.rho = sol[:d], float(sol[d])
        return {"critic_rho": self.rho}

    def values(self, states: torch.Tensor) -> torch.Tensor:
        return self.phi(states) @ self.w

    def state_dict(self) -> dict:
        return {"w": self.w, "rho": self.rho, **{f"stat_{k}": v for k, v in self.stats.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.w, self.rho = state["w"], float(state["rho"])
        self.stats = {k[5:]: v for k, v in state.items() if k.startswith("stat_")}


class FourierFeatures:
    """φ(x) = [√(2/D) cos(W o(x) + b), 1]: D random Fourier features of an observation o(x)
    (Rahimi & Recht 2007), W ~ N(0, s² I), b ~ U[0, 2π), plus a constant. φ(x)ᵀφ(y) − 1 → the
    Gaussian kernel exp(−s² ‖o(x) − o(y)‖²/2) as D grows, so LSTD on φ is a kernel regression of
    v on the observation: any model, no grid over its state. Seeded: a run keeps its features."""

    def __init__(self, observe: Callable[[torch.Tensor], torch.Tensor], obs_dim: int, count: int,
                 bandwidth: float, seed: int = 0):
        if count < 1 or not bandwidth > 0:
            raise ValueError(f"Fourier features need count >= 1 and bandwidth > 0, got {count}, {bandwidth}")
        g = torch.Generator().manual_seed(int(seed) + 7919)
        self.observe, self.count = observe, int(count)
        self.W = torch.randn(obs_dim, count, generator=g, dtype=torch.float64) * float(bandwidth)
        self.b = torch.rand(count, generator=g, dtype=torch.float64) * (2 * math.pi)
        self.dim = self.count + 1

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        o = self.observe(states).to(torch.float64)
        f = math.sqrt(2.0 / self.count) * torch.cos(o @ self.W + self.b)
        return torch.cat([f, torch.ones_like(f[..., :1])], -1)
