"""Monitoring: TensorBoard scalars, progress on the console, the same lines in the run's log.

On a terminal, training shows a tqdm bar with ETA; otherwise (a file, a cluster job) it prints a
line every ``log_every`` iterations with elapsed time and ETA. Either way those lines also go
to the ``nmdp_torch`` logger, which Hydra writes to the run folder's ``train.log``.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from typing import Iterable, Iterator, TypeVar

log = logging.getLogger("nmdp_torch")
LINE_AT_LEAST_EVERY_S = 60.0
T = TypeVar("T")


def fmt(v: float) -> str:
    if isinstance(v, int) or (isinstance(v, float) and v.is_integer() and abs(v) < 1e7):
        return str(int(v))
    return f"{v:.4g}" if 1e-3 <= abs(v) < 1e5 else f"{v:.3e}"


def duration(s: float) -> str:
    """0.4 s, 12 s, 3 min 05 s, 1 h 02 min."""
    if not math.isfinite(s):
        return "?"
    if s < 10:
        return f"{s:.1f} s"
    s = int(round(s))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def say(message: str) -> None:
    """A line for the user: on stderr, and in the run's log file."""
    print(message, file=sys.stderr, flush=True)
    log.info(message)


def _is_terminal() -> bool:
    return sys.stderr.isatty() and os.environ.get("TERM") != "dumb"


def eta_text(done: int, start: int, total: int | None, elapsed: float) -> str:
    """'elapsed 12 s, ETA 40 s' from this process's rate (a resumed run counts from its start)."""
    text = f"elapsed {duration(elapsed)}"
    if total and done > start:
        text += f", ETA {duration(elapsed / (done - start) * (total - done))}"
    return text


class RunLogger:
    """Writes scalars to ``<run_dir>/tensorboard`` and shows progress every ``log_every`` steps."""

    def __init__(self, run_dir: str, *, enabled: bool = True, log_every: int = 10,
                 progress: bool = True, keys: tuple[str, ...] = (), start_step: int = 0,
                 total: int | None = None, bar: bool | None = None):
        self.dir = os.path.join(run_dir, "tensorboard")
        self.enabled = enabled
        self.log_every = max(1, int(log_every))
        self.progress = progress and enabled
        self.keys = keys
        self.start_step = int(start_step)
        self.total = total
        self._writer = None
        self._t0 = self._last_line = time.perf_counter()
        self._bar = None
        if self.progress and (bar if bar is not None else _is_terminal()):
            from tqdm import tqdm
            self._bar = tqdm(total=total, initial=self.start_step, unit="it", file=sys.stderr,
                             dynamic_ncols=True, leave=True)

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
            try:
                for event in EventFileLoader(os.path.join(old, name)).Load():
                    if event.HasField("summary") and 0 < event.step <= self.start_step:
                        self.writer.file_writer.add_event(event)
                        copied += 1
            except OSError as e:     # a damaged old run folder costs its curve, not the resumed run
                say(f"note: the old run's TensorBoard file {name} cannot be read ({e.strerror or e}); "
                    f"its scalars are not copied")
        return copied

    def log(self, scalars: dict[str, float], step: int, total: int | None = None) -> None:
        if not self.enabled:
            return
        total = total or self.total
        for k, v in scalars.items():
            if v is not None and not (isinstance(v, float) and math.isnan(v)):
                self.writer.add_scalar(k, float(v), step)
        if not self.progress:
            return
        shown = [k for k in self.keys if k in scalars] or list(scalars)[:5]
        body = "  ".join(f"{k}={fmt(scalars[k])}" for k in shown if scalars[k] is not None)
        if self._bar is not None:
            self._bar.set_postfix_str(body, refresh=False)
            self._bar.update(step - self._bar.n)
        now = time.perf_counter()
        # every log_every iterations, and at least once a minute when iterations are slow
        if (step % self.log_every == 0 or step == total or step == self.start_step + 1
                or now - self._last_line >= LINE_AT_LEAST_EVERY_S):
            self._last_line = now
            head = f"[{step}/{total}]" if total else f"[{step}]"
            line = f"{head} {eta_text(step, self.start_step, total, now - self._t0)}  {body}"
            if self._bar is None:
                say(line)
            else:
                log.info(line)          # the bar shows it on the terminal; the log keeps the line

    def text(self, tag: str, text: str) -> None:
        if self.enabled:
            self.writer.add_text(tag, text)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        if self._writer is not None:
            self._writer.flush()
            self._writer.close()
            self._writer = None


def progress(items: Iterable[T], total: int, desc: str, *, enabled: bool = True,
             every_s: float = 30.0) -> Iterator[T]:
    """``items`` with progress for long loops (evaluations, benchmarks): a tqdm bar on a
    terminal, otherwise a line with elapsed time and ETA at most every ``every_s`` seconds."""
    if not enabled:
        yield from items
        return
    if _is_terminal():
        from tqdm import tqdm
        yield from tqdm(items, total=total, desc=desc, file=sys.stderr, dynamic_ncols=True, leave=False)
        return
    t0 = last = time.perf_counter()
    for i, item in enumerate(items):
        yield item
        now = time.perf_counter()
        if now - last >= every_s and i + 1 < total:
            say(f"{desc}: {i + 1}/{total}, {eta_text(i + 1, 0, total, now - t0)}")
            last = now
    log.info(f"{desc}: done in {duration(time.perf_counter() - t0)}")
