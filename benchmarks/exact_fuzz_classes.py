"""Problem classes for ``exact_fuzz.py --classes``: valid LMDPs the default fuzz does not draw,
each checked against an independent reference (docs/MATH.md §2a–2b).

References: soft policy iteration (Newton on the log-space Bellman equation) in mpmath at
``dps`` digits on the dense matrix, with its own Bellman residual checked in mpmath (n ≤ ~30);
closed forms where the class has one (all-equal costs: IHD v = c/(1 − γ), IH c* = c, v = 0;
FE with zero costs: v = 0); for long line chains (FE) the z-system solved by a tridiagonal
elimination in mpmath. Random policies are evaluated against the same mpmath linear systems.

A disagreement is ``max|v − v_ref| / max(1, max|v_ref|) > TOL`` (IH: |c − c*| and the
differential values v − v(0), relative to max(1, their spread)), or a NumericalError on a
problem whose answer float64 represents. float64 itself allows ~1e-13 on every class here
(the references use the very float64 data the solver is given).
"""
from __future__ import annotations

import math
import time

import mpmath as mp
import numpy as np
import scipy.sparse as sp
import torch

from nmdp_torch.exact import lmdp
from nmdp_torch.exact import nmdp as nmdp_exact
from nmdp_torch.exact.evaluation import NumericalError, evaluate_policy, kl_per_state
from nmdp_torch.problems.tabular import make_problem

TOL = 1e-8


# ---------------------------------------------------------------------------- references
def _mp_setup(P, q, dps):
    mp.mp.dps = dps
    n = len(q)
    nz = [list(np.flatnonzero(P[i] > 0)) for i in range(n)]
    Pm = [{j: mp.mpf(float(P[i, j])) for j in nz[i]} for i in range(n)]
    return n, nz, Pm, [mp.mpf(float(x)) for x in q]


def _escape(row, i, g):
    """The diagonal 1 − γΠ(x|x) as the package forms it (the rows taken as exactly
    stochastic): (1 − γ) Σ_x' Π(x'|x) + γ Σ_{x'≠x} Π(x'|x)."""
    off = mp.fsum(p for j, p in row.items() if j != i)
    return (1 - g) * mp.fsum(row.values()) + g * off if g != 1 else off


def mp_evaluate(P, pi, c, T, form, g=None, dps=60):
    """v (and IH ρ) of the policy ``pi`` (dense) with step costs ``c``, in mpmath: FE
    v_N = c_N + Π_NN v_N + Π_NT q_T; IHD v = c + γΠv; IH (I − Π)v + ρ = c, v(0) = 0; each
    diagonal in jump-chain form (:func:`_escape`), the package's convention for rows that sum
    to 1 only to rounding (else a policy escaping with 1e-30 per step has no finite value)."""
    mp.mp.dps = dps
    n = len(c)
    nz = [[j for j in range(n) if pi[i][j] > 0] for i in range(n)]
    cm = [c[i] if isinstance(c[i], mp.mpf) else mp.mpf(float(c[i])) for i in range(n)]
    pm = [{j: (pi[i][j] if isinstance(pi[i][j], mp.mpf) else mp.mpf(float(pi[i][j]))) for j in nz[i]} for i in range(n)]
    gb = mp.mpf(float(g)) if form == "ihd" else mp.mpf(1)
    if form == "fe":
        N = [i for i in range(n) if not T[i]]
        idx = {i: a for a, i in enumerate(N)}
        A, b = mp.matrix(len(N)), mp.matrix(len(N), 1)
        for a, i in enumerate(N):
            A[a, a] += _escape(pm[i], i, gb)
            b[a] = cm[i]
            for j in nz[i]:
                if T[j]:
                    b[a] += pm[i][j] * cm[j]
                elif j != i:
                    A[a, idx[j]] -= pm[i][j]
        x = mp.lu_solve(A, b)
        return [cm[i] if T[i] else x[idx[i]] for i in range(n)], None
    A, b = mp.matrix(n), mp.matrix(n, 1)
    for i in range(n):
        b[i] = cm[i]
        if form == "ihd":
            A[i, i] += _escape(pm[i], i, gb)
            for j in nz[i]:
                if j != i:
                    A[i, j] -= gb * pm[i][j]
        else:   # column 0 carries ρ (v(0) = 0)
            A[i, 0] = 1
            if i:
                A[i, i] += _escape(pm[i], i, gb)
            for j in nz[i]:
                if j and j != i:
                    A[i, j] -= pm[i][j]
    x = mp.lu_solve(A, b)
    if form == "ihd":
        return [x[i] for i in range(n)], None
    return [mp.mpf(0)] + [x[i] for i in range(1, n)], x[0]


