"""Preprocessed label cache: targets decoded once (remap + invalid -> 255, optionally downsampled) and stored as
one memory-mappable uint8 array, so epochs do not re-read and re-decode ``.label`` / ``.invalid`` files.

On disk (a folder, built atomically with :func:`voxdet_jax.io_utils.atomic_directory`)::

    CACHE/labels.npy   uint8 (F, X, Y, Z), row i = target of frames[i]
    CACHE/index.json   {"version", "dataset", "source_root", "grid_shape", "downsample", "shape",
                        "frames": [[sequence, frame], ...]}

The full SemanticKITTI train split (3,834 frames) is about 8 GB at 256x256x32 (1 GB with ``downsample=2``);
it is opened with ``mmap_mode="r"``, so only the rows a worker touches are paged in. This is the equivalent of
the official ``labels/SS/NNNNNN_1_1.npy`` (float32 there, uint8 here; ``_1_2`` = ``downsample=2``).

:class:`LabelCache` validates the index against the array (shape, dtype, frame count) when opened, and
:meth:`LabelCache.validate` against what a caller expects (frame list, grid, dataset). A cache does not track
source-file changes: rebuild it (``overwrite=True``) after editing the dataset.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from voxdet_jax.io_utils import atomic_directory, atomic_write_text

CACHE_VERSION = 1


class _TargetLayout(Protocol):
    root: Path
    grid_shape: tuple[int, ...]

    def load_target(self, seq: Any, frame: Any) -> np.ndarray: ...


def _frames_key(frames: Sequence[Sequence[str]]) -> list[list[str]]:
    return [[str(s), str(f)] for s, f in frames]


class LabelCache:
    """A built cache, opened read-only (memory-mapped). Picklable: workers re-open the memmap lazily.

    Attributes:
      path: the cache folder.
      index: the parsed ``index.json``.
      frames: ``[(sequence, frame), ...]``.
      shape: ``(X, Y, Z)`` of one stored target.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        index_path = self.path / "index.json"
        if not index_path.is_file():
            raise FileNotFoundError(f"label cache index {str(index_path)!r} not found (build the cache first)")
        try:
            self.index: dict[str, Any] = json.loads(index_path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"label cache index {str(index_path)!r} is not valid JSON: {e}") from None
        if self.index.get("version") != CACHE_VERSION:
            raise ValueError(
                f"label cache {str(self.path)!r} has version {self.index.get('version')}, expected {CACHE_VERSION}; "
                "rebuild it"
            )
        self.frames: list[tuple[str, str]] = [(s, f) for s, f in self.index["frames"]]
        self.shape: tuple[int, int, int] = tuple(self.index["shape"])  # type: ignore[assignment]
        self._lookup = {fr: i for i, fr in enumerate(self.frames)}
        self._array: np.ndarray | None = None
        arr = self.array  # open now so a corrupt cache fails here, naming the file
        expected = (len(self.frames), *self.shape)
        if arr.shape != expected or arr.dtype != np.uint8:
            raise ValueError(
                f"label cache array {str(self.path / 'labels.npy')!r}: expected uint8 {expected}, found "
                f"{arr.dtype} {arr.shape}; rebuild the cache"
            )

    @property
    def array(self) -> np.ndarray:
        """The memory-mapped uint8 ``(F, X, Y, Z)`` array."""
        if self._array is None:
            p = self.path / "labels.npy"
            if not p.is_file():
                raise FileNotFoundError(f"label cache array {str(p)!r} not found")
            try:
                self._array = np.load(p, mmap_mode="r", allow_pickle=False)
            except ValueError as e:
                raise ValueError(f"label cache array {str(p)!r} is corrupt or truncated: {e}") from None
        return self._array

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_array"] = None
        return state

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> np.ndarray:
        """Target ``i`` as a fresh uint8 ``(X, Y, Z)`` array (a copy, safe to modify)."""
        return np.array(self.array[i])

    def __repr__(self) -> str:
        return f"LabelCache({str(self.path)!r}, frames={len(self)}, shape={self.shape})"

    def index_of(self, sequence: str, frame: str) -> int:
        """Row of ``(sequence, frame)``; ``KeyError`` naming it when absent."""
        try:
            return self._lookup[(str(sequence), str(frame))]
        except KeyError:
            raise KeyError(f"frame {(sequence, frame)} is not in label cache {str(self.path)!r}") from None

    def get(self, sequence: str, frame: str) -> np.ndarray:
        return self[self.index_of(sequence, frame)]

    def validate(
        self,
        frames: Sequence[Sequence[str]] | None = None,
        *,
        grid_shape: Sequence[int] | None = None,
        downsample: int | None = None,
        dataset: str | None = None,
    ) -> None:
        """Raise ``ValueError`` if the cache does not hold exactly ``frames`` (in order), at ``grid_shape`` /
        ``downsample``, for ``dataset``."""
        problems = []
        if frames is not None and _frames_key(frames) != self.index["frames"]:
            want = _frames_key(frames)
            missing = [tuple(f) for f in want if (f[0], f[1]) not in self._lookup][:5]
            problems.append(
                f"frame list differs (cache {len(self.frames)} frames, expected {len(want)}; e.g. missing {missing})"
            )
        if grid_shape is not None and list(grid_shape) != self.index["grid_shape"]:
            problems.append(f"grid_shape {self.index['grid_shape']} != expected {list(grid_shape)}")
        if downsample is not None and downsample != self.index["downsample"]:
            problems.append(f"downsample {self.index['downsample']} != expected {downsample}")
        if dataset is not None and dataset != self.index["dataset"]:
            problems.append(f"dataset {self.index['dataset']!r} != expected {dataset!r}")
        if problems:
            raise ValueError(f"label cache {str(self.path)!r} does not match: " + "; ".join(problems))


