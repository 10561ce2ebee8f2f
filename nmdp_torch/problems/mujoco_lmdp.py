"""Any MuJoCo model as a continuous LMDP (Theorem 8 on the user's own system; docs/MATH.md §5, §7).

The world (``problem=mujoco_lmdp``, and the shipped configs ``problem=cartpole_lmdp|acrobot_lmdp``):

* state x = (qpos, qvel) of an MJCF model of hinge and slide joints (the models
  :func:`~nmdp_torch.problems.mujoco_nmdp.check_model` accepts); hinge angles are wrapped into
  [−π, π) after every step where the dynamics are 2π-periodic in them (no range limit, spring,
  joint equality, tendon or position servo on that hinge: ``MuJoCoNMDP.periodic``); the
  observation sees them through cos/sin, so nothing is lost;
* **passive dynamics** P0(x'|x): one MuJoCo step with **zero command** and actuator noise
  ε ~ N(0, diag(σ0²)/dt), one σ0 per actuator (m = the number of actuators, m ≤ nv);
* per-step cost q(x) + KL(Π(·|x) ‖ P0(·|x)), q the user's ``q(qpos, qvel)`` (a state-cost *per
  step*, not a rate: the LMDP's per-step KL is not multiplied by dt either);
* first exit: a user predicate ``terminal(qpos, qvel) -> bool`` and an optional
  ``terminal_cost(qpos, qvel)`` (default 0); discounted (γ) and average cost need neither;
* start: ``init_qpos`` / ``init_qvel`` (default the model's qpos0, at rest).

Policies tilt P0 by exp(−f_θ(x')), realised by M **candidates** per state (MATH.md §7), exactly as
for the pendulum (:mod:`nmdp_torch.problems.pendulum_lmdp`), now with m-dimensional noise:

* ``random``: M draws of ε ~ N(0, diag σ²), base weights 1/M (any m);
* ``gauss_hermite``: the tensor product of k Gauss–Hermite nodes per actuator, M = k^m
  (exact for polynomials of degree < 2k in each ε_i);
* ``cells``: the tensor product of k equal cells per actuator, M = k^m, m ≤ 2 (for larger m
  the cells no longer resolve the tilt at a usable M); once a cell is chosen the noise is
  redrawn from P0 inside it, coordinate by coordinate, so the process is exactly P0 tilted by
  f held at the cell's centre — the same unbiased evaluation as the pendulum's, per coordinate
  within the cell width 2·CELL_RANGE/k standard deviations of Π_θ.

There is no exact ground truth for a general model (no discretisation is feasible beyond two
state dimensions); first exit has the path-integral certificate instead (docs/MATH.md).
For m = 1 on the shipped pendulum model with the pendulum's q this class produces the same
candidates and next states as :class:`~nmdp_torch.problems.pendulum_lmdp.PendulumLMDP`
(tests/test_mujoco_lmdp.py checks it to round-off).
"""

from __future__ import annotations

import math
import os
from typing import Callable, Optional

import numpy as np
import torch

from ..errors import ConfigError
from .input_affine import InputAffineStep, input_affine_reason
from .mujoco_nmdp import (MuJoCoNMDP, _opt_list, _per_actuator, check_user_function, guard_user_function,
                          load_function, load_mjcf)
from .pendulum import wrap_angle
from .pendulum_lmdp import SCHEMES, gauss_hermite, noise_cells, normal_in_cells
from .successors import Successors

D = torch.float64


def tensor_size(M: int, m: int, scheme: str, key: str = "algo.candidates") -> int:
    """k with k^m = M (the nodes per actuator of a tensor-product scheme), or a one-line error
    naming the config ``key`` that set M."""
    k = int(round(M ** (1.0 / m)))
    for c in (k - 1, k, k + 1):
        if c >= 1 and c ** m == M:
            return c
    near = max(1, k) ** m
    raise ConfigError(f"{key}={M}: the {scheme} scheme is a tensor product over the {m} actuators, "
                      f"so M must be k^{m} (e.g. {near} or {(max(1, k) + 1) ** m})")


