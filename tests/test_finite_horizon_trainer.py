"""The finite-horizon trainer family on the pendulum: every algorithm runs, learns, resumes,
and the command line trains and evaluates."""

import json
import math
import os
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir

from nmdp_torch import config
from nmdp_torch.checkpoint import load_checkpoint
from nmdp_torch.errors import ConfigError
from nmdp_torch.trainers import build_trainer

torch.set_num_threads(1)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
config.register()


def make_cfg(*overrides):
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        return compose("train", overrides=["problem=pendulum", "progress=false", *overrides])


def compose_task(task, *overrides):
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        return compose("train", overrides=[f"problem={task}", "progress=false", *overrides])


def test_problem_pendulum_picks_its_defaults():
    cfg = make_cfg()
    assert cfg.algo.name == "nmdp_reinforce" and cfg.policy.name == "rbf"
    assert config.value(cfg.formulation.name) == "fh" and cfg.critic.name == "none"
    assert (cfg.problem.dt, cfg.problem.horizon, cfg.problem.sigma, cfg.problem.u_max) == (0.05, 100, 0.5, 5.0)
    assert make_cfg("algo=pi2").algo.name == "pi2"       # the command line still wins


@pytest.mark.parametrize("overrides", [
    ["algo=nmdp_reinforce"],
    ["algo=nmdp_reinforce", "algo.linesearch=noiseless"],
    ["algo=nmdp_reinforce", "algo.linesearch=none", "algo.causal=false", "algo.baseline=mean"],
    ["algo=gauss_newton"],
    ["algo=pi2", "algo.form=paper"],
    ["algo=pi2", "algo.form=reference", "algo.linesearch=none"],
    ["algo=pi2", "algo.form=reference", "policy.time_varying=true"],
    ["algo=reinforce"],
    ["algo=nmdp_reinforce", "policy=pendulum_mlp"],
    ["algo=pi2", "policy=pendulum_mlp"],
    ["algo=pi2", "algo.form=reference", "policy=pendulum_mlp"],   # the Jacobian form, any policy
    ["algo=nmdp_reinforce", "policy=mujoco_mlp", "problem.actuator=tanh"],
])
def test_every_algorithm_takes_finite_steps(tmp_path, overrides):
    cfg = make_cfg(*overrides, "algo.num_rollouts=8", "algo.iterations=2", "algo.ls_rollouts=2",
                   "problem.horizon=30")
    trainer = build_trainer(cfg, str(tmp_path))
    theta0 = trainer.theta.detach().clone()
    scalars = [trainer.train_step(i) for i in range(2)]
    for s in scalars:
        assert all(math.isfinite(v) for v in s.values()), s
        assert {"noiseless_cost", "noisy_cost", "grad_norm", "step_size", "steps_per_s"} <= set(s)
    assert torch.isfinite(trainer.theta).all()
    a = cfg.algo
    # every line-search candidate inside the trust region is rolled out (at least one, at most all)
    per_iter = lambda n: 8 * 30 + {"noiseless": n * 30, "crn": (n + 1) * a.ls_rollouts * 30,
                                   "none": 0}[config.value(a.linesearch)]
    tried = [s["ls_tried"] for s in scalars]
    assert all((1 <= n <= a.ls_candidates) == (config.value(a.linesearch) != "none") for n in tried)
    assert trainer.samples == sum(per_iter(n) for n in tried)
    moved = not torch.equal(trainer.theta.detach(), theta0)
    assert moved or all(s["step_size"] == 0 for s in scalars)
    # the logged noiseless cost is the current policy's
    assert trainer.current_noiseless_cost() == pytest.approx(scalars[-1]["noiseless_cost"], abs=1e-12)


