"""Tabular LMDPs and NMDPs: sparse passive dynamics, costs, start and terminal states.

Conventions (``docs/MATH.md`` §1–2):

* ``P0`` is a row-stochastic ``torch`` sparse CSR matrix, float64. The hot paths read its
  CSR arrays directly; nothing builds a dense n×n matrix.
* ``cost_type="lmdp"``: per-step cost q(x) + KL(Π(·|x) ‖ P0(·|x)); on terminal states
  (first exit) the final cost is q(x).
* ``cost_type="nmdp"``: per-step cost ℓ(x, x') = q(x'), the state cost of the state arrived
  in; a terminal's value is 0 and its cost is paid on arrival.
* Terminal states are absorbing (P0(x|x) = 1); they matter only for the first-exit
  formulation.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse import csgraph

from ..errors import ConfigError, ProblemError
from ..formulation import Formulation
from .successors import Successors

ROW_SUM_TOL = 1e-9
COST_LIMIT = 1e100      # largest |q| a problem may have (TabularProblem.validate)
FORMULATIONS = ("fe", "ihd", "ih")


@dataclass(eq=False)
class TabularProblem:
    P0: torch.Tensor                     # (n, n) sparse CSR float64, row-stochastic
    q: torch.Tensor                      # (n,) state cost
    mu0: torch.Tensor                    # (n,) initial distribution
    terminal: torch.Tensor               # (n,) bool
    cost_type: str = "lmdp"              # "lmdp" | "nmdp"
    features: torch.Tensor | None = None  # (n, d) float64
    name: str = "tabular"
    # Optional layout, for pictures: grid shape and each state's (row, col) cell.
    grid_shape: tuple[int, int] | None = None
    coords: torch.Tensor | None = None    # (n, 2) long
    extras: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ structure
    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    @cached_property
    def indptr(self) -> torch.Tensor:
        return self.P0.crow_indices()

    @cached_property
    def indices(self) -> torch.Tensor:
        return self.P0.col_indices()

    @cached_property
    def p0(self) -> torch.Tensor:
        return self.P0.values()

    @cached_property
    def log_p0(self) -> torch.Tensor:
        return torch.log(self.p0)

    @cached_property
    def degree(self) -> torch.Tensor:
        return self.indptr[1:] - self.indptr[:-1]

    @cached_property
    def edge_row(self) -> torch.Tensor:
        """Source state of every CSR edge (nnz,)."""
        return torch.repeat_interleave(torch.arange(self.n), self.degree)

    @cached_property
    def edge_key(self) -> torch.Tensor:
        """row * n + col of every edge: sorted, since CSR columns are sorted within rows."""
        return self.edge_row * self.n + self.indices

    def edge_index(self, x: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
        """CSR edge id of each transition x -> x' (which must be an edge of P0)."""
        return torch.searchsorted(self.edge_key, x * self.n + x_next)

    @property
    def nnz(self) -> int:
        return int(self.p0.shape[0])

    @cached_property
    def nonterminal(self) -> torch.Tensor:
        return torch.nonzero(~self.terminal).squeeze(-1)

    def scipy_P0(self) -> sp.csr_matrix:
        return sp.csr_matrix((self.p0.numpy(), self.indices.numpy(), self.indptr.numpy()),
                             shape=(self.n, self.n))

    def csr(self, values: torch.Tensor) -> sp.csr_matrix:
        """A scipy CSR matrix with P0's sparsity and the given edge values (e.g. Π)."""
        return sp.csr_matrix((values.detach().cpu().numpy(), self.indices.numpy(),
                              self.indptr.numpy()), shape=(self.n, self.n))

    def terminal_value(self) -> torch.Tensor:
        """Value on terminal states (first exit): q for LMDPs, 0 for NMDPs (cost paid on arrival)."""
        if self.cost_type == "lmdp":
            return torch.where(self.terminal, self.q, torch.zeros_like(self.q))
        return torch.zeros_like(self.q)

    def successors(self, states: torch.Tensor | None = None) -> Successors:
        """Next(x) of each state in ``states`` (all states when None), enumerated from P0."""
        if states is None:
            return Successors(seg=self.edge_row, log_base=self.log_p0, next=self.indices,
                              num_sources=self.n, edge=torch.arange(self.nnz),
                              source=torch.arange(self.n))
        states = states.reshape(-1)
        counts = self.degree[states]
        seg = torch.repeat_interleave(torch.arange(states.numel()), counts)
        starts = torch.cumsum(counts, 0) - counts
        edge = self.indptr[states][seg] + (torch.arange(seg.numel()) - starts[seg])
        return Successors(seg=seg, log_base=self.log_p0[edge], next=self.indices[edge],
                          num_sources=states.numel(), edge=edge, source=states)

    # ------------------------------------------------------------------ validation
    def validate(self, formulation: str | None = None, gamma: float | None = None) -> "TabularProblem":
        """Raise :class:`ProblemError` naming the first offending array and state, else return self."""
        n = self.n
        if self.P0.layout != torch.sparse_csr or self.P0.shape != (n, n):
            raise ProblemError("P0", f"must be an ({n}, {n}) CSR matrix to match q, got {tuple(self.P0.shape)}")
        for name, arr in (("mu0", self.mu0), ("terminal", self.terminal)):
            if tuple(arr.shape) != (n,):
                raise ProblemError(name, f"shape {tuple(arr.shape)} disagrees with q's ({n},)")
        if self.features is not None and (self.features.dim() != 2 or self.features.shape[0] != n):
            raise ProblemError("features", f"shape {tuple(self.features.shape)} must be ({n}, d)")
        validate_csr_structure(self.indptr.numpy(), self.indices.numpy(), n)
        data = self.p0
        bad = ~torch.isfinite(data) | (data < 0)
        if bad.any():
            e = int(torch.nonzero(bad)[0])
            raise ProblemError("P0_data", f"entry {float(data[e])!r} is negative or non-finite", int(self.edge_row[e]))
        zero = data == 0
        if zero.any():
            e = int(torch.nonzero(zero)[0])
            raise ProblemError("P0_data", "stored entries must be positive (drop zeros from the sparsity pattern)",
                               int(self.edge_row[e]))
        sums = torch.zeros(n, dtype=data.dtype).index_add(0, self.edge_row, data)
        off = (sums - 1).abs() > ROW_SUM_TOL
        if off.any():
            i = int(torch.nonzero(off)[0])
            raise ProblemError("P0_data", f"row sums to {float(sums[i]):.12g}, not 1 (tolerance {ROW_SUM_TOL:g})", i)
        _first_bad("q", ~torch.isfinite(self.q), "is not finite")
        # finite is not enough: values, Bellman residuals, gradients and their squares multiply q by
        # visit counts and by itself (q = 1e300 trained to 'non-finite grad_norm' at iteration 1)
        _first_bad("q", self.q.abs() > COST_LIMIT, f"|q| exceeds {COST_LIMIT:g}, beyond which float64 has no room "
                   "for the values and gradients built from it: rescale the costs")
        _first_bad("mu0", ~torch.isfinite(self.mu0) | (self.mu0 < 0), "is negative or non-finite")
        total = float(self.mu0.sum())
        if abs(total - 1) > ROW_SUM_TOL:
            raise ProblemError("mu0", f"sums to {total:.12g}, not 1 (tolerance {ROW_SUM_TOL:g}); it must be a distribution")
        if self.features is not None:
            rows = ~torch.isfinite(self.features).all(dim=1)
            _first_bad("features", rows, "has a non-finite entry")
            # LSTD forms products of features with each other and with the costs (1e300 features: a
            # non-finite gradient at iteration 1)
            _first_bad("features", (self.features.abs() > COST_LIMIT).any(dim=1),
                       f"has an entry beyond {COST_LIMIT:g}: rescale the features")
        # Terminal states are absorbing: their only successor is themselves.
        first = self.indices[self.indptr[:-1].clamp(max=self.nnz - 1)]
        absorbing = (self.degree == 1) & (first == torch.arange(n))
        _first_bad("terminal", self.terminal & ~absorbing,
                   "is terminal but its P0 row is not absorbing (P0(x|x) = 1)")
        if formulation is not None:
            form = validate_formulation(formulation, gamma)
            if form.first_exit:
                self._validate_first_exit()
            if form.average_cost:
                if n < 2:
                    raise ProblemError("q", "the average-cost formulation needs at least 2 states (with one "
                                       "there is no choice: the average cost is q); use formulation=ihd")
                self._validate_unichain()
        if self.cost_type not in ("lmdp", "nmdp"):
            raise ProblemError("cost_type", f"must be 'lmdp' or 'nmdp', got {self.cost_type!r}")
        return self

    def _validate_first_exit(self) -> None:
        if not bool(self.terminal.any()):
            raise ProblemError("terminal", "first exit needs at least one terminal state")
        if bool(self.terminal.all()):
            raise ProblemError("terminal", "every state is terminal: first exit needs a non-terminal state "
                               "(there is nothing to decide)")
        if float(self.mu0[~self.terminal].sum()) <= 0.0:
            raise ProblemError("mu0", "puts all its mass on terminal states: every first-exit run ends before "
                               "its first step (J = mu0 . q), so there is nothing to learn")
        # Backward reachability from the terminal set over P0's graph.
        reach = reachable_to(self.scipy_P0(), self.terminal.numpy())
        stuck = ~reach & ~self.terminal.numpy()
        if stuck.any():
            raise ProblemError("terminal", "no terminal state is reachable from this non-terminal state "
                               "(first exit would never end)", int(np.flatnonzero(stuck)[0]))
        if self.cost_type == "lmdp":
            self._validate_first_exit_finite()

    def _validate_first_exit_finite(self) -> None:
        """A first-exit LMDP has a finite optimal value only if lingering among the non-terminal
        states forever is not free (docs/MATH.md §2): z solves z_N = G z_N + b with
        G = diag(e^{−q}) P0 on the non-terminal states N and b > 0 where an edge exits, so a
        positive finite z exists iff the Perron root of G is below 1. Where some q < 0 and a
        strongly connected component of N has root ≥ 1, the optimum stays there forever at a cost
        rate −log root ≤ 0 per step, v = −∞ and every solver's answer would be meaningless. The
        root of each component lies between its smallest and largest row sum (Collatz–Wielandt);
        those the bounds leave open get a dense eigensolve up to 2000 states; larger ones are
        refused only when the lower bound already settles it."""
        q = self.q.numpy()
        N = np.flatnonzero(~self.terminal.numpy())
        if (q[N] >= 0).all():
            return      # G <= P0 on N, whose root is below 1 since every state there reaches a terminal
        P = self.scipy_P0()[N][:, N].tocsr()
        ncomp, labels = csgraph.connected_components(P, directed=True, connection="strong")
        C = P.tocoo()
        inside = labels[C.row] == labels[C.col]
        with np.errstate(divide="ignore"):
            log_r = -q[N] + np.log(np.bincount(C.row[inside], C.data[inside], N.size))
        lo = np.full(ncomp, np.inf)
        hi = np.full(ncomp, -np.inf)
        np.minimum.at(lo, labels, log_r)
        np.maximum.at(hi, labels, log_r)
        q_min = np.full(ncomp, np.inf)
        np.minimum.at(q_min, labels, q[N])
        # a component without a negative cost has root below 1 (as above); a dense root is trusted
        # to ~1e-9 (the zero-cost ring of tests/test_exact_fuzz_findings.py has root 1 - 7e-13)
        for c in np.flatnonzero((hi >= 0) & (q_min < 0)):
            idx = np.flatnonzero(labels == c)
            if lo[c] >= 0:
                root = float(lo[c])   # at least its smallest row sum
            elif idx.size <= 2000:
                e = inside & (labels[C.row] == c)
                local = -np.ones(N.size, dtype=np.int64)
                local[idx] = np.arange(idx.size)
                shift = float(q[N][idx].min())
                G = np.zeros((idx.size, idx.size))
                np.add.at(G, (local[C.row[e]], local[C.col[e]]), C.data[e] * np.exp(shift - q[N][C.row[e]]))
                rho = float(np.max(np.abs(np.linalg.eigvals(G))))
                root = math.log(rho) - shift if rho > 0 else -math.inf
            else:
                continue              # only bounds are known and they do not settle it: the solver decides
            if root >= (0.0 if lo[c] >= 0 else 1e-9):
                raise ProblemError("q", f"first exit: the non-terminal states of this state's component can stay "
                                   f"among themselves forever at cost rate {-root:.6g} per step (q plus the KL "
                                   "of staying), which is not positive, so never exiting is best and the optimal "
                                   "value is -inf; make q larger there, or use formulation=ihd",
                                   int(N[idx[0]]))

    def _validate_unichain(self) -> None:
        ncomp, labels = csgraph.connected_components(self.scipy_P0(), directed=True, connection="strong")
        if ncomp == 1:
            return
        # A closed class is a strongly connected component with no edge leaving it.
        P = self.scipy_P0().tocoo()
        leaves = np.zeros(ncomp, dtype=bool)
        leaves[labels[P.row[labels[P.row] != labels[P.col]]]] = True
        closed = np.flatnonzero(~leaves)
        if closed.size > 1:
            second = int(np.flatnonzero(labels == closed[1])[0])
            raise ProblemError("P0", f"the passive chain has {closed.size} closed classes; the average-cost "
                               "formulation needs exactly one (state shown starts the second)", second)
        if self.cost_type == "lmdp":
            self._validate_closed_class_cheapest(P, labels, int(closed[0]))

    def _validate_closed_class_cheapest(self, P: sp.coo_matrix, labels: np.ndarray, closed: int) -> None:
        """An average-cost LMDP has a finite differential value only if staying in the closed
        class is strictly cheaper than staying forever among transient states (docs/MATH.md §2):
        z solves λz = Gz, G = diag(e^{−q}) P0, and with the states ordered transient-first G is
        block-triangular, so a positive z exists iff the closed class's Perron root beats every
        transient component's. Otherwise the optimum lingers in that component (at the cost rate
        −log of its root, plus a vanishing KL) and v is infinite on the closed class. Collatz–
        Wielandt bounds (a component's root lies between its smallest and largest row sum) settle
        most cases; components they leave open get their root by a dense eigensolve."""
        q = self.q.numpy()
        row_label = labels[P.row]
        inside = row_label == labels[P.col]
        # log row sums of G restricted to each state's own component (−inf: no edge stays inside)
        with np.errstate(divide="ignore"):
            log_r = -q + np.log(np.bincount(P.row[inside], P.data[inside], self.n))
        ncomp = int(labels.max()) + 1
        lo = np.full(ncomp, np.inf)
        hi = np.full(ncomp, -np.inf)
        np.minimum.at(lo, labels, log_r)
        np.maximum.at(hi, labels, log_r)
        suspects = [c for c in np.flatnonzero(hi >= lo[closed]) if c != closed]
        if not suspects:
            return
        order = np.argsort(labels, kind="stable")             # each component's states, once
        starts = np.concatenate([[0], np.cumsum(np.bincount(labels, minlength=ncomp))])

        def log_root(c: int) -> float | None:
            if lo[c] == hi[c]:
                return float(lo[c])    # equal row sums (a single state, say): that is the root
            idx = order[starts[c]:starts[c + 1]]
            if idx.size > 2000:
                return None            # too large for a dense eigensolve: only its bounds are known
            local = -np.ones(self.n, dtype=np.int64)
            local[idx] = np.arange(idx.size)
            e = inside & (row_label == c)
            shift = float(q[idx].min())
            G = np.zeros((idx.size, idx.size))
            np.add.at(G, (local[P.row[e]], local[P.col[e]]), P.data[e] * np.exp(shift - q[P.row[e]]))
            rho = float(np.max(np.abs(np.linalg.eigvals(G))))
            return math.log(rho) - shift if rho > 0 else -math.inf

        root = log_root(closed)
        # the closed class's root, or where it is too large to solve, its upper bound (a suspect
        # at or above that is certainly no cheaper to leave)
        root_closed = root if root is not None else float(hi[closed])
        for c in suspects:
            root = log_root(c)
            if root is None:
                root = float(lo[c])    # its lower bound: refuse only what is certain
            if root >= root_closed - 1e-12 * max(1.0, abs(root_closed)):
                first = int(order[starts[c]])
                raise ProblemError("q", f"average cost: the transient states of this state's component can stay "
                                   f"among themselves forever at cost rate {-root:.6g}, not more than the closed "
                                   f"class's {-root_closed:.6g}, so the optimum never settles in the closed class "
                                   "and its differential value is infinite there; make staying in the closed "
                                   "class strictly cheapest, or use formulation=ihd or fe", first)


