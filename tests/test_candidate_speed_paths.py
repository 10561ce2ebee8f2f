"""The fast paths of the candidate actor-critic (benchmarks/pendulum_lmdp_speed.py) give the
reference results: the rollouts' f_θ reused and the Theorem 8 pass chunked (float64, to
rounding), the λ-return recursion, the warm-started critic, and float32 networks against float64.

Tolerances for float32: its unit roundoff is 6e-8; f_θ through three layers of width ≤ 64 carries
a relative error of a few 1e-7 per candidate, and Theorem 8 is a *covariance* (centred sums
over thousands of candidates), whose cancellation can amplify that relative error by the ratio
Σ|terms| / |Σ terms|. Measured on the pendulum candidates below: 4e-7 to 5e-7; 1e-5 (gradients)
leaves a factor 20 for other policies and platforms and is far below anything that matters for
training (the Monte Carlo noise of one iteration's gradient is of order 10 %, and the trust
region bounds each step's KL). The critic's values after three fits: 1e-3, looser because
Adam's normalised steps pass rounding on.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch

from nmdp_torch.critics import CriticBatch, TDCritic
from nmdp_torch.exact.objective import exact_objective
from nmdp_torch.exact.evaluation import evaluate_policy
from nmdp_torch.gradients.infinite_horizon import exact_visitation, tabular_gradient, theorem8_gradient
from nmdp_torch.policies.tilted import FeatureMLPTilt, LookupFeatures, TiltedPolicy, mlp
from nmdp_torch.problems.pendulum_lmdp import PendulumLMDP
from nmdp_torch.problems.random_graph import random_graph
from nmdp_torch.rollouts.candidates import sample_candidate_trajectories
from nmdp_torch.seeding import generator

F32_TOL = 1e-5


@pytest.fixture(scope="module")
def pend():
    return PendulumLMDP()


def flat(gs):
    return torch.cat([g.reshape(-1).to(torch.float64) for g in gs])


def rel(a, b):
    return float((a - b).norm() / b.norm())


def pendulum_policy(pend, seed=3, scale=1.5):
    torch.manual_seed(seed)
    tilt = FeatureMLPTilt(pend.features, 3, [64, 64])
    with torch.no_grad():
        for p in tilt.parameters():
            p.mul_(scale)
    return TiltedPolicy(tilt)


def rollout_batch(pend, policy, form="ihd", num=16, horizon=60, seed=0):
    return sample_candidate_trajectories(pend, policy, num, horizon, form, "gauss_hermite", 16,
                                         torch.Generator().manual_seed(seed))


def smooth_v(states):
    return 3 * torch.cos(states[..., 0]) + 0.1 * states[..., 1] ** 2


# ---------------------------------------------------------------------- Theorem 8: f reused, chunks
@pytest.mark.parametrize("form", ["ihd", "fe"])
def test_rollout_f_and_chunked_pass_equal_the_single_pass(pend, form):
    policy = pendulum_policy(pend)
    params = list(policy.parameters())
    traj = rollout_batch(pend, policy, form)
    succ = traj.succ
    with torch.no_grad():
        assert torch.allclose(traj.f_next, policy.f(succ.next), rtol=0, atol=1e-12)
    mu = traj.source_weights(form, 0.99)
    v = smooth_v(succ.next)
    one = flat(theorem8_gradient(policy, succ, mu, v, 0.99, params))
    for chunk in (None, 1000, 997, len(succ) + 5):
        fast = flat(theorem8_gradient(policy, succ, mu, v, 0.99, params, f_next=traj.f_next, chunk=chunk))
        assert rel(fast, one) < 1e-12, chunk


def test_rollouts_keep_no_f_without_candidates(pend):
    policy = pendulum_policy(pend)
    traj = sample_candidate_trajectories(pend, policy, 4, 10, "ihd", "gauss_hermite", 8,
                                         torch.Generator().manual_seed(0), keep_candidates=False)
    assert traj.f_next is None and traj.succ is None


# ---------------------------------------------------------------------- float32 networks
def test_float32_theorem8_on_a_table_matches_autograd_of_the_exact_objective():
    """The estimator-vs-autograd check of tests/test_infinite_horizon_gradients.py, with the tilt's
    network in float32 (the exact objective and its autograd gradient stay float64)."""
    for form in ("ihd", "fe", "ih"):
        p = random_graph(40, 4, seed=7, formulation=form).validate(form, 0.9)
        torch.manual_seed(0)
        pol = TiltedPolicy(FeatureMLPTilt(LookupFeatures(p.features), p.features.shape[1], [16, 16]))
        with torch.no_grad():
            for prm in pol.parameters():
                prm.add_(torch.randn_like(prm))
        J = exact_objective(p, pol.log_prob(p.successors()), form, 0.9)
        ref = flat(torch.autograd.grad(J, list(pol.parameters())))
        with torch.no_grad():
            ev = evaluate_policy(p, pol.log_prob(p.successors()), form, 0.9)
        pol32 = copy.deepcopy(pol).to(torch.float32)
        g32 = tabular_gradient("theorem8", pol32, p, exact_visitation(p, ev, form), ev.v, form, 0.9,
                               list(pol32.parameters()))
        assert all(g.dtype == torch.float32 for g in g32)
        assert rel(flat(g32), ref) < F32_TOL, form


@pytest.mark.parametrize("form", ["ihd", "fe"])
def test_float32_candidate_gradient_matches_float64(pend, form):
    policy = pendulum_policy(pend)
    traj = rollout_batch(pend, policy, form)
    succ, mu = traj.succ, traj.source_weights(form, 0.99)
    v = smooth_v(succ.next)
    ref = flat(theorem8_gradient(policy, succ, mu, v, 0.99, list(policy.parameters())))
    p32 = pendulum_policy(pend).to(torch.float32)           # the same initialisation, cast
    with torch.no_grad():
        f32 = p32.f(succ.next)
        assert f32.dtype == torch.float32
        assert p32.log_prob(succ).dtype == torch.float64      # softmax and weights stay float64
    g = flat(theorem8_gradient(p32, succ, mu, v, 0.99, list(p32.parameters()), f_next=f32, chunk=4096))
    assert rel(g, ref) < F32_TOL


def td_critic(features, dim, form, seed=0, **kw):
    torch.manual_seed(seed)
    return TDCritic(mlp(dim, [32, 32]), features, form, 0.99 if form == "ihd" else None, lam=0.9, lr=3e-3,
                    minibatch=256, generator=generator(seed, "critic"), **kw)


def pendulum_critic_batch(pend, form, seed=0):
    from nmdp_torch.formulation import Formulation
    traj = rollout_batch(pend, pendulum_policy(pend), form, num=16, horizon=60, seed=seed)
    term = Formulation.of(form, 0.99).exits(traj.terminal_next) & traj.active
    stationary = torch.ones_like(traj.active)
    return CriticBatch(traj.states, traj.active, traj.cost, term, traj.exit_cost, stationary)


@pytest.mark.parametrize("form", ["ihd", "fe"])
def test_float32_td_critic_matches_float64(pend, form):
    """Same initial network, same minibatches: after three fits the float32 critic's values are
    within 1e-3 (relative) of the float64 critic's."""
    c64 = td_critic(pend.features, 3, form, epochs=4)
    c32 = td_critic(pend.features, 3, form, epochs=4).cast(torch.float32)
    assert c32.dtype == torch.float32
    for k in range(3):
        batch = pendulum_critic_batch(pend, form, seed=k)
        c64.fit(batch)
        c32.fit(batch)
    x = batch.states.reshape(-1, 2)
    v64, v32 = c64.values(x), c32.values(x)
    assert v32.dtype == torch.float64
    assert rel(v32, v64) < 1e-3
    with pytest.raises(RuntimeError, match="before the first fit"):
        c32.cast(torch.float64)


