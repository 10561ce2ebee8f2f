"""User problems from a ``.npz`` file (format in README.md, "Your own problem").

Keys: ``P0_indptr``, ``P0_indices``, ``P0_data`` (CSR of the n×n row-stochastic P0), ``q`` (n,),
``mu0`` (n,), ``terminal`` (n, bool; terminal states absorbing), optional ``features`` (n, d).
"""

from __future__ import annotations

import os

import numpy as np
import scipy.sparse as sp

from ..errors import ProblemError
from .files import is_real_dtype, read_npz
from .tabular import TabularProblem, make_problem, validate_csr_structure

REQUIRED = ("P0_indptr", "P0_indices", "P0_data", "q", "mu0", "terminal")


def load_lmdp_file(path: str, cost_type: str = "lmdp") -> TabularProblem:
    """Load and structurally check a problem file; call ``.validate(formulation, gamma)`` next."""
    arrays = read_npz(path)
    for key in REQUIRED:
        if key not in arrays:
            raise ProblemError(key, f"missing from {os.path.basename(path)} (needs {', '.join(REQUIRED)})")
    indptr = np.asarray(arrays["P0_indptr"])
    indices = np.asarray(arrays["P0_indices"])
    values = np.asarray(arrays["P0_data"])
    for key, arr in (("P0_indptr", indptr), ("P0_indices", indices)):
        if not np.issubdtype(arr.dtype, np.integer):
            raise ProblemError(key, f"must hold integers, got dtype {arr.dtype}")
    q = np.asarray(arrays["q"])
    n = q.shape[0] if q.ndim == 1 else -1
    if n < 1:
        raise ProblemError("q", f"must be a non-empty vector, got shape {q.shape}")
    if values.shape != indices.shape:
        raise ProblemError("P0_data", f"length {values.shape} disagrees with P0_indices {indices.shape}")
    validate_csr_structure(indptr, indices, n)
    terminal = np.asarray(arrays["terminal"])
    if terminal.dtype != bool and not (np.issubdtype(terminal.dtype, np.integer)
                                       and np.isin(terminal, (0, 1)).all()):
        raise ProblemError("terminal", f"must be boolean, got dtype {terminal.dtype}")
    for key in ("q", "mu0", "P0_data", "features"):
        if key in arrays and not is_real_dtype(np.asarray(arrays[key]).dtype):
            raise ProblemError(key, f"must hold real numbers, got dtype {np.asarray(arrays[key]).dtype}")
    P = sp.csr_matrix((values.astype(np.float64), indices, indptr), shape=(n, n))
    features = arrays.get("features")
    return make_problem(P, q, arrays["mu0"], terminal.astype(bool), cost_type=cost_type,
                        features=features, name=os.path.splitext(os.path.basename(path))[0])


def save_lmdp_file(path: str, problem: TabularProblem) -> None:
    """Write ``problem`` in the file format above (the inverse of :func:`load_lmdp_file`)."""
    arrays = dict(P0_indptr=problem.indptr.numpy(), P0_indices=problem.indices.numpy(),
                  P0_data=problem.p0.numpy(), q=problem.q.numpy(), mu0=problem.mu0.numpy(),
                  terminal=problem.terminal.numpy())
    if problem.features is not None:
        arrays["features"] = problem.features.numpy()
    np.savez(path, **arrays)
