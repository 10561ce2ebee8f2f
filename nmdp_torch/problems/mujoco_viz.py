"""What ``evaluate.py`` draws for a MuJoCo NMDP: joint positions and inputs against time."""

from __future__ import annotations

import mujoco


def plot_rollouts(path: str, problem, clean, noisy, title: str = "", num_noisy: int = 5) -> None:
    """qpos (one panel per joint) and applied inputs against time: the noiseless rollout in black,
    a few noisy ones in grey."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    T = problem.horizon
    t = torch.arange(T + 1) * problem.dt
    panels = problem.nq + 1
    fig, axes = plt.subplots(panels, 1, figsize=(7, 2.2 * panels), sharex=True)
    for i in range(problem.nq):
        ax = axes[i]
        for r in range(min(num_noisy, noisy.k)):
            ax.plot(t, noisy.qpos[r, :, i], color="0.7", lw=0.8)
        ax.plot(t, clean.qpos[0, :, i], color="k", lw=1.5)
        j = int(problem.model.dof_jntid[i]) if i < problem.model.nv else i
        ax.set_ylabel(mujoco.mj_id2name(problem.model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"qpos[{i}]")
    ax = axes[-1]
    for a in range(problem.m):
        ax.step(t[:-1], clean.applied[0, :, a], where="post", lw=1.2, label=f"u[{a}]")
    ax.set_ylabel("applied input")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7)
    axes[0].set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
