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
    # not a terminal: progress lines with elapsed time and ETA, and the same lines in train.log
    progress = [ln for ln in r.stderr.splitlines() if ln.startswith("[")]
    assert [ln.split("]")[0] for ln in progress] == ["[1/12", "[10/12", "[12/12"]
    assert all("elapsed" in ln and "ETA" in ln for ln in progress)
    log = (run / "train.log").read_text()
    assert all(ln in log for ln in progress) and "done: objective=" in log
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


@pytest.mark.parametrize("overrides, says", [
    (["algo.lr_typo=1"], "Could not override 'algo.lr_typo'"),                # a key no schema has
    (["problem.width=wide"], "'wide' of type 'str' could not be converted to Integer"),
    (["problem=nope"], "Could not find 'problem/nope'; options: acrobot, acrobot_lmdp"),
    # a problem config's own algo settings under another algorithm
    (["problem=pendulum_lmdp", "algo=gauss_newton"],
     "problem=pendulum_lmdp sets algo.network_dtype for its own algorithm algo=candidate_actor_critic, "
     "which algo=gauss_newton does not have"),
])
def test_a_config_hydra_cannot_compose_is_one_line(cli, tmp_path, overrides, says):
    line = _one_line_error(cli("train.py", *overrides))
    assert says in line, line
    assert not (tmp_path / "outputs").exists()


def test_evaluate_config_errors_are_one_line(cli, tmp_path):
    line = _one_line_error(cli("evaluate.py", "checkpoint=x.pt", "num_rollouts=many"))
    assert "could not be converted to Integer" in line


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

    def keep_the_first_checkpoint(trainer, iteration, metrics):
        if iteration == 5:   # checkpoint.pt is still iteration 4's (the next is written at 8)
            os.replace(trainer.checkpoint_path, tmp_path / "old" / "at4.pt")
    trainer.fit(callbacks=keep_the_first_checkpoint)
    assert _scalar_steps(tmp_path / "old" / "tensorboard") == list(range(1, 9))

    # naming the checkpoint's own formulation again is allowed (another one is refused, above)
    r = cli("train.py", f"resume={tmp_path / 'old' / 'at4.pt'}", "formulation=ihd", "algo.iterations=10",
            "progress=false")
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


def test_every_numeric_schema_field_has_a_range():
    import typing

    from nmdp_torch.config import GROUPS, EvaluateConfig, TrainConfig
    from nmdp_torch.config.validate import RANGES
    numeric = (int, float, typing.Optional[int], typing.Optional[float], typing.List[int],
               typing.Optional[typing.List[typing.List[int]]])
    missing = []
    schemas = [("", TrainConfig), ("", EvaluateConfig)]
    schemas += [(f"{g}.", s if isinstance(s, type) else type(s)) for g, m in GROUPS.items() for s in m.SCHEMAS.values()]
    for prefix, cls in schemas:
        for f, t in typing.get_type_hints(cls).items():
            if t in numeric and f"{prefix}{f}" not in RANGES:
                missing.append(f"{prefix}{f}")
    assert not missing, f"add ranges to nmdp_torch/config/validate.py: {missing}"


@pytest.mark.parametrize("overrides,message", [
    (["algo.iterations=-1"], "algo.iterations=-1: must be >= 1"),
    (["problem.height=-3"], "problem.height=-3: must be >= 1"),
    (["problem.height=0"], "problem.height=0: must be >= 1"),
    (["problem.height=1", "problem.width=1"], "a grid needs at least 2 cells"),
    (["problem=random_graph", "problem.n=0"], "problem.n=0: must be >= 2"),
    (["problem=random_graph", "problem.n=3", "problem.num_terminal=3"], "problem.num_terminal=3: must be in [1,"),
    (["problem=lmdp_file"], "problem.path is required"),
    (["policy=mlp", "policy.hidden=[4,0]"], "policy.hidden=[4, 0]: every entry must be >= 1"),
    (["critic.lam=1.5"], "critic.lam=1.5: must be in [0, 1]"),
    (["formulation.gamma=nan"], "formulation.gamma=nan: must be finite"),
    (["problem=pendulum", "algo.ls_factor=1"], "algo.ls_factor=1.0: must be > 1"),
    (["formulation=ih", "algo.horizon=40", "algo.burn_in=50"], "algo.burn_in=50 must be < algo.horizon=40"),
    (["problem=pendulum_lmdp", "formulation=ih", "algo.horizon=100"], "algo.burn_in=100 must be < algo.horizon=100"),
])
def test_out_of_range_values_are_named_with_their_range(overrides, message):
    from nmdp_torch.config.validate import validate
    from nmdp_torch.errors import ConfigError
    with pytest.raises(ConfigError) as e:
        validate(compose(*overrides))
    assert message in str(e.value)


