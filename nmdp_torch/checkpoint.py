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
import math
import os
import pickle
import tempfile
import zipfile
from typing import Any

import torch

from .config.validate import GROUPS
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
    _writing(path, lambda: atomic_write(path, lambda f: torch.save(payload, f)))


def _writing(path: str, write) -> None:
    """Run ``write``; a write the disk refuses (full, read-only, gone) becomes one line that says
    the file at ``path`` before it is intact (the write went to a temporary file)."""
    try:
        write()
    except OSError as e:
        raise UserError(f"cannot write {path}: {e.strerror or type(e).__name__}{_kept(path)}") from None
    except RuntimeError as e:     # torch's stream writer reports a short write as its own RuntimeError
        text = str(e)
        if not any(m in text for m in ("unexpected pos", "failed writing", "file write failed")):
            raise
        raise UserError(f"cannot write {path}: the write was cut short{_space(path)}{_kept(path)}") from None


def _kept(path: str) -> str:
    return "; the previous one is intact" if os.path.isfile(path) else ""


def _space(path: str) -> str:
    try:
        st = os.statvfs(os.path.dirname(os.path.abspath(path)))
    except OSError:
        return ""
    return f" ({st.f_bavail * st.f_frsize // 1024} kB left on its file system)"


def checkpoint_path(path: str) -> str:
    """``path`` itself, or for a run folder the ``checkpoint.pt`` in it (``evaluate.py
    checkpoint=RUN_DIR``, ``train.py resume=RUN_DIR``)."""
    path = os.path.expanduser(str(path))
    if os.path.isdir(path):
        inner = os.path.join(path, "checkpoint.pt")
        if os.path.islink(inner) and not os.path.exists(inner):
            raise UserError(f"{inner}: a symbolic link that cannot be followed (dangling or a loop)")
        if os.path.isdir(inner):
            raise UserError(f"{inner}: is a folder, not a checkpoint file")
        if not os.path.isfile(inner):
            raise UserError(f"{path} is a folder without a checkpoint.pt: give a checkpoint file or a run folder "
                            f"that has one")
        return inner
    return path


