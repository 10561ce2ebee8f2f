"""Theorem 8 actor-critic on a continuous LMDP, with the tilt realised by candidates
(``problem=pendulum_lmdp``, ``problem=mujoco_lmdp`` and its tasks; MATH.md §5–7, docs/pendulum_lmdp.md,
docs/mujoco_lmdp.md).

One iteration, read top to bottom in :meth:`CandidateActorCriticTrainer.train_step`:

1. B on-policy rollouts: per step M candidate successors of every state from P0 (one
   batched MuJoCo step), weights softmax(−f_θ), the next state drawn from them;
2. the critic (neural TD(λ), or LSTD(λ) on RBF features) fitted to the step costs
   q(x) + KL, the KL estimated from the same candidate weights;
3. Theorem 8's gradient −Σ_x μ(x) Cov_Π[∇f, ḡv − f] with the covariance taken over each
   visited state's candidates — the *same* estimator function as on tabular problems;
4. a natural-gradient step (conjugate gradients with Fisher-vector products on a subsample
   of the visited states) inside a KL trust region, or Adam.

The objective J of the final policy is estimated by Monte Carlo on the real MuJoCo dynamics
(:func:`monte_carlo_objective`) and, for the pendulum, compared with the exact optimum of the
discretised problem (:mod:`nmdp_torch.exact.pendulum_lmdp`); a general model has no ground truth.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import torch

from .. import distributed
from ..config import value
from ..critics import CriticBatch, build_continuous_critic
from ..checkpoint import load_checkpoint
from ..errors import ConfigError
from ..formulation import Formulation
from ..logger import say
from ..exact import pendulum_lmdp as ground_truth
from ..gradients.infinite_horizon import theorem8_gradient
from ..policies import build_continuous_policy
from ..problems.mujoco_lmdp import build_continuous_lmdp
from ..problems.successors import Successors
from ..rollouts.candidates import CandidateTrajectories, sample_candidate_trajectories
from ..rollouts.certificate import candidate_path_costs, optimum_estimate
from ..seeding import generator
from .actor_critic import TruncationWarning, tilted_policy_step
from .base import Trainer, load_error_line, relative_gap


def resolve_candidate_defaults(a, m: int) -> None:
    """Fill the candidate counts and the evaluation scheme left null by the number of actuators
    m, in the config itself (so the saved config says what ran): a tensor-product scheme needs
    M = k^m, and cells are exact only up to m = 2. For m = 1 these are the fixed defaults the
    pendulum results were measured with (16 Gauss–Hermite nodes, 128 cells)."""
    if a.get("candidates") is None:
        scheme = value(a.candidate_scheme)
        if scheme == "random":
            a.candidates = 64
        else:
            k = {1: 16, 2: 4, 3: 3}.get(m, 2)
            if k ** m > 4096:
                raise ConfigError(f"{m} actuators: a {scheme} tensor product of {k}^{m} = {k ** m} candidates is "
                                  f"too many; use algo.candidate_scheme=random (any m)")
            a.candidates = k ** m
    if a.get("eval_scheme") is None:
        a.eval_scheme = "cells" if m <= 2 else "random"
    if a.get("eval_candidates") is None:
        a.eval_candidates = (128 if m == 1 else 256) if value(a.eval_scheme) == "cells" else 128
    if a.get("eval_kl_nodes") is None:
        a.eval_kl_nodes = {1: 32, 2: 36, 3: 27}.get(m, 2 ** m)


class CandidateActorCriticTrainer(Trainer):
    problems = ("pendulum_lmdp", "mujoco_lmdp")
    formulations = ("fe", "ihd", "ih")
    progress_keys = ("objective", "relative_gap", "kl_per_step", "critic_td_loss")
    cpu_only = None        # networks and gradients on cfg.device, MuJoCo on the CPU

    def __init__(self, cfg, run_dir):
        super().__init__(cfg, run_dir)
        self.formulation = f = Formulation.from_config(cfg.formulation)
        self.problem = build_continuous_lmdp(cfg.problem)
        a = cfg.algo
        resolve_candidate_defaults(a, int(getattr(self.problem, "m", 1)))
        self.scheme, self.M = value(a.candidate_scheme), int(a.candidates)
        self.num_trajectories = (int(a.num_trajectories) if a.num_trajectories is not None
                                 else 256 if f.first_exit else 64)
        if self.num_trajectories < 1:
            raise ConfigError(f"algo.num_trajectories must be >= 1, got {a.num_trajectories}")
        self.problem.noise_nodes(self.scheme, self.M, 1)          # validates scheme and M now
        if int(a.eval_candidates) < 2:                             # ... and the final evaluation's
            raise ConfigError(f"algo.eval_candidates must be >= 2, got {a.eval_candidates}")
        if hasattr(self.problem, "check_evaluation"):              # (a MuJoCo model's m: not after training)
            self.problem.check_evaluation(value(a.eval_scheme), int(a.eval_candidates), int(a.eval_kl_nodes))
        if f.first_exit and not self.problem.has_terminal:
            raise ConfigError(f"formulation=fe on problem={self.problem.name} needs a terminal set "
                              f"(problem.terminal=FILE.py:function)")
        if f.first_exit and bool(self.problem.is_terminal(self.problem.start)):
            raise ConfigError("the start state is already in the first-exit target set: nothing to learn")
        # ground truth: the pendulum's discretisation; a general model has none
        self.reference = (ground_truth.reference(self.problem, f, f.gamma)
                          if hasattr(self.problem, "discretise") else None)
        torch.manual_seed(cfg.seed)                               # network initialisations
        self.policy = build_continuous_policy(cfg.policy, self.problem)
        self.params = list(self.policy.parameters())
        self.critic = build_continuous_critic(cfg.critic, self.problem, f, cfg.seed)
        # float32 networks (f_θ, the TD critic); the softmax, KL, returns and Theorem 8's
        # coefficients stay float64 (tests: float32 against float64 within tolerance)
        self.dtype = {"float64": torch.float64, "float32": torch.float32}[value(a.network_dtype)]
        if self.dtype != torch.float64:
            self.policy.to(self.dtype)
            if hasattr(self.critic, "cast"):
                self.critic.cast(self.dtype)
        # initialised on the CPU (the same weights on every device), then placed: f_θ and the TD
        # critic's network, their gradients and optimiser states on cfg.device; MuJoCo, the
        # candidates, the softmax weights and LSTD stay on the CPU (the networks are the boundary)
        self.policy.to(self.device)
        self.params = list(self.policy.parameters())
        if hasattr(self.critic, "net"):
            self.critic.to(self.device)
        warm_forms = [str(x) for x in a.critic_warm_formulations]
        unknown = sorted(set(warm_forms) - set(self.formulations))
        if unknown:
            raise ConfigError(f"algo.critic_warm_formulations: unknown formulation {unknown[0]!r} "
                              f"(any of {', '.join(self.formulations)})")
        if a.critic_warm_epochs is not None and f.name in warm_forms and hasattr(self.critic, "warm_epochs"):
            self.critic.warm_epochs = int(a.critic_warm_epochs)     # warm start across iterations
        self.chunk = int(a.chunk)
        self.optimizer_name = value(a.optimizer)
        if self.optimizer_name not in ("natural", "adam"):
            raise ConfigError(f"algo.optimizer={self.optimizer_name} is not available on problem=pendulum_lmdp "
                              f"(natural or adam)")
        self.optimizer = torch.optim.Adam(self.params, lr=a.lr) if self.optimizer_name == "adam" else None
        self.last_step_kl = math.inf
        self.env_steps = 0
        self.last_states = self.last_active = None    # the last iteration's rollouts (B, L+1, n), (B, L)
        self.truncation = TruncationWarning(int(a.horizon), self.rank == 0)

    @property
    def optimum(self) -> float | None:
        return None if self.reference is None else float(self.reference["optimum_discretised"])

    def gap(self, J: float) -> float | None:
        return None if self.optimum is None else relative_gap(J, self.optimum)

    # ------------------------------------------------------------------ one iteration
    def train_step(self, iteration: int) -> dict[str, float]:
        a, f = self.cfg.algo, self.formulation
        t0 = time.perf_counter()
        traj = sample_candidate_trajectories(
            self.problem, self.policy, self.num_trajectories, a.horizon, f, self.scheme, self.M,
            generator(self.cfg.seed, "rollout", self.rank, iteration), burn_in=f.burn_in(a.burn_in))
        rollout_s = time.perf_counter() - t0
        # the iteration's visited states, for callbacks (a benchmark's swing-up fraction)
        self.last_states, self.last_active = traj.states, traj.active
        self.samples += traj.num_transitions
        self.env_steps += traj.num_transitions * self.M
        info = {"steps_per_second": traj.num_transitions * self.M / max(rollout_s, 1e-9)}
        reuse = self.last_step_kl <= float(self.cfg.critic.get("memory_max_kl", math.inf))
        info.update(self.critic.fit(self.critic_batch(traj), reuse=reuse))

        succ, mu = traj.succ, traj.source_weights(f)
        v_next = self.candidate_values(succ)
        # f_θ at the candidates comes from the rollouts (same θ): one differentiated pass, in chunks
        grads = theorem8_gradient(self.policy, succ, mu, v_next, f.gbar, self.params,
                                  f_next=traj.f_next, chunk=self.chunk)
        distributed.all_reduce_mean(grads)
        info["grad_norm"] = math.sqrt(sum(float((g * g).sum()) for g in grads))

        # the step (the tabular actor-critic's too): natural inside the KL trust region, or Adam;
        # the Fisher and the KL over a subsample of the visited states
        sub, mu_sub = self.fisher_subsample(succ, mu, iteration)
        if self.optimizer_name == "natural":
            info["max_kl"] = self.trust_region(iteration)
        info.update(tilted_policy_step(self.policy, self.params, sub, mu_sub, grads, optimizer=self.optimizer,
                                       lr=float(a.lr), max_kl=info.get("max_kl"),
                                       max_iter=a.cg_iterations, damping=a.cg_damping))
        self.last_step_kl = info["step_kl"]
        info.update(self.batch_scalars(traj))
        if f.first_exit:
            self.truncation.update(info["exit_fraction"])
        return info

    def start_fresh(self) -> None:
        """f_θ from another run's checkpoint (``algo.init_policy``): a start that already acts, e.g.
        an IHD policy for first exit, whose rare exits under P0 leave the FE gradient almost no
        signal (docs/mujoco_lmdp.md). Copied into the built network (its dtype and device); read
        only by a new run, so resuming or evaluating never needs the file again."""
        if not self.cfg.algo.get("init_policy"):
            return
        path = str(self.cfg.algo.init_policy)
        ckpt = load_checkpoint(path)
        state = ckpt.get("state") if isinstance(ckpt.get("state"), dict) else None
        weights = None if state is None else state.get("policy")
        if not isinstance(weights, dict):
            raise ConfigError(f"algo.init_policy={path}: the checkpoint holds no tilted policy "
                              "(it was written by another trainer)")
        # a float network of another precision is copied (algo.network_dtype may differ); a bool or
        # integer tensor would be cast silently, a non-finite one never written by a trainer
        bad = next((k for k, v in weights.items() if not isinstance(v, torch.Tensor) or not v.is_floating_point()
                    or not bool(torch.isfinite(v).all())), None)
        if bad is not None:
            raise ConfigError(f"algo.init_policy={path}: damaged checkpoint (policy/{bad} is not a finite "
                              "float tensor)")
        try:
            self.policy.load_state_dict(weights)
        except (RuntimeError, KeyError, TypeError) as e:
            raise ConfigError(f"algo.init_policy={path}: its policy does not fit this run's policy config "
                              f"({load_error_line(e)}); use the same policy.* settings") from None

    def trust_region(self, iteration: int) -> float | None:
        """The step's KL bound: ``max_kl`` shrinking to ``max_kl_final`` along a cosine."""
        a = self.cfg.algo
        if a.max_kl is None or a.max_kl_final is None:
            return a.max_kl
        frac = iteration / max(1, self.total_iterations - 1)
        return float(a.max_kl_final + 0.5 * (a.max_kl - a.max_kl_final) * (1 + math.cos(math.pi * min(frac, 1.0))))

    def critic_batch(self, traj: CandidateTrajectories) -> CriticBatch:
        """Step costs q(x_t) + KL(x_t): the candidates' expected KL, not the sampled log-ratio
        (same mean, less variance; MATH.md §6). First exit: the terminal cost (the pendulum's: 0)."""
        L = traj.active.shape[1]
        stationary = (torch.arange(L) >= traj.burn_in).expand_as(traj.active)
        term = self.formulation.exits(traj.terminal_next) & traj.active
        return CriticBatch(traj.states, traj.active, traj.cost, term, traj.exit_cost, stationary)

    def candidate_values(self, succ: Successors) -> torch.Tensor:
        """v(x') at every candidate, with the terminal cost (the pendulum's: 0) on first-exit arrivals."""
        n, k = len(succ), self.chunk
        v = (torch.cat([self.critic.values(succ.next[lo:lo + k]) for lo in range(0, n, k)]) if n
             else self.critic.values(succ.next))
        if self.formulation.first_exit:
            v = torch.where(self.problem.is_terminal(succ.next), self.problem.terminal_value(succ.next), v)
        return v

    def fisher_subsample(self, succ: Successors, mu: torch.Tensor, iteration: int):
        """At most ``algo.fisher_sources`` visited states (uniformly, weights kept) for the
        Fisher-vector products and the trust region: their cost grows with the batch."""
        k = int(self.cfg.algo.fisher_sources)
        S = succ.num_sources
        if S <= k:
            return succ, mu
        idx = torch.randperm(S, generator=generator(self.cfg.seed, "fisher", self.rank, iteration))[:k]
        return succ.take(idx), mu[idx] * (S / k)

    def batch_scalars(self, traj: CandidateTrajectories) -> dict[str, float]:
        """The rollouts' own estimate of J (truncated at the horizon), KL and cost per step."""
        J, _ = batch_objective(traj, self.formulation)
        act = traj.active
        out = {"objective": distributed.all_reduce_mean_scalar(J),
               "kl_per_step": distributed.all_reduce_mean_scalar(float(traj.kl[act].mean())),
               "state_cost_per_step": distributed.all_reduce_mean_scalar(float(traj.q[act].mean()))}
        if self.optimum is not None:
            out["relative_gap"] = self.gap(out["objective"])
        if self.formulation.first_exit:
            out["exit_fraction"] = distributed.all_reduce_mean_scalar(float(traj.exited.double().mean()))
        return out

    # ------------------------------------------------------------------ results
    def evaluate_objective(self, num: int, seed: int, progress: str | None = None) -> dict[str, float]:
        """Monte Carlo J of the final policy on MuJoCo (see :func:`monte_carlo_objective`)."""
        a = self.cfg.algo
        return monte_carlo_objective(self.problem, self.policy, self.formulation, None, num,
                                     int(a.eval_candidates), int(a.eval_kl_nodes),
                                     generator(seed, "eval", self.rank), burn_in=int(a.eval_burn_in),
                                     scheme=value(a.eval_scheme), progress=progress)

    def final_metrics(self) -> dict[str, Any]:
        a = self.cfg.algo
        shown = self.rank == 0 and self.cfg.progress     # minutes on IHD/IH: say what is running
        if shown:
            say(f"final evaluation: {a.eval_rollouts} Monte Carlo rollouts on MuJoCo "
                f"({a.eval_scheme}, {a.eval_candidates} candidates per step) ...")
        mc = self.evaluate_objective(int(a.eval_rollouts), self.cfg.seed,
                                     progress="final evaluation, steps" if shown else None)
        return {"objective": mc["objective"], "objective_stderr": mc["stderr"],
                "optimum_discretised": self.optimum, "relative_gap": self.gap(mc["objective"]),
                **({"optimum": None} if self.reference is None else {}),
                "env_steps": self.env_steps * self.world_size, "formulation": self.formulation.name,
                "problem": self.problem.name, "candidate_scheme": self.scheme, "candidates": self.M,
                "reference_grid": None if self.reference is None else self.reference.get("grid"),
                **mc.get("certificate", {}),     # FE: Ĵ* from the same rollouts (MATH.md §10)
                "candidate_steps": self.candidate_step_stats(),
                "evaluation": {k: v for k, v in mc.items() if k not in ("objective", "stderr", "certificate")}}

    def candidate_step_stats(self) -> dict | None:
        """How the candidates were stepped: batches by the affine path (MATH.md §7a) and by full
        MuJoCo steps, the largest real-step check error, and why the path was refused (None: it ran)."""
        step = getattr(self.problem, "candidate_step", None)
        return None if step is None else step.stats()

    # ------------------------------------------------------------------ checkpoints
    def parameters(self) -> list[torch.Tensor]:
        return self.params

    def named_parameters(self) -> list[tuple[str, torch.Tensor]]:
        return [(f"policy.{n}", p) for n, p in self.policy.named_parameters()]

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "critic": self.critic.state_dict(),
                "optimizer": self.optimizer.state_dict() if self.optimizer else {},
                "last_step_kl": self.last_step_kl, "env_steps": self.env_steps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.last_step_kl, self.env_steps = float(state["last_step_kl"]), int(state["env_steps"])
        if self.optimizer:
            self.optimizer.load_state_dict(state["optimizer"])

    # ------------------------------------------------------------------ evaluate.py
    def evaluate(self, eval_cfg, out_dir: str) -> dict[str, Any]:
        mc = self.evaluate_objective(int(eval_cfg.num_rollouts), int(eval_cfg.seed), progress="evaluation, steps")
        metrics = {"objective": mc["objective"], "objective_stderr": mc["stderr"],
                   "optimum_discretised": self.optimum, "relative_gap": self.gap(mc["objective"]),
                   "formulation": self.formulation.name, **{k: v for k, v in mc.items() if k not in ("objective", "stderr")}}
        show = sample_candidate_trajectories(self.problem, self.policy, 8, self.plot_horizon(),
                                             self.formulation, value(self.cfg.algo.eval_scheme),
                                             int(self.cfg.algo.eval_candidates),
                                             generator(int(eval_cfg.seed), "plot"), keep_candidates=False)
        png = os.path.join(out_dir, "evaluation.png")
        if self.reference is None:          # a general model: its rollouts against time
            from ..problems.mujoco_lmdp import plot_lmdp_rollouts
            metrics["figure"] = plot_lmdp_rollouts(self.problem, show, png,
                                                   title=f"{self.problem.name}, {self.formulation.name}")
            return metrics
        from ..problems.pendulum_lmdp_viz import animate, plot_evaluation
        grid = ground_truth.solve_on_grid(self.problem, self.formulation, None, *ground_truth.PLOT_GRID)
        metrics["figure"] = plot_evaluation(self.problem, self.policy, self.critic, grid, show,
                                            self.formulation, png)
        if eval_cfg.get("animate", True):
            gif = os.path.join(out_dir, "pendulum_lmdp.gif")
            ok, note = animate(self.problem, show.states[0, :, 0], gif)
            metrics["animation"] = gif if ok else None
            metrics["animation_note"] = note
            if not ok:
                say(f"animation skipped: {note}")
        return metrics

    def plot_horizon(self) -> int:
        return 200 if self.formulation.first_exit else 300


