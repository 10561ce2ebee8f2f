"""Pictures a person would rather look at than read (matplotlib, headless)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from .formulation import Formulation  # noqa: E402


def _grid_image(problem, values: torch.Tensor) -> np.ndarray:
    H, W = problem.grid_shape
    img = np.full((H, W), np.nan)
    rc = problem.coords.numpy()
    img[rc[:, 0], rc[:, 1]] = values.detach().numpy()
    return img


def plot_tabular_evaluation(problem, evaluation, optimum, traj, formulation, path: str,
                            num_paths: int = 8, optimal_traj=None) -> str:
    """Grid worlds: learned v beside v*, each with trajectories sampled from its own policy
    (the same random numbers, so paths differ only where the policies do), and the learned
    policy's visitation; other problems: v against v* per state, and the visitation μ."""
    v, v_star = evaluation.v, optimum.v
    differential = Formulation.of(formulation).average_cost   # values up to a constant
    if differential:
        v_star = v_star - v_star.mean()
        v = v - v.mean()
    if problem.grid_shape is not None:
        fig, axes = plt.subplots(1, 3, figsize=(15, 4.8), constrained_layout=True)
        lo = float(min(v.min(), v_star.min()))
        hi = float(max(v.max(), v_star.max()))
        panels = ((axes[0], v, "learned policy: v", traj),
                  (axes[1], v_star, "optimal policy: v*", optimal_traj if optimal_traj is not None else traj))
        for ax, vals, title, paths in panels:
            im = ax.imshow(_grid_image(problem, vals), cmap="viridis", vmin=lo, vmax=hi)
            ax.set_title(title)
            _draw_paths(ax, problem, paths, num_paths)
            _mark_goals(ax, problem)
            ax.set_xticks([]), ax.set_yticks([])
            ax.legend(loc="upper left", fontsize=7, framealpha=0.7)
        value = "relative value v(x) − mean (average cost)" if differential else "value v(x), expected cost-to-go"
        fig.colorbar(im, ax=axes[:2], shrink=0.8, label=value)
        mu = evaluation.mu / evaluation.mu.sum()
        im = axes[2].imshow(_grid_image(problem, mu), cmap="magma")
        axes[2].set_title("visitation μ (learned policy)")
        axes[2].set_xticks([]), axes[2].set_yticks([])
        fig.colorbar(im, ax=axes[2], shrink=0.8, label="share of visits μ(x) / Σ μ")
    else:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
        axes[0].scatter(v_star.numpy(), v.numpy(), s=12)
        lim = [float(min(v.min(), v_star.min())), float(max(v.max(), v_star.max()))]
        axes[0].plot(lim, lim, "k--", lw=1)
        axes[0].set_xlabel("optimal v*(x)"), axes[0].set_ylabel("learned v(x)")
        axes[0].set_title("value per state")
        axes[1].bar(np.arange(problem.n), (evaluation.mu / evaluation.mu.sum()).numpy())
        axes[1].set_xlabel("state"), axes[1].set_title("visitation μ (learned policy)")
    J, Js = evaluation.objective, optimum.objective
    fig.suptitle(f"{problem.name}, {formulation}: J = {J:.6g}, J* = {Js:.6g}, gap = {(J - Js) / abs(Js):.2e}")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _draw_paths(ax, problem, traj, num: int) -> None:
    rc = problem.coords.numpy()
    states = traj.states[:num].numpy()
    active = traj.active[:num].numpy()
    rng = np.random.default_rng(0)
    for k in range(states.shape[0]):
        L = int(active[k].sum()) + 1
        path = rc[states[k, :L]].astype(float) + rng.uniform(-0.15, 0.15, size=2)
        ax.plot(path[:, 1], path[:, 0], "-", color="white", lw=1.0, alpha=0.8,
                label="sampled trajectories" if k == 0 else None)
        ax.plot(path[0, 1], path[0, 0], "o", color="white", ms=3, label="start" if k == 0 else None)


def _mark_goals(ax, problem) -> None:
    rc = problem.coords.numpy()
    goal = (problem.q == problem.q.min()).numpy()
    ax.plot(rc[goal, 1], rc[goal, 0], "*", color="red", ms=12, ls="none", label="goal (lowest state cost)")
