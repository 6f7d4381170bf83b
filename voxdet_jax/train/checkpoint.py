"""Checkpoints with orbax's ``CheckpointManager``: the latest N and the best by validation mIoU.

Layout of a work directory::

    WORKDIR/config.json                 the ExperimentConfig (written once, atomically)
    WORKDIR/checkpoints/latest/<step>/  the last ``keep`` checkpoints (state + data-iterator state + metrics)
    WORKDIR/checkpoints/best/<step>/    the single checkpoint with the highest validation mIoU

Each checkpoint holds three items: ``state`` (the :class:`~voxdet_jax.train.state.TrainState` pytree),
``data`` (the input pipeline's iterator state, JSON) and ``meta`` (step, preset name, metrics, JSON). orbax
writes every step to a temporary directory and renames it when complete, so an interrupted save never leaves a
partial checkpoint that restore would pick up.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from voxdet_jax.io_utils import atomic_write_text
from voxdet_jax.train.workdir import CHECKPOINTS_DIR, CONFIG_FILE, read_config

__all__ = ["Checkpointer", "abstract_like", "read_config", "write_config"]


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
        """Save to ``latest``; also to ``best`` when ``metrics`` (with ``miou``) are given."""
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(data_state or {}),
            meta=ocp.args.JsonSave(meta),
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

    def restore(self, abstract_state, step: int | None = None, which: str = "latest") -> tuple[Any, dict, dict]:
        """Restore ``(state, data_state, meta)``; ``abstract_state`` gives the tree, shapes and shardings."""
        mngr = self.latest if which == "latest" else self.best
        if step is None:
            step = mngr.latest_step() if which == "latest" else mngr.best_step()
        if step is None:
            raise FileNotFoundError(f"no {which} checkpoint in {str(self.workdir)!r}")
        restored = mngr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract_state),
                data=ocp.args.JsonRestore(),
                meta=ocp.args.JsonRestore(),
            ),
        )
        return restored["state"], dict(restored["data"] or {}), dict(restored["meta"] or {})

    def read_meta(self, step: int | None = None, which: str = "latest") -> dict:
        mngr = self.latest if which == "latest" else self.best
        if step is None:
            step = mngr.latest_step() if which == "latest" else mngr.best_step()
        if step is None:
            raise FileNotFoundError(f"no {which} checkpoint in {str(self.workdir)!r}")
        return dict(mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])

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
