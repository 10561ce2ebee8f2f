"""State costs and terminal sets of the shipped continuous-LMDP tasks (``conf/problem/<task>_lmdp.yaml``).

Each ``q(qpos, qvel)`` is a cost *per step* on float64 tensors with leading batch dimensions; each
``terminal(qpos, qvel)`` a bool tensor of the batch shape. The KL(Π‖P0) of a step is added by the
LMDP itself: tilting the mean of the actuator noise by u for one step costs u² dt / (2 σ0²), so σ0
is the price of control (docs/mujoco_lmdp.md explains the settings).
"""

from __future__ import annotations

import math

import torch

from .pendulum import wrap_angle


def _upright_error(theta: torch.Tensor) -> torch.Tensor:
    """|θ − π| wrapped into [0, π]: 0 upright, π hanging down."""
    return wrap_angle(theta - math.pi).abs()


def cartpole_q(qpos, qvel):
    """0.4 (1 + cos θ) + 0.2 (1 − exp(−x²/2)) per step (dt = 0.02): 40 per second hanging down, 0
    upright over the origin. The cart term keeps it near the middle of its (unbounded) rail and is
    bounded: under P0 the cart's position is a noise-driven double integrator, and an unbounded
    x² would give a wandering policy an unbounded, heavy-tailed cost.

    The scale is what makes the optimum *balance*: holding the pole up against the noise costs
    ~0.11 per step whatever q's scale (mostly KL, at least the pole's unstable exponent × dt = 0.079:
    exact/balance.py), while swinging it over the top costs in proportion to q. At a quarter of this
    q (:func:`cartpole_q_light`, the former task) the two cost about the same per step and the
    learner swung the pole over the top; at this scale it balances (docs/mujoco_lmdp.md)."""
    return 4.0 * cartpole_q_light(qpos, qvel)


def cartpole_q_light(qpos, qvel):
    """The former cart-pole cost, a quarter of :func:`cartpole_q`: 0.1 (1 + cos θ) + 0.05 (1 − exp(−x²/2))
    per step, 10 per second hanging (its balance and its swing over the top cost about the same)."""
    x, theta = qpos[..., 0], qpos[..., 1]
    return 0.1 * (1 + torch.cos(theta)) + 0.05 * (1 - torch.exp(-0.5 * x ** 2))


def cartpole_upright(qpos, qvel):
    """First exit: the pole within 0.3 rad of upright, slow (|θ̇| < 1.5), the cart slow (|ẋ| < 1)
    and within 1 m of the origin."""
    return ((_upright_error(qpos[..., 1]) < 0.3) & (qvel[..., 1].abs() < 1.5)
            & (qvel[..., 0].abs() < 1.0) & (qpos[..., 0].abs() < 1.0))


def acrobot_q(qpos, qvel):
    """½ (2 + cos q1 + cos(q1 + q2)) + (1 − exp(−|q̇|²/(2 · 10²))) per step of dt = 0.01: 2 hanging
    straight down at rest (200 per second), 0 with both links upright at rest. Large, because the
    acrobot's σ0 must be small: its light elbow makes the passive velocity diffusion ~85× the
    cart-pole pole's at equal σ0, and with σ0 small the elbow torque a swing-up needs is expensive
    in KL.

    The bounded speed term (|q̇| in rad/s; +0.12 per step at 5 rad/s, +0.4 at 10, → +1 spinning)
    makes spinning cost what hanging costs: without it the tip height averages out on links
    spinning at any speed, the learner found that cheap loop (the shoulder at 35–45 rad/s), and
    there MuJoCo's Euler integration diverges (docs/mujoco_lmdp.md). Bounded, as the cart-pole's
    cart term, so that a wandering policy's cost stays light-tailed."""
    q1, q2 = qpos[..., 0], qpos[..., 1]
    speed2 = (qvel ** 2).sum(-1)
    return 0.5 * (2 + torch.cos(q1) + torch.cos(q1 + q2)) + (1 - torch.exp(-speed2 / (2 * 10.0 ** 2)))
