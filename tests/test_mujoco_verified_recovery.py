"""Noise recovery beyond the exactly invertible class: the RK4 integrator, joint limits, contacts,
servos (bias terms) on tendons, each recovered from the states alone and verified by replay
(MuJoCoNMDP._replay_refine); what no input reproduces is refused in one line."""

import json
import textwrap

import mujoco
import numpy as np
import pytest
import torch

from nmdp_torch.errors import SimulationError, UserError
from nmdp_torch.problems.mujoco_nmdp import MuJoCoNMDP, load_mjcf

torch.set_num_threads(1)
D = torch.float64

# a cart-pole as dm_control writes it: RK4, a slider with a range limit, damping
RK4_CARTPOLE = """
<mujoco><option timestep="0.01" integrator="RK4"><flag contact="disable"/></option>
<default><joint damping="0.05"/></default>
<worldbody><body name="cart"><joint name="slider" type="slide" axis="1 0 0" limited="true" range="-.25 .25" damping="0.1"/>
<geom type="box" size=".2 .15 .1" mass="1"/>
<body name="pole"><joint name="hinge" type="hinge" axis="0 1 0"/>
<geom type="capsule" fromto="0 0 0 0 0 1" size=".045" mass=".1"/></body></body></worldbody>
<actuator><motor joint="slider" gear="10" ctrlrange="-1 1" ctrllimited="true"/></actuator></mujoco>"""

# a two-link finger that strikes a fixed box: contacts (Euler), two motors, one joint limit
CONTACT_ARM = """
<mujoco><option timestep="0.01"/>
<worldbody><geom name="wall" type="box" pos="0.45 0 0" size=".05 .3 .3"/>
<body><joint name="a" type="hinge" axis="0 1 0" limited="true" range="-2 2" damping="0.05"/>
<geom type="capsule" fromto="0 0 0 .3 0 0" size=".03" mass=".3"/>
<body pos=".3 0 0"><joint name="b" type="hinge" axis="0 1 0" damping="0.05"/>
<geom type="capsule" fromto="0 0 0 .3 0 0" size=".03" mass=".2"/></body></body></worldbody>
<actuator><motor joint="a" ctrlrange="-1 1"/><motor joint="b" ctrlrange="-1 1"/></actuator></mujoco>"""

# a point mass moved by position servos through fixed tendons (bias terms, tendon transmission),
# implicitfast, with a limit on one slide
SERVO_TENDONS = """
<mujoco><option timestep="0.02" integrator="implicitfast"><flag contact="disable"/></option>
<worldbody><body><joint name="x" type="slide" axis="1 0 0" limited="true" range="-.3 .3" damping="1"/>
<joint name="y" type="slide" axis="0 1 0" damping="1"/>
<geom type="sphere" size=".05" mass=".5"/></body></worldbody>
<tendon><fixed name="t1"><joint joint="x" coef="1"/><joint joint="y" coef="0.5"/></fixed>
<fixed name="t2"><joint joint="x" coef="-0.5"/><joint joint="y" coef="1"/></fixed></tendon>
<actuator><position tendon="t1" kp="4" ctrlrange="-1 1"/><position tendon="t2" kp="4" kv="0.5" ctrlrange="-1 1"/></actuator>
</mujoco>"""


def problem(tmp_path, xml, name, **kw):
    path = tmp_path / f"{name}.xml"
    path.write_text(xml)
    cost = lambda q, v, u: (q ** 2).sum(-1) + 0.01 * (u ** 2).sum(-1)
    return MuJoCoNMDP(load_mjcf(str(path)), cost, horizon=kw.pop("horizon", 60), sigma=kw.pop("sigma", 0.3), **kw)


def rollouts(p, k=40, seed=0, scale=3.0):
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(p.n, p.m, generator=g, dtype=D)
    noise = p.sample_noise(g, k)
    return p.rollout(lambda s, t: p.squash(scale * torch.sin(s) @ W), noise), noise


def constraint_rows(p, traj) -> int:
    """How many visited states have an active constraint row (limit or contact)."""
    d = mujoco.MjData(p.model)
    count = 0
    for q, v in zip(traj.qpos.reshape(-1, p.nq).numpy(), traj.qvel.reshape(-1, p.nv).numpy()):
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(p.model, d)
        count += d.nefc > 0
    return count


@pytest.mark.parametrize("xml,name,tol", [(RK4_CARTPOLE, "rk4_cartpole", 1e-9),
                                          (CONTACT_ARM, "contact_arm", 1e-8),
                                          (SERVO_TENDONS, "servo_tendons", 1e-9)])