def _first_bad(name: str, mask: torch.Tensor, what: str) -> None:
    if bool(mask.any()):
        raise ProblemError(name, what, int(torch.nonzero(mask)[0]))


def validate_formulation(formulation: Formulation | str, gamma: float | None) -> Formulation:
    name = formulation.name if isinstance(formulation, Formulation) else str(getattr(formulation, "value", formulation))
    if name not in FORMULATIONS:
        raise ConfigError(f"formulation must be one of {FORMULATIONS} for a tabular problem, got {name!r}")
    form = Formulation.of(formulation, gamma)
    if form.discounted and (form.gamma is None or not (0.0 < form.gamma < 1.0)):
        raise ConfigError(f"formulation.gamma: must lie in (0, 1) for the discounted formulation, got {form.gamma}")
    return form


def validate_csr_structure(indptr: np.ndarray, indices: np.ndarray, n: int) -> None:
    if indptr.ndim != 1 or indptr.shape[0] != n + 1:
        raise ProblemError("P0_indptr", f"length {indptr.shape[0]} must be n + 1 = {n + 1}")
    if indptr[0] != 0 or indptr[-1] != indices.shape[0]:
        raise ProblemError("P0_indptr", f"must start at 0 and end at len(P0_indices) = {indices.shape[0]}")
    dec = np.flatnonzero(np.diff(indptr) < 0)
    if dec.size:
        raise ProblemError("P0_indptr", "must be non-decreasing", int(dec[0]))
    empty = np.flatnonzero(np.diff(indptr) == 0)
    if empty.size:
        raise ProblemError("P0_indptr", "row has no successors (a row of P0 must sum to 1)", int(empty[0]))
    out = np.flatnonzero((indices < 0) | (indices >= n))
    if out.size:
        row = int(np.searchsorted(indptr, out[0], side="right") - 1)
        raise ProblemError("P0_indices", f"column {int(indices[out[0]])} is outside [0, {n})", row)
    rows = np.repeat(np.arange(n), np.diff(indptr))
    key = rows.astype(np.int64) * n + indices
    order = np.argsort(key, kind="stable")
    dup = np.flatnonzero(np.diff(key[order]) == 0)
    if dup.size:
        raise ProblemError("P0_indices", "duplicate column in a row", int(rows[order[dup[0]]]))


