"""Cost functions of the shipped MuJoCo tasks (``conf/problem/<task>.yaml`` names them).

Each is ``cost(qpos, qvel, ctrl)`` on float64 tensors with leading batch dimensions, returning
the running cost *rate* (the problem multiplies by dt): S = Σ_t dt·cost(q_t, v_t, u_t), u_t the
applied input. A new task: its MJCF in ``nmdp_torch/assets/mujoco/<task>.xml`` (or anywhere),
its cost here (or in any ``FILE.py``), and ``conf/problem/<task>.yaml`` (README "MuJoCo tasks").
"""

from __future__ import annotations

import torch


def pendulum_swing_up(qpos, qvel, ctrl, control_cost: float = 0.01):
    """(1 + cos α) + c u²: α = 0 hangs down (cost 2), α = π upright (cost 0). docs/pendulum.md."""
    return (1 + torch.cos(qpos[..., 0])) + control_cost * ctrl[..., 0] ** 2


def cartpole_swing_up(qpos, qvel, ctrl):
    """(1 + cos θ) + 0.05 x² + 0.001 F²: pole upright (θ = π) over a cart near the origin."""
    x, theta = qpos[..., 0], qpos[..., 1]
    return (1 + torch.cos(theta)) + 0.05 * x ** 2 + 0.001 * ctrl[..., 0] ** 2


def acrobot_swing_up(qpos, qvel, ctrl):
    """(2 + cos q1 + cos(q1 + q2)) / 2 + 0.002 τ²: 2 − (tip height), halved, so 2 hanging, 0 upright."""
    q1, q2 = qpos[..., 0], qpos[..., 1]
    return (2 + torch.cos(q1) + torch.cos(q1 + q2)) / 2 + 0.002 * ctrl[..., 0] ** 2


ARM_TARGET = (0.3, 0.6)


def arm2_reach(qpos, qvel, ctrl):
    """10 ‖tip − target‖² + 0.01 ‖τ‖², tip of the two 0.5 m links, target (0.3, 0.6)."""
    q1, q2 = qpos[..., 0], qpos[..., 1]
    x = 0.5 * torch.cos(q1) + 0.5 * torch.cos(q1 + q2)
    y = 0.5 * torch.sin(q1) + 0.5 * torch.sin(q1 + q2)
    d2 = (x - ARM_TARGET[0]) ** 2 + (y - ARM_TARGET[1]) ** 2
    return 10 * d2 + 0.01 * (ctrl ** 2).sum(-1)


def arm2_terminal(qpos, qvel):
    """Arrive at rest: 0.1 ‖q̇_T‖²."""
    return 0.1 * (qvel ** 2).sum(-1)