# ---------------------------------------------------------------------- helpers
def per_run_costs(traj: CandidateTrajectories, formulation: Formulation | str,
                  gamma: float | None = None) -> torch.Tensor:
    """Each rollout's realised objective (:meth:`Formulation.per_run_cost`), c_t = q(x_t) + KL(x_t),
    first exit charging the exit cost the run paid (the pendulum's is 0)."""
    exit_cost = None if traj.exit_cost is None else traj.exit_cost.sum(1)
    return Formulation.of(formulation, gamma).per_run_cost(traj.cost, traj.burn_in, exit_cost)


def batch_objective(traj: CandidateTrajectories, formulation: Formulation | str,
                    gamma: float | None = None) -> tuple[float, float]:
    """The mean and standard error of the rollouts' realised objectives (first exit: plus the exit
    cost), c_t = q(x_t) + KL(x_t) (:meth:`Formulation.per_run_cost`)."""
    runs = per_run_costs(traj, formulation, gamma)
    return float(runs.mean()), float(runs.std() / math.sqrt(max(1, runs.numel())))


def evaluation_horizon(formulation: Formulation | str, gamma: float | None, burn_in: int) -> int:
    """IHD: until γ^t < 1e-3 (the truncated tail is below 0.1 % of J); FE: 2000 steps
    (exits are counted and reported); IH: burn-in plus 1000 steps."""
    form = Formulation.of(formulation, gamma)
    if form.discounted:
        return form.horizon_for(1e-3)
    return 2000 if form.first_exit else burn_in + 1000


