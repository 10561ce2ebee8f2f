"""PPO on any MuJoCo NMDP: torchrl's ``ClipPPOLoss`` with a ``Collector`` over
:class:`~nmdp_torch.problems.mujoco_env.MuJoCoEnv` (the pendulum included).

The peer a user would pick instead of NMDP-REINFORCE, on the same world and cost
(reward = −ℓ_t per step) and, by default, the same number of environment steps as the default
``algo=nmdp_reinforce`` run. The actor is the *same* policy class and the same random initial
θ as the finite-horizon trainers (``policy=mujoco_mlp|rbf|pendulum_mlp``): its command
u_c = c + h tanh(raw_θ(x, t)/h) (c, h the centre and half-width of the command box; the
pendulum's u_max tanh(raw/u_max)) is the median of PPO's TanhNormal(loc = raw_θ/h, σ) on the
box; σ is learned (one per actuator). The reported ``noiseless_cost`` is that command's noiseless rollout.

One iteration = one Collector batch (num_envs whole episodes), GAE advantages (γ = 1: the
finite-horizon sum, time t/T in the critic's input), ``epochs`` passes of shuffled minibatches.

Devices (``device=cuda``): the actor, the critic, the loss, GAE and Adam on ``self.device``;
the environment (MuJoCo) on the CPU. The Collector is the boundary: it moves each step's
observations to the policy's device and the sampled actions back to the environment's, and
stores the batch on the policy's device. Initial weights are drawn on the CPU, then placed.
"""

from __future__ import annotations

import math
import time
from typing import Any

import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictModule
from torch import nn

from .. import distributed
from ..errors import ConfigError
from ..policies.state import build_state_policy
from ..problems.mujoco_env import MuJoCoEnv
from ..problems.mujoco_nmdp import build_mujoco_problem
from ..seeding import derive_seed, generator
from .base import Trainer
from .finite_horizon import evaluate_state_policy, load_problem_reference, pendulum_metrics



def frames_per_batch(algo_cfg, horizon: int) -> int:
    """Env steps per PPO iteration: ``algo.frames_per_batch``, or one whole episode per environment."""
    f = algo_cfg.get("frames_per_batch")
    return int(algo_cfg.num_envs) * int(horizon) if f is None else int(f)


def minibatch_size(algo_cfg, frames: int, largest: int = 1000) -> int:
    """``algo.minibatch``, or the largest divisor of ``frames`` up to ``largest`` (1000 where it
    divides, as before; a 15-step horizon with 100 environments gets 750, not a refusal)."""
    m = algo_cfg.get("minibatch")
    if m is not None:
        return int(m)
    return max(d for d in range(1, min(largest, frames) + 1) if frames % d == 0)


class GaussianHead(nn.Module):
    """(state, time) -> (loc, scale) of PPO's pre-tanh Gaussian: loc = raw_θ(x, t)/h, h the
    half-width of each actuator's command box."""

    def __init__(self, policy, half_width: torch.Tensor, init_log_std: float):
        super().__init__()
        self.policy = policy
        self.register_buffer("half_width", half_width.clone())
        dev = policy.theta.device
        self.log_std = nn.Parameter(torch.full((policy.m,), float(init_log_std), dtype=torch.float64, device=dev)
                                    if policy.m > 1 else torch.tensor(float(init_log_std), dtype=torch.float64, device=dev))

    def forward(self, state: torch.Tensor, time: torch.Tensor):
        # on the head's device whatever the Collector handed over (its dry run at construction
        # passes the environment's tensors as they are)
        dev = self.half_width.device
        state, time = state.to(dev), time.to(dev)
        shape = state.shape[:-1]
        t = torch.round(time.reshape(-1) * self.policy.horizon).long().reshape(1, -1)
        raw = self.policy.raw(self.policy.theta.unsqueeze(0), state.reshape(1, -1, state.shape[-1]),
                              t if self.policy.time_varying else None).reshape(*shape, self.policy.m)
        return raw / self.half_width, self.log_std.exp().expand_as(raw)


