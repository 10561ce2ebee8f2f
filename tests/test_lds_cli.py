"""The LDS product through the command line: train.py → checkpoint → evaluate.py, the config
defaults problem=lds selects, and a bad problem file's one-line error."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from nmdp_torch import config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(script: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": ROOT, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, os.path.join(ROOT, script), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("problem", ["lds", "lds_ring", "lds_file"])
def test_lds_problems_select_their_defaults(problem):
    config.register()
    extra = ["problem.path=x.npz"] if problem == "lds_file" else []
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        cfg = compose(config_name="train", overrides=[f"problem={problem}", *extra])
        assert cfg.problem.name == problem
        assert (cfg.formulation.name.value, cfg.critic.name, cfg.algo.name, cfg.policy.name) == \
            ("fh", "none", "analytic", "gains")
        # the command line still wins
        cfg = compose(config_name="train", overrides=[f"problem={problem}", *extra, "algo=nmdp_reinforce_lds",
                                                      "policy.shared=true"])
        assert cfg.algo.name == "nmdp_reinforce_lds" and cfg.policy.shared


def test_train_then_evaluate(tmp_path):
    run_dir = tmp_path / "train"
    res = run("train.py", "problem=lds_ring", "problem.n=6", "problem.horizon=8", "algo.iterations=5",
              f"hydra.run.dir={run_dir}")
    assert res.returncode == 0, res.stderr
    assert "tensorboard:" in res.stderr and "checkpoint:" in res.stderr
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["iterations"] == 5 and metrics["optimum"] is None
    for key in ("objective", "optimum", "relative_gap", "iterations", "wall_time_s", "riccati_lower_bound"):
        assert key in metrics
    assert any(f.startswith("events") for f in os.listdir(run_dir / "tensorboard"))
    eval_dir = tmp_path / "eval"
    res = run("evaluate.py", f"checkpoint={run_dir / 'checkpoint.pt'}", "num_rollouts=200", f"hydra.run.dir={eval_dir}")
    assert res.returncode == 0, res.stderr
    out = json.loads((eval_dir / "metrics.json").read_text())
    assert out["objective"] == pytest.approx(metrics["objective"], rel=1e-12)
    assert abs(out["mc_z"]) < 4
    assert (eval_dir / "state.png").stat().st_size > 0 and (eval_dir / "gains.png").stat().st_size > 0


def test_non_psd_sigma_is_one_line_exit_2(tmp_path):
    n, p = 3, 2
    path = tmp_path / "bad.npz"
    np.savez(path, A=np.eye(n), B=np.ones((n, p)), Sigma=np.array([[1.0, 2.0], [2.0, 1.0]]), m0=np.zeros(n),
             S0=np.eye(n), T=np.int64(5), Q=np.eye(n), R=np.eye(p), QT=np.eye(n))
    res = run("train.py", "problem=lds_file", f"problem.path={path}", f"hydra.run.dir={tmp_path / 'run'}")
    assert res.returncode == 2
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert "Traceback" not in res.stderr
    assert len(errors) == 1 and "Sigma" in errors[0] and "positive semi-definite" in errors[0], res.stderr


@pytest.mark.slow          # ~10 s alone; kept out of the default budget
def test_benchmark_quick(tmp_path):
    out = tmp_path / "lds.json"
    res = run("benchmarks/lds.py", "--quick", f"--out={out}")
    assert res.returncode == 0, res.stderr
    results = json.loads(out.read_text())
    assert [r["n"] for r in results["scale"]] == [10, 50]
    assert all(r["gap_to_riccati"] > 0 for r in results["scale"])
    assert "1. ring, masked" in res.stdout
