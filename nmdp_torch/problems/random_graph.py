"""Random sparse graphs: each state has a self-loop, a ring edge and ``degree`` random successors.

The ring edge x -> x+1 makes the passive chain irreducible (so average cost is well
posed) and, in first exit, lets every state reach a terminal state.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..formulation import Formulation
from .tabular import TabularProblem, make_problem


def random_graph(n: int = 100, degree: int = 4, *, seed: int = 0, num_terminal: int = 3,
                 cost_low: float = 0.2, cost_high: float = 1.0, terminal_cost: float = 0.0,
                 formulation: str = "fe", num_features: int = 8, cost_type: str = "lmdp") -> TabularProblem:
    rng = np.random.default_rng(seed)
    src = np.repeat(np.arange(n), degree + 2)
    dst = np.concatenate([np.arange(n)[:, None], ((np.arange(n) + 1) % n)[:, None],
                          rng.integers(0, n, size=(n, degree))], axis=1).ravel()
    w = rng.uniform(0.2, 1.0, size=src.size)
    terminal = np.zeros(n, dtype=bool)
    if Formulation.of(formulation).first_exit:
        terminal[rng.choice(n, size=min(num_terminal, n - 1), replace=False)] = True
        # terminal rows become absorbing (kept vectorised: this builds 10⁷-state graphs)
        keep = ~terminal[src]
        t = np.flatnonzero(terminal)
        src = np.concatenate([src[keep], t])
        dst = np.concatenate([dst[keep], t])
        w = np.concatenate([w[keep], np.ones(t.size)])
    P = sp.csr_matrix((w, (src, dst)), shape=(n, n))  # duplicates are summed
    P = sp.diags(1.0 / np.asarray(P.sum(axis=1)).ravel()) @ P
    q = rng.uniform(cost_low, cost_high, size=n)
    q[terminal] = terminal_cost
    mu0 = (~terminal).astype(np.float64)
    mu0 /= mu0.sum()
    features = rng.standard_normal((n, num_features))
    return make_problem(P, q, mu0, terminal, cost_type=cost_type, features=features,
                        name=f"random_graph{n}")


def sparse_random_rates(n: int, degree: int, seed: int) -> sp.csr_matrix:
    """A passive chain P0 (CSR, rows sum to 1) with ``degree`` uniformly random successors per state,
    a ring (x → x+1) for irreducibility and self-loops, rates uniform in (0.05, 1) before
    normalising: an expander-like graph whose exact solves stress conditioning (IHD near γ = 1,
    benchmarks/gth.py, tests/test_exact_fuzz_findings.py)."""
    rng = np.random.default_rng(seed)
    rows = np.concatenate([np.repeat(np.arange(n), degree), np.arange(n), np.arange(n)])
    cols = np.concatenate([rng.integers(0, n, n * degree), (np.arange(n) + 1) % n, np.arange(n)])
    P = sp.csr_matrix((rng.uniform(.05, 1, rows.size), (rows, cols)), shape=(n, n))
    P.sum_duplicates()
    return sp.csr_matrix(sp.diags(1 / np.asarray(P.sum(1)).ravel()) @ P)
