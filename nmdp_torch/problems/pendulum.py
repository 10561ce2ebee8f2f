"""The MuJoCo pendulum swing-up (paper §5.1; MATH.md §3) and its batched rollout engine.

The world (``problem=pendulum``; the benchmark defaults, see docs/pendulum.md):

* state x = (α, ω): α = 0 hangs down, α = π is upright; dt = 0.05, MuJoCo's (semi-implicit)
  Euler integrator, so one step is exactly  ω' = ω + dt (−g sin α + u)/I,  α' = α + dt ω'
  with I = m l² = 1 and g = m g l = 9.81 (see :func:`euler_step`);
* applied torque u = u_c + ε, u_c = f_θ(x, t) the policy's deterministic command
  (|u_c| ≤ u_max = 5, bounded by the policy), ε ~ N(0, σ²/dt), σ = 0.5;
* T = 100 steps from rest hanging down; cost S(X) = Σ_{t<T} dt [(1 + cos α_t) + 0.01 u_t²]
  with u_t the applied torque, recovered from (x_t, x_{t+1}) by inverse dynamics, so S is a
  function of the state trajectory alone and Π_θ(x'|x) = N(ε(x, x'); 0, σ²/dt)·|∂ε/∂ω'| is exact.

Reusable pieces (the pendulum LMDP, problems/pendulum_lmdp.py, builds on them):

* :func:`load_model` — the MjModel shipped in ``nmdp_torch/assets/pendulum.xml``;
* :class:`PendulumSim` — *one batched MuJoCo step from arbitrary states with arbitrary
  torques* (:meth:`PendulumSim.step`), open-loop batched rollouts, inverse dynamics;
* :func:`wrap_angle`, :func:`features` — the (α, ω) featurisation shared by the policies;
* :class:`PendulumProblem` — noise model, cost, log-density, and the closed-loop rollout
  engine (:meth:`PendulumProblem.rollout`): k rollouts step together through one
  ``mujoco.rollout`` call per time step while the policy is evaluated on torch for all k.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from typing import Callable, Optional

import mujoco
import mujoco.rollout
import numpy as np
import torch

from ..errors import ConfigError

#: the command function the rollout engine calls: (α (k,), ω (k,), t) -> u_c (k,)
CommandFn = Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor]

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
_CTRL = mujoco.mjtState.mjSTATE_CTRL.value


def asset_path(name: str) -> str:
    """Path of a file shipped in ``nmdp_torch/assets``."""
    return str(resources.files("nmdp_torch") / "assets" / name)


def load_model(dt: float = 0.05) -> mujoco.MjModel:
    """The pendulum MjModel (``assets/pendulum.xml``) with timestep ``dt``."""
    if not dt > 0:
        raise ConfigError(f"problem.dt must be positive, got {dt}")
    model = mujoco.MjModel.from_xml_path(asset_path("pendulum.xml"))
    model.opt.timestep = float(dt)
    return model


def wrap_angle(alpha: torch.Tensor) -> torch.Tensor:
    """α wrapped to [−π, π) (α = 0 hanging down, ±π upright)."""
    return torch.remainder(alpha + math.pi, 2 * math.pi) - math.pi


def features(alpha: torch.Tensor, omega: torch.Tensor, omega_scale: float = 8.0) -> torch.Tensor:
    """(cos α, sin α, ω / omega_scale), shape (..., 3): a smooth periodic state embedding."""
    return torch.stack([torch.cos(alpha), torch.sin(alpha), omega / omega_scale], -1)


def euler_step(alpha, omega, torque, dt: float, inertia: float = 1.0, mgl: float = 9.81):
    """The analytic semi-implicit Euler step MuJoCo performs (torch or numpy, differentiable):
    ω' = ω + dt (u − m g l sin α)/I, then α' = α + dt ω'."""
    sin = torch.sin if isinstance(alpha, torch.Tensor) else np.sin
    omega_next = omega + dt * (torque - mgl * sin(alpha)) / inertia
    return alpha + dt * omega_next, omega_next


