"""The price of balancing in a continuous LMDP: the exact average cost of the task linearised at an
equilibrium (docs/MATH.md §11).

Near an equilibrium x̄ (the cart-pole upright, say) a MuJoCo LMDP is, to first order, linear-Gaussian:
P0: x' = A x + B ε with ε ~ N(0, W), W = diag(σ0²/dt), and q ≈ q̄ + ½ xᵀ Q x. That LMDP is solved
exactly by a Riccati equation: v(x) = ½ xᵀ P x + const,

    P = DARE(A, B, Q, R = W⁻¹),      ρ = q̄ + ½ log det(I + W Bᵀ P B)   per step,

ρ the optimal average cost of staying there. Its KL part never vanishes: as Q → 0,
ρ − q̄ → Σ_{|λ_i(A)| > 1} log |λ_i(A)| (the floor), so keeping an unstable equilibrium costs at least
the sum of its unstable exponents, however small the noise. A task's deterministic limit
(``benchmarks/lmdp_settings.py``) cannot see that price, and where it is close to what an
alternative behaviour costs per step (the cart-pole's pole swinging over the top), the LMDP's
optimum need not balance at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import scipy.linalg

from ..errors import UserError
from .evaluation import NumericalError


@dataclass
class BalanceRate:
    rho: float            # optimal average cost per step of the linearised LMDP (q̄ + KL part)
    kl_floor: float       # Σ log|λ| over A's unstable eigenvalues: the KL part's limit as Q → 0
    q_bar: float          # q at the equilibrium
    P: np.ndarray         # (nx, nx) the value's Hessian
    residual: float       # max |DARE residual| / max(1, max |P|)


def linearise(model, qpos, qvel=None, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """A (2nv, 2nv), B (2nv, m): one mj_step at (qpos, qvel) under zero control, linearised by
    MuJoCo's centred finite differences (``mjd_transitionFD``). Needs hinge/slide joints only
    (nq = nv), so that the state's tangent space is (qpos, qvel)."""
    if model.nq != model.nv or model.na:
        raise UserError("balance rate: the state must be (qpos, qvel) alone: the model has ball or free joints "
                        "(nq != nv) or actuator activations (na > 0)")
    d = mujoco.MjData(model)
    d.qpos[:] = np.asarray(qpos, dtype=np.float64)
    d.qvel[:] = 0.0 if qvel is None else np.asarray(qvel, dtype=np.float64)
    d.ctrl[:] = 0.0
    mujoco.mj_forward(model, d)
    if qvel is None and np.abs(d.qacc).max() > 1e-6 * max(1.0, float(np.abs(model.opt.gravity).max())):
        # a rate of staying at a point the dynamics leave at once means nothing
        raise UserError(f"balance rate: qpos={list(np.round(d.qpos, 6))} is not an equilibrium under zero command "
                        f"(|qacc| = {np.abs(d.qacc).max():.3g})")
    nx = 2 * model.nv
    A, B = np.zeros((nx, nx)), np.zeros((nx, model.nu))
    mujoco.mjd_transitionFD(model, d, eps, True, A, B, None, None)
    return A, B


def gaussian_lmdp_rate(A: np.ndarray, B: np.ndarray, Q: np.ndarray, W: np.ndarray, q_bar: float = 0.0) -> BalanceRate:
    """The optimal average cost per step of the LMDP with P0: x' = A x + B ε, ε ~ N(0, W), and state
    cost q̄ + ½ xᵀ Q x per step (docs/MATH.md §11). Raises NumericalError where the equilibrium
    cannot be held (A, B not stabilisable) or the Riccati answer fails its own residual."""
    A, B, Q, W = (np.asarray(a, dtype=np.float64) for a in (A, B, Q, W))
    Q = 0.5 * (Q + Q.T)
    if np.linalg.eigvalsh(Q).min() < -1e-12 * max(1.0, np.abs(Q).max()):
        raise UserError("balance rate: Q must be positive semi-definite (the state cost must have a minimum there)")
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, np.linalg.inv(W))
    except (np.linalg.LinAlgError, ValueError) as e:
        raise NumericalError(f"balance rate: the Riccati equation has no stabilising solution ({e}); "
                             "the equilibrium cannot be held through these actuators") from None
    G = B.T @ P @ B
    gain = np.linalg.solve(np.linalg.inv(W) + G, B.T @ P)          # (W⁻¹ + BᵀPB)⁻¹ BᵀP
    resid = Q + A.T @ (P - P @ B @ gain) @ A - P
    residual = float(np.abs(resid).max() / max(1.0, np.abs(P).max()))
    radius = float(np.abs(np.linalg.eigvals(A - B @ gain @ A)).max())     # the optimal tilt's closed loop
    sign, logdet = np.linalg.slogdet(np.eye(B.shape[1]) + W @ G)
    if not (np.isfinite(P).all() and residual < 1e-8 and radius < 1 and sign > 0):
        raise NumericalError(f"balance rate: the Riccati solution fails its check (residual {residual:.2e}, "
                             f"closed-loop spectral radius {radius:.6f})")
    lam = np.abs(np.linalg.eigvals(A))
    floor = float(np.log(lam[lam > 1]).sum())
    return BalanceRate(rho=float(q_bar) + 0.5 * float(logdet), kl_floor=floor, q_bar=float(q_bar), P=P,
                       residual=residual)


def state_cost_hessian(q, qpos, nv: int) -> tuple[float, np.ndarray]:
    """q̄ and the Hessian Q (2nv, 2nv) of a state cost q(qpos, qvel) (torch, per step) at (qpos, 0),
    by autograd in float64."""
    import torch
    x0 = torch.cat([torch.as_tensor(np.asarray(qpos, dtype=np.float64)), torch.zeros(nv, dtype=torch.float64)])

    def f(x):
        return q(x[:nv].unsqueeze(0), x[nv:].unsqueeze(0))[0]

    H = torch.autograd.functional.hessian(f, x0)
    return float(f(x0)), H.detach().numpy().astype(np.float64)


def balance_rate(model, q, qpos, sigma0, dt: float | None = None) -> BalanceRate:
    """The exact average cost per step of balancing a MuJoCo LMDP at the equilibrium (qpos, 0),
    to second order in the state cost: P0 is one step under zero command with actuator noise
    ε ~ N(0, σ0²/dt) per actuator, q(qpos, qvel) the task's state cost per step."""
    s = np.broadcast_to(np.asarray(sigma0, dtype=np.float64), (model.nu,))
    if not (np.isfinite(s).all() and (s > 0).all()):
        raise UserError(f"balance rate: sigma0 must be positive, got {sigma0}")
    saved = float(model.opt.timestep)
    try:                               # the caller's model is left as it was
        if dt is not None:
            model.opt.timestep = float(dt)
        dt = float(model.opt.timestep)
        A, B = linearise(model, qpos)
    finally:
        model.opt.timestep = saved
    q_bar, Q = state_cost_hessian(q, qpos, model.nv)
    return gaussian_lmdp_rate(A, B, Q, np.diag(s ** 2 / dt), q_bar)

