"""Data parallelism under ``torchrun``: each rank collects its own rollouts, gradients are averaged.

Single-process runs (the default) never touch ``torch.distributed``. Under ``torchrun`` the
trainer calls :func:`init` once; estimators produce per-rank gradients from that rank's
rollouts (seeded by rank, see :mod:`nmdp_torch.seeding`) and :func:`all_reduce_mean`
averages them, so every rank takes the same step.
"""

from __future__ import annotations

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


def check_in_sync(tensors: list[torch.Tensor], what: str = "parameters") -> None:
    """Raise if the workers' copies of ``tensors`` differ (data parallelism must keep them equal)."""
    if not active():
        return
    for t in tensors:
        hi, lo = t.detach().clone(), t.detach().clone()
        dist.all_reduce(hi, op=dist.ReduceOp.MAX)
        dist.all_reduce(lo, op=dist.ReduceOp.MIN)
        if not torch.equal(hi, lo):
            raise RuntimeError(f"torchrun workers disagree on their {what}: data-parallel steps diverged")
