"""Sweeps on Hydra's real launchers (the [sweep] extra, also in [dev] so CI runs these):
joblib for local parallel sweeps, submitit's local executor for the SLURM path. Each job gets a
folder named by its overrides, with its own TensorBoard logs, checkpoint and metrics."""

from __future__ import annotations

import glob
import json
import os

import pytest
import yaml

TINY = ["problem.height=4", "problem.width=4", "algo.iterations=3", "progress=false"]


@pytest.mark.parametrize("launcher,target", [
    ("parallel", "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher"),
    ("slurm_local", "hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher"),
])
def test_seed_sweep_on_a_real_launcher(cli, tmp_path, launcher, target):
    r = cli("train.py", "-m", f"hydra/launcher={launcher}", "seed=0,1", *TINY, "hydra.sweep.dir=sweep",
            timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    sweep = tmp_path / "sweep"
    used = yaml.safe_load((sweep / "multirun.yaml").read_text())["hydra"]["launcher"]["_target_"]
    assert used == target
    jobs = sorted(glob.glob(str(sweep / "*seed=*")))
    assert [os.path.basename(j).split("_", 1)[0] for j in jobs] == ["0", "1"]
    assert [os.path.basename(j).endswith(f"seed={s}") for s, j in enumerate(jobs)] == [True, True]
    events = [glob.glob(os.path.join(j, "tensorboard", "events.out.tfevents.*")) for j in jobs]
    assert all(len(e) == 1 for e in events) and events[0] != events[1]
    metrics = [json.loads(open(os.path.join(j, "metrics.json")).read()) for j in jobs]
    assert all(m["iterations"] == 3 for m in metrics)
    assert metrics[0]["objective"] != metrics[1]["objective"]    # different seeds, different runs
    if launcher == "slurm_local":
        assert (sweep / ".submitit").is_dir()
