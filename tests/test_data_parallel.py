"""Data parallel under torchrun: every trainer family takes the same step on every rank, the
agreement check catches a rank that does not, and where the estimator makes it exact the
two-worker run equals one process on the pooled batch."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from conftest import ROOT, compose
from nmdp_torch import distributed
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


@pytest.mark.parametrize("family", list(FAMILIES))
def test_every_trainer_family_agrees_across_two_ranks(family, tmp_path):
    # rc 0 means the per-iteration agreement check (tested below to catch a disagreement) passed
    r = torchrun(tmp_path, *FAMILIES[family])
    assert r.returncode == 0, r.stderr[-3000:]
    assert "disagree" not in r.stderr
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ckpt["iteration"] >= 2


def test_ranks_share_rank_0s_run_folder(tmp_path):
    # each rank's Hydra names a folder by its own clock; here they differ by construction
    r = torchrun(tmp_path, *FAMILIES["tabular_actor_critic"], run_dir="run_${oc.env:RANK}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "run_0" / "checkpoint.pt").is_file() and not (tmp_path / "run_1").exists()


def _desync_worker(rank: int, world: int, store: str, q) -> None:
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        a = torch.zeros(4)
        b = torch.arange(3.0)
        if rank == 1:
            b[2] = torch.nextafter(b[2], torch.tensor(10.0))   # one ulp off on one rank
        distributed.check_in_sync([("policy.a", a), ("policy.b", b)], iteration=7)
        q.put((rank, "no error"))
    except distributed.OutOfSyncError as e:
        q.put((rank, str(e)))
    finally:
        dist.destroy_process_group()


def test_agreement_check_names_the_iteration_and_parameter(tmp_path):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_desync_worker, args=(r, 2, str(tmp_path / "store"), q)) for r in range(2)]
    for p in procs:
        p.start()
    out = dict(q.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(60)
    for rank in (0, 1):
        assert "'policy.b'" in out[rank] and "after iteration 7" in out[rank], out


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
        return Batch(traj, *(torch.cat([getattr(b, f) for b in bs]) for f in ("torque", "step_cost", "cost")))

    trainer.collect = collect
    trainer.line_search_noise = lambda it: torch.cat(pooled(helper.line_search_noise)(it))
    for it in range(int(cfg.algo.iterations)):
        trainer.train_step(it)
    return trainer.policy.theta.detach()


@pytest.mark.parametrize("algo", ["nmdp_reinforce", "gauss_newton"])
def test_two_ranks_equal_one_process_on_the_pooled_batch(algo, tmp_path):
    # baseline=none: the mean gradient of two ranks' batches is the pooled batch's mean gradient;
    # Gauss–Newton solves with the pooled H; the CRN line search pools its candidates' means
    overrides = ["problem=pendulum", "problem.horizon=20", "algo.iterations=3", f"algo={algo}",
                 "algo.baseline=none"]
    r = torchrun(tmp_path, *overrides, "algo.num_rollouts=8", "algo.ls_rollouts=4")
    assert r.returncode == 0, r.stderr[-3000:]
    parallel = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["state"]["theta"]
    single = _pooled_single_process(overrides, k=8, m=4)
    initial = build_trainer(compose(*overrides, "progress=false"), "unused").policy.theta.detach()
    assert not torch.equal(parallel, initial)    # the line search accepted steps
    torch.testing.assert_close(parallel, single, rtol=1e-9, atol=1e-9)
