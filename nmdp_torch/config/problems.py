"""Schemas for ``conf/problem``: what the world is."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any, List, Optional

from omegaconf import MISSING


class CostType(StrEnum):
    lmdp = "lmdp"   # q(x) + KL(Π(·|x) ‖ P0(·|x))
    nmdp = "nmdp"   # ℓ(x, x') = q(x'), the state cost on arrival


class Layout(StrEnum):
    open = "open"
    rooms = "rooms"
    random = "random"


class Start(StrEnum):
    uniform = "uniform"   # every non-terminal cell equally likely
    corner = "corner"     # the first free cell (top-left)


@dataclass
class GridProblemConfig:
    name: str = "grid"
    height: int = 10
    width: int = 10
    layout: Layout = Layout.open
    map: Optional[str] = None             # text map, rows split by '/', '#' wall, 'G' goal
    goals: Optional[List[List[int]]] = None  # [[row, col], ...]; default bottom-right
    step_cost: float = 1.0
    goal_cost: float = 0.0
    start: Start = Start.uniform
    wall_fraction: float = 0.2            # layout=random
    cost_type: CostType = CostType.lmdp
    seed: int = 0                         # layout=random


@dataclass
class RandomGraphProblemConfig:
    name: str = "random_graph"
    n: int = 100
    degree: int = 4
    num_terminal: int = 3
    cost_low: float = 0.2
    cost_high: float = 1.0
    terminal_cost: float = 0.0
    num_features: int = 8
    cost_type: CostType = CostType.lmdp
    seed: int = 0


@dataclass
class LMDPFileProblemConfig:
    name: str = "lmdp_file"
    path: str = MISSING                   # a .npz in the format of README.md
    cost_type: CostType = CostType.lmdp


@dataclass
class LDSScalarProblemConfig:
    """The paper's scalar LDS (§5.2): x_{t+1} = θ_t x_t + ε_t, cost 1 − exp(−x_T²/2) + λ Σ_t (θ_t − 1)²."""
    name: str = "lds"
    x0: float = 3.0                       # mean of x_0
    x0_std: float = 0.0                   # standard deviation of x_0
    horizon: int = 10                     # T
    lam: float = 0.1                      # λ
    noise_std: float = 1.0                # ε ~ N(0, noise_std²)


@dataclass
class LDSRingProblemConfig:
    """A ring of n agents, x_i' = a x_i + c (x_{i−1} + x_{i+1}) + [i actuated] (u_i + ε_i),
    quadratic cost. The defaults are strongly coupled (spectral radius a + 2c = 2) and
    under-actuated, so nearest-neighbour gains fall visibly short of centralised Riccati."""
    name: str = "lds_ring"
    n: int = 10
    horizon: int = 50
    self_coupling: float = 1.0            # a
    neighbour_coupling: float = 0.5       # c
    actuated_every: int = 2               # every k-th agent has an actuator
    mask_radius: Optional[int] = 1        # an actuator sees agents within this ring distance; null: all
    noise_std: float = 0.1                # actuator noise standard deviation
    m0_std: float = 1.0                   # x_0's mean is drawn once from N(0, m0_std² I) ...
    s0_std: float = 0.1                   # ... and x_0 ~ N(m0, s0_std² I)
    state_cost: float = 1.0               # q in q ‖x_t‖²
    control_cost: float = 1.0             # r in r ‖u_t‖²
    terminal_cost: float = 1.0            # q_T in q_T ‖x_T‖²
    seed: int = 0                         # for m0


@dataclass
class LDSFileProblemConfig:
    name: str = "lds_file"
    path: str = MISSING                   # a .npz in the format of docs/lds.md


class Actuator(StrEnum):
    linear = "linear"     # applied input u = command + ε (control-affine)
    tanh = "tanh"         # u = u_max tanh((command + ε)/u_max): a smoothly saturating motor


