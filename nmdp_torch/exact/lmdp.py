"""Exact optimal solutions of tabular LMDPs (MATH.md §2).

With z = exp(−v) and G[z](x) = Σ_{x'} P0(x'|x) z(x'):

* FE:  z_N = exp(−q_N) (P0_NN z_N + P0_N𝒯 exp(−q_𝒯)), one sparse linear solve.
* IH:  λ z = diag(exp(−q)) P0 z, the principal eigenvector; average cost c* = −log λ.
* IHD: z = exp(−q) ⊙ P0 z^γ, i.e. v = q − log G[exp(−γ v)], solved in log space.

The optimal policy is u*(x'|x) ∝ P0(x'|x) exp(−ḡ v*(x')) (ḡ = γ for IHD, 1 otherwise).

On large problems z underflows (v of a few hundred nats is e^{-700}), so every
formulation also has a log-space Newton solver, *soft policy iteration*: evaluate the
current tilted policy exactly (a sparse linear solve in v, no exponentials), re-tilt P0 by
exp(−ḡ v), repeat. It is Newton's method on the log-space Bellman equation and converges
in a handful of iterations. ``solve`` uses the z-space form where z is representable and
polishes with Newton steps until the Bellman residual is below ``tol``; above 2000 states it
first tries ordered Gauss–Seidel sweeps in log space (:mod:`.sweeping`, docs/MATH.md §2b),
which need no linear algebra. Whatever the route, the answer returned has been verified by
the Bellman residual of the v returned, or :class:`NumericalError` is raised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse import csgraph

from ..formulation import Formulation
from ..problems.successors import segment_logsumexp
from ..problems.tabular import TabularProblem
from .evaluation import NumericalError, evaluate_policy
from .linalg import DIRECT_MAX_N, SingularSystemError, SparseSystem

Z_MIN = 1e-250  # below this z-space solutions lose their digits to underflow
Z_TRUSTED_STEPS = 1e6   # a z solve whose ‖A⁻¹‖∞ exceeds this gets at least one Newton step (exact evaluation)
Z_CHECK_MAX_N = 1000     # ... checked up to this many unknowns


@dataclass
class Solution:
    v: torch.Tensor           # (n,) optimal value (IH: differential value, μ*·v = 0 when solved
                              # directly, v = 0 at the cheapest state when swept)
    tilt: torch.Tensor        # (n,) f* = ḡ v*, the optimal tilt (up to a constant)
    objective: float          # J* (FE/IHD: Σ μ0 v*, IH: c*)
    log_pi: torch.Tensor      # (nnz,) the optimal policy on P0's edges
    residual: float           # max |Bellman residual| (log space)
    iterations: int           # Newton (soft policy iteration) steps taken
    method: str
    rho: float | None = None  # IH: c*
    by_step: bool = False     # IHD: v is a Newton iterate (an exact policy evaluation) whose step settled
                              # within tol, not judged by the residual, which bounds its error only by r/(1 − γ)


def gbar(formulation: Formulation | str, gamma: float | None = None) -> float:
    return Formulation.of(formulation, gamma).gbar


LARGE_TILT = 2.0 ** 20    # |f| above which tilted_log_pi shifts f per row (ulp(2^20) ≈ 2e-10)


def tilted_log_pi(problem: TabularProblem, f: torch.Tensor) -> torch.Tensor:
    """log Π(x'|x) of Π ∝ P0 exp(−f(x')) on every edge (logsumexp per row).

    f is shifted by its smallest value over each row's successors first: the logsumexp of
    logits of size |f| is rounded to ulp(|f|), which at IHD's f ≈ c/(1 − γ) ~ 1e10 left every
    row's probabilities summing to 1 ± 1e-6, and the evaluated value of such a policy off by
    3e-7 relative (γ = 1 − 1e-10, below v* even). Shifted, the logits are the exactly
    representable differences f(x') − min f and each row is normalised to rounding. Only tilts
    beyond ``LARGE_TILT`` are shifted: below it the rounding is at most 1e-10 and the shift
    would move every evaluation at rounding level, which a nearly trapped policy amplifies
    (tests/test_exact_large.py "trapped" flips between two +inf-or-finite verdicts)."""
    fj = f[problem.indices]
    finite = fj[torch.isfinite(fj)]
    if finite.numel() and float(finite.abs().max()) > LARGE_TILT:
        low = torch.full((problem.n,), torch.inf, dtype=fj.dtype).scatter_reduce(0, problem.edge_row, fj, reduce="amin")
        low = torch.where(torch.isfinite(low), low, torch.zeros_like(low))
        fj = fj - low[problem.edge_row]
    logits = problem.log_p0 - fj
    return logits - segment_logsumexp(logits, problem.edge_row, problem.n)[problem.edge_row]


def bellman_residual(problem: TabularProblem, v: torch.Tensor, formulation: Formulation | str,
                     gamma: float | None = None, rho: float | None = None) -> torch.Tensor:
    """Residual of the log-space Bellman equation at every relevant state.

    FE (non-terminal x): v − q + log G[e^{−v}];  IHD: v − q + log G[e^{−γv}];
    IH: v + c* − q + log G[e^{−v}].
    """
    formulation = Formulation.of(formulation, gamma)
    g = formulation.gbar
    logG = segment_logsumexp(problem.log_p0 - g * v[problem.indices], problem.edge_row, problem.n)
    r = v - problem.q + logG
    if formulation.average_cost:
        r = r + rho
    if formulation.first_exit:
        r = r[problem.nonterminal]
    return r


def solve(problem: TabularProblem, formulation: Formulation | str, gamma: float | None = None, *,
          tol: float = 1e-12, max_newton: int = 100, method: str = "auto") -> Solution:
    """The optimal value, policy and objective of an LMDP (see module docstring).

    The answer is verified: the Bellman residual of the returned v (the one reported in
    ``Solution.residual``) is at most ``ACCEPT`` × max(1, max|v|). Starts are tried in order
    (the z-space answer, then the passive policy, which is always proper) and log-space
    value iteration is the last resort; if none verifies, :class:`NumericalError` is raised
    rather than a wrong answer returned.
    """
    if problem.cost_type != "lmdp":
        raise ValueError("solve() is for LMDP costs; use exact.nmdp.solve for NMDPs")
    formulation = Formulation.of(formulation, gamma)
    if formulation.finite_horizon:
        raise ValueError(f"formulation {formulation} has no LMDP solve here (fe, ihd, ih)")
    if method not in ("auto", "direct", "sweep"):
        raise ValueError(f"unknown method {method!r} (auto, direct, sweep)")
    # problems the formulation cannot pose, refused by name before any route is tried (every route
    # fails on them, and value iteration took minutes to say so): two closed classes under P0 for
    # average cost (they stay two under every tilt: no single c*), a state that cannot reach a
    # terminal, or an optimum of -inf, for first exit
    if formulation.average_cost:
        problem._validate_unichain()
    if formulation.first_exit:
        problem._validate_first_exit()
    best, failures = None, []
    if formulation.first_exit and method != "sweep":
        with np.errstate(all="ignore"):
            v = _fe_gth(problem)
        if v is not None:
            sol = _newton(problem, formulation, gamma, v, tol, max_newton, "gth-z-solve")
            reason = _rejection(problem, formulation, sol)
            if reason is None:
                return sol
            failures.append(f"{sol.method}: {reason}")
            best = sol

    def renewal(guess):        # (answer, None) if it can be returned, else (answer or None, why not)
        try:
            sol = _ih_renewal(problem, guess=guess)
        except (NumericalError, SingularSystemError) as e:
            return None, str(e)
        why = _rejection(problem, formulation, sol)
        return sol, (None if why is None else f"{sol.method}: {why}")

    if method == "sweep" or (method == "auto" and problem.n > SWEEP_MIN_N):
        sol = _sweep(problem, formulation, gamma, tol)
        reason = _rejection(problem, formulation, sol)
        if reason is None and formulation.average_cost and problem.n <= RENEWAL_MAX_N \
                and sol.residual > 1e-11 * max(1.0, float(sol.v.abs().max())):
            # verified, but far from rounding: c*'s error is only bounded by the residual
            # (a 3000-state lazy ring: c = 1.3e-7 at residual 4.7e-5, where the renewal, scaled by
            # the sweeps' v, reaches 6.8e-7 with c = 1.5e-11); keep the tighter of the two
            polished, why = renewal(sol.v)
            if why is None and polished.residual < sol.residual:
                return polished
        if reason is None:
            return sol
        failures.append(f"{sol.method}: {reason} after {sol.iterations} sweeps")
        best = sol
    if problem.n <= DIRECT_MAX_N:
        starts = {"fe": [lambda: _fe_z(problem)], "ih": [lambda: _ih_z(problem)],
                  "ihd": [lambda: (problem.q.clone(), "newton")]}[formulation.name]
        if formulation.discounted and best is not None and bool(torch.isfinite(best.v).all()):
            # the sweeps' v, when Newton from q does not settle (γ = 1 − 1e-10 on a 2500-state
            # random graph); second, since it can also be far off (100 % on a 2600-state ring)
            swept = best.v.clone()
            starts.append(lambda: (swept.clone(), "sweep"))
    else:   # no sparse LU at this size: Newton (AMG / Krylov solves) from the best iterate so far
        starts = [lambda: (best.v.clone(), "sweep")] if best is not None else []
    starts.append(lambda: (_passive_value(problem, formulation, gamma), "passive"))
    for start in starts:
        try:
            with np.errstate(all="ignore"):
                v, label = start()
            if not bool(torch.isfinite(v).all()):
                failures.append(f"{label}: non-finite start")
                continue
            sol = _newton(problem, formulation, gamma, v, tol, max_newton, label)
        except (NumericalError, SingularSystemError) as e:
            failures.append(str(e))
            continue
        reason = _rejection(problem, formulation, sol)
        if reason is None:
            return sol
        failures.append(f"{sol.method}: {reason}")
        if best is None or sol.residual < best.residual:
            best = sol
    if formulation.average_cost and problem.n <= RENEWAL_MAX_N:
        # scaled by path costs, then by the best iterate so far (where v spans 10⁴ nats, path
        # costs drift hundreds of nats from v over a long chain, past y's float64 range)
        guesses = [None] + ([best.v] if best is not None and bool(torch.isfinite(best.v).all()) else [])
        for guess in guesses:
            sol, why = renewal(guess)
            if why is None:
                return sol
            failures.append(why)
    if problem.n <= VALUE_ITERATION_MAX_N:
        v0 = best.v if best is not None and bool(torch.isfinite(best.v).all()) else None
        sol = solve_by_iteration(problem, formulation, gamma, tol=tol, v0=v0)
        reason = _rejection(problem, formulation, sol)
        if reason is None:
            return sol
        failures.append(f"value iteration: {reason} after {sol.iterations} sweeps")
    raise NumericalError(f"lmdp.solve({formulation}) could not verify any answer on {problem.name} "
                         f"({problem.n} states): " + "; ".join(failures))


# Above this, ordered Gauss–Seidel sweeps come first (exact/sweeping.py): a sparse LU fills in
# badly on wide stencils and on expanders (measured: 89–140 s for a 10⁴-state random graph with
# 6 successors per state, where the sweeps take 0.4 s; benchmarks/tabular.py).
SWEEP_MIN_N = 2_000


def _sweep(problem, formulation, gamma, tol) -> "Solution":
    from .sweeping import sweep_solve
    formulation = Formulation.of(formulation, gamma)
    g = formulation.gbar
    # cheapest-path costs to the exits (IHD, IH: to the cheapest states) order the sweeps
    if formulation.first_exit:
        targets = problem.terminal.numpy()
    else:   # the states whose stay is cheapest, where the average-cost sweeps pin v = 0
        from .sweeping import stay_cost
        stay = stay_cost(problem.indptr.numpy(), problem.indices.numpy(), problem.log_p0.numpy(), problem.q.numpy())
        targets = stay == stay.min()
    path, hops = _path_value(problem, targets, with_hops=True)
    path = path.numpy()
    v0 = problem.q.numpy() if formulation.discounted else path
    v, rho, sweeps, newton_steps, marched = sweep_solve(problem, formulation, gamma, v0, tol=tol, rank=path,
                                                        depth=hops)
    vt = torch.from_numpy(v)
    res = bellman_residual(problem, vt, formulation, gamma, rho if formulation.average_cost else None).abs().max().item() \
        if np.all(np.isfinite(v)) else math.inf
    log_pi = tilted_log_pi(problem, g * vt)
    if formulation.average_cost:
        # v keeps v(x_ref) = 0 at the cheapest state: μ*·v = 0 would need the optimal chain's
        # stationary distribution, a pinned solve whose conditioning is the return time to one
        # state (~n steps on an expander: minutes at 10⁴ states, where the sweeps take seconds)
        objective = rho
    else:
        objective = float(problem.mu0 @ vt)
    return Solution(v=vt, tilt=g * vt, objective=objective, log_pi=log_pi, residual=res, iterations=sweeps,
                    method=("march+" if marched else "") + (f"sweep+newton({newton_steps})" if newton_steps else "sweep"),
                    rho=objective if formulation.average_cost else None)


ACCEPT = 1e-9                 # verified: max|Bellman residual| ≤ ACCEPT · max(1, max|v|)
NEWTON_STEP_ACCEPT = 1e-8     # IHD: a Newton iterate certified by its step, ≤ this · max(1, max|v|) (at
                              # γ = 1 − 1e-12 the steps jitter at ~2e-9: the rounded tilt; a start whose
                              # steps stay large is not certified: 3 % off c* on an 8000-state graph)
VALUE_ITERATION_MAX_N = 200_000


def _verified(sol: "Solution") -> bool:
    scale = max(1.0, float(sol.v.abs().max())) if bool(torch.isfinite(sol.v).all()) else math.inf
    return math.isfinite(sol.objective) and sol.residual <= ACCEPT * scale


def _rejection(problem: TabularProblem, formulation: Formulation, sol: "Solution") -> str | None:
    """Why ``sol`` cannot be returned (None: it can): its Bellman residual, or a value outside
    what any policy can achieve. The residual bounds c*'s error only absolutely (|c − c*| ≤
    max|r|, docs/MATH.md §2a), and where v spans 10⁴ nats a residual of 1e-9 × max|v| can exceed
    c* itself: sweeps on a 3000-state lazy ring "verified" an average cost of −8.7e-9 with q ≥ 0.
    Bounds: c* ≥ min q (KL ≥ 0) and c* ≤ q(x) − log P0(x|x) (staying at x for ever);
    IHD: min q/(1 − γ) ≤ v* ≤ max q/(1 − γ) (the passive policy's cost bounds it above); FE with q ≥ 0: v* ≥ min(0, min terminal q)."""
    if not _verified(sol):
        return f"residual {sol.residual:.3g}"
    q = problem.q.numpy()

    def slack(bound):
        return 1e-12 * max(1.0, abs(bound))

    if formulation.average_cost:
        c = sol.objective
        if c < q.min() - slack(q.min()):
            return f"average cost {c:.6g} below min q = {q.min():.6g} (impossible; residual {sol.residual:.3g})"
        from .sweeping import stay_cost
        stay = stay_cost(problem.indptr.numpy(), problem.indices.numpy(), problem.log_p0.numpy(), q)
        if bool((problem.indices == problem.edge_row).any()):   # else stay_cost is q, no bound
            x = int(np.argmin(stay))                             # +inf where a state cannot stay
            if c > stay[x] + slack(stay[x]):
                return (f"average cost {c:.6g} above {stay[x]:.6g}, the cost of staying at state {x} "
                        f"(impossible; residual {sol.residual:.3g})")
        return None
    v = sol.v.numpy()
    scale = ACCEPT * max(1.0, float(np.abs(v).max()))
    if formulation.discounted and not sol.by_step and sol.residual > scale * (1.0 - formulation.gamma):
        # the Bellman map contracts by γ: a residual r bounds v's error only by r/(1 − γ), and
        # float64 rounds the residual to ~ε|v| (sweeps at γ = 1 − 1e-10 on an 8000-state graph:
        # residual 0.0048 passed the plain check, and J(1 − γ) was 1e-4 off c*); only Newton's
        # exact evaluations can certify v there
        return (f"residual {sol.residual:.3g} bounds v's error only by {sol.residual / (1.0 - formulation.gamma):.3g} "
                f"at γ = {formulation.gamma!r}")
    if formulation.discounted:
        low, high = q.min() / (1 - formulation.gamma), q.max() / (1 - formulation.gamma)
        if v.min() < low - scale or v.max() > high + scale:
            return f"a value outside [{low:.6g}, {high:.6g}] (impossible; residual {sol.residual:.3g})"
        return None
    terminal = problem.terminal.numpy()        # a mask (problem.nonterminal is an index array)
    if formulation.first_exit and terminal.any() and not terminal.all() and q[~terminal].min() >= 0:
        low = min(0.0, q[terminal].min())
        if v[~terminal].min() < low - scale:
            return f"a value {v[~terminal].min():.6g} below {low:.6g} (impossible; residual {sol.residual:.3g})"
    return None


_ILL = " (ill-conditioned)"   # a start label's suffix: _newton takes at least one step from it


def _fe_z(problem: TabularProblem) -> tuple[torch.Tensor, str]:
    """First exit in z space: one sparse linear solve, kept representable by scaling.

    z = e^{−v} spans e^{−(thousands)} on large problems and underflows. Writing z = e^{−s} y
    with a guess s ≈ v is a diagonal similarity of the same linear system,
        (I − diag(e^{s−q}) P0_NN diag(e^{−s})) y_N = e^{s−q} ⊙ (P0_N𝒯 e^{−q_𝒯}),
    whose entries e^{s_i − q_i − s_j} P0_ij stay O(1) when neighbouring guesses are close, and
    whose solution y = e^{s−v} stays representable when s is within a few hundred nats of v
    (the LU keeps diagonal pivots, so tiny components keep their relative accuracy).
    Guesses tried: s = 0 (the plain z solve); the cheapest deterministic path costs scaled to
    match v where the plain solve was representable; then log-space Newton iterates.
    """
    zero = torch.zeros_like(problem.q)
    v, partial, ill = _fe_scaled_solve(problem, zero)
    if v is not None:
        return v, "z-linear-solve" + _ILL * ill
    # Where z was representable (near the exits) v is exact; fit the path costs to it there,
    # v ≈ α · path, and use α · path as the guess everywhere.
    path = _path_value(problem, problem.terminal.numpy())
    ok = torch.isfinite(partial) & (path > 1.0) & ~problem.terminal
    alpha = float((partial[ok] * path[ok]).sum() / (path[ok] ** 2).sum()) if bool(ok.any()) else 1.0
    guess = alpha * path
    for newton_steps in range(8):
        v, _, ill = _fe_scaled_solve(problem, guess)
        if v is not None:
            return v, "scaled-z-solve" + (f" after {newton_steps} newton" if newton_steps else "") + _ILL * ill
        guess = evaluate_policy(problem, tilted_log_pi(problem, guess), "fe", visitation=False).v
    return guess, "newton"


GTH_FIRST_MAX_WORK = 2e9   # FE: GTH before any other route up to this many multiply-adds (~2 s)
ROW_SCALE_MAX_LOG = 700.0  # rows of the z system are scaled by e^{min(q, this)}


def _fe_gth(problem: TabularProblem) -> torch.Tensor | None:
    """First exit by GTH elimination of the z system (exact/gth.py), solved in log space.

    z_N = e^{−q_N} ⊙ (P0_NN z_N + P0_N𝒯 e^{−q_𝒯}) is an M-matrix system whose row sums, the
    exit rates 1 − e^{−q} Σ_N P0 = −expm1(−q) + e^{−q} P0(x → 𝒯), are formed from the edges to
    full relative precision (P0's rows taken as exactly stochastic), so GTH solves it
    componentwise to ~nε whatever its conditioning: a zero-cost ring whose exit takes 10¹⁵
    steps, where the pivoted LU's smooth error of ε × that survived a 4e-16 residual (v = 0.19
    where v* = 0 at 2500 states). The substitutions run in log space, so z = e^{−v} needs no
    scaling guess however far it underflows. Row i is scaled by e^{min(q_i, 700)} to keep its
    entries O(1). None where it does not apply: an exit rate < 0 (q < 0 with too little mass
    to 𝒯), a coupling e^{−q} P0 below float64's range, or a band too costly: beyond
    ``GTH_FIRST_MAX_WORK`` where every unscaled exit rate is ≥ 1/``Z_TRUSTED_STEPS`` (then
    ‖A⁻¹‖∞ ≤ 1/min exit and the other routes are accurate too), beyond GTH's own caps where
    some is not (states that cost ~0 and rarely exit: the ill-conditioned case)."""
    from .gth import GTHFactors, GTHZeroPivot, gth_plan, solve_log
    terminal = problem.terminal.numpy()
    N = np.flatnonzero(~terminal)
    if N.size == 0 or not terminal.any():
        return None
    P = problem.scipy_P0()
    q = problem.q.numpy()
    qN = q[N]
    PN = P[N].tocoo()
    into_N = ~terminal[PN.col]
    local = -np.ones(problem.n, dtype=np.int64)
    local[N] = np.arange(N.size)
    log_r = np.minimum(qN, ROW_SCALE_MAX_LOG)
    shrink = np.exp(log_r - qN)                       # e^{−(q − min(q, 700))} ≤ 1
    off = into_N & (PN.row != local[PN.col])
    rows, cols = PN.row[off], local[PN.col[off]]
    coupling = PN.data[off] * shrink[rows]
    if np.any((coupling == 0) & (PN.data[off] > 0)):
        return None
    to_exit = np.bincount(PN.row[~into_N], PN.data[~into_N], N.size)
    with np.errstate(over="ignore"):
        exit_rate = np.exp(log_r) * -np.expm1(-qN) + shrink * to_exit
    if not (np.all(np.isfinite(exit_rate)) and np.all(exit_rate >= 0)):
        return None
    A = sp.csr_matrix((-coupling, (rows, cols)), shape=(N.size, N.size))
    plan = gth_plan(A)
    # A⁻¹ ≥ 0 and A 1 = exit, so ‖A⁻¹‖∞ ≤ 1 / min exit (for the unscaled rows, exit/r)
    well_conditioned = float(np.min(exit_rate * np.exp(-log_r))) * Z_TRUSTED_STEPS >= 1.0
    if not (plan.feasible and (plan.work <= GTH_FIRST_MAX_WORK or not well_conditioned)):
        return None
    try:
        factors = GTHFactors(A, exit_rate, plan)
    except GTHZeroPivot:
        return None
    # log b = log r − q + log Σ_𝒯 P0 e^{−q_𝒯}
    T = ~into_N
    log_b = np.full(N.size, -np.inf)
    if T.any():
        terms = torch.from_numpy(np.log(PN.data[T]) - q[PN.col[T]])
        log_b = segment_logsumexp(terms, torch.from_numpy(PN.row[T]), N.size).numpy()
    log_b = log_b + log_r - qN
    log_z = solve_log(factors, log_b)
    if not np.all(np.isfinite(log_z)):
        return None
    v = problem.q.clone()
    v[torch.from_numpy(N)] = torch.from_numpy(-log_z)
    return v


def _fe_scaled_solve(problem: TabularProblem, s: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor, bool]:
    """v from the scaled z system with guess ``s`` (see :func:`_fe_z`): (v, v, ill) if y stayed
    representable, else (None, v with NaN where y did not, False); ``ill``: the solve's
    ‖A⁻¹‖∞ is beyond ``Z_TRUSTED_STEPS``, so its small residual does not vouch for v."""
    N = problem.nonterminal.numpy()
    T = np.flatnonzero(problem.terminal.numpy())
    P = problem.scipy_P0()
    q, sv = problem.q.numpy(), s.numpy()
    PN = P[N]
    PNN = PN[:, N].tocoo()
    sN, qN = sv[N], q[N]
    v = problem.q.clone()
    with np.errstate(over="ignore", under="ignore"):
        scaled = PNN.data * np.exp(sN[PNN.row] - qN[PNN.row] - sN[PNN.col])
        PNT = PN[:, T].tocoo()
        b = np.zeros(N.size)
        np.add.at(b, PNT.row, PNT.data * np.exp(sN[PNT.row] - qN[PNT.row] - q[T][PNT.col]))
    if not (np.all(np.isfinite(scaled)) and np.all(np.isfinite(b))):
        v[torch.from_numpy(N)] = float("nan")
        return None, v, False
    loops = PNN.row == PNN.col        # the self-loops go on the diagonal, formed without cancellation
    diag = _loop_diagonal(_mass_away(P)[N], PNN.row[loops], -qN)
    scaled = np.where(loops, 0.0, scaled)
    A = sp.diags(diag, format="csr") - sp.csr_matrix((scaled, (PNN.row, PNN.col)), shape=(N.size, N.size))
    system = SparseSystem(A)
    y = system.solve(b)
    good = np.isfinite(y) & (y > Z_MIN) & (y < 1.0 / Z_MIN)
    with np.errstate(divide="ignore", invalid="ignore"):
        vN = np.where(good, sN - np.log(np.where(good, y, 1.0)), np.nan)
    v[torch.from_numpy(N)] = torch.from_numpy(vN)
    ill = False
    if good.all() and N.size <= Z_CHECK_MAX_N:
        # ‖A⁻¹‖∞ (A an M-matrix: A⁻¹1 ≥ 0, one more solve with the same factors) bounds how far
        # rounding carries y: a smooth error of ε‖A⁻¹‖ leaves no trace in the Bellman residual
        # (zero costs on an 800-state ring of random rates: v = 4e-5 where v* = 0, residual 5e-16).
        # Only up to Z_CHECK_MAX_N: the Newton step's evaluation of such a chain needs GTH
        # (dense, m³: 2500 unknowns took 20+ min of steps at load 8), and above GTH's size it
        # cannot do better at all (its untrusted states become +inf; a 10⁵-state line ran > 30 min)
        with np.errstate(all="ignore"):
            steps = system.solve(np.ones(N.size))
        ill = not float(np.max(steps, initial=0.0)) <= Z_TRUSTED_STEPS
    return (v if good.all() else None), v, ill


def _ih_z(problem: TabularProblem) -> tuple[torch.Tensor, str]:
    """Average cost in z space: the principal eigenvector of G = diag(e^{−q}) P0, by inverse
    iteration, kept representable by the same diagonal scaling as :func:`_fe_z` (the
    eigenvector of diag(e^{s}) G diag(e^{−s}) is y = e^{s} z, same eigenvalue)."""
    zero = torch.zeros_like(problem.q)
    # A few iterations settle the large components; if the rest underflow or are still
    # moving, fit the scaling to what settled.
    v, partial, sigma = _ih_scaled_eigenvector(problem, zero, max_iterations=15)
    if v is not None:
        return v, "eigenvector"
    q = problem.q.numpy()
    path = _path_value(problem, q == q.min())
    for attempt in range(3):
        # Inverse iteration settles components from the cheapest states outward: fit the
        # path costs to the inner half of what has settled, then retry with that scaling.
        if not bool(torch.isfinite(partial).any()):
            break         # nothing settled to fit a scaling to: Newton from the path costs
        settled = torch.isfinite(partial) & (partial < 0.5 * float(partial[torch.isfinite(partial)].max()))
        ok = settled & (path > 1.0)
        alpha = float((partial[ok] * path[ok]).sum() / (path[ok] ** 2).sum()) if bool(ok.any()) else 1.0
        v, partial, sigma = _ih_scaled_eigenvector(problem, alpha * path, sigma=sigma)
        if v is not None:
            return v, "scaled-eigenvector"
    return path, "newton"


def _ih_scaled_eigenvector(problem: TabularProblem, s: torch.Tensor, max_iterations: int = 200,
                           sigma: float | None = None):
    """(v, v) from the principal eigenvector of the scaled G' = diag(e^{s}) G diag(e^{−s}),
    or (None, v with NaN where the eigenvector left the representable range) if it
    underflows or has not converged within ``max_iterations``.

    Noda's iteration: inverse iteration with the shift σ = max_i (G'y)_i / y_i, the
    Collatz–Wielandt upper bound on the eigenvalue, so σI − G' stays a nonsingular M-matrix;
    its diagonally pivoted LU solves accurately componentwise, so components 1e-200 below
    the largest keep their digits, and the shifts converge quadratically. ``sigma``: a known
    upper bound on the eigenvalue to start from (the scaling does not change it). Also
    returns the last shift.
    """
    P = problem.scipy_P0().tocoo()
    q, sv = problem.q.numpy(), s.numpy()
    n = problem.n
    nan = torch.full_like(problem.q, float("nan"))
    with np.errstate(over="ignore", under="ignore"):
        data = P.data * np.exp(sv[P.row] - q[P.row] - sv[P.col])
    if not np.all(np.isfinite(data)):
        return None, nan, sigma
    G = sp.csr_matrix((data, (P.row, P.col)), shape=(n, n))
    I = sp.identity(n, format="csr")
    y, log_y = np.ones(n), np.zeros(n)
    sigma = float(np.max(G @ y)) if sigma is None else sigma
    system, system_sigma = None, None
    for _ in range(max_iterations):
        # Refactor only while the shift still moves appreciably: once σ is within 1e-9 of
        # itself, inverse iteration with the slightly larger (still ≥ λ) factored shift
        # converges at ratio (σ − λ)/(σ − λ₂) ≈ 0 anyway, and each LU costs seconds at 10⁶ states.
        if system is None or system_sigma - sigma > 1e-9 * abs(sigma):
            system, system_sigma = SparseSystem(sigma * I - G, method="direct"), sigma
        x = system.solve(y)
        if not np.all(np.isfinite(x)) or np.min(x) <= 0:
            break     # σ hit the eigenvalue to rounding: y is as good as it gets
        y = x / np.max(x)
        if np.min(y) <= Z_MIN:   # underflow: this scaling cannot represent the eigenvector
            with np.errstate(divide="ignore"):
                vv = np.where(y > Z_MIN, sv - np.log(np.maximum(y, Z_MIN)), np.nan)
            return None, torch.from_numpy(vv - np.nanmin(vv)), sigma
        sigma = min(sigma, float(np.max((G @ y) / y)))
        # The shift converges quadratically; the smallest components of y last (each
        # iteration shrinks the other eigenvectors' share by (σ − λ)/(σ − λ₂)).
        new_log_y = np.log(y)
        if np.max(np.abs(new_log_y - log_y)) <= 1e-13 * max(1.0, float(np.max(np.abs(new_log_y)))):
            break
        log_y = new_log_y
    else:
        vv = sv - np.log(y)
        return None, torch.from_numpy(vv - vv.min()), sigma
    vv = sv - np.log(y)
    v = torch.from_numpy(vv - vv.min())
    return v, v, sigma


class RenewalFailed(NumericalError):
    """A renewal solve that failed at one reference state, with where the next should be."""

    def __init__(self, message: str, reference: int, crossing: int | None):
        super().__init__(message)
        self.reference, self.crossing = reference, crossing


RENEWAL_MAX_N = 5_000     # bisection on c*: ~85 sparse LU solves of n − 1 unknowns


def _ih_renewal(problem: TabularProblem, max_anchors: int = 4, guess: torch.Tensor | None = None) -> Solution:
    """Average cost by renewal at a reference state (:func:`_ih_renewal_at`), re-anchored where
    the first reference was a poor one.

    Where the optimal chain nearly splits into blocks, c* is (to rounding) the rate of the
    cheapest block B. Anchored at r outside B, c* lies within the coupling (e^{-hundreds} of
    nats) of c_N, the rate at which avoiding r is itself fair, where the first-exit system is
    singular: the bisection then stops short of c* and the cycle from r does not close
    (measured: F = −5e-6 at the last positive solve). Just above c_N the solve's answer is
    dominated by −φ_B/ε (φ_B the Perron vector of B, ε the small negative eigenvalue), so the
    next reference is where that negative part is largest in z (not in the scaled y); anchored
    in B the system is well conditioned at c*. Each answer is judged by its Bellman residual."""
    def at_rounding(sol):   # verified can still leave r's equation 1e-7 off where v spans 10³ nats
        return sol.residual <= 1e-13 * max(1.0, float(sol.v.abs().max()))

    best, anchor, tried, failure = None, None, [], None
    while len(tried) < max_anchors:
        try:
            sol, r, peak = _ih_renewal_at(problem, anchor, guess=guess)
        except RenewalFailed as e:       # anchored outside the cheapest block, z can leave the range too
            failure, r, peak = e, e.reference, e.crossing
        else:
            if best is None or sol.residual < best.residual:
                best = sol
        tried.append(r)
        if (best is not None and at_rounding(best)) or peak is None or peak in tried:
            break
        anchor = peak
    if best is None:
        raise NumericalError(f"{failure} (anchored at {', '.join(map(str, tried))})")
    return best


def _ih_renewal_at(problem: TabularProblem, r: int | None = None,
                   guess: torch.Tensor | None = None) -> tuple[Solution, int, int]:
    """Average cost as a first exit to a recurrent state r (docs/MATH.md §2b): for a rate c,
    z_c(x) = E_P0[exp(−Σ (q − c)) up to the first visit to r] solves the linear system
    (I − diag(e^{c−q}) P0_NN) z_N = e^{c−q} P0_{N r}  (N: every state but r, z(r) = 1),
    and c* is the rate at which the cycle from r back to r is fair,
    F(c) = c − q(r) + log Σ_x' P0(x'|r) z_c(x') = 0. F increases with c, and c* lies in
    [min q, max q] (the passive chain's average cost bounds it above), so bisection finds it;
    then v = −log z_{c*}, v(r) = 0. No policy is evaluated, so an optimal chain that nearly
    splits (crossing probabilities below float64's range) is no obstacle, and where z is
    representable after scaling by the cheapest path costs to r, the answer is verified by
    its Bellman residual like any other. Beyond c_N, the rate at which avoiding r is itself
    fair, the series that defines z_c diverges: the solve's answer is then not positive, and F
    counts as +∞."""
    from .sweeping import stay_cost
    n = problem.n
    q = problem.q.numpy()
    P = problem.scipy_P0().tocsr()
    if r is None:
        stay = stay_cost(problem.indptr.numpy(), problem.indices.numpy(), problem.log_p0.numpy(), q)
        r = int(np.argmin(stay))
    N = np.flatnonzero(np.arange(n) != r)
    PNN = P[N][:, N].tocoo()
    to_r = np.asarray(P[N][:, [r]].todense()).ravel()
    row_r = P[r].tocoo()
    loops = PNN.row == PNN.col
    # z spans e^{-(thousands)} where costs spike: solve for y = e^{s} z instead, s the cheapest
    # path cost to r in the jump chain at the rate min q: leaving x by x' costs
    # −log[e^{−a} P0(x'|x) / (1 − e^{−a} P0(x|x))] ≥ 0, a = q(x) − min q, the stay folded in as
    # the geometric series it is. Path costs of the step chain (q − min q − log P0 per step)
    # ignore that series and overshoot v by ~log(1/(1 − P0(x|x))) per lazy state: 7–14 nats a
    # hop on a lazy ring, past float64's range of y beyond ~60 hops. Scaled so, each row's
    # off-diagonal entries are at most e^{c − min q} times its diagonal.
    away = _mass_away(P)
    if guess is not None:     # an approximate v (e.g. the sweeps'): y ≈ 1 where it is close
        sv = guess.numpy() - float(guess[r])
    else:
        a = q - q.min()
        Pc = P.tocoo()
        stay_diag = _loop_diagonal(away, Pc.row[Pc.row == Pc.col], -a)
        with np.errstate(divide="ignore"):
            sv, _ = _cheapest_paths(Pc, a + np.log(stay_diag), np.arange(n) == r)
        sv = np.where(np.isfinite(sv), sv, 0.0)
    sN, qN = sv[N], q[N]
    log_w_r = np.log(row_r.data) - sv[row_r.col]
    # what does not depend on c, formed once for the ~85 solves of the bisection
    off, loop_rows = away[N], PNN.row[loops]
    log_edge = np.where(loops, -np.inf, np.log(PNN.data) + sN[PNN.row] - qN[PNN.row] - sN[PNN.col])
    into = np.flatnonzero(to_r > 0)
    log_rhs = sN[into] - qN[into] + np.log(to_r[into])

    crossing = [None]       # a state of the block that made the last failed solve fail

    def z_at(c: float):
        with np.errstate(over="ignore", under="ignore"):
            diag = _loop_diagonal(off, loop_rows, c - qN)
            A = sp.diags(diag, format="csr") - sp.csr_matrix((np.exp(log_edge + c), (PNN.row, PNN.col)),
                                                             shape=(N.size, N.size))
            rhs = np.zeros(N.size)
            rhs[into] = np.exp(log_rhs + c)
            try:
                yN = SparseSystem(A, method="direct").solve(rhs)
            except SingularSystemError:       # exactly singular at this rate: c_N, or past it
                return None, math.inf
        if not (np.all(np.isfinite(yN)) and np.all(yN > 0)):
            # past c_N the solve's answer is dominated by −φ_B/ε, φ_B the Perron vector of the
            # block that is cheaper to stay in than r's: its largest unscaled negative part
            # (log|z| = log|y| − s) marks that block, a better reference
            neg = np.isfinite(yN) & (yN < 0)
            if neg.any():
                with np.errstate(divide="ignore"):
                    score = np.where(neg, np.log(np.where(neg, -yN, 1.0)) - sN, -np.inf)
                crossing[0] = int(N[np.argmax(score)])
            return None, math.inf
        y = np.ones(n)
        y[N] = yN
        return y, c - q[r] + float(torch.logsumexp(torch.from_numpy(log_w_r + np.log(y[row_r.col])), 0))

    # c* ∈ [min q, max q] (F(min q) ≤ 0: z ≤ 1 there; F(max q) ≥ 0: z ≥ 1)
    lo, hi = float(q.min()), float(q.max()) + 1.0
    z_lo, f_lo = z_at(lo)
    if z_lo is None or f_lo > 0:
        raise RenewalFailed("renewal: the return to the reference state is not fair below min q (no solution)",
                            r, crossing[0])
    z, it = z_lo, 0
    for it in range(1, 200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break                          # the bracket is down to adjacent floats
        z_mid, f_mid = z_at(mid)
        if z_mid is not None and f_mid <= 0:
            lo, z = mid, z_mid
        else:
            hi = mid
    c = lo
    if not np.all((z > Z_MIN) & (z < 1 / Z_MIN)):
        raise RenewalFailed("renewal: the scaled z left float64's range", r, crossing[0])
    v = torch.from_numpy(sv - np.log(z))
    res = bellman_residual(problem, v, "ih", rho=c).abs().max().item()
    sol = Solution(v=v, tilt=v, objective=c, log_pi=tilted_log_pi(problem, v), residual=res,
                   iterations=it, method="renewal", rho=c)
    return sol, r, crossing[0]


def _passive_value(problem, formulation, gamma) -> torch.Tensor:
    return evaluate_policy(problem, problem.log_p0, formulation, gamma).v


def _cheapest_paths(P: sp.coo_matrix, step_cost: np.ndarray, targets: np.ndarray):
    """Dijkstra on the reversed graph: the cheapest cost from every state to ``targets`` (0
    there), each step x -> x' costing step_cost(x) − log P0(x'|x) ≥ 0 (self-loops ignored; +inf
    where no target is reachable). Returns the costs and the graph (a virtual source n joined to
    the targets), for a breadth-first pass over the same tree."""
    n = step_cost.size
    # ≥ 0 up to rounding (a jump-chain cost can round to −1e-16); csgraph treats 0 weights
    # as missing edges
    w = np.maximum(step_cost[P.row] - np.log(P.data), 0.0) + 1e-300
    keep = P.row != P.col
    t = np.flatnonzero(targets)
    rows = np.concatenate([P.col[keep], np.full(t.size, n)])   # reversed: x' -> x
    cols = np.concatenate([P.row[keep], t])
    data = np.concatenate([w[keep], np.full(t.size, 1e-300)])
    G = sp.csr_matrix((data, (rows, cols)), shape=(n + 1, n + 1))
    return csgraph.dijkstra(G, directed=True, indices=n)[:n], G


def _mass_away(P: sp.csr_matrix) -> np.ndarray:
    """Σ_{x'≠x} P0(x'|x) per state, from the edges that leave (not 1 − P0(x|x))."""
    Pc = P.tocoo()
    away = Pc.row != Pc.col
    return np.bincount(Pc.row[away], Pc.data[away], P.shape[0])


def _loop_diagonal(off: np.ndarray, loop_rows: np.ndarray, log_scale: np.ndarray) -> np.ndarray:
    """The diagonal 1 − e^{log_scale} P0(x|x) of a z system (``off``: :func:`_mass_away` of its
    states, ``loop_rows``: the positions of those with a self-loop), formed as
    −expm1(log_scale) + e^{log_scale} Σ_{x'≠x} P0(x'|x): by subtraction it cancels at a nearly
    absorbing state with a rate near 0 (P0(x|x) = 1 − 1e-12 keeps 4 digits of 1 − P0(x|x), and
    A⁻¹ amplifies that by the exit time). P0's rows are taken as exactly stochastic, as the
    jump-chain evaluator takes them."""
    diag = np.ones(off.size)
    with np.errstate(over="ignore", under="ignore"):
        diag[loop_rows] = -np.expm1(log_scale[loop_rows]) + np.exp(log_scale[loop_rows]) * off[loop_rows]
    return diag


def _path_value(problem: TabularProblem, targets: np.ndarray, with_hops: bool = False):
    """A starting point for Newton where z underflows: the cost of the cheapest deterministic
    path to ``targets``, each step x -> x' costing q(x) − log P0(x'|x) (the LMDP cost of moving
    there with certainty, an upper bound on v*). Dijkstra on the reversed graph; needs q ≥ 0,
    else the passive value is used. ``with_hops``: also the largest number of steps from a
    state that reaches the targets to the nearest target (0 where q < 0)."""
    q = problem.q.numpy()
    if q.min() < 0:
        return (problem.q.clone(), 0) if with_hops else problem.q.clone()
    d, G = _cheapest_paths(problem.scipy_P0().tocoo(), q, targets)
    n = problem.n
    v = np.where(targets, q, d)
    path = torch.from_numpy(np.where(np.isfinite(v), v, q.max() * n))
    if not with_hops:
        return path
    from .sweeping import tree_depth
    return path, tree_depth(*csgraph.breadth_first_order(G, n, directed=True, return_predecessors=True))


def _newton(problem, formulation, gamma, v, tol, max_newton, method) -> Solution:
    """Soft policy iteration: Π ← P0 exp(−ḡ v) normalised, v ← exact value of Π.

    Stops at a residual of ``tol`` × max(1, max|v|), or when the residual stops shrinking
    (rounding). The residual reported is that of the v returned."""
    formulation = Formulation.of(formulation, gamma)
    g = formulation.gbar

    def residual(v, rho):
        return bellman_residual(problem, v, formulation, gamma, rho).abs().max().item()

    rho = None
    min_steps = 1 if method.endswith(_ILL) else 0
    if formulation.average_cost:
        rho = evaluate_policy(problem, tilted_log_pi(problem, g * v), "ih").rho
    res = residual(v, rho)
    # an ill-conditioned start's small residual says nothing: the first evaluated iterate replaces it
    best, best_step = (math.inf if min_steps else res, v, rho), math.inf
    it = stalled = 0
    # IHD's Bellman map contracts by γ, so a residual r leaves an error up to r/(1 − γ) in v
    # (measured: residual 5e-11 at γ = 0.999 was 5e-8 off): aim at tol·(1 − γ) so that the
    # error, not just the residual, is at tol
    target = tol * (1.0 - formulation.gamma) if formulation.discounted else tol
    while it < max_newton:
        scale = max(1.0, float(v.abs().max()))
        # near rounding the residual jitters instead of shrinking: stop once it has not
        # improved for 3 steps (far from it, Newton may well raise the residual for a while)
        if it >= min_steps and (res <= target * scale or (stalled >= 3 and best[0] <= 1e-6 * scale)):
            break
        ev = evaluate_policy(problem, tilted_log_pi(problem, g * v), formulation, gamma, visitation=False, v0=v)
        if not bool(torch.isfinite(ev.v).all()):
            raise NumericalError(f"{method}: a Newton iterate's policy never exits from "
                                 f"{int((~torch.isfinite(ev.v)).sum())} states")
        step = float((ev.v - v).abs().max())
        v, rho = ev.v, ev.rho
        it += 1
        res = residual(v, rho)
        if formulation.discounted:
            # the residual's rounding floor ε·|v| hides errors up to ε·|v|/(1 − γ) (measured at
            # γ = 1 − 1e-12: the first iterate at that floor was 2e-5 off, later ones 1e-9):
            # Newton's own step bounds the error of the iterate it started from, so progress is
            # the step, and the iterate after the smallest step is kept
            if step <= tol * scale:
                best, best_step = (res, v, rho), step
                break
            if step < best_step:
                best, best_step, stalled = (res, v, rho), step, 0
            else:
                stalled += 1
        elif res < best[0]:
            best, stalled = (res, v, rho), 0
        else:
            stalled += 1
    res, v, rho = best
    log_pi = tilted_log_pi(problem, g * v)
    if formulation.average_cost:
        ev = evaluate_policy(problem, log_pi, "ih")
        mu = ev.mu
        v = v - float(mu @ v)            # normalised so that μ*·v = 0 (the residual is shift-invariant)
        objective, rho = ev.rho, ev.rho
        res = residual(v, rho)
    else:
        objective = float(problem.mu0 @ v)
    method = method if it == 0 else f"{method}+newton" if method != "newton" else "newton"
    return Solution(v=v, tilt=g * v, objective=objective, log_pi=log_pi, residual=res,
                    iterations=it, method=method, rho=rho, by_step=formulation.discounted and best_step <= NEWTON_STEP_ACCEPT * max(1.0, float(v.abs().max())))


def solve_by_iteration(problem: TabularProblem, formulation: Formulation | str, gamma: float | None = None, *,
                       tol: float = 1e-10, max_iterations: int = 200_000, v0: torch.Tensor | None = None,
                       progress=None) -> Solution:
    """The same optimum by fixed-point iteration in log space, for problems whose sparse LU
    fills in too much (wide 2-D stencils such as the discretised pendulum):

        v ← T(v) = q − log G[exp(−ḡ v)]     (FE: v = q on 𝒯;  IH: v ← T(v) − T(v)(x_ref))

    T is a γ-contraction for IHD; for FE and IH the iteration is value iteration on the
    LMDP (IH: relative value iteration, c* = T(v)(x_ref) − v(x_ref) at the fixed point). Each
    sweep is one sparse mat-vec. Stops when the Bellman residual max|T(v) − v (− c*)| is below
    ``tol`` × max(1, max|v|). IH returns v with v(x_ref) = 0, x_ref the cheapest state.
    ``v0`` warm-starts (e.g. a coarser grid's solution); ``progress(it, residual)`` is called
    every 1000 sweeps.
    """
    if problem.cost_type != "lmdp":
        raise ValueError("solve_by_iteration() is for LMDP costs")
    formulation = Formulation.of(formulation, gamma)
    g = formulation.gbar
    q = problem.q.numpy()
    term = problem.terminal.numpy() if formulation.first_exit else np.zeros(problem.n, dtype=bool)
    v = q.copy() if v0 is None else np.asarray(v0, dtype=np.float64).copy()
    v[term] = q[term]
    ref = int(np.argmin(np.where(term, np.inf, q))) if formulation.average_cost else 0
    res, rho = np.inf, None

    indptr, cols = problem.indptr.numpy(), problem.indices.numpy()
    rows, log_p0 = problem.edge_row.numpy(), problem.log_p0.numpy()

    def T(v):
        # log Σ P0 e^{−ḡv} per row, shifted by each row's own max: no underflow however far
        # apart the values of different rows are
        a = log_p0 - g * v[cols]
        m = np.maximum.reduceat(a, indptr[:-1])
        return q - (m + np.log(np.bincount(rows, np.exp(a - m[rows]), problem.n)))

    for it in range(1, max_iterations + 1):
        tv = T(v)
        tv[term] = q[term]
        if formulation.average_cost:
            rho = float(tv[ref] - v[ref])
            tv -= tv[ref]
            r = np.abs(tv - v).max()
        else:
            r = np.abs(tv - v).max()
        v = tv
        scale = max(1.0, float(np.abs(v).max()))
        if progress is not None and it % 1000 == 0:
            progress(it, r / scale)
        if r <= tol * scale:
            res = r
            break
    else:
        res = r
    vt = torch.from_numpy(v)
    if np.all(np.isfinite(v)):   # report the residual of the v returned, not of the one before it
        res = bellman_residual(problem, vt, formulation, gamma, rho if formulation.average_cost else None).abs().max().item()
    log_pi = tilted_log_pi(problem, g * vt)
    objective = rho if formulation.average_cost else float(problem.mu0 @ vt)
    return Solution(v=vt, tilt=g * vt, objective=objective, log_pi=log_pi, residual=float(res),
                    iterations=it, method="value-iteration", rho=rho)
