"""Deterministic controllers u_c = f_θ(x, t) on the state x = (qpos, qvel) of a MuJoCo NMDP
(docs/MATH.md §3), the interface of the finite-horizon trainers and of PPO.

Like the pendulum policies (:mod:`nmdp_torch.policies.rbf`), all parameters live in one flat
``theta`` (P,) and ``command(state, t, theta=Θ)`` with Θ (M, P) runs M policies on M batches of
states, so that per-rollout scores are one backward pass and a line search is one batched rollout.

* :class:`StateMLP` (``policy=mujoco_mlp``, the default of ``problem=mujoco``): an MLP on the
  observation the problem builds from the model (hinge angles as cos/sin, slides raw,
  velocities / vel_scale), optionally with t/T as an input (time-varying), m outputs squashed
  into the command bounds (:meth:`MuJoCoNMDP.squash`);
* :class:`PendulumStatePolicy`: the pendulum policies (``policy=rbf|pendulum_mlp``, laid over
  (α, ω)) on the state of any model with one joint (nq = nv = 1) and one actuator.

Devices: θ (and candidate θ's built from it) live on the policy's device (``policy.to(device)``);
states and times come from the simulator on the CPU. :meth:`StatePolicy.raw` is the one
boundary: it moves the states to θ's device, runs the network there and returns its output on
the states' device, so the squash, the log-densities and the costs stay with the rollouts
while autograd carries the gradient back to θ on its device.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..errors import ConfigError

D = torch.float64


class StatePolicy(nn.Module):
    """Base: ``raw(theta (M, P), state (M, N, n), t (M, N) or None) -> (M, N, m)``, then ``squash``."""

    time_varying = False          # the command depends on t
    per_step_blocks = False       # θ has one block of weights per time step (PI² reference form)

    def __init__(self, problem):
        super().__init__()
        self.problem = problem
        self.horizon = int(problem.horizon)
        self.m = int(problem.m)

    @property
    def num_params(self) -> int:
        return self.theta.numel()

    def raw(self, theta, state, t):
        """The network's raw output (M, N, m) on the device of ``state``, computed on θ's device."""
        dev = theta.device
        out = self.network(theta, state.to(dev), None if t is None else t.to(dev))
        return out.to(state.device)

    def network(self, theta, state, t):
        """(M, P), (M, N, n), (M, N) or None -> (M, N, m), all on θ's device."""
        raise NotImplementedError

    def squash(self, raw: torch.Tensor) -> torch.Tensor:
        return self.problem.squash(raw)

    def command(self, state: torch.Tensor, t=0, theta: torch.Tensor | None = None) -> torch.Tensor:
        """u_c (..., m) for states (..., n); ``t`` an int or a tensor of the batch shape.
        ``theta`` (M, P): M policies, row m of the states (M, ...) evaluated with θ_m."""
        shape = state.shape[:-1]
        tt = torch.as_tensor(t, dtype=torch.long, device=state.device).expand(shape) if self.time_varying else None
        if theta is None:
            theta, M = self.theta.unsqueeze(0), 1
        else:
            M = theta.shape[0]
        out = self.raw(theta, state.reshape(M, -1, state.shape[-1]),
                       tt.reshape(M, -1) if tt is not None else None)
        return self.squash(out).reshape(*shape, self.m)

    def command_fn(self, theta: torch.Tensor | None = None):
        """The (state (k, n), t) -> u_c (k, m) callable of the rollout engine (θ fixed)."""
        if theta is None:
            theta = self.theta.detach().unsqueeze(0)
            return lambda s, t: self.command(s.unsqueeze(0), t, theta=theta)[0]
        theta = theta.detach()
        return lambda s, t: self.command(s, t, theta=theta)

    def command_jacobian(self, state: torch.Tensor, t) -> torch.Tensor:
        """∂u_c/∂θ (..., m, P) at every (x, t) (PI²'s reference form): one vmap'd jacrev."""
        from torch.func import jacrev, vmap
        shape = state.shape[:-1]
        s = state.reshape(-1, state.shape[-1])
        tt = torch.as_tensor(t, dtype=torch.long, device=state.device).expand(shape).reshape(-1)
        theta = self.theta.detach()

        def one(th, x, ti):
            return self.command(x.reshape(1, 1, -1), ti.reshape(1, 1), theta=th.unsqueeze(0)).reshape(self.m)

        J = vmap(jacrev(one), in_dims=(None, 0, 0), chunk_size=4096)(theta, s, tt)
        return J.reshape(*shape, self.m, theta.numel()).to(state.device)

    def describe(self) -> str:
        return type(self).__name__


