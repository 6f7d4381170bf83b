"""Atomic file writes shared by every layer that writes to disk.

Every file voxdet-jax writes goes to a temporary sibling first and is renamed into place, so an interrupted
write never leaves a truncated file behind.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_writable_dir(path: str | os.PathLike, what: str = "output folder") -> Path:
    """Check, before any expensive work, that files can be created in the folder ``path`` (made later if missing).

    Probes the folder itself or, when it does not exist yet, its nearest existing parent (where ``mkdir -p``
    would start) by creating and removing a temporary file there: that is what the later writes need, and
    unlike ``os.access`` it also sees read-only mounts and holds for root. Raises ``NotADirectoryError`` when
    ``path`` or a parent is a file and ``PermissionError`` (one line, naming the folder) when it cannot be
    written. Nothing is left behind.
    """
    p = Path(path)
    probe = p
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        where = "" if probe == p else f" ({str(probe)!r} is a file)"
        raise NotADirectoryError(f"{what} {str(p)!r}: expected a directory, got a file{where}")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".voxdet-write-check.", dir=probe)
    except OSError as err:
        where = "" if probe == p else f" (its parent {str(probe)!r} is not writable, so it cannot be created)"
        raise PermissionError(f"{what} {str(p)!r} is not writable{where}: {err.strerror or err}") from None
    os.close(fd)
    os.unlink(tmp)
    return p


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename).

    The file gets the usual permissions (``0o666`` minus the umask), not ``mkstemp``'s private ``0o600``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_save_npy(path: str | os.PathLike, array: np.ndarray) -> Path:
    """``np.save`` to ``path`` atomically (``path`` is used as given, no ``.npy`` is appended)."""
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Build a directory in a temporary sibling and rename it to ``path`` only if the block succeeds.

    Yields the temporary directory to write into. On an exception the temporary directory is removed and
    ``path`` is left untouched. With ``overwrite=False`` an existing non-empty ``path`` raises
    ``FileExistsError`` before anything is written.
    """
    path = Path(path)
    if path.exists() and any(path.iterdir()) and not overwrite:
        raise FileExistsError(f"output directory {str(path)!r} already exists and is not empty")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
