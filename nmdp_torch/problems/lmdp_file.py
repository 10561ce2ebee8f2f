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
KNOWN = (*REQUIRED, "features")


def load_lmdp_file(path: str, cost_type: str = "lmdp") -> TabularProblem:
    """Load and structurally check a problem file; call ``.validate(formulation, gamma)`` next."""
    arrays = read_npz(path)
    base = os.path.basename(os.path.expanduser(path))
    for key in REQUIRED:
        if key not in arrays:
            there = _other_case(key, arrays)
            hint = f"; the file has {there!r}: names are case-sensitive" if there else ""
            raise ProblemError(key, f"missing from {base} (needs {', '.join(REQUIRED)}{hint})")
    # the format is exactly these arrays: a misspelt optional one (Features) would be dropped silently
    unknown = sorted(set(arrays) - set(KNOWN))
    if unknown:
        meant = _other_case(unknown[0], KNOWN)
        hint = f"; did you mean {meant!r}? names are case-sensitive" if meant else ""
        raise ProblemError(unknown[0], f"unknown array in {base} (known: {', '.join(KNOWN)}{hint})")
    for key, arr in arrays.items():
        want = 2 if key == "features" else 1
        if arr.ndim != want:
            raise ProblemError(key, f"must be a {want}-D array, got shape {arr.shape}")
    indptr = arrays["P0_indptr"]
    indices = arrays["P0_indices"]
    values = arrays["P0_data"]
    for key, arr in (("P0_indptr", indptr), ("P0_indices", indices)):
        if not np.issubdtype(arr.dtype, np.integer):
            raise ProblemError(key, f"must hold integers, got dtype {arr.dtype}")
        # as int64: differences of unsigned integers wrap around (a decreasing uint64 indptr
        # would pass for increasing)
        if arr.dtype.kind == "u" and arr.size and int(arr.max()) > np.iinfo(np.int64).max:
            raise ProblemError(key, f"entry {int(arr.max())} is out of range", int(np.argmax(arr)))
    indptr, indices = indptr.astype(np.int64), indices.astype(np.int64)
    q = arrays["q"]
    n = q.shape[0]
    if n < 1:
        raise ProblemError("q", f"must be a non-empty vector, got shape {q.shape}")
    if values.shape != indices.shape:
        raise ProblemError("P0_data", f"length {values.shape} disagrees with P0_indices {indices.shape}")
    validate_csr_structure(indptr, indices, n)
    terminal = arrays["terminal"]
    if terminal.dtype != bool:
        if not np.issubdtype(terminal.dtype, np.integer):
            raise ProblemError("terminal", f"must be boolean (or integers 0/1), got dtype {terminal.dtype}")
        bad = np.flatnonzero(~np.isin(terminal, (0, 1)))
        if bad.size:
            raise ProblemError("terminal", f"holds {int(terminal[bad[0]])}: must be boolean (or 0/1)", int(bad[0]))
    for key in ("q", "mu0", "P0_data", "features"):
        if key in arrays and not is_real_dtype(arrays[key].dtype):
            raise ProblemError(key, f"must hold real numbers, got dtype {arrays[key].dtype}")
    P = sp.csr_matrix((values.astype(np.float64), indices, indptr), shape=(n, n))
    features = arrays.get("features")
    return make_problem(P, q, arrays["mu0"], terminal.astype(bool), cost_type=cost_type,
                        features=features, name=os.path.splitext(base)[0])


def _other_case(key: str, names) -> str | None:
    """The name in ``names`` that is ``key`` in another case, if any."""
    return next((k for k in names if k.lower() == key.lower() and k != key), None)


def save_lmdp_file(path: str, problem: TabularProblem) -> None:
    """Write ``problem`` in the file format above (the inverse of :func:`load_lmdp_file`)."""
    arrays = dict(P0_indptr=problem.indptr.numpy(), P0_indices=problem.indices.numpy(),
                  P0_data=problem.p0.numpy(), q=problem.q.numpy(), mu0=problem.mu0.numpy(),
                  terminal=problem.terminal.numpy())
    if problem.features is not None:
        arrays["features"] = problem.features.numpy()
    np.savez(path, **arrays)