class StateMLP(StatePolicy):
    """u_c = squash(MLP(obs(x) [, t/T])), all layers in one flat θ (PyTorch's default init)."""

    _ACTIVATIONS = {"tanh": torch.tanh, "relu": torch.relu, "elu": nn.functional.elu,
                    "silu": nn.functional.silu}

    def __init__(self, problem, hidden=(32, 32), activation: str = "tanh", vel_scale: float = 8.0,
                 time_varying: bool = False):
        super().__init__(problem)
        if activation not in self._ACTIVATIONS:
            raise ConfigError(f"policy.activation={activation!r} (known: {', '.join(self._ACTIVATIONS)})")
        if not vel_scale > 0:
            raise ConfigError(f"policy.vel_scale must be positive, got {vel_scale}")
        self.time_varying = bool(time_varying)
        self.vel_scale = float(vel_scale)
        sizes = [problem.observation_size + int(self.time_varying), *[int(h) for h in hidden], self.m]
        self.shapes = [(sizes[i + 1], sizes[i]) for i in range(len(sizes) - 1)]
        self.theta = nn.Parameter(torch.zeros(sum(o * i + o for o, i in self.shapes), dtype=D, device="cpu"))
        self.activation = self._ACTIVATIONS[activation]

    def init_(self, generator: torch.Generator) -> None:
        """Uniform ±1/√fan_in (PyTorch's Linear default), drawn from ``generator`` on the CPU (the
        same θ whatever the policy's device)."""
        parts = [(torch.rand(o * i + o, generator=generator, dtype=D, device="cpu") * 2 - 1) / math.sqrt(i)
                 for o, i in self.shapes]
        with torch.no_grad():
            self.theta.copy_(torch.cat(parts))

    def features(self, state, t):
        h = self.problem.observation(state, self.vel_scale)
        if self.time_varying:
            h = torch.cat([h, (t.to(D) / self.horizon).unsqueeze(-1)], -1)
        return h

    def network(self, theta, state, t):
        M = theta.shape[0]
        h = self.features(state, t)                                  # (M, N, d)
        offset = 0
        for layer, (o, i) in enumerate(self.shapes):
            W = theta[:, offset:offset + o * i].view(M, o, i)
            b = theta[:, offset + o * i:offset + o * i + o].view(M, 1, o)
            offset += o * i + o
            h = torch.matmul(h, W.transpose(1, 2)) + b
            if layer < len(self.shapes) - 1:
                h = self.activation(h)
        return h

    def describe(self) -> str:
        kind = ", time input" if self.time_varying else ""
        return f"MLP {[o for o, _ in self.shapes[:-1]]}{kind}, {self.num_params} parameters"


class PendulumStatePolicy(StatePolicy):
    """A pendulum policy (:class:`~nmdp_torch.policies.rbf.PendulumPolicy`, on (α, ω)) on the
    state (qpos, qvel) of a one-joint, one-actuator model; shares the inner policy's θ."""

    def __init__(self, problem, inner):
        super().__init__(problem)
        self.inner = inner
        self.theta = inner.theta
        self.time_varying = inner.time_varying
        self.per_step_blocks = inner.time_varying      # the RBF's time-varying θ is one block per t

    def network(self, theta, state, t):
        return self.inner.raw(theta, state[..., 0], state[..., 1], t).unsqueeze(-1)

    def squash(self, raw):
        return self.inner.squash(raw)

    def basis_jacobian(self, state, t):
        """The RBF's restricted ∂u_c/∂θ (..., B) (the old pendulum path of PI²'s reference form),
        computed on θ's device and returned on the states'."""
        dev = self.theta.device
        s = state.to(dev)
        tt = t.to(dev) if isinstance(t, torch.Tensor) else t
        return self.inner.command_jacobian(s[..., 0], s[..., 1], tt).to(state.device)

    def command_alpha_omega(self, alpha, omega, t=0):
        return self.inner.command(alpha, omega, t)

    def describe(self) -> str:
        return self.inner.describe()


def build_state_policy(cfg, problem, generator: torch.Generator) -> StatePolicy:
    """The policy of ``conf/policy/{mujoco_mlp,rbf,pendulum_mlp}.yaml`` for a MuJoCo NMDP."""
    name = cfg.name
    act = str(getattr(cfg.get("activation", "tanh"), "value", cfg.get("activation", "tanh")))
    if name == "mujoco_mlp":
        policy = StateMLP(problem, hidden=list(cfg.hidden), activation=act, vel_scale=float(cfg.vel_scale),
                          time_varying=bool(cfg.time_varying))
        policy.init_(generator)
        return policy
    if name in ("rbf", "pendulum_mlp"):
        lo, hi = problem.ctrl_low, problem.ctrl_high
        if problem.nq != 1 or problem.nv != 1 or problem.m != 1:
            raise ConfigError(f"policy={name} is laid over a 2-D state (α, ω): this model has nq={problem.nq}, "
                              f"nv={problem.nv}, {problem.m} actuators (use policy=mujoco_mlp)")
        if not (torch.isfinite(hi).all() and float(lo[0]) == -float(hi[0])):
            raise ConfigError(f"policy={name} needs a symmetric finite command bound (ctrlrange or problem.u_max)")
        from types import SimpleNamespace

        from .rbf import build_pendulum_policy
        inner = build_pendulum_policy(cfg, SimpleNamespace(u_max=float(hi[0]), horizon=problem.horizon), generator)
        return PendulumStatePolicy(problem, inner)
    raise ConfigError(f"policy={name} does not apply to a MuJoCo problem (mujoco_mlp, rbf, pendulum_mlp)")
