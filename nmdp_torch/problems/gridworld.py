"""Todorov-style grid worlds: free cells are states, the passive dynamics is a random walk.

P0(·|x) is uniform over {stay} ∪ {the free 4-neighbours of x}. Goal cells cost
``goal_cost`` and every other cell ``step_cost``. In first exit the goals are terminal and
absorbing; in the discounted and average-cost formulations the walk goes on through them,
so the optimal policy learns to reach a goal and linger there.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import ConfigError
from ..formulation import Formulation
from .tabular import TabularProblem, make_problem

MOVES = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))  # stay, up, down, left, right


def parse_map(text: str) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """A map in text: rows separated by newlines or '/', '#' a wall, 'G' a goal, anything else free."""
    rows = [r for r in text.replace("/", "\n").splitlines() if r.strip()]
    if not rows or len({len(r) for r in rows}) != 1:
        raise ConfigError("problem.map: every row of the map must have the same length")
    free = np.array([[c != "#" for c in r] for r in rows])
    goals = [(i, j) for i, r in enumerate(rows) for j, c in enumerate(r) if c == "G"]
    return free, goals


def rooms_layout(height: int, width: int) -> np.ndarray:
    """Four rooms: one horizontal and one vertical wall, each with two doorways."""
    free = np.ones((height, width), dtype=bool)
    if height < 5 or width < 5:
        return free
    r, c = height // 2, width // 2
    free[r, :] = False
    free[:, c] = False
    for d in (c // 2, c + (width - c) // 2):
        free[r, d] = True
    for d in (r // 2, r + (height - r) // 2):
        free[d, c] = True
    free[r, c] = False
    return free


def random_layout(height: int, width: int, fraction: float, rng: np.random.Generator) -> np.ndarray:
    return rng.random((height, width)) >= fraction


def grid_world(height: int = 10, width: int = 10, *, layout: str = "open", map: str | None = None,
               goals: list | None = None, step_cost: float = 1.0, goal_cost: float = 0.0,
               start: str = "uniform", formulation: str = "fe", wall_fraction: float = 0.2,
               cost_type: str = "lmdp", seed: int = 0) -> TabularProblem:
    """Build a grid world (see module docstring). ``goals`` are (row, col) cells; default bottom-right."""
    if map:
        free, map_goals = parse_map(map)
        goals = goals or map_goals
    elif layout == "open":
        free = np.ones((height, width), dtype=bool)
    elif layout == "rooms":
        free = rooms_layout(height, width)
    elif layout == "random":
        free = random_layout(height, width, wall_fraction, np.random.default_rng(seed))
    else:
        raise ConfigError(f"problem.layout: unknown layout {layout!r} (open, rooms, random)")
    H, W = free.shape
    goals = [tuple(int(v) for v in g) for g in (goals or [(H - 1, W - 1)])]
    for g in goals:
        if not (0 <= g[0] < H and 0 <= g[1] < W):
            raise ConfigError(f"problem.goals: goal {list(g)} lies outside the {H}x{W} grid")
        free[g] = True
    is_goal = np.zeros((H, W), dtype=bool)
    for g in goals:
        is_goal[g] = True

    # Keep only cells connected to a goal (walls can cut off pockets).
    free = _connected_to_goals(free, is_goal)
    state_of = -np.ones((H, W), dtype=np.int64)
    cells = np.argwhere(free)
    n = cells.shape[0]
    state_of[cells[:, 0], cells[:, 1]] = np.arange(n)
    goal_state = is_goal[cells[:, 0], cells[:, 1]]

    rows, cols = [], []
    for dr, dc in MOVES:
        r2, c2 = cells[:, 0] + dr, cells[:, 1] + dc
        ok = (r2 >= 0) & (r2 < H) & (c2 >= 0) & (c2 < W)
        ok[ok] &= free[r2[ok], c2[ok]]
        rows.append(np.flatnonzero(ok))
        cols.append(state_of[r2[ok], c2[ok]])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    terminal = goal_state if Formulation.of(formulation).first_exit else np.zeros(n, dtype=bool)
    keep = ~terminal[rows]
    rows, cols = rows[keep], cols[keep]
    t = np.flatnonzero(terminal)
    rows, cols = np.concatenate([rows, t]), np.concatenate([cols, t])  # absorbing goals
    P = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    P = sp.diags(1.0 / np.asarray(P.sum(axis=1)).ravel()) @ P

    q = np.where(goal_state, goal_cost, step_cost).astype(np.float64)
    if start == "uniform":
        mu0 = (~terminal).astype(np.float64)
    elif start == "corner":
        mu0 = np.zeros(n)
        mu0[0] = 1.0
    else:
        raise ConfigError(f"problem.start: unknown start {start!r} (uniform, corner)")
    mu0 /= mu0.sum()
    scale = np.array([max(H - 1, 1), max(W - 1, 1)], dtype=np.float64)
    features = 2.0 * cells / scale - 1.0
    import torch
    return make_problem(P, q, mu0, terminal, cost_type=cost_type, features=features,
                        name=f"grid{H}x{W}", grid_shape=(H, W), coords=torch.from_numpy(cells))


def _connected_to_goals(free: np.ndarray, is_goal: np.ndarray) -> np.ndarray:
    from scipy.ndimage import label
    lab, _ = label(free)
    keep = np.unique(lab[is_goal & free])
    return np.isin(lab, keep[keep > 0])
