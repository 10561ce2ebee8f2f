"""Any MuJoCo model as a finite-horizon Noise-Action MDP (docs/MATH.md §3; README "MuJoCo tasks").

The world (``problem=mujoco``, and the shipped configs ``problem=pendulum|cartpole|acrobot|arm2``):

* state x = (qpos, qvel) of an MJCF model made of hinge and slide joints (n = nq + nv = 2 nv);
  dt is the model's ``timestep`` (or ``problem.dt``);
* applied input u = command + ε per actuator, ε ~ N(0, σ²/dt) (``problem.sigma``: one value or
  one per actuator), the pendulum's convention; with ``problem.actuator=tanh`` the applied input
  is u_max·tanh((command + ε)/u_max), a smoothly saturating motor (not control-affine, still an
  NMDP: ε ↦ x' stays one-to-one);
* the model's ``ctrlrange`` (or ``problem.u_max``) bounds the *command* (the policy squashes into
  it); MuJoCo's own clamping of ``ctrl`` is switched off (``mjDSBL_CLAMPCTRL``), so the noise is
  never clipped and the transition density stays exact;
* S(X) = Σ_{t<T} dt·cost(q_t, v_t, u_t) + terminal_cost(q_T, v_T), the user's torch functions;
* ε is recovered from (x_t, x_{t+1}) alone (:meth:`MuJoCoNMDP.recover`), in two ways:

  - **by inverse dynamics alone** where that is exact: Euler or implicit integrators, motors on
    joints (fixed gain, no bias), no constraints. ``mj_inverse`` with ``mjENBL_INVDISCRETE`` gives
    the generalised force f that took v_t to v_{t+1}; it is B u (B the constant actuator
    moment × gain, nv × m), so u = B⁺ f for any m ≤ nv (the unactuated rows of f are zero up to
    round-off);
  - **verified, for everything else MuJoCo simulates with hinge and slide joints**: the RK4
    integrator, joint and tendon limits, contacts, equality constraints, friction loss, servos
    (bias terms), state-dependent gains, tendon and site transmissions. Inverse dynamics (on an
    Euler copy of the model under RK4) gives a first guess; each transition is then *replayed*
    through ``mj_step`` and the guess refined by Gauss–Newton on the step map u ↦ x_{t+1} until the
    replay reproduces x_{t+1}; a transition it cannot reproduce raises :class:`SimulationError`
    (the step is not invertible in the input there). Where a model has constraints, its
    constraint solver is run to convergence (tolerance 1e-12, at least 100 iterations), so that
    the step is the function of the input that the recovery inverts (MuJoCo's constraints are
    soft, so a converged step is one-to-one in the input).

What cannot be recovered is refused with one line (:func:`check_model`): ball and free joints
(quaternion states), actuators with activation dynamics or plugins (a state the trajectory does
not show), no-slip post-processing (not invertible), bodies that may fall asleep (MuJoCo's sleeping
freezes them, a hidden state), more actuators than degrees of freedom.

log Π_θ(x'|x) is written as the Gaussian log-density of the recovered ε; the Jacobian
|∂ε/∂x'| of the change of variables depends on (x, x') only, never on θ, so it is left out
(every estimator uses ∇_θ log Π only; MATH.md §3).
"""

from __future__ import annotations

import copy
import importlib
import importlib.util
import math
import os
import sys
from dataclasses import dataclass
from functools import partial
from importlib import resources
from typing import Callable, Optional, Sequence

import mujoco
import mujoco.rollout
import numpy as np
import torch

from ..errors import ConfigError, SimulationError, UserError

D = torch.float64
_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
_CTRL = mujoco.mjtState.mjSTATE_CTRL.value
#: integrators with a discrete-time inverse (``mjENBL_INVDISCRETE``), the ones whose step is affine
#: in the input where nothing else bends it; RK4 is recovered by replay
INVERTIBLE_INTEGRATORS = {mujoco.mjtIntegrator.mjINT_EULER: "Euler",
                mujoco.mjtIntegrator.mjINT_IMPLICIT: "implicit",
                mujoco.mjtIntegrator.mjINT_IMPLICITFAST: "implicitfast"}
_KNOWN_INTEGRATORS = set(INVERTIBLE_INTEGRATORS) | {mujoco.mjtIntegrator.mjINT_RK4}
#: the verified recovery: a replayed transition must match x_{t+1} to this relative accuracy
RECOVERY_TOL = 1e-9
RECOVERY_ITERATIONS = 8

#: the command function the rollout engine calls: (state (k, n), t) -> command (k, m)
StateCommandFn = Callable[[torch.Tensor, int], torch.Tensor]


# ---------------------------------------------------------------------- loading
def shipped_model_path(name: str) -> Optional[str]:
    """``nmdp_torch/assets/mujoco/<name>.xml`` (or ``assets/<name>.xml``) if it ships, else None."""
    root = resources.files("nmdp_torch") / "assets"
    for p in (root / "mujoco" / f"{name}.xml", root / f"{name}.xml"):
        if p.is_file():
            return str(p)
    return None


def load_mjcf(model: str) -> mujoco.MjModel:
    """An MjModel from an MJCF path or a shipped model name, or a one-line :class:`UserError`."""
    path = shipped_model_path(model) if os.sep not in model and not model.endswith(".xml") else None
    path = path or os.path.expanduser(model)
    if os.path.isdir(path):
        raise UserError(f"problem.model: {model!r} is a folder, not an MJCF file (give the path of its .xml)")
    if not os.path.isfile(path):
        raise UserError(f"problem.model: no MJCF file {model!r} (give a path to an .xml or a shipped "
                        f"model: {', '.join(shipped_models())})")
    try:
        with MuJoCoWarnings() as said:   # the compiler's (a deprecated attribute): one line each, not a page
            loaded = mujoco.MjModel.from_xml_path(path)
        said.say_new()
        return loaded
    except Exception as e:  # MuJoCo's parser: ValueError with a multi-line message
        # MuJoCo's parse errors say where on their second line ("XML parse error 6:" / "... Line number=3")
        lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
        first = " ".join(lines[:2]) if lines else type(e).__name__
        raise UserError(f"problem.model: MuJoCo cannot load {path}: {first}") from None


def shipped_models() -> list[str]:
    root = resources.files("nmdp_torch") / "assets" / "mujoco"
    return sorted(["pendulum"] + [p.name[:-4] for p in root.iterdir() if p.name.endswith(".xml")])


