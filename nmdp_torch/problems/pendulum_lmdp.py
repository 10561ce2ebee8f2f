"""The MuJoCo pendulum as a continuous LMDP (Theorem 8 on a simulator; MATH.md §5, §7).

The world (``problem=pendulum_lmdp``; docs/pendulum_lmdp.md):

* state x = (α, ω) of the pendulum of :mod:`nmdp_torch.problems.pendulum` (α = 0 hangs down,
  α = ±π upright; dt = 0.05, MuJoCo's semi-implicit Euler step);
* **passive dynamics** P0(x'|x): one MuJoCo step with zero command and torque noise
  ε ~ N(0, σ0²/dt), so ω' = ω + dt(ε − m g l sin α)/I is Gaussian with standard deviation
  σ0 √dt / I and α' = α + dt ω' follows it (the noise is one-dimensional);
* per-step cost q(x) + KL(Π(·|x) ‖ P0(·|x)) with q(x) = w (1 + cos α);
* first exit: 𝒯 = {|α − π| < terminal_angle, |ω| < terminal_speed} (upright and slow),
  terminal cost 0; discounted: γ (default 0.99, a 5 s horizon); average cost;
* start: at rest hanging down, x_0 = (0, 0).

Policies tilt P0 by exp(−f_θ(x')). A continuous P0 cannot be enumerated, so each state's
successors are **candidates** (MATH.md §7): M noise values pushed through one batched
MuJoCo step, as a :class:`~nmdp_torch.problems.successors.Successors` set — the same shape a
tabular problem enumerates, so one Theorem 8 estimator serves both:

* ``random``: M draws ε_i ~ N(0, σ0²/dt), base weights 1/M (self-normalised estimates,
  bias O(1/M));
* ``gauss_hermite``: the M Gauss–Hermite nodes of N(0, σ0²/dt) with their weights
  (deterministic, exact for polynomials of degree < 2M in ε);
* ``cells``: M equal cells of the standardised noise over ±``CELL_RANGE`` (the tails folded
  into the end cells), the candidate at each cell's centre with the cell's probability mass.
  Once a cell is chosen, the noise is redrawn *inside* it from P0 (:meth:`redraw_in_cells`),
  so the process followed is exactly P0 tilted by exp(−f̃), f̃ = f_θ held at the cell centre
  over each cell, and the candidates' KL is exactly that process's KL — an unbiased
  evaluation of a policy within the cell width (0.047 σ at M = 256) of Π_θ.

Ground truth (:meth:`PendulumLMDP.discretise`): the same passive dynamics on an (α, ω) grid,
Gaussian weights over the ω cells (each cell's probability mass), with the α step dt × the ω
step so that α' = α + dt ω' falls on a node (α periodic). That is a tabular LMDP the exact
solvers solve.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import scipy.sparse as sp
import torch

from ..errors import ConfigError
from ..formulation import Formulation
from .input_affine import InputAffineStep, input_affine_reason
from .pendulum import PendulumSim, features, wrap_angle
from .successors import Successors
from .tabular import TabularProblem, make_problem

SCHEMES = ("random", "gauss_hermite", "cells")
CELL_RANGE = 6.0     # ``cells``: standard deviations of noise covered by equal cells


class PendulumLMDP:
    """The pendulum LMDP: passive dynamics, state cost, terminal set, candidates, discretisation."""

    name = "pendulum_lmdp"

    def __init__(self, dt: float = 0.05, sigma0: float = 2.0, state_cost: float = 0.3,
                 terminal_angle: float = 0.3, terminal_speed: float = 1.0,
                 alpha0: float = 0.0, omega0: float = 0.0, omega_scale: float = 8.0, affine: bool = True):
        for name, val in (("sigma0", sigma0), ("terminal_angle", terminal_angle),
                          ("terminal_speed", terminal_speed), ("omega_scale", omega_scale)):
            if not val > 0:
                raise ConfigError(f"problem.{name} must be positive, got {val}")
        if state_cost < 0:
            raise ConfigError(f"problem.state_cost must be >= 0, got {state_cost}")
        self.sim = PendulumSim(dt)
        self.dt, self.sigma0, self.state_cost = float(dt), float(sigma0), float(state_cost)
        self.terminal_angle, self.terminal_speed = float(terminal_angle), float(terminal_speed)
        self.start = torch.tensor([float(alpha0), float(omega0)], dtype=torch.float64)
        self.omega_scale = float(omega_scale)
        self.inertia, self.mgl = self.sim.inertia, self.sim.mgl
        # candidates from 2 MuJoCo steps per state instead of M: the step is affine in the torque (MATH.md §7a)
        self.candidate_step = InputAffineStep(
            self._raw_step, 1, 1, 1, self.dt, self.noise_std,
            reason=input_affine_reason(self.sim.model) if affine else "affine=False")

    @classmethod
    def from_config(cls, cfg) -> "PendulumLMDP":
        return cls(dt=cfg.dt, sigma0=cfg.sigma0, state_cost=cfg.state_cost,
                   terminal_angle=cfg.terminal_angle, terminal_speed=cfg.terminal_speed,
                   alpha0=cfg.alpha0, omega0=cfg.omega0, omega_scale=cfg.omega_scale)

    def settings(self) -> dict:
        """What the optimum depends on (the ground-truth cache is keyed on this)."""
        return {"dt": self.dt, "sigma0": self.sigma0, "state_cost": self.state_cost,
                "terminal_angle": self.terminal_angle, "terminal_speed": self.terminal_speed,
                "alpha0": float(self.start[0]), "omega0": float(self.start[1])}

    # ------------------------------------------------------------------ the world
    @property
    def noise_std(self) -> float:
        """Standard deviation of the torque noise ε: σ0/√dt."""
        return self.sigma0 / math.sqrt(self.dt)

    @property
    def velocity_std(self) -> float:
        """Standard deviation of ω' under P0: dt σ0/(√dt I) = σ0 √dt / I."""
        return self.dt * self.noise_std / self.inertia

    def q(self, states: torch.Tensor) -> torch.Tensor:
        """State cost w (1 + cos α) of states (..., 2)."""
        return self.state_cost * (1 + torch.cos(states[..., 0]))

    def is_terminal(self, states: torch.Tensor) -> torch.Tensor:
        """First exit: upright (|α − π| < terminal_angle) and slow (|ω| < terminal_speed)."""
        up = wrap_angle(states[..., 0] - math.pi).abs() < self.terminal_angle
        return up & (states[..., 1].abs() < self.terminal_speed)

    has_terminal = True       # the upright target set (first exit)

    def terminal_value(self, states: torch.Tensor) -> torch.Tensor:
        """The first-exit cost of arriving in the target set: 0."""
        return torch.zeros(states.shape[:-1], dtype=torch.float64)

    def features(self, states: torch.Tensor) -> torch.Tensor:
        """(cos α, sin α, ω/omega_scale) of states (..., 2): what f_θ and the critic see."""
        return features(states[..., 0], states[..., 1], self.omega_scale)

    def step(self, states: torch.Tensor, torque: torch.Tensor) -> torch.Tensor:
        """One batched MuJoCo step of states (..., 2) under torques (...,) → (..., 2), α wrapped."""
        a, w = self.sim.step(states[..., 0], states[..., 1], torque)
        return torch.stack([wrap_angle(a), w], -1)

    def _raw_step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """(k, 2), (k, 1) → (k, 2), α not wrapped."""
        return torch.stack(self.sim.step(x[:, 0], x[:, 1], u[:, 0]), -1)

    def initial_states(self, num: int) -> torch.Tensor:
        return self.start.expand(num, 2).clone()

    # ------------------------------------------------------------------ candidates
    def noise_nodes(self, scheme: str, M: int, num: int,
                    generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Torque noise values (num, M) and their log base weights (num, M)."""
        if M < 1:
            raise ConfigError(f"algo.candidates must be >= 1, got {M}")
        if scheme == "random":
            eps = torch.randn(num, M, generator=generator, dtype=torch.float64) * self.noise_std
            return eps, torch.full((num, M), -math.log(M), dtype=torch.float64)
        if scheme == "gauss_hermite":
            x, log_w = gauss_hermite(M)
            return (x * self.noise_std).expand(num, M), log_w.expand(num, M)
        if scheme == "cells":
            z, log_mass = noise_cells(M)
            return (z * self.noise_std).expand(num, M), log_mass.expand(num, M)
        raise ConfigError(f"algo.candidate_scheme must be one of {', '.join(SCHEMES)}, got {scheme!r}")

    def candidates(self, states: torch.Tensor, scheme: str, M: int,
                   generator: torch.Generator | None = None) -> Successors:
        """M candidate successors of each of the B states (B, 2): a :class:`Successors` set with
        segment b for source b. Two batched MuJoCo steps per state (zero and unit torque) and a
        product (:class:`InputAffineStep`, checked against real steps), or B·M steps where that
        is refused."""
        B = states.shape[0]
        eps, log_base = self.noise_nodes(scheme, M, B, generator)
        raw = self.candidate_step(states, eps.unsqueeze(-1)).reshape(B * M, 2)
        nxt = torch.stack([wrap_angle(raw[:, 0]), raw[:, 1]], -1)
        seg = torch.arange(B).repeat_interleave(M)
        return Successors(seg=seg, log_base=log_base.reshape(-1), next=nxt, num_sources=B,
                          source=states)

    def next_states(self, states: torch.Tensor, succ: Successors, pick: torch.Tensor, scheme: str, M: int,
                    generator: torch.Generator | None = None) -> torch.Tensor:
        """The successors (B, 2) of states (B, 2) given the drawn candidates ``pick`` (flat
        indices into ``succ``, M contiguous per source): the candidate itself, or for ``cells``
        the noise redrawn from P0 inside the chosen cell, so the process is exactly the
        cell-wise tilt."""
        if scheme != "cells":
            return succ.next[pick]
        return self.redraw_in_cells(states, pick % M, M, generator)

    def redraw_in_cells(self, states: torch.Tensor, cells: torch.Tensor, M: int,
                        generator: torch.Generator | None = None) -> torch.Tensor:
        """``cells`` scheme: successors (B, 2) of states (B, 2) with the noise drawn from P0
        restricted to the chosen cell (B,) of M (inverse CDF of the truncated normal)."""
        u = torch.rand(cells.shape[0], generator=generator, dtype=torch.float64)
        return self.step(states, normal_in_cells(cells, M, u) * self.noise_std)

    # ------------------------------------------------------------------ ground truth
    def discretise(self, d_omega: float, formulation: str, omega_max: float = 9.0,
                   width: float = 5.0) -> TabularProblem:
        """The passive dynamics on an (α, ω) grid whose α step is dt × its ω step.

        ω_k = k Δω (|ω_k| ≤ omega_max), α_i = −π + i Δα with Δα = dt Δω = 2π/n_alpha (Δω is
        adjusted so n_alpha is an integer). Semi-implicit Euler moves α by dt ω' = (k' Δα)
        from cell k' of ω', so **α' lands exactly on a grid node**: the only approximation is
        that ω' ~ N(m, σ²), m = ω + dt(−m g l sin α)/I, is binned into ω cells (each cell gets
        its probability mass, the tails fold into the end cells; cells beyond ``width`` σ are
        dropped and the rest renormalised). n_alpha is even, so α = 0 (the start) is a node. No interpolation, so no numerical diffusion.

        State index = i·n_omega + j; ``extras`` keeps the axes. The terminal set exists (and
        absorbs) for ``formulation="fe"`` only; μ0 is the start cell.
        """
        from scipy.special import ndtr
        n_alpha = 2 * int(round(math.pi / (self.dt * d_omega)))     # even: a node at α = 0
        if n_alpha < 8:
            raise ConfigError(f"d_omega={d_omega} gives fewer than 8 angle cells")
        dw = 2 * math.pi / (n_alpha * self.dt)
        da = dw * self.dt
        K = int(math.floor(omega_max / dw))
        n_omega = 2 * K + 1
        alphas = -math.pi + da * np.arange(n_alpha)
        omegas = dw * np.arange(-K, K + 1)
        sd = self.velocity_std
        A, W = np.meshgrid(alphas, omegas, indexing="ij")
        A, W = A.ravel(), W.ravel()
        n = A.size
        mean = W + self.dt * (-self.mgl * np.sin(A)) / self.inertia
        R = int(math.ceil(width * sd / dw)) + 1
        centre = np.rint(mean / dw).astype(np.int64) + K                    # nearest ω cell of the mean
        ks = np.clip(centre[:, None] + np.arange(-R, R + 1)[None, :], 0, n_omega - 1)
        lo = np.where(ks == 0, -np.inf, omegas[ks] - dw / 2)
        hi = np.where(ks == n_omega - 1, np.inf, omegas[ks] + dw / 2)
        mass = ndtr((hi - mean[:, None]) / sd) - ndtr((lo - mean[:, None]) / sd)
        mass[:, 1:][ks[:, 1:] == ks[:, :-1]] = 0.0           # a clipped window repeats its end cell
        mass /= mass.sum(1, keepdims=True)
        i = np.repeat(np.arange(n_alpha), n_omega)
        cols = ((i[:, None] + ks - K) % n_alpha) * n_omega + ks               # α' = α + (k' − K) Δα
        rows = np.repeat(np.arange(n), ks.shape[1])
        cols, vals = cols.ravel(), mass.ravel()
        states = torch.from_numpy(np.stack([A, W], -1))
        terminal = self.is_terminal(states).numpy() & Formulation.of(formulation).first_exit
        keep = (vals > 0) & ~terminal[rows]
        t = np.nonzero(terminal)[0]                     # terminal states absorb
        P0 = sp.csr_matrix((np.concatenate([vals[keep], np.ones(t.size)]),
                            (np.concatenate([rows[keep], t]), np.concatenate([cols[keep], t]))),
                           shape=(n, n))
        mu0 = np.zeros(n)
        i_start = int(round((float(wrap_angle(self.start[0])) + math.pi) / da)) % n_alpha
        j_start = int(np.argmin(np.abs(omegas - float(self.start[1]))))
        mu0[i_start * n_omega + j_start] = 1.0
        return make_problem(P0, self.q(states).numpy(), mu0, terminal,
                            features=self.features(states).numpy(), name="pendulum_grid",
                            grid_shape=(n_alpha, n_omega),
                            extras={"alphas": alphas, "omegas": omegas, "states": states,
                                    "d_omega": dw, "omega_max": omega_max})


@functools.lru_cache(maxsize=32)
def cell_edges(M: int) -> torch.Tensor:
    """M + 1 edges of the ``cells`` scheme on the standardised noise: ±∞ outside, equal cells
    of width 2·CELL_RANGE/M inside."""
    if M < 2:
        raise ConfigError(f"the cells scheme needs at least 2 cells (candidates), got {M}")
    e = torch.linspace(-CELL_RANGE, CELL_RANGE, M + 1, dtype=torch.float64)
    e[0], e[-1] = -math.inf, math.inf
    return e


def normal_in_cells(cells: torch.Tensor, M: int, u: torch.Tensor) -> torch.Tensor:
    """A standard normal draw restricted to each chosen cell of :func:`cell_edges` (``cells``, any
    shape), by the inverse CDF at the uniforms ``u`` (same shape); the upper half mirrored so that
    tail masses stay accurate."""
    edges = cell_edges(M)
    lo, hi = edges[cells], edges[cells + 1]
    upper = lo + hi > 0
    a, b = torch.where(upper, -hi, lo), torch.where(upper, -lo, hi)
    pa, pb = torch.special.ndtr(a), torch.special.ndtr(b)
    z = torch.special.ndtri((pa + u * (pb - pa)).clamp(1e-300, 1 - 1e-16))
    return torch.where(upper, -z, z)


@functools.lru_cache(maxsize=32)
def noise_cells(M: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres and log probability masses (summing to 1) of the M cells of :func:`cell_edges`."""
    e = cell_edges(M)
    h = 2 * CELL_RANGE / M
    centres = -CELL_RANGE + h * (torch.arange(M, dtype=torch.float64) + 0.5)
    lo, hi = e[:-1], e[1:]
    mass = torch.where(centres > 0, torch.special.ndtr(-lo) - torch.special.ndtr(-hi),
                       torch.special.ndtr(hi) - torch.special.ndtr(lo))     # mirrored: accurate tails
    return centres, torch.log(mass / mass.sum())


@functools.lru_cache(maxsize=32)
def gauss_hermite(M: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Nodes and log weights (the weights sum to 1) of M-point Gauss–Hermite quadrature for
    N(0, 1). Cached: the candidate step asks for them every time step."""
    if not 1 <= M <= 200:
        raise ConfigError(f"Gauss–Hermite needs 1 <= M <= 200 nodes (beyond, the weights underflow); got {M}")
    x, w = np.polynomial.hermite_e.hermegauss(M)
    return torch.from_numpy(x), torch.from_numpy(np.log(w / w.sum()))
