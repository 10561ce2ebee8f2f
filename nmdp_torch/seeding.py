"""Seeds everywhere: every random stream is a pure function of (seed, rank, iteration, stream).

Rollouts take a ``torch.Generator`` built here instead of touching global RNG state, so a
run is reproducible from its config, a resumed run draws exactly the samples the
uninterrupted run would have drawn, and data-parallel workers (``torchrun``) draw
independent samples by rank.
"""

from __future__ import annotations

import hashlib
import random

import numpy as np
import torch

_STREAMS = {"rollout": 1, "init": 2, "critic": 3, "eval": 4, "linesearch": 5, "problem": 6}


def derive_seed(seed: int, *keys: int | str) -> int:
    """A 63-bit seed mixed from ``seed`` and ``keys`` (stable across runs and platforms)."""
    h = hashlib.blake2b(digest_size=8)
    h.update(str(int(seed)).encode())
    for k in keys:
        h.update(b"/")
        h.update(str(_STREAMS.get(k, k) if isinstance(k, str) else int(k)).encode())
    return int.from_bytes(h.digest(), "little") & ((1 << 63) - 1)


def generator(seed: int, *keys: int | str, device: str | torch.device = "cpu") -> torch.Generator:
    """A fresh ``torch.Generator`` for stream ``keys`` of run ``seed``.

    Typical use: ``generator(cfg.seed, "rollout", rank, iteration)``.
    """
    g = torch.Generator(device=device)
    g.manual_seed(derive_seed(seed, *keys))
    return g


def numpy_rng(seed: int, *keys: int | str) -> np.random.Generator:
    return np.random.default_rng(derive_seed(seed, *keys))


def seed_everything(seed: int) -> None:
    """Seed the global RNGs too, for third-party code (torchrl, MLP init) that uses them."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