def mp_optimum(P, q, T, form, g=None, dps=60, max_iterations=80):
    """(v*, ρ* or None, mp Bellman residual): soft policy iteration from the passive policy
    (always proper), in mpmath; raises if it does not converge."""
    n, nz, Pm, qm = _mp_setup(P, q, dps)
    gb = mp.mpf(float(g)) if form == "ihd" else mp.mpf(1)
    pi = [dict(Pm[i]) for i in range(n)]
    v = None
    for _ in range(max_iterations):
        c = [qm[i] + mp.fsum(p * mp.log(p / Pm[i][j]) for j, p in pi[i].items() if p > 0) for i in range(n)]
        if form == "fe":
            c = [qm[i] if T[i] else c[i] for i in range(n)]
        dense = [[pi[i].get(j, mp.mpf(0)) for j in range(n)] for i in range(n)]
        vn, rho = mp_evaluate(P, dense, c, T, form, g, dps)
        scale = max(1, max(abs(t) for t in vn))
        if v is not None and max(abs(vn[i] - v[i]) for i in range(n)) < mp.mpf(10) ** (15 - dps) * scale:
            v = vn
            break
        v = vn
        for i in range(n):
            if form == "fe" and T[i]:
                continue
            w = {j: mp.log(Pm[i][j]) - gb * v[j] for j in nz[i]}
            m = max(w.values())
            s = mp.fsum(mp.exp(t - m) for t in w.values())
            pi[i] = {j: mp.exp(t - m) / s for j, t in w.items()}
    else:
        raise RuntimeError("mpmath soft policy iteration did not converge")
    res = mp.mpf(0)
    for i in range(n):
        if form == "fe" and T[i]:
            continue
        w = [mp.log(Pm[i][j]) - gb * v[j] for j in nz[i]]
        m = max(w)
        r = v[i] - qm[i] + m + mp.log(mp.fsum(mp.exp(t - m) for t in w)) + (rho if form == "ih" else 0)
        res = max(res, abs(r))
    return np.array([float(t) for t in v]), (None if rho is None else float(rho)), float(res)


def mp_line_fe(p_left, p_right, p_stay, q, dps=40):
    """FE on a line 0..n−1 with the exit at 0 (terminal, cost q[0]): the z-system is
    tridiagonal, (1 − e^{−q_i} s_i) z_i − e^{−q_i} l_i z_{i−1} − e^{−q_i} r_i z_{i+1} = 0,
    z_0 = e^{−q_0}, the last state reflecting (its right mass on itself). Thomas elimination in
    mpmath: v = −log z to ``dps`` digits at any n."""
    mp.mp.dps = dps
    n = len(q)
    e = [mp.exp(-mp.mpf(float(x))) for x in q]
    # unknowns 1..n−1: a_i z_{i−1} + b_i z_i + c_i z_{i+1} = d_i
    cp, dp = [mp.mpf(0)] * n, [mp.mpf(0)] * n
    for i in range(1, n):
        stay = mp.mpf(float(p_stay[i])) + (mp.mpf(float(p_right[i])) if i == n - 1 else 0)
        a = -e[i] * mp.mpf(float(p_left[i]))
        b = 1 - e[i] * stay
        c = -e[i] * mp.mpf(float(p_right[i])) if i < n - 1 else mp.mpf(0)
        d = -a * e[0] if i == 1 else mp.mpf(0)
        a = mp.mpf(0) if i == 1 else a
        den = b - a * cp[i - 1]
        cp[i] = c / den
        dp[i] = (d - a * dp[i - 1]) / den
    z = [mp.mpf(0)] * n
    z[0] = e[0]
    z[n - 1] = dp[n - 1]
    for i in range(n - 2, 0, -1):
        z[i] = dp[i] - cp[i] * z[i + 1]
    return np.array([float(-mp.log(t)) for t in z])


# ---------------------------------------------------------------------------- comparisons
def value_error(form, v, vref, rho=None, rho_ref=None):
    v, vref = np.asarray(v, float), np.asarray(vref, float)
    if form == "ih":
        d = (v - v[0]) - (vref - vref[0])
        spread = max(1.0, float(np.ptp(vref)))
        return max(float(np.max(np.abs(d))) / spread, abs(rho - rho_ref) / max(1.0, abs(rho_ref)))
    fin = np.isfinite(vref)
    return float(np.max(np.abs(v[fin] - vref[fin]))) / max(1.0, float(np.max(np.abs(vref[fin]))))


