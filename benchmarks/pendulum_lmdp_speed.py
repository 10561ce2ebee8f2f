#!/usr/bin/env python
"""Speed of a default IHD ``train.py problem=pendulum_lmdp`` run: old code and settings against new,
side by side, with where the time goes in each.

    python benchmarks/pendulum_lmdp_speed.py                        # profile split + full runs, old vs new
    python benchmarks/pendulum_lmdp_speed.py --profile-only --profile-iterations 4
    python benchmarks/pendulum_lmdp_speed.py --iterations 40        # fixed iteration count (not a full run)
    python benchmarks/pendulum_lmdp_speed.py --old-ref 7f1e2f9      # the baseline commit (default: see --help)

*old*: the code of ``--old-ref`` (extracted with ``git archive`` into a temporary folder) with its
default config; *new*: this checkout with its default config. Each runs in its own process
(``torch.set_num_threads(1)``, the config default), so neither imports the other's modules.

1. **Profile split** (old, then new, alternating ``--profile-repeats`` times): per-iteration
   seconds of the candidate rollouts, the critic fit, the critic's values at the candidates, the
   Theorem 8 gradient, the natural-gradient CG and the trust-region step, after one warm-up
   iteration; CPU seconds per iteration; and 12 steps of the final Monte Carlo evaluation (all
   its rollouts and candidates), per step and extrapolated to its horizon.
2. **Full runs**, old and new started *at the same time* (they share the machine's load; the
   new one finishes first, after which the old one runs with less competition, so the measured
   ratio is conservative): training seconds, per-iteration seconds, the final Monte Carlo
   evaluation's seconds, the whole run's seconds (wall clock, and the process's CPU seconds, which
   depend less on what else the machine runs), and the final J and gap to the discretised J*;
   the 1-minute load is sampled every 5 s while they run; the new side also records how its
   candidates were stepped (affine batches, full batches, largest real-step check error).

Prints tables, writes benchmarks/results/pendulum_lmdp_speed.json. Timings on a shared machine
are noisy: the load (``os.getloadavg``) is recorded before and after each part.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks._common import table, write_results  # noqa: E402

#: the commit before the speed work (float64 networks, 20 critic epochs per fit, one unchunked
#: Theorem 8 pass that recomputes f_θ at every candidate)
OLD_REF = "7f1e2f9"

_DRIVER = r'''
import json, os, sys, tempfile, time
sys.path.insert(0, os.getcwd())
import torch
torch.set_num_threads(1)
from hydra import compose, initialize_config_dir
from nmdp_torch import config
from nmdp_torch.trainers import build_trainer
mode, iters, seed, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
EVAL_STEPS = 12
extra = sys.argv[5:]
config.register()
with initialize_config_dir(config_dir=os.path.join(os.getcwd(), "conf"), version_base=None):
    over = ["problem=pendulum_lmdp", f"seed={seed}", "progress=false", *extra]
    if iters > 0:
        over.append(f"algo.iterations={iters}")
    cfg = compose("train", overrides=over)
t_start = time.perf_counter()
trainer = build_trainer(cfg, tempfile.mkdtemp(prefix="pendulum_lmdp_speed_"))
t_built = time.perf_counter()
if mode == "profile":
    import nmdp_torch.trainers.candidates as C
    T = {}
    def timed(name, fn):
        def wrapped(*a, **k):
            t = time.perf_counter()
            r = fn(*a, **k)
            T[name] = T.get(name, 0.0) + time.perf_counter() - t
            return r
        return wrapped
    C.sample_candidate_trajectories = timed("rollouts", C.sample_candidate_trajectories)
    trainer.critic.fit = timed("critic_fit", trainer.critic.fit)
    trainer.candidate_values = timed("critic_values_at_candidates", trainer.candidate_values)
    C.theorem8_gradient = timed("theorem8_gradient", C.theorem8_gradient)
    import nmdp_torch.trainers.actor_critic as AC     # the step both actor-critics take
    AC.natural_direction = timed("natural_cg", AC.natural_direction)
    AC.trust_region_step = timed("trust_region", AC.trust_region_step)
    trainer.train_step(0)                     # warm-up (the cold critic fit, allocations)
    T.clear()
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(1, iters + 1):
        trainer.train_step(i)
    total = time.perf_counter() - t0
    res = {"per_iteration_s": total / iters, "per_iteration_cpu_s": (time.process_time() - c0) / iters,
           **{k: v / iters for k, v in T.items()}}
    res["other"] = res["per_iteration_s"] - sum(v for k, v in T.items()) / iters
    # the final Monte Carlo evaluation: EVAL_STEPS of its steps (all its rollouts, its scheme and
    # candidates, the trained policy), extrapolated to its horizon
    from nmdp_torch.config import value
    from nmdp_torch.seeding import generator
    from nmdp_torch.rollouts.candidates import sample_candidate_trajectories
    a = cfg.algo
    horizon = C.evaluation_horizon(trainer.formulation, None, int(a.eval_burn_in))
    t0, c0 = time.perf_counter(), time.process_time()
    sample_candidate_trajectories(trainer.problem, trainer.policy, int(a.eval_rollouts), EVAL_STEPS,
                                  trainer.formulation, value(a.eval_scheme), int(a.eval_candidates),
                                  generator(0, "eval", 0), keep_candidates=False)
    res.update(eval_per_step_s=(time.perf_counter() - t0) / EVAL_STEPS,
               eval_per_step_cpu_s=(time.process_time() - c0) / EVAL_STEPS, eval_horizon=horizon)
    res["final_evaluation_estimate_cpu_s"] = res["eval_per_step_cpu_s"] * horizon
else:
    stamps, cpu = [], []
    def logged(tr, iteration, s):
        stamps.append(time.perf_counter())
        cpu.append(time.process_time())
    t0, c0 = time.perf_counter(), time.process_time()
    m = trainer.fit(callbacks=logged)
    t_end, c_end = time.perf_counter(), time.process_time()
    steps = [b - a for a, b in zip([t0] + stamps[:-1], stamps)]
    res = {"iterations": m["iterations"], "build_s": t_built - t_start,
           "train_cpu_s": cpu[-1] - c0, "final_evaluation_cpu_s": c_end - cpu[-1], "run_cpu_s": c_end,
           "train_s": stamps[-1] - t0, "per_iteration_s": (stamps[-1] - t0) / len(stamps),
           "per_iteration_last_half_s": sum(steps[len(steps) // 2:]) / max(1, len(steps) - len(steps) // 2),
           "final_evaluation_s": t_end - stamps[-1], "run_s": t_end - t_start,
           "objective": m["objective"], "objective_stderr": m["objective_stderr"],
           "optimum_discretised": m["optimum_discretised"], "relative_gap": m["relative_gap"]}
step = getattr(trainer.problem, "candidate_step", None)       # the affine candidate path (new code)
if step is not None:
    res.update(step.stats())
json.dump(res, open(out, "w"))
'''


def extract(ref: str) -> str:
    """The tree of ``ref`` in a temporary folder (git archive: no worktree, no checkout)."""
    d = tempfile.mkdtemp(prefix=f"nmdp_old_{ref}_")
    subprocess.run(f"git -C {ROOT} archive {ref} | tar -x -C {d}", shell=True, check=True)
    return d


def launch(code: str, mode: str, iters: int, seed: int, extra: list[str], log: str):
    """Start the driver in ``code`` (its own modules and conf); returns (process, result file)."""
    out = tempfile.mktemp(suffix=".json", prefix=f"speed_{mode}_")
    env = {**os.environ, "PYTHONPATH": code, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", _DRIVER, mode, str(iters), str(seed), out, *extra],
                            cwd=code, env=env, stdout=open(log, "a"), stderr=subprocess.STDOUT)
    return proc, out


def finish(proc, out: str, label: str) -> dict:
    if proc.wait() != 0:
        raise SystemExit(f"{label} failed (exit {proc.returncode}); see the log")
    return json.load(open(out))


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old-ref", default=OLD_REF, help=f"baseline commit (default {OLD_REF})")
    ap.add_argument("--old-override", nargs="*", default=[], help="train.py overrides for the old run")
    ap.add_argument("--new-override", nargs="*", default=[], help="train.py overrides for the new run")
    ap.add_argument("--iterations", type=int, default=0, help="0: the config default (a full run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile-iterations", type=int, default=3)
    ap.add_argument("--profile-repeats", type=int, default=2)
    ap.add_argument("--profile-only", action="store_true")
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--log", default=os.path.join(tempfile.gettempdir(), "pendulum_lmdp_speed.log"))
    ap.add_argument("--name", default="pendulum_lmdp_speed")
    args = ap.parse_args()
    old = extract(args.old_ref)
    sides = {"old": (old, args.old_override), "new": (ROOT, args.new_override)}
    result = {"old_ref": args.old_ref, "old_override": args.old_override, "new_override": args.new_override,
              "seed": args.seed, "cpu_count": os.cpu_count(), "profile": [], "runs": {}}
    print(f"old: {args.old_ref} in {old}; new: {ROOT}; driver output in {args.log}", file=sys.stderr)
    if not args.no_profile:
        for rep in range(args.profile_repeats):
            for side, (code, extra) in sides.items():
                before = load()
                res = finish(*launch(code, "profile", args.profile_iterations, args.seed, extra, args.log),
                             f"profile {side}")
                result["profile"].append({"side": side, "repeat": rep, "load_before": before,
                                          "load_after": load(), **res})
                print(f"  profile {side} #{rep}: {res['per_iteration_s']:.2f} s/iteration", file=sys.stderr)
        print(table(result["profile"], ["side", "repeat", "per_iteration_s", "per_iteration_cpu_s", "rollouts",
                                        "critic_fit", "critic_values_at_candidates", "theorem8_gradient",
                                        "natural_cg", "trust_region", "other", "eval_per_step_cpu_s",
                                        "final_evaluation_estimate_cpu_s", "load_before"]))
        write_results(args.name, result)
    if not args.profile_only:
        before = load()
        t0 = time.time()
        procs = {side: launch(code, "run", args.iterations, args.seed, extra, args.log)
                 for side, (code, extra) in sides.items()}
        loads, done_at = [], {}                      # the 1-minute load while the runs share the machine
        while len(done_at) < len(procs):
            loads.append(os.getloadavg()[0])
            for side, (p, _) in procs.items():
                if side not in done_at and p.poll() is not None:
                    done_at[side] = time.time() - t0
            time.sleep(5)
        result["runs_load_1min"] = {"min": min(loads), "mean": sum(loads) / len(loads), "max": max(loads)} if loads else None
        for side, (proc, out) in procs.items():
            result["runs"][side] = finish(proc, out, f"run {side}")
            result["runs"][side]["finished_after_s"] = done_at[side]
            print(f"  run {side} done: {result['runs'][side]['run_s']:.0f} s", file=sys.stderr)
        result["runs_load_before"], result["runs_load_after"] = before, load()
        o, n = result["runs"]["old"], result["runs"]["new"]
        result["speedup"] = {k: o[k] / n[k] for k in ("per_iteration_s", "train_s", "final_evaluation_s", "run_s",
                                                     "train_cpu_s", "final_evaluation_cpu_s", "run_cpu_s") if k in o and k in n}
        rows = [{"side": s, **{k: r[k] for k in ("iterations", "per_iteration_s", "train_s", "final_evaluation_s",
                                                 "run_s", "train_cpu_s", "final_evaluation_cpu_s", "run_cpu_s",
                                                 "objective", "objective_stderr", "relative_gap")}}
                for s, r in result["runs"].items()]
        print(table(rows, list(rows[0])))
        print("speed-up (old / new):", {k: round(v, 2) for k, v in result["speedup"].items()})
    print("wrote", write_results(args.name, result))


if __name__ == "__main__":
    main()
