"""Candidate next states from 1 + m MuJoCo steps per state (problems/input_affine.py, docs/MATH.md §7a):
equal to the full steps on every shipped LMDP model, refused where a step is not affine in the input
(tanh actuators, contacts, joint limits), a wrong affine answer caught by the real-step check, a
diverged candidate an error, and the trainer's iteration unchanged."""

from __future__ import annotations

import math

import mujoco
import mujoco.rollout
import numpy as np
import pytest
import torch

from nmdp_torch.errors import SimulationError
from nmdp_torch.problems.input_affine import InputAffineStep, input_affine_reason
from nmdp_torch.problems.mujoco_lmdp import MuJoCoLMDP
from nmdp_torch.problems.mujoco_nmdp import MuJoCoNMDP, load_mjcf
from nmdp_torch.problems.pendulum import wrap_angle
from nmdp_torch.problems.pendulum_lmdp import PendulumLMDP

D = torch.float64
TOL = 1e-9       # relative to max(1, |x'|), the path's own check


def zero_q(qpos, qvel):
    return qpos[..., 0] * 0


LMDPS = {
    "pendulum_lmdp": lambda affine: PendulumLMDP(affine=affine),
    "pendulum": lambda affine: MuJoCoLMDP(load_mjcf("pendulum"), zero_q, sigma0=2.0, dt=0.05, affine=affine),
    "cartpole": lambda affine: MuJoCoLMDP(load_mjcf("cartpole"), zero_q, sigma0=1.5, affine=affine),
    "acrobot": lambda affine: MuJoCoLMDP(load_mjcf("acrobot"), zero_q, sigma0=1.0, affine=affine),
    "arm2": lambda affine: MuJoCoLMDP(load_mjcf("arm2"), zero_q, sigma0=[1.0, 0.5], affine=affine),   # m = 2
}


def state_error(a: torch.Tensor, b: torch.Tensor, hinge: torch.Tensor) -> float:
    """Max |a − b| (hinge angles compared modulo 2π) relative to max(1, |b|)."""
    d = torch.where(hinge, wrap_angle(a - b), a - b)
    return float((d.abs().amax(-1) / b.abs().amax(-1).clamp(min=1)).max())


@pytest.mark.parametrize("name", list(LMDPS))
@pytest.mark.parametrize("scheme,M", [("random", 16), ("gauss_hermite", 16), ("cells", 64)])
def test_affine_candidates_equal_full_steps(name, scheme, M):
    fast, full = LMDPS[name](True), LMDPS[name](False)
    assert fast.candidate_step.enabled and not full.candidate_step.enabled
    n = fast.start.shape[0]
    hinge = getattr(fast, "hinge", torch.tensor([True, False]))
    x = torch.randn(60, n, generator=torch.Generator().manual_seed(0), dtype=D) * 1.5
    x[:, hinge] = wrap_angle(x[:, hinge])
    a = fast.candidates(x, scheme, M, torch.Generator().manual_seed(1))
    b = full.candidates(x, scheme, M, torch.Generator().manual_seed(1))
    assert fast.candidate_step.affine_batches == 1 and fast.candidate_step.full_batches == 0
    assert full.candidate_step.full_batches == 1
    assert torch.equal(a.log_base, b.log_base)
    assert state_error(a.next, b.next, hinge) < TOL
    assert torch.equal(a.next[:, hinge], wrap_angle(a.next[:, hinge]))      # wrapped as the full path
    # the unit-input rows themselves are real steps: the check saw rounding only
    assert fast.candidate_step.max_check_error < 1e-13


