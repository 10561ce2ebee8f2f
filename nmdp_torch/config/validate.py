"""Ranges for the config values a type cannot check, validated before any work starts.

Every numeric field of every schema has an entry in :data:`RANGES` (a test enforces it), keyed
``group.field`` (the same field name in two options of a group means the same thing). A value
outside its range stops ``train.py`` / ``evaluate.py`` with one line naming the key, the value
and the allowed range. Combinations of values (a grid needs two cells) are in :func:`_combinations`.
Checks that need the built problem (a goal on a wall, γ for IHD) stay with the layer that builds it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from ..errors import ConfigError


@dataclass(frozen=True)
class Range:
    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False

    def contains(self, x: float) -> bool:
        if not math.isfinite(x):
            return False
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def __str__(self) -> str:
        if self.lo == -math.inf and self.hi == math.inf:
            return "finite"
        if self.hi == math.inf:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}"
        if self.lo == -math.inf:
            return f"{'<' if self.hi_open else '<='} {self.hi:g}"
        return f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"


def ge(x: float) -> Range:
    return Range(lo=x)


def gt(x: float) -> Range:
    return Range(lo=x, lo_open=True)


ANY = Range()
UNIT = Range(0.0, 1.0)                     # [0, 1]
OPEN_UNIT = Range(0.0, 1.0, True, True)    # (0, 1)
COUNT = ge(1)                              # iterations, sizes, rollouts: at least one
SEED = ge(0)

#: group.field -> allowed range (a list field: every element's range)
RANGES: dict[str, Range] = {
    # problem
    "problem.height": COUNT, "problem.width": COUNT, "problem.goals": ge(0),
    "problem.step_cost": ANY, "problem.goal_cost": ANY, "problem.wall_fraction": Range(0.0, 1.0, False, True),
    "problem.seed": SEED, "problem.n": ge(2), "problem.degree": ge(0), "problem.num_terminal": COUNT,
    "problem.cost_low": ANY, "problem.cost_high": ANY, "problem.terminal_cost": ANY,
    "problem.num_features": COUNT, "problem.x0": ANY, "problem.x0_std": ge(0), "problem.horizon": COUNT,
    "problem.lam": ge(0), "problem.noise_std": gt(0), "problem.self_coupling": ANY,
    "problem.neighbour_coupling": ANY, "problem.actuated_every": COUNT, "problem.mask_radius": ge(0),
    "problem.m0_std": ge(0), "problem.s0_std": ge(0), "problem.state_cost": ge(0),
    "problem.control_cost": ge(0), "problem.dt": gt(0), "problem.sigma": gt(0), "problem.sigma0": gt(0),
    "problem.u_max": gt(0), "problem.alpha0": ANY, "problem.omega0": ANY, "problem.nthread": ge(0),
    "problem.terminal_angle": gt(0), "problem.terminal_speed": gt(0), "problem.omega_scale": gt(0),
    "problem.vel_scale": gt(0),
    # formulation (γ is checked with the formulation's name: IHD only, see _combinations)
    "formulation.gamma": ANY,
    # policy
    "policy.init": ANY, "policy.hidden": COUNT, "policy.n_alpha": ge(2), "policy.n_omega": ge(2),
    "policy.omega_max": gt(0), "policy.width": gt(0), "policy.init_std": ge(0), "policy.vel_scale": gt(0),
    # critic
    "critic.lam": UNIT, "critic.ridge": ge(0), "critic.memory": Range(0.0, 1.0, False, True),
    "critic.memory_max_kl": ge(0), "critic.rbf_centres": ge(2), "critic.rbf_omega_max": gt(0),
    "critic.fourier_features": COUNT, "critic.fourier_bandwidth": gt(0),
    "critic.hidden": COUNT, "critic.lr": gt(0), "critic.epochs": COUNT, "critic.minibatch": COUNT,
    "critic.first_lam": UNIT,
    # algo
    "algo.iterations": COUNT, "algo.lr": gt(0), "algo.num_trajectories": COUNT, "algo.horizon": COUNT,
    "algo.burn_in": ge(0), "algo.max_kl": gt(0), "algo.max_kl_final": gt(0), "algo.weight_decay": ge(0),
    "algo.grad_clip": gt(0), "algo.eval_every": COUNT, "algo.target_gap": ge(0),
    "algo.min_escape": Range(0.0, 1.0, False, True), "algo.max_objective_ratio": gt(1),  # the trap guards, docs/MATH.md §2a
    "algo.history_size": COUNT, "algo.max_eval": COUNT, "algo.tolerance_grad": ge(0),
    "algo.tolerance_change": ge(0), "algo.num_rollouts": ge(2), "algo.ls_rollouts": COUNT,
    "algo.ls_candidates": COUNT, "algo.ls_grow": ge(0), "algo.ls_factor": gt(1), "algo.initial_step": gt(0),
    "algo.min_slope": Range(0, 1, lo_open=True, hi_open=True),
    "algo.damping": gt(0), "algo.lam": gt(0), "algo.h": gt(0), "algo.policy_noise": gt(0),
    "algo.env_steps": COUNT, "algo.num_envs": COUNT, "algo.frames_per_batch": COUNT, "algo.epochs": COUNT,
    "algo.minibatch": COUNT, "algo.clip": gt(0), "algo.gamma": UNIT, "algo.gae_lambda": UNIT,
    "algo.entropy_coef": ge(0), "algo.init_log_std": ANY, "algo.critic_hidden": COUNT,
    "algo.max_grad_norm": gt(0), "algo.candidates": COUNT, "algo.cg_iterations": COUNT,
    "algo.cg_damping": ge(0), "algo.fisher_sources": COUNT, "algo.eval_rollouts": ge(2),
    "algo.eval_candidates": ge(2), "algo.eval_kl_nodes": ge(2), "algo.eval_burn_in": ge(0),
    "algo.certificate_rollouts": ge(0), "algo.chunk": COUNT,
    "algo.critic_warm_epochs": COUNT,
    # top level (train.yaml, evaluate.yaml)
    "seed": SEED, "checkpoint_every": COUNT, "log_every": COUNT, "num_threads": COUNT,
    "num_rollouts": ge(2),
}

#: integer-valued keys (a float there would have failed Hydra's type check already)
#: the config groups (layers); a checkpoint's state belongs to them, so resume may not change them
GROUPS = ("problem", "formulation", "policy", "critic", "algo")


def _numbers(value: Any) -> list[float]:
    if isinstance(value, bool) or value is None:
        return []
    if isinstance(value, (int, float)):
        return [value]
    if isinstance(value, (list, tuple, ListConfig)):
        return [x for v in value for x in _numbers(v)]
    return []


def validate(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` for the first missing or out-of-range value of a composed
    train or evaluate config."""
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        key = missing[0]
        hint = " (python train.py problem=lmdp_file problem.path=FILE.npz)" if key == "problem.path" else ""
        raise ConfigError(f"{key} is required: give it on the command line, {key}=...{hint}")
    items = [(k, cfg[k]) for k in cfg if k not in GROUPS and k in RANGES]
    for g in GROUPS:
        if g in cfg and isinstance(cfg[g], DictConfig):
            items += [(f"{g}.{k}", cfg[g][k]) for k in cfg[g] if f"{g}.{k}" in RANGES]
    for key, value in items:
        rng = RANGES[key]
        for x in _numbers(value):
            if not rng.contains(float(x)):
                shown = OmegaConf.to_container(value) if isinstance(value, ListConfig) else value
                each = "every entry " if isinstance(value, ListConfig) else ""
                raise ConfigError(f"{key}={shown}: {each}must be {rng}")
    _combinations(cfg)


