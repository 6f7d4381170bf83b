"""The layout of a work directory, JAX-free: where things live and which checkpoints are committed.

::

    WORKDIR/config.json                  the ExperimentConfig (``train`` and ``convert`` write it)
    WORKDIR/checkpoints/latest/<step>/   orbax step folders (the last N)
    WORKDIR/checkpoints/best/<step>/     the single best-mIoU step
    WORKDIR/porting.json                 converted official weights only

orbax writes a step into ``<step>.orbax-checkpoint-tmp-*`` and renames it to ``<step>`` when complete, so a step
folder whose name is all digits is a committed checkpoint (a rename is atomic; the temporary name never is). The
CLI reads this module to validate a work directory in milliseconds, before JAX and orbax are imported;
:mod:`voxdet_jax.train.checkpoint` does the actual saving and restoring.
"""

from __future__ import annotations

import json
from pathlib import Path

from voxdet_jax.choices import CHECKPOINT_WHICH, check_choice

__all__ = [
    "CHECKPOINTS_DIR",
    "CONFIG_FILE",
    "checkpoint_dir",
    "committed_steps",
    "read_config",
    "resolve_which",
    "validate_workdir",
]

CONFIG_FILE = "config.json"
CHECKPOINTS_DIR = "checkpoints"


def checkpoint_dir(workdir: str | Path, which: str) -> Path:
    """``WORKDIR/checkpoints/<which>`` (``which`` in :data:`voxdet_jax.choices.CHECKPOINT_WHICH`)."""
    check_choice("which", which, CHECKPOINT_WHICH)
    return Path(workdir) / CHECKPOINTS_DIR / which


def committed_steps(workdir: str | Path, which: str) -> list[int]:
    """The committed steps under ``checkpoints/<which>`` (sorted; ``[]`` when there is none or no folder)."""
    d = checkpoint_dir(workdir, which)
    if not d.is_dir():
        return []
    return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit() and any(p.iterdir()))


def resolve_which(workdir: str | Path, which: str) -> str:
    """``which``, or ``"latest"`` when ``best`` is asked for and there is no best checkpoint (what restore does)."""
    if which == "best" and not committed_steps(workdir, "best"):
        return "latest"
    return which


def read_config(workdir: str | Path) -> dict:
    """The parsed ``config.json`` of ``workdir``; ``FileNotFoundError`` / ``ValueError`` naming the file."""
    path = Path(workdir) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{str(path)!r} not found: not a voxdet-jax work directory (train writes it)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{str(path)!r} is not valid JSON: {err}") from None


def validate_workdir(workdir: str | Path, which: str = "latest", *, arg: str = "--ckpt"):
    """Check that ``workdir`` can be restored from, cheaply (stat and one small JSON read, no orbax).

    Returns the :class:`~voxdet_jax.configs.ExperimentConfig` of its ``config.json``. Raises ``FileNotFoundError``
    / ``NotADirectoryError`` / ``ValueError`` whose one-line message starts with ``arg``: the folder is missing or
    a file, ``config.json`` is missing or invalid, or it holds no committed checkpoint (``best`` falls back to
    ``latest``, as restoring does).
    """
    from voxdet_jax.configs import ExperimentConfig

    d = Path(workdir)
    if not d.exists():
        raise FileNotFoundError(f"{arg} {str(d)!r}: no such directory, not a voxdet-jax work directory")
    if not d.is_dir():
        raise NotADirectoryError(f"{arg} {str(d)!r}: expected a work directory, got a file")
    if not (d / CONFIG_FILE).is_file():
        raise FileNotFoundError(
            f"{arg} {str(d)!r}: no {CONFIG_FILE}, not a voxdet-jax work directory (train or convert writes one)"
        )
    try:
        exp = ExperimentConfig.from_dict(read_config(d))
    except ValueError as err:
        raise ValueError(f"{arg} {str(d)!r}: {err}") from None
    used = resolve_which(d, which)
    if not committed_steps(d, used):
        raise FileNotFoundError(
            f"{arg} {str(d)!r}: no committed checkpoint under {str(checkpoint_dir(d, used))!r}"
            + (" (nor under best)" if which == "best" else "")
            + " -- train has not saved one yet, or the run was interrupted before its first checkpoint"
        )
    return exp
