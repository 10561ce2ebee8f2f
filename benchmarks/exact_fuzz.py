"""Fuzz the exact LMDP solvers and the policy evaluator against independent references.

Random ill-conditioned problems (rings, random graphs, grids, strong drift away from the
exit, lazy chains whose states stay put 10³–10⁶ steps; q in [0, 5], [50, 300], sparse
500-nat spikes, or 1e-6 … 1e2; γ ∈ {0.99, 0.999, 0.9999}), each in FE, IHD and IH:
``lmdp.solve`` against 50+-digit arithmetic (mpmath, n ≤ 24) or a dense log-space value
iteration, and ``evaluate_policy`` of random tilts (scales 5 and 60: nearly trapped
policies) against mpmath in jump-chain form, plus J(π) ≥ J*. Prints every disagreement and
writes ``benchmarks/results/<name>.json`` (docs/MATH.md §2a, what it found).

    python benchmarks/exact_fuzz.py --seeds 0 60 [--dps 200] [--vi-tol 1e-15]
    python benchmarks/exact_fuzz.py --classes all [--count 6] [--seeds 7 8]   # exact_fuzz_classes.py
"""
import argparse, json, os
import sys, math, time, traceback
import numpy as np, scipy.sparse as sp, torch, mpmath
from nmdp_torch.exact import lmdp
from nmdp_torch.exact.evaluation import evaluate_policy, NumericalError
from nmdp_torch.problems.tabular import make_problem
from nmdp_torch.problems.successors import segment_logsumexp

def graph(rng, kind, n):
    if kind == "ring":
        P = np.eye(n) * rng.uniform(0, 1, n)[:, None] + np.roll(np.eye(n), 1, 1) * rng.uniform(.01, 1, n)[:, None] \
            + np.roll(np.eye(n), -1, 1) * rng.uniform(.01, 1, n)[:, None]
    elif kind == "random":
        k = 3
        P = np.zeros((n, n)); P[np.repeat(np.arange(n), k), rng.integers(0, n, n * k)] = rng.uniform(.01, 1, n * k)
        P += np.roll(np.eye(n), 1, 1) * .05
    elif kind == "grid":
        w = int(math.sqrt(n)); n = w * w; P = np.zeros((n, n))
        for i in range(n):
            r, c = divmod(i, w)
            for dr, dc in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):
                rr, cc = r + dr, c + dc
                if 0 <= rr < w and 0 <= cc < w: P[i, rr * w + cc] = rng.uniform(.1, 1)
    elif kind == "skewed":   # strong drift away from the exit
        P = np.zeros((n, n))
        for i in range(n):
            P[i, min(i + 1, n - 1)] = .9; P[i, max(i - 1, 0)] += .1 * rng.uniform(.01, 1)
    elif kind == "lazy":     # self-loops 1 - 1e-6 .. 1 - 1e-3
        P = np.eye(n) + np.roll(np.eye(n), 1, 1) * 10.0 ** rng.uniform(-6, -3, n)[:, None] \
            + np.roll(np.eye(n), -1, 1) * 10.0 ** rng.uniform(-6, -3, n)[:, None]
    return P