def monte_carlo_objective(problem, policy, formulation: Formulation | str, gamma: float | None, num: int,
                          candidates: int, kl_nodes: int, gen: torch.Generator, *,
                          burn_in: int = 200, scheme: str = "cells", progress: str | None = None) -> dict[str, float]:
    """J of the continuous tilted policy Π_θ ∝ P0 exp(−f_θ) on the real MuJoCo dynamics.

    ``num`` rollouts. ``scheme="cells"`` (default): the noise's ``candidates`` equal cells,
    weights mass × exp(−f_θ(cell centre)), the noise redrawn from P0 inside the chosen cell:
    the rollouts follow *exactly* the tilt by f_θ held constant over each cell, and the
    cells' KL is exactly that policy's KL, so J is unbiased for it (within the cell width of
    Π_θ). ``scheme="random"``: resampling of ``candidates`` P0 draws (SIR; the rollouts follow a
    less tilted policy than the KL charged by ``kl_nodes`` Gauss–Hermite nodes, biased high
    by O(1/candidates)). Returns the estimate, its standard error over rollouts, and (FE) the
    exit fraction.
    """
    formulation = Formulation.of(formulation, gamma)
    horizon = evaluation_horizon(formulation, None, burn_in)
    if scheme not in ("cells", "random"):
        raise ConfigError(f"algo.eval_scheme must be cells or random, got {scheme!r}")
    traj = sample_candidate_trajectories(problem, policy, num, horizon, formulation, scheme, candidates,
                                         gen, burn_in=formulation.burn_in(burn_in),
                                         keep_candidates=False, kl_nodes=kl_nodes if scheme == "random" else None,
                                         progress=progress)
    J, se = batch_objective(traj, formulation)
    out = {"objective": J, "stderr": se, "eval_rollouts": num, "eval_horizon": horizon,
           "eval_scheme": scheme, "eval_candidates": candidates,
           "eval_kl_nodes": kl_nodes if scheme == "random" else None}
    if formulation.first_exit:
        out["exit_fraction"] = float(traj.exited.double().mean())
        out["certificate"] = optimum_estimate(candidate_path_costs(traj), traj.exited,
                                              cost=per_run_costs(traj, formulation)).metrics()
    return out
