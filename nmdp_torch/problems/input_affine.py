"""Candidate next states from 1 + m simulator steps per state instead of M (docs/MATH.md §7a).

A state's M candidates differ only in the applied input u (the actuator noise). For a MuJoCo
step that is exactly affine in u — Euler, implicit or implicitfast integration, actuators whose
force is a fixed gain times ``ctrl`` (no bias, no activation, no clamping of ctrl or force), and
no constraint that could become active (no contacts, joint or tendon limits, equality
constraints, friction loss) — the next state is

    x'(u) = x'(0) + J(x) u,    J(x)[:, a] = (x'(s_a e_a) − x'(0)) / s_a,

so the zero-input step and one step per actuator give all M candidates by a (M × m)·(m × n)
product per state. (MuJoCo picks the active constraints from the current state and its
soft-constraint forces are then linear in u until one would change sign, so a model with
contacts or limits is affine only piecewise: refused.) :func:`input_affine_reason` decides per
model from its settings;
:class:`InputAffineStep` additionally steps a few candidates of every batch for real and
compares (≤ 1e-9, relative): a mismatch switches the run to full steps, with one warning.
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import mujoco
import torch

from ..errors import UserError
from ..logger import say
from .mujoco_nmdp import INVERTIBLE_INTEGRATORS, check_model, diverged, has_constraints, inverse_dynamics_is_exact

D = torch.float64
#: MuJoCo's mjMAXVAL: a |qpos|, |qvel| or |qacc| beyond it makes mj_step reset the state to qpos0
MJ_MAXVAL = 1e10

#: a batched full step: states (k, n), applied inputs (k, m) -> raw next states (k, n)
StepFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def input_affine_reason(model: mujoco.MjModel, actuator: str = "linear") -> Optional[str]:
    """None when one step of ``model`` is exactly affine in the applied input (docs/MATH.md §7a),
    else why not (one line). ``actuator="tanh"``: the input passes through u_max tanh(·/u_max)
    first, which is not affine."""
    if actuator != "linear":
        return f"problem.actuator={actuator} is not affine in the input"
    if mujoco.mjtIntegrator(model.opt.integrator) not in INVERTIBLE_INTEGRATORS:
        return f"integrator {mujoco.mjtIntegrator(model.opt.integrator).name[6:]} is not affine in the input"
    try:
        check_model(model)      # joints, activation, plugins, no-slip
    except UserError as e:
        return str(e)
    if has_constraints(model):
        return ("contacts, limits, equality constraints or friction loss make the step affine in the input "
                "only piecewise")
    if not inverse_dynamics_is_exact(model):
        return "an actuator with a bias term, a state-dependent gain or a non-joint transmission"
    if model.actuator_ctrllimited.any() and not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL:
        return "ctrl is clamped to ctrlrange"
    if model.actuator_forcelimited.any():
        return "an actuator's force is clamped to its forcerange"
    if getattr(model, "jnt_actfrclimited", None) is not None and model.jnt_actfrclimited.any():
        return "a joint's actuator force is clamped (actuatorfrcrange)"
    return None


class InputAffineStep:
    """Raw next states (B, M, n) of states (B, n) under M applied inputs each (B, M, m).

    ``step`` is the full batched step (the fallback and the source of x'(0) and J); ``reason``
    is :func:`input_affine_reason` of its model (not None: always full steps); ``scale`` (m,) the
    size of the unit inputs (the noise standard deviation: J is then read off at the inputs'
    own scale); ``checks`` candidates per batch are also stepped for real (the one with the
    largest input, the rest drawn from a private generator, so the caller's random stream is
    untouched) and must agree within ``tol`` relative to max(1, |x'|).
    """

    def __init__(self, step: StepFn, nq: int, nv: int, m: int, dt: float, scale, reason: Optional[str] = None,
                 checks: int = 4, tol: float = 1e-9, seed: int = 0):
        self.step, self.nq, self.nv, self.m, self.dt = step, int(nq), int(nv), int(m), float(dt)
        self.scale = torch.as_tensor(scale, dtype=D).reshape(-1).expand(self.m).clone()
        if not (self.scale > 0).all():
            raise ValueError(f"the unit inputs' scale must be positive, got {self.scale.tolist()}")
        self.reason, self.checks, self.tol = reason, int(checks), float(tol)
        self._gen = torch.Generator().manual_seed(seed)
        self.affine_batches = self.full_batches = 0
        self.max_check_error = 0.0

    @property
    def enabled(self) -> bool:
        return self.reason is None

    def disable(self, reason: str) -> None:
        """Full steps from now on."""
        self.reason = reason

    def full(self, states: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        """B·M full steps (what the affine path replaces)."""
        B, M, m = inputs.shape
        self.full_batches += 1
        return self.step(states.repeat_interleave(M, 0), inputs.reshape(B * M, m)).reshape(B, M, -1)

    def __call__(self, states: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        B, M, m = inputs.shape
        if m != self.m:
            raise ValueError(f"inputs have {m} actuators, the model {self.m}")
        c = min(self.checks, B * M)
        if not self.enabled or B * M <= B * (1 + m) + c:      # nothing to gain
            return self.full(states, inputs)
        flat = inputs.reshape(B * M, m)
        idx = torch.randint(0, B * M, (c,), generator=self._gen)
        if c:
            idx[0] = flat.abs().amax(1).argmax()              # the largest input: furthest from u = 0
        unit = torch.diag(self.scale)                         # (m, m): row a = s_a e_a
        rows_x = torch.cat([states.repeat(1 + m, 1), states[idx // M]])
        rows_u = torch.cat([torch.zeros(B, m, dtype=D), unit.repeat_interleave(B, 0), flat[idx]])
        out = self.step(rows_x, rows_u)                       # diverged reference states raise here
        x0 = out[:B]
        J = ((out[B:B * (1 + m)].reshape(m, B, -1) - x0) / self.scale[:, None, None]).transpose(0, 1)  # (B, m, n)
        nxt = x0.unsqueeze(1) + torch.matmul(inputs, J)       # (B, M, n), docs/MATH.md §7a
        self._refuse_diverged(states, nxt)
        if c:
            real = out[B * (1 + m):]
            err = float(((nxt.reshape(B * M, -1)[idx] - real).abs().amax(1) / real.abs().amax(1).clamp(min=1)).max())
            if not err <= self.tol:        # NaN included
                self.disable(f"a real step differed from the affine candidate by {err:.2g} (relative)")
                say(f"candidate steps: {self.reason}; full MuJoCo steps from now on")
                return self.full(states, inputs)
            self.max_check_error = max(self.max_check_error, err)
        self.affine_batches += 1
        return nxt

    def _refuse_diverged(self, states: torch.Tensor, nxt: torch.Tensor) -> None:
        """What MuJoCo would reset to qpos0 (non-finite or beyond mjMAXVAL qpos, qvel, qacc) is an
        error here too, as in the full step (:meth:`MuJoCoNMDP.step_inplace`)."""
        v = nxt[..., self.nq:self.nq + self.nv]
        acc = (v - states[:, None, self.nq:self.nq + self.nv]) / self.dt
        big = max(float(nxt.abs().max()), float(acc.abs().max())) if nxt.numel() else 0.0
        if not big <= MJ_MAXVAL:
            raise diverged(f"a candidate's state or acceleration is beyond {MJ_MAXVAL:.0e} or not finite",
                           float(states[:, self.nq:].abs().max()))

    def stats(self) -> dict:
        return {"affine_candidate_batches": self.affine_batches, "full_candidate_batches": self.full_batches,
                "affine_max_check_error": self.max_check_error,
                "affine_refused": None if self.enabled else self.reason}
