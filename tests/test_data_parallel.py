"""Data parallel under torchrun: every trainer family takes the same step on every rank, the
agreement check catches a rank that does not, and where the estimator makes it exact the
two-worker run equals one process on the pooled batch."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from conftest import ROOT, compose
from nmdp_torch.trainers import build_trainer


def torchrun(tmp_path, *overrides: str, nproc: int = 2, run_dir: str = "run") -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
           os.path.join(ROOT, "train.py"), *overrides, "progress=false", f"hydra.run.dir={run_dir}"]
    return subprocess.run(cmd, cwd=str(tmp_path), env=env, capture_output=True, text=True, timeout=300)


PENDULUM = ["problem=pendulum", "problem.horizon=20", "algo.iterations=3", "algo.num_rollouts=8",
            "algo.ls_rollouts=4"]
FAMILIES = {
    "tabular_actor_critic": ["problem.height=4", "problem.width=4", "algo.iterations=3",
                             "algo.num_trajectories=8", "algo.horizon=30"],
    "nmdp_reinforce_crn": PENDULUM,
    "gauss_newton": PENDULUM + ["algo=gauss_newton"],
    "pi2": PENDULUM + ["algo=pi2"],
    "reinforce": PENDULUM + ["algo=reinforce"],
    "ppo": ["problem=pendulum", "algo=ppo", "problem.horizon=20", "algo.num_envs=8",
            "algo.frames_per_batch=160", "algo.minibatch=80", "algo.epochs=2", "algo.env_steps=480"],
    "sampled_lds": ["problem=lds", "algo=nmdp_reinforce_lds", "algo.iterations=4", "algo.num_rollouts=16"],
    "candidates": ["problem=pendulum_lmdp", "algo.iterations=2", "algo.num_trajectories=4",
                   "algo.horizon=20", "algo.candidates=4", "algo.eval_rollouts=4", "algo.eval_candidates=4",
                   "algo.fisher_sources=32", "critic.epochs=2", "policy.hidden=[8]", "critic.hidden=[8]"],
}


POOLED = {f"pooled_{algo}": ["problem=pendulum", "problem.horizon=20", "algo.iterations=3", f"algo={algo}",
                              "algo.baseline=none", "algo.num_rollouts=8", "algo.ls_rollouts=4"]
          for algo in ("nmdp_reinforce", "gauss_newton", "pi2")}


@pytest.fixture
def two_ranks(tmp_path_factory):
    """Every family and the pooled-batch configs trained under 2 gloo workers, in one torchrun."""
    out = tmp_path_factory.mktemp("dp")
    spec = out / "spec.json"
    spec.write_text(json.dumps({**FAMILIES, **POOLED, "desync": PENDULUM}))
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                        os.path.join(ROOT, "tests", "dp_worker.py"), str(spec), str(out)],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return out, json.loads((out / "results.json").read_text())


def test_every_trainer_family_agrees_across_two_ranks_and_matches_the_pooled_batch(two_ranks):
    # one test, so that one torchrun serves both checks (a module fixture would rerun per xdist worker)
    out, results = two_ranks
    bad = {name: results[name]["status"] for name in FAMILIES if results[name]["status"] != "ok"}
    assert not bad, bad                       # the per-iteration check (tested below) found no disagreement
    # the check itself: a parameter one ulp off on rank 1 stops the run at once, named
    assert results["desync"]["iterations"] == 1, results["desync"]
    assert "disagree on parameter 'policy.theta' after iteration 1" in results["desync"]["status"]
    for name in FAMILIES:
        rank0, rank1 = torch.load(out / f"{name}.pt", weights_only=True)
        assert rank0.keys() == rank1.keys() and all(torch.equal(rank0[k], rank1[k]) for k in rank0), name
        assert results[name]["iterations"] >= 2, name
    # where the estimator makes it exact, two ranks equal one process on their pooled batch:
    # baseline=none makes the mean of the ranks' mean gradients the pooled mean gradient;
    # Gauss–Newton solves with the pooled H, PI² weighs the pooled batch; the CRN line search
    # pools its candidates' means
    for name, overrides in POOLED.items():
        assert results[name]["status"] == "ok", results[name]
        parallel = torch.load(out / f"{name}.pt", weights_only=True)[0]["policy.theta"]
        base = [o for o in overrides if not o.startswith(("algo.num_rollouts", "algo.ls_rollouts"))]
        single = _pooled_single_process(base, k=8, m=4)
        initial = build_trainer(compose(*base, "progress=false"), "unused").policy.theta.detach()
        assert not torch.equal(parallel, initial), name     # the line search accepted steps
        torch.testing.assert_close(parallel, single, rtol=1e-9, atol=1e-9, msg=name)


def test_the_issue_command_runs_under_torchrun_in_rank_0s_folder(tmp_path):
    # what a user types (through train.py): it used to fail after the whole run. Each rank's Hydra
    # names a folder by its own clock; here they differ by construction, and rank 0's is the run's
    r = torchrun(tmp_path, *PENDULUM, run_dir="run_${oc.env:RANK}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert torch.load(tmp_path / "run_0" / "checkpoint.pt", weights_only=True)["iteration"] == 3
    assert not (tmp_path / "run_1").exists()
    # the workers leave without the interpreter's teardown (distributed.exit_worker): what they
    # wrote last is still flushed, on stderr and in the run's log
    assert "tensorboard: tensorboard --logdir" in r.stderr
    assert "tensorboard: tensorboard --logdir" in (tmp_path / "run_0" / "train.log").read_text()


def _pooled_single_process(overrides: list[str], k: int, m: int, ranks: int = 2):
    """One process on the pooled batch: its rollouts and line-search noise are rank 0's and
    rank 1's draws, concatenated."""
    from nmdp_torch.trainers.finite_horizon import Batch
    cfg = compose(*overrides, f"algo.num_rollouts={k * ranks}", f"algo.ls_rollouts={m * ranks}", "progress=false")
    small = compose(*overrides, f"algo.num_rollouts={k}", f"algo.ls_rollouts={m}", "progress=false")
    trainer = build_trainer(cfg, "unused")
    helper = build_trainer(small, "unused")

    def pooled(fn):
        def call(it):
            parts = []
            for r in range(ranks):
                helper.rank = r
                with torch.no_grad():
                    helper.policy.theta.copy_(trainer.policy.theta)
                parts.append(fn(it))
            return parts
        return call

    def collect(it):
        bs = pooled(helper.collect)(it)
        traj = type(bs[0].traj)(*[torch.cat([getattr(b.traj, f) for b in bs]) if torch.is_tensor(getattr(bs[0].traj, f))
                                   else getattr(bs[0].traj, f) for f in bs[0].traj.__dataclass_fields__])
        cat = lambda f: None if getattr(bs[0], f) is None else torch.cat([getattr(b, f) for b in bs])
        return Batch(traj, *(cat(f) for f in ("applied", "step_cost", "final_cost", "cost")))

    trainer.collect = collect
    trainer.line_search_noise = lambda it: torch.cat(pooled(helper.line_search_noise)(it))
    for it in range(int(cfg.algo.iterations)):
        trainer.train_step(it)
    return trainer.policy.theta.detach()