@pytest.mark.parametrize("actuator", ["linear", "tanh"])
def test_recovery_from_states_is_exact_beyond_the_invertible_class(tmp_path, xml, name, tol, actuator):
    p = problem(tmp_path, xml, name, actuator=actuator)
    assert not p.exact_inverse
    traj, noise = rollouts(p)
    assert constraint_rows(p, traj) >= 5        # the limits / contacts really act along the rollouts
    u, miss = p.recover(traj, residual=True)
    assert miss.max() < 1e-10
    assert ((u - traj.applied).abs() / (1 + traj.applied.abs())).max() < tol
    # ε = u_max atanh(u/u_max) − u_c amplifies an error in u by 1/(1 − (u/u_max)²) near saturation
    slope = 1.0 if p.u_max is None else 1 - (traj.applied / p.u_max) ** 2
    assert ((p.recover_noise(traj) - noise).abs() * slope / (1 + noise.abs())).max() < tol
    assert torch.allclose(p.cost(traj), p.cost(traj, recover=True), atol=1e-8, rtol=0)


def test_constrained_models_run_their_solver_to_convergence(tmp_path):
    p = problem(tmp_path, CONTACT_ARM, "arm")
    assert p.model.opt.tolerance <= 1e-12 and p.model.opt.iterations >= 100
    free = problem(tmp_path, RK4_CARTPOLE.replace(' limited="true" range="-.25 .25"', ''), "free_cart")
    assert free.model.opt.tolerance == mujoco.MjModel.from_xml_string("<mujoco/>").opt.tolerance


def test_a_transition_no_input_produces_is_refused_in_one_line(tmp_path):
    p = problem(tmp_path, RK4_CARTPOLE, "cart")
    traj, _ = rollouts(p, k=5)
    bad = traj.qvel.clone()
    bad[:, 7, 1] += 1e-3                        # the unactuated pole: no force on the cart does this
    _, miss = p.recover(traj.qpos, bad, residual=True)
    # x_7 enters two transitions: 6 -> 7 and 7 -> 8
    assert miss[:, 6:8].min() > 1e-6 and miss[:, :6].max() < 1e-10 and miss[:, 8:].max() < 1e-10
    with pytest.raises(SimulationError, match="reproduced by no input") as e:
        p.recover(traj.qpos, bad)
    assert "\n" not in str(e.value) and "10 of 300 transitions" in str(e.value)


def test_what_cannot_be_recovered_is_refused_in_one_line(tmp_path):
    cases = [
        (RK4_CARTPOLE.replace('type="slide" axis="1 0 0"', 'type="free"').replace(
            ' limited="true" range="-.25 .25"', ''), "is free: only hinge and slide"),
        (RK4_CARTPOLE.replace('<motor joint="slider" gear="10"', '<general joint="slider" dyntype="filter" dynprm="0.1"'),
         "activation dynamics"),
        (RK4_CARTPOLE.replace('integrator="RK4"', 'integrator="RK4" noslip_iterations="5"'), "noslip"),
    ]
    for i, (xml, match) in enumerate(cases):
        with pytest.raises(UserError, match=match) as e:
            problem(tmp_path, xml, f"case{i}")
        assert "\n" not in str(e.value)
    # every integrator MuJoCo has is recovered (RK4 by replay); one it may add later is refused
    model = load_mjcf("cartpole")
    model.opt.integrator = 9
    with pytest.raises(UserError, match=r"integrator #9 is not supported") as e:
        MuJoCoNMDP(model, lambda q, v, u: q.sum(-1), horizon=5)
    assert "\n" not in str(e.value)


def test_the_first_guess_far_outside_the_basin_is_found(tmp_path):
    """Deep in a slider limit under RK4, inverse dynamics on an Euler copy misses the input by
    several times the command range and a plain Gauss–Newton stalls at a non-solution; the beam
    search finds the input that replays the step exactly."""
    p = problem(tmp_path, RK4_CARTPOLE, "deep", sigma=0.5, horizon=150)
    traj, _ = rollouts(p, k=100, seed=0, scale=6.0)
    f = p.generalized_forces(traj.qpos, traj.qvel)
    first = f @ p.B_pinv.T
    far = ((first - traj.applied).abs() > 1.0).sum()
    assert far > 0
    u, miss = p.recover(traj, residual=True)
    assert miss.max() < 1e-10 and (u - traj.applied).abs().max() < 1e-8