class PendulumSim:
    """Batched MuJoCo stepping of the pendulum model (no policy, no noise, no cost).

    ``nthread`` = 0 steps on the calling thread (best for the small batches of training on a
    shared machine); > 0 uses MuJoCo's rollout thread pool.
    """

    def __init__(self, dt: float = 0.05, nthread: int = 0):
        self.model = load_model(dt)
        self.dt = float(dt)
        self.nthread = int(nthread)
        self._pool = mujoco.rollout.Rollout(nthread=self.nthread)
        self._data = [mujoco.MjData(self.model) for _ in range(max(1, self.nthread))]
        self.nstate = mujoco.mj_stateSize(self.model, _FULL)
        # mjSTATE_FULLPHYSICS is laid out as [time, qpos, qvel, ...]
        self.iq, self.iv = 1, 1 + self.model.nq
        self._models: dict[int, list] = {}
        self._sensors: dict[tuple, np.ndarray] = {}
        self.inertia, self.mgl = self._constants()

    def _constants(self) -> tuple[float, float]:
        """(I, m g l) read off the model: the joint-space inertia and the gravity torque at α = π/2."""
        d = mujoco.MjData(self.model)
        d.qpos[0] = math.pi / 2
        mujoco.mj_forward(self.model, d)
        M = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, d, M)
        return float(M[0, 0]), float(d.qfrc_bias[0])

    def _no_sensors(self, n: int, nstep: int) -> np.ndarray:
        key = (n, nstep)
        if key not in self._sensors:
            self._sensors[key] = np.empty((n, nstep, 0))
        return self._sensors[key]

    def models(self, n: int) -> list:
        if n not in self._models:
            self._models[n] = [self.model] * n
        return self._models[n]

    def new_state(self, n: int) -> np.ndarray:
        """A zeroed (n, nstate) MuJoCo state array (time, α, ω)."""
        return np.zeros((n, self.nstate))

    def step_inplace(self, state: np.ndarray, torque: np.ndarray, out: np.ndarray) -> None:
        """The raw fast path: ``state`` (n, nstate), ``torque`` (n, 1, 1) → ``out`` (n, 1, nstate)."""
        n = state.shape[0]
        self._pool.rollout(self.models(n), self._data, state, torque, skip_checks=True, nstep=1,
                           control_spec=_CTRL, initial_warmstart=None, state=out,
                           sensordata=self._no_sensors(n, 1), chunk_size=None)

    def step(self, alpha, omega, torque):
        """One MuJoCo step from a batch of states under a batch of torques.

        ``alpha``, ``omega``, ``torque``: arrays (torch or numpy) of one broadcastable shape,
        any number of states; returns (α', ω') of that shape as float64 torch tensors.
        This is the primitive the pendulum LMDP draws candidate next states with.
        """
        a, w, u = (torch.as_tensor(v, dtype=torch.float64) for v in (alpha, omega, torque))
        a, w, u = torch.broadcast_tensors(a, w, u)
        shape = a.shape
        n = a.numel()
        state = self.new_state(n)
        state[:, self.iq] = a.reshape(-1).numpy()
        state[:, self.iv] = w.reshape(-1).numpy()
        ctrl = np.ascontiguousarray(u.reshape(n, 1, 1).numpy())
        out = np.empty((n, 1, self.nstate))
        self.step_inplace(state, ctrl, out)
        return (torch.from_numpy(out[:, 0, self.iq].copy()).reshape(shape),
                torch.from_numpy(out[:, 0, self.iv].copy()).reshape(shape))

    def open_loop(self, alpha0, omega0, torques: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Open-loop rollouts in a single ``mujoco.rollout`` call (all T steps in C).

        ``torques`` (n, T); returns α, ω of shape (n, T+1) including the initial state.
        Used by the throughput baseline and to check the DP reference's controls.
        """
        u = torch.as_tensor(torques, dtype=torch.float64)
        n, T = u.shape
        state = self.new_state(n)
        state[:, self.iq] = torch.as_tensor(alpha0, dtype=torch.float64).expand(n).numpy()
        state[:, self.iv] = torch.as_tensor(omega0, dtype=torch.float64).expand(n).numpy()
        out = np.empty((n, T, self.nstate))
        self._pool.rollout(self.models(n), self._data, state,
                           np.ascontiguousarray(u.reshape(n, T, 1).numpy()), skip_checks=True,
                           nstep=T, control_spec=_CTRL, initial_warmstart=None, state=out,
                           sensordata=np.empty((n, T, 0)), chunk_size=None)
        alpha = torch.cat([torch.from_numpy(state[:, self.iq:self.iq + 1]),
                           torch.from_numpy(out[:, :, self.iq])], 1)
        omega = torch.cat([torch.from_numpy(state[:, self.iv:self.iv + 1]),
                           torch.from_numpy(out[:, :, self.iv])], 1)
        return alpha, omega

    def inverse_dynamics(self, alpha: torch.Tensor, omega: torch.Tensor,
                         omega_next: torch.Tensor) -> torch.Tensor:
        """The torque that took (α, ω) to velocity ω' in one step: u = I (ω' − ω)/dt + m g l sin α.

        Exact inverse of the Euler step (the position update carries no extra information).
        """
        return self.inertia * (omega_next - omega) / self.dt + self.mgl * torch.sin(alpha)

    def close(self) -> None:
        self._pool.close()


@dataclass
class Trajectory:
    """k rollouts of T steps. Tensors are float64 on the CPU."""
    alpha: torch.Tensor                    # (k, T+1)
    omega: torch.Tensor                    # (k, T+1)
    command: torch.Tensor                  # (k, T)  u_c = f_θ(x_t, t), the deterministic command
    torque: torch.Tensor                   # (k, T)  applied torque u_t
    noise: torch.Tensor                    # (k, T)  actuator noise ε_t drawn by the system
    action_noise: Optional[torch.Tensor] = None  # (k, T) a stochastic policy's own noise (REINFORCE)

    @property
    def k(self) -> int:
        return self.alpha.shape[0]

    @property
    def horizon(self) -> int:
        return self.alpha.shape[1] - 1

    @property
    def action(self) -> torch.Tensor:
        """The stochastic policy's action a_t = u_c + its own noise (= u_c for a deterministic policy)."""
        return self.command if self.action_noise is None else self.command + self.action_noise