def dense(prob):
    n = prob.n
    P = np.zeros((n, n))
    P[prob.edge_row.numpy(), prob.indices.numpy()] = prob.p0.numpy()
    return P


# ---------------------------------------------------------------------------- classes
def _ring(n, stay, rng):
    P = np.eye(n) * stay + np.roll(np.eye(n), 1, 1) * rng.uniform(.2, 1, n)[:, None] \
        + np.roll(np.eye(n), -1, 1) * rng.uniform(.2, 1, n)[:, None]
    return P / P.sum(1, keepdims=True)


def _random_graph(n, rng, k=3):
    P = np.zeros((n, n))
    P[np.repeat(np.arange(n), k), rng.integers(0, n, n * k)] = rng.uniform(.01, 1, n * k)
    P += np.roll(np.eye(n), 1, 1) * .05
    return P / P.sum(1, keepdims=True)


def _fe_version(P, rng, k=1, q_terminal=None):
    n = P.shape[0]
    T = np.zeros(n, bool)
    T[rng.choice(n, k, replace=False)] = True
    P = P.copy()
    P[T] = np.eye(n)[T]
    return P, T


def _every_formulation(tag, P, q, rng, gamma):
    """The problem as first exit (one terminal made of it), IHD at ``gamma`` and IH."""
    Pf, T = _fe_version(P, rng, 1)
    yield tag, Pf, q, T, "fe", None
    yield tag, P, q, None, "ihd", gamma
    yield tag, P, q, None, "ih", None


def gen_gamma_extreme(rng, count):
    """IHD with γ = 1 − 1e-6 … 1 − 1e-12 (the default fuzz stops at 0.9999)."""
    for s in range(count):
        n = int(rng.choice([6, 10, 14]))
        P = _ring(n, .3, rng) if s % 2 else _random_graph(n, rng)
        q = rng.uniform(0, 5, n) if s % 3 else rng.uniform(50, 300, n)
        for e in (6, 8, 10, 12):
            yield f"gamma1-1e-{e} n={n} s{s}", P, q, None, "ihd", 1 - 10.0 ** -e


def gen_flat_costs(rng, count):
    """All-equal or all-~0 costs (closed forms) in every formulation, small and swept sizes."""
    for s in range(count):
        n = [10, 40, 2500][s % 3]
        P = _ring(n, .2, rng)
        c = float([0.0, 1e-300, 2.5, 1e4][s % 4])
        for form, g in (("ihd", 0.999), ("ihd", 1 - 1e-8), ("ih", None)):
            yield f"flat c={c:g} n={n} s{s}", P, np.full(n, c), None, form, g
        Pf, T = _fe_version(P, rng, 1)
        yield f"flat-zero-fe n={n} s{s}", Pf, np.zeros(n), T, "fe", None


def gen_extreme_q(rng, count):
    """q up to 1e4, q down to 1e-300, and mixtures of both, every formulation."""
    for s in range(count):
        n = int(rng.choice([6, 10, 14]))
        P = _ring(n, .3, rng) if s % 2 else _random_graph(n, rng)
        mode = s % 3
        q = [10.0 ** rng.uniform(2, 4, n), 10.0 ** rng.uniform(-300, -200, n),
             np.where(rng.uniform(size=n) < .5, 10.0 ** rng.uniform(-300, -1, n), rng.uniform(1e3, 1e4, n))][mode]
        yield from _every_formulation(f"q-mode{mode} n={n} s{s}", P, q, rng, 0.99)


def gen_tiny_p0(rng, count):
    """Passive probabilities down to 1e-300 and subnormals, rows spanning 1e-200 … 1."""
    for s in range(count):
        n = int(rng.choice([6, 10, 14]))
        P = _ring(n, .3, rng)
        extra = np.zeros((n, n))
        k = n
        rows, cols = rng.integers(0, n, k), rng.integers(0, n, k)
        extra[rows, cols] = 10.0 ** rng.uniform(-300, -200, k) if s % 2 else 5e-324 * rng.integers(1, 100, k)
        P = P + extra
        # the ring's edges themselves down to 1e-200 on some rows
        weak = rng.uniform(size=n) < .3
        P[weak] = P[weak] * np.where(np.roll(np.eye(n), 1, 1)[weak] > 0, 10.0 ** rng.uniform(-200, -20), 1.0)
        P = P / P.sum(1, keepdims=True)
        q = rng.uniform(0, 5, n)
        yield from _every_formulation(f"tinyP{'sub' if s % 2 == 0 else ''} n={n} s{s}", P, q, rng, 0.999)