def check_model(model: mujoco.MjModel) -> None:
    """Refuse, in one line, what noise recovery cannot handle (the rest is recovered exactly or
    verified: :meth:`MuJoCoNMDP.recover`)."""
    if model.opt.integrator not in _KNOWN_INTEGRATORS:
        raise UserError(f"problem.model: integrator #{int(model.opt.integrator)} is not supported "
                        f"(Euler, RK4, implicit, implicitfast)")
    for j in range(model.njnt):
        jt = mujoco.mjtJoint(model.jnt_type[j])
        if jt not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            raise UserError(f"problem.model: joint {_name(model, mujoco.mjtObj.mjOBJ_JOINT, j)} is "
                            f"{jt.name[6:].lower()}: only hinge and slide joints are supported")
    if model.nu == 0:
        raise UserError("problem.model: the model has no actuators")
    if model.nu > model.nv:
        raise UserError(f"problem.model: {model.nu} actuators > {model.nv} degrees of freedom: the noise "
                        f"cannot be recovered from the states")
    for a in range(model.nu):
        name = _name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
        if model.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE and model.actuator_actnum[a] > 0:
            raise UserError(f"problem.model: actuator {name} has activation dynamics (a state the "
                            f"trajectory does not show): not supported")
        delay = getattr(model, "actuator_delay", None)
        if delay is not None and delay[a] > 0:
            raise UserError(f"problem.model: actuator {name} delays its input by {float(delay[a]):g} s: the input that "
                            f"moves the state is an earlier one, kept in a history buffer the trajectory does not "
                            f"show, so the noise cannot be recovered (remove delay)")
        if model.actuator_plugin[a] >= 0:
            raise UserError(f"problem.model: actuator {name} is a plugin: not supported")
        if model.actuator_forcelimited[a]:
            lo, hi = model.actuator_forcerange[a]
            raise UserError(f"problem.model: actuator {name} clamps its force to forcerange [{lo:g}, {hi:g}]: "
                            f"a clamped input leaves no trace of the noise in the next state, so the noise "
                            f"cannot be recovered (remove forcelimited/forcerange; problem.actuator=tanh "
                            f"saturates smoothly instead)")
    limited = getattr(model, "jnt_actfrclimited", None)
    if limited is not None and limited.any():
        j = int(np.flatnonzero(limited)[0])
        raise UserError(f"problem.model: joint {_name(model, mujoco.mjtObj.mjOBJ_JOINT, j)} clamps the actuator "
                        f"force on it (actuatorfrcrange): a clamped input leaves no trace of the noise in the "
                        f"next state, so the noise cannot be recovered (remove actuatorfrclimited)")
    if model.na or model.nplugin:
        raise UserError("problem.model: activation or plugin states are not supported")
    if model.opt.enableflags & mujoco.mjtEnableBit.mjENBL_SLEEP:
        may_sleep = np.isin(model.tree_sleep_policy, [int(mujoco.mjtSleepPolicy.mjSLEEP_AUTO_ALLOWED),
                                                      int(mujoco.mjtSleepPolicy.mjSLEEP_ALLOWED),
                                                      int(mujoco.mjtSleepPolicy.mjSLEEP_INIT)])
        if may_sleep.any():
            tree = int(np.flatnonzero(may_sleep)[0])
            body = _name(model, mujoco.mjtObj.mjOBJ_BODY, int(np.flatnonzero(model.body_treeid == tree)[0]))
            raise UserError(f"problem.model: sleeping is enabled (<flag sleep=\"enable\"/>) and body {body} may "
                            f"fall asleep: a sleeping body is frozen (its actuators and the noise do not move it) "
                            f"and its sleep is a state the trajectory does not show, so the noise cannot be "
                            f"recovered; remove the sleep flag")
    if model.opt.noslip_iterations > 0:
        raise UserError("problem.model: noslip_iterations > 0: the no-slip post-processing makes the step "
                        "not invertible in the input; set it to 0")


def has_constraints(model: mujoco.MjModel) -> bool:
    """Can the constraint solver act (limits, equalities, friction loss, contacts)?"""
    return bool(model.jnt_limited.any() or model.neq or (model.ntendon and model.tendon_limited.any())
                or (model.dof_frictionloss > 0).any()
                or (model.ntendon and (model.tendon_frictionloss > 0).any())
                or (not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT and _can_collide(model)))


def inverse_dynamics_is_exact(model: mujoco.MjModel) -> bool:
    """The class in which u = B⁺ f (f from ``mj_inverse``) is exact by construction: an Euler or
    implicit integrator, motors on joints (fixed gain, no bias), no constraints."""
    return (model.opt.integrator in INVERTIBLE_INTEGRATORS and not has_constraints(model)
            and (model.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT).all()
            and (model.actuator_gaintype == mujoco.mjtGain.mjGAIN_FIXED).all()
            and (model.actuator_biastype == mujoco.mjtBias.mjBIAS_NONE).all())


def _apart(points: torch.Tensor, values: torch.Tensor, sep: torch.Tensor, k: int) -> torch.Tensor:
    """The k points (Z, m) of lowest value, each farther than sep (m,) from those chosen before it
    (in the max-norm of the ratio); repeats the best when fewer qualify. (k, m)"""
    chosen = []
    for i in values.argsort()[:16 * k].tolist():
        if all(((points[i] - points[j]).abs() / sep).amax() > 1 for j in chosen):
            chosen.append(i)
            if len(chosen) == k:
                break
    chosen += [chosen[0]] * (k - len(chosen))
    return points[chosen]


def diverged(what: str, speed: float, mujoco_said: str | None = None) -> SimulationError:
    """The one-line error for a diverged step (``what`` happened) from states with |qvel| ≤ speed;
    ``mujoco_said``: MuJoCo's own first warning, if it gave one."""
    said = f"; MuJoCo: {mujoco_said}" if mujoco_said else ""
    return SimulationError(f"problem.model: MuJoCo's integration diverged ({what}) from states with |qvel| up "
                           f"to {speed:.3g}: the noise or the policy drives the model to speeds its timestep "
                           f"cannot follow (try a smaller problem.dt or less noise: problem.sigma / problem.sigma0)"
                           f"{said}")


class MuJoCoWarnings:
    """Collect MuJoCo's warnings while our code steps, instead of letting it print them.

    MuJoCo prints every warning on its own line (one per diverging row of a batch: 65 lines before
    the one-line error for dm_control's cheetah as an LMDP at σ0 = 30) and appends it to
    MUJOCO_LOG.TXT in the working directory. Inside ``with MuJoCoWarnings() as w:`` they are kept
    in ``w.messages`` (the handler runs in MuJoCo's rollout threads too); the previous handler is
    restored on exit. A
    divergence names the first in its error (:func:`diverged`); :meth:`say_new` says any other
    kind of warning once per process."""

    _said: set[str] = set()

    def __enter__(self) -> "MuJoCoWarnings":
        self.messages: list[str] = []
        self._previous = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(self.messages.append)
        return self

    def __exit__(self, *exc) -> bool:
        mujoco.set_mju_user_warning(self._previous)
        return False

    @property
    def first(self) -> str | None:
        return self.messages[0].strip() if self.messages else None

    def say_new(self) -> None:
        from ..logger import say
        for msg in self.messages:
            kind = msg.split(" Time =")[0].strip()       # the same warning at another time is not news
            if kind not in MuJoCoWarnings._said:
                MuJoCoWarnings._said.add(kind)
                say(f"MuJoCo warning: {msg.strip()} (said once; later ones of this kind are not shown)")


def _name(model, obj, i) -> str:
    return mujoco.mj_id2name(model, obj, i) or f"#{i}"


