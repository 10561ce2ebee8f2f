"""The product: config composition, train.py / evaluate.py through a subprocess, resume,
one-line errors for bad input, and the NaN guard."""

from __future__ import annotations

import glob
import json
import os

import numpy as np
import pytest
import torch

from conftest import ROOT, compose
from nmdp_torch.errors import NonFiniteError
from nmdp_torch.problems.gridworld import grid_world
from nmdp_torch.problems.lmdp_file import save_lmdp_file
from nmdp_torch.trainers import build_trainer

GROUPS = ["problem", "formulation", "policy", "critic", "algo"]
OPTIONS = [(g, os.path.splitext(os.path.basename(f))[0])
           for g in GROUPS for f in sorted(glob.glob(os.path.join(ROOT, "conf", g, "*.yaml")))]


@pytest.mark.parametrize("group,option", OPTIONS, ids=[f"{g}={o}" for g, o in OPTIONS])
def test_every_config_option_composes(group, option):
    cfg = compose(f"{group}={option}")
    assert cfg[group].name == option or group == "formulation"
    for g in GROUPS:
        assert "name" in cfg[g]


@pytest.mark.parametrize("override,message", [
    ("problem.height=abc", "could not be converted to Integer"),
    ("problem.bogus=1", "Key 'bogus' not in"),
    ("problem.layout=spiral", "Invalid value 'spiral'"),
    ("formulation.gamma=high", "could not be converted to Float"),
    ("algo.optimizer=newton", "Invalid value 'newton'"),
    ("critic=nonexistent", "Could not find 'critic/nonexistent'"),
])
def test_bad_overrides_fail_at_composition(override, message):
    with pytest.raises(Exception) as e:
        compose(override)
    chain, err = [], e.value
    while err is not None:
        chain.append(str(err))
        err = err.__cause__ or err.__context__
    assert message in " | ".join(chain)


def test_train_then_evaluate(cli, tmp_path):
    r = cli("train.py", "algo.iterations=12", "checkpoint_every=5", "hydra.run.dir=run")
    assert r.returncode == 0, r.stderr
    run = tmp_path / "run"
    for line in ("tensorboard:", "checkpoint:", "metrics:"):
        assert line in r.stderr
    m = json.loads((run / "metrics.json").read_text())
    for key in ("objective", "optimum", "relative_gap", "iterations", "samples", "wall_time_s"):
        assert key in m
    assert m["iterations"] == 12 and m["relative_gap"] > 0
    assert glob.glob(str(run / "tensorboard" / "events.out.tfevents.*"))
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["iteration"] == 12 and "policy" in ckpt["state"]

    r = cli("evaluate.py", f"checkpoint={run / 'checkpoint.pt'}", "num_rollouts=200", "hydra.run.dir=eval")
    assert r.returncode == 0, r.stderr
    e = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert e["objective"] == pytest.approx(m["objective"], rel=1e-12)
    # Monte Carlo agrees with the exact objective within 4 standard errors
    assert abs(e["objective_monte_carlo"] - e["objective"]) < 4 * e["objective_monte_carlo_stderr"]
    assert os.path.getsize(tmp_path / "eval" / "evaluation.png") > 10_000


def test_resume_continues_like_an_uninterrupted_run(cli, tmp_path):
    a = cli("train.py", "algo.iterations=16", "hydra.run.dir=a")
    b = cli("train.py", "algo.iterations=8", "hydra.run.dir=b")
    c = cli("train.py", f"resume={tmp_path / 'b' / 'checkpoint.pt'}", "algo.iterations=16", "hydra.run.dir=c")
    assert a.returncode == b.returncode == c.returncode == 0, c.stderr
    assert "resumed from" in c.stderr and "at iteration 8" in c.stderr
    ma, mc = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("a", "c"))
    assert mc["objective"] == ma["objective"] and mc["samples"] == ma["samples"]
    pa = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)["state"]["policy"]
    pc = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)["state"]["policy"]
    assert all(torch.equal(pa[k], pc[k]) for k in pa)


def test_resume_refuses_to_change_config_groups(cli, tmp_path):
    cli("train.py", "algo.iterations=2", "hydra.run.dir=a")
    r = cli("train.py", f"resume={tmp_path / 'a' / 'checkpoint.pt'}", "critic=exact", "hydra.run.dir=b")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("error: resume keeps")


def test_user_file_for_every_formulation(cli, tmp_path):
    for form in ("fe", "ihd", "ih"):
        path = tmp_path / f"{form}.npz"
        save_lmdp_file(str(path), grid_world(5, 5, layout="rooms", formulation=form))
        extra = ["formulation.gamma=0.9"] if form == "ihd" else []
        r = cli("train.py", "problem=lmdp_file", f"problem.path={path}", f"formulation={form}", *extra,
                "critic=exact", "algo.iterations=30", f"hydra.run.dir={form}")
        assert r.returncode == 0, r.stderr
        m = json.loads((tmp_path / form / "metrics.json").read_text())
        assert m["relative_gap"] <= 1e-6


