"""Reading ``.npy`` / ``.npz`` files with one-line errors that name the file and say what is wrong with it.

Every read uses ``allow_pickle=False``. A file that holds Python objects (an object array, or a plain pickle) is
*refused for safety* -- unpickling can run code -- and the message says so, rather than calling the file corrupt;
a file NumPy cannot parse is reported as truncated or corrupt; both as ``ValueError`` naming the file. A missing
file raises ``FileNotFoundError`` naming it.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["OBJECTS_REFUSED", "load_npy", "load_npz", "read_error"]

OBJECTS_REFUSED = (
    "holds Python objects (pickled data), which are refused for safety: loading them could run code; "
    "only plain numeric arrays are read"
)
"""The reason given for a file whose arrays need unpickling (NumPy's ``allow_pickle=False`` refusal)."""

# What np.load raises for truncated, corrupt or non-NumPy files (and zip members that cannot be read).
_READ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError)


def read_error(path: str | os.PathLike, err: BaseException, kind: str) -> ValueError:
    """The one-line ``ValueError`` for ``err`` raised while reading ``path`` (``kind`` names it: ``"fault mask"``)."""
    text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    if "Object arrays cannot be loaded" in str(err) or (_is_pickle(path) and "pickled" in str(err)):
        return ValueError(f"{kind} file {str(path)!r} {OBJECTS_REFUSED}")
    if "pickled" in str(err):  # NumPy reads any file without a .npy/.npz header as a pickle
        text = "no .npy/.npz header (not a NumPy file)"
    fmt = Path(path).suffix or "NumPy"
    return ValueError(f"{kind} file {str(path)!r} is not a readable {fmt} file (truncated or corrupt?): {text}")


def _is_pickle(path: str | os.PathLike) -> bool:
    """Whether the file starts like a pickle of protocol 2 or later (``\\x80`` and the protocol number)."""
    try:
        with open(path, "rb") as f:
            head = f.read(2)
    except OSError:
        return False
    return len(head) == 2 and head[0] == 0x80 and 2 <= head[1] <= 5


def _check_file(path: str | os.PathLike, kind: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{kind} file {str(p)!r} not found")
    return p


def load_npy(path: str | os.PathLike, kind: str = "array") -> np.ndarray:
    """One array from a ``.npy`` file (``allow_pickle=False``).

    ``kind`` names the file in messages (``"<kind> file 'PATH' ..."``, e.g. ``"preprocessed label"``). Raises
    ``ValueError`` naming the file when it is unreadable, holds Python objects, or is a ``.npz`` archive.
    """
    p = _check_file(path, kind)
    try:
        arr = np.load(p, allow_pickle=False)
    except _READ_ERRORS as err:
        raise read_error(p, err, kind) from None
    if not isinstance(arr, np.ndarray):
        arr.close()
        raise ValueError(f"{kind} file {str(p)!r} holds several arrays (a .npz archive); expected one .npy array")
    return arr


def load_npz(
    path: str | os.PathLike, kind: str = "archive", keys: Sequence[str] | None = None
) -> dict[str, np.ndarray]:
    """The arrays of a ``.npz`` archive as a dict, read eagerly (``allow_pickle=False``).

    With ``keys`` only those entries are read, and a missing one raises ``ValueError`` naming the file and the
    entries it has. Unreadable archives and entries holding Python objects raise ``ValueError`` naming the file.
    """
    p = _check_file(path, kind)
    try:
        z = np.load(p, allow_pickle=False)
    except _READ_ERRORS as err:
        raise read_error(p, err, kind) from None
    if isinstance(z, np.ndarray):
        raise ValueError(f"{kind} file {str(p)!r} is a single .npy array, expected a .npz archive")
    with z:
        names = list(z.files) if keys is None else list(keys)
        missing = [k for k in names if k not in z.files]
        if missing:
            raise ValueError(f"{kind} file {str(p)!r}: missing entries {missing} (it has {sorted(z.files)})")
        try:
            return {k: z[k] for k in names}
        except _READ_ERRORS as err:
            raise read_error(p, err, kind) from None