def reachable_to(P: sp.csr_matrix, target: np.ndarray) -> np.ndarray:
    """States from which some ``target`` state is reachable: BFS over the reversed graph
    from a virtual source joined to every target."""
    n = P.shape[0]
    t = np.flatnonzero(target)
    rev = P.T.tocoo()  # edge x' -> x for every transition x -> x'
    rows = np.concatenate([rev.row, np.full(t.size, n)])
    cols = np.concatenate([rev.col, t])
    G = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n + 1, n + 1))
    seen = np.zeros(n + 1, dtype=bool)
    seen[csgraph.breadth_first_order(G, n, directed=True, return_predecessors=False)] = True
    return seen[:n]


def make_problem(P0: sp.spmatrix, q, mu0, terminal, *, cost_type: str = "lmdp", features=None,
                 name: str = "tabular", **layout) -> TabularProblem:
    """Build a :class:`TabularProblem` from scipy/numpy arrays (float64, CSR with sorted columns)."""
    P = sp.csr_matrix(P0, dtype=np.float64)
    P.sum_duplicates()
    P.sort_indices()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        P0t = torch.sparse_csr_tensor(torch.from_numpy(P.indptr.astype(np.int64)),
                                      torch.from_numpy(P.indices.astype(np.int64)),
                                      torch.from_numpy(P.data), size=P.shape, dtype=torch.float64,
                                      check_invariants=False)
    as64 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))
    return TabularProblem(P0=P0t, q=as64(q), mu0=as64(mu0),
                          terminal=torch.as_tensor(np.asarray(terminal, dtype=bool)),
                          cost_type=cost_type,
                          features=None if features is None else as64(features),
                          name=name, **layout)