class PendulumProblem:
    """The swing-up task: simulator + noise model + cost + rollouts with the policy in the loop."""

    name = "pendulum"

    def __init__(self, dt: float = 0.05, horizon: int = 100, sigma: float = 0.5,
                 u_max: float = 5.0, control_cost: float = 0.01, alpha0: float = 0.0,
                 omega0: float = 0.0, nthread: int = 0):
        if horizon < 1:
            raise ConfigError(f"problem.horizon must be >= 1, got {horizon}")
        if sigma < 0:
            raise ConfigError(f"problem.sigma must be >= 0, got {sigma}")
        if not u_max > 0:
            raise ConfigError(f"problem.u_max must be positive, got {u_max}")
        if control_cost < 0:
            raise ConfigError(f"problem.control_cost must be >= 0, got {control_cost}")
        self.sim = PendulumSim(dt, nthread)
        self.dt, self.horizon, self.sigma = float(dt), int(horizon), float(sigma)
        self.u_max, self.control_cost = float(u_max), float(control_cost)
        self.alpha0, self.omega0 = float(alpha0), float(omega0)

    @classmethod
    def from_config(cls, cfg) -> "PendulumProblem":
        """From a ``conf/problem/pendulum.yaml`` node."""
        return cls(dt=cfg.dt, horizon=cfg.horizon, sigma=cfg.sigma, u_max=cfg.u_max,
                   control_cost=cfg.control_cost, alpha0=cfg.alpha0, omega0=cfg.omega0,
                   nthread=cfg.nthread)

    def settings(self) -> dict:
        """What the optimum depends on (the DP reference cache is keyed on this)."""
        return {"dt": self.dt, "horizon": self.horizon, "u_max": self.u_max,
                "control_cost": self.control_cost, "alpha0": self.alpha0, "omega0": self.omega0}

    # ------------------------------------------------------------------ noise
    @property
    def noise_std(self) -> float:
        """Standard deviation of the torque noise ε: σ/√dt (velocity noise σ√dt per step)."""
        return self.sigma / math.sqrt(self.dt)

    def sample_noise(self, generator: torch.Generator, k: int, std: float | None = None) -> torch.Tensor:
        """(k, T) Gaussian torque noise, drawn time-major (one row of k per step) so that the
        torchrl environment, which draws the same (T, k) block at reset, sees the same numbers."""
        std = self.noise_std if std is None else std
        return (torch.randn((self.horizon, k), generator=generator, dtype=torch.float64) * std).T.contiguous()

    # ------------------------------------------------------------------ rollouts
    def rollout(self, command_fn: CommandFn, noise: torch.Tensor | None = None, *,
                k: int | None = None, action_noise: torch.Tensor | None = None) -> Trajectory:
        """k closed-loop rollouts stepping together: per time step one torch call of the
        policy for all k states and one batched MuJoCo step.

        ``noise`` (k, T) is the actuator noise ε (None: the noiseless rollout, then give ``k``);
        ``action_noise`` (k, T) is added to the command too (classical REINFORCE's own noise).
        """
        if noise is None:
            noise = torch.zeros(k or 1, self.horizon, dtype=torch.float64)
        k, T = noise.shape
        if T != self.horizon:
            raise ValueError(f"noise has {T} steps, the horizon is {self.horizon}")
        sim = self.sim
        extra = noise if action_noise is None else noise + action_noise
        extra_tm = extra.T.contiguous()                       # (T, k): one contiguous row per step
        # two MuJoCo state buffers used in turn (input of one step = output of the last)
        bufs = [np.zeros((k, 1, sim.nstate)), np.zeros((k, 1, sim.nstate))]
        bufs[0][:, 0, sim.iq], bufs[0][:, 0, sim.iv] = self.alpha0, self.omega0
        views = [(torch.from_numpy(b[:, 0, sim.iq]), torch.from_numpy(b[:, 0, sim.iv])) for b in bufs]
        ctrl = np.empty((k, 1, 1))
        ctrl_t = torch.from_numpy(ctrl.reshape(k))
        alpha = torch.empty(T + 1, k, dtype=torch.float64)    # time-major while stepping
        omega = torch.empty(T + 1, k, dtype=torch.float64)
        command = torch.empty(T, k, dtype=torch.float64)
        alpha[0], omega[0] = views[0]
        with torch.no_grad():
            for t in range(T):
                a_now, w_now = views[t % 2]
                u_c = command_fn(a_now, w_now, t)
                command[t] = u_c
                torch.add(u_c, extra_tm[t], out=ctrl_t)
                sim.step_inplace(bufs[t % 2].reshape(k, sim.nstate), ctrl, bufs[1 - t % 2])
                alpha[t + 1], omega[t + 1] = views[1 - t % 2]
        alpha, omega, command = alpha.T.contiguous(), omega.T.contiguous(), command.T.contiguous()
        torque = command + extra
        return Trajectory(alpha, omega, command, torque, noise, action_noise)

    def noiseless_costs(self, command_fn: CommandFn, k: int = 1) -> torch.Tensor:
        """S of k noiseless rollouts (k > 1 when ``command_fn`` runs k different policies)."""
        return self.cost(self.rollout(command_fn, k=k))

    # ------------------------------------------------------------------ densities and costs
    def recover_torque(self, alpha: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """Applied torques u_t (k, T) from a state trajectory (k, T+1), by inverse dynamics."""
        return self.sim.inverse_dynamics(alpha[:, :-1], omega[:, :-1], omega[:, 1:])

    def log_prob(self, command: torch.Tensor, torque: torch.Tensor) -> torch.Tensor:
        """log Π_θ(x_{t+1} | x_t, t), elementwise: the Gaussian log-density of the recovered
        noise ε = u − u_c with variance σ²/dt, times the Jacobian |∂ε/∂ω'| = I/dt of the
        change of variables to the next state (α' is determined by ω').

        ``command`` carries the θ-dependence (autograd gives the Theorem 3 score
        (∂u_c/∂θ) ε dt/σ²); ``torque`` is data.
        """
        var = self.noise_std ** 2
        eps = torque - command
        return (-0.5 * eps ** 2 / var - 0.5 * math.log(2 * math.pi * var)
                + math.log(self.sim.inertia / self.dt))

    def step_costs(self, alpha: torch.Tensor, torque: torch.Tensor) -> torch.Tensor:
        """ℓ_t = dt [(1 + cos α_t) + c u_t²] for t < T: (k, T) from α (k, T+1) and u (k, T)."""
        return self.dt * ((1 + torch.cos(alpha[:, :-1])) + self.control_cost * torque ** 2)

    def trajectory_step_costs(self, traj: Trajectory) -> torch.Tensor:
        """Step costs with the torque recovered from the states (S depends on X alone)."""
        return self.step_costs(traj.alpha, self.recover_torque(traj.alpha, traj.omega))

    def cost(self, traj: Trajectory) -> torch.Tensor:
        """S(X) (k,)."""
        return self.trajectory_step_costs(traj).sum(1)
