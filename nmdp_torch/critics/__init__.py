"""Critics: the state value of the current policy (exact, LSTD(λ), neural TD(λ))."""

from __future__ import annotations

import torch
from omegaconf import DictConfig

from ..config import value
from ..errors import ConfigError
from ..formulation import Formulation
from ..policies.tilted import LookupFeatures, mlp
from ..problems.tabular import TabularProblem
from ..seeding import generator
from .base import Critic, CriticBatch
from .exact import ExactCritic
from .lstd import FourierFeatures, LSTDCritic
from .td import TDCritic

__all__ = ["Critic", "CriticBatch", "ExactCritic", "LSTDCritic", "TDCritic", "build_tabular_critic",
           "build_continuous_critic", "linear_features"]


def linear_features(problem: TabularProblem, kind: str) -> torch.Tensor:
    if kind == "one_hot":
        return torch.eye(problem.n, dtype=torch.float64)
    if kind == "rbf":
        raise ConfigError("critic.features=rbf is for continuous problems (problem=pendulum_lmdp)")
    if problem.features is None:
        raise ConfigError("critic.features=problem needs state features; this problem has none")
    return torch.cat([problem.features, torch.ones(problem.n, 1, dtype=torch.float64)], 1)


def build_tabular_critic(cfg: DictConfig, problem: TabularProblem, formulation: Formulation,
                         seed: int) -> Critic:
    name = cfg.name
    if name == "exact":
        return ExactCritic(problem, formulation)
    if name == "lstd":
        if value(cfg.features) == "one_hot" and problem.n > 5000:
            raise ConfigError(f"critic=lstd with one-hot features on {problem.n} states needs an "
                              f"n×n matrix; use critic=exact, critic=td or critic.features=problem")
        return LSTDCritic(linear_features(problem, value(cfg.features)), formulation,
                          lam=cfg.lam, ridge=cfg.ridge, memory=cfg.memory)
    if name == "td":
        if problem.features is None:
            raise ConfigError("critic=td needs state features; this problem has none")
        torch.manual_seed(seed)
        net = mlp(problem.features.shape[1], list(cfg.hidden), 1, value(cfg.activation))
        return TDCritic(net, LookupFeatures(problem.features), formulation, lam=cfg.lam,
                        lr=cfg.lr, epochs=cfg.epochs, minibatch=cfg.minibatch,
                        generator=generator(seed, "critic"),
                        normalize=bool(cfg.get("normalize", False)), first_lam=cfg.get("first_lam"))
    raise ConfigError(f"critic={name} does not apply to tabular problems (exact, lstd, td)")


def build_continuous_critic(cfg: DictConfig, problem, formulation: Formulation, seed: int) -> Critic:
    """A critic for continuous states: neural TD(λ) on the problem's features (any model); LSTD(λ)
    on random Fourier features of them (any model), or, for ``problem=pendulum_lmdp``, on a
    normalised RBF grid over (α, ω) plus a constant."""
    name = cfg.name
    if name == "td":
        torch.manual_seed(seed)
        net = mlp(problem.features(problem.start).shape[-1], list(cfg.hidden), 1, value(cfg.activation))
        return TDCritic(net, problem.features, formulation, lam=cfg.lam, lr=cfg.lr, epochs=cfg.epochs,
                        minibatch=cfg.minibatch, generator=generator(seed, "critic"),
                        normalize=bool(cfg.get("normalize", False)), first_lam=cfg.get("first_lam"))
    if name == "lstd":
        kind = value(cfg.features)
        if kind == "fourier":
            phi = FourierFeatures(problem.features, problem.features(problem.start).shape[-1],
                                  int(cfg.fourier_features), float(cfg.fourier_bandwidth), seed)
            return LSTDCritic(phi, formulation, lam=cfg.lam, ridge=cfg.ridge, memory=cfg.memory, dim=phi.dim)
        if kind != "rbf":
            raise ConfigError(f"critic=lstd on problem={problem.name} needs critic.features=fourier (any model) "
                              f"or rbf (the pendulum), got {kind}")
        if problem.name != "pendulum_lmdp":
            raise ConfigError(f"critic.features=rbf is a grid over the pendulum's (α, ω); problem={problem.name} "
                              f"has {problem.n} state dimensions: use critic.features=fourier or critic=td")
        from ..policies.rbf import RBFBasis
        basis = RBFBasis(*cfg.rbf_centres, omega_max=cfg.rbf_omega_max)

        def phi(states: torch.Tensor) -> torch.Tensor:
            b = basis(states[..., 0], states[..., 1])
            return torch.cat([b, torch.ones_like(b[..., :1])], -1)
        return LSTDCritic(phi, formulation, lam=cfg.lam, ridge=cfg.ridge, memory=cfg.memory,
                          dim=basis.size + 1)
    raise ConfigError(f"critic={name} does not apply to problem={problem.name} (td, or lstd with features=fourier|rbf)")
