"""Exact policy evaluation on the paths that large problems take, checked on problems small
enough for a dense solve (docs/MATH.md §2a):

* average cost by the deflated generator (L + 1wᵀ), against the pinned-state LU and a dense
  solve, on expanders and grids; chains that mix slowly must fall back, never answer wrongly;
* the ordered Gauss–Seidel-preconditioned GMRES backend, against the LU;
* the LU's memory cap: a fill-in beyond it raises one clear error instead of an OOM kill;
* the evaluation cache of the trainer: the same policy is solved once;
* the exact-critic trainer on a 10⁴-state grid reaches the optimum.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from nmdp_torch.exact import evaluation, linalg, lmdp
from nmdp_torch.exact.evaluation import EvaluationCache, NumericalError, evaluate_policy
from nmdp_torch.problems.gridworld import grid_world
from nmdp_torch.problems.random_graph import random_graph
from nmdp_torch.problems.tabular import make_problem


def dense_evaluation(p, log_pi, form, gamma=None):
    """(v, μ, J) by numpy's dense solves (IH: the bordered system [I − Π, 1; μ-normalisation])."""
    n = p.n
    pi = torch.exp(log_pi).numpy()
    Pi = sp.csr_matrix((pi, p.indices.numpy(), p.indptr.numpy()), shape=(n, n)).toarray()
    c = evaluation.step_cost(p, log_pi).numpy()
    mu0 = p.mu0.numpy()
    if form == "ihd":
        A = np.eye(n) - gamma * Pi
        v = np.linalg.solve(A, c)
        return v, np.linalg.solve(A.T, mu0), float(mu0 @ v)
    if form == "fe":
        N = p.nonterminal.numpy()
        vT = p.terminal_value().numpy()
        A = np.eye(len(N)) - Pi[np.ix_(N, N)]
        v = vT.copy()
        v[N] = np.linalg.solve(A, c[N] + Pi[N] @ vT)
        mu = np.zeros(n)
        mu[N] = np.linalg.solve(A.T, mu0[N])
        return v, mu, float(mu0 @ v)
    # IH: μ from (I − Π)ᵀμ = 0 with its first equation replaced by 1ᵀμ = 1, v from
    # [(I − Π) 1; μᵀ 0][v; ρ] = [c; 0]
    M = (np.eye(n) - Pi).T
    M[0] = 1.0
    mu = np.linalg.solve(M, np.eye(n)[0])
    B = np.block([[np.eye(n) - Pi, np.ones((n, 1))], [mu[None, :], np.zeros((1, 1))]])
    sol = np.linalg.solve(B, np.r_[c, 0.0])
    return sol[:n], mu, float(sol[n])