def _can_collide(model) -> bool:
    ct, ca = model.geom_contype, model.geom_conaffinity
    for i in range(model.ngeom):
        for j in range(i + 1, model.ngeom):
            if (ct[i] & ca[j]) or (ct[j] & ca[i]):
                if model.geom_bodyid[i] != model.geom_bodyid[j]:
                    return True
    return model.npair > 0


def load_function(spec: str, what: str = "problem.cost") -> Callable:
    """``FILE.py:function`` or ``package.module:function`` -> the callable, or a one-line error."""
    if not isinstance(spec, str) or ":" not in spec:
        raise UserError(f"{what}={spec!r}: expected FILE.py:function or package.module:function")
    where, fn = spec.rsplit(":", 1)
    try:
        if where.endswith(".py"):
            path = os.path.expanduser(where)
            if not os.path.isfile(path):
                raise UserError(f"{what}: no file {where}")
            name = "nmdp_user_cost_" + str(abs(hash(os.path.abspath(path))))
            spec_ = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(spec_)
            spec_.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
    except UserError:
        raise
    except Exception as e:
        raise UserError(f"{what}: cannot import {where}: {type(e).__name__}: {e}".splitlines()[0]) from None
    f = getattr(module, fn, None)
    if not callable(f):
        raise UserError(f"{what}: {where} has no function {fn!r}")
    return f


def check_user_function(what: str, fn: Callable, args: tuple, boolean: bool = False) -> torch.Tensor:
    """Call a user's function on start-state tensors of batch shape (2, 3): a one-line
    :class:`UserError` if it fails, returns another shape, non-finite values, or (``boolean``)
    not a bool tensor; else its output."""
    names = ("qpos", "qvel", "ctrl")[:len(args)]
    fn = getattr(fn, "__wrapped__", fn)        # the user's own function, not its mid-run guard
    versions = [a._version for a in args]
    try:
        out = fn(*args)
    except UserError:
        raise
    except Exception as e:
        raise UserError(f"{what}: calling it on ({', '.join(names)}) of shape (2, 3, ·) failed: "
                        f"{type(e).__name__}: {e}".splitlines()[0]) from None
    changed = [n for n, a, v in zip(names, args, versions) if a._version != v]
    if changed:   # the states it is given are the trajectory's own: writing them corrupts the run
        raise UserError(f"{what}: modifies its input {', '.join(changed)} in place; compute on a copy "
                        f"(e.g. q = qpos.clone())")
    _check_output(what, out, (2, 3), boolean)
    if not boolean:
        _check_finite(what, out, args, "at the start state")
    return out


def _check_output(what: str, out, batch: tuple, boolean: bool) -> None:
    """One line if a user function's output is not a tensor of its inputs' batch shape, or not
    of the kind asked for (a bool tensor for a predicate, real numbers otherwise)."""
    if not isinstance(out, torch.Tensor) or tuple(out.shape) != batch:
        got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise UserError(f"{what}: must return a tensor of the batch shape {batch} of its inputs, got {got}")
    if boolean and out.dtype is not torch.bool:
        raise UserError(f"{what}: must return a bool tensor, got {out.dtype}")
    if not boolean and (out.is_complex() or out.dtype is torch.bool):
        raise UserError(f"{what}: must return real numbers, got {out.dtype}")


def _check_finite(what: str, out: torch.Tensor, args: tuple, when: str) -> None:
    """One line naming the first state at which a user function returned NaN or ±inf."""
    bad = ~torch.isfinite(out.detach())
    try:
        found = bool(bad.any())
    except RuntimeError:        # under torch.func.vmap (trajopt's Hessians): no data-dependent check
        return
    if found:
        i = tuple(int(j) for j in bad.nonzero()[0])
        at = ", ".join(f"{n}={[round(float(v), 6) for v in a[i]]}" for n, a in zip(("qpos", "qvel", "ctrl"), args))
        raise UserError(f"{what} returned {float(out.detach()[i])} {when} at {at}: it must be finite")


def guard_user_function(fn: Optional[Callable], what: str, boolean: bool = False) -> Optional[Callable]:
    """``fn`` wrapped so that what it does wrong mid-run is one line, not a traceback: an
    exception it raises, an output that is not a tensor of its inputs' batch shape, a complex
    (or, for ``boolean``, non-bool) dtype, a NaN or infinite value (named with the state it came
    from). Integer outputs become float64; autograd passes through (trajectory optimisation
    differentiates the cost)."""
    if fn is None:
        return None

    def guarded(*args):
        try:
            out = fn(*args)
        except UserError:
            raise
        except Exception as e:
            shape = tuple(args[0].shape[:-1])
            raise UserError(f"{what} failed during the run on a batch of shape {shape}: "
                            f"{type(e).__name__}: {e}".splitlines()[0]) from None
        _check_output(what, out, tuple(args[0].shape[:-1]), boolean)
        if not boolean:         # named here, not later as a NaN loss or objective
            _check_finite(what, out, args, "during the run")
        return out if boolean or out.dtype is D else out.to(D)

    guarded.__wrapped__ = fn
    return guarded


# ---------------------------------------------------------------------- trajectories
@dataclass
class MJTrajectory:
    """k rollouts of T steps of a MuJoCo NMDP. float64 CPU tensors."""
    qpos: torch.Tensor                     # (k, T+1, nq)
    qvel: torch.Tensor                     # (k, T+1, nv)
    command: torch.Tensor                  # (k, T, m) the deterministic command u_c = f_θ(x_t, t)
    applied: torch.Tensor                  # (k, T, m) the input MuJoCo applied
    noise: torch.Tensor                    # (k, T, m) actuator noise ε drawn by the system
    action_noise: Optional[torch.Tensor] = None  # (k, T, m) a stochastic policy's own noise

    @property
    def state(self) -> torch.Tensor:
        """(k, T+1, n) = (qpos, qvel)."""
        return torch.cat([self.qpos, self.qvel], -1)

    @property
    def k(self) -> int:
        return self.qpos.shape[0]

    @property
    def horizon(self) -> int:
        return self.qpos.shape[1] - 1

    @property
    def action(self) -> torch.Tensor:
        return self.command if self.action_noise is None else self.command + self.action_noise


def _per_actuator(x, m: int, what: str) -> np.ndarray:
    v = np.atleast_1d(np.asarray(list(x) if isinstance(x, Sequence) or hasattr(x, "__iter__") else x,
                                 dtype=np.float64))
    if v.size == 1:
        v = np.full(m, float(v[0]))
    if v.shape != (m,):
        raise ConfigError(f"{what}: one value or one per actuator ({m}), got {v.size}")
    return v


