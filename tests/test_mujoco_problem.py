"""Any MuJoCo model as an NMDP: noise recovery by inverse dynamics, the tanh actuator, the
unclipped noise, one-line errors, observations, the EnvBase, the NMDP-REINFORCE estimator."""

import math
import os
import textwrap
from functools import partial

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from nmdp_torch.errors import UserError
from nmdp_torch.policies.state import StateMLP
from nmdp_torch.problems import tasks
from nmdp_torch.problems.mujoco_env import MuJoCoEnv
from nmdp_torch.problems.mujoco_nmdp import MuJoCoNMDP, load_function, load_mjcf

torch.set_num_threads(1)
D = torch.float64

SHIPPED = {  # model: (cost, terminal, command bound override)
    "pendulum": (tasks.pendulum_swing_up, None, 5.0),
    "cartpole": (tasks.cartpole_swing_up, None, None),
    "acrobot": (tasks.acrobot_swing_up, None, None),
    "arm2": (tasks.arm2_reach, tasks.arm2_terminal, None),
}


def shipped(name, horizon=30, **kw):
    cost, term, bound = SHIPPED[name]
    return MuJoCoNMDP(load_mjcf(name), cost, terminal_cost=term, command_bound=bound, horizon=horizon,
                      model_name=name, **kw)


def random_policy_rollout(p, k=20, seed=0, scale=3.0):
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(p.n, p.m, generator=g, dtype=D)
    noise = p.sample_noise(g, k)
    return p.rollout(lambda s, t: p.squash(scale * torch.sin(s) @ W), noise), noise


# a damped, implicit-integrated, three-joint model with two actuators (m = 2 < nv = 3)
THREE_LINK = """
<mujoco><option timestep="0.01" integrator="{integrator}"><flag contact="disable"/></option>
<worldbody><body><joint name="s" type="slide" axis="1 0 0" damping="0.3"/>
<geom type="box" size=".1 .1 .1" mass="1" contype="0" conaffinity="0"/>
<body><joint name="h1" type="hinge" axis="0 1 0" damping="0.1" armature="0.01"/>
<geom type="capsule" fromto="0 0 0 0 0 -.5" size=".03" mass=".4" contype="0" conaffinity="0"/>
<body pos="0 0 -.5"><joint name="h2" type="hinge" axis="0 1 0" stiffness="0.5"/>
<geom type="capsule" fromto="0 0 0 0 0 -.5" size=".03" mass=".3" contype="0" conaffinity="0"/>
</body></body></body></worldbody>
<actuator><motor joint="s" gear="2" ctrlrange="-3 3"/><motor joint="h2" gear="0.5" ctrlrange="-2 2"/></actuator>
</mujoco>"""


def three_link(tmp_path, integrator="Euler", **kw):
    path = tmp_path / f"three_{integrator}.xml"
    path.write_text(THREE_LINK.format(integrator=integrator))
    cost = lambda q, v, u: (q ** 2).sum(-1) + 0.1 * (u ** 2).sum(-1)
    return MuJoCoNMDP(load_mjcf(str(path)), cost, horizon=25, sigma=[0.3, 0.7], **kw)


# ---------------------------------------------------------------------- noise recovery
@pytest.mark.parametrize("name", list(SHIPPED))
@pytest.mark.parametrize("actuator", ["linear", "tanh"])
def test_noise_recovery_is_exact_on_every_shipped_model(name, actuator):
    p = shipped(name, actuator=actuator)
    traj, noise = random_policy_rollout(p)
    u, residual = p.recover(traj, residual=True)
    assert (u - traj.applied).abs().max() < 1e-9
    assert residual.max() < 1e-9                   # the unactuated rows: zero up to round-off
    assert (p.recover_noise(traj) - noise).abs().max() < 1e-9
    assert traj.command.abs().max() <= p.ctrl_high.max()
    assert torch.allclose(p.cost(traj), p.cost(traj, recover=True), atol=1e-10, rtol=0)


@pytest.mark.parametrize("integrator", ["Euler", "implicitfast", "implicit"])
def test_noise_recovery_under_actuated_m2_damped_implicit(tmp_path, integrator):
    p = three_link(tmp_path, integrator)
    assert (p.nv, p.m) == (3, 2)
    traj, noise = random_policy_rollout(p, k=10)
    assert (p.recover_noise(traj) - noise).abs().max() < 1e-9
    # and a corrupted next state is not a transition the actuators can produce
    bad = traj.qvel.clone()
    bad[:, 5, 1] += 1e-3
    _, residual = p.recover(traj.qpos, bad, residual=True)
    assert residual[:, 4].min() > 1e-6


