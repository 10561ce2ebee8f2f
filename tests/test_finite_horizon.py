"""Finite-horizon estimators (MATH.md §3): Theorem 1, 2, 4, PI² reference form, Remark 1.

Exact objectives come from a scalar linear–Gaussian system with linear feedback and quadratic
cost, where E[S] and −λ log E[exp(−S/λ)] are closed-form functions of θ (autograd, float64);
on the MuJoCo pendulum the Theorem 1 estimate is checked against finite differences of the
noisy expected cost with common random numbers.
"""

import math

import pytest
import torch

from nmdp_torch.gradients.finite_horizon import (cost_to_go, pi2_reference_direction, pi2_weights,
                                                 remark1_reinforce_surrogate, risk_seeking_objective,
                                                 theorem1_surrogate, theorem2_gauss_newton_matrix,
                                                 theorem2_gauss_newton_step,
                                                 theorem4_pi2_paper_direction)
from nmdp_torch.policies.rbf import RBFPolicy
from nmdp_torch.problems.pendulum import PendulumProblem

D = torch.float64
torch.set_num_threads(1)   # tiny tensors: threads only contend on the shared cores


# ---------------------------------------------------------------------- linear–Gaussian NMDP
class LinearGaussian:
    """x_{t+1} = a x_t + b u_t, u_t = k0_t + k1_t x_t + ε_t, ε ~ N(0, s²), x_0 = 1;
    S = Σ_{t<T} (q x_t² + r u_t²) + qf x_T². θ = (k0, k1) ∈ R^{2T}."""

    a, b, s, q, r, qf, T = 1.1, 0.5, 0.7, 1.0, 0.3, 2.0, 4

    def quadratic_form(self, theta):
        """S = c + 2 βᵀE + Eᵀ A E in the noise vector E (T,), as differentiable functions of θ."""
        T = self.T
        k0, k1 = theta[:T], theta[T:]
        c = torch.tensor(1.0, dtype=D)
        L = torch.zeros(T, dtype=D)
        const, beta, A = torch.tensor(0.0, dtype=D), torch.zeros(T, dtype=D), torch.zeros(T, T, dtype=D)
        eye = torch.eye(T, dtype=D)

        def add(w, m, v):   # w (m + vᵀE)²
            return w * m * m, w * m * v, w * torch.outer(v, v)

        for t in range(T):
            d, M = k0[t] + k1[t] * c, k1[t] * L + eye[t]
            for w, m, v in ((self.q, c, L), (self.r, d, M)):
                dc, db, dA = add(w, m, v)
                const, beta, A = const + dc, beta + db, A + dA
            c, L = self.a * c + self.b * d, self.a * L + self.b * M
        dc, db, dA = add(self.qf, c, L)
        return const + dc, beta + db, A + dA

    def expected_cost(self, theta):
        c, _, A = self.quadratic_form(theta)
        return c + self.s ** 2 * torch.trace(A)

    def risk_seeking(self, theta, lam):
        """−λ log E[exp(−S/λ)] in closed form (Gaussian integral)."""
        c, beta, A = self.quadratic_form(theta)
        Q = torch.eye(self.T, dtype=D) / self.s ** 2 + 2 * A / lam
        log_e = (-0.5 * torch.logdet(self.s ** 2 * Q) + 2 * beta @ torch.linalg.solve(Q, beta) / lam ** 2
                 - c / lam)
        return -lam * log_e

    def sample(self, theta, K, gen):
        """States, costs and — recomputed from the *states* with θ copies as a (K, P) leaf —
        the differentiable log Π(x_{t+1}|x_t) of each transition (inverse dynamics)."""
        T = self.T
        eps = torch.randn(K, T, generator=gen, dtype=D) * self.s
        x = torch.empty(K, T + 1, dtype=D)
        x[:, 0] = 1.0
        u = torch.empty(K, T, dtype=D)
        for t in range(T):
            u[:, t] = theta[t] + theta[T + t] * x[:, t] + eps[:, t]
            x[:, t + 1] = self.a * x[:, t] + self.b * u[:, t]
        step_cost = self.q * x[:, :T] ** 2 + self.r * u ** 2
        final = self.qf * x[:, T] ** 2
        rows = theta.detach().expand(K, -1).clone().requires_grad_(True)
        u_rec = (x[:, 1:] - self.a * x[:, :T]) / self.b          # inverse dynamics
        u_c = rows[:, :T] + rows[:, T:] * x[:, :T]
        log_prob = -0.5 * (u_rec - u_c) ** 2 / self.s ** 2 - 0.5 * math.log(2 * math.pi * self.s ** 2)
        return rows, log_prob, step_cost, final