# ---------------------------------------------------------------------- the TD critic's fast paths
def reference_lambda_returns(critic, batch):
    """The λ-return recursion as first written (per-step where/bootstrap), for comparison."""
    g, lam = critic.gbar, critic.lam
    with torch.no_grad():
        v_next = critic._v(batch.states[:, 1:]).to(torch.float64)
    v_next = torch.where(batch.terminal_next, batch.terminal_value, v_next)
    B, L = batch.active.shape
    G = torch.zeros(B, L, dtype=torch.float64)
    nxt = v_next[:, -1]
    for t in reversed(range(L)):
        boot = torch.where(batch.terminal_next[:, t], v_next[:, t], (1 - lam) * v_next[:, t] + lam * nxt)
        G[:, t] = batch.cost[:, t] - critic.rho + g * boot
        nxt = G[:, t]
    return G


@pytest.mark.parametrize("form", ["ihd", "fe"])
def test_lambda_returns_match_the_reference_recursion(pend, form):
    """A synthetic batch: random states, costs, exits (FE) with nonzero terminal values."""
    critic = td_critic(pend.features, 3, form, epochs=1)
    gen = torch.Generator().manual_seed(1)
    B, L = 16, 50
    states = torch.randn(B, L + 1, 2, generator=gen, dtype=torch.float64) * 2
    term = (torch.rand(B, L, generator=gen) < (0.05 if form == "fe" else 0.0))
    assert form == "ihd" or bool(term.any())
    batch = CriticBatch(states, torch.ones(B, L, dtype=torch.bool), torch.rand(B, L, generator=gen, dtype=torch.float64),
                        term, torch.randn(B, L, generator=gen, dtype=torch.float64), torch.ones(B, L, dtype=torch.bool))
    G, ref = critic.lambda_returns(batch), reference_lambda_returns(critic, batch)
    assert torch.allclose(G, ref, rtol=1e-12, atol=1e-12)


