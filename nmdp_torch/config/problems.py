"""Schemas for ``conf/problem``: what the world is."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import List, Optional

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


SCHEMAS = {
    "grid": GridProblemConfig,
    "random_graph": RandomGraphProblemConfig,
    "lmdp_file": LMDPFileProblemConfig,
}
