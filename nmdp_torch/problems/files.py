"""Reading user problem files: one place that turns a path into arrays or a one-line error."""

from __future__ import annotations

import os
import zipfile

import numpy as np

from ..errors import UserError


def read_npz(path: str) -> dict[str, np.ndarray]:
    """All arrays of a ``.npz`` file (no pickles), or :class:`UserError` if it is missing or unreadable."""
    path = os.path.expanduser(path)
    if not os.path.isfile(path):
        raise UserError(f"problem file not found: {path}")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise UserError(f"cannot read {path} as a .npz file: {e}") from None
    with data:
        return {k: np.asarray(data[k]) for k in data.files}