def gen_terminals(rng, count):
    """Many terminals, huge terminal costs (1e4), negative terminal and negative state costs."""
    for s in range(count):
        n = int(rng.choice([8, 12, 16]))
        P = _random_graph(n, rng) if s % 2 else _ring(n, .3, rng)
        Pf, T = _fe_version(P, rng, int(rng.integers(1, n // 2)))
        q = rng.uniform(0, 5, n)
        mode = s % 4
        if mode == 0:
            q[T] = rng.uniform(1e3, 1e4, T.sum())
        elif mode == 1:
            q[T] = -rng.uniform(0, 50, T.sum())
        elif mode == 2:      # mildly negative state costs that still leave z bounded
            q[~T] = -rng.uniform(0, 0.05, (~T).sum())
        else:
            q[T] = np.where(rng.uniform(size=T.sum()) < .5, 1e4, -1e4)
        yield f"terminals mode{mode} k={T.sum()} n={n} s{s}", Pf, q, T, "fe", None
        if mode == 2:        # negative costs under discounting and average cost too
            q2 = rng.uniform(-5, 5, n)
            yield f"negative-q n={n} s{s}", P, q2, None, "ihd", 0.99
            yield f"negative-q n={n} s{s}", P, q2, None, "ih", None


def gen_structure(rng, count):
    """Periodic rings (IH, period 2), unreachable states, duplicated edges, self-loop-only
    states (IHD), a star, a line with the exit at one end."""
    for s in range(count):
        n = 2 * int(rng.integers(3, 8))
        P = np.roll(np.eye(n), 1, 1) * rng.uniform(.2, 1, n)[:, None] + np.roll(np.eye(n), -1, 1) * rng.uniform(.2, 1, n)[:, None]
        P /= P.sum(1, keepdims=True)       # no self-loops on an even ring: period 2
        q = rng.uniform(0, 5, n)
        yield f"periodic-ring n={n} s{s}", P, q, None, "ih", None
        yield f"periodic-ring n={n} s{s}", P, q, None, "ihd", 0.999
        # a transient tail no start reaches, feeding the ring
        m = n + 4
        Q = np.zeros((m, m))
        Q[:n, :n] = P
        for i in range(n, m):
            Q[i, i] = .5
            Q[i, (i + 1) if i + 1 < m else 0] = .5
        qq = np.concatenate([q, rng.uniform(0, 5, 4)])
        yield f"unreachable-tail n={m} s{s}", Q, qq, None, "ih", None
        # self-loop-only states (IHD: v = q/(1 − γ) there)
        R = _ring(n, .3, rng)
        R[0] = 0
        R[0, 0] = 1
        yield f"selfloop-only n={n} s{s}", R, q, None, "ihd", 0.99
        # star: hub 0, leaves 1..n−1; leaves go back to the hub or stay
        S = np.zeros((n, n))
        S[0, 1:] = 1.0 / (n - 1)
        S[1:, 0] = rng.uniform(1e-6, 1, n - 1)
        S[np.arange(1, n), np.arange(1, n)] = 1 - S[1:, 0]
        yield f"star n={n} s{s}", S, q, None, "ih", None
        yield f"star n={n} s{s}", S, q, None, "ihd", 0.99
        Sf, T = S.copy(), np.zeros(n, bool)
        T[0] = True
        Sf[0] = 0
        Sf[0, 0] = 1
        yield f"star-exit-hub n={n} s{s}", Sf, q, T, "fe", None


def gen_valleys(rng, count):
    """Rings of random rates (0.05 … 1 each way): a random potential whose exit and mixing
    times pass 1e10 steps by a few hundred states; equal costs (closed forms) in every
    formulation, FE with the exit at one state and zero costs (v* = 0)."""
    for s in range(count):
        n = [200, 800, 2500][s % 3]
        P = np.eye(n) * .2 + np.roll(np.eye(n), 1, 1) * rng.uniform(.05, 1, n)[:, None] \
            + np.roll(np.eye(n), -1, 1) * rng.uniform(.05, 1, n)[:, None]
        P /= P.sum(1, keepdims=True)
        Pf, T = _fe_version(P, rng, 1)
        yield f"valley-zero-fe n={n} s{s}", Pf, np.zeros(n), T, "fe", None
        yield f"valley-equal n={n} s{s}", P, np.full(n, 2.5), None, "ih", None
        yield f"valley-equal n={n} s{s}", P, np.full(n, 2.5), None, "ihd", 0.999


CLASSES = {"gamma_extreme": gen_gamma_extreme, "flat_costs": gen_flat_costs, "extreme_q": gen_extreme_q,
           "tiny_p0": gen_tiny_p0, "terminals": gen_terminals, "structure": gen_structure,
           "valleys": gen_valleys}


def closed_form(tag, P, q, T, form, g):
    """v (and ρ) where the class has one: all-equal costs."""
    if np.ptp(q) == 0 and (form != "fe" or q[0] == 0):
        c = float(q[0])
        if form == "ihd":
            return np.full(len(q), c / (1 - g)), None
        if form == "ih":
            return np.zeros(len(q)), c
        return np.zeros(len(q)), None
    return None


def run_class(name, count, seed, dps=60, eval_scales=(3.0, 30.0), log=print):
    """Solve every problem of the class, compare with the reference; returns result rows."""
    rng = np.random.default_rng(seed)
    rows = []
    for tag, P, q, T, form, g in CLASSES[name](rng, count):
        n = len(q)
        T = np.zeros(n, bool) if T is None else T
        mu0 = np.zeros(n)
        mu0[: max(1, n // 2)] = 1.0
        mu0 /= mu0.sum()
        row = {"class": name, "tag": tag, "form": form, "gamma": g, "n": n}
        try:
            prob = make_problem(sp.csr_matrix(P), q, mu0, T).validate(form, g)
        except Exception as e:
            row.update(status="refused-by-validation", error=str(e)[:200])
            rows.append(row)
            log(row)
            continue
        t0 = time.time()
        try:
            sol = lmdp.solve(prob, form, g)
        except NumericalError as e:
            row.update(status="NumericalError", error=str(e)[:300], seconds=time.time() - t0)
            rows.append(row)
            log(row)
            continue
        row["seconds"] = time.time() - t0
        row["method"] = sol.method
        Pd = dense(prob)      # the float64 data the solver was given
        ref = closed_form(tag, Pd, q, T, form, g)
        how = "closed form"
        if ref is None and n <= 40:
            for digits in (dps, 4 * dps, 6000):   # e^{-1e4} probabilities need ~4400 digits
                try:
                    vr, rr, mres = mp_optimum(Pd, q, T, form, g, dps=digits)
                except (ZeroDivisionError, RuntimeError):
                    continue
                ref, how = (vr, rr), f"mpmath({digits})"
                break
        if ref is None:
            row.update(status="no reference")
            rows.append(row)
            log(row)
            continue
        vr, rr = ref
        err = value_error(form, sol.v.numpy(), vr, sol.rho, rr)
        row.update(reference=how, error_v=err, status="ok" if err <= TOL else "WRONG")
        if form == "ih":
            row.update(rho=sol.rho, rho_ref=rr)
        else:
            row.update(J=sol.objective, J_ref=float(mu0 @ vr))
        # random policies through evaluate_policy (small n)
        if n <= 40:
            evs = []
            for scale in eval_scales:
                f = torch.as_tensor(rng.normal(0, scale, n))
                lp = lmdp.tilted_log_pi(prob, f)
                try:
                    ev = evaluate_policy(prob, lp, form, g)
                except NumericalError as e:
                    evs.append({"scale": scale, "status": "NumericalError", "error": str(e)[:200]})
                    continue
                pi = np.zeros((n, n))
                pi[prob.edge_row.numpy(), prob.indices.numpy()] = lp.exp().numpy()
                c = (prob.q + kl_per_state(prob, lp)).numpy()
                if form == "fe":
                    c[T] = q[T]
                try:
                    vr2, rr2 = mp_evaluate(Pd, pi, c, T, form, g, 4 * dps)
                except ZeroDivisionError:
                    evs.append({"scale": scale, "status": "no reference"})
                    continue
                vr2 = np.array([float(t) for t in vr2])
                fin = np.isfinite(ev.v.numpy())
                e2 = value_error(form, np.where(fin, ev.v.numpy(), vr2), vr2, ev.rho,
                                 None if rr2 is None else float(rr2))
                below = form != "ih" and ev.objective < sol.objective - 1e-9 * max(1, abs(sol.objective))
                evs.append({"scale": scale, "error_v": e2, "method": ev.method, "inf": int((~fin).sum()),
                            "status": "WRONG" if (e2 > TOL or below) else "ok", "below_J*": bool(below)})
            row["evaluations"] = evs
            if any(e["status"] == "WRONG" for e in evs):
                row["status"] = row["status"] + "+EVAL-WRONG" if row["status"] != "ok" else "EVAL-WRONG"
        rows.append(row)
        log(row)
    return rows
