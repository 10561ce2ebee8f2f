"""Monitoring: TensorBoard scalars plus a short progress line on the console."""

from __future__ import annotations

import math
import os
import sys
import time


def fmt(v: float) -> str:
    if isinstance(v, int) or (isinstance(v, float) and v.is_integer() and abs(v) < 1e7):
        return str(int(v))
    return f"{v:.4g}" if 1e-3 <= abs(v) < 1e5 else f"{v:.3e}"


class RunLogger:
    """Writes scalars to ``<run_dir>/tensorboard`` and prints progress every ``log_every`` steps."""

    def __init__(self, run_dir: str, *, enabled: bool = True, log_every: int = 10,
                 progress: bool = True, keys: tuple[str, ...] = (), start_step: int = 0):
        self.dir = os.path.join(run_dir, "tensorboard")
        self.enabled = enabled
        self.log_every = max(1, int(log_every))
        self.progress = progress and enabled
        self.keys = keys
        self.start_step = int(start_step)
        self._writer = None
        self._t0 = time.perf_counter()

    @property
    def writer(self):
        if self._writer is None and self.enabled:
            from torch.utils.tensorboard import SummaryWriter
            # a resumed run in the same folder: TensorBoard drops the old run's steps after the
            # checkpoint (a killed run logged past it), so the curve has no step twice
            self._writer = SummaryWriter(self.dir, purge_step=self.start_step + 1 if self.start_step else None)
        return self._writer

    def continue_from(self, old_run_dir: str) -> int:
        """Copy the scalars of ``old_run_dir``'s TensorBoard logs up to ``start_step`` into this
        run's, so a resumed run's folder holds the whole curve once. Returns events copied."""
        old = os.path.join(old_run_dir, "tensorboard")
        if not self.enabled or not os.path.isdir(old) or os.path.realpath(old) == os.path.realpath(self.dir):
            return 0     # same folder: purge_step already cuts the old curve at the checkpoint
        from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
        copied = 0
        for name in sorted(os.listdir(old)):
            if not name.startswith("events.out.tfevents."):
                continue
            for event in EventFileLoader(os.path.join(old, name)).Load():
                if event.HasField("summary") and 0 < event.step <= self.start_step:
                    self.writer.file_writer.add_event(event)
                    copied += 1
        return copied

    def log(self, scalars: dict[str, float], step: int, total: int | None = None) -> None:
        if not self.enabled:
            return
        for k, v in scalars.items():
            if v is not None and not (isinstance(v, float) and math.isnan(v)):
                self.writer.add_scalar(k, float(v), step)
        if self.progress and (step % self.log_every == 0 or step == total or step == 1):
            shown = [k for k in self.keys if k in scalars] or list(scalars)[:5]
            body = "  ".join(f"{k}={fmt(scalars[k])}" for k in shown if scalars[k] is not None)
            head = f"[{step}/{total}]" if total else f"[{step}]"
            print(f"{head} {body}", file=sys.stderr, flush=True)

    def text(self, tag: str, text: str) -> None:
        if self.enabled:
            self.writer.add_text(tag, text)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.flush()
            self._writer.close()
            self._writer = None