def test_models_whose_step_is_affine_and_those_refused():
    for name in ("pendulum", "cartpole", "acrobot", "arm2"):
        sim = MuJoCoNMDP(load_mjcf(name), lambda q, v, u: q[..., 0] * 0, horizon=1)
        assert input_affine_reason(sim.model) is None, name
        assert "tanh" in input_affine_reason(sim.model, "tanh")
    m = load_mjcf("arm2")                     # ctrlrange, and MuJoCo's clamping not switched off
    assert "clamped" in input_affine_reason(m)
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    assert "RK4" in input_affine_reason(m)
    assert "limits" in input_affine_reason(mujoco.MjModel.from_xml_string(LIMITED))
    assert "contacts" in input_affine_reason(mujoco.MjModel.from_xml_string(CONTACT))
    forced = mujoco.MjModel.from_xml_string(LIMITED.replace(' limited="true" range="-0.5 0.5"', "")
                                            .replace('gear="1"', 'gear="1" forcelimited="true" forcerange="-1 1"'))
    assert "forcerange" in input_affine_reason(forced)


# ---------------------------------------------------------------------- refusals and the fallback
LIMITED = """<mujoco><compiler angle="radian"/><option timestep="0.05" integrator="Euler"/>
  <worldbody><body><joint name="h" type="hinge" axis="0 1 0" limited="true" range="-0.5 0.5"/>
    <inertial pos="0 0 -1" mass="1" diaginertia="0.01 0.01 0.01"/></body></worldbody>
  <actuator><motor joint="h" gear="1"/></actuator></mujoco>"""

CONTACT = """<mujoco><option timestep="0.01" integrator="Euler"/>
  <worldbody><geom type="plane" size="1 1 0.1"/>
    <body pos="0 0 0.1"><joint name="z" type="slide" axis="0 0 1"/><geom type="sphere" size="0.1" mass="1"/></body>
  </worldbody><actuator><motor joint="z" gear="1"/></actuator></mujoco>"""


def raw_step(model):
    """A batched mj_step from (qpos, qvel) under ctrl, for models the problem classes refuse."""
    pool, data = mujoco.rollout.Rollout(nthread=0), [mujoco.MjData(model)]
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
    nstate, nq, nv = mujoco.mj_stateSize(model, full), model.nq, model.nv

    def step(x, u):
        k = x.shape[0]
        s = np.zeros((k, nstate))
        s[:, 1:1 + nq + nv] = x.numpy()
        out = np.empty((k, 1, nstate))
        pool.rollout([model] * k, data, s, np.ascontiguousarray(u.numpy().reshape(k, 1, -1)), nstep=1,
                     control_spec=mujoco.mjtState.mjSTATE_CTRL.value, state=out, skip_checks=True,
                     initial_warmstart=None, sensordata=np.empty((k, 1, 0)), chunk_size=None)
        return torch.from_numpy(out[:, 0, 1:1 + nq + nv].copy())
    return step


def reference(step, x, u):
    B, M, m = u.shape
    return step(x.repeat_interleave(M, 0), u.reshape(B * M, m)).reshape(B, M, -1)


# MuJoCo decides which constraints are active from the current state: past the limit, in contact
@pytest.mark.parametrize("xml,x", [(LIMITED, [[0.55, 0.0], [-0.6, 1.0], [0.0, 0.0]]),
                                   (CONTACT, [[-0.01, 0.0], [-0.005, -1.0], [0.5, 0.0]])])
def test_refused_models_step_fully_and_a_forced_affine_answer_is_caught(xml, x):
    model = mujoco.MjModel.from_xml_string(xml)
    step, x = raw_step(model), torch.tensor(x, dtype=D)
    u = torch.linspace(-100, 100, 16, dtype=D).expand(3, 16).unsqueeze(-1).contiguous()
    ref = reference(step, x, u)
    refused = InputAffineStep(step, 1, 1, 1, model.opt.timestep, 10.0, reason=input_affine_reason(model))
    assert not refused.enabled
    assert torch.equal(refused(x, u), ref) and refused.full_batches == 1 and refused.affine_batches == 0
    # told (wrongly) that the step is affine: the real steps of the check disagree -> full steps, for good
    forced = InputAffineStep(step, 1, 1, 1, model.opt.timestep, 10.0, reason=None)
    assert torch.equal(forced(x, u), ref)
    assert not forced.enabled and "differed" in forced.reason
    assert torch.equal(forced(x, u), ref) and forced.affine_batches == 0


