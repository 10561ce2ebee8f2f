"""Pictures of a pendulum-LMDP policy (``evaluate.py``): the learned tilt f_θ and value v over
the (α, ω) plane beside the discretised optimum v*, sample trajectories drawn on all three,
and the cost per step over time. The MuJoCo animation reuses :mod:`.pendulum_viz`."""

from __future__ import annotations

import math

import numpy as np
import torch

from ..formulation import Formulation
from .pendulum_viz import animate

__all__ = ["animate", "plot_evaluation"]


def _segments(alpha: np.ndarray, omega: np.ndarray):
    """Split a wrapped-angle path where it jumps across ±π, so lines do not cross the plot."""
    cut = np.nonzero(np.abs(np.diff(alpha)) > math.pi)[0] + 1
    return zip(np.split(alpha, cut), np.split(omega, cut))


def plot_evaluation(problem, policy, critic, grid, traj, formulation, path: str) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = torch.linspace(-math.pi, math.pi, 181, dtype=torch.float64)
    w = torch.linspace(-8, 8, 161, dtype=torch.float64)
    A, W = torch.meshgrid(a, w, indexing="ij")
    X = torch.stack([A, W], -1).reshape(-1, 2)
    with torch.no_grad():
        f = policy.f(X).reshape(A.shape)
        v = critic.values(X).reshape(A.shape)
    differential = Formulation.of(formulation).average_cost   # values up to a constant
    if differential:
        v = v - v.mean()
    tab, sol = grid.problem, grid.solution
    na, nw = tab.grid_shape
    v_star = sol.v.reshape(na, nw).numpy()
    alphas, omegas = tab.extras["alphas"], tab.extras["omegas"]
    if differential:
        v_star = v_star - v_star.mean()
    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    value = "relative value (− mean)" if differential else "value (expected cost-to-go)"
    panels = [(axes[0, 0], a, w, f.numpy(), "learned tilt f_θ(α, ω)", "tilt f_θ: Π ∝ P0 exp(−f_θ)"),
              (axes[0, 1], a, w, v.numpy(), "learned value v (critic)", f"v, {value}"),
              (axes[1, 0], torch.from_numpy(alphas), torch.from_numpy(omegas), v_star,
               f"discretised optimum v* (grid {na}×{nw})", f"v*, {value}")]
    vmin, vmax = np.percentile(np.concatenate([v.numpy().ravel(), v_star.ravel()]), [1, 99])
    states = traj.states.numpy()
    for ax, xs, ys, Z, title, bar in panels:
        kw = {"vmin": vmin, "vmax": vmax} if "value" in title or "v*" in title else {}
        im = ax.pcolormesh(xs.numpy(), ys.numpy(), Z.T, shading="auto", cmap="viridis", **kw)
        fig.colorbar(im, ax=ax, label=bar)
        for k in range(states.shape[0]):
            for i, (sa, sw) in enumerate(_segments(states[k, :, 0], states[k, :, 1])):
                ax.plot(sa, sw, "w-", lw=0.7, alpha=0.8, label="sampled trajectories" if k == i == 0 else None)
        ax.plot([float(problem.start[0])], [float(problem.start[1])], "r*", ms=10, ls="none", label="start state")
        ax.set(xlabel="α (0 = hanging, ±π = upright)", ylabel="ω", title=title, ylim=(-8, 8))
        ax.legend(loc="lower left", fontsize=7, framealpha=0.7)
    ax = axes[1, 1]
    cost = traj.cost.numpy()
    t = np.arange(cost.shape[1]) * problem.dt
    act = traj.active.numpy()
    mean = (cost * act).sum(0) / np.maximum(act.sum(0), 1)
    for k in range(cost.shape[0]):
        ax.plot(t[act[k]], cost[k][act[k]], color="0.7", lw=0.6)
    ax.plot(t, mean, "k-", lw=1.5, label="mean q(x) + KL per step")
    ax.plot(t, (traj.q.numpy() * act).sum(0) / np.maximum(act.sum(0), 1), "b--", lw=1, label="mean q(x)")
    ax.set(xlabel="time (s)", ylabel="cost per step", title=f"cost over time ({formulation})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