def build_label_cache(
    layout: _TargetLayout,
    cache_dir: str | os.PathLike,
    frames: Sequence[Sequence[str]],
    *,
    downsample: int = 1,
    overwrite: bool = False,
    progress: bool = False,
) -> LabelCache:
    """Decode every frame's target once and store them (atomic: a failed build leaves nothing behind).

    Args:
      layout: a :class:`~voxdet_jax.data.semantickitti.SemanticKittiLayout` or
        :class:`~voxdet_jax.data.kitti360.Kitti360Layout` (anything with ``load_target(seq, frame)``,
        ``root``, ``grid_shape`` and ``labelset``).
      cache_dir: output folder.
      frames: ``[(sequence, frame), ...]`` (e.g. ``layout.frame_list("train")``).
      downsample: 1 (full resolution) or a block factor for :func:`voxdet_jax.data.lidar.downsample_labels`.
      overwrite: replace an existing cache.
      progress: show a tqdm bar.
    """
    from voxdet_jax.data.lidar import downsample_labels

    frames = [(str(s), str(f)) for s, f in frames]
    if not frames:
        raise ValueError("frames: empty frame list, nothing to cache")
    grid = tuple(int(s) for s in layout.grid_shape)
    if downsample < 1 or any(s % downsample for s in grid):
        raise ValueError(f"downsample: must be >= 1 and divide grid_shape {grid}, got {downsample}")
    shape = tuple(s // downsample for s in grid)
    it: Any = frames
    if progress:
        from tqdm import tqdm

        it = tqdm(frames, desc="label cache", unit="frame")
    with atomic_directory(cache_dir, overwrite=overwrite) as tmp:
        arr = np.lib.format.open_memmap(tmp / "labels.npy", mode="w+", dtype=np.uint8, shape=(len(frames), *shape))
        for i, (s, f) in enumerate(it):
            t = layout.load_target(s, f)
            arr[i] = downsample_labels(t, downsample) if downsample > 1 else t
        arr.flush()
        del arr
        index = {
            "version": CACHE_VERSION,
            "dataset": getattr(getattr(layout, "labelset", None), "name", None),
            "source_root": str(layout.root),
            "grid_shape": list(grid),
            "downsample": int(downsample),
            "shape": list(shape),
            "frames": _frames_key(frames),
        }
        atomic_write_text(tmp / "index.json", json.dumps(index))
    return LabelCache(cache_dir)


def open_or_build_label_cache(
    layout: _TargetLayout,
    cache_dir: str | os.PathLike,
    frames: Sequence[Sequence[str]],
    *,
    downsample: int = 1,
    rebuild_if_stale: bool = False,
    progress: bool = False,
) -> LabelCache:
    """Open ``cache_dir`` if it holds exactly ``frames`` at this grid/downsample, else build it.

    A cache that exists but does not match raises ``ValueError`` (saying why) unless ``rebuild_if_stale``.
    """
    cache_dir = Path(cache_dir)
    if (cache_dir / "index.json").is_file():
        try:
            cache = LabelCache(cache_dir)
            cache.validate(
                frames,
                grid_shape=layout.grid_shape,
                downsample=downsample,
                dataset=getattr(getattr(layout, "labelset", None), "name", None),
            )
            return cache
        except (ValueError, FileNotFoundError):
            if not rebuild_if_stale:
                raise
        return build_label_cache(layout, cache_dir, frames, downsample=downsample, overwrite=True, progress=progress)
    return build_label_cache(layout, cache_dir, frames, downsample=downsample, overwrite=False, progress=progress)
