"""Checkpoints: written atomically, read back with ``torch.load(..., weights_only=True)``.

A checkpoint is a plain dict of tensors, numbers, strings and lists (nothing pickled
beyond what ``weights_only`` allows):

    {"format": 1, "iteration": int, "samples": int, "wall_time_s": float,
     "config": <resolved config as YAML>, "overrides": [<command-line overrides>],
     "state": <trainer.state_dict()>, "torch_rng": ByteTensor}
"""

from __future__ import annotations

import json
import os
import tempfile
from typing import Any

import torch

from .errors import UserError

FORMAT = 1


def atomic_write(path: str, write) -> None:
    """Write via a temporary file in the same directory, then rename over ``path``."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(path: str, payload: dict[str, Any]) -> None:
    payload = {"format": FORMAT, **payload}
    atomic_write(path, lambda f: torch.save(payload, f))


def load_checkpoint(path: str) -> dict[str, Any]:
    path = os.path.expanduser(path)
    if not os.path.isfile(path):
        raise UserError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file
        raise UserError(f"cannot load checkpoint {path}: {type(e).__name__}: {e}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT or "config" not in ckpt:
        raise UserError(f"{path} is not an nmdp_torch checkpoint (format {FORMAT})")
    return ckpt


def write_json(path: str, obj: Any) -> None:
    data = json.dumps(obj, indent=2, sort_keys=True, default=_jsonable).encode() + b"\n"
    atomic_write(path, lambda f: f.write(data))


def _jsonable(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.tolist()
    if hasattr(x, "item"):
        return x.item()
    return str(x)
