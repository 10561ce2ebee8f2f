"""The trainer template every algorithm family fills in (Stable-Baselines3 style).

A family subclasses :class:`Trainer`, builds its pieces in ``__init__`` and writes:

* ``train_step(iteration) -> dict``: one iteration of the algorithm, the part a reader
  wants to see, returning the scalars to log;
* ``final_metrics() -> dict``: what ``metrics.json`` reports beyond the common keys;
* ``state_dict()`` / ``load_state_dict()``: everything a resumed run needs;
* ``evaluate(cfg, out_dir) -> dict``: what ``evaluate.py`` reports and draws.

The template owns the loop: progress lines, TensorBoard, atomic checkpoints at an
interval and at the end, the NaN guard (stop with a clear message, keep the last good
checkpoint), early stopping, and ``metrics.json``. Randomness inside ``train_step`` must
come from ``seeding.generator(cfg.seed, stream, rank, iteration)``, so that a resumed run
repeats the uninterrupted one exactly.

Code that wants to watch or cut short a run (a benchmark recording a learning curve, a test
stopping at a condition) passes **callbacks** to ``fit(callbacks=[...])`` instead of
rebuilding the loop: a :class:`Callback` (``on_train_start``, ``on_step_end``,
``on_train_end``) or a plain function ``fn(trainer, iteration, metrics)`` used as its
``on_step_end``. ``on_step_end`` returning True stops training after that iteration (the
final checkpoint and ``metrics.json`` are still written). Under ``torchrun`` every rank runs
its callbacks; one that stops must decide the same on every rank (read pooled metrics, or
the iteration), or the ranks' collectives stop pairing up.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any, Callable, Sequence

import torch
from omegaconf import DictConfig, OmegaConf

from .. import distributed
from ..checkpoint import save_checkpoint, write_json
from ..errors import ConfigError, DeviceUnavailableError, NonFiniteError, StateMismatchError, UserError
from ..logger import RunLogger, say


class Callback:
    """Hooks into :meth:`Trainer.fit` (Stable-Baselines3 style); override the ones needed."""

    def on_train_start(self, trainer: "Trainer") -> None:
        """Before the first iteration of this ``fit`` (after a resume: the next one)."""

    def on_step_end(self, trainer: "Trainer", iteration: int, metrics: dict[str, float]) -> bool | None:
        """After iteration ``iteration`` (counted from 1; ``trainer.iteration`` equals it) has
        passed the NaN guard and been logged; ``metrics`` are its logged scalars (including
        ``samples`` and ``wall_time_s``). Return True to stop training here."""
        return None

    def on_train_end(self, trainer: "Trainer", metrics: dict[str, Any]) -> None:
        """After the final checkpoint, with what ``metrics.json`` holds (not on an exception)."""


class StepCallback(Callback):
    """A function ``fn(trainer, iteration, metrics) -> bool | None`` as an ``on_step_end``."""

    def __init__(self, fn: Callable[["Trainer", int, dict[str, float]], bool | None]):
        self.fn = fn

    def on_step_end(self, trainer, iteration, metrics):
        return self.fn(trainer, iteration, metrics)


def as_callbacks(callbacks: Sequence[Callback | Callable] | Callback | Callable | None) -> list[Callback]:
    if callbacks is None:
        return []
    if isinstance(callbacks, Callback) or callable(callbacks):
        callbacks = [callbacks]
    return [c if isinstance(c, Callback) else StepCallback(c) for c in callbacks]


class Trainer:
    #: problem names (cfg.problem.name) this family can train on
    problems: tuple[str, ...] = ()
    #: formulations (cfg.formulation.name) it implements
    formulations: tuple[str, ...] = ()
    #: scalars shown on the console progress line
    progress_keys: tuple[str, ...] = ()
    #: why this family runs on the CPU only (None: its networks and gradients run on ``device``)
    cpu_only: str | None = "it has no device code path"

    def __init__(self, cfg: DictConfig, run_dir: str):
        self.cfg = cfg
        self.run_dir = run_dir
        self.iteration = 0          # iterations completed
        self.samples = 0            # environment transitions used so far (this worker)
        self.wall_time_s = 0.0      # training time before this process (resume)
        self.overrides: list[str] = []
        self.resumed_from: str | None = None   # the checkpoint this run continues, if any
        self.restored = False       # a state was loaded (resume, evaluate): fit() does not start fresh
        self.started_fresh = False  # start_fresh() has run (train.py calls it before saying the run dir)
        self.rank, self.world_size = distributed.world()
        #: where parameters, critics and gradients live; simulation and sampling stay on the CPU
        self.device = check_device(str(cfg.get("device", "cpu")), cfg.algo.name, self.cpu_only,
                                   self.world_size)

    # ------------------------------------------------------------ to implement
    def train_step(self, iteration: int) -> dict[str, float]:
        raise NotImplementedError

    def final_metrics(self) -> dict[str, Any]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def load_state_dict(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    def evaluate(self, eval_cfg: DictConfig, out_dir: str) -> dict[str, Any]:
        raise NotImplementedError(f"{type(self).__name__} has no evaluate()")

    def start_fresh(self) -> None:
        """Called by fit() before the first iteration of a run that restored no state: settings that
        only a new run reads (``algo.init_policy``), so that a resumed or evaluated run never
        needs them (the file they name may be gone by then)."""

    def parameters(self) -> list[torch.Tensor]:
        """Parameters checked for NaN after every step."""
        return []

    def named_parameters(self) -> list[tuple[str, torch.Tensor]]:
        """Parameters with names, for the per-iteration data-parallel agreement check."""
        return [(f"parameter {i}", p) for i, p in enumerate(self.parameters())]

    def should_stop(self, scalars: dict[str, float]) -> bool:
        return False

    @property
    def total_iterations(self) -> int:
        return int(self.cfg.algo.iterations)

    #: the config key that sets total_iterations (named in errors)
    iterations_key = "algo.iterations"

    # ------------------------------------------------------------ the loop
    @property
    def checkpoint_path(self) -> str:
        return os.path.join(self.run_dir, "checkpoint.pt")

    def save(self) -> None:
        if self.rank != 0:
            return
        save_checkpoint(self.checkpoint_path, {
            "iteration": self.iteration, "samples": self.samples,
            "wall_time_s": self.wall_time_s + self._elapsed(),
            "config": OmegaConf.to_yaml(self.cfg, resolve=True), "overrides": list(self.overrides),
            "state": self.state_dict(), "torch_rng": torch.get_rng_state(),
        })

    def restore(self, ckpt: dict[str, Any]) -> None:
        try:
            self.load_state_dict(ckpt["state"])
        except (KeyError, RuntimeError, ValueError, TypeError, IndexError, AttributeError) as e:
            # a state written by another trainer or config, or edited: say so in one line
            detail = f"{type(e).__name__}: {load_error_line(e)}"
            raise StateMismatchError(f"the checkpoint's state does not fit the trainer built from its own config "
                                     f"({detail}); it is damaged or was edited", detail) from None
        self.restored = True
        self.iteration = int(ckpt["iteration"])
        self.samples = int(ckpt["samples"])
        self.wall_time_s = float(ckpt["wall_time_s"])
        torch.set_rng_state(ckpt["torch_rng"])

    def check_resumable(self, ckpt: dict[str, Any]) -> None:
        """A resumed run must ask for at least the iterations the checkpoint has done."""
        done = int(ckpt["iteration"])
        if self.total_iterations < done:
            raise ConfigError(f"{self.iterations_key} gives {self.total_iterations} iterations, but the "
                              f"checkpoint has done {done}: ask for more to continue the run")

    def _elapsed(self) -> float:
        return time.perf_counter() - self._t0 if hasattr(self, "_t0") else 0.0

    def fit(self, callbacks: Sequence[Callback | Callable] | Callback | Callable | None = None) -> dict[str, Any]:
        """Train to ``total_iterations`` (or an earlier stop); returns what ``metrics.json`` holds.
        ``callbacks``: see the module docstring."""
        callbacks = as_callbacks(callbacks)
        cfg = self.cfg
        total = self.total_iterations
        logger = RunLogger(self.run_dir, enabled=self.rank == 0, log_every=cfg.log_every,
                           progress=cfg.progress, keys=self.progress_keys, start_step=self.iteration,
                           total=total)
        if self.resumed_from:
            logger.continue_from(os.path.dirname(os.path.abspath(self.resumed_from)))
        self._t0 = time.perf_counter()
        if not self.restored and self.iteration == 0 and not self.started_fresh:
            self.start_fresh()
            self.started_fresh = True
        try:
            for c in callbacks:
                c.on_train_start(self)
            while self.iteration < total:
                it = self.iteration
                scalars = self.train_step(it)
                self._check_finite(it, scalars)
                self.iteration = it + 1
                # every rank must have taken the same step: stop at the first one that did not
                distributed.check_in_sync(self.named_parameters(), self.iteration)
                scalars = {**scalars, "samples": float(self.samples),
                           "wall_time_s": self.wall_time_s + self._elapsed()}
                logger.log(scalars, self.iteration, total)
                stop = self.should_stop(scalars)
                for c in callbacks:   # every callback sees every step, whoever asks to stop
                    stop = bool(c.on_step_end(self, self.iteration, scalars)) or stop
                if self.iteration % max(1, cfg.checkpoint_every) == 0 and not stop:
                    self.save()
                if stop:
                    break
            logger.close()      # the bar ends before a long final evaluation shows its own progress
            self.save()
            metrics = {**self.final_metrics(), "iterations": self.iteration,
                       "samples": self.samples * self.world_size,
                       "wall_time_s": self.wall_time_s + self._elapsed(), "workers": self.world_size}
            if self.rank == 0:
                write_json(os.path.join(self.run_dir, "metrics.json"), metrics)
            for c in callbacks:
                c.on_train_end(self, metrics)
            return metrics
        finally:
            logger.close()

    def _check_finite(self, it: int, scalars: dict[str, float]) -> None:
        bad = [k for k, v in scalars.items() if isinstance(v, float) and not math.isfinite(v)]
        bad += [f"parameter {i}" for i, p in enumerate(self.parameters()) if not torch.isfinite(p).all()]
        if bad:
            where = self.checkpoint_path if os.path.exists(self.checkpoint_path) else "none written yet"
            raise NonFiniteError(f"iteration {it + 1}: non-finite {', '.join(bad)}; stopped. "
                                 f"Last good checkpoint: {where}")


def relative_gap(J: float, J_star: float) -> float:
    """(J − J*)/|J*|, and 0 where J and J* agree to rounding: with J* = 6e-17 (an optimum of 0
    up to rounding) and J = 0 the plain ratio read −1, a 100 % gap below the optimum."""
    if abs(J - J_star) <= 1e-12 * max(1.0, abs(J), abs(J_star)):
        return 0.0
    return (J - J_star) / max(abs(J_star), 1e-300)


def check_device(device: str, algo: str, cpu_only: str | None = "it has no device code path",
                 world_size: int = 1) -> torch.device:
    """The torch device of ``device=...`` for a trainer family, or one line saying why not.

    ``cpu_only``: the family's reason to refuse anything but the CPU (None: it has a device
    path). ``device=cuda`` on a machine where torch sees no GPU is its own error
    (:class:`DeviceUnavailableError`, exit status 1): the config is fine, the machine is not."""
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ConfigError(f"device={device!r} is not a torch device (use device=cpu or device=cuda)") from None
    if dev.type == "cpu":
        return torch.device("cpu")
    if cpu_only is not None:
        raise ConfigError(f"device={device}: algo={algo} runs on the CPU only ({cpu_only}): use device=cpu")
    if dev.type != "cuda":
        raise ConfigError(f"device={device}: only device=cpu and device=cuda[:N] are supported")
    if not torch.cuda.is_available():
        raise DeviceUnavailableError(f"device={device}: no CUDA device visible to torch "
                                     f"(torch.cuda.is_available() is False; CUDA_VISIBLE_DEVICES="
                                     f"{os.environ.get('CUDA_VISIBLE_DEVICES', 'unset')}): use device=cpu")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise DeviceUnavailableError(f"device={device}: torch sees {torch.cuda.device_count()} CUDA "
                                     f"device(s) (cuda:0 to cuda:{torch.cuda.device_count() - 1})")
    if world_size > 1:
        raise ConfigError(f"device={device} under torchrun: the collectives are gloo on the CPU; "
                          f"run data-parallel training with device=cpu")
    return dev if dev.index is not None else torch.device("cuda", torch.cuda.current_device())


def report(trainer: Trainer, metrics: dict[str, Any]) -> None:
    """Tell the user where everything went."""
    if trainer.rank != 0:
        return
    d = trainer.run_dir
    # what is known: an LDS without an exact optimum reports its Riccati bound instead of None
    keys = [k for k in ("objective", "optimum", "relative_gap", "riccati_lower_bound", "gap_to_riccati",
                        "noiseless_cost", "cost_over_optimum")
            if metrics.get(k) is not None
            and not (k in ("riccati_lower_bound", "gap_to_riccati") and metrics.get("optimum") is not None)]
    summary = "  ".join(f"{k}={metrics[k]:.6g}" if isinstance(metrics[k], float) else f"{k}={metrics[k]}"
                        for k in keys)
    if "optimum" in metrics and metrics["optimum"] is None and "riccati_lower_bound" not in metrics:
        summary += "  (no exact optimum is known for this problem)"
    say(f"done: {summary}")
    say(f"tensorboard: tensorboard --logdir {os.path.join(d, 'tensorboard')}")
    say(f"checkpoint:  {trainer.checkpoint_path}")
    say(f"metrics:     {os.path.join(d, 'metrics.json')}")


def load_error_line(e: Exception) -> str:
    """The line of a ``load_state_dict`` error that says what is wrong (its first line only says
    'Error(s) in loading state_dict for …'): the size mismatch, else the first non-empty line."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return next((ln for ln in lines if "size mismatch" in ln or "Missing key" in ln or "Unexpected key" in ln),
                lines[0] if lines else type(e).__name__)
