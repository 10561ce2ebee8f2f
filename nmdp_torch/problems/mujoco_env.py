"""Any MuJoCo NMDP as a batched torchrl ``EnvBase`` (PPO, or any torchrl user).

Same world as :class:`~nmdp_torch.problems.mujoco_nmdp.MuJoCoNMDP` (it steps through the same
batched MuJoCo call): ``num_envs`` copies in one env of batch size [num_envs], float64.

* action ``"action"`` (num_envs, m): the command, clipped to the command bounds;
* the env adds the actuator noise ε ~ N(0, σ²/dt): at reset it draws the whole (T, num_envs, m)
  block from its own generator (``set_seed``), as :meth:`MuJoCoNMDP.sample_noise` does, so the
  same seed gives the same noise as the batched rollout engine; the applied input is
  ``problem.apply(command + ε)`` (never clipped);
* reward (num_envs, 1) = −dt·cost(q_t, v_t, u_t), and −terminal_cost(q_T, v_T) added on the last step;
* observations: ``"observation"`` (the policies' observation of the model), ``"state"``
  (qpos, qvel), ``"time"`` t/T;
* episodes end after exactly T steps with ``terminated`` (time is part of the finite-horizon state).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.data.tensor_specs import Categorical
from torchrl.envs import EnvBase

from .mujoco_nmdp import MuJoCoNMDP

D = torch.float64


class MuJoCoEnv(EnvBase):
    def __init__(self, problem: MuJoCoNMDP, num_envs: int = 1, seed: int | None = None,
                 vel_scale: float = 8.0):
        super().__init__(device="cpu", batch_size=torch.Size([num_envs]))
        self.problem = problem
        self.num_envs = int(num_envs)
        self.vel_scale = float(vel_scale)
        self.rng = torch.Generator()
        self.rng.manual_seed(0 if seed is None else int(seed))
        B, T, p = self.batch_size, problem.horizon, problem
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*B, p.observation_size), dtype=D),
            state=Unbounded(shape=(*B, p.n), dtype=D),
            time=Bounded(low=0.0, high=1.0, shape=(*B, 1), dtype=D),
            shape=B)
        lo = torch.where(torch.isfinite(p.ctrl_low), p.ctrl_low, torch.full_like(p.ctrl_low, -1e6))
        hi = torch.where(torch.isfinite(p.ctrl_high), p.ctrl_high, torch.full_like(p.ctrl_high, 1e6))
        self.action_spec = Bounded(low=lo.expand(*B, p.m).clone(), high=hi.expand(*B, p.m).clone(),
                                   shape=(*B, p.m), dtype=D)
        self._lo, self._hi = lo, hi
        self.reward_spec = Unbounded(shape=(*B, 1), dtype=D)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*B, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(*B, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(*B, 1), dtype=torch.bool),
            shape=B)
        self._qpos = p.init_qpos.expand(self.num_envs, p.nq).clone()
        self._qvel = p.init_qvel.expand(self.num_envs, p.nv).clone()
        self._t = torch.zeros(self.num_envs, dtype=torch.long)
        self._noise = torch.zeros(self.num_envs, T, p.m, dtype=D)

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(0 if seed is None else int(seed))

    def _observation(self) -> dict:
        state = torch.cat([self._qpos, self._qvel], -1)
        return {"observation": self.problem.observation(state, self.vel_scale), "state": state,
                "time": (self._t.to(D) / self.problem.horizon).unsqueeze(-1)}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs)
        idx = torch.arange(self.num_envs) if mask is None or bool(mask.all()) else mask.nonzero().squeeze(-1)
        p = self.problem
        self._qpos[idx] = p.init_qpos
        self._qvel[idx] = p.init_qvel
        self._t[idx] = 0
        # (T, n, m) time-major, like MuJoCoNMDP.sample_noise, so full resets match the engine
        self._noise[idx] = (torch.randn((p.horizon, idx.numel(), p.m), generator=self.rng, dtype=D)
                            * p.noise_std).transpose(0, 1)
        false = torch.zeros(self.num_envs, 1, dtype=torch.bool)
        return TensorDict({**self._observation(), "done": false, "terminated": false.clone(),
                           "truncated": false.clone()}, batch_size=self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        p = self.problem
        # MuJoCo's side of the boundary: the action in float64 on the CPU, whichever device sampled it
        command = tensordict.get("action").reshape(self.num_envs, p.m).to("cpu", D)
        command = torch.maximum(torch.minimum(command, self._hi), self._lo)
        t = self._t.clamp_max(p.horizon - 1)
        applied = p.apply(command + self._noise[torch.arange(self.num_envs), t])
        cost = p.dt * p.cost_fn(self._qpos, self._qvel, applied)
        self._qpos, self._qvel = p.step(self._qpos, self._qvel, applied)
        self._t = self._t + 1
        end = (self._t >= p.horizon).unsqueeze(-1)
        if p.terminal_fn is not None:
            cost = cost + torch.where(end.squeeze(-1), p.terminal_fn(self._qpos, self._qvel), torch.zeros_like(cost))
        return TensorDict({**self._observation(), "reward": -cost.unsqueeze(-1), "done": end.clone(),
                           "terminated": end, "truncated": torch.zeros_like(end)},
                          batch_size=self.batch_size)