@pytest.fixture(scope="module")
def lg():
    return LinearGaussian()


THETA = torch.tensor([0.2, -0.1, 0.3, 0.0, -0.5, -0.8, -0.3, -1.0], dtype=D)


def directions(exact):
    g = torch.Generator().manual_seed(11)
    rand = torch.randn(2, exact.numel(), generator=g, dtype=D)
    return torch.cat([(exact / exact.norm()).unsqueeze(0), rand / rand.norm(dim=1, keepdim=True)])


def assert_within_3se(estimates, exact):
    """Batch estimates (B, P): every projection's mean within 3 standard errors of the exact one."""
    B = estimates.shape[0]
    for v in directions(exact):
        proj = estimates @ v
        se = float(proj.std(unbiased=True)) / math.sqrt(B)
        assert abs(float(proj.mean()) - float(exact @ v)) < 3 * se, (float(proj.mean()), float(exact @ v), se)


def test_closed_forms_agree_with_monte_carlo(lg):
    """Sanity of the exact objectives themselves: E[S] by sampling, and λ → ∞ limit."""
    gen = torch.Generator().manual_seed(0)
    _, _, step, final = lg.sample(THETA, 200000, gen)
    S = step.sum(1) + final
    assert abs(float(S.mean()) - float(lg.expected_cost(THETA))) < 3 * float(S.std()) / math.sqrt(S.numel())
    lam = 3.0
    assert abs(float(risk_seeking_objective(S, lam)) - float(lg.risk_seeking(THETA, lam))) < 2e-2
    assert float(lg.risk_seeking(THETA, 1e7)) == pytest.approx(float(lg.expected_cost(THETA)), rel=1e-5)


@pytest.mark.parametrize("baseline,causal", [("none", False), ("none", True), ("loo", True), ("loo", False)])
def test_theorem1_estimator_is_unbiased(lg, baseline, causal):
    theta = THETA.clone().requires_grad_(True)
    exact = torch.autograd.grad(lg.expected_cost(theta), theta)[0]
    gen = torch.Generator().manual_seed(1)
    est = []
    for _ in range(40):
        rows, log_prob, step, final = lg.sample(THETA, 500, gen)
        sur = theorem1_surrogate(log_prob, step, final, baseline=baseline, causal=causal)
        est.append(torch.autograd.grad(sur, rows)[0].sum(0))
    assert_within_3se(torch.stack(est), exact)


def test_remark1_reinforce_with_all_noise_in_the_policy_equals_theorem1(lg):
    """With the system deterministic and all exploration in the policy, classical REINFORCE's
    score of the action equals the NMDP score of the next state: the same estimate."""
    gen = torch.Generator().manual_seed(2)
    rows, log_prob, step, final = lg.sample(THETA, 300, gen)
    g1 = torch.autograd.grad(theorem1_surrogate(log_prob, step, final), rows, retain_graph=True)[0]
    g2 = torch.autograd.grad(remark1_reinforce_surrogate(log_prob, step, final), rows)[0]
    assert torch.allclose(g1, g2)


def test_theorem4_pi2_paper_form_is_minus_gradient_of_risk_seeking_objective(lg):
    """λ/Var(ε) · (paper-form PI² direction) estimates −∇_θ[−λ log E exp(−S/λ)]."""
    lam = 2.0
    theta = THETA.clone().requires_grad_(True)
    exact = -torch.autograd.grad(lg.risk_seeking(theta, lam), theta)[0]
    gen = torch.Generator().manual_seed(3)
    est = []
    for _ in range(40):
        rows, log_prob, step, final = lg.sample(THETA, 4000, gen)
        scores = torch.autograd.grad(log_prob.sum(), rows)[0]
        d = theorem4_pi2_paper_direction(scores, step.sum(1) + final, lam, lg.s ** 2)
        est.append(d * lam / lg.s ** 2)
    est = torch.stack(est)
    assert_within_3se(est, exact)
    # power: the same estimates reject the risk-neutral gradient −∇E[S] by many standard errors
    g = torch.autograd.grad(lg.expected_cost(theta), theta)[0]
    z = [abs(float((est @ v).mean() + g @ v)) / (float((est @ v).std()) / math.sqrt(est.shape[0]))
         for v in directions(exact)]
    assert max(z) > 10