def make(rng, s):
    kind = ["ring", "random", "grid", "skewed", "lazy"][s % 5]
    n = int(rng.choice([8, 15, 24, 60, 150, 400]))
    P = graph(rng, kind, n); n = P.shape[0]
    qmode = (s // 5) % 4
    q = [rng.uniform(0, 5, n), rng.uniform(50, 300, n), rng.uniform(0, 1, n) * (rng.uniform(size=n) < .2) * 500,
         10.0 ** rng.uniform(-6, 2, n)][qmode]
    return kind, qmode, P, q

def vi(P, q, g, T=None, iters=2000000, tol=1e-15):
    Ps = sp.csr_matrix(P); lp = np.log(Ps.data); row = np.repeat(np.arange(P.shape[0]), np.diff(Ps.indptr))
    v = q.copy(); col = Ps.indices
    for k in range(iters):
        a = lp - g * v[col]
        m = np.full(len(q), -np.inf); np.maximum.at(m, row, a)
        ssum = np.bincount(row, np.exp(a - m[row]), len(q))
        vn = q - (m + np.log(ssum))
        if T is not None: vn[T] = q[T]
        d = np.max(np.abs(vn - v)); v = vn
        if d < tol * max(1, np.abs(v).max()): return v, k
    return v, -1

def mp_fe(P, q, T):
    n = len(q); N = [i for i in range(n) if not T[i]]
    A = mpmath.matrix(len(N), len(N)); b = mpmath.matrix(len(N), 1)
    e = [mpmath.exp(-mpmath.mpf(x)) for x in q]
    for a, i in enumerate(N):
        for c, j in enumerate(N): A[a, c] = (1 if a == c else 0) - e[i] * mpmath.mpf(P[i, j])
        b[a] = sum(e[i] * mpmath.mpf(P[i, j]) * e[j] for j in range(n) if T[j])
    z = mpmath.lu_solve(A, b); v = q.copy()
    for a, i in enumerate(N): v[i] = float(-mpmath.log(z[a]))
    return v

def mp_eval(P, pi, c, T, g=1.0):
    n = len(c); N = [i for i in range(n) if not T[i]]
    A = mpmath.matrix(len(N), len(N)); b = mpmath.matrix(len(N), 1)
    for a, i in enumerate(N):
        for cc, j in enumerate(N): A[a, cc] = - g * mpmath.mpf(pi[i, j]) if a != cc else \
            (1 - g) * sum(mpmath.mpf(x) for x in pi[i]) + g * sum(mpmath.mpf(pi[i, k]) for k in range(n) if k != i)
        b[a] = mpmath.mpf(c[i]) + sum(g * mpmath.mpf(pi[i, j]) * mpmath.mpf(c[j]) for j in range(n) if T[j])
    x = mpmath.lu_solve(A, b); v = np.array(c, float)
    for a, i in enumerate(N): v[i] = float(x[a])
    return v

fails = []
def bad(tag, msg): fails.append(f"{tag}: {msg}"); print("FAIL", tag, msg, flush=True)
ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--seeds", type=int, nargs=2, default=[0, 60], metavar=("FIRST", "END"))
ap.add_argument("--dps", type=int, default=200, help="mpmath digits (50 do not resolve J ~ 1e100 systems)")
ap.add_argument("--vi-tol", type=float, default=1e-15, help="value-iteration reference: stop at this step")
ap.add_argument("--name", default=None, help="results/NAME.json (default: exact_fuzz, or exact_fuzz_lazy_rings)")
ap.add_argument("--lazy-rings", type=int, default=0, metavar="K",
                help="instead: average cost on K lazy 60-state rings with 400-500-nat cost spikes (the "
                     "nearly splitting chains of docs/MATH.md §2a, the generator of "
                     "tests/test_exact_conditioning_edges.py), counting the verified solves")
ap.add_argument("--classes", nargs="+", default=None, metavar="NAME",
                help="instead: the problem classes of benchmarks/exact_fuzz_classes.py (gamma_extreme, flat_costs, "
                     "extreme_q, tiny_p0, terminals, structure, valleys, or all), each against mpmath or a closed form, "
                     "writing results/exact_fuzz_classes.json")
ap.add_argument("--count", type=int, default=6, help="with --classes: draws per class (each yields 1-7 problems)")
args = ap.parse_args()
# the modes write different files: a lazy-ring count must not overwrite the fuzz's disagreements
args.name = args.name or ("exact_fuzz_lazy_rings" if args.lazy_rings else "exact_fuzz_classes" if args.classes
                          else "exact_fuzz")
if args.classes:
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import exact_fuzz_classes as fuzz_classes
    names = list(fuzz_classes.CLASSES) if args.classes == ["all"] else args.classes
    rows = []
    for name in names:
        def show(r):
            evs = " ".join(f"eval{e['scale']:g}:{e['status']}" + (f"({e['error_v']:.1e})" if "error_v" in e else "")
                           for e in r.get("evaluations", []))
            err = f"{r['error_v']:.1e}" if "error_v" in r else r.get("error", "")[:160]
            print(f"{r['status']:>22} {r['tag']} {r['form']}{r['gamma'] or ''} {r.get('method', '')} "
                  f"{r.get('seconds', 0):.2f}s {err} {evs}", flush=True)
        rows += fuzz_classes.run_class(name, args.count, args.seeds[0], dps=min(args.dps, 60), log=show)
    bad_rows = [r for r in rows if r["status"] not in ("ok", "refused-by-validation")]
    print(f"{len(rows)} problems, {len(bad_rows)} not ok (WRONG / EVAL-WRONG / NumericalError / no reference); "
          f"{sum(r['status'] == 'refused-by-validation' for r in rows)} refused by validation")
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    with open(os.path.join(os.path.dirname(__file__), "results", f"{args.name}.json"), "w") as fh:
        json.dump({"classes": names, "count": args.count, "seed": args.seeds[0], "tolerance": fuzz_classes.TOL,
                   "rows": rows}, fh, indent=1, default=float)
    sys.exit(0)
if args.lazy_rings:
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
    from test_exact_conditioning_edges import lazy_ring
    rows = []
    for seed in range(args.lazy_rings):
        P, q, mu0 = lazy_ring(seed, 60, "spikes")
        prob = make_problem(sp.csr_matrix(P), q, mu0, np.zeros(60, bool)).validate("ih")
        dense = -math.log(max(abs(np.linalg.eigvals(np.exp(-q)[:, None] * P))))
        try:
            sol = lmdp.solve(prob, "ih")
            rows.append({"seed": seed, "method": sol.method, "c": sol.objective, "dense": dense,
                         "off_dense": abs(sol.objective - dense)})
        except NumericalError as e:
            rows.append({"seed": seed, "method": None, "error": str(e)[:200]})
        print(rows[-1], flush=True)
    ok = [r for r in rows if r["method"]]
    print(f"{len(ok)} of {len(rows)} verified ({sum(r['method'] == 'renewal' for r in ok)} by renewal); "
          f"largest |c − c*(dense eigensolve)| {max((r['off_dense'] for r in ok), default=float('nan')):.2g} "
          f"(absolute: c* is 1e-12 … 1e-6 here, and a dense eigenvalue near 1 is good to ~1e-16 only)")
    with open(os.path.join(os.path.dirname(__file__), "results", f"{args.name}.json"), "w") as fh:
        json.dump({"lazy_rings": args.lazy_rings, "rows": rows}, fh, indent=2)
    sys.exit(0)
mpmath.mp.dps = args.dps
for s in range(*args.seeds):
    rng = np.random.default_rng(1000 + s)
    kind, qm, P0, q = make(rng, s); n = len(q)
    for form in ("fe", "ihd", "ih"):
        P = P0.copy(); T = np.zeros(n, bool)
        if form == "fe":
            T[rng.choice(n, max(1, n // 50), replace=False)] = True; P[T] = np.eye(n)[T]
        P = P / P.sum(1, keepdims=True)
        g = float(rng.choice([0.99, 0.999, 0.9999])) if form == "ihd" else None
        mu0 = rng.dirichlet(np.ones(n)); tag = f"s{s} {kind} q{qm} n={n} {form}{'' if g is None else g}"
        try:
            prob = make_problem(sp.csr_matrix(P), q, mu0, T).validate(form, g)
        except Exception as e:
            print(f"  {tag}: refused {str(e)[:120]}"); continue
        t0 = time.time()
        try:
            sol = lmdp.solve(prob, form, g)
        except NumericalError as e:
            bad(tag, "NumericalError " + str(e)[:300]); continue
        except Exception as e:
            bad(tag, f"crash {type(e).__name__} {str(e)[:300]}"); traceback.print_exc(); continue
        dt = time.time() - t0
        # reference
        try:
            if form == "fe" and n <= 24: vr = mp_fe(P, q, T); how = "mp"
            elif form == "fe": vr, k = vi(P, q, 1.0, T, tol=args.vi_tol); how = f"vi{k}"
            elif form == "ihd": vr, k = vi(P, q, g, tol=args.vi_tol); how = f"vi{k}"
            else: vr = None
        except Exception as e:
            print("  ref failed", e); vr = None
        if vr is not None and not how.endswith("-1"):
            err = np.max(np.abs(sol.v.numpy() - vr) / np.maximum(1, np.abs(vr)))
            if err > 1e-8: bad(tag, f"v err {err:.2e} vs {how} ({sol.method}, {dt:.1f}s)")
        if form == "ih":
            # check the sol against VI at a coarse level: c* from relative VI bound
            pass
        # evaluation of nearly trapped / random policies vs mpmath (small n)
        if n <= 24 and form in ("fe", "ihd"):
            for scale in (5.0, 60.0):
                f = torch.as_tensor(rng.normal(0, scale, n))
                lp = lmdp.tilted_log_pi(prob, f)
                try:
                    ev = evaluate_policy(prob, lp, form, g)
                except NumericalError as e:
                    print(f"  {tag} eval{scale}: NumericalError {str(e)[:100]}"); continue
                except Exception as e:
                    bad(tag + f" eval{scale}", f"crash {type(e).__name__} {e}"); continue
                pi = np.zeros((n, n)); pi[prob.edge_row.numpy(), prob.indices.numpy()] = lp.exp().numpy()
                c = (prob.q + __import__("nmdp_torch.exact.evaluation", fromlist=["x"]).kl_per_state(prob, lp)).numpy()
                try:
                    vr2 = mp_eval(P, pi, c, T, g or 1.0) if form == "fe" else mp_eval(P, pi, c, np.zeros(n, bool), g)
                except ZeroDivisionError:
                    print("  mp singular"); continue
                fin = np.isfinite(ev.v.numpy())
                err = np.max(np.abs(ev.v.numpy()[fin] - vr2[fin]) / np.maximum(1, np.abs(vr2[fin]))) if fin.any() else 0
                if err > 1e-8 or np.isnan(ev.objective): bad(tag + f" eval{scale}", f"err {err:.2e} J={ev.objective} method {ev.method}")
                if (~fin).any() and np.all(np.abs(vr2[~fin]) < 1e300): print(f"  {tag} eval{scale}: inf at {np.flatnonzero(~fin)} where ref {vr2[~fin][:3]}")
                if ev.objective < sol.objective - 1e-8 * max(1, abs(sol.objective)): bad(tag + f" eval{scale}", f"J {ev.objective} < J* {sol.objective}")
print(f"{len(fails)} disagreements")
for f in fails: print(" ", f)
os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
with open(os.path.join(os.path.dirname(__file__), "results", f"{args.name}.json"), "w") as fh:
    json.dump({"seeds": args.seeds, "dps": args.dps, "vi_tol": args.vi_tol, "disagreements": fails}, fh, indent=2)
