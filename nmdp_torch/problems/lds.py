"""Linear dynamical systems with linear feedback (paper §5.2, ``docs/MATH.md`` §8).

    x_{t+1} = A x_t + B (K_t x_t + ε_t),   ε_t ~ N(0, Σ),   x_0 ~ N(m0, S0),   t = 0 … T−1.

The gains K_t (p × n) are the policy; a boolean ``mask`` (p × n) fixes which entries may be
non-zero (decentralised control: actuator a sees only the states its row allows).

The trajectory cost is a sum of *state terms*, each

    weight · (xᵀPx + pᵀx + p0) · exp(−½ (x − c)ᵀ W (x − c))          at the times in ``times``

(no envelope when W is None: a quadratic; P = p = 0: a Gaussian-shaped cost; both: quadratic
× Gaussian), plus the commanded-control cost Σ_{t<T} u_tᵀ R u_t with u_t = K_t x_t, plus a
deterministic gain penalty λ Σ_t ‖K_t‖²_F. The expectation of every piece is closed-form
(``nmdp_torch.exact.lds``); here live the instances, the file loader with its validation,
and the sampler the Monte Carlo checks and the sampled trainer use.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import ConfigError, ProblemError
from .files import is_real_dtype, read_npz

DTYPE = torch.float64
SYM_TOL = 1e-10      # relative asymmetry tolerated in covariances and cost matrices
PSD_TOL = 1e-10      # relative negative eigenvalue tolerated
PASSIVE_LIMIT = 1e100  # largest passive second moment or cost a file may reach (_check_passive_finite)


@dataclass(eq=False)
class StateTerm:
    """weight · (xᵀPx + pᵀx + p0) · exp(−½ (x − c)ᵀ W (x − c)), applied at each t in ``times``."""
    times: tuple[int, ...]
    weight: float = 1.0
    P: torch.Tensor | None = None        # (n, n) symmetric
    p: torch.Tensor | None = None        # (n,)
    p0: float = 0.0
    W: torch.Tensor | None = None        # (n, n) symmetric PSD; None: no Gaussian envelope
    center: torch.Tensor | None = None   # (n,); None: 0
    label: str = "cost term"             # how errors name it (a file's array name)

    @property
    def is_quadratic(self) -> bool:
        """A pure quadratic (plus a constant): the form the Riccati solver handles."""
        return self.W is None and (self.p is None or not bool(self.p.any()))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """The term on sampled states x (..., n)."""
        poly = torch.full(x.shape[:-1], float(self.p0), dtype=x.dtype, device=x.device)
        if self.P is not None:
            poly = poly + ((x @ self.P) * x).sum(-1)
        if self.p is not None:
            poly = poly + x @ self.p
        if self.W is not None:
            d = x if self.center is None else x - self.center
            poly = poly * torch.exp(-0.5 * ((d @ self.W) * d).sum(-1))
        return self.weight * poly


@dataclass(eq=False)
class LDSProblem:
    A: torch.Tensor                      # (n, n)
    B: torch.Tensor                      # (n, p)
    Sigma: torch.Tensor                  # (p, p) actuator noise covariance
    m0: torch.Tensor                     # (n,)
    S0: torch.Tensor                     # (n, n)
    horizon: int                         # T
    terms: list[StateTerm] = field(default_factory=list)
    R: torch.Tensor | None = None        # (p, p) commanded-control cost
    gain_penalty: float = 0.0            # λ in λ Σ_t ‖K_t‖²_F
    mask: torch.Tensor | None = None     # (p, n) bool; None: every entry free (centralised)
    name: str = "lds"
    extras: dict = field(default_factory=dict)   # e.g. labels for pictures

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def p(self) -> int:
        return int(self.B.shape[1])

    @property
    def full_mask(self) -> torch.Tensor:
        return torch.ones(self.p, self.n, dtype=torch.bool) if self.mask is None else self.mask

    def gain_pattern(self, masked: bool = True) -> "GainPattern":
        return GainPattern.from_mask(self.full_mask if masked else torch.ones(self.p, self.n, dtype=torch.bool))

    # ------------------------------------------------------------------ quadratic form
    def quadratic_costs(self) -> tuple[list[torch.Tensor], torch.Tensor, float] | None:
        """(Q_0 … Q_T, R, constant) when the cost is Σ_t x_tᵀQ_t x_t + u_tᵀRu_t + constant
        (what the Riccati solver needs), else None."""
        if self.gain_penalty != 0.0 or not all(term.is_quadratic for term in self.terms):
            return None
        n, T = self.n, self.horizon
        Q = [torch.zeros(n, n, dtype=DTYPE) for _ in range(T + 1)]
        const = 0.0
        for term in self.terms:
            for t in term.times:
                if term.P is not None:
                    Q[t] = Q[t] + term.weight * term.P
                const += term.weight * term.p0
        R = self.R if self.R is not None else torch.zeros(self.p, self.p, dtype=DTYPE)
        return Q, R, const

    # ------------------------------------------------------------------ validation
    def validate(self) -> "LDSProblem":
        """Raise :class:`ProblemError` naming the first offending array, else return self."""
        n, p, T = self.n, self.p, self.horizon
        _shape("A", self.A, (n, n))
        _shape("B", self.B, (n, None))
        _shape("Sigma", self.Sigma, (p, p))
        _shape("m0", self.m0, (n,))
        _shape("S0", self.S0, (n, n))
        if not isinstance(T, int) or T < 1:
            raise ProblemError("T", f"the horizon must be a positive integer, got {T!r}")
        for name, arr in (("A", self.A), ("B", self.B), ("m0", self.m0)):
            _finite(name, arr)
        _psd("Sigma", self.Sigma)
        _psd("S0", self.S0)
        if self.R is not None:
            _shape("R", self.R, (p, p))
            _psd("R", self.R)
        if self.mask is not None:
            _shape("mask", self.mask, (p, n))
            if self.mask.dtype != torch.bool:
                raise ProblemError("mask", f"must be boolean, got {self.mask.dtype}")
            if not bool(self.mask.any()):    # no gain to learn (L-BFGS failed on its empty gradient)
                raise ProblemError("mask", "has no free entry: every gain is fixed at 0, so there is nothing "
                                           "to learn (set at least one entry to 1)")
        for term in self.terms:
            label = term.label
            bad_t = [t for t in term.times if not 0 <= t <= T]
            if bad_t:
                raise ProblemError(label, f"time {bad_t[0]} outside 0..{T}")
            if term.P is not None:
                _shape(label, term.P, (n, n))
                _symmetric(label, term.P)
            if term.p is not None:
                _shape(label, term.p, (n,))
            if term.W is not None:
                _shape(label, term.W, (n, n))
                _psd(label, term.W)
            if term.center is not None:
                _shape(label, term.center, (n,))
        if not np.isfinite(self.gain_penalty) or self.gain_penalty < 0:
            raise ProblemError("gain_penalty", f"must be finite and non-negative, got {self.gain_penalty}")
        return self


@dataclass(eq=False)
class GainPattern:
    """The free entries of a p × n gain matrix, in row-major (CSR) order."""
    rows: torch.Tensor                   # (nnz,) long
    cols: torch.Tensor                   # (nnz,) long
    shape: tuple[int, int]

    @classmethod
    def from_mask(cls, mask: torch.Tensor) -> "GainPattern":
        rows, cols = torch.nonzero(mask, as_tuple=True)    # row-major order
        return cls(rows=rows, cols=cols, shape=(int(mask.shape[0]), int(mask.shape[1])))

    @property
    def nnz(self) -> int:
        return int(self.rows.numel())

    @property
    def is_full(self) -> bool:
        return self.nnz == self.shape[0] * self.shape[1]

    def dense(self, values: torch.Tensor) -> torch.Tensor:
        """Gain values (..., nnz) as dense matrices (..., p, n)."""
        out = values.new_zeros(*values.shape[:-1], *self.shape)
        out[..., self.rows, self.cols] = values
        return out

    def values(self, dense: torch.Tensor) -> torch.Tensor:
        """The free entries of dense gains (..., p, n)."""
        return dense[..., self.rows, self.cols]


# ---------------------------------------------------------------------- sampling
def gain_at(gains: torch.Tensor, t: int) -> torch.Tensor:
    """K_t from gains (T, p, n) (time-varying) or (1, p, n) (shared)."""
    return gains[t if gains.shape[0] > 1 else 0]


def sample_trajectories(problem: LDSProblem, gains: torch.Tensor, num: int,
                        generator: torch.Generator) -> torch.Tensor:
    """``num`` state trajectories (num, T+1, n) under dense gains (T or 1, p, n), float64."""
    n, T = problem.n, problem.horizon
    S0_root = psd_root(problem.S0)
    Sigma_root = psd_root(problem.Sigma)
    x = problem.m0 + torch.randn(num, n, dtype=DTYPE, generator=generator) @ S0_root.T
    xs = [x]
    for t in range(T):
        eps = torch.randn(num, problem.p, dtype=DTYPE, generator=generator) @ Sigma_root.T
        u = x @ gain_at(gains, t).T
        x = x @ problem.A.T + (u + eps) @ problem.B.T
        xs.append(x)
    return torch.stack(xs, 1)


def state_costs(problem: LDSProblem, xs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """State-term costs of sampled trajectories xs (num, T+1, n): per step (num, T) and final (num,)."""
    T = problem.horizon
    cost = xs.new_zeros(xs.shape[0], T + 1)
    for term in problem.terms:
        times = list(term.times)
        cost[:, times] += term(xs[:, times])
    return cost[:, :T], cost[:, T]


def psd_root(M: torch.Tensor) -> torch.Tensor:
    """A square root L with L Lᵀ = M for a symmetric PSD M (eigen-decomposition: M may be singular)."""
    w, V = torch.linalg.eigh(0.5 * (M + M.T))
    return V * w.clamp_min(0).sqrt()


# ---------------------------------------------------------------------- instances
def scalar_example(x0: float = 3.0, horizon: int = 10, lam: float = 0.1, noise_std: float = 1.0,
                   x0_std: float = 0.0) -> LDSProblem:
    """The paper's scalar example (§5.2): x_{t+1} = θ_t x_t + ε_t, ε ~ N(0, noise_std²), terminal
    cost 1 − exp(−x_T²/2), penalty λ Σ_t (θ_t − 1)².

    Written with A = 1, B = 1 and the gain K_t = θ_t − 1, so the penalty is λ Σ_t K_t².
    """
    _check_fits_in_memory(int(horizon), 1, 1)
    one = torch.ones(1, 1, dtype=DTYPE)
    terms = [StateTerm(times=(horizon,), weight=1.0, p0=1.0),               # the constant 1
             StateTerm(times=(horizon,), weight=-1.0, p0=1.0, W=one.clone())]  # − exp(−x²/2)
    return LDSProblem(A=one.clone(), B=one.clone(), Sigma=one * noise_std ** 2,
                      m0=torch.full((1,), float(x0), dtype=DTYPE), S0=one * x0_std ** 2,
                      horizon=int(horizon), terms=terms, gain_penalty=float(lam), name="lds",
                      extras={"gain_offset": 1.0, "gain_label": r"$\theta_t = 1 + K_t$"}).validate()


def ring_network(n: int = 10, horizon: int = 50, self_coupling: float = 1.0,
                 neighbour_coupling: float = 0.5, actuated_every: int = 2,
                 mask_radius: int | None = 1, noise_std: float = 0.1, m0_std: float = 1.0,
                 s0_std: float = 0.1, state_cost: float = 1.0, control_cost: float = 1.0,
                 terminal_cost: float = 1.0, seed: int = 0) -> LDSProblem:
    """A ring of n agents with nearest-neighbour coupling:

        x_i' = a x_i + c (x_{i−1} + x_{i+1}) + [agent i actuated] (u_i + ε_i).

    Every ``actuated_every``-th agent has an actuator (p = ⌈n / actuated_every⌉). With
    ``mask_radius`` r, the actuator at agent i sees the states of agents i−r … i+r on the ring
    (r = None: centralised). Cost Σ_{t<T} (q ‖x_t‖² + r ‖u_t‖²) + q_T ‖x_T‖²; x_0 ~ N(m0, s0² I)
    with m0 drawn once from N(0, m0_std² I) using ``seed``.
    """
    if n < 3:
        raise ConfigError(f"problem.n: a ring needs at least 3 agents, got {n}")
    if actuated_every < 1:
        raise ConfigError(f"problem.actuated_every must be >= 1, got {actuated_every}")
    if mask_radius is not None and mask_radius < 0:
        raise ConfigError(f"problem.mask_radius must be >= 0 or null, got {mask_radius}")
    _check_fits_in_memory(int(horizon), n, -(-n // actuated_every))
    idx = torch.arange(n)
    A = torch.zeros(n, n, dtype=DTYPE)
    A[idx, idx] = self_coupling
    A[idx, (idx + 1) % n] += neighbour_coupling
    A[idx, (idx - 1) % n] += neighbour_coupling
    agents = torch.arange(0, n, actuated_every)
    p = agents.numel()
    B = torch.zeros(n, p, dtype=DTYPE)
    B[agents, torch.arange(p)] = 1.0
    mask = None
    if mask_radius is not None and 2 * mask_radius + 1 < n:
        dist = (idx[None, :] - agents[:, None]).abs()
        mask = torch.minimum(dist, n - dist) <= mask_radius
    gen = torch.Generator().manual_seed(int(seed))
    m0 = m0_std * torch.randn(n, dtype=DTYPE, generator=gen)
    eye = torch.eye(n, dtype=DTYPE)
    terms = [StateTerm(times=tuple(range(horizon)), weight=state_cost, P=eye),
             StateTerm(times=(horizon,), weight=terminal_cost, P=eye)]
    return LDSProblem(A=A, B=B, Sigma=noise_std ** 2 * torch.eye(p, dtype=DTYPE), m0=m0,
                      S0=s0_std ** 2 * eye, horizon=int(horizon), terms=terms,
                      R=control_cost * torch.eye(p, dtype=DTYPE), mask=mask,
                      name="lds_ring").validate()


# ---------------------------------------------------------------------- user files
FILE_REQUIRED = ("A", "B", "Sigma", "m0", "S0", "T")
QUADRATIC_KEYS = ("Q", "R", "QT")


def load_lds_file(path: str) -> LDSProblem:
    """A user LDS from a ``.npz``: ``A`` (n,n), ``B`` (n,p), ``Sigma`` (p,p), ``m0`` (n,),
    ``S0`` (n,n), ``T`` (positive integer), and either ``Q`` (n,n), ``R`` (p,p), ``QT`` (n,n)
    (cost Σ_{t<T} x_tᵀQx_t + u_tᵀRu_t + x_TᵀQT x_T, u_t = K_t x_t the commanded control) or
    ``W`` (n,n) (terminal cost 1 − exp(−x_Tᵀ W x_T / 2)); optional ``mask`` (p,n) of 0/1 or bool.
    """
    arrays = read_npz(path)
    base = os.path.basename(os.path.expanduser(path))
    for key in FILE_REQUIRED:
        if key not in arrays:
            raise ProblemError(key, f"missing from {base} (needs {', '.join(FILE_REQUIRED)}, "
                                    f"and either Q, R, QT or W)")
    quadratic = [k for k in QUADRATIC_KEYS if k in arrays]
    if "W" in arrays and quadratic:
        raise ProblemError("W", "give either Q, R, QT (quadratic cost) or W (Gaussian cost), not both")
    if "W" not in arrays and len(quadratic) < 3:
        missing = [k for k in QUADRATIC_KEYS if k not in arrays]
        raise ProblemError(missing[0], f"missing from {base}: a quadratic cost needs Q, R and QT "
                                       f"(or give W for the Gaussian terminal cost)")
    unknown = sorted(set(arrays) - set(FILE_REQUIRED) - set(QUADRATIC_KEYS) - {"W", "mask"})
    if unknown:
        raise ProblemError(unknown[0], f"unknown array in {base} (known: {', '.join(FILE_REQUIRED + QUADRATIC_KEYS)}, W, mask)")

    def real(key: str, ndim: int) -> torch.Tensor:
        arr = arrays[key]
        if not is_real_dtype(arr.dtype):
            raise ProblemError(key, f"must be a real numeric array, got dtype {arr.dtype}")
        if arr.ndim != ndim:
            raise ProblemError(key, f"must have {ndim} dimension(s), got shape {arr.shape}")
        t = torch.as_tensor(arr.astype(np.float64))
        _finite(key, t)
        return t

    T_arr = arrays["T"]
    integral = T_arr.size == 1 and (np.issubdtype(T_arr.dtype, np.integer) or (
        np.issubdtype(T_arr.dtype, np.floating) and float(T_arr.reshape(())).is_integer()))
    if not integral or int(T_arr.reshape(())) < 1:
        raise ProblemError("T", f"must be one positive integer, got {T_arr.reshape(-1)[:3]} (dtype {T_arr.dtype})")
    T = int(T_arr.reshape(()))
    A, B, Sigma, m0, S0 = real("A", 2), real("B", 2), real("Sigma", 2), real("m0", 1), real("S0", 2)
    n = A.shape[0]
    if n < 1 or B.ndim == 2 and B.shape[1] < 1:
        which, what = ("A", "the system needs at least one state") if n < 1 else ("B", "needs at least one input column")
        raise ProblemError(which, f"{what}, got shape {tuple((A if n < 1 else B).shape)}")
    _check_fits_in_memory(T, n, B.shape[1] if B.ndim == 2 else 1)
    _shape("A", A, (n, n))
    _shape("B", B, (n, None))
    mask = None
    if "mask" in arrays:
        raw = arrays["mask"]
        if raw.dtype != bool and not (np.issubdtype(raw.dtype, np.integer) and np.isin(raw, (0, 1)).all()):
            raise ProblemError("mask", f"must hold 0/1 or booleans, got dtype {raw.dtype}")
        mask = torch.as_tensor(raw.astype(bool))
        _shape("mask", mask, (B.shape[1], n))
    if "W" in arrays:
        W = real("W", 2)
        terms = [StateTerm(times=(T,), weight=1.0, p0=1.0),
                 StateTerm(times=(T,), weight=-1.0, p0=1.0, W=W, label="W")]
        R = None
    else:
        Q, R, QT = real("Q", 2), real("R", 2), real("QT", 2)
        for key, M in (("Q", Q), ("QT", QT)):
            _shape(key, M, (n, n))
            _psd(key, M)
        terms = [StateTerm(times=tuple(range(T)), P=Q, label="Q"),
                 StateTerm(times=(T,), P=QT, label="QT")]
    name = os.path.splitext(base)[0]
    problem = LDSProblem(A=A, B=B, Sigma=Sigma, m0=m0, S0=S0, horizon=T, terms=terms, R=R,
                         mask=mask, name=name).validate()
    _check_passive_finite(problem)
    return problem


def _check_passive_finite(problem: LDSProblem) -> None:
    """Refuse a system whose passive run (K = 0, where training starts) is beyond float64's reach:
    the mean m_{t+1} = A m_t and covariance S_{t+1} = A S_t Aᵀ + B Σ Bᵀ (docs/MATH.md §8) and each
    step's expected quadratic cost mᵀQm + tr(Q S) must stay below PASSIVE_LIMIT = 1e100, which
    leaves float64 room for the gradients and the products of them the solvers form (a cost of
    1e300 is finite but its gradient was not: 'non-finite grad_norm' at iteration 1; A = 1e200 I
    was a LAPACK 'illegal value' traceback). The covariance costs n³ a step, so it is propagated
    only up to 10⁹ multiply-adds; the mean always."""
    A, T, n = problem.A, problem.horizon, problem.n
    quad = [(term, term.P) for term in problem.terms if term.P is not None]
    full = T * n ** 3 <= 10 ** 9
    fits = lambda x: bool(torch.isfinite(x).all()) and float(x.abs().max()) <= PASSIVE_LIMIT
    m, S = problem.m0.clone(), problem.S0.clone()
    noise = problem.B @ problem.Sigma @ problem.B.T if full else None
    if noise is not None and not fits(noise):
        raise ProblemError("B", f"the actuator noise's covariance B Sigma Bᵀ exceeds {PASSIVE_LIMIT:g} "
                                f"(largest |B| {float(problem.B.abs().max()):.3g}, |Sigma| "
                                f"{float(problem.Sigma.abs().max()):.3g}); rescale the system")
    for t in range(T + 1):
        culprit = None if fits(m * m) and (not full or fits(S)) else "A" if t else "m0"
        if full and culprit is None:
            culprit = next((("A" if t else term.label) for term, P in quad
                            if t in term.times and not fits(m @ P @ m + (P * S).sum())), None)
        if culprit:
            rho = float(torch.linalg.eigvals(A).abs().max())
            raise ProblemError(culprit, f"the passive system (K = 0, where training starts) exceeds "
                               f"{PASSIVE_LIMIT:g} in its state's second moment or its cost by step {t} of {T} "
                               f"(spectral radius of A {rho:.3g}, largest |m0| {float(problem.m0.abs().max()):.3g}, "
                               f"|Q| {max((float(P.abs().max()) for _, P in quad), default=0):.3g}); float64 has no "
                               f"room for its gradients: rescale the system or shorten T")
        if t < T:
            m = A @ m
            if full:
                S = A @ S @ A.T + noise


def _check_fits_in_memory(T: int, n: int, p: int) -> None:
    """Refuse a horizon whose per-step gains could never fit in this machine, before building
    anything (T = 10⁹ took the machine's memory building its list of steps)."""
    # bytes: a lower bound, so that only what can never fit is refused: the gains and their
    # gradient (2 p×n float64 per step; L-BFGS's history and the moments come on top) and the
    # cost terms' list of steps (~48 bytes of Python per step)
    need = T * (16 * p * n + 48)
    try:   # the machine's physical memory, not what is free now: refuse only what can never fit
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):    # not on Linux: no bound to compare with
        return
    if need > total:
        raise ProblemError("horizon", f"{T if T < 10**12 else format(T, '.3g')} steps need at least {need / 2**30:.3g} GiB for their per-step gains "
                                f"({n} states, {p} inputs); this machine has {total / 2**30:.3g} GiB")


