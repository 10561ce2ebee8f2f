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
        raise UserError(f"{path}: {_not_a_file(path)}")
    try:
        with open(path, "rb") as f:
            head = f.read(512)
    except OSError as e:      # no read permission, an I/O error
        raise UserError(f"{path}: cannot read it ({e.strerror or type(e).__name__})") from None
    if not head.startswith(b"PK"):   # every .npz is a zip archive; say what it is instead
        kind = ("an empty file" if not head else "a single .npy array (use numpy.savez)" if head.startswith(b"\x93NUMPY")
                else "text" if _is_text(head) else "binary data of another format")
        raise UserError(f"{path}: not an npz archive (it is {kind})")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except ValueError as e:
        if "pickle" in str(e):
            raise UserError(f"{path}: holds an object (pickled) array; save plain numeric arrays") from None
        raise UserError(f"{path}: damaged npz archive ({_first_line(e)})") from None
    except (OSError, EOFError, zipfile.BadZipFile) as e:
        raise UserError(f"{path}: truncated or damaged npz archive ({_first_line(e)})") from None
    # np.load hands back a member that is not a .npy array (no .npy magic: damaged, or a foreign
    # file in the zip) as raw bytes; read on, it would pass for a 0-d array of text
    for key, value in arrays.items():
        if not isinstance(value, np.ndarray):
            raise UserError(f"{path}: member {key!r} is not a numpy array (damaged, or not written by numpy.savez)")
    return arrays


def _not_a_file(path: str) -> str:
    """Why ``path`` is not a readable regular file, in words."""
    if os.path.isdir(path):
        return "is a folder, not a problem file"
    if os.path.islink(path):
        try:
            os.stat(path)
        except OSError as e:
            return f"is a symbolic link that cannot be followed ({e.strerror or type(e).__name__})"
        return "is a symbolic link to something other than a file"
    if os.path.lexists(path) or os.path.exists(path):
        return "is not a regular file"
    parent = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(parent) and not os.access(parent, os.X_OK):
        return f"problem file not found: its folder {parent} cannot be searched (no permission)"
    return "problem file not found"


def is_real_dtype(dtype: np.dtype) -> bool:
    """Integers or floats: not complex (whose imaginary part a cast would drop), bool or text."""
    return bool(np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating))


def _is_text(head: bytes) -> bool:
    try:
        head.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__