def test_bad_configs_fail_with_one_line_errors(tmp_path):
    with pytest.raises(ConfigError, match="formulation=fh"):
        build_trainer(make_cfg("formulation=fe"), str(tmp_path))
    with pytest.raises(ConfigError, match="2-D state"):      # the RBF grid is laid over (α, ω)
        build_trainer(compose_task("cartpole", "policy=rbf"), str(tmp_path))
    with pytest.raises(ConfigError, match="num_rollouts"):
        build_trainer(make_cfg("algo.num_rollouts=1"), str(tmp_path))
    with pytest.raises(ConfigError, match="sigma"):
        build_trainer(make_cfg("problem.sigma=-1"), str(tmp_path))
    with pytest.raises(Exception):            # enum checked at composition
        make_cfg("algo=pi2", "algo.form=sideways")


def test_nmdp_reinforce_learns_to_swing_up(tmp_path):
    """40 default iterations take the noiseless cost from hanging (≈10) to a swing-up (< 5)."""
    cfg = make_cfg("algo.iterations=40")
    trainer = build_trainer(cfg, str(tmp_path))
    start = trainer.noiseless_cost
    for i in range(40):
        trainer.train_step(i)
    assert start > 9.5 and trainer.noiseless_cost < 5.0


@pytest.mark.slow
def test_default_run_reaches_within_5_percent_of_the_dp_optimum(tmp_path):
    cfg = make_cfg()
    trainer = build_trainer(cfg, str(tmp_path))
    metrics = trainer.fit()
    assert metrics["noiseless_cost"] <= 1.05 * metrics["optimum"]


def test_resume_repeats_the_uninterrupted_run(tmp_path):
    over = ["algo.num_rollouts=10", "problem.horizon=40", "checkpoint_every=2", "algo.ls_rollouts=3"]
    straight = build_trainer(make_cfg(*over, "algo.iterations=4"), str(tmp_path / "a"))
    m1 = straight.fit()
    first = build_trainer(make_cfg(*over, "algo.iterations=2"), str(tmp_path / "b"))
    first.fit()
    ckpt = load_checkpoint(os.path.join(tmp_path / "b", "checkpoint.pt"))
    second = build_trainer(make_cfg(*over, "algo.iterations=4"), str(tmp_path / "c"))
    second.restore(ckpt)
    m2 = second.fit()
    assert torch.equal(straight.theta, second.theta)
    assert m1["noiseless_cost"] == m2["noiseless_cost"] and m1["env_steps"] == m2["env_steps"]