def test_warm_epochs_after_the_first_fit_and_across_a_resume(pend):
    steps = []
    critic = td_critic(pend.features, 3, "ihd", epochs=6, warm_epochs=2)
    batch = pendulum_critic_batch(pend, "ihd")
    n_batches = math.ceil(int(batch.active.sum()) / critic.minibatch)
    orig = critic.opt.step
    critic.opt.step = lambda *a, **k: (steps.append(1), orig(*a, **k))[1]
    critic.fit(batch)
    assert len(steps) == 6 * n_batches
    critic.fit(batch)
    assert len(steps) == 8 * n_batches
    fresh = td_critic(pend.features, 3, "ihd", epochs=6, warm_epochs=2)
    fresh.load_state_dict(critic.state_dict())
    assert fresh.fits == 2
    default = td_critic(pend.features, 3, "ihd", epochs=6)
    assert default.warm_epochs == 6                    # null: every fit runs ``epochs``


# ---------------------------------------------------------------------- the trainer's settings
def test_trainer_float32_first_step_matches_float64(tmp_path):
    """At iteration 0 the tilt is exactly 0 in either dtype, so both draw the same rollouts; the
    first gradient then differs only by the float32 networks (policy and critic)."""
    from conftest import compose
    from nmdp_torch.trainers import build_trainer
    base = ["problem=pendulum_lmdp", "formulation=ihd", "algo.num_trajectories=8", "algo.horizon=40",
            "algo.candidates=8", "critic.epochs=3", "algo.critic_warm_epochs=1", "algo.chunk=500"]
    t64 = build_trainer(compose(*base), str(tmp_path / "a"))
    t32 = build_trainer(compose(*base, "algo.network_dtype=float32"), str(tmp_path / "b"))
    assert next(t32.policy.parameters()).dtype == torch.float32 and t32.critic.dtype == torch.float32
    assert t32.critic.epochs == 3 and t32.critic.warm_epochs == 1
    i64, i32 = t64.train_step(0), t32.train_step(0)
    assert i32["objective"] == pytest.approx(i64["objective"], rel=1e-12)
    assert i32["grad_norm"] == pytest.approx(i64["grad_norm"], rel=1e-3)
    for t in (t64, t32):                             # a second, warm step runs
        assert math.isfinite(t.train_step(1)["grad_norm"])


# ---------------------------------------------------------------------- dense candidate reductions
def test_dense_softmax_and_sampling_equal_the_segment_versions(pend):
    from nmdp_torch.rollouts.candidates import dense_log_softmax, dense_sample
    gen = torch.Generator().manual_seed(2)
    num, M = 500, 16
    x = torch.randn(num, 2, generator=gen, dtype=torch.float64)
    succ = pend.candidates(x, "random", M, gen)
    logits = succ.log_base + 3 * torch.randn(num * M, generator=gen, dtype=torch.float64)
    lp = dense_log_softmax(logits, num, M)
    assert torch.allclose(lp, succ.log_softmax(logits), rtol=0, atol=1e-12)
    a = dense_sample(lp, num, M, torch.Generator().manual_seed(7))
    b = succ.sample(lp, torch.Generator().manual_seed(7))
    assert bool(((a // M) == torch.arange(num)).all())               # one draw inside each source's set
    assert float((a == b).double().mean()) > 0.99                    # the same draws (ties to rounding aside)



def test_warm_start_by_formulation(tmp_path):
    """pendulum_lmdp's default warm-starts IHD only; FE and IH run critic.epochs on every fit;
    an unknown formulation key fails in one line."""
    from conftest import compose
    from nmdp_torch.errors import ConfigError
    from nmdp_torch.trainers import build_trainer
    base = ["problem=pendulum_lmdp", "algo.num_trajectories=4", "algo.horizon=10", "algo.candidates=4"]
    epochs = lambda *o: (lambda t: (t.critic.epochs, t.critic.warm_epochs))(
        build_trainer(compose(*base, *o), str(tmp_path / "_".join(o).replace("=", "-").replace("/", "") or "d")))
    assert epochs() == (20, 5)
    assert epochs("formulation=fe") == (20, 20)
    assert epochs("formulation=ih") == (20, 20)
    assert epochs("formulation=fe", "algo.critic_warm_formulations=[ihd,fe]", "algo.critic_warm_epochs=3") == (20, 3)
    assert epochs("algo.critic_warm_epochs=null") == (20, 20)
    with pytest.raises(ConfigError, match="unknown formulation 'ihdd'"):
        epochs("algo.critic_warm_formulations=[ihdd]")