def _combinations(cfg: DictConfig) -> None:
    p = cfg.get("problem")
    if p is None:
        return
    if p.name == "grid" and p.map is None and p.height * p.width < 2:
        raise ConfigError(f"problem.height × problem.width = {p.height} × {p.width}: a grid needs at least "
                          f"2 cells (a goal and a start)")
    if p.name == "random_graph":
        if p.num_terminal > p.n - 1:
            raise ConfigError(f"problem.num_terminal={p.num_terminal}: must be in [1, problem.n − 1 = {p.n - 1}]")
        if p.cost_low > p.cost_high:
            raise ConfigError(f"problem.cost_low={p.cost_low} must be <= problem.cost_high={p.cost_high}")
    a, f = cfg.get("algo"), cfg.get("formulation")
    form = None if f is None else str(getattr(f.get("name"), "value", f.get("name")))
    if form == "ihd" and not (f.get("gamma") is not None and 0.0 < float(f.gamma) < 1.0):
        # on any problem (a continuous LMDP trained with γ = 1.5 for minutes, its J growing to 1e87)
        raise ConfigError(f"formulation.gamma={f.get('gamma')}: must lie in (0, 1) for the discounted "
                          f"formulation (formulation=ihd)")
    if (a is not None and form == "ih" and a.get("burn_in") is not None and a.get("horizon") is not None
            and a.burn_in >= a.horizon):
        raise ConfigError(f"algo.burn_in={a.burn_in} must be < algo.horizon={a.horizon}: average cost "
                          "(formulation=ih) averages the steps after the burn-in")
    if p.name == "lds_ring" and p.actuated_every > p.n:
        raise ConfigError(f"problem.actuated_every={p.actuated_every}: must be in [1, problem.n = {p.n}]")