def test_theorem4_risk_seeking_gradient_tends_to_expected_cost_gradient(lg):
    theta = THETA.clone().requires_grad_(True)
    g = torch.autograd.grad(lg.expected_cost(theta), theta)[0]
    errs = []
    for lam in (1e2, 1e4):
        gl = torch.autograd.grad(lg.risk_seeking(theta, lam), theta)[0]
        errs.append(float((gl - g).norm() / g.norm()))
    assert errs[1] < 1e-3 and errs[0] / errs[1] > 50          # O(1/λ)


# ---------------------------------------------------------------------- the pendulum
@pytest.fixture(scope="module")
def short_pendulum():
    """T = 20 from α0 = 1 (in the nonlinear regime), a random RBF policy with large weights."""
    problem = PendulumProblem(horizon=20, alpha0=1.0)
    policy = RBFPolicy(5.0, 20)
    with torch.no_grad():
        policy.theta.copy_(torch.randn(100, generator=torch.Generator().manual_seed(4), dtype=D) * 3)
    return problem, policy


def pendulum_batch(problem, policy, K, gen):
    traj = problem.rollout(policy.command_fn(), problem.sample_noise(gen, K))
    torque = problem.recover_torque(traj.alpha, traj.omega)
    step = problem.step_costs(traj.alpha, torque)
    T = problem.horizon
    rows = policy.theta.detach().expand(K, -1).clone().requires_grad_(True)
    u_c = policy.command(traj.alpha[:, :T], traj.omega[:, :T], torch.arange(T).expand(K, T), theta=rows)
    return rows, problem.log_prob(u_c, torque), step


def test_theorem1_on_pendulum_matches_crn_finite_differences(short_pendulum):
    """Monte Carlo mean of the Theorem 1 estimate (recovered noise, inverse dynamics) vs the
    finite difference of the noisy expected cost with common random numbers, both with SEs."""
    problem, policy = short_pendulum
    v = torch.randn(100, generator=torch.Generator().manual_seed(5), dtype=D)
    v /= v.norm()
    gen = torch.Generator().manual_seed(6)
    est = []
    for _ in range(30):
        rows, log_prob, step = pendulum_batch(problem, policy, 200, gen)
        sur = theorem1_surrogate(log_prob, step, baseline="loo", causal=True)
        est.append(float(torch.autograd.grad(sur, rows)[0].sum(0) @ v))
    est = torch.tensor(est, dtype=D)
    h, N = 1e-5, 6000
    noise = problem.sample_noise(torch.Generator().manual_seed(7), N)
    theta = policy.theta.detach()
    plus = problem.cost(problem.rollout(policy.command_fn((theta + h * v).expand(N, -1)), noise))
    minus = problem.cost(problem.rollout(policy.command_fn((theta - h * v).expand(N, -1)), noise))
    fd = (plus - minus) / (2 * h)
    se = math.sqrt(float(est.var()) / est.numel() + float(fd.var()) / N)
    assert abs(float(est.mean()) - float(fd.mean())) < 3 * se
    assert abs(float(fd.mean())) > 3 * se          # the test has power: the gradient is resolved


def test_theorem4_paper_pi2_tends_to_nmdp_reinforce_direction_as_lambda_grows(short_pendulum):
    """Same samples: λ(Σ_k w_k s_k − s̄) → −(1/K)Σ_k (S_k − S̄) s_k, error O(1/λ)."""
    problem, policy = short_pendulum
    rows, log_prob, step = pendulum_batch(problem, policy, 100, torch.Generator().manual_seed(8))
    S = step.sum(1)
    scores = torch.autograd.grad(log_prob.sum(), rows, retain_graph=True)[0]
    g = torch.autograd.grad(theorem1_surrogate(log_prob, step, baseline="mean", causal=False), rows)[0].sum(0)
    var = problem.noise_std ** 2
    errs = []
    for lam in (1e2, 1e4):
        d = theorem4_pi2_paper_direction(scores, S, lam, var) / var
        errs.append(float((lam * (d - scores.mean(0)) + g).norm() / g.norm()))
    assert errs[1] < 1e-3 and 50 < errs[0] / errs[1] < 200


