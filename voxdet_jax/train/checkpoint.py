"""Checkpoints with orbax's ``CheckpointManager``: the latest N and the best by validation mIoU.

Layout of a work directory::

    WORKDIR/config.json                 the ExperimentConfig (written once, atomically)
    WORKDIR/checkpoints/latest/<step>/  the last ``keep`` checkpoints (state + data-iterator state + metrics)
    WORKDIR/checkpoints/best/<step>/    the single checkpoint with the highest validation mIoU

Each checkpoint holds three items: ``state`` (the :class:`~voxdet_jax.train.state.TrainState` pytree),
``data`` (the input pipeline's iterator state, JSON) and ``meta`` (step, preset name, metrics, JSON). orbax
writes every step to a temporary directory and renames it when complete, so an interrupted save never leaves a
partial checkpoint that restore would pick up.

Integrity: orbax checks no data on restore (a flipped byte in a data file can restore as different weights, even
NaN, without an error). :meth:`Checkpointer.save` therefore records in ``meta["checksums"]`` the SHA-256 of every
state array's bytes (by pytree path), of the ``data`` JSON and of the rest of ``meta``; :meth:`Checkpointer.restore`
recomputes them from what it read and raises :class:`CorruptCheckpointError` (naming the step, its folder and the
arrays that differ) on a mismatch, or when the files cannot be decoded at all. The checksums travel inside the
checkpoint, so a save stays one atomic orbax commit. A checkpoint written before checksums were recorded restores
with an :class:`UnverifiedCheckpointWarning`.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from voxdet_jax.io_utils import atomic_write_text
from voxdet_jax.train.workdir import CHECKPOINTS_DIR, CONFIG_FILE, read_config

__all__ = [
    "Checkpointer",
    "CorruptCheckpointError",
    "UnverifiedCheckpointWarning",
    "abstract_like",
    "read_config",
    "state_checksums",
    "write_config",
]

CHECKSUMS_KEY = "checksums"
"""The ``meta`` key holding the checksums recorded at save (removed from the ``meta`` that restore returns)."""


class CorruptCheckpointError(ValueError):
    """A checkpoint whose files cannot be read, or whose contents differ from the checksums recorded at save."""


class UnverifiedCheckpointWarning(UserWarning):
    """A checkpoint written without checksums (by an earlier release) was restored without verification."""


def _host_array(x) -> np.ndarray:
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)  # typed PRNG keys (nnx.Rngs state): their uint32 words
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        if not x.is_fully_replicated:
            raise ValueError(f"checksums: expected replicated or process-local arrays, got sharding {x.sharding}")
        x = x.addressable_data(0)  # every process holds the whole array
    x = np.asarray(jax.device_get(x))
    # as restore returns it: a NumPy float64 leaf comes back as a float32 jax.Array unless x64 is enabled
    return np.ascontiguousarray(x, dtype=jax.dtypes.canonicalize_dtype(x.dtype))


def _sha256(data: bytes | np.ndarray) -> str:
    if isinstance(data, np.ndarray):
        data = data.reshape(-1).view(np.uint8)
    return hashlib.sha256(data).hexdigest()


def _json_sha256(obj) -> str:
    return _sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode())


def state_checksums(state) -> dict[str, str]:
    """SHA-256 (hex) of the bytes of every array leaf of ``state``, keyed by its path (``jax.tree_util.keystr``).

    Leaves may be ``jax.Array`` (fully addressable, or replicated across processes: each process hashes its own
    copy, so every process computes the same checksums; typed PRNG keys by their key data), NumPy arrays or
    scalars.
    """
    leaves = jax.tree_util.tree_flatten_with_path(state)[0]
    return {jax.tree_util.keystr(path): _sha256(_host_array(x)) for path, x in leaves}


def _read_failure(err: BaseException) -> str | None:
    """The first line of the decoding/reading error in ``err``'s chain (a corrupt or missing file), else None."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        msg = str(err)
        if isinstance(err, (UnicodeDecodeError, json.JSONDecodeError, FileNotFoundError)) or (
            isinstance(err, ValueError)
            and msg.startswith(("DATA_LOSS", "OUT_OF_RANGE", "NOT_FOUND", "FAILED_PRECONDITION"))
        ):  # the last four: TensorStore's status codes for unreadable, truncated, missing data
            line = msg.strip().splitlines()[0] if msg.strip() else type(err).__name__
            return line if len(line) <= 300 else line[:300] + " ..."
        err = err.__cause__ or err.__context__
    return None


def _manager(directory: Path, keep: int, best: bool, read_only: bool = False) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=1 if best else keep,
        best_fn=(lambda m: m["miou"]) if best else None,
        best_mode="max",
        keep_checkpoints_without_metrics=not best,
        create=not read_only,
        read_only=read_only,
        cleanup_tmp_directories=not read_only,
        enable_async_checkpointing=False,
    )
    return ocp.CheckpointManager(directory, options=options, item_names=("state", "data", "meta"))


