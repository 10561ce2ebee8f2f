"""Data parallelism under ``torchrun``: each rank collects its own rollouts, gradients are averaged.

Single-process runs (the default) never touch ``torch.distributed``. Under ``torchrun`` the
trainer calls :func:`init` once; estimators produce per-rank gradients from that rank's
rollouts (seeded by rank, see :mod:`nmdp_torch.seeding`) and :func:`all_reduce_mean`
averages them, so every rank takes the same step.
"""

from __future__ import annotations

import atexit
import os

import torch
import torch.distributed as dist


def world() -> tuple[int, int]:
    """(rank, world_size) from the environment torchrun sets; (0, 1) otherwise."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def init() -> None:
    rank, size = world()
    if size > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
        # torn down before the interpreter is: left to the interpreter's own exit, gloo's threads
        # sometimes die in "terminate called without an active exception" (SIGABRT, seen once
        # in CI on the data-parallel test, whose ranks had all finished their work)
        atexit.register(_shutdown)


def _shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def exit_worker(status: int = 0) -> None:
    """End a torchrun worker whose work is done: wait for the other ranks, tear the group down,
    flush what was written, and leave without the interpreter's teardown. There, a native
    thread destroyed while still joinable had killed a rank with "terminate called without an
    active exception" (SIGABRT after a finished run, seen in CI on the data-parallel test even
    with the group destroyed at exit), so a run's status depended on teardown order, not on its work.
    Does nothing outside torchrun."""
    if world()[1] <= 1:
        return
    import logging
    import sys
    if active():
        dist.barrier()
        _shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    logging.shutdown()
    os._exit(status)


def is_main() -> bool:
    return world()[0] == 0


def all_reduce_mean(tensors: list[torch.Tensor]) -> None:
    """Average ``tensors`` in place across ranks (no-op when not distributed)."""
    if not (dist.is_available() and dist.is_initialized()):
        return
    size = dist.get_world_size()
    for t in tensors:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        t.div_(size)


def active() -> bool:
    return dist.is_available() and dist.is_initialized()


def all_reduce_max(tensors: list[torch.Tensor]) -> None:
    if active():
        for t in tensors:
            dist.all_reduce(t, op=dist.ReduceOp.MAX)


def all_reduce_mean_scalar(x: float) -> float:
    if not active():
        return x
    t = torch.tensor([x], dtype=torch.float64)
    all_reduce_mean([t])
    return float(t)


def all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def broadcast_from_main(obj):
    """Rank 0's ``obj`` (a picklable value) on every rank; ``obj`` itself when not distributed."""
    if not active():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def all_gather_cat(t: torch.Tensor) -> torch.Tensor:
    """Every rank's ``t`` (same shape on each) concatenated along dim 0 in rank order; ``t`` itself
    when not distributed. For estimators that need the pooled batch (a baseline, PI² weights)."""
    if not active():
        return t
    parts = [torch.empty_like(t) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, t.contiguous())
    return torch.cat(parts, 0)


class OutOfSyncError(RuntimeError):
    """Data-parallel workers hold different parameters: a step was not reduced across ranks."""


def fingerprint(t: torch.Tensor) -> torch.Tensor:
    """An exact int64 checksum of ``t``'s values and positions (any bit changed changes it
    with overwhelming probability), so ranks compare a number, not the whole tensor."""
    bits = t.detach().reshape(-1).to(torch.float64).view(torch.int64)
    pos = torch.arange(1, bits.numel() + 1, dtype=torch.int64) * -7046029254386353131  # golden-ratio mix
    return ((bits ^ (bits >> 29)) * (pos | 1)).sum().reshape(1)   # int64 arithmetic wraps: fine


def check_in_sync(named: list[tuple[str, torch.Tensor]], iteration: int | None = None) -> None:
    """Raise :class:`OutOfSyncError` naming the first parameter whose copies differ across ranks.

    Cheap enough for every iteration: two all-reduces of one int64 per parameter tensor."""
    if not active() or not named:
        return
    fp = torch.cat([fingerprint(t) for _, t in named])
    hi, lo = fp.clone(), fp.clone()
    dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    dist.all_reduce(lo, op=dist.ReduceOp.MIN)
    bad = (hi != lo).nonzero().flatten().tolist()
    if bad:
        where = f"after iteration {iteration}" if iteration is not None else "at the end"
        raise OutOfSyncError(f"torchrun workers disagree on parameter {named[bad[0]][0]!r} {where} "
                             f"(rank {dist.get_rank()} of {dist.get_world_size()}): the data-parallel "
                             f"step was not the same on every rank")