@dataclass
class MuJoCoProblemConfig:
    """Any MuJoCo model as a finite-horizon NMDP (README "MuJoCo tasks"); the shipped tasks
    (cartpole, acrobot, arm2) are configs of this schema."""
    name: str = "mujoco"                  # the run's name (a shipped task sets its own)
    model: str = MISSING                  # an MJCF path, or a shipped model name (nmdp_torch/assets/mujoco)
    cost: str = MISSING                   # FILE.py:function or package.module:function, cost(qpos, qvel, ctrl)
    terminal_cost: Optional[str] = None   # ... terminal_cost(qpos, qvel)
    horizon: int = 100                    # T steps
    sigma: Any = 0.5                      # actuator noise ε ~ N(0, σ²/dt): one value or one per actuator
    init_qpos: Optional[List[float]] = None   # start state (default: the model's qpos0) ...
    init_qvel: Optional[List[float]] = None   # ... and velocity (default: zero)
    actuator: Actuator = Actuator.linear
    u_max: Any = None                     # linear: the command bound |u_c| <= u_max (default: ctrlrange);
                                          # tanh: the saturation (default: the ctrlrange bound)
    dt: Optional[float] = None            # override the model's timestep
    nthread: int = 0                      # MuJoCo rollout threads (0: the calling thread)


@dataclass
class PendulumProblemConfig:
    """The MuJoCo pendulum swing-up (finite horizon; docs/pendulum.md)."""
    name: str = "pendulum"
    dt: float = 0.05                      # MuJoCo timestep (Euler integrator)
    horizon: int = 100                    # T steps (5 s)
    sigma: float = 0.5                    # torque noise ε ~ N(0, σ²/dt)
    u_max: float = 5.0                    # bound on the deterministic command |u_c|
    control_cost: float = 0.01            # S = Σ dt [(1 + cos α) + control_cost · u²]
    alpha0: float = 0.0                   # start: hanging down, at rest
    omega0: float = 0.0
    nthread: int = 0                      # MuJoCo rollout threads (0: the calling thread)
    actuator: Actuator = Actuator.linear  # tanh: applied torque u_max tanh((u_c + ε)/u_max)


@dataclass
class PendulumLMDPProblemConfig:
    """The MuJoCo pendulum as a continuous LMDP (infinite horizon; docs/pendulum_lmdp.md)."""
    name: str = "pendulum_lmdp"
    dt: float = 0.05                      # MuJoCo timestep (Euler integrator)
    sigma0: float = 2.0                   # passive torque noise ε ~ N(0, σ0²/dt)
    state_cost: float = 0.3               # q(x) = state_cost · (1 + cos α) per step
    terminal_angle: float = 0.3           # first exit: |α − π| < terminal_angle ...
    terminal_speed: float = 1.0           # ... and |ω| < terminal_speed
    alpha0: float = 0.0                   # start: hanging down, at rest
    omega0: float = 0.0
    omega_scale: float = 8.0              # features (cos α, sin α, ω/omega_scale)


@dataclass
class MuJoCoLMDPProblemConfig:
    """Any MuJoCo model as a continuous LMDP (problems/mujoco_lmdp.py): P0 = one step under zero
    command with actuator noise; per-step cost q(x) + KL."""
    name: str = "mujoco_lmdp"             # the run's name (a shipped task sets its own)
    model: str = MISSING                  # an MJCF path, or a shipped model name (nmdp_torch/assets/mujoco)
    q: str = MISSING                      # FILE.py:function or package.module:function, q(qpos, qvel) per step
    terminal: Optional[str] = None        # first exit: terminal(qpos, qvel) -> bool tensor
    terminal_cost: Optional[str] = None   # first exit: terminal_cost(qpos, qvel) (default 0)
    sigma0: Any = 1.0                     # passive noise ε ~ N(0, σ0²/dt): one value or one per actuator
    init_qpos: Optional[List[float]] = None   # start state (default: the model's qpos0) ...
    init_qvel: Optional[List[float]] = None   # ... and velocity (default: zero)
    vel_scale: float = 8.0                # observation: velocities / vel_scale
    dt: Optional[float] = None            # override the model's timestep
    nthread: int = 0                      # MuJoCo rollout threads (0: the calling thread)


SCHEMAS = {
    "grid": GridProblemConfig,
    "random_graph": RandomGraphProblemConfig,
    "lmdp_file": LMDPFileProblemConfig,
    "lds": LDSScalarProblemConfig,
    "lds_ring": LDSRingProblemConfig,
    "lds_file": LDSFileProblemConfig,
    "pendulum": PendulumProblemConfig,
    "mujoco": MuJoCoProblemConfig,
    "pendulum_lmdp": PendulumLMDPProblemConfig,
    "mujoco_lmdp": MuJoCoLMDPProblemConfig,
}
