"""Schemas for ``conf/problem``: what the world is."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import List, Optional

from omegaconf import MISSING


class CostType(str, Enum):
    lmdp = "lmdp"   # q(x) + KL(Π(·|x) ‖ P0(·|x))
    nmdp = "nmdp"   # ℓ(x, x') = q(x'), the state cost on arrival


class Layout(str, Enum):
    open = "open"
    rooms = "rooms"
    random = "random"


class Start(str, Enum):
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


SCHEMAS = {
    "grid": GridProblemConfig,
    "random_graph": RandomGraphProblemConfig,
    "lmdp_file": LMDPFileProblemConfig,
    "pendulum": PendulumProblemConfig,
}