def save_lds_file(path: str, **arrays) -> None:
    """Write arrays in the format :func:`load_lds_file` reads (a thin wrapper over ``np.savez``)."""
    np.savez(path, **{k: (v.numpy() if isinstance(v, torch.Tensor) else np.asarray(v)) for k, v in arrays.items()})


def build_problem(cfg) -> LDSProblem:
    """The problem a ``problem=lds*`` config names."""
    from ..config import plain
    c = plain(cfg)
    name = c.pop("name")
    if name == "lds":
        return scalar_example(**c)
    if name == "lds_ring":
        return ring_network(**c)
    if name == "lds_file":
        return load_lds_file(c["path"])
    raise ConfigError(f"problem={name} is not a linear dynamical system")


# ---------------------------------------------------------------------- checks
def _shape(name: str, arr: torch.Tensor, shape: tuple[int | None, ...]) -> None:
    ok = arr.ndim == len(shape) and all(s is None or a == s for a, s in zip(arr.shape, shape))
    if not ok:
        want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
        raise ProblemError(name, f"shape {tuple(arr.shape)} disagrees with the system: expected {want}")


def _finite(name: str, arr: torch.Tensor) -> None:
    bad = ~torch.isfinite(arr)
    if bad.any():   # the first one, as its (row, column) in a matrix
        where = [int(i) for i in torch.nonzero(bad)[0]]
        raise ProblemError(name, "non-finite entry", where[0] if len(where) == 1 else ", ".join(map(str, where)))


def _symmetric(name: str, M: torch.Tensor) -> None:
    _finite(name, M)
    scale = max(1.0, float(M.abs().max()))
    asym = (M - M.T).abs()
    if float(asym.max()) > SYM_TOL * scale:
        i = int(torch.nonzero(asym.amax(1) > SYM_TOL * scale)[0])
        raise ProblemError(name, f"is not symmetric (row {i} differs from column {i} by "
                                 f"{float(asym[i].max()):.3g})", i)


def _psd(name: str, M: torch.Tensor) -> None:
    _symmetric(name, M)
    w = torch.linalg.eigvalsh(0.5 * (M + M.T))
    scale = max(1.0, float(w.abs().max()))
    if float(w.min()) < -PSD_TOL * scale:
        raise ProblemError(name, f"is not positive semi-definite (smallest eigenvalue {float(w.min()):.3g})")