class Critic(nn.Module):
    """V(observation, t/T): an MLP on the problem's observation (the pendulum: cos α, sin α, ω/8) and t/T."""

    def __init__(self, hidden, observation_size: int = 3):
        super().__init__()
        sizes = [observation_size + 1, *hidden]
        layers = []
        for i, o in zip(sizes[:-1], sizes[1:]):
            layers += [nn.Linear(i, o, dtype=torch.float64), nn.Tanh()]
        layers.append(nn.Linear(sizes[-1], 1, dtype=torch.float64))
        self.net = nn.Sequential(*layers)

    def forward(self, observation, time):
        return self.net(torch.cat([observation, time], -1))


class PPOTrainer(Trainer):
    problems = ("pendulum", "mujoco")
    formulations = ("fh",)
    progress_keys = ("noiseless_cost", "noisy_cost", "grad_norm", "step_size", "steps_per_s")
    cpu_only = None        # networks and gradients on cfg.device, MuJoCo on the CPU

    def __init__(self, cfg: DictConfig, run_dir: str):
        super().__init__(cfg, run_dir)
        from torchrl.collectors import Collector
        from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
        from torchrl.objectives import ClipPPOLoss
        from torchrl.objectives.value import GAE

        a = cfg.algo
        self.problem = build_mujoco_problem(cfg.problem)
        T = self.problem.horizon
        self.frames_per_batch = frames_per_batch(a, T)
        if self.frames_per_batch % (a.num_envs * T) != 0:
            raise ConfigError(f"algo.frames_per_batch ({self.frames_per_batch}) must be a multiple of "
                              f"num_envs × horizon ({a.num_envs} × {T}): whole episodes per batch")
        self.minibatch = minibatch_size(a, self.frames_per_batch)
        if self.frames_per_batch % self.minibatch != 0:
            raise ConfigError(f"algo.frames_per_batch ({self.frames_per_batch}) must be a multiple of "
                              f"algo.minibatch ({self.minibatch})")
        self.policy = build_state_policy(cfg.policy, self.problem, generator(cfg.seed, "init"))
        p = self.problem
        if not (torch.isfinite(p.ctrl_low).all() and torch.isfinite(p.ctrl_high).all()):
            raise ConfigError("algo=ppo needs a bounded command (ctrlrange on every actuator, or problem.u_max)")
        self.env = MuJoCoEnv(p, num_envs=int(a.num_envs), vel_scale=float(cfg.policy.get("vel_scale", 8.0)))
        self.head = GaussianHead(self.policy, (p.ctrl_high - p.ctrl_low) / 2, a.init_log_std)
        lo, hi = ((p.ctrl_low.to(self.device), p.ctrl_high.to(self.device)) if p.m > 1
                  else (float(p.ctrl_low[0]), float(p.ctrl_high[0])))
        self.actor = ProbabilisticActor(
            TensorDictModule(self.head, in_keys=["state", "time"], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"], distribution_class=TanhNormal,
            distribution_kwargs={"low": lo, "high": hi}, return_log_prob=True, spec=self.env.action_spec)
        torch.manual_seed(derive_seed(cfg.seed, "critic"))
        self.critic = ValueOperator(Critic(list(a.critic_hidden), p.observation_size), in_keys=["observation", "time"])
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.advantage = GAE(gamma=float(a.gamma), lmbda=float(a.gae_lambda), value_network=self.critic,
                             average_gae=False)
        self.loss = ClipPPOLoss(self.actor, self.critic, clip_epsilon=float(a.clip),
                                entropy_bonus=a.entropy_coef > 0, entropy_coeff=float(a.entropy_coef),
                                critic_coeff=1.0, loss_critic_type="l2", normalize_advantage=True).to(self.device)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=float(a.lr))
        self.collector = Collector(self.env, self.actor, frames_per_batch=self.frames_per_batch,
                                   total_frames=-1, reset_at_each_iter=True,
                                   auto_register_policy_transforms=False, env_device="cpu",
                                   policy_device=self.device, storing_device=self.device)
        self._batches = iter(self.collector)
        self.reference = load_problem_reference(cfg.problem, self.problem)
        self.noiseless_cost = float(self.problem.noiseless_costs(self.policy.command_fn())[0])
        self.noisy_cost = float("nan")

    iterations_key = "algo.env_steps"

    @property
    def total_iterations(self) -> int:
        return math.ceil(int(self.cfg.algo.env_steps) / self.frames_per_batch)

    def parameters(self) -> list[torch.Tensor]:
        return list(self.loss.parameters())

    def named_parameters(self) -> list[tuple[str, torch.Tensor]]:
        return list(self.loss.named_parameters())

    def train_step(self, iteration: int) -> dict[str, float]:
        a = self.cfg.algo
        t0 = time.perf_counter()
        # the batch's actuator noise: a function of (seed, rank, iteration), drawn at the reset
        self.env.set_seed(derive_seed(self.cfg.seed, "rollout", self.rank, iteration))
        data = next(self._batches)
        steps = data.numel()
        self.samples += steps
        self.noisy_cost = distributed.all_reduce_mean_scalar(float(-data["next", "reward"].sum(-2).mean()))
        with torch.no_grad():
            self.advantage(data)
        flat = data.reshape(-1)
        gen = generator(self.cfg.seed, "critic", self.rank, iteration)
        norms = []
        for _ in range(int(a.epochs)):
            for idx in torch.randperm(flat.numel(), generator=gen, device="cpu").split(self.minibatch):
                losses = self.loss(flat[idx.to(flat.device)])      # drawn on the CPU generator
                total = losses["loss_objective"] + losses["loss_critic"]
                if "loss_entropy" in losses.keys():
                    total = total + losses["loss_entropy"]
                self.optim.zero_grad()
                total.backward()
                # data parallel: every rank steps with the mean of the ranks' minibatch gradients
                distributed.all_reduce_mean([p.grad for p in self.loss.parameters() if p.grad is not None])
                norms.append(float(torch.nn.utils.clip_grad_norm_(self.loss.parameters(), float(a.max_grad_norm))))
                self.optim.step()
        self.collector.update_policy_weights_()
        self.noiseless_cost = float(self.problem.noiseless_costs(self.policy.command_fn())[0])
        return {"noiseless_cost": self.noiseless_cost, "noisy_cost": self.noisy_cost,
                "grad_norm": sum(norms) / len(norms), "step_size": float(a.lr),
                "steps_per_s": steps / max(time.perf_counter() - t0, 1e-9),
                "policy_std": float(self.head.log_std.detach().exp().mean())}

    def final_metrics(self) -> dict[str, Any]:
        return pendulum_metrics(self.noiseless_cost, self.reference, self.samples * self.world_size,
                                noisy_cost=self.noisy_cost, policy=self.policy.describe())

    def state_dict(self) -> dict[str, Any]:
        return {"loss": self.loss.state_dict(), "optim": self.optim.state_dict(),
                "noiseless_cost": self.noiseless_cost, "noisy_cost": self.noisy_cost}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        self.collector.update_policy_weights_()
        self.noiseless_cost = float(state["noiseless_cost"])
        self.noisy_cost = float(state["noisy_cost"])

    def evaluate(self, eval_cfg: DictConfig, out_dir: str) -> dict[str, Any]:
        out = evaluate_state_policy(self.cfg, self.problem, self.policy, eval_cfg, out_dir, self.reference,
                                    title=f"ppo, {self.policy.describe()}, iteration {self.iteration}")
        out["policy_std"] = float(self.head.log_std.detach().exp().mean())
        return out