def test_a_dm_control_style_model_trains_through_the_cli(tmp_path):
    from conftest import run_cli
    (tmp_path / "cart.xml").write_text(RK4_CARTPOLE)
    (tmp_path / "costs.py").write_text(textwrap.dedent("""
        import torch
        def upright(q, v, u):
            return (1 - torch.cos(q[..., 1])) + 0.1 * q[..., 0] ** 2 + 0.01 * u[..., 0] ** 2
    """))
    run = tmp_path / "run"
    r = run_cli("train.py", "problem=mujoco", f"problem.model={tmp_path / 'cart.xml'}",
                f"problem.cost={tmp_path / 'costs.py'}:upright", "problem.horizon=40", "problem.sigma=0.05",
                "problem.init_qpos=[0.0,3.14159]", "algo=nmdp_reinforce", "algo.iterations=4",
                "algo.num_rollouts=16", "algo.ls_rollouts=2", f"hydra.run.dir={run}", cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["iterations"] == 4 and np.isfinite(metrics["noiseless_cost"])


def test_only_periodic_hinges_are_wrapped_by_the_lmdp(tmp_path):
    """Wrapping a hinge with a limit, a spring or a position servo by 2π would change its dynamics."""
    from nmdp_torch.problems.mujoco_lmdp import MuJoCoLMDP
    xml = """<mujoco><option timestep="0.01"><flag contact="disable"/></option><worldbody>
    <body><joint name="free" type="hinge" axis="0 1 0"/><geom type="capsule" fromto="0 0 0 0 0 -.3" size=".02" mass=".2"/>
    <body pos="0 0 -.3"><joint name="spring" type="hinge" axis="0 1 0" stiffness="2"/>
    <geom type="capsule" fromto="0 0 0 0 0 -.3" size=".02" mass=".2"/>
    <body pos="0 0 -.3"><joint name="limit" type="hinge" axis="0 1 0" range="-4 4" limited="true"/>
    <geom type="capsule" fromto="0 0 0 0 0 -.3" size=".02" mass=".2"/>
    <body pos="0 0 -.3"><joint name="servo" type="hinge" axis="0 1 0"/>
    <geom type="capsule" fromto="0 0 0 0 0 -.3" size=".02" mass=".2"/></body></body></body></body></worldbody>
    <actuator><motor joint="free"/><position joint="servo" kp="3"/></actuator></mujoco>"""
    path = tmp_path / "chain.xml"
    path.write_text(xml)
    p = MuJoCoNMDP(load_mjcf(str(path)), lambda q, v, u: (q ** 2).sum(-1), horizon=5)
    assert p.hinge.tolist() == [True] * 4 and p.periodic.tolist() == [True, False, False, False]
    lmdp = MuJoCoLMDP(load_mjcf(str(path)), lambda q, v: (q ** 2).sum(-1), sigma0=0.3)
    assert lmdp.hinge[:4].tolist() == [True, False, False, False]


def test_relative_user_files_are_stored_absolute_so_a_checkpoint_evaluates_anywhere(tmp_path):
    from conftest import run_cli
    work = tmp_path / "work"
    (work / "models").mkdir(parents=True)
    (work / "models" / "cart.xml").write_text(RK4_CARTPOLE)
    (work / "costs.py").write_text("def c(q, v, u):\n    return (q ** 2).sum(-1) + 0.01 * (u ** 2).sum(-1)\n")
    run = tmp_path / "run"
    r = run_cli("train.py", "problem=mujoco", "problem.model=models/cart.xml", "problem.cost=costs.py:c",
                "problem.horizon=10", "algo.iterations=1", "algo.num_rollouts=4", "algo.ls_rollouts=2",
                f"hydra.run.dir={run}", cwd=str(work))
    assert r.returncode == 0, r.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = run_cli("evaluate.py", f"checkpoint={run / 'checkpoint.pt'}", "num_rollouts=4",
                f"hydra.run.dir={tmp_path / 'eval'}", cwd=str(elsewhere))
    assert r.returncode == 0, r.stderr
    r = run_cli("train.py", f"resume={run / 'checkpoint.pt'}", "algo.iterations=2",
                f"hydra.run.dir={tmp_path / 'resumed'}", cwd=str(elsewhere))
    assert r.returncode == 0, r.stderr


def test_a_cost_that_writes_its_inputs_or_is_negative_under_gauss_newton_is_refused(tmp_path):
    def writes(q, v, u):
        q[..., 0] = 0.0                           # would corrupt the trajectory's own states
        return (q ** 2).sum(-1)
    with pytest.raises(UserError, match="modifies its input qpos in place") as e:
        MuJoCoNMDP(load_mjcf("cartpole"), writes, horizon=5)
    assert "\n" not in str(e.value)
    from test_finite_horizon_trainer import compose_task
    from nmdp_torch.trainers import build_trainer
    (tmp_path / "neg.py").write_text("def neg(q, v, u):\n    return -(q ** 2).sum(-1) - 1\n")
    trainer = build_trainer(compose_task("cartpole", f"problem.cost={tmp_path / 'neg.py'}:neg", "problem.horizon=10",
                                         "algo.num_rollouts=6", "algo.ls_rollouts=2"), str(tmp_path))
    with pytest.raises(UserError, match=r"algo=gauss_newton needs a path cost S\(X\) >= 0") as e:
        trainer.train_step(1)
    assert "\n" not in str(e.value)
