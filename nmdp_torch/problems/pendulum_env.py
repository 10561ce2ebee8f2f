"""The pendulum swing-up as a batched torchrl ``EnvBase`` (for PPO and any torchrl user).

Same world as :class:`~nmdp_torch.problems.pendulum.PendulumProblem` (it steps through the same
:class:`~nmdp_torch.problems.pendulum.PendulumSim`): ``num_envs`` pendulums in one env of
batch size [num_envs], float64.

* action ``"action"`` (num_envs, 1): the command u_c, clipped to [−u_max, u_max];
* the env adds the actuator noise ε ~ N(0, σ²/dt): at reset it draws the whole (T, num_envs)
  block from its own generator (``set_seed``), exactly as
  :meth:`PendulumProblem.sample_noise` does, so the same seed gives the same noise as the
  batched rollout engine;
* reward (num_envs, 1) = −ℓ_t = −dt [(1 + cos α_t) + c u_t²], u_t the applied torque;
* observations: ``"observation"`` (cos α, sin α, ω/8), ``"state"`` (α, ω), ``"time"`` t/T;
* episodes end after exactly T steps with ``terminated`` (and ``done``): time is part of the
  finite-horizon state and no cost comes after T, so value estimates must not bootstrap there.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.data.tensor_specs import Categorical
from torchrl.envs import EnvBase

from .pendulum import PendulumProblem, features

D = torch.float64


class PendulumEnv(EnvBase):
    def __init__(self, problem: PendulumProblem | None = None, num_envs: int = 1, seed: int | None = None):
        super().__init__(device="cpu", batch_size=torch.Size([num_envs]))
        self.problem = problem or PendulumProblem()
        self.num_envs = int(num_envs)
        self.rng = torch.Generator()
        self.rng.manual_seed(0 if seed is None else int(seed))
        B, T = self.batch_size, self.problem.horizon
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*B, 3), dtype=D),
            state=Unbounded(shape=(*B, 2), dtype=D),
            time=Bounded(low=0.0, high=1.0, shape=(*B, 1), dtype=D),
            shape=B)
        u = self.problem.u_max
        self.action_spec = Bounded(low=-u, high=u, shape=(*B, 1), dtype=D)
        self.reward_spec = Unbounded(shape=(*B, 1), dtype=D)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*B, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(*B, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(*B, 1), dtype=torch.bool),
            shape=B)
        self._alpha = torch.zeros(self.num_envs, dtype=D)
        self._omega = torch.zeros(self.num_envs, dtype=D)
        self._t = torch.zeros(self.num_envs, dtype=torch.long)
        self._noise = torch.zeros(self.num_envs, T, dtype=D)

    # ------------------------------------------------------------------ torchrl hooks
    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(0 if seed is None else int(seed))

    def _observation(self) -> dict:
        return {"observation": features(self._alpha, self._omega),
                "state": torch.stack([self._alpha, self._omega], -1),
                "time": (self._t.to(D) / self.problem.horizon).unsqueeze(-1)}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs)
        if mask is None or bool(mask.all()):
            idx = torch.arange(self.num_envs)
        else:
            idx = mask.nonzero().squeeze(-1)
        p = self.problem
        self._alpha[idx] = p.alpha0
        self._omega[idx] = p.omega0
        self._t[idx] = 0
        # (T, n) time-major, like PendulumProblem.sample_noise, so full resets match the engine
        self._noise[idx] = (torch.randn((p.horizon, idx.numel()), generator=self.rng, dtype=D)
                            * p.noise_std).T
        false = torch.zeros(self.num_envs, 1, dtype=torch.bool)
        return TensorDict({**self._observation(), "done": false, "terminated": false.clone(),
                           "truncated": false.clone()}, batch_size=self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        p = self.problem
        command = tensordict.get("action").reshape(self.num_envs).to(D).clamp(-p.u_max, p.u_max)
        t = self._t.clamp_max(p.horizon - 1)
        torque = command + self._noise[torch.arange(self.num_envs), t]
        cost = p.dt * ((1 + torch.cos(self._alpha)) + p.control_cost * torque ** 2)
        self._alpha, self._omega = p.sim.step(self._alpha, self._omega, torque)
        self._t = self._t + 1
        end = (self._t >= p.horizon).unsqueeze(-1)
        return TensorDict({**self._observation(), "reward": -cost.unsqueeze(-1), "done": end.clone(),
                           "terminated": end, "truncated": torch.zeros_like(end)},
                          batch_size=self.batch_size)