def test_noise_is_never_clipped_and_tanh_saturates_smoothly():
    p = shipped("cartpole", horizon=5)
    import mujoco
    assert p.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL
    # an applied force far outside ctrlrange [-10, 10] acts in full
    q, v = p.init_qpos.expand(2, 2).clone(), p.init_qvel.expand(2, 2).clone()
    q1, v1 = p.step(q, v, torch.tensor([[50.0], [5.0]], dtype=D))
    assert float(v1[0, 0]) == pytest.approx(10 * float(v1[1, 0]), rel=1e-12)
    t = shipped("cartpole", horizon=5, actuator="tanh")
    assert torch.equal(t.u_max, torch.tensor([10.0], dtype=D))
    pre = torch.tensor([[-100.0], [3.0], [9.0]], dtype=D)
    assert torch.allclose(t.apply(pre), 10 * torch.tanh(pre / 10))
    assert torch.allclose(t.unapply(t.apply(pre[1:])), pre[1:], atol=1e-12)


def test_sample_noise_matches_the_pendulum_draw_and_per_actuator_sigma(tmp_path):
    from nmdp_torch.problems.pendulum import PendulumProblem
    p = shipped("pendulum", horizon=100, sigma=0.5, dt=0.05)
    old = PendulumProblem()
    assert torch.equal(p.sample_noise(torch.Generator().manual_seed(3), 7)[..., 0],
                       old.sample_noise(torch.Generator().manual_seed(3), 7))
    q = three_link(tmp_path)
    n = q.sample_noise(torch.Generator().manual_seed(0), 4000)
    assert n.shape == (4000, 25, 2)
    std = n.reshape(-1, 2).std(0)
    assert torch.allclose(std, torch.tensor([0.3, 0.7], dtype=D) / math.sqrt(0.01), rtol=0.01)


def test_pendulum_config_rollouts_equal_the_pendulum_engine():
    from nmdp_torch.policies.rbf import RBFPolicy
    from nmdp_torch.problems.pendulum import PendulumProblem
    old = PendulumProblem()
    p = shipped("pendulum", horizon=100, sigma=0.5, dt=0.05)
    pol = RBFPolicy(5.0, 100)
    with torch.no_grad():
        pol.theta.copy_(torch.randn(100, generator=torch.Generator().manual_seed(0), dtype=D) * 3)
    noise = old.sample_noise(torch.Generator().manual_seed(1), 8)
    a = old.rollout(pol.command_fn(), noise)
    b = p.rollout(lambda s, t: pol.command(s[:, 0], s[:, 1], t).unsqueeze(-1), noise.unsqueeze(-1))
    assert torch.equal(b.qpos[..., 0], a.alpha) and torch.equal(b.qvel[..., 0], a.omega)
    assert torch.allclose(p.cost(b), old.cost(a), atol=1e-12, rtol=0)


# ---------------------------------------------------------------------- errors
def test_one_line_errors(tmp_path):
    with pytest.raises(UserError, match="no MJCF file") as e:
        load_mjcf(str(tmp_path / "missing.xml"))
    assert "\n" not in str(e.value)
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(UserError, match="MuJoCo cannot load") as e:
        load_mjcf(str(bad))
    assert "\n" not in str(e.value)
    # RK4, range limits and servos are recovered by replay (tests/test_mujoco_verified_recovery.py);
    # activation dynamics is a state the trajectory does not show
    xml = THREE_LINK.format(integrator="Euler").replace('<motor joint="s" gear="2"',
                                                        '<general joint="s" dyntype="filter" dynprm="0.1"')
    f = tmp_path / "feature.xml"
    f.write_text(xml)
    with pytest.raises(UserError, match="activation dynamics") as e:
        MuJoCoNMDP(load_mjcf(str(f)), lambda q, v, u: q.sum(-1), horizon=5)
    assert "\n" not in str(e.value)
    costs = tmp_path / "costs.py"
    costs.write_text(textwrap.dedent("""
        import torch
        def ok(q, v, u): return (q ** 2).sum(-1)
        def wrong_shape(q, v, u): return q
        def raises(q, v, u): raise RuntimeError("boom")
    """))
    assert callable(load_function(f"{costs}:ok"))
    with pytest.raises(UserError, match="has no function 'nope'"):
        load_function(f"{costs}:nope")
    with pytest.raises(UserError, match="no file"):
        load_function(f"{tmp_path / 'none.py'}:ok")
    with pytest.raises(UserError, match="expected FILE.py:function"):
        load_function("just_a_name")
    with pytest.raises(UserError, match="cannot import"):
        load_function("nmdp_torch.no_such_module:ok")
    model = lambda: load_mjcf("cartpole")
    with pytest.raises(UserError, match=r"batch shape \(2, 3\).*got \(2, 3, 2\)"):
        MuJoCoNMDP(model(), load_function(f"{costs}:wrong_shape"), horizon=5)
    with pytest.raises(UserError, match="failed: RuntimeError: boom"):
        MuJoCoNMDP(model(), load_function(f"{costs}:raises"), horizon=5)


