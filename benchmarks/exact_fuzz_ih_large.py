"""Average cost beyond the direct solvers' size: ``lmdp.solve(prob, "ih")`` on the fuzzer's graph
kinds (rings, random graphs, grids, skewed drift, lazy chains) and cost families at n ≈ 2100, where
the ordered sweeps come first (exact/lmdp.py SWEEP_MIN_N), against a dense eigensolve of
G = diag(e^{−q}) P0 (c* = −log of its Perron root, good to ~1e-15 absolute). Counts verified
answers and refusals and prints |c − c*(dense)| with the residual that bounds it (docs/MATH.md §2a).

    python benchmarks/exact_fuzz_ih_large.py [--problems 20] [--states 2100]   # ~25 min at load 8
"""
import argparse, json, math, os, sys, time
import numpy as np, scipy.linalg as sla, scipy.sparse as sp
from nmdp_torch.exact import lmdp
from nmdp_torch.exact.evaluation import NumericalError
from nmdp_torch.problems.tabular import make_problem

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--problems", type=int, default=20)
ap.add_argument("--states", type=int, default=2100)
ap.add_argument("--name", default="exact_fuzz_ih_large")
args = ap.parse_args()
sys.argv = sys.argv[:1]                         # exact_fuzz parses its own arguments on import
_src = open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "exact_fuzz.py")).read().split("ap = argparse")[0]
_ns: dict = {}
exec(_src, _ns)                                 # the fuzzer's own graph generator, unchanged
graph = _ns["graph"]

rows = []
for s in range(args.problems):
    rng = np.random.default_rng(5000 + s)
    kind = ["ring", "random", "grid", "skewed", "lazy"][s % 5]
    P = graph(rng, kind, args.states)
    n = P.shape[0]
    P = P / P.sum(1, keepdims=True)
    qmode = (s // 5) % 4
    q = [rng.uniform(0, 5, n), rng.uniform(50, 300, n), rng.uniform(0, 1, n) * (rng.uniform(size=n) < .2) * 500,
         10.0 ** rng.uniform(-6, 2, n)][qmode]
    prob = make_problem(sp.csr_matrix(P), q, rng.dirichlet(np.ones(n)), np.zeros(n, bool)).validate("ih")
    t = time.time()
    try:
        sol = lmdp.solve(prob, "ih")
        row = dict(c=sol.objective, method=sol.method, residual=sol.residual, max_abs_v=float(sol.v.abs().max()))
    except NumericalError as e:
        row = dict(error=str(e)[:300])
    row["solve_s"] = time.time() - t
    row["dense"] = -math.log(max(abs(sla.eigvals(np.exp(-q)[:, None] * prob.scipy_P0().toarray(), check_finite=False))))
    if "c" in row:
        row["off_dense"] = abs(row["c"] - row["dense"])
    rows.append(dict(seed=s, kind=kind, q_family=qmode, n=n, **row))
    print(f"{s:3d} {kind:7s} q{qmode} n={n}  " + (f"{row['method']:22s} c={row['c']:.10g}  |c-dense|={row['off_dense']:.2g}  "
          f"residual={row['residual']:.2g}" if "c" in row else "raised: " + row["error"][:90]) + f"  {row['solve_s']:.1f}s", flush=True)
ok = [r for r in rows if "c" in r]
print(f"{len(ok)} of {len(rows)} verified, {len(rows) - len(ok)} raised; largest |c − c*(dense)| "
      f"{max((r['off_dense'] for r in ok), default=float('nan')):.2g}")
with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"{args.name}.json"), "w") as fh:
    json.dump({"problems": args.problems, "states": args.states, "rows": rows}, fh, indent=1)