def load_checkpoint(path: str, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    path = checkpoint_path(path)
    if not os.path.isfile(path):
        if os.path.islink(path) and not os.path.exists(path):
            raise UserError(f"{path}: a symbolic link that cannot be followed (dangling or a loop)")
        raise UserError(f"checkpoint not found: {path}")
    foreign = f"{path}: not a checkpoint written by this program"
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:      # no read permission, an I/O error
        raise UserError(f"{path}: cannot read the checkpoint ({e.strerror or type(e).__name__})") from None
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
    if isinstance(ckpt, dict) and isinstance(ckpt.get("format"), int) and ckpt["format"] != FORMAT and "config" in ckpt:
        raise UserError(f"{path}: a checkpoint of format {ckpt['format']} (another version of this program); "
                        f"this version reads format {FORMAT}")
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT or "config" not in ckpt:
        raise UserError(f"{foreign} (a PyTorch file without an nmdp_torch checkpoint's format {FORMAT})")
    problem = _damage(ckpt)
    if problem:
        raise UserError(f"{path}: damaged checkpoint ({problem}; use an earlier checkpoint)")
    return ckpt


def saved_config(ckpt: dict[str, Any], path: str = "checkpoint"):
    """The checkpoint's config typed by this version's schemas (as Hydra types a composed one),
    so that a value an edit or another version left of the wrong type or out of range is one
    line here, not a traceback from deep inside the build (``height: -3`` reached numpy)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from . import config as schemas
    from .config.validate import validate
    saved = OmegaConf.create(ckpt["config"])
    typed = OmegaConf.structured(schemas.TrainConfig)
    try:
        for group, module in schemas.GROUPS.items():
            name = str(saved[group].name)
            if name not in module.SCHEMAS:
                raise UserError(f"{path}: damaged checkpoint (its config names {group}={name}, which this version "
                                f"does not have: {', '.join(module.SCHEMAS)})")
            typed[group] = OmegaConf.structured(module.SCHEMAS[name])
        typed = OmegaConf.merge(typed, saved)
    except OmegaConfBaseException as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0].strip()
        raise UserError(f"{path}: damaged checkpoint (its config does not fit this version's schema: {first})") from None
    try:
        validate(typed)
    except UserError as e:
        raise UserError(f"{path}: damaged checkpoint (its config: {e})") from None
    return typed


def state_misfit(fresh: Any, saved: Any, where: str = "state") -> str | None:
    """Where a checkpoint's state differs from the state a freshly built trainer writes, in
    words, or None: a tensor of another dtype (loading would cast it: a bool tilt read as 0/1,
    float16 rounded), a tensor that is not one, and in a module's state (a mapping of tensors)
    or the state's top level an entry missing or one the trainer never writes. Shapes are left
    to ``load_state_dict``, which names them; lists and numbers to the trainer."""
    if isinstance(fresh, torch.Tensor):
        if not isinstance(saved, torch.Tensor):
            return f"{where} is a {type(saved).__name__}, not a tensor"
        if saved.dtype != fresh.dtype:
            return f"{where} has dtype {saved.dtype}, where the trainer's is {fresh.dtype}"
        return None
    if not isinstance(fresh, dict):
        return None
    if not isinstance(saved, dict):
        return f"{where} is a {type(saved).__name__}, not a mapping"
    strict = where == "state" or (bool(fresh) and all(isinstance(v, torch.Tensor) for v in fresh.values()))
    for key, value in fresh.items():
        if key not in saved:
            if strict:
                return f"{where}/{key} is missing"
            continue
        found = state_misfit(value, saved[key], f"{where}/{key}")
        if found:
            return found
    extra = [k for k in saved if k not in fresh] if strict else []
    return f"{where}/{extra[0]} is not an entry this trainer writes" if extra else None


def _damage(ckpt: dict[str, Any]) -> str | None:
    """What is wrong with a loaded checkpoint's contents, in words, or None. A trainer only
    ever writes non-negative counters, its resolved config with every group named, and a state
    of real tensors without NaN."""
    from omegaconf import DictConfig, OmegaConf
    for key, kind in (("iteration", int), ("samples", int), ("wall_time_s", (int, float)),
                      ("config", str), ("overrides", list), ("state", dict), ("torch_rng", torch.Tensor)):
        if key not in ckpt:
            return f"no {key!r} entry"
        value = ckpt[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            return f"{key!r} is a {type(value).__name__}"
        if kind in (int, (int, float)) and not (value >= 0 and math.isfinite(value)):
            return f"{key!r} is {value}"
    if not all(isinstance(o, str) for o in ckpt["overrides"]):
        return "'overrides' holds something other than strings"
    if ckpt["torch_rng"].dtype != torch.uint8:
        return f"'torch_rng' has dtype {ckpt['torch_rng'].dtype}"
    want = torch.get_rng_state().shape      # torch.set_rng_state refuses any other size
    if ckpt["torch_rng"].shape != want:
        return f"'torch_rng' has shape {tuple(ckpt['torch_rng'].shape)}, a torch RNG state {tuple(want)}"
    try:
        cfg = OmegaConf.create(ckpt["config"])
    except Exception as e:
        return f"its config is not YAML: {type(e).__name__}"
    if not isinstance(cfg, DictConfig):
        return "its config is not a mapping"
    missing = [g for g in GROUPS if not isinstance(cfg.get(g), DictConfig) or "name" not in cfg[g]]
    if missing:
        return f"its config names no {', '.join(missing)}"
    return _bad_tensor(ckpt["state"], "state")


def _bad_tensor(obj: Any, where: str) -> str | None:
    """The first tensor in a state that no trainer writes: NaN (a diverged run stops before it
    saves) or complex (loading would silently drop the imaginary part)."""
    if isinstance(obj, torch.Tensor):
        if obj.is_complex():
            return f"a complex tensor at {where}"
        return f"NaN in {where}" if obj.is_floating_point() and bool(torch.isnan(obj).any()) else None
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    for k, v in items:
        found = _bad_tensor(v, f"{where}/{k}")
        if found:
            return found
    return None


def write_json(path: str, obj: Any) -> None:
    """Strict JSON (RFC 8259 has no inf or NaN: Python's ``Infinity`` breaks jq and JavaScript
    readers): a non-finite number is written as null, e.g. a certificate's bias when no path exited."""
    data = json.dumps(_strict(obj), indent=2, sort_keys=True, allow_nan=False).encode() + b"\n"
    _writing(path, lambda: atomic_write(path, lambda f: f.write(data)))


def _strict(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _strict(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_strict(v) for v in x]
    if isinstance(x, (str, bool, int)) or x is None:
        return x
    if not isinstance(x, float):
        x = _jsonable(x)
        if not isinstance(x, float):
            return _strict(x) if isinstance(x, (list, dict)) else x
    return x if math.isfinite(x) else None


def _jsonable(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.tolist()
    if hasattr(x, "item"):
        return x.item()
    return str(x)