def policy(p, kind, form, seed=0, gamma=None):
    gen = torch.Generator().manual_seed(seed)
    if kind == "passive":
        return p.log_p0
    if kind == "optimal":
        return lmdp.solve(p, form, gamma).log_pi
    if kind == "sharp":     # a tilt of 6 nats standard deviation: nearly deterministic at many states
        return lmdp.tilted_log_pi(p, 6.0 * torch.randn(p.n, generator=gen, dtype=torch.float64))
    if kind == "nearly-improper":   # one state almost never leaves (escape e⁻²⁰ per step)
        f = torch.zeros(p.n, dtype=torch.float64)
        f[p.n // 2] = -20.0
        lp = lmdp.tilted_log_pi(p, f)
        # the tilt above only moves the others *towards* that state; make it sticky itself
        s, e = int(p.indptr[p.n // 2]), int(p.indptr[p.n // 2 + 1])
        row = p.indices[s:e]
        w = torch.where(row == p.n // 2, torch.tensor(0.0, dtype=torch.float64),
                        torch.tensor(-20.0, dtype=torch.float64))
        w = w - torch.logsumexp(w, 0)
        lp = lp.clone()
        lp[s:e] = w
        return lp
    raise ValueError(kind)


def _self_loop_graph(n, seed, form):
    p = random_graph(n, 4, seed=seed, formulation=form)
    return p.validate(form, 0.99 if form == "ihd" else None)


# ---------------------------------------------------------------------- against dense solves
@pytest.mark.parametrize("form", ["fe", "ihd", "ih"])
@pytest.mark.parametrize("kind", ["passive", "sharp", "optimal", "nearly-improper"])
def test_evaluation_on_the_large_paths_matches_a_dense_solve(form, kind, monkeypatch):
    """1200 states, every size threshold lowered so that the iterative backends (Krylov probe,
    ordered GMRES, AMG, deflated IH) run: v, μ and J as a dense float64 solve gives them."""
    gamma = 0.99 if form == "ihd" else None
    p = _self_loop_graph(1200, 11, form)
    log_pi = policy(p, kind, form, seed=3, gamma=gamma)
    monkeypatch.setattr(linalg, "KRYLOV_MIN_N", 100)
    monkeypatch.setattr(linalg, "DIRECT_MAX_N", 500)
    monkeypatch.setattr(evaluation, "DEFLATED_MIN_N", 100)
    ev = evaluate_policy(p, log_pi, form, gamma)
    v, mu, J = dense_evaluation(p, log_pi, form, gamma)
    scale = max(1.0, float(np.abs(v).max()))
    # both answers carry rounding × conditioning, the expected number of steps to exit (FE:
    # v / min cost; IHD ≤ 1/(1 − γ); IH: the mixing time, ~ v's spread / the cost's)
    c = evaluation.step_cost(p, log_pi).numpy()
    steps = scale / max(float(np.abs(c).min()), 1e-3)
    rtol = max(1e-10, 1e-13 * steps)
    assert ev.objective == pytest.approx(J, rel=rtol)
    np.testing.assert_allclose(ev.v.numpy(), v, rtol=rtol, atol=rtol * scale)
    np.testing.assert_allclose(ev.mu.numpy(), mu, rtol=1e-6, atol=rtol * float(np.abs(mu).max()))
    assert ev.objective >= lmdp.solve(p, form, gamma).objective * (1 - 1e-12)


@pytest.mark.parametrize("kind", ["passive", "sharp", "optimal"])
def test_deflated_average_cost_matches_the_pinned_lu(kind, monkeypatch):
    """An expander of 2500 states: the deflated solve is taken, and agrees with the pinned
    state LU to rounding (ρ, μ, and v with μ·v = 0)."""
    p = _self_loop_graph(2500, 5, "ih")
    log_pi = policy(p, kind, "ih", seed=4) if kind != "sharp" else \
        lmdp.tilted_log_pi(p, 2.0 * torch.randn(p.n, generator=torch.Generator().manual_seed(4), dtype=torch.float64))
    ev = evaluate_policy(p, log_pi, "ih")
    assert ev.method == "deflated"
    with monkeypatch.context() as m:
        m.setattr(evaluation, "DEFLATED_MIN_N", 10 ** 9)
        m.setattr(linalg, "KRYLOV_MIN_N", 10 ** 9)
        ref = evaluate_policy(p, log_pi, "ih")
    assert ref.method != "deflated"
    assert ev.rho == pytest.approx(ref.rho, rel=1e-12)
    scale = max(1.0, float(ref.v.abs().max()))
    assert float((ev.v - ref.v).abs().max()) <= 1e-10 * scale
    np.testing.assert_allclose(ev.mu.numpy(), ref.mu.numpy(), rtol=1e-9, atol=1e-14)
    assert float(ev.mu.min()) >= 0.0 and float(ev.mu.sum()) == pytest.approx(1.0, rel=1e-14)


@pytest.mark.parametrize("link", [1e-4, 1e-9])
def test_slowly_mixing_chain_is_right_or_refused(link, monkeypatch):
    """Two 600-state expanders joined by one pair of rare edges (probability ``link``), so
    the chain mixes in ~5m/link steps: the answer agrees with the dense solve to rounding ×
    that conditioning, or is a NumericalError where float64 cannot resolve it; never a wrong
    number."""
    monkeypatch.setattr(evaluation, "DEFLATED_MIN_N", 100)
    rng = np.random.default_rng(7)
    m = 600
    n = 2 * m
    rows, cols = [], []
    for block in range(2):
        base = block * m
        for x in range(m):
            for y in (x, (x + 1) % m, *rng.integers(0, m, 3)):
                rows.append(base + x)
                cols.append(base + int(y))
    P = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tolil()
    P[0, m] = link * P[0].sum()
    P[m, 0] = link * P[m].sum()
    P = sp.csr_matrix(P)
    P = sp.diags(1.0 / np.asarray(P.sum(1)).ravel()) @ P
    q = np.r_[np.full(m, 1.0), np.full(m, 3.0)] + rng.uniform(0, 0.1, n)
    p = make_problem(P, q, np.full(n, 1.0 / n), np.zeros(n, dtype=bool)).validate("ih")
    v, mu, rho = dense_evaluation(p, p.log_p0, "ih")
    try:
        ev = evaluate_policy(p, p.log_p0, "ih")
    except NumericalError as e:
        assert link < 1e-6, e          # the well-resolved case must be answered
        return
    # the blocks trade probability ~link/(5m) per step: that mixing time is the conditioning
    rtol = 1e-14 * 5 * m / link
    assert ev.rho == pytest.approx(rho, rel=rtol)
    np.testing.assert_allclose(ev.mu.numpy(), mu, rtol=rtol, atol=1e-14)


# ---------------------------------------------------------------------- the ordered backend
def test_gmres_solves_and_reports_a_stall():
    rng = np.random.default_rng(0)
    n = 400
    A = (3.0 * sp.identity(n) - sp.random(n, n, 0.02, random_state=1)).tocsr()
    b = rng.standard_normal(n)
    x, its = linalg.gmres(lambda y: A @ y, linalg.gs_preconditioner(A, np.arange(n)), b)
    np.testing.assert_allclose(x, np.linalg.solve(A.toarray(), b), rtol=1e-12, atol=1e-13)
    x_plain, its_plain = linalg.gmres(lambda y: A @ y, lambda r: r, b)
    assert its < its_plain     # the sweep preconditions
    # a 1-D random walk with one far exit: no progress in a window of 20 iterations
    m = 3000
    W = (sp.identity(m) - 0.5 * sp.eye(m, k=1) - 0.5 * sp.eye(m, k=-1)).tocsr()
    with pytest.raises(linalg._Stalled):
        linalg.gmres(lambda y: W @ y, lambda r: r, np.ones(m))


def test_ordered_backend_matches_the_lu_on_a_downhill_policy():
    """A 100×100 first-exit grid under its optimal policy, swept in order of the value: the
    ordered GMRES converges and agrees with the LU, values and visits."""
    p = grid_world(100, 100, formulation="fe").validate("fe")
    star = lmdp.solve(p, "fe")
    chain = evaluation._Chain(p, torch.exp(star.log_pi).numpy())
    N = p.nonterminal.numpy()
    system = chain.exit_system(N)
    ordered = linalg.SparseSystem(system.A, method="ordered")
    ordered.order = np.argsort(star.v.numpy()[N])
    direct = linalg.SparseSystem(system.A, method="direct")
    b = np.ones(system.A.shape[0])
    for transpose in (False, True):
        x = ordered.solve(b, transpose=transpose)
        assert ordered.last_backend == "ordered"
        assert ordered.backward_error <= linalg.ITERATIVE_ACCEPT
        np.testing.assert_allclose(x, direct.solve(b, transpose=transpose), rtol=1e-10)


def test_warm_started_evaluation_equals_the_cold_one(monkeypatch):
    """v0 (the trainer's last value) only changes where the iterative solvers start."""
    monkeypatch.setattr(linalg, "DIRECT_MAX_N", 200)
    p = grid_world(60, 60, formulation="fe").validate("fe")
    star = lmdp.solve(p, "fe")
    log_pi = lmdp.tilted_log_pi(p, 0.8 * star.v)
    cold = evaluate_policy(p, log_pi, "fe")
    warm = evaluate_policy(p, log_pi, "fe", v0=star.v)
    assert warm.objective == pytest.approx(cold.objective, rel=1e-11)
    np.testing.assert_allclose(warm.v.numpy(), cold.v.numpy(), rtol=1e-10)
    np.testing.assert_allclose(warm.mu.numpy(), cold.mu.numpy(), rtol=1e-8, atol=1e-15)


# ---------------------------------------------------------------------- the LU's memory cap
def test_the_memory_cap_makes_large_allocations_fail_and_is_lifted():
    """Inside the cap (here: no memory beyond what the process has) a fresh allocation fails
    with MemoryError, the way SuperLU's does; outside it the limit is what it was."""
    import resource
    before = resource.getrlimit(resource.RLIMIT_AS)
    with open("/proc/self/status") as f:
        vm = next(int(line.split()[1]) for line in f if line.startswith("VmSize:")) * 1024
    # more than the process's whole address space: no free chunk already mapped (a worker that ran
    # other tests may hold hundreds of MB of them) can serve it; np.empty touches no page
    with linalg._memory_cap(0.0):
        with pytest.raises(MemoryError):
            np.empty(vm + 2 ** 28, dtype=np.uint8)
    assert resource.getrlimit(resource.RLIMIT_AS) == before
    np.ones(3 * 10 ** 7)       # 240 MB


def _splu_out_of_memory(*a, **k):
    raise MemoryError


def test_lu_that_runs_out_of_memory_raises_factorization_too_large(monkeypatch):
    A = sp.identity(50, format="csr")
    monkeypatch.setattr(linalg.spl, "splu", _splu_out_of_memory)
    with pytest.raises(linalg.FactorizationTooLarge, match="more memory"):
        linalg.SparseSystem(A, method="direct").solve(np.ones(50))


def test_average_cost_evaluation_that_cannot_be_solved_raises_one_clear_error(monkeypatch):
    """Deflated GMRES made to fail, the iterative backends too, and the LU out of memory: a
    NumericalError that says so, never an out-of-memory kill."""
    p = _self_loop_graph(3000, 2, "ih")
    monkeypatch.setattr(evaluation, "_average_cost_deflated", lambda *a: None)
    monkeypatch.setattr(linalg.SparseSystem, "_solve_iterative", lambda *a: None)
    monkeypatch.setattr(linalg.spl, "splu", _splu_out_of_memory)
    with pytest.raises(NumericalError, match="average-cost evaluation of 3000 states.*memory"):
        evaluate_policy(p, p.log_p0, "ih")


# ---------------------------------------------------------------------- the cache
def test_evaluation_cache_solves_each_policy_once():
    p = grid_world(8, 8, formulation="fe").validate("fe")
    cache = EvaluationCache(p, "fe")
    a = cache(p.log_p0)
    assert cache(p.log_p0.clone()) is a and cache.solves == 1
    assert cache(p.log_p0, visitation=False) is a          # a full evaluation serves a v-only ask
    other = lmdp.tilted_log_pi(p, torch.arange(p.n, dtype=torch.float64) / p.n)
    b = cache(other, visitation=False)
    assert cache.solves == 2 and cache(other) is not b and cache.solves == 3   # visits were missing
    ref = evaluate_policy(p, other, "fe")
    assert cache(other).objective == ref.objective
    torch.testing.assert_close(cache(other).mu, ref.mu)


def test_exact_critic_trainer_solves_each_policy_once(tmp_path):
    """Log, critic and line search share the cache: at most one solve per accepted iterate
    plus one per rejected line-search candidate (here: none beyond the first step's)."""
    from conftest import compose
    from nmdp_torch.trainers import build_trainer
    cfg = compose("problem=grid", "formulation=fe", "critic=exact", "algo.iterations=6", "progress=false",
                  "checkpoint_every=100000")
    trainer = build_trainer(cfg, str(tmp_path))
    calls = []
    real = evaluation.evaluate_policy

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)
    import nmdp_torch.exact.evaluation as ev_mod
    ev_mod.evaluate_policy = counting
    try:
        m = trainer.fit()
    finally:
        ev_mod.evaluate_policy = real
    assert trainer.evaluations is trainer.critic.evaluations
    # one evaluation of the start, one per line-search candidate; nothing evaluated twice
    assert len(calls) == trainer.evaluations.solves
    assert trainer.evaluations.solves <= 1 + m["iterations"] + 3


@pytest.mark.parametrize("form", ["fe", "ih"])
def test_exact_critic_trainer_reaches_the_optimum_on_10k_states(tmp_path, form):
    """A 100×100 open grid (10⁴ states: the iterative backends, not the small-problem LU)."""
    from conftest import compose
    from nmdp_torch.trainers import build_trainer
    cfg = compose("problem=grid", "problem.height=100", "problem.width=100", "problem.layout=open",
                  f"formulation={form}", "critic=exact", "algo.iterations=40", "algo.target_gap=1e-8",
                  "progress=false", "checkpoint_every=100000")
    m = build_trainer(cfg, str(tmp_path)).fit()
    assert m["num_states"] == 10_000
    assert 0.0 <= m["relative_gap"] <= 1e-8, m
    assert m["iterations"] < 40


# ---------------------------------------------------------------------- 10⁵ states
@pytest.mark.slow
def test_average_cost_on_a_1e5_state_expander_matches_the_optimal_solve():
    """The reported case: IH evaluation of the optimal and the passive policy of a 10⁵-state
    random graph (it used to fail in BiCGSTAB and die in the LU's fill-in)."""
    p = random_graph(100_000, 4, seed=0, formulation="ih").validate("ih")
    sol = lmdp.solve(p, "ih")
    ev = evaluate_policy(p, sol.log_pi, "ih")
    assert ev.rho == pytest.approx(sol.rho, rel=1e-10)
    passive = evaluate_policy(p, p.log_p0, "ih")
    assert passive.rho >= sol.rho
    for e in (ev, passive):
        c = e.cost.numpy()
        pi = torch.exp(e.v.new_tensor(0) + (sol.log_pi if e is ev else p.log_p0)).numpy()
        Pi = sp.csr_matrix((pi, p.indices.numpy(), p.indptr.numpy()), shape=(p.n, p.n))
        r = c - e.rho - (e.v.numpy() - Pi @ e.v.numpy())
        assert np.abs(r).max() <= 1e-9 * max(1.0, float(e.v.abs().max()))
