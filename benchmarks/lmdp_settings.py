"""Does the optimum of a continuous-LMDP task swing up? Its deterministic limit, measured independently
of the policy-gradient code.

In an LMDP tilting the actuator noise's mean by u for one step costs KL = u² dt / (2σ0²), so the
noise-free limit of the task is the optimal-control problem with running cost rate
q(x)/dt + u²/(2σ0²). Multi-start iLQR (nmdp_torch/exact/trajopt.py) over an H-second window
gives its open-loop optimum; compared with the cost of staying down (u = 0) it says whether
swinging up pays at these settings (docs/mujoco_lmdp.md). The stochastic LMDP pays more for
balancing (the tilt cannot cancel the noise for free), so this is evidence, not proof.

    python benchmarks/lmdp_settings.py                      # the shipped σ0 of cartpole and acrobot, 4 s, 8 starts
    python benchmarks/lmdp_settings.py --tasks acrobot --sigma0 0.2 0.4
    python benchmarks/lmdp_settings.py --diffusion          # one passive step's velocity spread per task
    python benchmarks/lmdp_settings.py --integration        # acrobot: from which speed each integrator diverges
    python benchmarks/lmdp_settings.py --balance            # the exact price of balancing upright (exact/balance.py)

Rows are merged into benchmarks/results/lmdp_settings.json by (task, σ0), so explored settings stay
beside the shipped ones.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])
from benchmarks._common import RESULTS, table, write_results  # noqa: E402
from nmdp_torch.exact.trajopt import optimise  # noqa: E402
from nmdp_torch.problems import lmdp_tasks  # noqa: E402
from nmdp_torch.problems.mujoco_nmdp import MuJoCoNMDP, load_mjcf  # noqa: E402

STATE_COSTS = {"cartpole": lmdp_tasks.cartpole_q, "acrobot": lmdp_tasks.acrobot_q}
SHIPPED_SIGMA0 = {"cartpole": 1.5, "acrobot": 0.4}       # conf/problem/<task>_lmdp.yaml
SHIPPED_DT = {"acrobot": 0.01}                           # problem.dt where it overrides the model's timestep


def deterministic_limit(task: str, sigma0: float, seconds: float, starts: int, seed: int = 0) -> dict:
    q = STATE_COSTS[task]
    model = load_mjcf(task)
    if task in SHIPPED_DT:
        model.opt.timestep = SHIPPED_DT[task]
    dt = float(model.opt.timestep)
    rate = lambda qpos, qvel, u: q(qpos, qvel) / dt + (u ** 2).sum(-1) / (2 * sigma0 ** 2)
    T = int(round(seconds / dt))
    problem = MuJoCoNMDP(model, rate, horizon=T, sigma=0.0, command_bound=60.0)   # the tilt is unbounded
    t0 = time.perf_counter()
    ref = optimise(problem, starts=starts, seed=seed)
    u = torch.tensor(ref["controls"], dtype=torch.float64).reshape(1, T, problem.m)
    qpos, _ = problem.open_loop(u)
    down = float(problem.open_loop_cost(torch.zeros(1, T, problem.m))[0])
    return {"task": task, "sigma0": sigma0, "dt": dt, "seconds": seconds, "starts": starts,
            "J_swing": float(ref["J_star"]), "J_stay_down": down, "swing_pays": float(ref["J_star"]) < down,
            "final_qpos": [round(float(v), 4) for v in qpos[0, -1]], "max_abs_u": float(u.abs().max()),
            "distinct_optima": ref.get("distinct_optima"), "wall_s": time.perf_counter() - t0}


BALANCE = [  # (task, state cost, σ0, dt, upright qpos)
    ("cartpole", "cartpole_q", 1.5, None, [0.0, 3.141592653589793]),
    ("cartpole", "cartpole_q_light", 1.5, None, [0.0, 3.141592653589793]),
    ("acrobot", "acrobot_q", 0.4, 0.01, [3.141592653589793, 0.0]),
]


def balance_rows() -> list[dict]:
    """Per task: the exact average cost per step of holding it upright (the LMDP linearised there,
    exact/balance.py), its KL floor (Σ log|λ| of the unstable modes) and q hanging at rest, the
    price the deterministic limit above cannot see (docs/mujoco_lmdp.md)."""
    from nmdp_torch.exact.balance import balance_rate
    rows = []
    for task, cost, sigma0, dt, up in BALANCE:
        q = getattr(lmdp_tasks, cost)
        r = balance_rate(load_mjcf(task), q, up, sigma0, dt=dt)
        nq = len(up)
        hang = float(q(torch.zeros(1, nq, dtype=torch.float64), torch.zeros(1, nq, dtype=torch.float64))[0])
        rows.append({"task": task, "q": cost, "sigma0": sigma0, "rho_balance_per_step": round(r.rho, 5),
                     "kl_floor_per_step": round(r.kl_floor, 5), "q_upright": round(r.q_bar, 6),
                     "q_hanging_per_step": round(hang, 5), "balance_over_hanging": round(r.rho / hang, 4),
                     "riccati_residual": r.residual})
    return rows


def passive_diffusion(task: str, sigma0: float = 1.0, draws: int = 20000) -> dict:
    """Standard deviation of each velocity after one passive step from rest at ``sigma0``: how
    violently P0 shakes the model (docs/mujoco_lmdp.md compares the tasks by it)."""
    from nmdp_torch.problems.mujoco_lmdp import MuJoCoLMDP
    p = MuJoCoLMDP(load_mjcf(task), lambda q, v: q[..., 0] * 0, sigma0=sigma0, dt=0.05 if task == "pendulum" else None)
    eps, _ = p.noise_nodes("random", 1, draws, torch.Generator().manual_seed(0))
    nxt = p.step(p.initial_states(draws), eps[:, 0])
    return {"task": task, "sigma0": sigma0, "dt": p.dt,
            "qvel_std_per_step": [round(float(x), 3) for x in nxt[:, p.nq:].std(0)]}


def integration_limits(task: str = "acrobot", sigma0: float = 0.4, speeds=(20, 30, 35, 40, 50, 60),
                       trials: int = 20, seconds: float = 10.0) -> list[dict]:
    """How many of ``trials`` runs of P0's noise (σ0) diverge within ``seconds`` from the hanging
    pose with the shoulder at each speed, per integrator and timestep: the speeds a policy may
    reach before the simulation stops being the model (MuJoCo resets a diverged state to qpos0)."""
    import mujoco
    import numpy as np
    rng = np.random.default_rng(0)
    rows = []
    for integ in ("EULER", "IMPLICIT", "IMPLICITFAST", "RK4"):
        for dt in (0.02, 0.01):
            m = load_mjcf(task)
            m.opt.integrator, m.opt.timestep = getattr(mujoco.mjtIntegrator, "mjINT_" + integ), dt
            m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL
            row = {"integrator": integ.lower(), "dt": dt}
            for v0 in speeds:
                bad = 0
                for _ in range(trials):
                    d = mujoco.MjData(m)
                    d.qpos[:2], d.qvel[:2] = [0.3, -0.17], [v0, -3.0]
                    for _ in range(int(round(seconds / dt))):
                        d.ctrl[:] = rng.normal(size=m.nu) * sigma0 / np.sqrt(dt)
                        mujoco.mj_step(m, d)
                        if not np.abs(d.qvel).max() < 1e3 or d.time == 0.0:     # diverged (or reset)
                            bad += 1
                            break
                row[f"diverged_from_{v0}"] = f"{bad}/{trials}"
            rows.append(row)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["cartpole", "acrobot"])
    ap.add_argument("--sigma0", nargs="+", type=float, default=None, help="default: each task's shipped σ0")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--starts", type=int, default=8)
    ap.add_argument("--diffusion", action="store_true", help="only the passive one-step velocity spread per task")
    ap.add_argument("--integration", action="store_true", help="only the acrobot's divergence speeds per integrator")
    ap.add_argument("--balance", action="store_true", help="only the exact price of balancing upright per task")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.balance:
        rows = balance_rows()
        print(table(rows, list(rows[0])))
        print(write_results("lmdp_balance", {"rows": rows}))
        return
    if args.integration:
        rows = integration_limits()
        print(table(rows, list(rows[0])))
        print(write_results("lmdp_integration", {"task": "acrobot", "sigma0": 0.4, "rows": rows}))
        return
    if args.diffusion:
        rows = [passive_diffusion(t) for t in ("pendulum", "cartpole", "acrobot")]
        print(table(rows, ["task", "sigma0", "dt", "qvel_std_per_step"]))
        print(write_results("lmdp_diffusion", {"rows": rows}))
        return
    rows = [deterministic_limit(t, s, args.seconds, args.starts)
            for t in args.tasks for s in (args.sigma0 or [SHIPPED_SIGMA0[t]])]
    path = os.path.join(RESULTS, "lmdp_settings.json")
    if os.path.exists(path):                  # keep earlier rows of other (task, σ0)
        with open(path) as f:
            seen = {(r["task"], r["sigma0"]) for r in rows}
            rows += [r for r in json.load(f)["rows"] if (r["task"], r["sigma0"]) not in seen]
    rows.sort(key=lambda r: (r["task"], r["sigma0"]))
    for r in rows:
        r["shipped"] = SHIPPED_SIGMA0.get(r["task"]) == r["sigma0"]
    print(table(rows, ["task", "sigma0", "dt", "shipped", "seconds", "J_swing", "J_stay_down", "swing_pays", "final_qpos",
                       "max_abs_u", "distinct_optima", "wall_s"]))
    print(write_results("lmdp_settings", {"rows": rows}))


if __name__ == "__main__":
    main()
