"""Exact expected costs of linear feedback on an LDS, and the finite-horizon Riccati solution.

docs/MATH.md §8: with u_t = K_t x_t the closed loop is x_{t+1} = F_t x_t + B ε_t,
F_t = A + B K_t, so x_t ~ N(m_t, S_t) with

    m_{t+1} = F_t m_t,        S_{t+1} = F_t S_t F_tᵀ + B Σ Bᵀ,

and every cost term of :mod:`nmdp_torch.problems.lds` has a closed-form expectation under
N(m_t, S_t). ``ExactLDS.cost`` adds them up in float64; its autograd gradient with respect to
the gains *is* the analytic NMDP-REINFORCE gradient (the expectation in Theorem 1 computed in
closed form), which ``algo=analytic`` hands to L-BFGS.

Scale. S_t is dense (a banded closed loop still mixes every agent with every other after
enough steps), so one evaluation is at least O(T n²). With a sparse F_t (banded A, B and gain
mask) the ``sparse`` backend keeps it at O(T n² · nnz(F)/n): F S Fᵀ is two sparse × dense
products and its backward two more plus a sampled dense product (an SDDMM) at F's pattern,
written as one autograd Function that saves only S_t. The control cost E[uᵀRu] is a sum over
triples of gain entries (no p × p products), and the state costs gather S_t at the cost
matrices' non-zeros. The ``dense`` backend does the same with dense matrices (O(T n³)); it is
the reference the sparse one is tested against and the faster choice for dense gains.
"""

from __future__ import annotations

from dataclasses import dataclass

import warnings

import numpy as np
import scipy.sparse
import torch

from ..errors import ConfigError
from ..problems.lds import DTYPE, GainPattern, LDSProblem, StateTerm

SPARSE_MAX_DENSITY = 0.1     # backend="auto" goes sparse below this fill of F_t ...
SPARSE_MIN_N = 64            # ... on systems at least this large


