"""What ``evaluate.py`` reports and draws for a pendulum policy.

* the noiseless cost, and the noisy cost with its standard error over ``num_rollouts`` rollouts;
* a PNG: the noiseless trajectory (and a few noisy ones) over the policy's torque field in the
  (α, ω) plane, plus angle and torque against time;
* where an offscreen OpenGL backend works (MUJOCO_GL=egl or osmesa), a GIF of the MuJoCo render
  of the noiseless rollout. MUJOCO_GL is read when mujoco is imported, so the render runs in a
  child process (``python -m nmdp_torch.problems.pendulum_viz render ...``) that tries the
  backends in turn; without one the evaluation says so and skips the animation.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from typing import Any, Callable, Optional

import numpy as np
import torch

from ..seeding import generator
from .pendulum import PendulumProblem, wrap_angle


def evaluate_pendulum(problem: PendulumProblem, command_fn, eval_cfg, out_dir: str, *,
                      reference: Optional[dict], field_fn: Optional[Callable] = None,
                      title: str = "") -> dict[str, Any]:
    """Metrics + figure + (optional) animation for one deterministic command function."""
    os.makedirs(out_dir, exist_ok=True)
    clean = problem.rollout(command_fn, k=1)
    noiseless = float(problem.cost(clean)[0])
    n = int(eval_cfg.num_rollouts)
    gen = generator(int(eval_cfg.seed), "eval")
    noisy = problem.rollout(command_fn, problem.sample_noise(gen, n))
    costs = problem.cost(noisy)
    se = float(costs.std(unbiased=True) / math.sqrt(n)) if n > 1 else float("nan")
    out: dict[str, Any] = {"noiseless_cost": noiseless, "noisy_cost": float(costs.mean()),
                           "noisy_cost_se": se, "num_rollouts": n}
    if reference is not None:
        out["optimum"] = float(reference["J_star"])
        out["cost_over_optimum"] = noiseless / out["optimum"]
    png = os.path.join(out_dir, "pendulum.png")
    plot_rollouts(png, problem, clean, noisy, field_fn, reference, title=title)
    out["figure"] = png
    if bool(getattr(eval_cfg, "animate", True)):
        gif = os.path.join(out_dir, "pendulum.gif")
        ok, message = animate(problem, clean.alpha[0], gif)
        out["animation"] = gif if ok else f"skipped: {message}"
        if not ok:
            print(f"animation skipped: {message}", file=sys.stderr)
    return out


def plot_rollouts(path: str, problem: PendulumProblem, clean, noisy, field_fn, reference,
                  title: str = "", num_noisy: int = 5) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 5))
    gs = fig.add_gridspec(2, 2, width_ratios=[1.2, 1])
    ax = fig.add_subplot(gs[:, 0])
    if field_fn is not None:
        A, W = torch.meshgrid(torch.linspace(-math.pi, math.pi, 181, dtype=torch.float64),
                              torch.linspace(-10, 10, 161, dtype=torch.float64), indexing="ij")
        with torch.no_grad():
            U = field_fn(A, W)
        im = ax.pcolormesh(A.numpy(), W.numpy(), U.numpy(), cmap="RdBu_r", shading="auto",
                           vmin=-problem.u_max, vmax=problem.u_max)
        fig.colorbar(im, ax=ax, label="command u_c(α, ω)")
    else:
        ax.text(0.5, 1.02, "time-varying policy: no single torque field", transform=ax.transAxes,
                ha="center", fontsize=8)

    def draw(angle, omega, **kw):
        a = wrap_angle(angle).numpy()
        w = omega.numpy()
        jumps = np.where(np.abs(np.diff(a)) > math.pi)[0] + 1   # break the line where α wraps
        for seg_a, seg_w in zip(np.split(a, jumps), np.split(w, jumps)):
            ax.plot(seg_a, seg_w, **kw)
            kw.pop("label", None)

    for i in range(min(num_noisy, noisy.k)):
        draw(noisy.alpha[i], noisy.omega[i], color="0.4", lw=0.6, alpha=0.7,
             label="noisy rollouts" if i == 0 else None)
    draw(clean.alpha[0], clean.omega[0], color="k", lw=2, label="noiseless rollout")
    ax.plot([0], [0], "go", label="start")
    ax.plot([-math.pi, math.pi], [0, 0], "y*", ms=12, label="upright")
    ax.set(xlabel="α (wrapped; 0 down, ±π up)", ylabel="ω", xlim=(-math.pi, math.pi), ylim=(-10, 10))
    ax.legend(loc="lower left", fontsize=7)
    t = np.arange(problem.horizon + 1) * problem.dt
    ax1 = fig.add_subplot(gs[0, 1])
    ax1.plot(t, clean.alpha[0].numpy(), "k", label="noiseless")
    for i in range(min(num_noisy, noisy.k)):
        ax1.plot(t, noisy.alpha[i].numpy(), color="0.5", lw=0.5)
    ax1.axhline(math.pi, color="y", ls="--", label="α = ±π: upright")
    ax1.axhline(-math.pi, color="y", ls="--")
    ax1.set(ylabel="α (unwrapped)")
    ax1.legend(fontsize=7)
    ax2 = fig.add_subplot(gs[1, 1], sharex=ax1)
    ax2.step(t[:-1], clean.torque[0].numpy(), "k", where="post", label="noiseless torque")
    if reference is not None and "controls" in reference:
        # the problem is mirror-symmetric (u -> −u, α -> −α): draw the optimum swinging the same way
        ref_u = np.asarray(reference["controls"])
        first = clean.torque[0].numpy()
        if float(np.dot(ref_u[:20], first[:20])) < 0:
            ref_u = -ref_u
        ax2.step(t[:-1], ref_u, "C1", where="post", lw=0.8, label="open-loop optimum")
    ax2.axhline(problem.u_max, color="r", ls=":", label="±u_max: bound on the command")
    ax2.axhline(-problem.u_max, color="r", ls=":")
    ax2.set(xlabel="time (s)", ylabel="torque u")
    ax2.legend(fontsize=7)
    cost = float(problem.cost(clean)[0])
    head = f"noiseless cost {cost:.4f}"
    if reference is not None:
        head += f"  (J* = {reference['J_star']:.4f}, ratio {cost / reference['J_star']:.4f})"
    fig.suptitle(f"{title}\n{head}" if title else head, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------- animation
BACKENDS = ("egl", "osmesa")
_PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def animate(problem: PendulumProblem, alpha: torch.Tensor, path: str, timeout: float = 120.0):
    """Render α(t) to a GIF in a child process. Returns (ok, message)."""
    npy = path + ".alpha.npy"
    np.save(npy, alpha.numpy())
    backends = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else list(BACKENDS)
    errors = []
    try:
        for backend in backends:
            env = {**os.environ, "MUJOCO_GL": backend,
                   "PYTHONPATH": os.pathsep.join(filter(None, [_PACKAGE_ROOT, os.environ.get("PYTHONPATH")]))}
            if backend == "osmesa":
                env.setdefault("PYOPENGL_PLATFORM", "osmesa")
            cmd = [sys.executable, "-m", "nmdp_torch.problems.pendulum_viz", "render", npy, path,
                   str(problem.dt)]
            try:
                r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
            except subprocess.TimeoutExpired:
                errors.append(f"MUJOCO_GL={backend}: timed out")
                continue
            if r.returncode == 0 and os.path.isfile(path):
                return True, f"MUJOCO_GL={backend}"
            last = (r.stderr.strip().splitlines() or ["exit status %d" % r.returncode])[-1]
            errors.append(f"MUJOCO_GL={backend}: {last}")
    finally:
        if os.path.exists(npy):
            os.unlink(npy)
    return False, "no offscreen OpenGL backend (" + "; ".join(errors) + ")"


def _render(npy: str, path: str, dt: float, width: int = 320, height: int = 240) -> None:
    import mujoco
    from PIL import Image

    from .pendulum import load_model

    alpha = np.load(npy)
    model = load_model(dt)
    data = mujoco.MjData(model)
    camera = mujoco.MjvCamera()
    camera.lookat[:] = (0, 0, 0)
    camera.distance, camera.azimuth, camera.elevation = 3.5, 90.0, 0.0
    frames = []
    with mujoco.Renderer(model, height, width) as renderer:
        for a in alpha:
            data.qpos[0] = a
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera)
            frames.append(Image.fromarray(renderer.render()))
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(round(dt * 1000)), loop=0)


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "render":
        _render(sys.argv[2], sys.argv[3], float(sys.argv[4]))
    else:
        print("usage: python -m nmdp_torch.problems.pendulum_viz render ALPHA.npy OUT.gif DT", file=sys.stderr)
        sys.exit(2)
