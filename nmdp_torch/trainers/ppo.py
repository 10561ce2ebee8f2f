"""PPO on the pendulum: torchrl's ``ClipPPOLoss`` with a ``Collector`` over :class:`PendulumEnv`.

The peer a user would pick instead of NMDP-REINFORCE, on the same world and cost
(reward = −ℓ_t per step) and, by default, the same number of environment steps as the default
``algo=nmdp_reinforce`` run. The actor is the *same* policy class and the same random initial
θ as the finite-horizon trainers (``policy=rbf|pendulum_mlp``): its command u_c = u_max
tanh(raw_θ(x, t)/u_max) is the median of PPO's TanhNormal(loc = raw_θ/u_max, σ) on
[−u_max, u_max]; σ is learned. The reported ``noiseless_cost`` is that command's noiseless rollout.

One iteration = one Collector batch (num_envs whole episodes), GAE advantages (γ = 1: the
finite-horizon sum, time t/T in the critic's input), ``epochs`` passes of shuffled minibatches.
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
from ..exact.pendulum_dp import load_reference
from ..policies.rbf import build_pendulum_policy
from ..problems.pendulum import PendulumProblem
from ..problems.pendulum_env import PendulumEnv
from ..seeding import derive_seed, generator
from .base import Trainer
from .finite_horizon import pendulum_metrics


class GaussianHead(nn.Module):
    """(state, time) -> (loc, scale) of PPO's pre-tanh Gaussian: loc = raw_θ(x, t)/u_max."""

    def __init__(self, policy, init_log_std: float):
        super().__init__()
        self.policy = policy
        self.log_std = nn.Parameter(torch.tensor(float(init_log_std), dtype=torch.float64))

    def forward(self, state: torch.Tensor, time: torch.Tensor):
        shape = state.shape[:-1]
        t = torch.round(time.reshape(-1) * self.policy.horizon).long().reshape(1, -1)
        raw = self.policy.raw(self.policy.theta.unsqueeze(0), state[..., 0].reshape(1, -1),
                              state[..., 1].reshape(1, -1), t).reshape(*shape, 1)
        return raw / self.policy.u_max, self.log_std.exp().expand_as(raw)


class Critic(nn.Module):
    """V(observation, t/T): an MLP on (cos α, sin α, ω/8, t/T)."""

    def __init__(self, hidden):
        super().__init__()
        sizes = [4, *hidden]
        layers = []
        for i, o in zip(sizes[:-1], sizes[1:]):
            layers += [nn.Linear(i, o, dtype=torch.float64), nn.Tanh()]
        layers.append(nn.Linear(sizes[-1], 1, dtype=torch.float64))
        self.net = nn.Sequential(*layers)

    def forward(self, observation, time):
        return self.net(torch.cat([observation, time], -1))


class PPOTrainer(Trainer):
    problems = ("pendulum",)
    formulations = ("fh",)
    progress_keys = ("noiseless_cost", "noisy_cost", "grad_norm", "step_size", "steps_per_s")

    def __init__(self, cfg: DictConfig, run_dir: str):
        super().__init__(cfg, run_dir)
        from torchrl.collectors import Collector
        from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
        from torchrl.objectives import ClipPPOLoss
        from torchrl.objectives.value import GAE

        a = cfg.algo
        self.problem = PendulumProblem.from_config(cfg.problem)
        T = self.problem.horizon
        if a.frames_per_batch % (a.num_envs * T) != 0:
            raise ConfigError(f"algo.frames_per_batch ({a.frames_per_batch}) must be a multiple of "
                              f"num_envs × horizon ({a.num_envs} × {T}): whole episodes per batch")
        if a.frames_per_batch % a.minibatch != 0:
            raise ConfigError("algo.frames_per_batch must be a multiple of algo.minibatch")
        self.policy = build_pendulum_policy(cfg.policy, self.problem, generator(cfg.seed, "init"))
        self.env = PendulumEnv(self.problem, num_envs=int(a.num_envs))
        self.head = GaussianHead(self.policy, a.init_log_std)
        u = self.problem.u_max
        self.actor = ProbabilisticActor(
            TensorDictModule(self.head, in_keys=["state", "time"], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"], distribution_class=TanhNormal,
            distribution_kwargs={"low": -u, "high": u}, return_log_prob=True, spec=self.env.action_spec)
        torch.manual_seed(derive_seed(cfg.seed, "critic"))
        self.critic = ValueOperator(Critic(list(a.critic_hidden)), in_keys=["observation", "time"])
        self.advantage = GAE(gamma=float(a.gamma), lmbda=float(a.gae_lambda), value_network=self.critic,
                             average_gae=False)
        self.loss = ClipPPOLoss(self.actor, self.critic, clip_epsilon=float(a.clip),
                                entropy_bonus=a.entropy_coef > 0, entropy_coeff=float(a.entropy_coef),
                                critic_coeff=1.0, loss_critic_type="l2", normalize_advantage=True)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=float(a.lr))
        self.collector = Collector(self.env, self.actor, frames_per_batch=int(a.frames_per_batch),
                                   total_frames=-1, reset_at_each_iter=True,
                                   auto_register_policy_transforms=False)
        self._batches = iter(self.collector)
        self.reference = load_reference(self.problem)
        self.noiseless_cost = float(self.problem.noiseless_costs(self.policy.command_fn())[0])
        self.noisy_cost = float("nan")

    iterations_key = "algo.env_steps"

    @property
    def total_iterations(self) -> int:
        a = self.cfg.algo
        return math.ceil(int(a.env_steps) / int(a.frames_per_batch))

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
            for idx in torch.randperm(flat.numel(), generator=gen).split(int(a.minibatch)):
                losses = self.loss(flat[idx])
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
                "policy_std": float(self.head.log_std.detach().exp())}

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
        from ..problems.pendulum_viz import evaluate_pendulum
        field = None
        if not self.policy.time_varying:
            field = lambda a, w: self.policy.command(a, w, 0).detach()
        out = evaluate_pendulum(self.problem, self.policy.command_fn(), eval_cfg, out_dir,
                                reference=self.reference, field_fn=field,
                                title=f"ppo, {self.policy.describe()}, iteration {self.iteration}")
        out["policy_std"] = float(self.head.log_std.detach().exp())
        return out
