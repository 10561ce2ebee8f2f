"""Checkpoints: written atomically, read back with ``torch.load(..., weights_only=True)``.

A checkpoint is a plain dict of tensors, numbers, strings and lists (nothing pickled
beyond what ``weights_only`` allows):

    {"format": 1, "iteration": int, "samples": int, "wall_time_s": float,
     "config": <resolved config as YAML>, "overrides": [<command-line overrides>],
     "state": <trainer.state_dict()>, "torch_rng": ByteTensor}

Every tensor is written from the CPU (:func:`to_host`) and read back onto ``map_location``
(the CPU by default; a trainer's ``load_state_dict`` copies into its parameters on its own
device), so a run trained on a GPU resumes or evaluates on a machine without one and back.
"""

from __future__ import annotations

import json
import os
import pickle
import tempfile
import zipfile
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


def to_host(obj: Any) -> Any:
    """``obj`` with every tensor in its dicts, lists and tuples moved to the CPU (CPU tensors
    are kept as they are)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu() if obj.device != torch.device("cpu") else obj
    if isinstance(obj, dict):
        out = type(obj)((k, to_host(v)) for k, v in obj.items())
        if hasattr(obj, "_metadata"):          # a module's state_dict: its version records
            out._metadata = obj._metadata
        return out
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return type(obj)(*(to_host(v) for v in obj))
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_host(v) for v in obj)
    return obj


def save_checkpoint(path: str, payload: dict[str, Any]) -> None:
    payload = to_host({"format": FORMAT, **payload})
    atomic_write(path, lambda f: torch.save(payload, f))


def load_checkpoint(path: str, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    path = os.path.expanduser(path)
    if not os.path.isfile(path):
        raise UserError(f"checkpoint not found: {path}")
    foreign = f"{path}: not a checkpoint written by this program"
    with open(path, "rb") as f:
        head = f.read(4)
    if not head:
        raise UserError(f"{path}: empty file, not a checkpoint")
    if head != b"PK\x03\x04":     # torch.save writes a zip archive
        raise UserError(f"{foreign} (not a PyTorch zip archive)")
    if not zipfile.is_zipfile(path):  # the zip's directory is at its end: a cut-off file lacks it
        raise UserError(f"{path}: truncated checkpoint (the file ends early; "
                        f"use an earlier checkpoint, they are written atomically)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:    # weights_only refused an object: never in our checkpoints
        raise UserError(f"{foreign} (it holds Python objects beyond tensors, numbers and strings)") from None
    except Exception as e:            # a CRC error, a missing record: the archive is damaged
        first = (str(e).strip().splitlines() or [""])[0]
        raise UserError(f"{path}: damaged checkpoint ({type(e).__name__}: {first})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT or "config" not in ckpt:
        raise UserError(f"{foreign} (a PyTorch file without an nmdp_torch checkpoint's format {FORMAT})")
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
