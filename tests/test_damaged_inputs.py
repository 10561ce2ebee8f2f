"""Inputs the examples never use, each refused in one line with nothing lost: checkpoints
whose contents (not just their archive) are damaged, MJCF models whose actuators cannot carry
independent noise, user functions that misbehave only in the middle of a run, problem files
with complex or text arrays, horizons that cannot fit in memory, and allocations that fail."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from conftest import run_cli
from nmdp_torch.checkpoint import load_checkpoint
from nmdp_torch.errors import ProblemError, UserError

ARM = """<mujoco><option timestep="0.01"/>
<worldbody><body><joint name="h" type="hinge" axis="0 1 0" damping="0.1"/>
<geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.05" mass="1"/>
<body pos="0 0 -0.5"><joint name="h2" type="hinge" axis="0 1 0"/>
<geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.05" mass="1"/></body></body></worldbody>
<actuator>{actuators}</actuator></mujoco>"""


def one_line(r, status=2):
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip() and not ln.startswith("run dir")]
    assert r.returncode == status, r.stderr
    assert "Traceback" not in r.stderr and len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


# ---------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def good_checkpoint(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    r = run_cli("train.py", "algo.iterations=2", "problem.height=4", "problem.width=4", "hydra.run.dir=a", cwd=str(d))
    assert r.returncode == 0, r.stderr
    return d / "a" / "checkpoint.pt"


def _damaged(ckpt: dict, how: str) -> dict:
    c = copy.deepcopy(ckpt)
    if how == "no state":
        del c["state"]
    elif how == "negative iteration":
        c["iteration"] = -5
    elif how == "config not a mapping":
        c["config"] = "garbage"
    elif how == "config without groups":
        c["config"] = "seed: 0\n"
    elif how == "NaN parameters":
        c["state"]["policy"]["tilt.f"] = torch.full_like(c["state"]["policy"]["tilt.f"], float("nan"))
    elif how == "overrides not strings":
        c["overrides"] = [1, 2]
    elif how == "complex parameters":     # load_state_dict would drop the imaginary part silently
        c["state"]["policy"]["tilt.f"] = c["state"]["policy"]["tilt.f"].to(torch.complex128)
    return c


@pytest.mark.parametrize("how, message", [
    ("no state", "no 'state' entry"), ("negative iteration", "'iteration' is -5"),
    ("config not a mapping", "config names no problem"), ("config without groups", "config names no problem"),
    ("NaN parameters", "NaN in state/policy/tilt.f"), ("overrides not strings", "'overrides' holds"),
    ("complex parameters", "a complex tensor at state/policy/tilt.f"),
])
def test_a_checkpoint_with_damaged_contents_is_refused_in_one_line(good_checkpoint, tmp_path, how, message):
    ckpt = torch.load(good_checkpoint, weights_only=True)
    path = tmp_path / "bad.pt"
    torch.save(_damaged(ckpt, how), path)
    with pytest.raises(UserError, match="damaged checkpoint") as e:
        load_checkpoint(str(path))
    assert message in str(e.value) and "\n" not in str(e.value)


def test_a_state_that_does_not_fit_its_config_is_one_line_for_evaluate_and_resume(good_checkpoint, tmp_path):
    ckpt = torch.load(good_checkpoint, weights_only=True)
    wrong = copy.deepcopy(ckpt)
    f = wrong["state"]["policy"]["tilt.f"]
    wrong["state"]["policy"]["tilt.f"] = torch.zeros(f.numel() + 3, dtype=f.dtype)
    torch.save(wrong, tmp_path / "shape.pt")
    line = one_line(run_cli("evaluate.py", f"checkpoint={tmp_path / 'shape.pt'}", cwd=str(tmp_path)))
    assert "does not fit the trainer built from its own config" in line and "size mismatch for tilt.f" in line
    line = one_line(run_cli("train.py", f"resume={tmp_path / 'shape.pt'}", "algo.iterations=4", cwd=str(tmp_path)))
    assert "size mismatch" in line
    # the good one still resumes
    r = run_cli("train.py", f"resume={good_checkpoint}", "algo.iterations=3", "hydra.run.dir=b", cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr


# ---------------------------------------------------------------------- MuJoCo models
@pytest.mark.parametrize("actuators, message", [
    ('<motor joint="h" ctrlrange="-2 2"/><motor joint="h" gear="2" ctrlrange="-2 2"/>',
     "actuator #1 drives the same direction as #0"),
    ('<motor joint="h" gear="0" ctrlrange="-2 2"/>', "actuator #0 exerts no force at qpos0"),
    # a clamped force loses the noise: the state no longer tells how large the input was
    ('<motor joint="h" ctrlrange="-2 2" forcelimited="true" forcerange="-1 1"/>',
     r"actuator #0 clamps its force to forcerange \[-1, 1\]"),
])
def test_actuators_that_cannot_carry_independent_noise_are_named(tmp_path, actuators, message):
    from nmdp_torch.problems.mujoco_nmdp import MuJoCoNMDP, load_mjcf
    path = tmp_path / "arm.xml"
    path.write_text(ARM.format(actuators=actuators))
    with pytest.raises(UserError, match=message):
        MuJoCoNMDP(load_mjcf(str(path)), lambda q, v, u: (q ** 2).sum(-1), horizon=5, sigma=0.5)


def test_a_joint_that_clamps_actuator_force_is_refused(tmp_path):
    from nmdp_torch.problems.mujoco_nmdp import MuJoCoNMDP, load_mjcf
    path = tmp_path / "arm.xml"
    path.write_text(ARM.format(actuators='<motor joint="h" ctrlrange="-2 2"/>').replace(
        'name="h" type="hinge"', 'name="h" type="hinge" actuatorfrclimited="true" actuatorfrcrange="-1 1"'))
    with pytest.raises(UserError, match="joint h clamps the actuator force"):
        MuJoCoNMDP(load_mjcf(str(path)), lambda q, v, u: (q ** 2).sum(-1), horizon=5, sigma=0.5)


def test_an_mjcf_parse_error_says_where(tmp_path):
    from nmdp_torch.problems.mujoco_nmdp import load_mjcf
    path = tmp_path / "cut.xml"
    path.write_text(ARM.format(actuators='<motor joint="h"/>')[:200])
    with pytest.raises(UserError, match="Line number=") as e:
        load_mjcf(str(path))
    assert "\n" not in str(e.value)


# ---------------------------------------------------------------------- user functions
def test_a_user_function_misbehaving_mid_run_is_one_line():
    from nmdp_torch.problems.mujoco_nmdp import guard_user_function
    q, v, u = (torch.zeros(4, 7, k, dtype=torch.float64) for k in (2, 2, 1))

    def raises(q, v, u):
        raise RuntimeError("boom\nsecond line")
    with pytest.raises(UserError, match=r"problem.cost failed during the run on a batch of shape \(4, 7\): "
                                        r"RuntimeError: boom$"):
        guard_user_function(raises, "problem.cost")(q, v, u)
    with pytest.raises(UserError, match=r"batch shape \(4, 7\) of its inputs, got \(4, 7, 1\)"):
        guard_user_function(lambda q, v, u: q[..., :1], "problem.cost")(q, v, u)
    with pytest.raises(UserError, match="real numbers, got torch.complex128"):
        guard_user_function(lambda q, v, u: q.sum(-1).to(torch.complex128), "problem.cost")(q, v, u)
    with pytest.raises(UserError, match="bool tensor, got torch.float64"):
        guard_user_function(lambda q, v: q.sum(-1), "problem.terminal", boolean=True)(q, v)
    def nan_at_one_state(q, v, u):
        c = q.sum(-1).clone()
        c[2, 5] = float("nan")
        return c
    q2 = q.clone()
    q2[2, 5] = torch.tensor([0.25, -1.5], dtype=torch.float64)
    # named with the state it came from, not later as a NaN loss of the trainer
    with pytest.raises(UserError, match=r"problem.cost returned nan during the run at qpos=\[0.25, -1.5\], "
                                        r"qvel=\[0.0, 0.0\], ctrl=\[0.0\]: it must be finite"):
        guard_user_function(nan_at_one_state, "problem.cost")(q2, v, u)
    with pytest.raises(UserError, match=r"problem.q returned -inf during the run at qpos=.*qvel=.*finite"):
        guard_user_function(lambda q, v: q.sum(-1) - float("inf"), "problem.q")(q, v)
    out = guard_user_function(lambda q, v, u: q.sum(-1).long(), "problem.cost")(q, v, u)
    assert out.dtype is torch.float64
    w = torch.ones(2, dtype=torch.float64, requires_grad=True)    # trajectory optimisation differentiates
    guard_user_function(lambda q, v, u: (q * w).sum(-1), "problem.cost")(q, v, u).sum().backward()
    assert w.grad is not None


def test_a_cost_that_raises_mid_run_stops_train_py_in_one_line(tmp_path):
    (tmp_path / "costs.py").write_text(
        "import torch\n"
        "def c(qpos, qvel, ctrl):\n"
        "    if qpos.shape[0] > 2:\n"
        "        raise ValueError('not on a batch of rollouts')\n"
        "    return (qpos ** 2).sum(-1)\n")
    r = run_cli("train.py", "problem=mujoco", "problem.model=pendulum", "problem.cost=costs.py:c",
                "problem.horizon=10", "algo.iterations=2", "algo.num_rollouts=8", cwd=str(tmp_path))
    line = one_line(r)
    assert "problem.cost failed during the run" in line and "ValueError: not on a batch of rollouts" in line


# ---------------------------------------------------------------------- problem files
def _lmdp_arrays():
    n = 4
    return dict(P0_indptr=np.array([0, 2, 4, 6, 7]), P0_indices=np.array([0, 1, 1, 2, 2, 3, 3]),
                P0_data=np.array([.5, .5, .5, .5, .5, .5, 1.]), q=np.ones(n), mu0=np.full(n, .25),
                terminal=np.array([False, False, False, True]))


@pytest.mark.parametrize("key, value, message", [
    ("q", np.ones(4) + 1j, "q: must hold real numbers, got dtype complex128"),
    ("features", np.array([["a"]] * 4), "features: must hold real numbers, got dtype <U1"),
    ("mu0", np.ones(4, bool), "mu0: must hold real numbers, got dtype bool"),
])
def test_lmdp_files_with_complex_or_text_arrays_are_refused(tmp_path, key, value, message):
    from nmdp_torch.problems.lmdp_file import load_lmdp_file
    arrays = _lmdp_arrays()
    load_lmdp_file(_save(tmp_path / "ok.npz", arrays)).validate("fe")
    arrays[key] = value
    with pytest.raises(ProblemError, match=message):
        load_lmdp_file(_save(tmp_path / "bad.npz", arrays))


def _save(path, arrays):
    np.savez(path, **arrays)
    return str(path)


def test_an_lds_horizon_that_cannot_fit_in_memory_is_refused_before_building_it(tmp_path):
    from nmdp_torch.problems.lds import load_lds_file, scalar_example
    n, p = 3, 2
    arrays = dict(A=np.eye(n) * 0.9, B=np.ones((n, p)), Sigma=np.eye(p), m0=np.ones(n), S0=np.eye(n),
                  T=np.array(10 ** 12), Q=np.eye(n), R=np.eye(p), QT=np.eye(n))
    with pytest.raises(ProblemError, match="this machine has"):
        load_lds_file(_save(tmp_path / "long.npz", arrays))
    with pytest.raises(ProblemError, match="this machine has"):
        scalar_example(horizon=10 ** 12)


def test_an_allocation_that_fails_is_one_line_not_a_traceback(tmp_path):
    # 10⁶ × 10⁶ cells: numpy refuses the allocation outright (7 TB) on any machine
    r = run_cli("train.py", "problem.height=1000000", "problem.width=1000000", "algo.iterations=1", cwd=str(tmp_path))
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[-1].startswith("error: out of memory") and "smaller" in lines[-1]


def test_ppo_minibatch_fits_any_horizon_by_default():
    """frames_per_batch = num_envs × horizon: 100 × 15 = 1500 is no multiple of a fixed 1000
    (refused before); the default is now the largest divisor up to 1000."""
    from omegaconf import OmegaConf
    from nmdp_torch.trainers.ppo import minibatch_size
    assert minibatch_size(OmegaConf.create({"minibatch": None}), 15000) == 1000   # the old default where it fit
    assert minibatch_size(OmegaConf.create({"minibatch": None}), 1500) == 750
    assert minibatch_size(OmegaConf.create({"minibatch": None}), 7 * 11) == 77
    assert minibatch_size(OmegaConf.create({"minibatch": 300}), 1500) == 300


def test_first_exit_rollouts_that_never_exit_are_warned_about(tmp_path):
    """A ring whose states stay put 10³–10⁶ steps: rollouts of 200 steps almost never exit, the
    critic fits truncated returns and training gets worse; the run says so, once. The default
    grid, whose passive rollouts also start mostly unexited, is not warned about."""
    import scipy.sparse as sp
    from nmdp_torch.problems.lmdp_file import save_lmdp_file
    from nmdp_torch.problems.tabular import make_problem
    rng = np.random.default_rng(3)
    n = 15
    P = np.eye(n) + np.roll(np.eye(n), 1, 1) * 10.0 ** rng.uniform(-6, -3, n)[:, None] \
        + np.roll(np.eye(n), -1, 1) * 10.0 ** rng.uniform(-6, -3, n)[:, None]
    T = np.zeros(n, bool)
    T[7] = True
    P[T] = np.eye(n)[T]
    P /= P.sum(1, keepdims=True)
    save_lmdp_file(str(tmp_path / "lazy.npz"), make_problem(sp.csr_matrix(P), rng.uniform(50, 300, n),
                                                             np.full(n, 1 / n), T))
    r = run_cli("train.py", "problem=lmdp_file", f"problem.path={tmp_path / 'lazy.npz'}", "formulation=fe",
                "algo.iterations=12", "hydra.run.dir=lazy", cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("warning: for 10 iterations at most half of the rollouts reached a terminal") == 1
    r = run_cli("train.py", "algo.iterations=25", "hydra.run.dir=grid", cwd=str(tmp_path))
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr


def test_candidate_first_exit_rollouts_that_never_exit_are_warned_about(tmp_path, capsys):
    """The same warning on a MuJoCo first-exit LMDP (the candidate actor-critic): 5-step rollouts
    from the hanging cart-pole never reach the upright set, so the critic only sees truncated returns."""
    from conftest import compose
    from nmdp_torch.trainers import build_trainer
    cfg = compose("problem=cartpole_lmdp", "formulation=fe", "algo.horizon=5", "algo.num_trajectories=4",
                  "algo.iterations=12", "progress=false")
    trainer = build_trainer(cfg, str(tmp_path))
    for it in range(12):
        assert trainer.train_step(it)["exit_fraction"] == 0.0
    err = capsys.readouterr().err
    assert err.count("warning: for 10 iterations at most half of the rollouts reached a terminal state within "
                     "algo.horizon=5 steps") == 1, err


def test_a_diverging_step_is_one_line_not_a_page_of_mujoco_warnings(capfd):
    """MuJoCo prints a warning per diverging row (65 lines before the error on a cheetah batch)
    and resets the row, or zeroes a huge input, silently otherwise. The step collects its warnings:
    the error is one line naming MuJoCo's first, nothing is printed, and MuJoCo's handler is restored."""
    import mujoco
    import numpy as np
    from conftest import compose
    from nmdp_torch.errors import SimulationError
    from nmdp_torch.problems.mujoco_nmdp import build_mujoco_problem
    p = build_mujoco_problem(compose("problem=cartpole").problem)
    k = 64
    out = np.empty((k, 1, p.nstate))
    state = p.new_state(k)
    state[:, p.iv:p.iv + p.nv] = 1e12                       # far beyond what the timestep can follow
    with pytest.raises(SimulationError, match=r"reset a state to qpos0.*; MuJoCo: Nan, Inf or huge value"):
        p.step_inplace(state, np.zeros((k, 1, p.m)), out)
    with pytest.raises(SimulationError, match=r"zeroed an input.*MuJoCo: Nan, Inf or huge value in CTRL"):
        p.step_inplace(p.new_state(k), np.full((k, 1, p.m), 1e12), out)
    assert "WARNING" not in capfd.readouterr().out
    assert mujoco.get_mju_user_warning() is None
    p.step_inplace(p.new_state(k), np.zeros((k, 1, p.m)), out)      # a sane step still goes through


@pytest.mark.parametrize("problem", ["cartpole_lmdp", "pendulum_lmdp", "grid"])
@pytest.mark.parametrize("gamma", ["1.5", "1.0", "0.0", "-0.2"])
def test_discounting_outside_the_unit_interval_is_refused_for_every_problem(problem, gamma):
    """γ ∉ (0, 1) with formulation=ihd: one line before any work, on a table and on a continuous
    LMDP alike (cartpole_lmdp trained with γ = 1.5 for minutes, J growing to 1e87)."""
    from conftest import compose
    from nmdp_torch.config.validate import validate
    from nmdp_torch.errors import ConfigError
    with pytest.raises(ConfigError, match=r"formulation.gamma=.*must lie in \(0, 1\)"):
        validate(compose(f"problem={problem}", "formulation=ihd", f"formulation.gamma={gamma}"))
    validate(compose(f"problem={problem}", "formulation=ihd", "formulation.gamma=0.9"))


def test_a_non_finite_start_state_is_refused():
    from conftest import compose
    from nmdp_torch.errors import ConfigError
    from nmdp_torch.problems.mujoco_nmdp import build_mujoco_problem
    with pytest.raises(ConfigError, match=r"problem.init_qvel=\[inf, 0.0\]: every entry must be finite"):
        build_mujoco_problem(compose("problem=acrobot", "problem.init_qvel=[inf,0]").problem)
    with pytest.raises(ConfigError, match=r"problem.init_qpos=.*nan.*must be finite"):
        build_mujoco_problem(compose("problem=acrobot", "problem.init_qpos=[nan,0]").problem)


def test_a_run_stopped_after_a_checkpoint_says_the_checkpoint_is_kept(tmp_path):
    """A cost that fails only late in the run (here after its 6th call, in the second iteration) ends
    in one line that also says where the last checkpoint (iteration 1) is."""
    (tmp_path / "costs.py").write_text(
        "calls = [0]\n"
        "def c(qpos, qvel, ctrl):\n"
        "    calls[0] += 1\n"
        "    if calls[0] > 6:\n"
        "        raise ValueError('late failure')\n"
        "    return (qpos ** 2).sum(-1)\n")
    r = run_cli("train.py", "problem=mujoco", "problem.model=pendulum", "problem.cost=costs.py:c",
                "problem.horizon=10", "algo.iterations=5", "algo.num_rollouts=8", "checkpoint_every=1", "progress=false",
                "hydra.run.dir=run", cwd=str(tmp_path))
    line = one_line(r)
    assert "ValueError: late failure" in line, line
    assert line.endswith(f"(the run's last checkpoint is kept: {tmp_path / 'run' / 'checkpoint.pt'})"), line
    assert torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["iteration"] >= 1
    # the same folder again, failing validation: the checkpoint there is the earlier run's, not this one's
    line = one_line(run_cli("train.py", "problem=mujoco", "problem.model=pendulum", "problem.cost=costs.py:c",
                            "problem.sigma=-1", "hydra.run.dir=run", cwd=str(tmp_path)))
    assert line == "error: problem.sigma=-1: must be > 0", line


def test_a_user_function_non_finite_at_the_start_state_names_the_state():
    from nmdp_torch.problems.mujoco_nmdp import check_user_function
    q, v, u = (torch.zeros(2, 3, k, dtype=torch.float64) for k in (2, 2, 1))
    with pytest.raises(UserError, match=r"problem.cost returned nan at the start state at qpos=\[0.0, 0.0\]"):
        check_user_function("problem.cost", lambda q, v, u: q.sum(-1) / 0.0 * 0.0, (q, v, u))


def test_a_resumed_run_survives_an_unreadable_tensorboard_file_in_the_old_folder(tmp_path, capsys):
    # resume copies the old run's curve; an event file that cannot be opened (here a directory of
    # that name) ended the resumed run in an IsADirectoryError traceback
    from torch.utils.tensorboard import SummaryWriter

    from nmdp_torch.logger import RunLogger
    old = tmp_path / "old"
    w = SummaryWriter(str(old / "tensorboard"))
    for step in (1, 2, 3):
        w.add_scalar("objective", float(step), step)
    w.close()
    (old / "tensorboard" / "events.out.tfevents.0.broken").mkdir()
    log = RunLogger(str(tmp_path / "new"), start_step=2, progress=False)
    assert log.continue_from(str(old)) == 2              # the readable file's steps 1 and 2
    assert "events.out.tfevents.0.broken cannot be read" in capsys.readouterr().err


def test_a_run_folder_stands_for_its_checkpoint_in_evaluate_and_resume(good_checkpoint, tmp_path):
    # "checkpoint not found: RUN_DIR" was all a run folder got; a folder without one is one line
    import json

    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    run = good_checkpoint.parent
    r = run_cli("evaluate.py", f"checkpoint={run}", "num_rollouts=20", "hydra.run.dir=ev", cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "ev" / "metrics.json").read_text())["checkpoint"] == str(good_checkpoint)
    r = run_cli("train.py", f"resume={run}", "algo.iterations=3", "hydra.run.dir=res", cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    steps = {e.step for f in (tmp_path / "res" / "tensorboard").iterdir()
             for e in EventFileLoader(str(f)).Load() if e.HasField("summary")}
    assert steps == {1, 2, 3}                         # the old run's curve was found beside its checkpoint
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="empty is a folder without a checkpoint.pt: give a checkpoint file or a run"):
        load_checkpoint(str(tmp_path / "empty"))


@pytest.mark.parametrize("override", ["problem.model=~/robot.xml", "problem.model=a(b).xml"])
def test_an_override_hydra_cannot_parse_is_named_with_how_to_quote_it(override, capsys):
    # Hydra said only "LexerNoViableAltException: ..." or "mismatched input '.' expecting <EOF>"
    import os

    from nmdp_torch.cli import check_composes
    train = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "train.py")
    with pytest.raises(SystemExit) as e:
        check_composes([train, "problem=mujoco", override, "problem.cost=c.py:f"], "train")
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    key, value = override.split("=")
    assert err.startswith(f"error: cannot parse the override '{override}' (") and "\n" not in err
    assert err.endswith(f"""quote a value with special characters, e.g. '{key}="{value}"'""")


def test_metrics_json_is_strict_json_with_non_finite_numbers_as_null(tmp_path):
    # a first-exit certificate with no exited path has bias inf; Python wrote it as Infinity
    import json
    import math

    import torch

    from nmdp_torch.checkpoint import write_json
    path = str(tmp_path / "metrics.json")
    write_json(path, {"bias": math.inf, "nan": float("nan"), "t": torch.tensor([1.0, math.inf]),
                      "s": torch.tensor(2.5), "nested": [{"x": -math.inf}], "ok": 3, "name": "a"})
    text = open(path).read()
    assert "Infinity" not in text and "NaN" not in text
    got = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict constant {c}"))
    assert got == {"bias": None, "nan": None, "t": [1.0, None], "s": 2.5, "nested": [{"x": None}], "ok": 3, "name": "a"}
