"""Exact evaluation of any policy on a tabular problem (MATH.md §2, §4).

A policy is given by its log-probabilities on P0's CSR edges (``log_pi``, shape (nnz,)),
so this layer needs nothing from ``policies``. Conventions:

* IHD: v = (I − γΠ)⁻¹ c_Π; μ = μ0 + γ μΠ (unnormalised discounted visits); J = μ0·v.
* FE: on non-terminal N, v_N = (I − Π_NN)⁻¹ (c_N + Π_N𝒯 v_𝒯) with v_𝒯 the terminal value
  (q for LMDPs, 0 for NMDPs); μ = expected visits to N before exit; m = μ0 + μΠ the
  occupancy (on terminals: μ0 plus the exit distribution); J = μ0·v.
* IH: μ the stationary distribution, ρ = μ·c_Π (the objective), v the differential value
  from v = c_Π − ρ + Πv with μ·v = 0.

c_Π(x) = q(x) + KL(Π(·|x) ‖ P0(·|x)) for LMDPs, Σ_{x'} Π(x'|x) q(x') for NMDPs.

**Never silently wrong.** A policy that (nearly) traps itself makes I − Π_NN (nearly)
singular, and a plain solve then returns any number, negative ones included. So:

* The diagonal is never formed as 1 − Π(x|x) (which rounds to 0 when Π(x|x) = 1 − 1e-17):
  every system is written as its *jump chain* (I − P̂) y = b̂, P̂ = D⁻¹ Π_offdiag, with D the
  escape rate Σ_{x'≠x} Π(x'|x) summed from the off-diagonal edges (exact to rounding).
* FE: states with no positive-probability path to a terminal, and every state that can reach
  one, get v = +inf (``PolicyEvaluation.improper`` names them); J = +inf if μ0 weighs them.
* Every solve is refined to a componentwise backward error at rounding, and the conditioning
  of what remains is measured: ‖(I − P̂)⁻¹‖∞ = max of the expected number of jumps to exit,
  t = (I − P̂)⁻¹ 1. Where t·ε is not small (a nearly closed class), the sparse solve cannot be
  trusted and the system is re-solved by GTH elimination (subtraction-free, accurate
  componentwise however ill-conditioned; in a band after reverse Cuthill–McKee renumbering,
  exact/gth.py, within its work and memory caps), or, beyond them, those states get v = +inf:
  an upper bound, never a value below the true one.
* IH above ``DEFLATED_MIN_N`` states is first solved through the deflated generator
  L + 1wᵀ (MATH.md §2a), whose conditioning is the mixing time rather than the return time
  to one pinned state; only a verified answer is kept, otherwise a state is pinned. A sparse
  LU that would exhaust memory raises NumericalError (one line), never an out-of-memory kill.

``EvaluationCache`` remembers the last few policies, so a trainer that asks for the same
policy's evaluation several times (log, critic, line search) pays for one solve.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch

from ..formulation import Formulation
from ..problems.tabular import TabularProblem, reachable_to
from ..problems.successors import segment_logsumexp
from . import linalg
from .gth import GTHFactors, GTHZeroPivot, gth_plan
from .linalg import FactorizationTooLarge, SingularSystemError, SparseSystem

MAX_JUMPS = 1e10          # expected jumps to exit above which the sparse solve is not trusted
GTH_PREFERRED_JUMPS = 1e6  # ... and above which GTH solves instead, where it costs at most GTH_ACCURATE_MAX_WORK
GTH_ACCURATE_MAX_WORK = 2e9   # GTH for accuracy alone (not trust) up to this many multiply-adds (~2 s);
                              # as the fallback for trust, up to gth.GTH_MAX_WORK
VERIFY_TOL = 1e-10        # componentwise backward error a solve must reach
FORWARD_TOL = 1e-8        # relative forward-error bound a value must meet, else the LU, else +inf
WELL_CONDITIONED = 1e4    # expected jumps below which an LU answer needs no forward-error check
DISCOUNT_LU_MAX_HORIZON = 1e6   # IHD: 1/(1 − γ) above which GTH, not the LU, solves (where GTH is cheap)


class NumericalError(RuntimeError):
    """An exact routine could not verify its answer (and says where)."""


@dataclass
class PolicyEvaluation:
    v: torch.Tensor                  # (n,) value (IH: differential value, μ·v = 0)
    mu: torch.Tensor                 # (n,) visitation weights of MATH.md §4
    cost: torch.Tensor               # (n,) expected one-step cost c_Π
    objective: float                 # J
    occupancy: torch.Tensor | None = None  # FE: m = μ0 + μΠ
    rho: float | None = None         # IH: average cost
    improper: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # FE: states that may never exit
    method: str = "sparse"           # how the systems were solved ("sparse", "gth", "…+inf")


def step_cost(problem: TabularProblem, log_pi: torch.Tensor) -> torch.Tensor:
    """c_Π(x): expected one-step cost of each state under the policy."""
    pi = torch.exp(log_pi)
    n = problem.n
    if problem.cost_type == "lmdp":
        return problem.q + kl_per_state(problem, log_pi)
    return torch.zeros(n, dtype=pi.dtype).index_add(0, problem.edge_row, pi * problem.q[problem.indices])


def kl_per_state(problem: TabularProblem, log_pi: torch.Tensor) -> torch.Tensor:
    """KL(Π(·|x) ‖ P0(·|x)) with relative, not absolute, accuracy.

    Σ π log(π/p0) carries an absolute rounding error of ~1e-16 (log π is normalised only to
    rounding), which a state that almost never leaves multiplies by its exit time: measured,
    J(Π*) off by 3e-3 where every exact value is 1 (exit times of 1e13 steps). With
    d = log(π/p0) and c = d on each row's most likely edge, the KL of the row's normalised policy is
    Σ π̂ (d − c) − log Σ p0 e^{d−c}, π̂ = p0 e^{d−c}/Z, and log Z = log1p(Σ p0 expm1(d − c))
    (P0's rows taken as exactly stochastic, as the jump-chain systems do), so a policy close to
    P0 gets a KL close to 0 in relative terms, and exactly 0 at P0 itself."""
    n, row = problem.n, problem.edge_row
    lp = log_pi.detach().to(torch.float64)
    d = lp - problem.log_p0
    d = torch.where(torch.isfinite(d), d, torch.full_like(d, -torch.inf))
    # c: the ratio on each row's most likely edge, so that δ = 0 where the policy's mass is
    top = torch.full((n,), -torch.inf, dtype=d.dtype).scatter_reduce(0, row, lp, reduce="amax", include_self=True)
    on_top = torch.where(lp == top[row], d, torch.full_like(d, -torch.inf))
    c = torch.full((n,), -torch.inf, dtype=d.dtype).scatter_reduce(0, row, on_top, reduce="amax", include_self=True)
    c = torch.where(torch.isfinite(c), c, torch.zeros_like(c))
    delta = d - c[row]
    p0 = problem.p0
    # p0·expm1(δ), without overflowing e^δ where p0 is tiny and δ large
    excess = torch.where(delta > 1.0, torch.exp(problem.log_p0 + delta.clamp_max(700.0)) - p0,
                         p0 * torch.expm1(delta.clamp_max(1.0)))
    # log1p form where Z is near 1 (no cancellation); logsumexp where Z is far from 1
    near_one = torch.zeros(n, dtype=d.dtype).index_add(0, row, excess)
    log_z = torch.where(near_one.abs() < 0.5, torch.log1p(near_one.clamp(-0.5, 0.5)),
                        segment_logsumexp(problem.log_p0 + delta, row, n))
    pi_hat = torch.exp(problem.log_p0 + delta - log_z[row])
    # π̂ (d − c) → 0 as π̂ → 0; guard 0·(−inf)
    terms = torch.where(pi_hat > 0, pi_hat * delta, torch.zeros_like(pi_hat))
    kl = torch.zeros(n, dtype=d.dtype).index_add(0, row, terms) - log_z
    return kl.clamp_min(0.0)


def escape_probability(problem: TabularProblem, log_pi: torch.Tensor) -> torch.Tensor:
    """1 − Π(x|x) at every state, summed over the other successors (exact where Π(x|x) ≈ 1)."""
    pi = torch.exp(log_pi.detach().to(torch.float64))
    off = problem.indices != problem.edge_row
    return torch.zeros(problem.n, dtype=pi.dtype).index_add(0, problem.edge_row[off], pi[off])


def evaluate_policy(problem: TabularProblem, log_pi: torch.Tensor, formulation: Formulation | str,
                    gamma: float | None = None, visitation: bool = True,
                    v0: torch.Tensor | None = None, mu_guess: torch.Tensor | None = None) -> PolicyEvaluation:
    """v, μ and J of the policy with edge log-probabilities ``log_pi``.

    ``visitation=False`` skips μ (one transposed solve) for IHD and FE when only v is needed.
    ``v0``, ``mu_guess``: guesses of v and μ (a nearby policy's) that iterative solvers start from.
    """
    formulation = Formulation.of(formulation, gamma)
    log_pi = log_pi.detach().to(torch.float64)
    c = step_cost(problem, log_pi)
    chain = _Chain(problem, torch.exp(log_pi).numpy())
    cn, mu0 = c.numpy(), problem.mu0.numpy()
    n = problem.n
    t = torch.as_tensor
    if formulation.discounted:
        every = np.arange(n)
        x0 = None if v0 is None else v0.numpy()
        m0 = None if mu_guess is None else mu_guess.numpy()
        sol = chain.exit_solve(every, cn, visit_source=mu0 if visitation else None, gamma=formulation.gamma, x0=x0,
                               visits0=m0)
        if sol.method.endswith("+inf") and 1.0 / (1.0 - formulation.gamma) > DISCOUNT_LU_MAX_HORIZON:
            split = _discounted_by_average_cost(problem, chain, c, formulation.gamma, visitation)
            if split is not None:
                return split
        v, mu = sol.x, (sol.visits if visitation else np.full(n, np.nan))
        return PolicyEvaluation(t(v), t(mu), c, float(mu0 @ v), method=sol.method)
    if formulation.first_exit:
        N = problem.nonterminal.numpy()
        vT = problem.terminal_value().numpy()
        b = cn[N] + chain.Pi[N] @ vT          # vT is 0 off the terminals
        x0 = None if v0 is None or not bool(torch.isfinite(v0).all()) else v0.numpy()[N]
        m0 = None if mu_guess is None or not bool(torch.isfinite(mu_guess).all()) else mu_guess.numpy()[N]
        sol = chain.exit_solve(N, b, visit_source=mu0[N] if visitation else None, x0=x0, visits0=m0)
        v = vT.copy()
        v[N] = sol.x
        mu = np.zeros(n)
        mu[N] = sol.visits if visitation else np.nan
        J = _dot_inf(mu0, v)
        with np.errstate(invalid="ignore"):
            occupancy = mu0 + chain.Pi.T @ np.where(np.isfinite(mu), mu, 0.0)
        return PolicyEvaluation(t(v), t(mu), c, J, occupancy=t(occupancy), improper=N[sol.infinite],
                                method=sol.method)
    if formulation.average_cost:
        return _average_cost(problem, chain, c)
    raise ValueError(f"formulation {formulation} has no policy evaluation here (fe, ihd, ih)")


def _discounted_by_average_cost(problem: TabularProblem, chain: "_Chain", c: torch.Tensor, gamma: float,
                                visitation: bool) -> PolicyEvaluation | None:
    """IHD near γ = 1 where the LU cannot be trusted and GTH is too costly (an expander of 8000
    states at γ = 1 − 1e-8): v = ρ/(1 − γ)·1 + h, with ρ = μ·c the policy's average cost (μ its
    stationary distribution) and (I − γΠ) h = c − ρ1 (MATH.md §2).

    The identity holds for any ρ, since (I − γΠ)1 = (1 − γ)1; this ρ makes the right-hand side
    orthogonal to μ, the direction in which I − γΠ is nearly singular, so h is of the order of
    |c| × the mixing time instead of |c|/(1 − γ). The LU loses the exit rate 1 − γ to rounding
    (a relative perturbation ε/(1 − γ) of it), which now moves h's component along μ, not v's
    leading term ρ/(1 − γ): v's relative error drops from ~ε/(1 − γ) to ~ε. Visits likewise:
    m = (Σμ0) μ/(1 − γ) + g, (I − γΠ)ᵀ g = μ0 − (Σμ0) μ. Each part is checked (the
    forward-error bound A⁻¹|r| against |v|); None if the average-cost evaluation fails (a
    multichain policy) or a check does, and the caller keeps its +inf."""
    try:
        ih = _average_cost(problem, chain, c)
    except (NumericalError, SingularSystemError):
        return None
    rho, mu_stat = float(ih.rho), ih.mu.numpy()
    n = problem.n
    cn, mu0 = c.numpy(), problem.mu0.numpy()
    system = chain.exit_system(np.arange(n), gamma)
    if system.keep.size != n:
        return None
    lead = rho / (1.0 - gamma)
    b = cn - rho
    try:
        h = system.values(b)
    except (NumericalError, SingularSystemError):
        return None
    v = lead + h
    if system.bad.any() or not np.all(np.isfinite(v)):
        return None
    bound = system._forward_bound(b / system.Dk, h)
    if not np.all(bound <= FORWARD_TOL * np.abs(v)):
        return None
    mu = np.full(n, np.nan)
    if visitation:
        total = float(mu0.sum())
        try:
            g = system.visits(mu0 - total * mu_stat)
        except (NumericalError, SingularSystemError):
            return None
        mu = total * mu_stat / (1.0 - gamma) + g
        if not (np.all(np.isfinite(mu)) and np.all(mu >= -FORWARD_TOL * np.abs(mu).max())):
            return None
        mu = np.maximum(mu, 0.0)
    t = torch.as_tensor
    return PolicyEvaluation(t(v), t(mu), c, float(mu0 @ v), method=f"average-cost split ({system.method}, {ih.method})")


class EvaluationCache:
    """``evaluate_policy`` with a memory of the last few policies.

    The same edge log-probabilities (bit for bit) are never solved twice: a trainer that
    evaluates the policy for its log, for its critic and for its line search (whose accepted
    candidate is the next iteration's policy) pays for one solve. A new policy's iterative
    solves start from the last value found (its Newton-like neighbour), which changes the
    answer only at rounding level.
    """

    def __init__(self, problem: TabularProblem, formulation: Formulation | str, gamma: float | None = None,
                 size: int = 3):
        self.problem, self.formulation, self.size = problem, Formulation.of(formulation, gamma), size
        self._entries: list[tuple[torch.Tensor, PolicyEvaluation, bool]] = []
        self.solves = 0     # evaluations actually computed (the rest were remembered)

    def __call__(self, log_pi: torch.Tensor, visitation: bool = True) -> PolicyEvaluation:
        log_pi = log_pi.detach().to(torch.float64)
        for k, (key, ev, full) in enumerate(self._entries):
            if (full or not visitation) and key.shape == log_pi.shape and torch.equal(key, log_pi):
                self._entries.insert(0, self._entries.pop(k))
                return ev
        v0 = mu_guess = None
        if self._entries and bool(torch.isfinite(self._entries[0][1].v).all()):
            v0 = self._entries[0][1].v
            full = [e for _, e, f in self._entries if f]
            mu_guess = full[0].mu if full else None
        ev = evaluate_policy(self.problem, log_pi, self.formulation, visitation=visitation, v0=v0,
                             mu_guess=mu_guess)
        self.solves += 1
        self._entries.insert(0, (log_pi.clone(), ev, visitation))
        del self._entries[self.size:]
        return ev


def _dot_inf(w: np.ndarray, v: np.ndarray) -> float:
    """w·v with 0·inf = 0 (states no start reaches do not count)."""
    keep = w != 0
    return float(w[keep] @ v[keep])


class _Chain:
    """A policy's transition matrix, for the jump-chain systems."""

    def __init__(self, problem: TabularProblem, pi: np.ndarray):
        self.problem = problem
        self.n = problem.n
        self.row = problem.edge_row.numpy()
        self.col = problem.indices.numpy()
        self.pi = pi
        self.Pi = sp.csr_matrix((pi, self.col, problem.indptr.numpy()), shape=(self.n, self.n))

    def exit_system(self, unknowns: np.ndarray, gamma: float = 1.0) -> "_ExitSystem":
        return _ExitSystem(self, unknowns, gamma)

    def exit_solve(self, unknowns: np.ndarray, b: np.ndarray, visit_source: np.ndarray | None = None,
                   gamma: float = 1.0, x0: np.ndarray | None = None,
                   visits0: np.ndarray | None = None) -> "_ExitSolution":
        system = self.exit_system(unknowns, gamma)
        x = system.values(b, x0=x0)
        visits = None if visit_source is None else system.visits(visit_source, visits0)
        return _ExitSolution(x, visits, system.improper, system.method)


@dataclass
class _ExitSolution:
    x: np.ndarray
    visits: np.ndarray | None
    infinite: np.ndarray      # bool over the unknowns: x = +inf there
    method: str


class _ExitSystem:
    """x = b + γ Π_UU x on the states U = ``unknowns`` (every other state is an exit), and
    the visits m = s + γ m Π_UU from a source s, in jump-chain form (module docstring).
    Probability that leaves U, or that γ < 1 discounts away, is the exit."""

    def __init__(self, chain: _Chain, unknowns: np.ndarray, gamma: float):
        n, m = chain.n, unknowns.size
        self.m, self.gamma, self.unknowns = m, gamma, unknowns
        local = -np.ones(n, dtype=np.int64)
        local[unknowns] = np.arange(m)
        r, cl, pi = local[chain.row], local[chain.col], chain.pi
        from_u = r >= 0
        diag = chain.row == chain.col
        inside = from_u & (cl >= 0) & ~diag
        leaving = from_u & (cl < 0)
        off = np.bincount(r[from_u & ~diag], pi[from_u & ~diag], m)
        total = np.bincount(r[from_u], pi[from_u], m)
        # escape rate D = 1 − γΠ(x|x) and exit rate (1 − γ)·1 + γ·Π(x → outside U), both summed
        # from the edges, never formed by subtraction
        self.D = (1.0 - gamma) * total + gamma * off if gamma < 1.0 else off
        self.exit_rate = (1.0 - gamma) * total + gamma * np.bincount(r[leaving], pi[leaving], m)
        # structural improperness (γ = 1): no positive-probability path out of U
        self.infinite = np.zeros(m, dtype=bool)
        self.trapped = np.zeros(m, dtype=bool)
        if gamma >= 1.0:
            pos = inside & (pi > 0)
            G = sp.csr_matrix((np.ones(int(pos.sum())), (r[pos], cl[pos])), shape=(m, m))
            exits = np.bincount(r[leaving & (pi > 0)], minlength=m) > 0
            can_exit = reachable_to(G, exits)
            if not can_exit.all():
                self.infinite = reachable_to(G, ~can_exit)
                self.trapped = ~can_exit
        self.keep = np.flatnonzero(~self.infinite)
        k = -np.ones(m, dtype=np.int64)
        k[self.keep] = np.arange(self.keep.size)
        e = inside & (k[np.maximum(r, 0)] >= 0) & (k[np.maximum(cl, 0)] >= 0)
        sub = sp.csr_matrix((pi[e], (k[r[e]], k[cl[e]])), shape=(self.keep.size, self.keep.size))
        self.Dk = self.D[self.keep]
        self.A = sp.identity(self.keep.size, format="csr") - sp.diags(gamma / self.Dk) @ sub
        self.sparse = SparseSystem(self.A)
        self._trusted: bool | None = None
        self._gth = None
        self._plan = None
        self.bad = np.zeros(self.keep.size, dtype=bool)   # states beyond trust, set to +inf
        self.method = "sparse"

    # ------------------------------------------------------------------ conditioning
    def _check_conditioning(self) -> None:
        """Is the sparse solve trustworthy? ‖(I − P̂)⁻¹‖∞ is the largest expected number of
        jumps to exit (bounded by 1/(1 − γ) when discounting)."""
        if self._trusted is not None:
            return
        if self.gamma < 1.0 or self.keep.size == 0:
            self._trusted = True
            if self.gamma < 1.0 and 0 < self.keep.size and 1.0 / (1.0 - self.gamma) > DISCOUNT_LU_MAX_HORIZON \
                    and self._gth_within(GTH_ACCURATE_MAX_WORK):
                # the LU sees the exit rate 1 − γ only through I − γP̂'s rounded entries (eps
                # each), which it loses to cancellation (measured: 7e-9 relative at
                # γ = 1 − 1e-8); GTH is given the exit rates themselves
                self._use_fallback(None)
            return
        jumps = None
        try:
            jumps = self.sparse.solve(np.ones(self.keep.size))
            self._trusted = bool(np.all(np.isfinite(jumps)) and self.sparse.backward_error <= VERIFY_TOL
                                 and jumps.min() >= 1.0 - 1e-9 and jumps.max() <= self._jump_limit())
        except SingularSystemError:
            self._trusted = False
        if not self._trusted:
            self._use_fallback(jumps)

    def _jump_limit(self) -> float:
        """Expected jumps to exit up to which the LU is trusted: its error grows like ε × jumps
        (measured: 1.2e-7 relative in an average-cost v at ~1e9 jumps between returns), so where
        GTH can take the system it does so above ``GTH_PREFERRED_JUMPS``."""
        return GTH_PREFERRED_JUMPS if self._gth_within(GTH_ACCURATE_MAX_WORK) else MAX_JUMPS

    def _gth_within(self, max_work: float | None = None) -> bool:
        """Can GTH factor this system (within its caps, and ``max_work`` if given)?"""
        if self._plan is None:
            self._plan = gth_plan(self.A)
        return self._plan.feasible and (max_work is None or self._plan.work <= max_work)

    def _use_fallback(self, jumps) -> None:
        """GTH when the sparse solve cannot be trusted; beyond GTH's caps, +inf at the states
        whose expected exit time is beyond trust."""
        self._trusted = False
        m = self.keep.size
        if self._gth_within():
            if self._gth is None:
                try:
                    self._gth = GTHFactors(self.A, self.exit_rate[self.keep] / self.Dk, self._plan)
                except GTHZeroPivot as e:
                    raise NumericalError(str(e)) from None
            self.method = "gth"
            return
        if jumps is None:
            raise NumericalError(f"a policy-evaluation system of {m} states is singular to working precision "
                                 f"and too large for the exact (GTH) fallback (bandwidth {self._plan.beta})")
        self.bad = ~np.isfinite(jumps) | (jumps > MAX_JUMPS) | (jumps < 1.0 - 1e-9)
        self.method = "sparse+inf"

    def _solve(self, rhs: np.ndarray, transpose: bool, x0: np.ndarray | None = None) -> np.ndarray:
        if self._trusted is None and not transpose and self.gamma >= 1.0 and rhs.size and rhs.min() > 0:
            # x = (I − P̂)⁻¹ b̂ ≥ min(b̂)·(I − P̂)⁻¹1: the answer bounds the expected jumps itself,
            # which saves the separate conditioning solve
            x = self._sparse_solve(rhs, transpose, x0)
            if x is not None and self.sparse.backward_error <= VERIFY_TOL and x.min() >= rhs.min() * (1 - 1e-9) \
                    and x.max() / rhs.min() <= self._jump_limit():
                self._trusted = True
                return x
        self._check_conditioning()
        if self._gth is not None:
            return self._gth.solve(rhs, transpose=transpose)
        try:
            x = self.sparse.solve(rhs, transpose=transpose, x0=x0)
        except SingularSystemError:
            x = np.full_like(rhs, np.nan)
        good = ~self.bad
        if not (np.all(np.isfinite(x[good])) and self.sparse.backward_error <= VERIFY_TOL):
            if self._gth_within():
                self._use_fallback(None)
                return self._gth.solve(rhs, transpose=transpose)
            raise NumericalError(f"a policy-evaluation system of {self.keep.size} states failed its residual "
                                 f"check (componentwise backward error {self.sparse.backward_error:.2e})")
        return x

    def _sparse_solve(self, rhs, transpose, x0):
        try:
            x = self.sparse.solve(rhs, transpose=transpose, x0=x0)
        except SingularSystemError:
            return None
        return x if np.all(np.isfinite(x)) else None

    # ------------------------------------------------------------------ answers
    def values(self, b: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """x over the unknowns (+inf where the policy may never exit)."""
        if self.trapped.any() and not np.all(b[self.trapped] > 0):
            bad = int(self.unknowns[np.flatnonzero(self.trapped & ~(b > 0))[0]])
            raise NumericalError(f"the policy never exits from state {bad}, whose cost is not positive: "
                                 "its value is undefined")
        bk = b[self.keep] / self.Dk
        if x0 is not None and self.keep.size:
            self.sparse.order = np.argsort(x0[self.keep], kind="stable")   # downhill first
        xk = self._solve(bk, transpose=False, x0=None if x0 is None else x0[self.keep])
        while self._gth is None and np.all(b >= 0) and not np.all(xk[~self.bad] >= bk[~self.bad] * (1 - 1e-9)):
            # non-negative data forces x ≥ b̂ (x = b̂ + P̂x, x ≥ 0): a violation is a wrong solve
            if self._gth_within():
                self._use_fallback(None)
                xk = self._gth.solve(bk)
            elif self.sparse.last_backend != "direct":
                # an iterative answer with a small backward error can still be far off on a
                # nearly singular system: start again with the LU (whose trust checks follow)
                xk = self._resolve_by_lu(bk)
            else:
                raise NumericalError("a policy-evaluation solve returned values below their one-step cost")
        if self._gth is None and np.all(b >= 0):
            xk = self._forward_checked(bk, xk)
        beyond = ~np.isfinite(xk) & ~self.bad
        if beyond.any():
            # values past float64's range (expected exit times beyond ~1e300 steps; GTH's
            # triangular solves then also meet 0·inf): with non-negative costs +inf is an
            # upper bound, flagged like the untrusted states; otherwise there is no answer
            if not np.all(b >= 0):
                raise NumericalError(f"policy evaluation: the values of {int(beyond.sum())} states are beyond "
                                     "float64's range and their costs have mixed signs")
            self.bad |= beyond
            self.method = self.method.removesuffix("+inf") + "+inf"
        x = np.full(self.m, np.inf)
        x[self.keep] = np.where(self.bad, np.inf, xk)
        if np.all(np.isfinite(xk)):
            self.sparse.order = np.argsort(xk, kind="stable")   # the visits flow the other way
        return x

    def _resolve_by_lu(self, bk: np.ndarray) -> np.ndarray:
        """Forget the iterative backend and its trust verdicts; solve again by the LU."""
        self.sparse = SparseSystem(self.A, method="direct")
        self._trusted, self.bad[:], self.method = None, False, "sparse"
        return self._solve(bk, transpose=False)

    def _forward_bound(self, bk: np.ndarray, xk: np.ndarray) -> np.ndarray:
        """|x − x*| ≤ A⁻¹|b̂ − A x| componentwise (A = I − γP̂ is an M-matrix: A⁻¹ ≥ 0), the
        bound evaluated by one more solve; +inf where the residual is not finite."""
        with np.errstate(all="ignore"):
            r = np.abs(bk - self.A @ np.where(self.bad, 0.0, xk))
        r[self.bad] = 0.0
        if not np.all(np.isfinite(r)):
            return np.where(np.isfinite(r), 0.0, np.inf)
        try:
            return np.abs(self.sparse.solve(r))
        except SingularSystemError:
            return np.full_like(r, np.inf)

    def _forward_checked(self, bk: np.ndarray, xk: np.ndarray) -> np.ndarray:
        """A small componentwise backward error does not make x accurate where the system is
        nearly singular: the rows of a nearly closed pocket carry residuals of order ε·x_pocket,
        and A⁻¹ carries them to every state that can fall into the pocket (measured: an
        AMG answer of 92 where the truth is beyond 10⁹). Where the forward-error bound exceeds
        ``FORWARD_TOL``·x, the LU re-solves; where it still does, those states get +inf, an
        upper bound, never a value below the true one."""
        if self.sparse.last_backend == "direct" and xk.size and \
                float(np.max(xk[~self.bad], initial=0.0)) <= WELL_CONDITIONED * max(float(bk.min()), 1e-300):
            return xk         # LU refined to rounding and at most 10⁴ jumps: accurate to ~1e-12
        bound = self._forward_bound(bk, xk)
        loose = ~self.bad & ~(bound <= FORWARD_TOL * np.abs(xk))
        if loose.any() and self.sparse.last_backend != "direct":
            iterative, kept = self.sparse, (self._trusted, self.bad.copy(), self.method)
            try:
                x_lu = self._resolve_by_lu(bk)
                bound = self._forward_bound(bk, x_lu)
                xk, loose = x_lu, ~self.bad & ~(bound <= FORWARD_TOL * np.abs(x_lu))
            except (FactorizationTooLarge, NumericalError):   # no LU at this size: +inf where loose
                self.sparse, (self._trusted, self.bad, self.method) = iterative, kept
        if loose.any() and self._gth_within():
            # within GTH's caps, which is accurate at any conditioning: its answer, not +inf
            # (measured: a zero-cost state escaping with 3e-10 per step made Π*'s J = inf)
            self._use_fallback(None)
            return self._gth.solve(bk)
        if loose.any():
            self.bad |= loose
            self.method = "sparse+inf"
        return xk

    def visits(self, source: np.ndarray, guess: np.ndarray | None = None) -> np.ndarray:
        """m = s + γ m Π_UU: expected (discounted) visits before exit, from the source s."""
        # the jump chain's unknown is D·m: a guess of the visits m is scaled to it
        y0 = None if guess is None else guess[self.keep] * self.Dk
        y = self._solve(source[self.keep], transpose=True, x0=y0)
        out = np.full(self.m, np.nan)
        with np.errstate(over="ignore"):
            out[self.keep] = np.where(self.bad, np.inf, y / self.Dk)
        if np.isnan(out[self.keep]).any():
            raise NumericalError("policy evaluation: the expected visits are beyond float64's range "
                                 "(expected exit times beyond ~1e300 steps)")
        out[self.infinite] = np.where(source[self.infinite] > 0, np.inf, np.nan)
        return out

    @property
    def improper(self) -> np.ndarray:
        infinite = self.infinite.copy()
        infinite[self.keep[self.bad]] = True
        return infinite


DEFLATED_MIN_N = 2_000     # above this many states IH tries the deflated Krylov solve first


def _average_cost(problem: TabularProblem, chain: _Chain, c: torch.Tensor) -> PolicyEvaluation:
    """Stationary μ, average cost ρ and differential v for a unichain policy: by the deflated
    system where an unpreconditioned Krylov method converges on it (chains that mix fast:
    expanders), by pinning a state otherwise, or where its answer fails a check."""
    if problem.n > DEFLATED_MIN_N:
        out = _average_cost_deflated(problem, chain, c)
        if out is not None:
            return out
    try:
        return _average_cost_pinned(problem, chain, c)
    except FactorizationTooLarge as e:
        raise NumericalError(f"average-cost evaluation of {problem.n} states: the iterative solvers did not "
                             f"converge and {e}") from None


def _average_cost_deflated(problem: TabularProblem, chain: _Chain, c: torch.Tensor) -> PolicyEvaluation | None:
    """μ, ρ and v from the deflated generator (MATH.md §2a, IH).

    With L = I − Π written as D − Π_offdiag (D the escape rate, summed from the edges) and
    w = 1/n, the matrix L + 1wᵀ is nonsingular for a unichain policy and has the spectrum of
    L with its zero eigenvalue moved to w·1 = 1 (Brauer): its condition is the chain's mixing
    time, not the return time to one state that a pin costs (~n on an expander). Then
    (L + 1wᵀ)h = c gives ρ = w·h and v = h − μ·h; (Lᵀ + w1ᵀ)μ = w gives μ with μ·1 = 1.
    Returns None (the caller pins a state instead) if GMRES stalls or an answer fails its
    componentwise check.
    """
    n = problem.n
    off = chain.row != chain.col
    D = np.bincount(chain.row[off], chain.pi[off], n)
    if not np.all(D > 0):
        return None                              # a state the policy never leaves
    Poff = sp.csr_matrix((chain.pi[off], (chain.row[off], chain.col[off])), shape=(n, n))
    L = (sp.diags(D) - Poff).tocsr()
    LT = L.T.tocsr()
    absL, absLT = abs(L), abs(LT)
    cn = c.numpy()
    order = np.arange(n, dtype=np.int64)
    try:
        with np.errstate(all="ignore"):
            mu, _ = linalg.gmres(lambda y: LT @ y + y.sum() / n, linalg.gs_preconditioner(LT, order),
                                 np.full(n, 1.0 / n), abs_matvec=lambda y: absLT @ y + y.sum() / n)
            h, _ = linalg.gmres(lambda y: L @ y + y.mean(), linalg.gs_preconditioner(L, order), cn,
                                abs_matvec=lambda y: absL @ y + y.mean())
    except linalg._Stalled:
        return None
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(h))):
        return None
    # μ solves the singular system μᵀL = 0: sweeps keep it there and give its small entries
    # their relative digits (each recomputed from the visits flowing into it)
    tiny = 1e-300
    for _ in range(linalg.REFINE_STEPS + 1):
        mu = np.maximum(mu, 0.0)
        mu /= mu.sum()
        inflow = Poff.T @ mu
        err = float((np.abs(D * mu - inflow) / np.maximum(D * mu + inflow, tiny)).max())
        if err <= linalg.ITERATIVE_ACCEPT:
            break
        linalg._gs_sweep(order, LT.indptr, LT.indices, LT.data, np.zeros(n), mu, True)
    else:
        return None
    rho = float(mu @ cn)
    if abs(rho - h.mean()) > 1e-9 * max(float(np.abs(cn).max()), 1e-300):
        return None
    v = h - mu @ h
    # the Poisson equation's componentwise backward error, on the v returned
    r = cn - rho - L @ v
    denom = np.maximum(np.abs(cn) + abs(rho) + absL @ np.abs(v), tiny)
    if not float((np.abs(r) / denom).max()) <= linalg.ITERATIVE_ACCEPT:
        return None
    t = torch.as_tensor
    return PolicyEvaluation(t(v), t(mu), c, rho, rho=rho, method="deflated")


def _average_cost_pinned(problem: TabularProblem, chain: _Chain, c: torch.Tensor) -> PolicyEvaluation:
    """Stationary μ, average cost ρ and differential v for a unichain policy.

    Pin a state k: μ_x/μ_k is the expected number of visits to x between returns to k (a
    first-exit visitation with k as the exit), and v with v_k = 0 is the first-exit value
    of the cost c − ρ. Both are well conditioned only if the chain returns to k often, so k
    is re-chosen as the most visited state when the first pin was rarely visited.
    """
    n = problem.n
    cn = c.numpy()
    k = recurrent_state(problem)
    for _ in range(3):
        keep = np.delete(np.arange(n), k)
        system = chain.exit_system(keep)
        if system.improper.any():
            raise NumericalError(f"average cost: the policy never returns from state "
                                 f"{int(keep[np.flatnonzero(system.improper)[0]])} to state {k} "
                                 "(not unichain under this policy)")
        row_k = np.zeros(n)
        s, e = int(problem.indptr[k]), int(problem.indptr[k + 1])
        row_k[chain.col[s:e]] = chain.pi[s:e]
        mu = np.empty(n)
        mu[k] = 1.0
        mu[keep] = system.visits(row_k[keep])
        if not np.isfinite(mu).all():     # visits beyond the conditioning bound come back inf: say so, no NaN
            raise NumericalError(f"average cost: the visits between returns to state {k} are beyond what "
                                 f"float64 resolves (the chain is nearly decomposable under this policy)")
        mu /= mu.sum()
        best = int(np.argmax(mu))
        if mu[k] >= 0.1 * mu[best]:
            break
        k = best
    rho = float(mu @ cn)
    v = np.zeros(n)
    v[keep] = system.values(cn[keep] - rho)
    v -= mu @ v
    t = torch.as_tensor
    return PolicyEvaluation(t(v), t(mu), c, rho, rho=rho, method=system.method)


def recurrent_state(problem: TabularProblem) -> int:
    """A state of the passive chain's single closed class (tilted policies share P0's graph)."""
    if "recurrent_state" not in problem.extras:
        from scipy.sparse import csgraph
        P = problem.scipy_P0()
        ncomp, labels = csgraph.connected_components(P, directed=True, connection="strong")
        P = P.tocoo()
        leaves = np.zeros(ncomp, dtype=bool)
        leaves[labels[P.row[labels[P.row] != labels[P.col]]]] = True
        closed = np.flatnonzero(~leaves)
        members = np.flatnonzero(labels == closed[0])
        problem.extras["recurrent_state"] = int(members[np.argmin(problem.q.numpy()[members])])
    return problem.extras["recurrent_state"]
