"""benchmarks/mujoco_tasks.py: the PPO comparison is at equal environment steps."""

import importlib.util
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _bench():
    spec = importlib.util.spec_from_file_location("mujoco_tasks", os.path.join(ROOT, "benchmarks", "mujoco_tasks.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run(algo, seed, steps, costs):
    return {"task": "t", "algo": algo, "seed": seed, "env_steps": steps, "costs": costs, "optimum": 1.0}


def test_versus_ppo_reads_each_curve_at_the_same_budget():
    m = _bench()
    ppo = run("ppo", 0, [0, 100, 200, 300, 400], [9, 5, 4, 3, 2.5])
    ours = run("gauss_newton", 0, [0, 150, 300, 450], [9, 6, 2.0, 1.0])     # 450 > PPO's 400: not counted
    other_seed = run("gauss_newton", 1, [0, 10], [9, 0.1])                   # another seed: never compared
    rows = m.versus_ppo([ppo, ours, other_seed], budgets=[200, 1000])
    assert [(r["env_steps"], r["ppo"], r["best_ours"], r["ours_lower"]) for r in rows] == [
        (200, 4, 6, False),          # ours: the last iteration within 200 steps is at 150 (cost 6)
        (400, 2.5, 2.0, True)]       # PPO's final budget; ours at 300 steps (the 450-step point is beyond it)
    assert m.cost_at_steps(ours, 149) == 9


def test_a_benchmark_run_is_train_py_s_loop(tmp_path):
    """run_one trains through Trainer.fit (a recording callback), not a loop of its own: the run
    folder gets fit's metrics.json and checkpoint, and the curve has one point per iteration."""
    import json
    m = _bench()
    job = {"task": "pendulum", "algo": "nmdp_reinforce", "seed": 0, "iterations": 3, "run_dir": str(tmp_path),
           "extra": ["problem.horizon=20", "algo.num_rollouts=4", "algo.ls_rollouts=2"]}
    out = m.run_one(job)
    metrics = json.load(open(tmp_path / "metrics.json"))
    assert metrics["iterations"] == 3 and (tmp_path / "checkpoint.pt").exists()
    assert len(out["costs"]) == len(out["env_steps"]) == 4 and out["env_steps"][-1] == metrics["samples"]
    assert out["costs"][-1] == metrics["noiseless_cost"] and "run_dir" not in out


def test_merge_reports_runs_of_several_files_once(tmp_path):
    import json
    m = _bench()
    a = {**run("gauss_newton", 0, [0, 100], [9, 1.5]), "iterations": 1, "extra": [], "wall_s": 1.0}
    b = {**run("ppo", 0, [0, 50, 100], [9, 3, 2]), "iterations": 1, "extra": ["algo.env_steps=100"], "wall_s": 1.0}
    for name, runs in (("one", [a]), ("two", [a, b])):          # a is in both files
        (tmp_path / f"{name}.json").write_text(json.dumps({"runs": runs}))
    m.merge([str(tmp_path / "one.json"), str(tmp_path / "two.json")], str(tmp_path / "merged"), budgets=[50])
    out = json.load(open(tmp_path / "merged.json"))
    assert len(out["runs"]) == 2 and [r["seeds"] for r in out["rows"]] == [1, 1]
    assert [(r["env_steps"], r["ours_lower"]) for r in out["versus_ppo"]] == [(50, False), (100, True)]
    assert (tmp_path / "merged.png").exists()
