"""Finite-horizon policy search on any MuJoCo NMDP: Algorithm 1 and its rivals (docs/MATH.md §3).

The problem is a :class:`~nmdp_torch.problems.mujoco_nmdp.MuJoCoNMDP` (``problem=mujoco``, the
shipped tasks, or ``problem=pendulum``), the policy a
:class:`~nmdp_torch.policies.state.StatePolicy` on x = (qpos, qvel); commands, inputs and
noise are (k, T, m), m actuators.

One loop (paper §5.1's protocol), one method per algorithm for the update *direction*:

    k noisy rollouts of the deterministic policy (the actuator noise is the exploration)
    -> direction d   (nmdp_reinforce: −g, Theorem 1 | gauss_newton: −(H + λI)⁻¹g, Theorem 2 |
                      pi2: δθ, paper form (Theorem 3/4) or reference form | reinforce: −g of
                      classical REINFORCE with a Gaussian policy, Remark 1)
    -> line search: the noiseless cost of θ + η d/‖d‖ for several η in ONE batched noiseless
       rollout (one policy per rollout); keep the best if it beats the current noiseless cost
       (``linesearch=crn``: the mean cost of a few noisy rollouts with common random numbers
       instead; ``linesearch=none``: θ ← θ + lr d)
    -> only steps inside the trust region are tried (algo.max_kl, algo.min_slope: the transition
       KL along the sampled states, and no command pushed into dead saturation; docs/MATH.md §3)

``algo=nmdp_reinforce|gauss_newton|pi2|reinforce`` all run here; ``algo=ppo`` is
:mod:`nmdp_torch.trainers.ppo`.

Devices (``device=cuda``): θ, the candidate θ's of the line search, the per-rollout scores, the
direction and the Gauss–Newton / PI² solves live on ``self.device``; MuJoCo, the noise, the
recovered inputs, the costs and the log-densities stay on the CPU in float64. The policy's
:meth:`~nmdp_torch.policies.state.StatePolicy.raw` is the boundary (states in, raw outputs back).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import torch
from omegaconf import DictConfig

from .. import distributed
from ..config import value
from ..errors import ConfigError
from ..gradients.finite_horizon import (cost_to_go, pi2_reference_direction, pi2_reference_direction_general,
                                        remark1_reinforce_surrogate, theorem1_surrogate,
                                        theorem2_gauss_newton_step, theorem4_pi2_paper_direction)
from ..policies.state import PendulumStatePolicy, build_state_policy
from ..problems.mujoco_nmdp import MJTrajectory, MuJoCoNMDP, build_mujoco_problem
from ..seeding import generator
from .base import Trainer


@dataclass
class Batch:
    """k noisy rollouts and what every estimator reads from them."""
    traj: MJTrajectory
    applied: torch.Tensor      # (k, T, m) applied input, recovered from the states
    step_cost: torch.Tensor    # (k, T) ℓ_t
    final_cost: torch.Tensor | None   # (k,) ℓ_f(x_T), or None
    cost: torch.Tensor         # (k,)   S(X)


class FiniteHorizonTrainer(Trainer):
    problems = ("pendulum", "mujoco")
    formulations = ("fh",)
    progress_keys = ("noiseless_cost", "noisy_cost", "grad_norm", "step_size", "steps_per_s")
    cpu_only = None        # networks and gradients on cfg.device, MuJoCo on the CPU

    def __init__(self, cfg: DictConfig, run_dir: str):
        super().__init__(cfg, run_dir)
        a = cfg.algo
        if a.num_rollouts < 2:
            raise ConfigError(f"algo.num_rollouts must be >= 2, got {a.num_rollouts}")
        if value(a.linesearch) != "none" and (a.ls_candidates < 1 or not a.ls_factor > 1 or not a.initial_step > 0
                             or not 0 <= a.ls_grow < a.ls_candidates + 1):
            raise ConfigError("line search needs ls_candidates >= 1, ls_factor > 1, initial_step > 0, "
                              "0 <= ls_grow <= ls_candidates")
        self.algo = a.name
        self.problem = build_mujoco_problem(cfg.problem)
        # drawn on the CPU (the same θ on every device), then placed
        self.policy = build_state_policy(cfg.policy, self.problem, generator(cfg.seed, "init")).to(self.device)
        if self.algo == "pi2" and a.lam is not None and not a.lam > 0:
            raise ConfigError(f"algo.lam must be positive (or null for the min–max rule), got {a.lam}")
        if self.algo == "gauss_newton" and not a.damping > 0:
            raise ConfigError(f"algo.damping must be positive, got {a.damping}")
        self.direction_fn = getattr(self, f"{self.algo}_direction")
        self.step_size = float(a.initial_step)
        self.noiseless_cost = self.current_noiseless_cost()
        self.noisy_cost = float("nan")
        self.reference = load_problem_reference(cfg.problem, self.problem)

    # ------------------------------------------------------------------ helpers
    @property
    def theta(self) -> torch.Tensor:
        return self.policy.theta

    def parameters(self) -> list[torch.Tensor]:
        return [self.policy.theta]

    def named_parameters(self) -> list[tuple[str, torch.Tensor]]:
        return [("policy.theta", self.policy.theta)]

    def current_noiseless_cost(self) -> float:
        return float(self.problem.noiseless_costs(self.policy.command_fn())[0])

    def collect(self, iteration: int) -> Batch:
        """k noisy rollouts of the current policy, seeded by (seed, rank, iteration)."""
        gen = generator(self.cfg.seed, "rollout", self.rank, iteration)
        k = int(self.cfg.algo.num_rollouts)
        noise = self.problem.sample_noise(gen, k)
        action_noise = None
        if self.algo == "reinforce":
            action_noise = self.problem.sample_noise(gen, k, std=self.policy_noise)
        traj = self.problem.rollout(self.policy.command_fn(), noise, action_noise=action_noise)
        applied = self.problem.recover(traj)
        if self.problem.u_max is not None and not torch.isfinite(self.problem.unapply(applied)).all():
            # tanh rounds to ±1 in float64 beyond |(u_c + ε)/u_max| ≈ 19: ε is lost, the density degenerate
            ratio = float((self.problem.noise_std / self.problem.u_max).max())
            raise ConfigError(f"problem.actuator=tanh: a sampled input saturates tanh to ±u_max in float64, so the "
                              f"noise cannot be recovered from the states (σ/√dt = {ratio:.3g} × u_max); "
                              "lower problem.sigma or raise problem.u_max")
        step_cost = self.problem.step_costs(traj.qpos, traj.qvel, applied)
        final = self.problem.final_costs(traj.qpos, traj.qvel)
        cost = step_cost.sum(1) + (0.0 if final is None else final)
        return Batch(traj, applied, step_cost, final, cost)

    @property
    def policy_noise(self) -> torch.Tensor:
        """REINFORCE's σ_π (m,) (input units): the system's σ/√dt unless algo.policy_noise is set."""
        s = self.cfg.algo.policy_noise
        return self.problem.noise_std if s is None else torch.full((self.problem.m,), float(s), dtype=torch.float64)

    def commands(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """(θ_rows, u_c): k copies of θ as one leaf (k, P), and the commands u_c(x_t, t) (k, T, m)
        of rollout k computed with copy k, so that ∂/∂θ_rows gives per-rollout gradients
        and their sum over rows the batch gradient."""
        k, T, _ = batch.applied.shape
        rows = self.theta.detach().expand(k, -1).clone().requires_grad_(True)
        state = batch.traj.state[:, :T]
        t = torch.arange(T, device=state.device).expand(k, T)
        u_c = self.policy.command(state, t, theta=rows)
        return rows, u_c

    def theorem1_gradient(self, rows, log_prob, batch, retain_graph=False) -> torch.Tensor:
        a = self.cfg.algo
        surrogate = theorem1_surrogate(log_prob, batch.step_cost, batch.final_cost,
                                       baseline=value(a.baseline), causal=bool(a.causal))
        return torch.autograd.grad(surrogate, rows, retain_graph=retain_graph)[0].sum(0)

    # ------------------------------------------------------------------ the algorithms
    def nmdp_reinforce_direction(self, batch: Batch) -> tuple[torch.Tensor, dict]:
        """Algorithm 1: d = −g, g the Theorem 1 estimate from the recovered noise."""
        rows, u_c = self.commands(batch)
        log_prob = self.problem.log_prob(u_c, batch.applied)
        return -self.theorem1_gradient(rows, log_prob, batch), {}

    def gauss_newton_direction(self, batch: Batch) -> tuple[torch.Tensor, dict]:
        """Theorem 2: d = −(H + λI)⁻¹ g, H = E[S ∇logΠ(X) ∇logΠ(X)ᵀ] from per-rollout scores."""
        rows, u_c = self.commands(batch)
        log_prob = self.problem.log_prob(u_c, batch.applied)
        g = self.theorem1_gradient(rows, log_prob, batch, retain_graph=True)
        scores = torch.autograd.grad(log_prob.sum(), rows)[0]            # (k, P) ∇log Π(X_k)
        # under torchrun: H and g of the pooled batch (every rank's scores, k × P each, are
        # small), so each rank solves the same system and gets the same step
        distributed.all_reduce_mean([g])
        scores, costs = distributed.all_gather_cat(scores), distributed.all_gather_cat(batch.cost)
        if (costs < 0).any():
            raise ConfigError(f"algo=gauss_newton needs a path cost S(X) >= 0 (Theorem 2: H = E[S ∇logΠ ∇logΠᵀ] "
                              f"is positive semi-definite only then); a rollout cost {float(costs.min()):.4g}: "
                              f"add a constant to problem.cost (or problem.terminal_cost), or use algo=nmdp_reinforce")
        step, lam = theorem2_gauss_newton_step(scores, costs.to(scores.device), g, float(self.cfg.algo.damping))
        return -step, {"damping": lam, "pooled": True}

    def pi2_direction(self, batch: Batch) -> tuple[torch.Tensor, dict]:
        """PI²: paper form Σ_k w_k Σ_t (∂u_c/∂θ)ᵀ ε_{t,k} (= Var(ε) Σ_k w_k ∇logΠ(X_k) for one noise
        variance, Theorem 3/4), or the reference form."""
        a = self.cfg.algo
        k, T, m = batch.applied.shape
        eps = (self.problem.unapply(batch.applied) - batch.traj.command).detach()   # recovered ε
        if value(a.form) == "paper":
            rows, u_c = self.commands(batch)
            # per-rollout Var(ε)-scaled scores Σ_t (∂u_c/∂θ)ᵀ ε_t (per-actuator variances allowed)
            scores = torch.autograd.grad((u_c * eps).sum(), rows)[0]
            # the softmax weights and λ are over the pooled batch under torchrun (as one process would)
            scores, S = distributed.all_gather_cat(scores), distributed.all_gather_cat(batch.cost)
            lam = float(a.lam) if a.lam is not None else max(float(S.max() - S.min()), 1e-12) / float(a.h)
            d = theorem4_pi2_paper_direction(scores, S.to(scores.device), lam, 1.0)
            return d, {"temperature": lam, "pooled": True}
        state = batch.traj.state[:, :T]
        t = torch.arange(T, device=state.device).expand(k, T)
        ctg = cost_to_go(batch.step_cost, batch.final_cost)
        with torch.no_grad():
            if isinstance(self.policy, PendulumStatePolicy) and hasattr(self.policy.inner, "command_jacobian"):
                basis = self.policy.basis_jacobian(state, t)              # RBF: the block in use
                d = pi2_reference_direction(basis, eps[..., 0], ctg, h=float(a.h),
                                            time_invariant=not self.policy.per_step_blocks)
            else:
                basis = self.policy.command_jacobian(state, t)           # (k, T, m, P)
                d = pi2_reference_direction_general(basis, eps, ctg, h=float(a.h))
        return d.reshape(-1), {}

    def reinforce_direction(self, batch: Batch) -> tuple[torch.Tensor, dict]:
        """Classical REINFORCE (Remark 1): score of the Gaussian policy's own actions a_t."""
        a = self.cfg.algo
        rows, u_c = self.commands(batch)
        var = self.policy_noise ** 2
        log_pi = (-0.5 * (batch.traj.action - u_c) ** 2 / var - 0.5 * torch.log(2 * math.pi * var)).sum(-1)
        surrogate = remark1_reinforce_surrogate(log_pi, batch.step_cost, batch.final_cost,
                                                baseline=value(a.baseline), causal=bool(a.causal))
        return -torch.autograd.grad(surrogate, rows)[0].sum(0), {}

    # ------------------------------------------------------------------ the step
    def step_measures(self, batch: Batch, candidates: torch.Tensor,
                      theta: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """For each candidate θ' (n, P), over the batch's visited (x_t, t): (a bound on the mean
        KL(Π_θ(·|x_t) ‖ Π_θ'(·|x_t)), the least slope ∂u_c/∂r of the squash), both (n,); the
        trust region of :meth:`line_search` (docs/MATH.md §3). θ: the current policy unless given.

        The next state is a one-to-one function of the pre-actuator input u_c + ε (linear or tanh
        actuator alike) and KL is invariant under such maps, so the transition KL is that of
        N(u_c, Σ) and N(u_c', Σ), ½ Σ_i (u_c,i' − u_c,i)² / Σ_ii, with Σ = σ²/dt (+ σ_π² for
        classical REINFORCE, whose own action noise adds to it). The command is the policy's
        raw output r squashed into the command bounds by a 1-Lipschitz map, so |Δu_c| ≤ |Δr|
        and ½ Σ_i (r_i' − r_i)² / Σ_ii (computed here) bounds the KL. Bounding r, not u_c, also
        bounds how far one step can push r into saturation, where a step changes u_c by almost
        nothing but ∂u_c/∂θ underflows to 0."""
        k, T, _ = batch.applied.shape
        state = batch.traj.state[:, :T].reshape(1, k * T, -1)
        t = torch.arange(T, device=state.device).repeat(k).reshape(1, k * T) if self.policy.time_varying else None
        var = self.problem.noise_std ** 2
        if self.algo == "reinforce":
            var = var + self.policy_noise ** 2
        with torch.no_grad():
            theta = self.theta.detach() if theta is None else theta
            r0 = self.policy.raw(theta.unsqueeze(0), state, t)
            kl, slope = [], []
            for c in candidates.split(8):    # 8 policies × k·T states per call
                M = c.shape[0]
                r = self.policy.raw(c, state.expand(M, -1, -1), None if t is None else t.expand(M, -1))
                kl.append((0.5 * (r - r0) ** 2 / var).sum(-1).mean(-1))
                slope.append(self.problem.squash_slope(r).flatten(1).min(1).values)
        kl, neg_slope = torch.cat(kl), -torch.cat(slope)
        # under torchrun: the pooled batch's mean KL and least slope, so every rank keeps the same
        # candidates (the CRN line search pools its costs candidate by candidate)
        distributed.all_reduce_mean([kl])
        distributed.all_reduce_max([neg_slope])
        return kl, -neg_slope

    def trust_region(self, batch: Batch, direction: torch.Tensor, etas: torch.Tensor) -> torch.Tensor:
        """The step lengths η of ``etas`` (increasing) for which θ + η d/‖d‖ is within the trust
        region; if none is, the first η/ls_factorʲ below the shortest that is (one candidate).

        Within: (i) the KL bound of :meth:`step_measures` at most algo.max_kl (null: no bound);
        (ii) no visited command pushed deeper into the squash's saturation than slope
        algo.min_slope, or than the current policy already is. Without (i) a long first step
        jumps into saturation; without (ii) short steps can still walk there one by one (the
        expected cost of a saturated actuator under wide noise is flat); once the slope
        underflows to 0 the gradient of every estimator is exactly 0 and θ stays there."""
        a = self.cfg.algo
        max_kl, min_slope = a.get("max_kl"), a.get("min_slope")
        if max_kl is None and min_slope is None:
            return etas
        unit = direction / direction.norm()
        theta = self.theta.detach()
        current_slope = float(self.step_measures(batch, theta.unsqueeze(0))[1][0])
        floor = 0.0 if min_slope is None else min(float(min_slope), current_slope)
        cap = math.inf if max_kl is None else float(max_kl)

        def ok(e: torch.Tensor) -> torch.Tensor:
            kl, slope = self.step_measures(batch, theta + e.unsqueeze(1) * unit)
            return (kl <= cap) & (slope >= floor)

        feasible = ok(etas).to(etas.device)      # measured with the rollouts, applied to θ's
        if bool(feasible.any()):
            return etas[feasible]
        eta = float(etas[0])
        for _ in range(200):      # KL ~ η² and the slope → its current value as η → 0
            eta /= float(a.ls_factor)
            if bool(ok(torch.tensor([eta], dtype=torch.float64, device=theta.device))[0]):
                break
        return torch.tensor([eta], dtype=torch.float64, device=theta.device)

    def line_search(self, direction: torch.Tensor, iteration: int, batch: Batch) -> tuple[float, int]:
        """Try θ + η d/‖d‖ for ls_candidates step lengths η around the last accepted one (those
        within the trust region algo.max_kl, :meth:`trust_region`), all policies in one batched
        rollout, and keep the best if it beats the current θ.

        ``noiseless`` (the paper's protocol): the objective is the cost of one noiseless rollout.
        ``crn``: the mean cost of ls_rollouts noisy rollouts with common random numbers (the same
        fresh noise for every candidate and for the current θ), i.e. the expected cost the
        gradient descends. Returns (accepted η or 0, env steps used).
        """
        a = self.cfg.algo
        norm = float(direction.norm())
        n = int(a.ls_candidates)
        if not math.isfinite(norm) or norm == 0.0:
            return 0.0, 0
        powers = torch.arange(n, dtype=torch.float64, device=self.theta.device) - (n - 1 - int(a.ls_grow))
        etas = self.trust_region(batch, direction, self.step_size * float(a.ls_factor) ** powers)
        n = self.ls_tried = etas.numel()
        theta = self.theta.detach()
        candidates = theta + etas.unsqueeze(1) * (direction / norm)
        T = self.problem.horizon
        if value(a.linesearch) == "noiseless":
            costs = self.problem.noiseless_costs(self.policy.command_fn(candidates), k=n)
            current, used = self.noiseless_cost, n * T
        else:
            m = int(a.ls_rollouts)
            noise = self.line_search_noise(iteration)
            params = torch.cat([theta.unsqueeze(0), candidates]).repeat_interleave(m, 0)
            traj = self.problem.rollout(self.policy.command_fn(params), noise.repeat(n + 1, 1, 1))
            mean = self.problem.cost(traj).view(n + 1, m).mean(1)
            # each rank scored the candidates on its own noise: pool the means (W·m rollouts),
            # so every rank picks the same step
            distributed.all_reduce_mean([mean])
            current, costs, used = float(mean[0]), mean[1:], (n + 1) * m * T
        best = int(torch.argmin(costs))
        if float(costs[best]) < current:
            with torch.no_grad():
                self.theta.copy_(candidates[best])
            self.step_size = float(etas[best])
            if value(a.linesearch) == "noiseless":
                self.noiseless_cost = float(costs[best])
            return self.step_size, used
        # nothing improved: search a notch shorter next time (and inside the trust region)
        self.step_size = min(self.step_size, float(etas[-1])) / float(a.ls_factor)
        return 0.0, used

    def line_search_noise(self, iteration: int) -> torch.Tensor:
        """The CRN line search's noise, ls_rollouts draws seeded by (seed, rank, iteration)."""
        gen = generator(self.cfg.seed, "linesearch", self.rank, iteration)
        return self.problem.sample_noise(gen, int(self.cfg.algo.ls_rollouts))

    def train_step(self, iteration: int) -> dict[str, float]:
        t0 = time.perf_counter()
        batch = self.collect(iteration)
        direction, info = self.direction_fn(batch)
        direction = direction.detach().to(self.device)     # the PI² reference forms solve on the CPU
        if not info.pop("pooled", False):     # a mean over rollouts: the mean of the ranks' means
            distributed.all_reduce_mean([direction])
        steps = batch.applied.shape[0] * batch.applied.shape[1]
        theta_before = self.theta.detach().clone()
        self.ls_tried = 0
        if value(self.cfg.algo.linesearch) != "none":
            step, used = self.line_search(direction, iteration, batch)
            steps += used
        else:
            # θ ← θ + lr·d, shortened by ls_factor until it lies within the trust region
            norm = float(direction.norm())
            step = float(self.cfg.algo.lr)
            if math.isfinite(norm) and norm > 0:
                step = float(self.trust_region(batch, direction, torch.tensor([step * norm], dtype=torch.float64,
                                                                              device=self.device))[0]) / norm
            with torch.no_grad():
                self.theta.add_(step * direction)
        if value(self.cfg.algo.linesearch) != "noiseless":
            self.noiseless_cost = self.current_noiseless_cost()  # the figure of merit (not used to learn)
        self.samples += steps
        self.noisy_cost = distributed.all_reduce_mean_scalar(float(batch.cost.mean()))
        # the step actually taken, as the trust region measures it (0 and the current slope if none)
        kl, slope = self.step_measures(batch, self.theta.detach().unsqueeze(0), theta=theta_before)
        elapsed = time.perf_counter() - t0
        return {"noiseless_cost": self.noiseless_cost, "noisy_cost": self.noisy_cost,
                "grad_norm": float(direction.norm()), "step_size": step, "step_kl": float(kl[0]),
                "min_slope": float(slope[0]), "ls_tried": self.ls_tried, "steps_per_s": steps / max(elapsed, 1e-9), **info}

    # ------------------------------------------------------------------ bookkeeping
    def final_metrics(self) -> dict[str, Any]:
        return pendulum_metrics(self.noiseless_cost, self.reference, self.samples * self.world_size,
                                noisy_cost=self.noisy_cost, policy=self.policy.describe())

    def state_dict(self) -> dict[str, Any]:
        return {"theta": self.theta.detach().clone(), "step_size": self.step_size,
                "noiseless_cost": self.noiseless_cost, "noisy_cost": self.noisy_cost}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            self.theta.copy_(state["theta"])
        self.step_size = float(state["step_size"])
        self.noiseless_cost = float(state["noiseless_cost"])
        self.noisy_cost = float(state["noisy_cost"])

    def evaluate(self, eval_cfg: DictConfig, out_dir: str) -> dict[str, Any]:
        return evaluate_state_policy(self.cfg, self.problem, self.policy, eval_cfg, out_dir, self.reference,
                                     title=f"{self.algo}, {self.policy.describe()}, iteration {self.iteration}")


def load_problem_reference(problem_cfg, problem: MuJoCoNMDP) -> dict | None:
    """The known optimum of the noiseless cost: the pendulum's DP reference, or a shipped
    trajectory-optimisation reference (:mod:`nmdp_torch.exact.trajopt`) of matching settings
    (the tanh pendulum's too: the DP is for the linear motor)."""
    if problem.name == "pendulum" and problem.actuator == "linear":
        from ..exact.pendulum_dp import load_reference
        from ..problems.pendulum import PendulumProblem
        return load_reference(PendulumProblem.from_config(problem_cfg))
    from ..exact.trajopt import load_reference
    return load_reference(problem)


def evaluate_state_policy(cfg, problem: MuJoCoNMDP, policy, eval_cfg, out_dir: str, reference, title: str):
    """What ``evaluate.py`` reports: the pendulum's figure and animation for problem=pendulum,
    else the noiseless cost, the noisy cost ± s.e. and a plot of qpos/inputs against time."""
    if problem.name == "pendulum":
        from ..problems.pendulum import PendulumProblem
        from ..problems.pendulum_viz import evaluate_pendulum
        pend = PendulumProblem.from_config(cfg.problem)
        fn = lambda a, w, t: policy.command(torch.stack([a, w], -1), t)[..., 0]
        field = None
        if not policy.time_varying:
            field = lambda a, w: policy.command(torch.stack([a, w], -1), 0)[..., 0].detach()
        if problem.actuator != "linear":      # the pendulum figure assumes the linear actuator
            return _evaluate_generic(problem, policy, eval_cfg, out_dir, reference, title)
        return evaluate_pendulum(pend, fn, eval_cfg, out_dir, reference=reference, field_fn=field, title=title)
    return _evaluate_generic(problem, policy, eval_cfg, out_dir, reference, title)


def _evaluate_generic(problem: MuJoCoNMDP, policy, eval_cfg, out_dir: str, reference, title: str) -> dict:
    import os

    from ..problems.mujoco_viz import plot_rollouts
    os.makedirs(out_dir, exist_ok=True)
    clean = problem.rollout(policy.command_fn(), k=1)
    noiseless = float(problem.cost(clean)[0])
    n = int(eval_cfg.num_rollouts)
    noisy = problem.rollout(policy.command_fn(), problem.sample_noise(generator(int(eval_cfg.seed), "eval"), n))
    costs = problem.cost(noisy)
    se = float(costs.std(unbiased=True) / math.sqrt(n)) if n > 1 else float("nan")
    out = {"noiseless_cost": noiseless, "noisy_cost": float(costs.mean()), "noisy_cost_se": se, "num_rollouts": n}
    if reference is not None:
        out["optimum"] = float(reference["J_star"])
        out["cost_over_optimum"] = noiseless / out["optimum"]
    png = os.path.join(out_dir, f"{problem.model_name}.png")
    plot_rollouts(png, problem, clean, noisy, title=title)
    out["figure"] = png
    return out


def pendulum_metrics(noiseless_cost: float, reference: dict | None, env_steps: int, **extra) -> dict:
    """metrics.json keys shared by the pendulum trainers."""
    optimum = None if reference is None else float(reference["J_star"])
    out = {"noiseless_cost": noiseless_cost, "optimum": optimum, "env_steps": int(env_steps), **extra}
    if optimum is not None:
        out["cost_over_optimum"] = noiseless_cost / optimum
    return out