def test_cli_train_then_evaluate(tmp_path):
    env = {**os.environ, "PYTHONPATH": ROOT}
    run = tmp_path / "run"
    r = subprocess.run([sys.executable, "train.py", "problem=pendulum", "algo.iterations=3",
                        "algo.num_rollouts=10", "algo.ls_rollouts=2", f"hydra.run.dir={run}"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    metrics = json.loads((run / "metrics.json").read_text())
    for key in ("noiseless_cost", "optimum", "iterations", "env_steps", "wall_time_s"):
        assert key in metrics
    assert metrics["iterations"] == 3 and metrics["optimum"] == pytest.approx(3.4903, abs=1e-3)
    assert os.listdir(run / "tensorboard")
    out = tmp_path / "eval"
    r = subprocess.run([sys.executable, "evaluate.py", f"checkpoint={run / 'checkpoint.pt'}",
                        "num_rollouts=50", f"hydra.run.dir={out}"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    ev = json.loads((out / "metrics.json").read_text())
    assert ev["noiseless_cost"] == pytest.approx(metrics["noiseless_cost"], abs=1e-12)
    assert ev["noisy_cost_se"] > 0 and ev["num_rollouts"] == 50
    assert (out / "pendulum.png").stat().st_size > 10000
    if str(ev["animation"]).startswith("skipped"):
        assert "no offscreen OpenGL backend" in ev["animation"]
    else:
        assert (out / "pendulum.gif").stat().st_size > 1000
    # bad input: one line, exit status 2
    r = subprocess.run([sys.executable, "train.py", "problem=pendulum", "formulation=fe",
                        f"hydra.run.dir={tmp_path / 'bad'}"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("error: ")


PPO_SMALL = ["algo=ppo", "algo.num_envs=4", "algo.frames_per_batch=400", "algo.minibatch=100",
             "algo.epochs=2", "problem.horizon=100"]


def test_ppo_trains_from_the_same_initial_policy_and_resumes(tmp_path):
    fh = build_trainer(make_cfg(), str(tmp_path / "fh"))
    ppo = build_trainer(make_cfg(*PPO_SMALL, "algo.env_steps=800"), str(tmp_path / "a"))
    assert torch.equal(ppo.policy.theta, fh.theta)            # same random initial policy
    assert ppo.noiseless_cost == fh.noiseless_cost
    assert ppo.total_iterations == 2
    m = ppo.fit()
    assert m["env_steps"] == 800 and m["iterations"] == 2 and math.isfinite(m["noiseless_cost"])
    assert not torch.equal(ppo.policy.theta, fh.theta)
    half = build_trainer(make_cfg(*PPO_SMALL, "algo.env_steps=400"), str(tmp_path / "b"))
    half.fit()
    resumed = build_trainer(make_cfg(*PPO_SMALL, "algo.env_steps=800"), str(tmp_path / "c"))
    resumed.restore(load_checkpoint(os.path.join(tmp_path / "b", "checkpoint.pt")))
    m2 = resumed.fit()
    assert torch.allclose(resumed.policy.theta, ppo.policy.theta, atol=1e-12, rtol=0)
    assert m2["noiseless_cost"] == pytest.approx(m["noiseless_cost"], abs=1e-9)


def test_noiseless_line_search_is_monotone_in_the_noiseless_cost(tmp_path):
    """The paper's protocol: a step is taken only if the noiseless cost drops."""
    trainer = build_trainer(make_cfg("algo.linesearch=noiseless", "algo.num_rollouts=20"), str(tmp_path))
    costs = [trainer.noiseless_cost]
    for i in range(6):
        s = trainer.train_step(i)
        costs.append(s["noiseless_cost"])
        assert (s["step_size"] > 0) == (costs[-1] < costs[-2])
    assert all(b <= a for a, b in zip(costs, costs[1:])) and costs[-1] < costs[0]


@pytest.mark.parametrize("task", ["cartpole", "arm2"])
@pytest.mark.parametrize("overrides", [
    ["algo=nmdp_reinforce"],
    ["algo=gauss_newton"],
    ["algo=pi2", "algo.form=paper"],
    ["algo=pi2", "algo.form=reference"],
    ["algo=reinforce"],
    ["algo=nmdp_reinforce", "problem.actuator=tanh", "policy.time_varying=true"],
])
def test_every_algorithm_runs_on_mujoco_tasks(tmp_path, task, overrides):
    """The shipped tasks (cart-pole: under-actuated; arm2: m = 2) with the default MLP policy."""
    cfg = compose_task(task, *overrides, "algo.num_rollouts=6", "algo.ls_rollouts=2", "problem.horizon=12")
    trainer = build_trainer(cfg, str(tmp_path))
    assert trainer.policy.m == trainer.problem.m == (2 if task == "arm2" else 1)
    for i in range(2):
        s = trainer.train_step(i)
        assert all(math.isfinite(v) for v in s.values()), s
    assert torch.isfinite(trainer.theta).all()


@pytest.mark.parametrize("task", ["cartpole", "arm2"])
def test_ppo_runs_on_mujoco_tasks(tmp_path, task):
    cfg = compose_task(task, "algo=ppo", "algo.num_envs=4", "algo.frames_per_batch=48", "algo.minibatch=24",
                       "algo.epochs=1", "algo.env_steps=96", "problem.horizon=12")
    trainer = build_trainer(cfg, str(tmp_path))
    m = trainer.fit()
    assert m["env_steps"] == 96 and m["iterations"] == 2 and math.isfinite(m["noiseless_cost"])


def test_user_model_and_cost_file_through_the_cli(tmp_path):
    """problem=mujoco with the user's own MJCF and cost file; bad inputs give one-line errors."""
    from conftest import run_cli
    xml = tmp_path / "slider.xml"
    xml.write_text("""<mujoco><option timestep="0.05"><flag contact="disable"/></option>
      <worldbody><body><joint name="x" type="slide" axis="1 0 0" damping="0.5"/>
      <geom type="box" size=".1 .1 .1" mass="1" contype="0" conaffinity="0"/></body></worldbody>
      <actuator><motor joint="x" ctrlrange="-2 2"/></actuator></mujoco>""")
    (tmp_path / "costs.py").write_text("def reach(q, v, u):\n    return (q[..., 0] - 1) ** 2 + 0.01 * u[..., 0] ** 2\n")
    base = ["problem=mujoco", f"problem.model={xml}", "problem.horizon=20", "problem.sigma=0.3",
            "algo.iterations=3", "algo.num_rollouts=8", "algo.ls_rollouts=2"]
    run = tmp_path / "run"
    r = run_cli("train.py", *base, f"problem.cost={tmp_path / 'costs.py'}:reach", f"hydra.run.dir={run}",
                cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    metrics = json.loads((run / "metrics.json").read_text())
    for key in ("noiseless_cost", "env_steps", "iterations", "wall_time_s"):
        assert key in metrics
    assert metrics["iterations"] == 3 and metrics["optimum"] is None
    r = run_cli("evaluate.py", f"checkpoint={run / 'checkpoint.pt'}", "num_rollouts=20",
                f"hydra.run.dir={tmp_path / 'eval'}", cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    ev = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert ev["noiseless_cost"] == pytest.approx(metrics["noiseless_cost"], abs=1e-12) and ev["noisy_cost_se"] > 0
    assert (tmp_path / "eval" / "slider.png").stat().st_size > 5000
    for over, message in [(f"problem.cost={tmp_path / 'costs.py'}:nope", "has no function 'nope'"),
                          (f"problem.model={tmp_path / 'none.xml'}", "no MJCF file")]:
        r = run_cli("train.py", *base, f"problem.cost={tmp_path / 'costs.py'}:reach", over,
                    f"hydra.run.dir={tmp_path / 'bad'}", cwd=str(tmp_path))
        last = r.stderr.strip().splitlines()[-1]
        assert r.returncode == 2 and last.startswith("error: ") and message in last, r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("task,target", [
    ("cartpole", 1.05),
    pytest.param("acrobot", 1.10, marks=pytest.mark.xfail(
        strict=True, reason="the acrobot default ends in a local optimum, 1.28 × reference on seed 0 (1.25, 1.29 on "
                            "seeds 1, 2; 600 iterations: 1.28; README)")),
])
def test_default_mujoco_task_reaches_its_target(tmp_path, task, target):
    """The default run (Gauss–Newton, 200 iterations, seed 0) against the trajopt reference
    (~2 min each on a quiet core). Seeds 1, 2: cart-pole 1.013, 1.006 (README)."""
    metrics = build_trainer(compose_task(task), str(tmp_path)).fit()
    assert metrics["noiseless_cost"] <= target * metrics["optimum"]


# a user's point mass: one slide joint, one motor with ctrlrange ±1, the tanh actuator, noise
# s.d. σ/√dt = 2.2 against u_max = 1 (a reach-and-stop cost; trajopt optimum ≈ 1.10, start 2.62)
POINT_MASS = """<mujoco><option timestep="0.05"><flag contact="disable"/></option>
<worldbody><body><joint name="x" type="slide" axis="1 0 0"/>
<geom type="box" size=".1 .1 .1" mass="1" contype="0" conaffinity="0"/></body></worldbody>
<actuator><motor joint="x" ctrlrange="-1 1"/></actuator></mujoco>"""


def point_mass(tmp_path, *overrides):
    tmp_path.mkdir(parents=True, exist_ok=True)
    (tmp_path / "mass.xml").write_text(POINT_MASS)
    (tmp_path / "reach.py").write_text(
        "def reach(q, v, u):\n    return (q[..., 0] - 1) ** 2 + 0.1 * v[..., 0] ** 2 + 0.3 * u[..., 0] ** 2\n")
    return build_trainer(compose_task("mujoco", f"problem.model={tmp_path / 'mass.xml'}",
                                      f"problem.cost={tmp_path / 'reach.py'}:reach", "problem.horizon=40",
                                      "problem.sigma=0.5", "problem.actuator=tanh", "algo.num_rollouts=30",
                                      *overrides), str(tmp_path))


@pytest.mark.parametrize("overrides", [
    ["algo=nmdp_reinforce"],
    ["algo=gauss_newton"],
    ["algo=pi2", "algo.form=paper"],
    ["algo=pi2", "algo.form=reference"],
    ["algo=pi2", "algo.form=reference", "algo.linesearch=none"],
    ["algo=reinforce"],
    ["algo=nmdp_reinforce", "algo.linesearch=noiseless"],
])
def test_trust_region_keeps_every_algorithm_learning_on_a_saturating_user_model(tmp_path, overrides):
    """Every step stays within algo.max_kl, the squash slope stays near algo.min_slope or above
    (the floor holds on each batch's states; a new batch may visit a state a little deeper), the
    gradient never dies, and the noiseless cost falls by > 40 %. (Without the trust region
    NMDP-REINFORCE, PI² paper and REINFORCE reach slope 0 and a gradient of exactly 0 by
    iteration 2, see below.)"""
    trainer = point_mass(tmp_path, *overrides)
    a, start = trainer.cfg.algo, trainer.noiseless_cost
    for i in range(12):
        s = trainer.train_step(i)
        assert s["step_kl"] <= a.max_kl * (1 + 1e-9) and s["min_slope"] >= 0.1 * a.min_slope, (i, s)
        assert s["grad_norm"] > 1e-8 and math.isfinite(s["grad_norm"]), (i, s)
    assert start > 2.5 and trainer.noiseless_cost < 0.6 * start


def test_without_the_trust_region_a_long_first_step_kills_the_gradient(tmp_path):
    """What the trust region prevents: two long line-search steps (‖Δθ‖ = 4, from the ladder's
    longest candidates) drive the command into float64 saturation of the squash (slope 0); from
    then on every estimate of ∂/∂θ is exactly 0 and θ never moves again."""
    trainer = point_mass(tmp_path, "algo=nmdp_reinforce", "algo.max_kl=null", "algo.min_slope=null")
    steps = [trainer.train_step(i) for i in range(4)]
    assert steps[0]["step_size"] >= 2.0 and steps[1]["min_slope"] == 0.0
    assert steps[-1]["grad_norm"] == 0.0 and steps[-1]["step_size"] == 0.0


def test_trust_region_shortens_the_first_step(tmp_path):
    """The same first iteration with the trust region: the accepted step is shorter and its KL
    (the bound computed from the raw outputs) is at most max_kl; the bound is ≥ the exact KL of
    the commands, ½ Σ (Δu_c)²/Σ."""
    free = point_mass(tmp_path / "a", "algo.max_kl=null", "algo.min_slope=null")
    bounded = point_mass(tmp_path / "b", "algo.max_kl=0.05")
    s_free, theta0 = free.train_step(0), bounded.theta.detach().clone()
    batch = bounded.collect(0)
    s = bounded.train_step(0)
    assert 0 < s["step_size"] < s_free["step_size"] and 0 < s["step_kl"] <= 0.05
    k, T, _ = batch.applied.shape
    x, t = batch.traj.state[:, :T], torch.arange(T).expand(k, T)
    with torch.no_grad():
        du = bounded.policy.command(x, t) - bounded.policy.command(x, t, theta=theta0.expand(k, -1))
    exact = float((0.5 * du ** 2 / bounded.problem.noise_std ** 2).sum(-1).mean())
    assert 0 < exact <= s["step_kl"] * (1 + 1e-12)