def tensor_nodes(nodes: torch.Tensor, log_w: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The m-fold tensor product of 1-D nodes (k,) with log weights (k,): (k^m, m) and (k^m,),
    ordered with the last coordinate fastest (flat index = Σ_i idx_i k^(m−1−i))."""
    grids = torch.meshgrid(*([nodes] * m), indexing="ij")
    lw = torch.meshgrid(*([log_w] * m), indexing="ij")
    return torch.stack([g.reshape(-1) for g in grids], -1), sum(w.reshape(-1) for w in lw)


class MuJoCoLMDP:
    """A MuJoCo model as a continuous LMDP: passive dynamics, state cost, terminal set, candidates.

    The same interface as :class:`~nmdp_torch.problems.pendulum_lmdp.PendulumLMDP` (what the
    candidate rollouts, the Theorem 8 trainer and its critics read), for any state size n and
    any number m of actuators.
    """

    def __init__(self, model, q: Callable, *, sigma0=1.0, terminal: Optional[Callable] = None,
                 terminal_cost: Optional[Callable] = None, init_qpos=None, init_qvel=None,
                 vel_scale: float = 8.0, dt: Optional[float] = None, nthread: int = 0,
                 name: str = "mujoco_lmdp", model_name: str = "model", cost_name: str = "",
                 affine: bool = True):
        if not vel_scale > 0:
            raise ConfigError(f"problem.vel_scale must be positive, got {vel_scale}")
        zero_cost = lambda qpos, qvel, ctrl: torch.zeros(qpos.shape[:-1], dtype=D)
        # the simulator: stepping, observations, start state, model checks (zero command: u = ε)
        self.sim = MuJoCoNMDP(model, zero_cost, horizon=1, sigma=sigma0, init_qpos=init_qpos,
                              init_qvel=init_qvel, dt=dt, nthread=nthread, name=name, model_name=model_name)
        self.sigma0 = torch.tensor(_per_actuator(sigma0, self.sim.m, "problem.sigma0"), dtype=D)
        if not (self.sigma0 > 0).all():
            raise ConfigError(f"problem.sigma0 must be positive (the LMDP's price of control), got "
                              f"{self.sigma0.tolist()}")
        self.name, self.model_name, self.cost_name = name, model_name, cost_name
        self.nq, self.nv, self.m = self.sim.nq, self.sim.nv, self.sim.m
        self.n = self.nq + self.nv
        self.dt = self.sim.dt
        self.vel_scale = float(vel_scale)
        self.q_fn = guard_user_function(q, "problem.q")
        self.terminal_fn = guard_user_function(terminal, "problem.terminal", boolean=True)
        self.terminal_cost_fn = guard_user_function(terminal_cost, "problem.terminal_cost")
        self.start = torch.cat([self.sim.init_qpos, self.sim.init_qvel])
        # wrapped into (−π, π]: the 2π-periodic hinge angles (a limit, spring or servo is not periodic)
        self.hinge = torch.cat([self.sim.periodic, torch.zeros(self.nv, dtype=torch.bool)])
        self.start = self.wrap(self.start)   # the start too: q and the predicates see every state wrapped
        # candidates from 1 + m MuJoCo steps per state where the step is affine in the input (MATH.md §7a)
        self.candidate_step = InputAffineStep(
            self._raw_step, self.nq, self.nv, self.m, self.dt, self.noise_std,
            reason=input_affine_reason(self.sim.model, self.sim.actuator) if affine else "affine=False")
        self._check_functions()

    def _check_functions(self) -> None:
        """Call the user's functions on a (2, 3) batch of start states; one line if one misbehaves."""
        x = self.start.expand(2, 3, self.n).clone()
        for what, fn, boolean in (("problem.q", self.q_fn, False), ("problem.terminal", self.terminal_fn, True),
                                  ("problem.terminal_cost", self.terminal_cost_fn, False)):
            if fn is not None:
                check_user_function(what, fn, (x[..., :self.nq], x[..., self.nq:]), boolean)

    def settings(self) -> dict:
        return {"model": self.model_name, "cost": self.cost_name, "dt": self.dt,
                "sigma0": self.sigma0.tolist(), "start": self.start.tolist()}

    # ------------------------------------------------------------------ the world
    @property
    def noise_std(self) -> torch.Tensor:
        """(m,) standard deviation of the actuator noise ε: σ0/√dt."""
        return self.sigma0 / math.sqrt(self.dt)

    @property
    def has_terminal(self) -> bool:
        return self.terminal_fn is not None

    def q(self, states: torch.Tensor) -> torch.Tensor:
        """State cost per step of states (..., n)."""
        return self.q_fn(states[..., :self.nq], states[..., self.nq:]).to(D)

    def is_terminal(self, states: torch.Tensor) -> torch.Tensor:
        """First exit: the user's predicate (all False without one)."""
        if self.terminal_fn is None:
            return torch.zeros(states.shape[:-1], dtype=torch.bool)
        return self.terminal_fn(states[..., :self.nq], states[..., self.nq:])

    def terminal_value(self, states: torch.Tensor) -> torch.Tensor:
        """The first-exit cost of arriving at terminal states (..., n) (0 without a terminal_cost)."""
        if self.terminal_cost_fn is None:
            return torch.zeros(states.shape[:-1], dtype=D)
        return self.terminal_cost_fn(states[..., :self.nq], states[..., self.nq:]).to(D)

    def features(self, states: torch.Tensor) -> torch.Tensor:
        """The model's observation: hinge angles as (cos, sin), slides raw, velocities / vel_scale."""
        return self.sim.observation(states, self.vel_scale)

    def step(self, states: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """One batched MuJoCo step of states (..., n) under zero command plus noise (..., m)
        (for m = 1 a trailing actuator axis may be left out) → (..., n), hinge angles wrapped."""
        shape = states.shape[:-1]
        u = noise.reshape(*shape, self.m) if noise.shape != (*shape, self.m) else noise
        out = self._raw_step(states.reshape(-1, self.n), u.reshape(-1, self.m))
        return self.wrap(out).reshape(*shape, self.n)

    def _raw_step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """(k, n), (k, m) → (k, n), angles not wrapped; a diverged step raises."""
        qpos, qvel = self.sim.step(x[:, :self.nq], x[:, self.nq:], u)
        return torch.cat([qpos, qvel], -1)

    def wrap(self, states: torch.Tensor) -> torch.Tensor:
        """Hinge angles wrapped into [−π, π)."""
        return torch.where(self.hinge, wrap_angle(states), states)

    def initial_states(self, num: int) -> torch.Tensor:
        return self.start.expand(num, self.n).clone()

    # ------------------------------------------------------------------ candidates
    def noise_nodes(self, scheme: str, M: int, num: int, generator: torch.Generator | None = None,
                    keys: tuple[str, str] = ("algo.candidate_scheme", "algo.candidates")
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Actuator noise values (num, M, m) and their log base weights (num, M); ``keys``: the
        config keys of the scheme and of M, named in the errors."""
        scheme_key, count_key = keys
        if M < 1:
            raise ConfigError(f"{count_key} must be >= 1, got {M}")
        m, std = self.m, self.noise_std
        if scheme == "random":
            eps = torch.randn(num, M, m, generator=generator, dtype=D) * std
            return eps, torch.full((num, M), -math.log(M), dtype=D)
        if scheme == "gauss_hermite":
            x, log_w = tensor_nodes(*gauss_hermite(tensor_size(M, m, scheme, count_key)), m)
        elif scheme == "cells":
            if m > 2:
                other = "random" if scheme_key == "algo.eval_scheme" else "random or gauss_hermite"
                raise ConfigError(f"{scheme_key}=cells is for at most 2 actuators (this model has {m}): use {other}")
            x, log_w = tensor_nodes(*noise_cells(tensor_size(M, m, scheme, count_key)), m)
        else:
            raise ConfigError(f"{scheme_key} must be one of {', '.join(SCHEMES)}, got {scheme!r}")
        return (x * std).expand(num, M, m), log_w.expand(num, M)

    def check_evaluation(self, scheme: str, candidates: int, kl_nodes: int) -> None:
        """The final evaluation's settings (``algo.eval_*``), checked before training rather than
        after it: cells need M = k^m and m ≤ 2; random charges the KL on k^m Gauss–Hermite nodes."""
        if scheme == "cells":
            self.noise_nodes("cells", candidates, 1, keys=("algo.eval_scheme", "algo.eval_candidates"))
        elif scheme == "random":
            self.noise_nodes("gauss_hermite", kl_nodes, 1, keys=("algo.eval_scheme", "algo.eval_kl_nodes"))

    def candidates(self, states: torch.Tensor, scheme: str, M: int,
                   generator: torch.Generator | None = None) -> Successors:
        """M candidate successors of each of the B states (B, n): a :class:`Successors` set with
        segment b for source b. One batched MuJoCo step of B·M states, or, where the step is
        affine in the input, of B·(1 + m) states and a product (:class:`InputAffineStep`)."""
        B = states.shape[0]
        eps, log_base = self.noise_nodes(scheme, M, B, generator)
        nxt = self.wrap(self.candidate_step(states, eps)).reshape(B * M, self.n)   # affine where exact
        return Successors(seg=torch.arange(B).repeat_interleave(M), log_base=log_base.reshape(-1), next=nxt,
                          num_sources=B, source=states)

    def next_states(self, states: torch.Tensor, succ: Successors, pick: torch.Tensor, scheme: str, M: int,
                    generator: torch.Generator | None = None) -> torch.Tensor:
        """The drawn candidates, or for ``cells`` the noise redrawn from P0 inside the chosen cell."""
        if scheme != "cells":
            return succ.next[pick]
        return self.redraw_in_cells(states, pick % M, M, generator)

    def redraw_in_cells(self, states: torch.Tensor, cells: torch.Tensor, M: int,
                        generator: torch.Generator | None = None) -> torch.Tensor:
        """``cells``: successors (B, n) with each noise coordinate drawn from P0 restricted to its
        cell of the chosen flat cell index (B,) (inverse CDF of the truncated normal, the upper
        half mirrored so that tail masses stay accurate)."""
        k = tensor_size(M, self.m, "cells")
        idx = torch.stack([(cells // k ** (self.m - 1 - i)) % k for i in range(self.m)], -1)   # (B, m)
        u = torch.rand(cells.shape[0], self.m, generator=generator, dtype=D)
        return self.step(states, normal_in_cells(idx, k, u) * self.noise_std)

    def close(self) -> None:
        self.sim.close()


# ---------------------------------------------------------------------- from a config
def build_continuous_lmdp(cfg):
    """The continuous LMDP of a ``conf/problem`` node: the pendulum (``problem=pendulum_lmdp``, with
    its discretised ground truth) or any MuJoCo model (``problem=mujoco_lmdp`` and the shipped task
    configs built on it)."""
    if cfg.name == "pendulum_lmdp":
        from .pendulum_lmdp import PendulumLMDP
        return PendulumLMDP.from_config(cfg)
    q = load_function(cfg.q, "problem.q")
    terminal = None if cfg.terminal is None else load_function(cfg.terminal, "problem.terminal")
    terminal_cost = (None if cfg.terminal_cost is None
                     else load_function(cfg.terminal_cost, "problem.terminal_cost"))
    model = load_mjcf(str(cfg.model))
    return MuJoCoLMDP(model, q, sigma0=_opt_list(cfg.sigma0), terminal=terminal, terminal_cost=terminal_cost,
                      init_qpos=_opt_list(cfg.init_qpos), init_qvel=_opt_list(cfg.init_qvel),
                      vel_scale=float(cfg.vel_scale), dt=cfg.dt, nthread=int(cfg.nthread), name=str(cfg.name),
                      model_name=os.path.splitext(os.path.basename(str(cfg.model)))[0],
                      cost_name="|".join(str(s) for s in (cfg.q, cfg.terminal, cfg.terminal_cost) if s))


# ---------------------------------------------------------------------- pictures
def plot_lmdp_rollouts(problem: MuJoCoLMDP, traj, path: str, title: str = "") -> str:
    """qpos (one panel per coordinate, hinge angles unwrapped) and the state cost q against time
    for a few rollouts of the final policy (``traj`` from the candidate rollouts); returns ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import mujoco

    states = traj.states
    T = states.shape[1]
    t = np.arange(T) * problem.dt
    fig, axes = plt.subplots(problem.nq + 1, 1, figsize=(7, 2.0 * (problem.nq + 1)), sharex=True)
    for i in range(problem.nq):
        for r in range(states.shape[0]):
            y = states[r, :, i].numpy()
            axes[i].plot(t, np.unwrap(y) if bool(problem.hinge[i]) else y, lw=0.9)   # no 2π jumps
        j = int(problem.sim.model.dof_jntid[i]) if i < problem.nv else i
        axes[i].set_ylabel(mujoco.mj_id2name(problem.sim.model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"qpos[{i}]")
    for r in range(states.shape[0]):
        axes[-1].plot(t, problem.q(states[r]).numpy(), lw=0.9)
    axes[-1].set_ylabel("q(x)")
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