def _one_line_error(r):
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


def test_bad_problem_file_is_one_line_naming_array_and_state(cli, tmp_path):
    p = grid_world(4, 4, formulation="fe")
    save_lmdp_file(str(tmp_path / "ok.npz"), p)
    data = dict(np.load(tmp_path / "ok.npz"))
    data["P0_data"] = data["P0_data"].copy()
    row = 5
    data["P0_data"][int(data["P0_indptr"][row])] += 0.01
    np.savez(tmp_path / "bad.npz", **data)
    line = _one_line_error(cli("train.py", "problem=lmdp_file", f"problem.path={tmp_path / 'bad.npz'}"))
    assert "P0_data[5]" in line and "sums to" in line


def test_bad_gamma_and_missing_file_are_one_line(cli, tmp_path):
    line = _one_line_error(cli("train.py", "formulation=ihd", "formulation.gamma=1.0"))
    assert "formulation.gamma" in line
    line = _one_line_error(cli("train.py", "problem=lmdp_file", "problem.path=missing.npz"))
    assert "not found" in line


def test_bad_override_fails_before_any_work(cli, tmp_path):
    r = cli("train.py", "problem.width=wide")
    assert r.returncode != 0 and "could not be converted to Integer" in r.stderr
    assert not (tmp_path / "outputs").exists() or not glob.glob(str(tmp_path / "outputs" / "**" / "*.pt"),
                                                                  recursive=True)


def test_nan_stops_training_and_keeps_the_last_good_checkpoint(tmp_path):
    cfg = compose("algo.iterations=10", "checkpoint_every=3", "progress=false")
    trainer = build_trainer(cfg, str(tmp_path))
    real = trainer.train_step

    def poisoned(it):
        out = real(it)
        if it == 4:
            with torch.no_grad():
                trainer.policy.tilt.f[3] = float("nan")
        return out

    trainer.train_step = poisoned
    with pytest.raises(NonFiniteError, match="iteration 5.*parameter 0.*Last good checkpoint"):
        trainer.fit()
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ckpt["iteration"] == 3
    assert torch.isfinite(ckpt["state"]["policy"]["tilt.f"]).all()


def _scalar_steps(tb_dir, tag="objective"):
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    steps = []
    for f in sorted(glob.glob(os.path.join(str(tb_dir), "events.out.tfevents.*"))):
        for ev in EventFileLoader(f).Load():
            if ev.HasField("summary") and any(v.tag == tag for v in ev.summary.value):
                steps.append(ev.step)
    return steps


def test_resume_is_named_configured_and_logged_as_the_run_it_continues(cli, tmp_path):
    # a run that logged to iteration 8 but whose checkpoint is at 4 (as if killed after it)
    overrides = ["formulation=ihd", "formulation.gamma=0.9", "problem.height=4", "problem.width=4"]
    cfg = compose(*overrides, "algo.iterations=8", "checkpoint_every=4", "progress=false")
    trainer = build_trainer(cfg, str(tmp_path / "old"))
    trainer.overrides = overrides + ["algo.iterations=8", "checkpoint_every=4"]
    save = trainer.save

    def save_and_keep_the_first():
        save()
        if trainer.iteration == 4:
            os.replace(trainer.checkpoint_path, tmp_path / "old" / "at4.pt")
    trainer.save = save_and_keep_the_first
    trainer.fit()
    assert _scalar_steps(tmp_path / "old" / "tensorboard") == list(range(1, 9))

    r = cli("train.py", f"resume={tmp_path / 'old' / 'at4.pt'}", "algo.iterations=10", "progress=false")
    assert r.returncode == 0, r.stderr
    runs = glob.glob(str(tmp_path / "outputs" / "train" / "*" / "*"))
    assert len(runs) == 1 and os.path.basename(os.path.dirname(runs[0])) == "grid-ihd-actor_critic"
    saved = (tmp_path / runs[0] / ".hydra" / "config.yaml").read_text()
    assert "name: ihd" in saved and "gamma: 0.9" in saved and "height: 4" in saved
    # one curve: the old run's steps up to the checkpoint, then this run's, none twice
    assert _scalar_steps(os.path.join(runs[0], "tensorboard")) == list(range(1, 11))
    assert json.loads(open(os.path.join(runs[0], "metrics.json")).read())["iterations"] == 10


def test_resume_with_fewer_iterations_than_done_is_one_line_and_leaves_nothing(cli, tmp_path):
    r = cli("train.py", "algo.iterations=3", "hydra.run.dir=a", "progress=false")
    assert r.returncode == 0, r.stderr
    line = _one_line_error(cli("train.py", f"resume={tmp_path / 'a' / 'checkpoint.pt'}", "algo.iterations=2"))
    assert "algo.iterations gives 2 iterations" in line and "has done 3" in line
    assert not (tmp_path / "outputs").exists() or not glob.glob(str(tmp_path / "outputs" / "*" / "*" / "*"))
