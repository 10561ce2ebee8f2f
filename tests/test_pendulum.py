"""The MuJoCo pendulum: model, batched stepping, rollout engine, cost, policies, DP reference."""

import math

import mujoco
import pytest
import torch

from nmdp_torch.exact.pendulum_dp import kkt_residual, load_reference, mujoco_cost, solve_dp
from nmdp_torch.policies.rbf import PendulumMLP, RBFPolicy
from nmdp_torch.problems.pendulum import (PendulumProblem, PendulumSim, euler_step, features,
                                          load_model, wrap_angle)

torch.set_num_threads(1)   # tiny tensors: threads only contend on the shared cores


@pytest.fixture(scope="module")
def problem():
    return PendulumProblem()


def random_states(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    a = (torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * 2 * math.pi
    w = (torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * 10
    u = (torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * 12
    return a, w, u


# ---------------------------------------------------------------------- model and stepping
def test_model_is_the_specified_pendulum():
    m = load_model(0.05)
    assert m.nq == m.nv == m.nu == 1
    assert m.opt.timestep == 0.05
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.jnt_type[0] == mujoco.mjtJoint.mjJNT_HINGE and list(m.jnt_axis[0]) == [0, 1, 0]
    assert m.dof_damping[0] == 0 and m.dof_armature[0] == 0 and m.dof_frictionloss[0] == 0
    assert m.actuator_gear[0, 0] == 1 and not m.actuator_ctrllimited[0]
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    sim = PendulumSim(0.05)
    assert sim.inertia == pytest.approx(1.0, abs=1e-12)    # m l² (+1e-14 body inertia)
    assert sim.mgl == pytest.approx(9.81, abs=1e-12)
    assert load_model(0.02).opt.timestep == 0.02


def test_one_mj_step_equals_semi_implicit_euler():
    """ω' = ω + dt(−g sin α + u), then α' = α + dt ω', to 1e-12 (one mj_step, and the batch)."""
    m = load_model(0.05)
    d = mujoco.MjData(m)
    for a, w, u in [(0.3, -1.2, 2.5), (3.0, 6.0, -5.0), (-2.2, 0.0, 11.0)]:
        mujoco.mj_resetData(m, d)
        d.qpos[0], d.qvel[0], d.ctrl[0] = a, w, u
        mujoco.mj_step(m, d)
        w2 = w + 0.05 * (-9.81 * math.sin(a) + u)
        a2 = a + 0.05 * w2
        assert abs(d.qvel[0] - w2) < 1e-12 and abs(d.qpos[0] - a2) < 1e-12
    a, w, u = random_states(2000)
    a2, w2 = PendulumSim(0.05).step(a, w, u)
    w_ref = w + 0.05 * (-9.81 * torch.sin(a) + u)
    assert (w2 - w_ref).abs().max() < 1e-12
    assert (a2 - (a + 0.05 * w_ref)).abs().max() < 1e-12


def test_batched_step_takes_any_shape_and_matches_euler_step():
    sim = PendulumSim(0.05)
    a, w, u = (x.reshape(5, 4, 10) for x in random_states(200, seed=1))
    a2, w2 = sim.step(a, w, u)
    assert a2.shape == (5, 4, 10)
    ra, rw = euler_step(a, w, u, 0.05)
    assert torch.allclose(a2, ra, atol=1e-12, rtol=0) and torch.allclose(w2, rw, atol=1e-12, rtol=0)
    # broadcasting: one state, many torques (how problem=pendulum_lmdp draws candidate next states)
    a3, _ = sim.step(torch.tensor(0.5), torch.tensor(1.0), torch.linspace(-3, 3, 7))
    assert a3.shape == (7,) and torch.all(torch.diff(a3) > 0)


def test_inverse_dynamics_matches_mujoco_inverse():
    sim = PendulumSim(0.05)
    a, w, u = random_states(20, seed=2)
    a2, w2 = sim.step(a, w, u)
    u_rec = sim.inverse_dynamics(a, w, w2)
    assert (u_rec - u).abs().max() < 1e-10
    d = mujoco.MjData(sim.model)
    for i in range(5):   # MuJoCo's own inverse dynamics agrees with the closed form
        d.qpos[0], d.qvel[0] = float(a[i]), float(w[i])
        d.qacc[0] = float((w2[i] - w[i]) / 0.05)
        mujoco.mj_inverse(sim.model, d)
        assert abs(d.qfrc_inverse[0] - float(u_rec[i])) < 1e-9


def test_wrap_and_features():
    a = torch.tensor([-math.pi, 0.0, math.pi, 3 * math.pi + 0.1, -0.1], dtype=torch.float64)
    wa = wrap_angle(a)
    assert torch.all(wa >= -math.pi) and torch.all(wa < math.pi)
    assert torch.allclose(torch.cos(wa), torch.cos(a)) and torch.allclose(torch.sin(wa), torch.sin(a))
    f = features(a, torch.full_like(a, 4.0))
    assert f.shape == (5, 3) and torch.allclose(f[:, 2], torch.full_like(a, 0.5))


# ---------------------------------------------------------------------- rollouts and cost
def test_rollout_engine_recovers_noise_and_replays_open_loop(problem):
    policy = RBFPolicy(5.0, problem.horizon)
    with torch.no_grad():
        policy.theta.copy_(torch.randn(100, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 3)
    noise = problem.sample_noise(torch.Generator().manual_seed(1), 16)
    traj = problem.rollout(policy.command_fn(), noise)
    assert traj.alpha.shape == (16, 101) and traj.torque.shape == (16, 100)
    assert torch.all(traj.alpha[:, 0] == 0) and torch.all(traj.omega[:, 0] == 0)
    # the command is the policy at the visited states; |u_c| <= u_max
    t = torch.arange(100).expand(16, 100)
    assert torch.allclose(traj.command, policy.command(traj.alpha[:, :-1], traj.omega[:, :-1], t).detach(),
                          atol=1e-13)
    assert traj.command.abs().max() <= 5.0
    # inverse dynamics recovers the applied torque, hence ε, from the states alone
    u = problem.recover_torque(traj.alpha, traj.omega)
    assert (u - traj.torque).abs().max() < 1e-9
    assert ((u - traj.command) - noise).abs().max() < 1e-9
    # replaying the applied torques open loop (all T steps in one mujoco.rollout call) gives the same states
    a, w = problem.sim.open_loop(0.0, 0.0, traj.torque)
    assert torch.equal(a, traj.alpha) and torch.equal(w, traj.omega)
    # and the analytic Euler recursion agrees
    aa, ww = torch.zeros(16, dtype=torch.float64), torch.zeros(16, dtype=torch.float64)
    for s in range(100):
        aa, ww = euler_step(aa, ww, traj.torque[:, s], 0.05)
    assert (aa - traj.alpha[:, -1]).abs().max() < 1e-9


def test_noise_statistics_and_cost(problem):
    noise = problem.sample_noise(torch.Generator().manual_seed(3), 2000)
    assert problem.noise_std == pytest.approx(0.5 / math.sqrt(0.05))
    assert float(noise.std()) == pytest.approx(problem.noise_std, rel=0.01)
    # S by hand for a noiseless constant-torque rollout
    traj = problem.rollout(lambda a, w, t: torch.full_like(a, 2.0), k=1)
    a = traj.alpha[0]
    S = sum(0.05 * ((1 + math.cos(float(a[t]))) + 0.01 * 4.0) for t in range(100))
    assert float(problem.cost(traj)[0]) == pytest.approx(S, abs=1e-10)
    # hanging still: cost = T dt · 2 exactly
    still = problem.rollout(lambda a, w, t: torch.zeros_like(a), k=3)
    assert torch.allclose(problem.cost(still), torch.full((3,), 10.0, dtype=torch.float64))


def test_log_prob_is_the_exact_transition_density(problem):
    """log Π(x'|x) is the density of ω' (α' is determined): Gaussian in ε times |∂ε/∂ω'| = I/dt."""
    u_c = torch.tensor([0.3, -1.0], dtype=torch.float64, requires_grad=True)
    u = torch.tensor([1.1, -3.0], dtype=torch.float64)
    lp = problem.log_prob(u_c, u)
    ref = torch.distributions.Normal(0.0, problem.noise_std).log_prob(u - u_c) + math.log(1 / 0.05)
    assert torch.allclose(lp, ref.detach(), atol=1e-12)
    # density of ω' integrates to 1 (quadrature over ω')
    w_next = torch.linspace(-40, 40, 200001, dtype=torch.float64)
    u_grid = problem.sim.inverse_dynamics(torch.tensor(0.4), torch.tensor(1.0), w_next)
    dens = problem.log_prob(torch.tensor(0.7, dtype=torch.float64), u_grid).exp()
    assert float(torch.trapezoid(dens, w_next)) == pytest.approx(1.0, abs=1e-9)
    # Theorem 3 score: ∂ log Π/∂u_c = ε dt/σ²
    lp.sum().backward()
    assert torch.allclose(u_c.grad, ((u - u_c) / problem.noise_std ** 2).detach(), atol=1e-12)


# ---------------------------------------------------------------------- policies
def test_rbf_policy_grid_normalised_periodic_bounded():
    p = RBFPolicy(5.0, 100)
    assert p.num_params == 100
    assert torch.allclose(p.centre_alpha.unique(), -math.pi + 2 * math.pi * torch.arange(10, dtype=torch.float64) / 10)
    assert p.centre_omega.min() == -8 and p.centre_omega.max() == 8
    a, w, _ = random_states(300, seed=4)
    phi = p.basis(a, w)
    assert phi.shape == (300, 100) and torch.allclose(phi.sum(-1), torch.ones(300, dtype=torch.float64))
    # the separable evaluation is the normalised mixture of the definition
    d2 = ((wrap_angle(a.unsqueeze(-1) - p.centre_alpha) / p.scale_alpha) ** 2
          + ((w.unsqueeze(-1) - p.centre_omega) / p.scale_omega) ** 2)
    assert torch.allclose(phi, torch.softmax(-0.5 * d2, -1), atol=1e-14)
    assert p.scale_alpha == pytest.approx(2 * math.pi / 10) and p.scale_omega == pytest.approx(16 / 9)
    far = p.basis(torch.tensor([0.1]), torch.tensor([1e3]))             # stable far off the grid
    assert torch.isfinite(far).all() and float(far.sum()) == pytest.approx(1.0)
    with torch.no_grad():
        p.theta.copy_(torch.randn(100, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 20)
    u = p.command(a, w)
    assert torch.allclose(u, 5 * torch.tanh((phi @ p.theta.detach()) / 5), atol=1e-12)
    assert torch.allclose(u, p.command(a + 2 * math.pi, w), atol=1e-12)    # periodic in α
    assert u.abs().max() <= 5.0 and u.abs().max() > 4.0
    # a normalised mixture with all weights c commands u_max tanh(c/u_max) everywhere
    with torch.no_grad():
        p.theta.fill_(1.5)
    assert torch.allclose(p.command(a, w), torch.full_like(a, 5 * math.tanh(0.3)), atol=1e-12)


@pytest.mark.parametrize("make", [lambda: RBFPolicy(5.0, 7), lambda: RBFPolicy(5.0, 7, time_varying=True),
                                  lambda: PendulumMLP(5.0, 7, hidden=[8, 8])])
def test_batched_parameters_equal_row_by_row(make):
    p = make()
    g = torch.Generator().manual_seed(6)
    M, N = 4, 9
    theta = torch.randn(M, p.num_params, generator=g, dtype=torch.float64)
    a = torch.randn(M, N, generator=g, dtype=torch.float64) * 3
    w = torch.randn(M, N, generator=g, dtype=torch.float64) * 5
    t = torch.randint(0, 7, (M, N), generator=g)
    batched = p.command(a, w, t, theta=theta)
    for m in range(M):
        with torch.no_grad():
            p.theta.copy_(theta[m])
        assert torch.allclose(batched[m], p.command(a[m], w[m], t[m]), atol=1e-13)


def test_time_varying_rbf_uses_block_t_and_jacobian_is_autograd():
    p = RBFPolicy(5.0, 6, time_varying=True)
    with torch.no_grad():
        p.theta.copy_(torch.randn(600, generator=torch.Generator().manual_seed(7), dtype=torch.float64))
    a, w = torch.tensor([0.3], dtype=torch.float64), torch.tensor([-1.0], dtype=torch.float64)
    u = p.command(a, w, 4)
    u.sum().backward()
    grad = p.theta.grad.view(6, 100)
    assert grad[[0, 1, 2, 3, 5]].abs().max() == 0 and grad[4].abs().max() > 0
    assert torch.allclose(p.command_jacobian(a, w, 4)[0], grad[4], atol=1e-13)


# ---------------------------------------------------------------------- DP reference
def test_cached_reference_reproduces_J_star(problem):
    """The cached open-loop controls reproduce J* by a MuJoCo rollout; J* is a stationary point
    of the shooting problem (residual); it is below the DP's own rollout and the RBF default."""
    ref = load_reference(problem)
    assert ref is not None, "run python -m nmdp_torch.exact.pendulum_dp"
    u = torch.tensor(ref["controls"], dtype=torch.float64)
    assert u.shape == (100,) and u.abs().max() <= 5.0
    assert mujoco_cost(problem, u) == pytest.approx(ref["J_star"], abs=1e-9)
    assert ref["J_star"] <= ref["J_dp_rollout"] + 1e-12 and ref["J_dp_rollout"] < 1.01 * ref["J_dp_grid"]
    assert kkt_residual(problem, u) < 1e-6                       # first-order optimal in the box
    assert load_reference(PendulumProblem(horizon=50)) is None   # other settings: not this cache


def test_dp_bellman_residual_on_a_small_grid():
    """V_t(x) = min_u ℓ(x,u) + V_{t+1}(f(x,u)) at the grid nodes (u on the DP's control grid)."""
    small = PendulumProblem(horizon=4)
    grid, V = solve_dp(small, n_alpha=16, n_omega=11, omega_max=8.0, n_u=5, progress=False)
    assert len(V) == 5 and torch.all(V[-1] == 0)
    A, W = torch.meshgrid(grid.alpha, grid.omega, indexing="ij")
    for t in range(4):
        best = torch.full_like(A, float("inf"))
        for u in torch.linspace(-5, 5, 5, dtype=torch.float64):
            a2, w2 = euler_step(A, W, u, 0.05)
            q = 0.05 * ((1 + torch.cos(A)) + 0.01 * u * u) + grid.interp(V[t + 1], a2, w2)
            best = torch.minimum(best, q)
        assert (best - V[t]).abs().max() < 1e-12
    # interpolation is exact at nodes and periodic in α
    assert torch.allclose(grid.interp(V[0], A, W), V[0], atol=1e-12)
    assert torch.allclose(grid.interp(V[0], A + 2 * math.pi, W), V[0], atol=1e-12)