class MuJoCoNMDP:
    """A MuJoCo model + noise model + cost: rollouts with the policy in the loop, noise recovery,
    log-densities and costs. Everything the finite-horizon trainers and the EnvBase need."""

    def __init__(self, model: mujoco.MjModel, cost: Callable, *, horizon: int, sigma=0.5,
                 terminal_cost: Optional[Callable] = None, init_qpos=None, init_qvel=None,
                 actuator: str = "linear", u_max=None, command_bound=None, dt: Optional[float] = None,
                 nthread: int = 0, name: str = "mujoco", model_name: str = "model", cost_name: str = ""):
        check_model(model)
        if horizon < 1:
            raise ConfigError(f"problem.horizon must be >= 1, got {horizon}")
        if dt is not None:
            if not dt > 0:
                raise ConfigError(f"problem.dt must be positive, got {dt}")
            model.opt.timestep = float(dt)
        # the command is bounded by the policy, the noise is never clipped
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL
        model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_INVDISCRETE
        if has_constraints(model):
            # the recovery inverts the step: the constraint solver runs to convergence
            model.opt.tolerance = min(float(model.opt.tolerance), 1e-12)
            model.opt.iterations = max(int(model.opt.iterations), 100)
        self.exact_inverse = inverse_dynamics_is_exact(model)
        self.model, self.name, self.model_name, self.cost_name = model, name, model_name, cost_name
        self.nq, self.nv, self.m = model.nq, model.nv, model.nu
        self.n = self.nq + self.nv
        self.dt, self.horizon = float(model.opt.timestep), int(horizon)
        self.sigma = _per_actuator(sigma, self.m, "problem.sigma")
        if (self.sigma < 0).any():
            raise ConfigError(f"problem.sigma must be >= 0, got {self.sigma.tolist()}")
        if actuator not in ("linear", "tanh"):
            raise ConfigError(f"problem.actuator={actuator!r} (linear, tanh)")
        self.actuator = actuator
        # the command's bounds: problem.u_max / command_bound, else ctrlrange, else none
        lo = np.where(model.actuator_ctrllimited.astype(bool), model.actuator_ctrlrange[:, 0], -np.inf)
        hi = np.where(model.actuator_ctrllimited.astype(bool), model.actuator_ctrlrange[:, 1], np.inf)
        if command_bound is not None:
            b = _per_actuator(command_bound, self.m, "problem.u_max")
            lo, hi = -b, b
        if (hi <= lo).any():
            raise ConfigError("problem.model: an actuator's ctrlrange is empty")
        self.ctrl_low, self.ctrl_high = torch.tensor(lo, dtype=D), torch.tensor(hi, dtype=D)
        if actuator == "tanh":
            um = (np.maximum(np.abs(lo), np.abs(hi)) if u_max is None
                  else _per_actuator(u_max, self.m, "problem.u_max"))
            if not np.isfinite(um).all() or not (um > 0).all():
                raise ConfigError("problem.actuator=tanh needs a finite u_max > 0 per actuator "
                                  "(problem.u_max or the model's ctrlrange)")
            self.u_max = torch.tensor(um, dtype=D)
        else:
            self.u_max = None
        self.init_qpos = self._init(init_qpos, model.qpos0, self.nq, "problem.init_qpos")
        self.init_qvel = self._init(init_qvel, np.zeros(self.nv), self.nv, "problem.init_qvel")
        self.cost_fn = guard_user_function(cost, "problem.cost")
        self.terminal_fn = guard_user_function(terminal_cost, "problem.terminal_cost")
        self.hinge = self._hinge_mask()
        self.periodic = self._periodic_mask()          # the angles an LMDP may wrap into (−π, π]
        # the simulator
        self.nthread = int(nthread)
        self._pool = mujoco.rollout.Rollout(nthread=self.nthread)
        self._data = [mujoco.MjData(model) for _ in range(max(1, self.nthread))]
        # inverse dynamics (the first guess under RK4, which has no discrete inverse: an Euler copy)
        self._inv_model = model
        if model.opt.integrator not in INVERTIBLE_INTEGRATORS:
            self._inv_model = copy.copy(model)
            self._inv_model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
        self._inv = mujoco.MjData(self._inv_model)
        # joints with actuatorgravcomp: MuJoCo adds their gravity compensation to qfrc_actuator, so
        # inverse dynamics sees it in the actuators' force; 1.0 on their dofs (None: no such joint)
        act_gc = model.jnt_actgravcomp[model.dof_jntid].astype(np.float64) if model.nv else np.zeros(0)
        self._actuator_gravcomp = act_gc if (act_gc.any() and model.ngravcomp) else None
        self.nstate = mujoco.mj_stateSize(model, _FULL)
        self._template = np.empty(self.nstate)        # the default full state (mocap poses, …)
        mujoco.mj_getState(model, mujoco.MjData(model), self._template, _FULL)
        self.iq, self.iv = 1, 1 + self.nq                  # FULLPHYSICS: [time, qpos, qvel, ...]
        self._models: dict[int, list] = {}
        self.B = self._input_matrix()                      # (nv, m): generalised force = B u
        self.B_pinv = torch.linalg.pinv(self.B)
        self._check_cost()

    # ------------------------------------------------------------------ set-up
    @staticmethod
    def _init(x, default, size, what) -> torch.Tensor:
        v = np.asarray(default if x is None else list(x), dtype=np.float64).reshape(-1)
        if v.shape != (size,):
            raise ConfigError(f"{what}: expected {size} values, got {v.size}")
        if not np.isfinite(v).all():
            raise ConfigError(f"{what}={v.tolist()}: every entry must be finite")
        return torch.tensor(v, dtype=D)

    def _hinge_mask(self) -> torch.Tensor:
        """qpos entries that are hinge angles (cos/sin in observations)."""
        mask = torch.zeros(self.nq, dtype=torch.bool)
        for j in range(self.model.njnt):
            if self.model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                mask[self.model.jnt_qposadr[j]] = True
        return mask

    def _periodic_mask(self) -> torch.Tensor:
        """qpos entries whose dynamics are 2π-periodic, so that wrapping them changes nothing: hinge
        angles with no range limit, no spring, in no joint equality or tendon, and driven by no
        actuator whose force depends on its length (a position servo)."""
        model = self.model
        coupled = set()
        for e in range(model.neq):
            if model.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT:
                coupled |= {int(model.eq_obj1id[e]), int(model.eq_obj2id[e])}
        for w in range(model.nwrap):
            if model.wrap_type[w] == mujoco.mjtWrap.mjWRAP_JOINT:
                coupled.add(int(model.wrap_objid[w]))
        on_joint = (int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT))  # the same for a hinge
        for a in range(model.nu):
            if int(model.actuator_trntype[a]) in on_joint and (
                    model.actuator_biasprm[a, 1] != 0 or model.actuator_gainprm[a, 1] != 0):
                coupled.add(int(model.actuator_trnid[a, 0]))
        mask = torch.zeros(self.nq, dtype=torch.bool)
        for j in range(model.njnt):
            if (model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and not model.jnt_limited[j]
                    and model.jnt_stiffness[j] == 0 and j not in coupled):
                mask[model.jnt_qposadr[j]] = True
        return mask

    def _input_matrix(self) -> torch.Tensor:
        """B (nv, m): qfrc_actuator = B ctrl + bias at qpos0 (constant for motors on joints; the first
        guess of the verified recovery otherwise)."""
        d = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, d)
        bias = d.qfrc_actuator.copy()
        B = np.zeros((self.nv, self.m))
        for a in range(self.m):
            d.ctrl[:] = 0
            d.ctrl[a] = 1.0
            mujoco.mj_forward(self.model, d)
            B[:, a] = d.qfrc_actuator - bias
        if np.linalg.matrix_rank(B) < self.m:
            raise UserError(f"problem.model: {self._rank_deficiency(B)}: the noise cannot be recovered from "
                            "the states (each actuator must move the joints in its own direction)")
        return torch.tensor(B, dtype=D)

    def _why_no_force(self, a: int) -> str:
        model = self.model
        if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_ACTUATION:
            return 'the model disables actuation: <flag actuation="disable"/>'
        group = int(model.actuator_group[a])
        if 0 <= group < 31 and model.opt.disableactuator & (1 << group):
            return f"its group {group} is disabled by the option actuatorgroupdisable"
        if model.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_AFFINE and model.actuator_gainprm[a, 0] == 0:
            return "its gain is zero at rest: gainprm[0] = 0, e.g. a damper"
        return "zero gear or moment arm"

    def _rank_deficiency(self, B: np.ndarray) -> str:
        """Which actuators make B (nv, m) rank-deficient, in words."""
        name = lambda a: _name(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, a)   # noqa: E731
        scale = max(float(np.abs(B).max()), 1e-300)
        for a in range(self.m):
            if np.abs(B[:, a]).max() <= 1e-12 * scale:
                return f"actuator {name(a)} exerts no force at qpos0 ({self._why_no_force(a)})"
        for a in range(1, self.m):
            if np.linalg.matrix_rank(B[:, :a + 1]) <= a:
                others = [name(b) for b in range(a)
                          if np.linalg.matrix_rank(B[:, [b, a]]) < 2] or [name(b) for b in range(a)]
                return f"actuator {name(a)} drives the same direction as {', '.join(others)}"
        return "the actuators' directions are linearly dependent"   # pragma: no cover (rank says so)

    def _check_cost(self) -> None:
        """Call the cost on a (2, 3) batch of start states; one line if it fails or misbehaves."""
        q = self.init_qpos.expand(2, 3, self.nq).clone()
        v = self.init_qvel.expand(2, 3, self.nv).clone()
        u = torch.zeros(2, 3, self.m, dtype=D)
        for what, fn, args in (("problem.cost", self.cost_fn, (q, v, u)),
                               ("problem.terminal_cost", self.terminal_fn, (q, v))):
            if fn is not None:
                check_user_function(what, fn, args)

    def settings(self) -> dict:
        """What the optimum depends on (a reference is matched on this)."""
        return {"model": self.model_name, "cost": self.cost_name, "dt": self.dt, "horizon": self.horizon,
                "actuator": self.actuator, "init_qpos": self.init_qpos.tolist(),
                "init_qvel": self.init_qvel.tolist(),
                "ctrl_low": self.ctrl_low.tolist(), "ctrl_high": self.ctrl_high.tolist(),
                "u_max": None if self.u_max is None else self.u_max.tolist()}

    # ------------------------------------------------------------------ observations
    def observation(self, state: torch.Tensor, vel_scale: float = 8.0) -> torch.Tensor:
        """(..., n) -> (..., d): hinge angles as (cos, sin), slides raw, velocities / vel_scale."""
        q, v = state[..., :self.nq], state[..., self.nq:]
        parts = []
        for i in range(self.nq):
            if self.hinge[i]:
                parts += [torch.cos(q[..., i]), torch.sin(q[..., i])]
            else:
                parts.append(q[..., i])
        parts += [v[..., i] / vel_scale for i in range(self.nv)]
        return torch.stack(parts, -1)

    @property
    def observation_size(self) -> int:
        return int(self.nq + self.hinge.sum() + self.nv)

    # ------------------------------------------------------------------ noise and actuators
    @property
    def noise_std(self) -> torch.Tensor:
        """(m,) standard deviation of ε: σ/√dt."""
        return torch.tensor(self.sigma / math.sqrt(self.dt), dtype=D)

    def sample_noise(self, generator: torch.Generator, k: int, std=None) -> torch.Tensor:
        """(k, T, m) Gaussian noise, drawn time-major ((T, k, m), one block of k per step) as the
        EnvBase does at reset; for m = 1 the same numbers as the pendulum's (T, k) draw."""
        std = self.noise_std if std is None else torch.as_tensor(std, dtype=D).expand(self.m)
        return (torch.randn((self.horizon, k, self.m), generator=generator, dtype=D) * std).transpose(0, 1).contiguous()

    def apply(self, pre: torch.Tensor) -> torch.Tensor:
        """command + ε -> the input MuJoCo applies (identity, or u_max tanh(·/u_max))."""
        return pre if self.u_max is None else self.u_max * torch.tanh(pre / self.u_max)

    def unapply(self, applied: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`apply`: applied input -> command + ε."""
        return applied if self.u_max is None else self.u_max * torch.atanh(applied / self.u_max)

    def _command_box(self):
        """(bounded, centre, half-width) of the command bounds per actuator (centre 0, half-width
        1 where unbounded)."""
        lo, hi = self.ctrl_low, self.ctrl_high
        bounded = torch.isfinite(lo) & torch.isfinite(hi)
        return (bounded, torch.where(bounded, (lo + hi) / 2, torch.zeros_like(lo)),
                torch.where(bounded, (hi - lo) / 2, torch.ones_like(lo)))

    def squash(self, raw: torch.Tensor) -> torch.Tensor:
        """Map a policy's raw output (..., m) into the command bounds: c + h tanh((raw)/h) (identity
        where unbounded); c = 0, h = u_max for symmetric bounds (the pendulum's u_max tanh(raw/u_max))."""
        bounded, c, h = self._command_box()
        return torch.where(bounded, c + h * torch.tanh(raw / h), raw)

    def squash_slope(self, raw: torch.Tensor) -> torch.Tensor:
        """∂squash/∂raw (..., m): 1 − tanh²(raw/h) in [0, 1] (1 where unbounded); where it underflows
        to 0 (|raw| ≳ 19 h) the command no longer depends on θ."""
        bounded, _, h = self._command_box()
        return torch.where(bounded, 1 - torch.tanh(raw / h) ** 2, torch.ones_like(raw))

    # ------------------------------------------------------------------ stepping
    def models(self, n: int) -> list:
        if n not in self._models:
            self._models[n] = [self.model] * n
        return self._models[n]

    def new_state(self, k: int, qpos=None, qvel=None) -> np.ndarray:
        s = np.tile(self._template, (k, 1))
        s[:, self.iq:self.iv] = (self.init_qpos if qpos is None else torch.as_tensor(qpos, dtype=D)).numpy()
        s[:, self.iv:self.iv + self.nv] = (self.init_qvel if qvel is None else torch.as_tensor(qvel, dtype=D)).numpy()
        return s

    def step_inplace(self, state: np.ndarray, ctrl: np.ndarray, out: np.ndarray) -> None:
        """``state`` (k, nstate), ``ctrl`` (k, 1, m) → ``out`` (k, 1, nstate), one batched mj_step."""
        k = state.shape[0]
        bad = mujoco.mjtWarning.mjWARN_BADQACC
        for d in self._data:
            d.warning[bad].number = 0
        with MuJoCoWarnings() as said:
            self._pool.rollout(self.models(k), self._data, state, ctrl, skip_checks=True, nstep=1,
                               control_spec=_CTRL, initial_warmstart=None, state=out,
                               sensordata=np.empty((k, 1, self.model.nsensordata)), chunk_size=None)
        unstable = [m for m in said.messages if "Nan, Inf or huge value" in m]
        if unstable or any(d.warning[bad].number for d in self._data) or self._was_reset(state, ctrl, out):
            # MuJoCo resets a diverged state to qpos0 (or zeroes a huge input) and only warns: a
            # wrong transition, never silent
            autoreset = not self.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_AUTORESET
            what = ("it zeroed an input beyond 1e10 or not finite" if unstable and " CTRL " in unstable[0]
                    else "it reset a state to qpos0" if autoreset
                    else "a state became huge or not finite; the model disables MuJoCo's autoreset")
            raise diverged(what, float(np.abs(state[:, self.iv:self.iv + self.nv]).max()),
                           unstable[0].strip() if unstable else said.first)
        said.say_new()

    def _was_reset(self, state: np.ndarray, ctrl: np.ndarray, out: np.ndarray) -> bool:
        """Rows whose successor is exactly one step from MuJoCo's reset state (qpos0, at rest, no
        command) although they did not start there: the rollout's warning counters do not always
        survive to be read above (measured: an acrobot state at |qvel| = 1e11 came back at rest,
        with the counter at 0), so the reset is recognised by its result."""
        if not hasattr(self, "_reset_next"):
            d = mujoco.MjData(self.model)
            rest = np.concatenate([d.qpos, d.qvel])
            mujoco.mj_step(self.model, d)
            self._reset_rest, self._reset_next = rest, np.concatenate([d.qpos, d.qvel])
        hit = (out[:, 0, self.iq:self.iv + self.nv] == self._reset_next).all(1)
        if not hit.any():
            return False
        at_rest = (state[:, self.iq:self.iv + self.nv] == self._reset_rest).all(1) & (ctrl[:, 0] == 0).all(1)
        return bool((hit & ~at_rest).any())

    def step(self, qpos: torch.Tensor, qvel: torch.Tensor, applied: torch.Tensor):
        """One MuJoCo step of a batch (k, ·) under applied inputs (k, m) -> (qpos', qvel')."""
        k = qpos.shape[0]
        state = self.new_state(k, qpos, qvel)
        out = np.empty((k, 1, self.nstate))
        self.step_inplace(state, np.ascontiguousarray(applied.detach().to(D).reshape(k, 1, self.m).numpy()), out)
        return (torch.from_numpy(out[:, 0, self.iq:self.iv].copy()),
                torch.from_numpy(out[:, 0, self.iv:self.iv + self.nv].copy()))

    def open_loop(self, applied: torch.Tensor, qpos0=None, qvel0=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Open-loop rollouts of applied inputs (k, T, m) in one ``mujoco.rollout`` call:
        qpos (k, T+1, nq), qvel (k, T+1, nv)."""
        u = torch.as_tensor(applied, dtype=D)
        k, T, _ = u.shape
        state = self.new_state(k, qpos0, qvel0)
        out = np.empty((k, T, self.nstate))
        with MuJoCoWarnings() as said:
            self._pool.rollout(self.models(k), self._data, state, np.ascontiguousarray(u.numpy()),
                               skip_checks=True, nstep=T, control_spec=_CTRL, initial_warmstart=None,
                               state=out, sensordata=np.empty((k, T, self.model.nsensordata)), chunk_size=None)
        said.say_new()
        s = torch.cat([torch.from_numpy(state).unsqueeze(1), torch.from_numpy(out)], 1)
        return s[..., self.iq:self.iv].contiguous(), s[..., self.iv:self.iv + self.nv].contiguous()

    def rollout(self, command_fn: StateCommandFn, noise: Optional[torch.Tensor] = None, *,
                k: Optional[int] = None, action_noise: Optional[torch.Tensor] = None) -> MJTrajectory:
        """k closed-loop rollouts stepping together: per time step one torch call of the policy
        on the (k, n) states and one batched MuJoCo step. ``noise`` (k, T, m) (None: noiseless,
        give ``k``); ``action_noise`` (k, T, m) is added to the command too (REINFORCE)."""
        if noise is None:
            noise = torch.zeros(k or 1, self.horizon, self.m, dtype=D)
        k, T, m = noise.shape
        if T != self.horizon or m != self.m:
            raise ValueError(f"noise has shape {tuple(noise.shape)}, expected (k, {self.horizon}, {self.m})")
        extra = noise if action_noise is None else noise + action_noise
        extra_tm = extra.transpose(0, 1).contiguous()                      # (T, k, m)
        bufs = [self.new_state(k).reshape(k, 1, self.nstate), np.zeros((k, 1, self.nstate))]
        views = [torch.from_numpy(b[:, 0, self.iq:self.iv + self.nv]) for b in bufs]
        ctrl = np.empty((k, 1, m))
        ctrl_t = torch.from_numpy(ctrl.reshape(k, m))
        states = torch.empty(T + 1, k, self.n, dtype=D)
        command = torch.empty(T, k, m, dtype=D)
        states[0] = views[0]
        with torch.no_grad():
            for t in range(T):
                u_c = command_fn(views[t % 2], t)
                command[t] = u_c
                ctrl_t.copy_(self.apply(u_c + extra_tm[t]))
                self.step_inplace(bufs[t % 2].reshape(k, self.nstate), ctrl, bufs[1 - t % 2])
                states[t + 1] = views[1 - t % 2]
        states = states.transpose(0, 1).contiguous()
        command = command.transpose(0, 1).contiguous()
        return MJTrajectory(states[..., :self.nq].contiguous(), states[..., self.nq:].contiguous(),
                            command, self.apply(command + extra), noise, action_noise)

    # ------------------------------------------------------------------ inverse dynamics
    def generalized_forces(self, qpos: torch.Tensor, qvel: torch.Tensor) -> torch.Tensor:
        """f_t (k, T, nv): the generalised force that took v_t to v_{t+1} from q_t (MuJoCo's
        discrete-time inverse dynamics; what the actuators supplied)."""
        k, T1, _ = qpos.shape
        T = T1 - 1
        q = qpos[:, :T].reshape(-1, self.nq).numpy()
        v = qvel[:, :T].reshape(-1, self.nv).numpy()
        acc = ((qvel[:, 1:] - qvel[:, :T]) / self.dt).reshape(-1, self.nv).numpy()
        out = np.empty((q.shape[0], self.nv))
        d, model, inverse = self._inv, self._inv_model, mujoco.mj_inverse
        dq, dv, da, f, gc = d.qpos, d.qvel, d.qacc, d.qfrc_inverse, d.qfrc_gravcomp   # views, bound once
        act_gc = self._actuator_gravcomp
        for i in range(q.shape[0]):
            dq[:] = q[i]
            dv[:] = v[i]
            da[:] = acc[i]
            inverse(model, d)
            out[i] = f
            if act_gc is not None:    # gravity compensation the actuators carry is not B u
                out[i] -= gc * act_gc
        return torch.from_numpy(out).reshape(k, T, self.nv)

    def recover(self, traj_or_qpos, qvel: Optional[torch.Tensor] = None, residual: bool = False):
        """Applied inputs u_t (k, T, m) from a state trajectory alone.

        Where inverse dynamics is exact (:func:`inverse_dynamics_is_exact`) u = B⁺ f_t, and
        ``residual`` is ‖f − B u‖_∞ per transition (zero for a genuine transition). Otherwise u is
        verified by replay (:meth:`_replay_refine`) and ``residual`` is its relative miss; without
        ``residual`` a transition no input reproduces raises :class:`SimulationError`."""
        qpos = traj_or_qpos
        if isinstance(traj_or_qpos, MJTrajectory):
            qpos, qvel = traj_or_qpos.qpos, traj_or_qpos.qvel
        f = self.generalized_forces(qpos, qvel)
        u = f @ self.B_pinv.T
        if self.exact_inverse:
            return (u, (f - u @ self.B.T).abs().amax(-1)) if residual else u
        u, miss = self._replay_refine(qpos, qvel, u)
        if residual:
            return u, miss
        if not (miss <= RECOVERY_TOL).all():
            bad = ~(miss <= RECOVERY_TOL)
            # measured: transitions of an RK4 arm pressed into a floor, replayed exactly by their own
            # input, that the search did not find (15 of 960); not a property of the step
            why = ("the search missed them, or the step is not invertible in the input there (RK4 with contacts "
                   "or limits jumps in the input inside a step: the Euler or implicitfast integrator avoids that)"
                   if self.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and has_constraints(self.model)
                   else "the step is not invertible in the input there")
            raise SimulationError(
                f"problem.model: the noise cannot be recovered from the states: {int(bad.sum())} of "
                f"{miss.numel()} transitions are reproduced by no input found (worst relative miss "
                f"{float(miss[bad].nan_to_num(math.inf).max()):.2g} > {RECOVERY_TOL:g}); {why}")
        return u

    def _replay_refine(self, qpos: torch.Tensor, qvel: torch.Tensor, u0: torch.Tensor):
        """Refine a first guess u0 (k, T, m) of the inputs until one ``mj_step`` from x_t replays
        x_{t+1}: Gauss–Newton on the step map, u ← u − α J⁺ r, J = ∂x_{t+1}/∂u by forward
        differences (one batched step per actuator), α halved while the replay residual r does not
        shrink. Returns (u, miss (k, T)): miss is the larger of the input error estimate
        ‖J⁺ r‖/(1 + ‖u‖) and the part of the residual no input explains, ‖r − J J⁺ r‖/(1 + ‖x_{t+1}‖)
        (≈ 1e-13 for a genuine transition, whatever the integrator or constraints)."""
        k, T, m = u0.shape
        N = k * T
        q, v = qpos[:, :T].reshape(N, self.nq), qvel[:, :T].reshape(N, self.nv)
        x1 = torch.cat([qpos[:, 1:], qvel[:, 1:]], -1).reshape(N, self.n)
        scale = 1 + x1.abs().amax(-1)

        def replay(idx, u):
            q1, v1 = self.step(q[idx], v[idx], u)
            return torch.cat([q1, v1], -1) - x1[idx]

        def newton(idx, u, r):                          # J⁺ r and J at u (rows idx)
            J = torch.empty(len(idx), self.n, m, dtype=D)
            for j in range(m):
                du = torch.zeros_like(u)
                du[:, j] = 1e-7 * (1 + u[:, j].abs())
                J[:, :, j] = (replay(idx, u + du) - r) / du[:, j:j + 1]
            return (torch.linalg.pinv(J) @ r.unsqueeze(-1)).squeeze(-1), J

        every = torch.arange(N)
        u = u0.reshape(N, m).clone()
        r = replay(every, u)
        step, J = newton(every, u, r)
        u, r, step, J = self._gauss_newton(replay, newton, every, u, r, step, J)
        miss = self._miss(r, J, step, u, scale)
        far = (miss > RECOVERY_TOL).nonzero().squeeze(-1)
        if len(far):
            # A first guess outside the basin: where a constraint switches on inside an RK4 step
            # the residual jumps and has local minima that are no solution. A beam search over
            # the command range plus 8 noise s.d., centred on the guess and on the range's middle,
            # zooms in 4 rounds (each 1/8 as wide) keeping the 8 best inputs that lie apart (one
            # per basin); Gauss–Newton from each of them finishes.
            bounded, mid, half = self._command_box()
            half = torch.where(bounded, half, torch.zeros_like(half))
            if self.u_max is not None:                  # tanh: the applied input is within ±u_max
                mid, half = torch.zeros_like(mid), self.u_max.clone()
            first = u0.reshape(N, m)[far]
            F = len(far)
            beam = torch.stack([first, mid.expand(F, m)], 1)                  # (F, 2, m)
            width = (8 * self.noise_std + half + (first - mid).abs().amax(0) / 2).clamp(min=1.0)
            if m == 1:
                z = torch.linspace(-1, 1, 65, dtype=D)[:, None]
            else:
                z = torch.rand(256, m, generator=torch.Generator().manual_seed(0), dtype=D) * 2 - 1
            for _ in range(4):
                tries = (beam[:, :, None, :] + z[None, None] * width).reshape(F, -1, m)   # (F, B·Z, m)
                Z = tries.shape[1]
                norms = replay(far.repeat_interleave(Z), tries.reshape(F * Z, m)).norm(dim=-1).reshape(F, Z)
                beam = torch.stack([_apart(tries[f], norms[f], width / 16, 8) for f in range(F)])
                width = width / 8
            B = beam.shape[1]
            rows = far.repeat_interleave(B)
            start = beam.reshape(F * B, m)
            r_f = replay(rows, start)
            s_f, J_f = newton(rows, start, r_f)
            u_f, r_f, s_f, J_f = self._gauss_newton(replay, newton, rows, start, r_f, s_f, J_f)
            miss_f = self._miss(r_f, J_f, s_f, u_f, scale[rows]).reshape(F, B)
            pick = torch.arange(F) * B + miss_f.argmin(-1)
            better = miss_f.amin(-1) < miss[far]
            far, pick = far[better], pick[better]
            u[far], r[far], step[far], J[far] = u_f[pick], r_f[pick], s_f[pick], J_f[pick]
            miss = self._miss(r, J, step, u, scale)
        return u.reshape(k, T, m), miss.reshape(k, T)

    @staticmethod
    def _miss(r, J, step, u, scale):
        unexplained = (r - (J @ step.unsqueeze(-1)).squeeze(-1)).abs().amax(-1) / scale
        return torch.maximum(step.abs().amax(-1) / (1 + u.abs().amax(-1)), unexplained)

    @staticmethod
    def _gauss_newton(replay, newton, rows, u, r, step, J):
        """Damped Gauss–Newton iterations on the given rows (indices into the transitions) until the
        step is at rounding or stops reducing the replay residual. u, r, step, J: the rows' values."""
        small = lambda st, uu: st.abs().amax(-1) <= 1e-12 * (1 + uu.abs().amax(-1))
        todo = ~small(step, u)
        for _ in range(RECOVERY_ITERATIONS):
            if not todo.any():
                break
            idx = todo.nonzero().squeeze(-1)
            norm = r[idx].norm(dim=-1)
            moved = torch.zeros(len(idx), dtype=torch.bool)
            for h in range(4):                          # backtracking: full step, then halves
                pend = (~moved).nonzero().squeeze(-1)
                i = idx[pend]
                u_try = u[i] - step[i] / 2 ** h
                r_try = replay(rows[i], u_try)
                ok = r_try.norm(dim=-1) < norm[pend]
                u[i[ok]], r[i[ok]] = u_try[ok], r_try[ok]
                moved[pend[ok]] = True
                if moved.all():
                    break
            todo[idx[~moved]] = False                   # no progress: at the solver's noise floor
            idx = idx[moved]
            if len(idx):
                step[idx], J[idx] = newton(rows[idx], u[idx], r[idx])
                todo[idx] = ~small(step[idx], u[idx])
        return u, r, step, J

    def recover_noise(self, traj: MJTrajectory) -> torch.Tensor:
        """ε_t (k, T, m) = unapply(u_t) − u_c(x_t, t), u_t recovered from the states."""
        return self.unapply(self.recover(traj)) - traj.command

    # ------------------------------------------------------------------ densities and costs
    def log_prob(self, command: torch.Tensor, applied: torch.Tensor) -> torch.Tensor:
        """log Π_θ(x_{t+1}|x_t, t) up to the θ-independent Jacobian term: Σ_i log N(ε_i; 0, σ_i²/dt),
        ε = unapply(u) − u_c. ``command`` (k, T, m) carries θ; ``applied`` (k, T, m) is data. (k, T)."""
        var = self.noise_std ** 2
        eps = self.unapply(applied) - command
        return (-0.5 * eps ** 2 / var - 0.5 * torch.log(2 * math.pi * var)).sum(-1)

    def step_costs(self, qpos: torch.Tensor, qvel: torch.Tensor, applied: torch.Tensor) -> torch.Tensor:
        """ℓ_t = dt·cost(q_t, v_t, u_t), t < T: (k, T)."""
        T = applied.shape[1]
        return self.dt * self.cost_fn(qpos[:, :T], qvel[:, :T], applied)

    def final_costs(self, qpos: torch.Tensor, qvel: torch.Tensor) -> Optional[torch.Tensor]:
        """terminal_cost(q_T, v_T) (k,), or None."""
        return None if self.terminal_fn is None else self.terminal_fn(qpos[:, -1], qvel[:, -1])

    def trajectory_costs(self, traj: MJTrajectory, applied: Optional[torch.Tensor] = None):
        """(step costs (k, T), final costs (k,) or None), the applied inputs recovered from the states
        unless given."""
        u = self.recover(traj) if applied is None else applied
        return self.step_costs(traj.qpos, traj.qvel, u), self.final_costs(traj.qpos, traj.qvel)

    def cost(self, traj: MJTrajectory, recover: bool = False) -> torch.Tensor:
        """S(X) (k,). With ``recover`` the inputs are recovered from the states by inverse dynamics
        (what the estimators use); without, the rollout's recorded inputs, which equal the recovered
        ones to ~1e-13 (tests/test_mujoco_problem.py) at a fraction of the cost (line searches,
        noiseless figures of merit)."""
        step, final = self.trajectory_costs(traj, None if recover else traj.applied)
        return step.sum(1) + (0.0 if final is None else final)

    def noiseless_costs(self, command_fn: StateCommandFn, k: int = 1) -> torch.Tensor:
        return self.cost(self.rollout(command_fn, k=k))

    def open_loop_cost(self, commands: torch.Tensor) -> torch.Tensor:
        """S of noiseless open-loop command sequences (k, T, m), replayed through mj_step."""
        applied = self.apply(torch.as_tensor(commands, dtype=D))
        qpos, qvel = self.open_loop(applied)
        S = self.step_costs(qpos, qvel, applied).sum(1)
        final = self.final_costs(qpos, qvel)
        return S if final is None else S + final

    def close(self) -> None:
        self._pool.close()


# ---------------------------------------------------------------------- from a config
def build_mujoco_problem(cfg) -> MuJoCoNMDP:
    """The problem of a ``conf/problem`` node: ``problem=mujoco`` (and the shipped task configs built
    on it), or ``problem=pendulum``, which is the shipped pendulum model with its cost and settings."""
    from ..config import value
    if cfg.name == "pendulum":
        from .tasks import pendulum_swing_up
        if cfg.sigma < 0:
            raise ConfigError(f"problem.sigma must be >= 0, got {cfg.sigma}")
        if not cfg.u_max > 0:
            raise ConfigError(f"problem.u_max must be positive, got {cfg.u_max}")
        if cfg.control_cost < 0:
            raise ConfigError(f"problem.control_cost must be >= 0, got {cfg.control_cost}")
        return MuJoCoNMDP(load_mjcf("pendulum"), partial(pendulum_swing_up, control_cost=float(cfg.control_cost)),
                          horizon=int(cfg.horizon), sigma=float(cfg.sigma), init_qpos=[float(cfg.alpha0)],
                          init_qvel=[float(cfg.omega0)], command_bound=float(cfg.u_max), dt=float(cfg.dt),
                          actuator=str(value(cfg.actuator)),
                          nthread=int(cfg.nthread), name="pendulum", model_name="pendulum",
                          cost_name=f"pendulum_swing_up(control_cost={float(cfg.control_cost)})")
    cost = load_function(cfg.cost, "problem.cost")
    terminal = None if cfg.terminal_cost is None else load_function(cfg.terminal_cost, "problem.terminal_cost")
    model = load_mjcf(str(cfg.model))
    name = os.path.splitext(os.path.basename(str(cfg.model)))[0]
    actuator, u_max = str(value(cfg.actuator)), _opt_list(cfg.u_max)
    # u_max: the tanh actuator's saturation; with the linear actuator the command's bound |u_c| ≤ u_max
    # (in place of the ctrlrange), as on the pendulum (it was ignored there)
    linear = actuator == "linear"
    return MuJoCoNMDP(model, cost, horizon=int(cfg.horizon), sigma=_opt_list(cfg.sigma),
                      terminal_cost=terminal, init_qpos=_opt_list(cfg.init_qpos),
                      init_qvel=_opt_list(cfg.init_qvel), actuator=actuator,
                      u_max=None if linear else u_max, command_bound=u_max if linear else None,
                      dt=cfg.dt, nthread=int(cfg.nthread),
                      name=str(cfg.name), model_name=name,
                      cost_name=f"{cfg.cost}|{cfg.terminal_cost}" if cfg.terminal_cost else str(cfg.cost))


def _opt_list(x):
    if x is None:
        return None
    try:
        return [float(v) for v in x]
    except TypeError:
        return float(x)
