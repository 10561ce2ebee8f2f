"""Band GTH (nmdp_torch/exact/gth.py) against the dense GTH it replaced and SuperLU, in one run.

Each system is A = diag(rates out + exit) − rates with random rates in (0.05, 1) and one tiny
exit ("leak"), and b = exit, so that x = 1 exactly: the zero-cost first-exit z system of a
random-potential landscape, whose exit takes ~1/leak × the crossing time. Columns: time and
max |x − 1| of each method (dense GTH only up to 2500 unknowns, as it was used). Then the
first-exit solve end to end (`lmdp.solve`, GTH first now) against the pivoted-LU z route it
had before (`lmdp._fe_z`), on zero costs, where v* = 0.

    python benchmarks/gth.py [--quick] [--parts linear first_exit near_one]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

sys.path.insert(0, __import__("os").path.dirname(__import__("os").path.dirname(__import__("os").path.abspath(__file__))))

from benchmarks._common import table, write_results                     # noqa: E402
from benchmarks.legacy.gth_dense import gth_factor, gth_solve          # noqa: E402
from nmdp_torch.exact import lmdp                                       # noqa: E402
from nmdp_torch.exact.gth import GTHFactors, gth_plan                   # noqa: E402
from nmdp_torch.problems.random_graph import sparse_random_rates        # noqa: E402
from nmdp_torch.problems.tabular import make_problem                    # noqa: E402


def ring_edges(n, rng):
    i = np.arange(n)
    label = rng.permutation(n)         # scrambled numbering: the band must be found
    return (np.concatenate([label[i], label[i]]), np.concatenate([label[(i + 1) % n], label[(i - 1) % n]]))


def grid_edges(w, rng):
    idx = np.arange(w * w).reshape(w, w)
    rows, cols = [], []
    for a, b in [(idx[:, :-1], idx[:, 1:]), (idx[:-1, :], idx[1:, :])]:
        rows += [a.ravel(), b.ravel()]
        cols += [b.ravel(), a.ravel()]
    return np.concatenate(rows), np.concatenate(cols)


def expander_edges(n, rng, deg=4):
    i = np.arange(n)
    rows = np.concatenate([np.repeat(i, deg), i])
    cols = np.concatenate([rng.integers(0, n, n * deg), (i + 1) % n])
    keep = rows != cols
    return rows[keep], cols[keep]


def system(kind, size, leak, seed=0):
    rng = np.random.default_rng(seed)
    rows, cols = {"ring": ring_edges, "grid": grid_edges, "expander": expander_edges}[kind](size, rng)
    n = size * size if kind == "grid" else size
    R = sp.csr_matrix((rng.uniform(.05, 1, rows.size), (rows, cols)), shape=(n, n))
    R.sum_duplicates()
    exit_rate = np.zeros(n)
    exit_rate[rng.integers(n)] = leak
    A = sp.csr_matrix(sp.diags(np.asarray(R.sum(1)).ravel() + exit_rate) - R)
    return A, exit_rate


def timed(f):
    t = time.perf_counter()
    out = f()
    return out, time.perf_counter() - t


def linear_rows(cases):
    rows = []
    for kind, size, leak in cases:
        A, e = system(kind, size, leak)
        n = A.shape[0]
        plan = gth_plan(A)
        row = {"system": f"{kind} {size}", "n": n, "leak": leak, "bandwidth": plan.beta}
        F, row["band_gth_s"] = timed(lambda: GTHFactors(A, e, plan))
        x, t = timed(lambda: F.solve(e))
        row["band_gth_s"] += t
        row["band_gth_err"] = float(np.abs(x - 1).max())
        if n <= 2500:
            Ad = A.toarray()
            d = np.diag(Ad).copy()
            (L, U), row["dense_gth_s"] = timed(lambda: gth_factor(Ad / d[:, None], e / d))
            x, t = timed(lambda: gth_solve(L, U, e / d))
            row["dense_gth_s"] += t
            row["dense_gth_err"] = float(np.abs(x - 1).max())
        x, row["superlu_s"] = timed(lambda: spl.splu(sp.csc_matrix(A)).solve(e))
        row["superlu_err"] = float(np.abs(x - 1).max())
        rows.append(row)
        print(table([row], list(row)), flush=True)
    return rows


def zero_cost_problem(kind, size, seed=0):
    A, _ = system(kind, size, 0.0, seed)
    n = A.shape[0]
    P = sp.csr_matrix(sp.diags(1 / A.diagonal()) @ (sp.diags(A.diagonal()) - A)).tolil()
    P[0, :] = 0
    P[0, 0] = 1
    T = np.zeros(n, bool)
    T[0] = True
    return make_problem(sp.csr_matrix(P), np.zeros(n), np.ones(n) / n, T).validate("fe")


def solve_rows(cases):
    rows = []
    for kind, size in cases:
        p = zero_cost_problem(kind, size)
        row = {"problem": f"zero-cost {kind} {size}", "n": p.n}
        sol, row["solve_s"] = timed(lambda: lmdp.solve(p, "fe"))
        row["solve_method"], row["solve_max_abs_v"] = sol.method, float(sol.v.abs().max())
        t = time.perf_counter()
        try:
            v, label = lmdp._fe_z(p)
            row["lu_route_method"], row["lu_route_max_abs_v"] = label, float(v.abs().max())
        except Exception as e:           # the old route's own refusals are part of the record
            row["lu_route_method"], row["lu_route_max_abs_v"] = f"raised {type(e).__name__}: {str(e)[:60]}", None
        row["lu_route_s"] = time.perf_counter() - t
        rows.append(row)
        print(table([row], list(row)), flush=True)
    return rows


def near_one_rows(quick):
    """IHD near γ = 1 (docs/MATH.md §2a–2b): the optimum on a random graph against the
    average-cost optimum ((1 − γ)J → c*), the passive policy's evaluation on an expander beyond
    GTH's caps (v = 2.5/(1 − γ) exactly), and the NMDP infimum on a line (closed form)."""
    from nmdp_torch.exact import nmdp
    from nmdp_torch.exact.evaluation import evaluate_policy
    rows = []
    n, gamma = 2500, 1 - 1e-10
    P = sparse_random_rates(n, 4, 0)
    q = np.random.default_rng(5).uniform(0, 5, n)
    ih = lmdp.solve(make_problem(P, q, np.ones(n) / n, np.zeros(n, bool)).validate("ih"), "ih")
    sol, t = timed(lambda: lmdp.solve(make_problem(P, q, np.ones(n) / n, np.zeros(n, bool)).validate("ihd", gamma),
                                      "ihd", gamma))
    rows.append({"case": f"optimum, random graph {n}, γ = 1 − 1e-10", "method": sol.method, "s": t,
                 "error": abs(sol.objective * (1 - gamma) - ih.rho), "what": "|(1 − γ)J − c*|"})
    n, gamma = 2600, 1 - 1e-10
    ring = sp.csr_matrix(sp.diags(np.full(n, .3)) + sp.diags(np.random.default_rng(0).uniform(.2, 1, n - 1), 1)
                         + sp.diags(np.random.default_rng(1).uniform(.2, 1, n - 1), -1))
    ring = ring + sp.csr_matrix(([.5, .5], ([0, n - 1], [n - 1, 0])), shape=(n, n))
    ring = sp.csr_matrix(sp.diags(1 / np.asarray(ring.sum(1)).ravel()) @ ring)
    prob = make_problem(ring, np.full(n, 2.5), np.ones(n) / n, np.zeros(n, bool)).validate("ihd", gamma)
    sol, t = timed(lambda: lmdp.solve(prob, "ihd", gamma))
    rows.append({"case": f"optimum, ring {n}, equal costs, γ = 1 − 1e-10", "method": sol.method, "s": t,
                 "error": float(np.max(np.abs(sol.v.numpy() * (1 - gamma) / 2.5 - 1))),
                 "what": "max |v(1 − γ)/2.5 − 1|"})
    for n in ([2000] if quick else [8000]):
        P = sparse_random_rates(n, 4, 0)
        for gamma in (1 - 1e-8, 1 - 1e-10):
            prob = make_problem(P, np.full(n, 2.5), np.ones(n) / n, np.zeros(n, bool)).validate("ihd", gamma)
            ev, t = timed(lambda: evaluate_policy(prob, prob.log_p0, "ihd", gamma))
            err = float(np.max(np.abs(ev.v.numpy() * (1 - gamma) / 2.5 - 1)))
            rows.append({"case": f"passive evaluation, expander {n}, γ = 1 − {1 - gamma:.0e}", "method": ev.method,
                         "s": t, "error": err, "what": "max |v(1 − γ)/2.5 − 1|"})
    n = 1000 if quick else 1_000_000
    i = np.arange(n)
    P = sp.csr_matrix((np.full(2 * n, .5), (np.repeat(i, 2), np.stack([np.maximum(i - 1, 0),
                                                                         np.minimum(i + 1, n - 1)], 1).ravel())),
                      shape=(n, n))
    q, m, gamma = np.ones(n), n // 2, 1 - 1e-9
    q[m] = 0.0
    prob = make_problem(P, q, np.ones(n) / n, np.zeros(n, bool), cost_type="nmdp").validate("ihd", gamma)
    out, t = timed(lambda: nmdp.solve(prob, "ihd", gamma))
    d = np.abs(i - m).astype(float)
    ref = np.where(d == 0, 1 / (1 - gamma ** 2),
                   -np.expm1((d - 1) * np.log1p(-(1 - gamma))) / (1 - gamma) + gamma ** d / (1 - gamma ** 2))
    rows.append({"case": f"NMDP infimum, line {n}, γ = 1 − 1e-9", "method": f"policy iteration ({out.iterations} it.)",
                 "s": t, "error": float(np.max(np.abs(out.v.numpy() / ref - 1))), "what": "max |v/v_closed − 1|"})
    for r in rows:
        print(table([r], list(r)), flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the small cases only")
    ap.add_argument("--name", default="gth")
    ap.add_argument("--parts", nargs="+", default=["linear", "first_exit", "near_one"],
                    choices=["linear", "first_exit", "near_one"])
    args = ap.parse_args()
    linear = [("ring", 500, 1e-12), ("ring", 2500, 1e-12), ("grid", 50, 1e-12), ("expander", 1000, 1e-12),
              ("expander", 2500, 1e-12)]
    fe = [("ring", 2500), ("grid", 60)]
    if not args.quick:
        linear += [("ring", 20000, 1e-12), ("grid", 150, 1e-12), ("grid", 300, 1e-12)]
        fe += [("ring", 20000), ("grid", 150), ("grid", 300)]
    parts = {"linear": lambda: linear_rows(linear), "first_exit": lambda: solve_rows(fe),
             "near_one": lambda: near_one_rows(args.quick)}
    out = {name: parts[name]() for name in args.parts}
    for rows in out.values():
        print()
        print(table(rows, list(rows[0])))
    print("wrote", write_results(args.name, out))


if __name__ == "__main__":
    main()