# ---------------------------------------------------------------------- sparse primitives
class SparseOperator:
    """A rows × cols matrix with a fixed pattern (CSR order) whose values are a tensor input."""

    def __init__(self, rows: torch.Tensor, cols: torch.Tensor, shape: tuple[int, int]):
        key = rows * shape[1] + cols
        if rows.numel() > 1 and not bool((key[1:] > key[:-1]).all()):
            raise ValueError("pattern must be in strictly increasing row-major order")
        self.rows, self.cols, self.shape = rows, cols, (int(shape[0]), int(shape[1]))
        self.crow = _crow(rows, self.shape[0])
        self.t_perm = torch.argsort(cols * shape[0] + rows)        # CSR order of the transpose
        self.t_crow = _crow(cols[self.t_perm], self.shape[1])
        self.t_col = rows[self.t_perm]
        with warnings.catch_warnings():                             # "CSR support is in beta"
            warnings.simplefilter("ignore", UserWarning)
            self.zeros = torch.sparse_csr_tensor(self.crow, self.cols, torch.zeros(rows.numel(), dtype=DTYPE),
                                                 self.shape, check_invariants=False)

    @property
    def nnz(self) -> int:
        return int(self.rows.numel())

    def dense(self, values: torch.Tensor) -> torch.Tensor:
        return values.new_zeros(self.shape).index_put((self.rows, self.cols), values)

    def mm(self, values: torch.Tensor, X: torch.Tensor, transpose: bool = False) -> torch.Tensor:
        """M X (or Mᵀ X) for a dense X, no autograd, through scipy's CSR kernel (torch's CSR
        matmul zero-fills and copies its operands: 3× slower here, measured). CPU only."""
        crow, col, vals = ((self.t_crow, self.t_col, values[self.t_perm]) if transpose
                           else (self.crow, self.cols, values))
        M = scipy.sparse.csr_matrix((vals.numpy(), col.numpy(), crow.numpy()),
                                    shape=self.shape[::-1] if transpose else self.shape)
        return torch.from_numpy(np.asarray(M @ X.contiguous().numpy()))

    def matvec(self, values: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """M x, differentiable in values and x (vector-sized work, plain autograd)."""
        return x.new_zeros(self.shape[0]).index_add(0, self.rows, values * x[self.cols])

    def sandwich(self, values: torch.Tensor, S: torch.Tensor, C: torch.Tensor | None = None) -> torch.Tensor:
        """M S Mᵀ (+ C) for a symmetric S, differentiable in values and S. The gradient
        flowing back into it must be symmetric (see :class:`_Sandwich`)."""
        return _Sandwich.apply(values, self, S, C)


class _Sandwich(torch.autograd.Function):
    """Y = M S Mᵀ + C with M sparse (fixed pattern, values differentiable), S dense symmetric
    and C a constant (the noise covariance BΣBᵀ).

    Forward: G = M S, then Y = M Gᵀ (Gᵀ = S Mᵀ made contiguous once). Backward: Y is a
    covariance, so only the symmetric part of Ȳ matters (every perturbation of Y is
    symmetric), and every consumer of a covariance passes back a symmetric Ȳ (the next
    sandwich, the gathers at symmetric cost matrices, and the Gaussian terms, which
    symmetrize theirs: ``_symmetric_grad``). Then ∂/∂M = 2 Ȳ M S = 2 Ȳ G, needed only at
    M's pattern (a sampled dense product, SDDMM), and ∂/∂S = Mᵀ Ȳ M, symmetric again.
    Saves Gᵀ (one n × n array per step, as S itself would be). ``test_sandwich_gradcheck``
    and the sparse-vs-dense test check all of it.
    """

    @staticmethod
    def forward(ctx, values, op: SparseOperator, S, C):
        Gt = op.mm(values, S).mT.contiguous()              # (M S)ᵀ
        ctx.op = op
        ctx.save_for_backward(values, Gt)
        Y = op.mm(values, Gt)                              # M (M S)ᵀ = M S Mᵀ, a fresh array
        return Y if C is None else Y.add_(C)

    @staticmethod
    def backward(ctx, Y_bar):
        values, Gt = ctx.saved_tensors
        op: SparseOperator = ctx.op
        d_values = d_S = None
        if ctx.needs_input_grad[0]:     # (2 Ȳ G)[r, c] at M's pattern; G as a transposed view is the fast layout
            d_values = torch.sparse.sampled_addmm(op.zeros, Y_bar, Gt.mT, alpha=2.0).values()
        if ctx.needs_input_grad[2]:
            H = op.mm(values, Y_bar, transpose=True)                             # Mᵀ Ȳ
            d_S = op.mm(values, H.mT, transpose=True)                            # Mᵀ (Ȳ M)
        return d_values, None, d_S, None


class _SymmetricGrad(torch.autograd.Function):
    """Identity whose backward symmetrizes the gradient: ½ (Ḡ + Ḡᵀ)."""

    @staticmethod
    def forward(ctx, S):
        return S.view_as(S)

    @staticmethod
    def backward(ctx, grad):
        return 0.5 * (grad + grad.mT)


def _symmetric_grad(S: torch.Tensor) -> torch.Tensor:
    return _SymmetricGrad.apply(S) if S.requires_grad else S


def _crow(rows: torch.Tensor, num_rows: int) -> torch.Tensor:
    crow = torch.zeros(num_rows + 1, dtype=torch.int64)
    crow[1:] = torch.cumsum(torch.bincount(rows, minlength=num_rows), 0)
    return crow


def _nonzero(M: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r, c = torch.nonzero(M, as_tuple=True)
    return r, c, M[r, c]


# ---------------------------------------------------------------------- cost pieces
class _Quadratic:
    """A symmetric cost matrix P kept as its non-zeros: tr(P S), mᵀPm and P X by gathers."""

    def __init__(self, P: torch.Tensor):
        P = 0.5 * (P + P.T)
        self.rows, self.cols, self.vals = _nonzero(P)
        self.sparse = torch.sparse_coo_tensor(torch.stack([self.rows, self.cols]), self.vals,
                                              P.shape, check_invariants=False).coalesce()

    def trace(self, S: torch.Tensor) -> torch.Tensor:           # tr(P S)
        return (self.vals * S[self.rows, self.cols]).sum()

    def form(self, x: torch.Tensor) -> torch.Tensor:            # xᵀ P x
        return (self.vals * x[self.rows] * x[self.cols]).sum()

    def matmul(self, X: torch.Tensor) -> torch.Tensor:          # P X
        return torch.sparse.mm(self.sparse, X)


class _Envelope:
    """W = L Lᵀ for a Gaussian envelope exp(−½ (x−c)ᵀW(x−c)); L a scaled column selection when
    W is diagonal (so a diagonal W on a large system costs no dense products)."""

    def __init__(self, W: torch.Tensor):
        W = 0.5 * (W + W.T)
        if bool((W - torch.diag(torch.diagonal(W))).eq(0).all()):
            diag = torch.diagonal(W)
            self.idx = torch.nonzero(diag > 0).reshape(-1)
            self.scale = diag[self.idx].sqrt()
            self.L = None
        else:
            w, V = torch.linalg.eigh(W)
            keep = w > 1e-14 * max(1.0, float(w.abs().max()))
            self.L = V[:, keep] * w[keep].sqrt()

    @property
    def rank(self) -> int:
        return int(self.idx.numel() if self.L is None else self.L.shape[1])

    def lt(self, X: torch.Tensor) -> torch.Tensor:              # Lᵀ X   (X: n or n × k)
        if self.L is not None:
            return self.L.T @ X
        return X[self.idx] * (self.scale if X.ndim == 1 else self.scale[:, None])

    def right(self, X: torch.Tensor) -> torch.Tensor:           # X L    (X: k × n)
        return X @ self.L if self.L is not None else X[:, self.idx] * self.scale


def gaussian_envelope_expectation(term: StateTerm, env: _Envelope, quad: _Quadratic | None,
                                  m: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    """E[(xᵀPx + pᵀx + p0) exp(−½ (x−c)ᵀW(x−c))] for x ~ N(m, S), W = L Lᵀ.

    The envelope times the Gaussian density is Z · N(m', S') with M = I + LᵀSL,
    Z = exp(−½ dᵀL M⁻¹ Lᵀd) / √det M (d = m − c; MATH.md §8's 1 − exp(…)/√det(I + WS) form),
    m' = m − S L M⁻¹ Lᵀ d and S' = S − S L M⁻¹ Lᵀ S; the polynomial's expectation under
    N(m', S') is m'ᵀPm' + tr(PS') + pᵀm' + p0.
    """
    S = _symmetric_grad(S)      # its gradient feeds the covariance propagation (see _Sandwich)
    d = m if term.center is None else m - term.center
    LtS = env.lt(S)                                          # Lᵀ S   (r × n)
    M = torch.eye(env.rank, dtype=S.dtype) + env.right(LtS)
    chol = torch.linalg.cholesky(0.5 * (M + M.T))
    Ld = env.lt(d)
    v = torch.cholesky_solve(Ld[:, None], chol)[:, 0]        # M⁻¹ Lᵀ d
    Z = torch.exp(-0.5 * (Ld * v).sum() - torch.log(torch.diagonal(chol)).sum())
    poly = torch.as_tensor(float(term.p0), dtype=S.dtype)
    if quad is not None or term.p is not None:
        m_tilt = m - LtS.T @ v
        if term.p is not None:
            poly = poly + term.p @ m_tilt
        if quad is not None:
            U = torch.cholesky_solve(LtS, chol)              # M⁻¹ Lᵀ S   (r × n)
            # tr(P S') = tr(P S) − tr(P (SL) M⁻¹ (LᵀS)) = tr(PS) − Σ (LᵀS) ⊙ (U P)
            poly = poly + quad.form(m_tilt) + quad.trace(S) - (LtS * quad.matmul(U.T).T).sum()
    return term.weight * Z * poly


def quadratic_expectation(term: StateTerm, quad: _Quadratic | None, m: torch.Tensor,
                          S: torch.Tensor) -> torch.Tensor:
    """E[xᵀPx + pᵀx + p0] = mᵀPm + tr(PS) + pᵀm + p0 for x ~ N(m, S)."""
    value = torch.as_tensor(float(term.p0), dtype=m.dtype)
    if quad is not None:
        value = value + quad.form(m) + quad.trace(S)
    if term.p is not None:
        value = value + term.p @ m
    return term.weight * value


# ---------------------------------------------------------------------- the exact cost
class ExactLDS:
    """Exact expected cost J(K) of gains on ``pattern`` for ``problem`` (float64, autograd).

    ``values`` is (T, nnz) for time-varying gains or (1, nnz) for gains shared over time, in
    the pattern's row-major order (see :class:`~nmdp_torch.problems.lds.GainPattern`).
    """

    def __init__(self, problem: LDSProblem, pattern: GainPattern | None = None, backend: str = "auto"):
        self.problem = problem
        self.pattern = pattern if pattern is not None else problem.gain_pattern()
        n, p = problem.n, problem.p
        A, B = problem.A, problem.B
        self.noise_cov = B @ problem.Sigma @ B.T
        self.terms = [(term, frozenset(term.times), _Quadratic(term.P) if term.P is not None else None,
                       _Envelope(term.W) if term.W is not None else None) for term in problem.terms]
        self.R = _Quadratic(problem.R) if problem.R is not None and bool(problem.R.any()) else None

        # The pattern of F = A + B K: A's non-zeros and, for each gain entry (a, j), B[i, a] ≠ 0.
        K_rows, K_cols = self.pattern.rows.numpy(), self.pattern.cols.numpy()
        Ba, Bi, Bv = (t.numpy() for t in _nonzero(B.T))    # B[i, a] ≠ 0, sorted by actuator a
        col_ptr = np.searchsorted(Ba, np.arange(p + 1))
        count = col_ptr[K_rows + 1] - col_ptr[K_rows]
        gain_of_pair = np.repeat(np.arange(K_rows.size), count)
        within = np.arange(gain_of_pair.size) - np.repeat(np.cumsum(count) - count, count)
        b_of_pair = np.repeat(col_ptr[K_rows], count) + within
        pair_keys = Bi[b_of_pair] * n + K_cols[gain_of_pair]
        Ar, Ac, Av = (t.numpy() for t in _nonzero(A))
        A_keys = Ar * n + Ac
        keys = np.union1d(A_keys, pair_keys)
        self.F_density = keys.size / (n * n)
        if backend == "auto":
            backend = "sparse" if n >= SPARSE_MIN_N and self.F_density <= SPARSE_MAX_DENSITY else "dense"
        if backend not in ("dense", "sparse"):
            raise ConfigError(f"backend must be auto, dense or sparse, got {backend!r}")
        self.backend = backend
        if backend == "sparse":
            keys_t = torch.as_tensor(keys)
            self.F = SparseOperator(keys_t // n, keys_t % n, (n, n))
            self.A_values = torch.zeros(keys.size, dtype=DTYPE)
            self.A_values[torch.as_tensor(np.searchsorted(keys, A_keys))] = torch.as_tensor(Av)
            self.pair_pos = torch.as_tensor(np.searchsorted(keys, pair_keys))
            self.pair_B = torch.as_tensor(Bv[b_of_pair])
            self.pair_gain = torch.as_tensor(gain_of_pair)
            self.K = SparseOperator(self.pattern.rows, self.pattern.cols, (p, n))
            if self.R is not None:
                self._control_triples(K_rows, K_cols)

    def _control_triples(self, K_rows: np.ndarray, K_cols: np.ndarray) -> None:
        """tr(R K S Kᵀ) = Σ_{R_ab ≠ 0} R_ab Σ_{K_ai, K_bj ≠ 0} K_ai K_bj S_ij: list the triples once."""
        n, p = self.problem.n, self.problem.p
        row_ptr = np.searchsorted(K_rows, np.arange(p + 1))
        Ra, Rb, Rv = self.R.rows.numpy(), self.R.cols.numpy(), self.R.vals.numpy()
        ca, cb = row_ptr[Ra + 1] - row_ptr[Ra], row_ptr[Rb + 1] - row_ptr[Rb]
        per = ca * cb                                   # pairs of entries for each R non-zero
        r_of = np.repeat(np.arange(Ra.size), per)
        k = np.arange(r_of.size) - np.repeat(np.cumsum(per) - per, per)
        e1 = row_ptr[Ra[r_of]] + k // cb[r_of]
        e2 = row_ptr[Rb[r_of]] + k % cb[r_of]
        self.tri_e1, self.tri_e2 = torch.as_tensor(e1), torch.as_tensor(e2)
        self.tri_R = torch.as_tensor(Rv[r_of])
        self.tri_S = torch.as_tensor(K_cols[e1] * n + K_cols[e2])     # flat index of S_ij

    # ------------------------------------------------------------------ pieces
    def state_cost(self, t: int, m: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
        total = m.new_zeros(())
        for term, times, quad, env in self.terms:
            if t in times:
                total = total + (quadratic_expectation(term, quad, m, S) if env is None
                                 else gaussian_envelope_expectation(term, env, quad, m, S))
        return total

    def control_cost(self, k: torch.Tensor, m: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
        """E[u_tᵀ R u_t] = (K m)ᵀ R (K m) + tr(R K S Kᵀ)."""
        if self.R is None:
            return m.new_zeros(())
        if self.backend == "dense":
            K = self.pattern.dense(k)
            return self.R.form(K @ m) + self.R.trace(K @ S @ K.T)
        spread = (self.tri_R * k[self.tri_e1] * k[self.tri_e2] * S.reshape(-1)[self.tri_S]).sum()
        return self.R.form(self.K.matvec(k, m)) + spread

    def step(self, k: torch.Tensor, m: torch.Tensor, S: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(m_{t+1}, S_{t+1}) = (F m, F S Fᵀ + BΣBᵀ) with F = A + B K."""
        if self.backend == "dense":
            F = self.problem.A + self.problem.B @ self.pattern.dense(k)
            return F @ m, F @ S @ F.T + self.noise_cov
        f = self.A_values.index_add(0, self.pair_pos, self.pair_B * k[self.pair_gain])
        return self.F.matvec(f, m), self.F.sandwich(f, S, self.noise_cov)

    def gain(self, values: torch.Tensor, t: int) -> torch.Tensor:
        return values[t if values.shape[0] > 1 else 0]

    # ------------------------------------------------------------------ the objective
    def cost(self, values: torch.Tensor) -> torch.Tensor:
        """J = Σ_t E[state terms(x_t)] + Σ_{t<T} E[u_tᵀRu_t] + λ Σ_t ‖K_t‖²  (MATH.md §8)."""
        pb = self.problem
        T = pb.horizon
        if values.shape[0] not in (1, T) or values.shape[1] != self.pattern.nnz:
            raise ValueError(f"gain values must be (1 or {T}, {self.pattern.nnz}), got {tuple(values.shape)}")
        m, S = pb.m0, pb.S0
        J = self.state_cost(0, m, S)
        for t in range(T):
            k = self.gain(values, t)
            J = J + self.control_cost(k, m, S)
            m, S = self.step(k, m, S)
            J = J + self.state_cost(t + 1, m, S)
        if pb.gain_penalty:
            J = J + pb.gain_penalty * (values ** 2).sum() * (T if values.shape[0] == 1 else 1)
        return J

    def cost_and_grad(self, values: torch.Tensor) -> tuple[float, torch.Tensor]:
        v = values.detach().requires_grad_(True)
        J = self.cost(v)
        (g,) = torch.autograd.grad(J, v)
        return float(J.detach()), g

    @torch.no_grad()
    def moments(self, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Means (T+1, n) and standard deviations (T+1, n) of every state coordinate."""
        m, S = self.problem.m0, self.problem.S0
        means, stds = [m], [torch.diagonal(S).clamp_min(0).sqrt()]
        for t in range(self.problem.horizon):
            m, S = self.step(self.gain(values, t), m, S)
            means.append(m)
            stds.append(torch.diagonal(S).clamp_min(0).sqrt())
        return torch.stack(means), torch.stack(stds)


def expected_cost(problem: LDSProblem, values: torch.Tensor, pattern: GainPattern | None = None,
                  backend: str = "auto") -> torch.Tensor:
    """J(K) for gain values on ``pattern`` (default: the problem's mask); see :class:`ExactLDS`."""
    return ExactLDS(problem, pattern, backend).cost(values)


# ---------------------------------------------------------------------- Riccati
@dataclass
class RiccatiSolution:
    P: list[torch.Tensor]        # value matrices P_0 … P_T
    K: torch.Tensor              # optimal gains (T, p, n)
    cost: float                  # the optimal expected cost


def riccati(problem: LDSProblem) -> RiccatiSolution | None:
    """Finite-horizon LQR for Σ_t x_tᵀQ_t x_t + Σ_{t<T} u_tᵀRu_t (+ constants), or None when the
    cost is not of that form.

        P_T = Q_T,   K_t = −(R + BᵀP_{t+1}B)⁻¹ BᵀP_{t+1}A,
        P_t = Q_t + K_tᵀRK_t + (A + BK_t)ᵀ P_{t+1} (A + BK_t)      (the symmetric, Joseph-like form),
        J*  = m0ᵀP_0 m0 + tr(P_0 S0) + Σ_{t<T} tr(P_{t+1} BΣBᵀ) + constants.

    The noise enters through B and is independent of x_t, so the gains are those of the
    noiseless problem (certainty equivalence) and linear feedback is optimal among all
    policies: J* is a lower bound for masked or shared gains.
    """
    quad = problem.quadratic_costs()
    if quad is None:
        return None
    Q, R, const = quad
    A, B, T = problem.A, problem.B, problem.horizon
    noise_cov = B @ problem.Sigma @ B.T
    P = [None] * (T + 1)
    P[T] = 0.5 * (Q[T] + Q[T].T)
    K = torch.zeros(T, problem.p, problem.n, dtype=DTYPE)
    noise_cost = 0.0
    for t in range(T - 1, -1, -1):
        BtP = B.T @ P[t + 1]
        H = R + BtP @ B
        K[t] = -_solve_psd(H, BtP @ A)
        F = A + B @ K[t]
        Pt = Q[t] + K[t].T @ R @ K[t] + F.T @ P[t + 1] @ F
        P[t] = 0.5 * (Pt + Pt.T)
        noise_cost += float((P[t + 1] * noise_cov).sum())
    m0, S0 = problem.m0, problem.S0
    cost = float(m0 @ P[0] @ m0 + (P[0] * S0).sum()) + noise_cost + const
    return RiccatiSolution(P=P, K=K, cost=cost)


def _solve_psd(H: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    H = 0.5 * (H + H.T)
    chol, info = torch.linalg.cholesky_ex(H)
    if int(info) == 0:
        return torch.cholesky_solve(rhs, chol)
    return torch.linalg.lstsq(H, rhs).solution     # R + BᵀPB singular: the minimum-norm gains


def riccati_residual(problem: LDSProblem, sol: RiccatiSolution) -> float:
    """max_t ‖P_t − (Q_t + AᵀP_{t+1}A − AᵀP_{t+1}B (R + BᵀP_{t+1}B)⁻¹ BᵀP_{t+1}A)‖_max, relative."""
    Q, R, _ = problem.quadratic_costs()
    A, B = problem.A, problem.B
    worst = 0.0
    for t in range(problem.horizon):
        Pn = sol.P[t + 1]
        H = R + B.T @ Pn @ B
        rhs = Q[t] + A.T @ Pn @ A - A.T @ Pn @ B @ torch.linalg.solve(H, B.T @ Pn @ A)
        worst = max(worst, float((sol.P[t] - rhs).abs().max()) / max(1.0, float(sol.P[t].abs().max())))
    return worst