def test_theorem2_gauss_newton_matrix_is_psd_and_step_solves_damped_system(short_pendulum):
    problem, policy = short_pendulum
    rows, log_prob, step = pendulum_batch(problem, policy, 60, torch.Generator().manual_seed(9))
    S = step.sum(1)
    g = torch.autograd.grad(theorem1_surrogate(log_prob, step), rows, retain_graph=True)[0].sum(0)
    scores = torch.autograd.grad(log_prob.sum(), rows)[0]
    H = theorem2_gauss_newton_matrix(scores, S)
    assert torch.allclose(H, H.T)
    ev = torch.linalg.eigvalsh(H)
    assert ev.min() >= -1e-12 * ev.max() and ev.max() > 0
    assert int((ev > 1e-10 * ev.max()).sum()) <= 60                     # rank <= K
    x = torch.randn(100, generator=torch.Generator().manual_seed(10), dtype=D)
    assert float(x @ H @ x) >= 0
    step_, lam = theorem2_gauss_newton_step(scores, S, g, damping=0.1)
    assert lam == pytest.approx(0.1 * float(torch.trace(H)) / 100)
    dense = torch.linalg.solve(H + lam * torch.eye(100, dtype=D), g)
    assert torch.allclose(step_, dense, rtol=1e-8, atol=1e-10 * float(dense.abs().max()))
    with pytest.raises(ValueError):
        theorem2_gauss_newton_matrix(scores, S - S.max() - 1)


# ---------------------------------------------------------------------- PI² reference form
def naive_pi2_reference(basis, noise, ctg, h, time_invariant):
    K, T, B = basis.shape
    out_t = torch.zeros(T, B, dtype=D)
    gbar = torch.zeros(T, B, dtype=D)
    for t in range(T):
        s = ctg[:, t]
        e = torch.exp(-h * (s - s.min()) / (s.max() - s.min()))
        P = e / e.sum()
        for k in range(K):
            gk = basis[k, t]
            M = torch.outer(gk, gk) / (gk @ gk)                # R = I
            theta_noise = gk * noise[k, t] / (gk @ gk)       # min-norm θ noise with gᵀθε = ε
            out_t[t] += P[k] * (M @ theta_noise)
            gbar[t] += P[k] * gk
    if not time_invariant:
        return out_t
    w = torch.arange(T, 0, -1, dtype=D).unsqueeze(1) * gbar
    return (w * out_t).sum(0) / w.sum(0)


@pytest.mark.parametrize("time_invariant", [True, False])
def test_pi2_reference_form_matches_the_definition(time_invariant):
    g = torch.Generator().manual_seed(12)
    K, T, B = 6, 5, 4
    basis = torch.rand(K, T, B, generator=g, dtype=D)
    noise = torch.randn(K, T, generator=g, dtype=D)
    ctg = cost_to_go(torch.rand(K, T, generator=g, dtype=D))
    fast = pi2_reference_direction(basis, noise, ctg, h=10.0, time_invariant=time_invariant)
    assert torch.allclose(fast, naive_pi2_reference(basis, noise, ctg, 10.0, time_invariant), atol=1e-12)


def test_pi2_reference_form_follows_the_best_rollout():
    """One rollout much cheaper at every t: δθ_t is its projected noise, which reproduces its
    torque noise through the basis (g_tᵀ δθ_t = ε_t)."""
    g = torch.Generator().manual_seed(13)
    K, T, B = 8, 6, 5
    basis = torch.rand(K, T, B, generator=g, dtype=D)
    noise = torch.randn(K, T, generator=g, dtype=D)
    ctg = torch.ones(K, T, dtype=D) * 10
    ctg[3] = 0.0
    d = pi2_reference_direction(basis, noise, ctg, h=60.0, time_invariant=False)
    assert torch.allclose((basis[3] * d).sum(-1), noise[3], atol=1e-12)


def test_pi2_weights_and_risk_objective_are_stable():
    S = torch.tensor([1000.0, 1001.0, 1e6], dtype=D)
    w = pi2_weights(S, 0.01)
    assert torch.isfinite(w).all() and float(w.sum()) == pytest.approx(1.0) and float(w[0]) == pytest.approx(1.0)
    assert float(risk_seeking_objective(S, 0.01)) == pytest.approx(1000.0 + 0.01 * math.log(3), rel=1e-9)