def test_default_configs_validate():
    from nmdp_torch.config.validate import validate
    required = {"lmdp_file": ["problem.path=x.npz"], "lds_file": ["problem.path=x.npz"],
                "mujoco": ["problem.model=cartpole", "problem.cost=nmdp_torch.problems.tasks:cartpole_swing_up"],
                "mujoco_lmdp": ["problem.model=cartpole", "problem.q=nmdp_torch.problems.lmdp_tasks:cartpole_q"]}
    for group, option in OPTIONS:
        validate(compose(f"{group}={option}", *(required.get(option, []) if group == "problem" else [])))


@pytest.mark.parametrize("overrides,expect", [
    (["algo.iterations=-1"], "algo.iterations=-1: must be >= 1"),
    (["problem=lmdp_file"], "problem.path is required"),
    (["problem=pendulum_lmdp", "policy=table"], "policy=table does not apply to problem=pendulum_lmdp"),
])
def test_bad_values_stop_the_cli_with_one_line_and_no_run_folder(cli, tmp_path, overrides, expect):
    line = _one_line_error(cli("train.py", *overrides))
    assert expect in line
    assert not (tmp_path / "outputs").exists(), list((tmp_path / "outputs").rglob("*"))


def test_damaged_checkpoints_say_what_is_wrong_in_one_line(cli, tmp_path):
    from nmdp_torch.checkpoint import load_checkpoint
    from nmdp_torch.errors import UserError
    r = cli("train.py", "algo.iterations=2", "problem.height=4", "problem.width=4", "hydra.run.dir=a")
    assert r.returncode == 0, r.stderr
    good = (tmp_path / "a" / "checkpoint.pt").read_bytes()
    (tmp_path / "truncated.pt").write_bytes(good[: len(good) // 2])
    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    (tmp_path / "empty.pt").write_bytes(b"")
    torch.save({"model": torch.nn.Linear(2, 2)}, tmp_path / "pickled.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    cases = {"truncated.pt": "truncated checkpoint", "random.pt": "not a checkpoint written by this program",
             "empty.pt": "empty file", "pickled.pt": "not a checkpoint written by this program",
             "foreign.pt": "not a checkpoint written by this program"}
    for name, message in cases.items():
        with pytest.raises(UserError) as e:
            load_checkpoint(str(tmp_path / name))
        assert str(e.value).startswith(f"{tmp_path / name}: {message}") and "\n" not in str(e.value)
        assert "weights_only" not in str(e.value)
    line = _one_line_error(cli("evaluate.py", f"checkpoint={tmp_path / 'truncated.pt'}"))
    assert "truncated checkpoint" in line
    line = _one_line_error(cli("train.py", f"resume={tmp_path / 'random.pt'}"))
    assert "not a checkpoint written by this program" in line


def test_damaged_npz_files_say_what_is_wrong(tmp_path):
    from nmdp_torch.errors import UserError
    from nmdp_torch.problems.files import read_npz
    save_lmdp_file(str(tmp_path / "ok.npz"), grid_world(3, 3, formulation="fe"))
    good = (tmp_path / "ok.npz").read_bytes()
    (tmp_path / "text.npz").write_text("P0 = [[1, 0], [0, 1]]\n")
    (tmp_path / "cut.npz").write_bytes(good[: len(good) // 2])
    np.save(tmp_path / "one.npy", np.zeros(3))
    os.replace(tmp_path / "one.npy", tmp_path / "one.npz")
    np.savez(tmp_path / "objects.npz", q=np.array([{"a": 1}], dtype=object))
    cases = {"text.npz": "not an npz archive (it is text)", "cut.npz": "truncated or damaged npz archive",
             "one.npz": "not an npz archive (it is a single .npy array", "objects.npz": "pickled"}
    assert set(read_npz(str(tmp_path / "ok.npz"))) >= {"q", "mu0"}
    for name, message in cases.items():
        with pytest.raises(UserError) as e:
            read_npz(str(tmp_path / name))
        assert message in str(e.value) and str(tmp_path / name) in str(e.value), str(e.value)


def test_progress_bar_on_a_terminal_and_lines_with_eta_otherwise(tmp_path, capsys, caplog, monkeypatch):
    import logging

    from nmdp_torch.logger import RunLogger, progress
    logger = RunLogger(str(tmp_path), log_every=5, total=10, bar=True, keys=("objective",))
    with caplog.at_level(logging.INFO, logger="nmdp_torch"):
        for step in range(1, 11):
            logger.log({"objective": 1.0 / step}, step)
        logger.close()
    err = capsys.readouterr().err
    assert "10/10" in err and "objective=0.1" in err and "it/s" in err     # tqdm's bar, with its ETA
    assert "[5/10] elapsed" in caplog.text and "[10/10] elapsed" in caplog.text   # the log keeps lines
    # not a terminal, slow iterations: a line at least every LINE_AT_LEAST_EVERY_S, not only every log_every
    import nmdp_torch.logger as logger_module
    monkeypatch.setattr(logger_module, "LINE_AT_LEAST_EVERY_S", 0.0)
    slow = RunLogger(str(tmp_path / "slow"), log_every=100, total=3, bar=False, keys=("objective",))
    for step in (1, 2, 3):
        slow.log({"objective": 1.0}, step)
    slow.close()
    assert [ln.split("]")[0] for ln in capsys.readouterr().err.splitlines()] == ["[1/3", "[2/3", "[3/3"]
    assert sum(1 for _ in progress(range(4), 4, "evaluation", every_s=0.0)) == 4
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("evaluation")]
    assert lines == [f"evaluation: {i}/4, " + lines[i - 1].split(", ", 1)[1] for i in (1, 2, 3)]
    assert all("ETA" in ln for ln in lines)


def test_help_explains_groups_options_and_docs(cli):
    r = cli("train.py", "--help")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "schema/" not in out and "Docs: README.md" in out
    for group in GROUPS:
        options = sorted(o for g, o in OPTIONS if g == group)
        lines = [ln for ln in out.splitlines() if ln.strip().startswith(group + " ")]
        assert len(lines) == 1, (group, lines)                      # each group once
        if group != "formulation":
            assert lines[0].rstrip().endswith(", ".join(options)), lines[0]
    for option in ("seed=", "algo.iterations=", "resume=", "hydra/launcher=", "torchrun"):
        assert option in out
    r = cli("evaluate.py", "--help")
    assert r.returncode == 0 and "checkpoint=PATH" in r.stdout and "num_rollouts" in r.stdout


def test_done_line_prints_what_is_known(tmp_path, capsys):
    from nmdp_torch.trainers.base import report
    for problem, expect in (("problem=lds", "no exact optimum"), ("problem=lds_ring", "riccati_lower_bound=")):
        extra = ["problem.n=4"] if problem == "problem=lds_ring" else []
        trainer = build_trainer(compose(problem, *extra, "algo.iterations=3", "progress=false"), str(tmp_path / problem))
        report(trainer, trainer.fit())
        done = next(ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("done:"))
        assert "None" not in done and "objective=" in done and expect in done, done


def test_resume_with_a_setting_that_changes_the_state_names_that_setting(cli, tmp_path):
    """Resuming with an override that changes the state's shapes (here the grid's size) names the
    override, instead of calling the checkpoint damaged."""
    r = cli("train.py", "algo.iterations=2", "problem.height=4", "problem.width=4", "hydra.run.dir=first")
    assert r.returncode == 0, r.stderr
    line = _one_line_error(cli("train.py", "resume=first/checkpoint.pt", "algo.iterations=3", "problem.width=5",
                               "hydra.run.dir=second"))
    assert line.startswith("error: resume with problem.width=5: the checkpoint's state does not fit"), line
    assert "damaged" not in line
