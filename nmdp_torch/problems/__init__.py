"""Problems: what the world is. ``build_tabular_problem`` turns a config into a validated problem."""

from __future__ import annotations

from omegaconf import DictConfig

from ..config import value
from ..errors import ConfigError
from .tabular import TabularProblem

TABULAR = ("grid", "random_graph", "lmdp_file")


def build_tabular_problem(problem: DictConfig, formulation: DictConfig) -> TabularProblem:
    """Build and validate the tabular problem of ``conf/problem/<name>.yaml``."""
    form = value(formulation.name)
    gamma = float(formulation.gamma)
    name = problem.name
    cost_type = value(problem.cost_type)
    if name == "grid":
        from .gridworld import grid_world
        goals = [list(g) for g in problem.goals] if problem.goals else None
        p = grid_world(problem.height, problem.width, layout=value(problem.layout), map=problem.map,
                       goals=goals, step_cost=problem.step_cost, goal_cost=problem.goal_cost,
                       start=value(problem.start), formulation=form, wall_fraction=problem.wall_fraction,
                       cost_type=cost_type, seed=problem.seed)
    elif name == "random_graph":
        from .random_graph import random_graph
        p = random_graph(problem.n, problem.degree, seed=problem.seed, num_terminal=problem.num_terminal,
                         cost_low=problem.cost_low, cost_high=problem.cost_high,
                         terminal_cost=problem.terminal_cost, formulation=form,
                         num_features=problem.num_features, cost_type=cost_type)
    elif name == "lmdp_file":
        from .lmdp_file import load_lmdp_file
        p = load_lmdp_file(problem.path, cost_type=cost_type)
    else:
        raise ConfigError(f"problem={name} is not a tabular problem ({', '.join(TABULAR)})")
    return p.validate(form, gamma)