class Checkpointer:
    """Saves/restores train states under ``workdir/checkpoints/{latest,best}``."""

    def __init__(self, workdir: str | Path, keep: int = 2, read_only: bool = False):
        self.workdir = Path(workdir).resolve()  # orbax requires absolute paths
        root = self.workdir / CHECKPOINTS_DIR
        if read_only and not (root / "latest").is_dir():
            raise FileNotFoundError(f"no checkpoints under {str(root)!r} (expected a voxdet-jax work directory)")
        self.latest = _manager(root / "latest", keep, best=False, read_only=read_only)
        self.best = _manager(root / "best", 1, best=True, read_only=read_only)

    def save(self, step: int, state, data_state: dict | None, meta: dict, metrics: dict | None = None) -> None:
        """Save to ``latest``; also to ``best`` when ``metrics`` (with ``miou``) are given.

        ``meta`` (JSON-able) is stored with the checksums of ``state``, ``data_state`` and itself added.
        """
        data_state = data_state or {}
        if CHECKSUMS_KEY in meta:
            raise ValueError(f"meta: the key {CHECKSUMS_KEY!r} is reserved for the checkpoint's checksums")
        checksums = {
            "algorithm": "sha256",
            "state": state_checksums(state),
            "data": _json_sha256(data_state),
            "meta": _json_sha256(meta),
        }
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(data_state),
            meta=ocp.args.JsonSave({**meta, CHECKSUMS_KEY: checksums}),
        )
        self.latest.save(step, args=args, metrics=metrics, force=True)
        if metrics is not None:
            self.best.save(step, args=args, metrics=metrics, force=True)
        self.latest.wait_until_finished()
        self.best.wait_until_finished()

    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def best_step(self) -> int | None:
        return self.best.best_step()

    def _step(self, step: int | None, which: str) -> tuple[ocp.CheckpointManager, int]:
        mngr = self.latest if which == "latest" else self.best
        if step is None:
            step = mngr.latest_step() if which == "latest" else mngr.best_step()
        if step is None:
            raise FileNotFoundError(f"no {which} checkpoint in {str(self.workdir)!r}")
        return mngr, int(step)

    def _where(self, step: int, which: str) -> str:
        return f"checkpoint step {step} in {str(self.workdir / CHECKPOINTS_DIR / which / str(step))!r}"

    def _read(self, mngr: ocp.CheckpointManager, step: int, which: str, **items) -> dict:
        try:
            return mngr.restore(step, args=ocp.args.Composite(**items))
        except Exception as err:
            failure = _read_failure(err)
            if failure is None:
                raise
            raise CorruptCheckpointError(f"{self._where(step, which)} is corrupt: {failure}") from err

    def _verify_meta(self, meta: dict, step: int, which: str) -> dict | None:
        """Remove and return the recorded checksums (``None``: none recorded); raise if ``meta`` differs."""
        checksums = meta.pop(CHECKSUMS_KEY, None)
        if checksums is None:
            warnings.warn(
                f"{self._where(step, which)} has no recorded checksums (written before voxdet-jax recorded them): "
                "restored unverified",
                UnverifiedCheckpointWarning,
                stacklevel=3,
            )
        elif _json_sha256(meta) != checksums.get("meta"):
            raise CorruptCheckpointError(
                f"{self._where(step, which)} is corrupt: its meta (step, metrics) differs from the checksum recorded "
                "when it was saved"
            )
        return checksums

    def restore(self, abstract_state, step: int | None = None, which: str = "latest") -> tuple[Any, dict, dict]:
        """Restore ``(state, data_state, meta)``; ``abstract_state`` gives the tree, shapes and shardings.

        Verifies what was read against the checksums recorded at save: :class:`CorruptCheckpointError` (a
        ``ValueError`` naming the step and its folder) when they differ or the files cannot be decoded;
        :class:`UnverifiedCheckpointWarning` for a checkpoint that has none (written by an earlier release).
        """
        mngr, step = self._step(step, which)
        restored = self._read(
            mngr,
            step,
            which,
            state=ocp.args.StandardRestore(abstract_state),
            data=ocp.args.JsonRestore(),
            meta=ocp.args.JsonRestore(),
        )
        state, data, meta = restored["state"], dict(restored["data"] or {}), dict(restored["meta"] or {})
        checksums = self._verify_meta(meta, step, which)
        if checksums is not None:
            want, got = checksums.get("state", {}), state_checksums(state)
            bad = [k for k in sorted(want.keys() | got.keys()) if want.get(k) != got.get(k)]
            what = []
            if bad:
                shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
                what.append(f"{len(bad)} of {len(want)} state arrays ({shown})")
            if _json_sha256(data) != checksums.get("data"):
                what.append("the input pipeline state")
            if what:
                raise CorruptCheckpointError(
                    f"{self._where(step, which)} is corrupt: {' and '.join(what)} differ from the checksums "
                    "recorded when it was saved"
                )
        return state, data, meta

    def read_meta(self, step: int | None = None, which: str = "latest") -> dict:
        """The ``meta`` of a checkpoint (checked against its recorded checksum), without reading the state."""
        mngr, step = self._step(step, which)
        meta = dict(self._read(mngr, step, which, meta=ocp.args.JsonRestore())["meta"] or {})
        self._verify_meta(meta, step, which)
        return meta

    def close(self) -> None:
        self.latest.close()
        self.best.close()


def abstract_like(state, shardings=None):
    """``jax.ShapeDtypeStruct`` tree of ``state`` (optionally with shardings) for restoring."""
    if shardings is None:
        return jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)), state
        )
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), state, shardings)


def write_config(workdir: str | Path, config_json: str) -> None:
    atomic_write_text(Path(workdir) / CONFIG_FILE, config_json)