# ---------------------------------------------------------------------- observations, policy, env
def test_observation_and_state_mlp(tmp_path):
    p = three_link(tmp_path)
    s = torch.tensor([[0.5, 0.3, -2.0, 8.0, -4.0, 1.6]], dtype=D)
    obs = p.observation(s)
    ref = torch.tensor([[0.5, math.cos(0.3), math.sin(0.3), math.cos(-2.0), math.sin(-2.0), 1.0, -0.5, 0.2]], dtype=D)
    assert p.observation_size == 8 and torch.allclose(obs, ref)
    pol = StateMLP(p, hidden=[8], time_varying=True)
    pol.init_(torch.Generator().manual_seed(0))
    M, N = 3, 5
    theta = torch.randn(M, pol.num_params, generator=torch.Generator().manual_seed(1), dtype=D)
    states = torch.randn(M, N, 6, generator=torch.Generator().manual_seed(2), dtype=D) * 3
    t = torch.randint(0, 25, (M, N), generator=torch.Generator().manual_seed(3))
    u = pol.command(states, t, theta=theta)
    assert u.shape == (M, N, 2)
    assert (u[..., 0].abs() <= 3).all() and (u[..., 1].abs() <= 2).all()
    for i in range(M):                                     # batched θ == row by row
        with torch.no_grad():
            pol.theta.copy_(theta[i])
        assert torch.allclose(pol.command(states[i], t[i]), u[i], atol=1e-13)
    J = pol.command_jacobian(states[0, :2], t[0, :2])
    assert J.shape == (2, 2, pol.num_params)
    x = pol.theta.detach().clone().requires_grad_(True)
    auto = torch.autograd.grad(pol.command(states[0, 1:2], t[0, 1:2], theta=x.unsqueeze(0))[..., 1].sum(), x)[0]
    assert torch.allclose(J[1, 1], auto, atol=1e-12)


def test_env_specs_and_same_trajectories_as_the_engine(tmp_path):
    p = shipped("arm2", horizon=12)
    check_env_specs(MuJoCoEnv(p, num_envs=3, seed=0))
    pol = StateMLP(p, hidden=[8], time_varying=True)
    pol.init_(torch.Generator().manual_seed(0))
    K, seed = 4, 7
    traj = p.rollout(pol.command_fn(), p.sample_noise(torch.Generator().manual_seed(seed), K))
    env = MuJoCoEnv(p, num_envs=K)
    env.set_seed(seed)

    class Act(torch.nn.Module):
        def forward(self, state, time):
            return pol.command(state, torch.round(time.squeeze(-1) * p.horizon).long())

    actor = TensorDictModule(Act(), in_keys=["state", "time"], out_keys=["action"])
    with torch.no_grad():
        td = env.rollout(p.horizon, actor, break_when_any_done=False)
    states = torch.cat([td["state"][:, :1], td["next", "state"]], 1)
    assert torch.equal(states, traj.state)
    step, final = p.trajectory_costs(traj)
    reward = -td["next", "reward"].squeeze(-1)
    assert torch.allclose(reward[:, :-1], step[:, :-1], atol=1e-12)
    assert torch.allclose(reward[:, -1], step[:, -1] + final, atol=1e-12)
    assert td["next", "terminated"][:, -1].all() and not td["next", "done"][:, :-1].any()


# ---------------------------------------------------------------------- the estimator
def test_nmdp_reinforce_is_unbiased_on_a_small_model(tmp_path):
    """Theorem 1 from recovered noise vs the finite-difference gradient of the expected cost
    with common random numbers (m = 2, under-actuated, damped): agree within 4 s.e."""
    from nmdp_torch.gradients.finite_horizon import theorem1_surrogate
    p = three_link(tmp_path)
    pol = StateMLP(p, hidden=[4])
    pol.init_(torch.Generator().manual_seed(0))
    theta = pol.theta.detach().clone()
    K = 2400
    noise = p.sample_noise(torch.Generator().manual_seed(1), K)
    traj = p.rollout(pol.command_fn(), noise)
    u = p.recover(traj)
    step = p.step_costs(traj.qpos, traj.qvel, u)
    rows = theta.expand(K, -1).clone().requires_grad_(True)
    T = p.horizon
    u_c = pol.command(traj.state[:, :T], 0, theta=rows)
    lp = p.log_prob(u_c, u)
    per = torch.autograd.grad(theorem1_surrogate(lp, step, baseline="loo") * K, rows)[0]   # (K, P) per rollout
    d = per[:K // 4].mean(0)                               # a direction of large gradient, from
    per, g = per[K // 4:], None                            # rollouts not used for the estimate
    d = d / d.norm()
    h, n_fd = 1e-4, 8000
    fd_noise = p.sample_noise(torch.Generator().manual_seed(5), n_fd)
    costs = [p.cost(p.rollout(pol.command_fn((theta + s * h * d).unsqueeze(0).expand(n_fd, -1)), fd_noise))
             for s in (1, -1)]
    diff = (costs[0] - costs[1]) / (2 * h)                 # common random numbers: per-noise differences
    fd, fd_se = float(diff.mean()), float(diff.std() / math.sqrt(n_fd))
    est, est_se = float((per @ d).mean()), float((per @ d).std() / math.sqrt(per.shape[0]))
    assert abs(est) > 5 * est_se                           # a gradient well above the noise ...
    assert abs(est - fd) < 4 * math.hypot(est_se, fd_se), (est, est_se, fd, fd_se)   # ... and unbiased