def test_tanh_actuators_step_fully():
    """The input map u_max tanh(·/u_max) is not affine: refused, and the answer is the full steps'."""
    sim = MuJoCoNMDP(load_mjcf("pendulum"), lambda q, v, u: q[..., 0] * 0, horizon=1, actuator="tanh", u_max=3.0)
    step = lambda x, e: torch.cat(sim.step(x[:, :1], x[:, 1:], sim.apply(e)), -1)
    st = InputAffineStep(step, 1, 1, 1, sim.dt, 2.0, reason=input_affine_reason(sim.model, sim.actuator))
    assert not st.enabled and "tanh" in st.reason
    x = torch.tensor([[0.3, 1.0], [2.0, -3.0]], dtype=D)
    e = torch.randn(2, 8, 1, generator=torch.Generator().manual_seed(0), dtype=D) * 4
    assert torch.equal(st(x, e), reference(step, x, e))
    forced = InputAffineStep(step, 1, 1, 1, sim.dt, 2.0, reason=None)     # the check catches it too
    assert torch.equal(forced(x, e), reference(step, x, e)) and not forced.enabled


@pytest.mark.parametrize("name", ["pendulum_lmdp", "acrobot"])
def test_a_diverged_candidate_is_an_error(name):
    """MuJoCo would reset such a state to qpos0: the affine path refuses it as the full step does
    (the pendulum's own step does not check, the affine path does)."""
    p = LMDPS[name](True)
    n, m = p.start.shape[0], getattr(p, "m", 1)
    x = p.initial_states(3)
    u = torch.zeros(3, 8, m, dtype=D)
    u[1, 5] = 1e13                       # |qacc| beyond mjMAXVAL
    st = p.candidate_step
    with pytest.raises(SimulationError, match="integration diverged"):
        st(x, u)
    unchecked = InputAffineStep(st.step, st.nq, st.nv, st.m, st.dt, st.scale, checks=0)
    with pytest.raises(SimulationError, match="integration diverged"):
        unchecked(x, u)
    u[1, 5] = float("nan")
    with pytest.raises(SimulationError, match="integration diverged"):
        unchecked(x, u)
    sane = unchecked(x, torch.ones(3, 8, m, dtype=D))          # sane inputs still step
    assert sane.shape == (3, 8, n) and torch.isfinite(sane).all()


# ---------------------------------------------------------------------- the trainer
@pytest.mark.parametrize("problem,form", [("pendulum_lmdp", "ihd"), ("pendulum_lmdp", "fe"), ("cartpole_lmdp", "ihd")])
def test_trainer_steps_equal_with_and_without_the_affine_path(tmp_path, problem, form):
    """Two iterations (the second with a non-zero tilt) in float64: the same rollouts, objective,
    gradient and parameters to rounding."""
    from conftest import compose
    from nmdp_torch.trainers import build_trainer
    base = [f"problem={problem}", f"formulation={form}", "algo.num_trajectories=8", "algo.horizon=40",
            "algo.candidates=8", "critic.epochs=2", "algo.network_dtype=float64"]
    fast = build_trainer(compose(*base), str(tmp_path / "a"))
    full = build_trainer(compose(*base), str(tmp_path / "b"))
    full.problem.candidate_step.disable("test: full steps")
    assert fast.problem.candidate_step.enabled
    for it in range(2):
        a, b = fast.train_step(it), full.train_step(it)
        assert a["objective"] == pytest.approx(b["objective"], rel=1e-10, abs=1e-12), it
        assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-8), it
        pa = torch.cat([p.detach().reshape(-1) for p in fast.params])
        pb = torch.cat([p.detach().reshape(-1) for p in full.params])
        assert float((pa - pb).abs().max()) < 1e-8 * max(1.0, float(pb.abs().max())), it
    assert fast.problem.candidate_step.affine_batches > 0 and fast.problem.candidate_step.full_batches == 0
    assert full.problem.candidate_step.affine_batches == 0
