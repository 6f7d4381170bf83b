"""The input pipeline: grain data sources, per-sample NumPy transforms, batching, checkpointable iterators.

Batch (what :class:`InputPipeline` yields) - a dict of NumPy arrays, leading dim ``B = config.batch_size``:

==============  ========================  =============================================================
key             shape / dtype             meaning
==============  ========================  =============================================================
``points``      ``(B, P, 6)`` float32     VoxDet-L point features ``[x-cx, y-cy, z-cz, x, y, remission]``
``grid_ind``    ``(B, P, 3)`` int32       (x, y, z) cell of each point in the feature grid
                                          ``occ_size // coarse_ratio`` (128x128x16 official)
``point_mask``  ``(B, P)`` bool           False on padding rows (which hold zeros)
``labels``      ``(B, X, Y, Z)`` uint8    target, learning ids with 255 = ignore, ``(X, Y, Z) = occ_size``
                                          (unrefined: VoxNT targets and GT refinement are computed on device
                                          by the train step, ``voxdet_jax.train.step``)
``index``       ``(B,)`` int64            record index in the source
``sequence``    ``(B,)`` int32            sequence number (-1 for generated records)
``frame_id``    ``(B,)`` int32            frame number (the record index for generated records)
==============  ========================  =============================================================

With ``config.keep_full_labels`` and ``label_downsample = f > 1`` the batches also hold ``labels_full``
``(B, fX, fY, fZ)`` uint8: the source labels before downsampling (the dataset's grid, what benchmark scores are
taken on).

``P = config.max_points`` (always fixed in batches). A record without points gives all-zero ``points`` /
``grid_ind`` and an all-False ``point_mask``.

Sources (grain ``RandomAccessDataSource`` protocol: ``__len__``, ``__getitem__``, ``__repr__``; picklable for
workers):

* :class:`SemanticKittiSource` - a SemanticKITTI-layout tree (real, or synthetic from ``voxdet-jax synth``):
  targets from ``voxels/*.label|.invalid`` (or a :mod:`voxdet_jax.data.cache` label cache), points from
  ``velodyne/*.bin``.
* :class:`Kitti360Source` - an SSCBench-KITTI-360 tree (raw voxel files or the preprocessed ``_1_1.npy``).
* :class:`GeneratorSource` - any picklable callable ``index -> dict(labels=(X,Y,Z) uint8, points=(N,4) float32)``
  (or an object with ``.labels`` / ``.points``, e.g. ``voxdet_jax.data.synthetic.generate_scene``'s result);
  :func:`synthetic_source` wraps ``generate_scene(seed + index, ...)``.

Transforms (pure NumPy, in workers): label downsampling (LMSCNet rule, small presets), LiDAR preprocessing to a
fixed P (grain ``RandomMap``: the sampling rng is derived by grain from the seed and the record, so each record's
content is deterministic and independent of worker count; batch composition does depend on ``worker_count``).

Worker processes (``worker_count > 0``) exit as soon as the process that started them is gone, however it ended
(``kill -9`` included): grain's workers otherwise wait for a stop event that a killed parent never sets.

Resumption: ``state = pipe.iterator_state()`` (a JSON-able dict holding grain's iterator state) and
``pipe.restore(state)`` continue exactly where the saved iterator was. Grain refuses a state saved with a
different sampler or source ``repr``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import multiprocessing
import os
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import grain
import numpy as np

from voxdet_jax.choices import NONFINITE_POINTS, check_choice
from voxdet_jax.data import labels as _labels
from voxdet_jax.data.lidar import downsample_labels, grid_geometry, mirror_y, preprocess_points
from voxdet_jax.data.semantickitti import GRID_SHAPE, POINT_CLOUD_RANGE, SemanticKittiLayout

BATCH_KEYS: tuple[str, ...] = ("points", "grid_ind", "point_mask", "labels", "index", "sequence", "frame_id")
"""Keys of every batch."""


# ----------------------------------------------------------------------------------------------------------------
# Sources


def _record(labels: np.ndarray, points: np.ndarray | None, *, index: int, sequence: int, frame_id: int) -> dict:
    rec = {
        "labels": np.asarray(labels),
        "index": np.int64(index),
        "sequence": np.int32(sequence),
        "frame_id": np.int32(frame_id),
    }
    if points is not None:
        rec["points"] = np.asarray(points, np.float32)
    return rec


def _init_frames(src, root, split, cache_dir, with_points: bool, with_labels: bool) -> None:
    """Frame list, flags and optional label cache of a file-backed source (``src.layout`` already set)."""
    src.split = split if isinstance(split, str) else tuple(split)
    src.frames = src.layout.frame_list(src.split)
    if not src.frames:
        raise FileNotFoundError(f"no frames (voxels/*.bin) for split {src.split!r} under {str(root)!r}")
    src.with_points = with_points
    src.with_labels = with_labels
    src.cache = None
    if cache_dir is not None and with_labels:
        from voxdet_jax.data.cache import open_or_build_label_cache

        src.cache = open_or_build_label_cache(src.layout, cache_dir, src.frames)


class SemanticKittiSource:
    """Random-access source over a SemanticKITTI-layout tree (grain ``RandomAccessDataSource``).

    Args:
      root: folder holding ``sequences/``.
      split: ``"train"`` / ``"val"`` / ``"test"`` or a list of sequences (e.g. ``["00", "01"]``).
      grid_shape: voxel grid of the files.
      labelset: class table (SemanticKITTI).
      cache_dir: optional label cache folder (:func:`voxdet_jax.data.cache.open_or_build_label_cache`; built
        on first use, validated against the frame list after).
      with_points: read ``velodyne/*.bin`` (False for label-only uses).
      with_labels: read targets (False for the test split, which has no ``.label``).
      nonfinite_points: ``"drop"`` (points with a NaN / infinite x, y, z or remission are removed, counted in a
        warning naming the file) or ``"error"`` (such a file raises ``ValueError``);
        :func:`voxdet_jax.data.semantickitti.finite_points`.

    The files of every frame are checked by stat when the source is built
    (:meth:`~voxdet_jax.data.semantickitti.SemanticKittiLayout.check_frames`): a missing or wrong-size one raises
    ``FileNotFoundError`` / ``ValueError`` naming it, before any record is read.

    Records: ``labels`` uint8 ``grid_shape`` (remap + invalid -> 255), ``points`` float32 ``(N, 4)``,
    ``index``, ``sequence``, ``frame_id``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str | Sequence[str],
        *,
        grid_shape: Sequence[int] = GRID_SHAPE,
        labelset: _labels.LabelSet | str = _labels.SEMANTIC_KITTI,
        cache_dir: str | os.PathLike | None = None,
        with_points: bool = True,
        with_labels: bool = True,
        nonfinite_points: str = "drop",
    ) -> None:
        check_choice("nonfinite_points", nonfinite_points, NONFINITE_POINTS)
        self.layout = SemanticKittiLayout(root, grid_shape=grid_shape, labelset=labelset)
        self.nonfinite_points = nonfinite_points
        _init_frames(self, root, split, cache_dir, with_points, with_labels)
        # every frame's files by stat now, so a missing or truncated one fails here, before a run writes anything
        self.layout.check_frames(self.frames, labels=with_labels and self.cache is None, points=with_points)

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return (
            f"SemanticKittiSource(root={str(self.layout.root)!r}, split={self.split!r}, frames={len(self)}, "
            f"grid_shape={self.layout.grid_shape}, cache={self.cache is not None})"
        )

    def __getitem__(self, index: int) -> dict:
        seq, frame = self.frames[int(index)]
        if not self.with_labels:
            labels = np.zeros(self.layout.grid_shape, np.uint8)
        elif self.cache is not None:
            labels = self.cache[int(index)]
        else:
            labels = self.layout.load_target(seq, frame)
        points = self.layout.load_points(seq, frame, self.nonfinite_points) if self.with_points else None
        return _record(labels, points, index=int(index), sequence=int(seq), frame_id=int(frame))


class Kitti360Source(SemanticKittiSource):
    """Random-access source over an SSCBench-KITTI-360 tree (same record format as :class:`SemanticKittiSource`).

    Args:
      root: dataset root holding ``data_2d_raw/`` (and ``data_3d_raw/`` for points).
      split: ``"train"`` / ``"val"`` / ``"test"`` (SSCBench drives) or a list of drives.
      label_root: folder of preprocessed ``<drive>/NNNNNN_1_1.npy``; when given, targets are read from there
        (what VoxDet trains on), else built from the raw voxel files with SSCBench's rule
        (:func:`voxdet_jax.data.kitti360.make_target`).
      with_points: read ``data_3d_raw/<drive>/velodyne_points/data/*.bin`` (off by default: VoxDet's KITTI-360
        model is camera-only).
      nonfinite_points: as :class:`SemanticKittiSource`.

    ``sequence`` in the records is the drive number (9 for ``2013_05_28_drive_0009_sync``).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str | Sequence[str],
        *,
        label_root: str | os.PathLike | None = None,
        grid_shape: Sequence[int] = GRID_SHAPE,
        cache_dir: str | os.PathLike | None = None,
        with_points: bool = False,
        with_labels: bool = True,
        nonfinite_points: str = "drop",
    ) -> None:
        from voxdet_jax.data.kitti360 import Kitti360Layout

        check_choice("nonfinite_points", nonfinite_points, NONFINITE_POINTS)
        self.nonfinite_points = nonfinite_points

        if label_root is not None and cache_dir is not None:
            raise ValueError("cache_dir: not used with label_root (the preprocessed _1_1.npy already are a cache)")
        self.layout = Kitti360Layout(root, label_root=label_root, grid_shape=grid_shape)  # type: ignore[assignment]
        _init_frames(self, root, split, cache_dir, with_points, with_labels)

    def __repr__(self) -> str:
        return (
            f"Kitti360Source(root={str(self.layout.root)!r}, split={self.split!r}, frames={len(self)}, "
            f"label_root={self.layout.label_root!r}, cache={self.cache is not None})"
        )

    def __getitem__(self, index: int) -> dict:
        drive, frame = self.frames[int(index)]
        if not self.with_labels:
            labels = np.zeros(self.layout.grid_shape, np.uint8)
        elif self.cache is not None:
            labels = self.cache[int(index)]
        elif self.layout.label_root is not None:
            labels = self.layout.load_preprocessed(drive, frame)
        else:
            labels = self.layout.load_target(drive, frame)
        points = self.layout.load_points(drive, frame, self.nonfinite_points) if self.with_points else None
        seq = int(drive.split("_drive_")[1][:4])
        return _record(labels, points, index=int(index), sequence=seq, frame_id=int(frame))


class GeneratorSource:
    """Source over a callable ``index -> record`` (in-memory generation, e.g. synthetic scenes).

    Args:
      fn: picklable callable (module-level function or ``functools.partial``) returning a dict with
        ``labels`` (X, Y, Z) uint8 and ``points`` (N, 4) float32, or an object with those attributes.
      num_records: dataset length.
      name: used in ``repr`` (grain checks the repr when restoring a state), default ``repr(fn)``.
    """

    def __init__(self, fn: Callable[[int], Any], num_records: int, *, name: str | None = None) -> None:
        if int(num_records) <= 0:
            raise ValueError(f"num_records: expected a positive int, got {num_records}")
        self.fn = fn
        self.num_records = int(num_records)
        self.name = name if name is not None else repr(fn)

    def __len__(self) -> int:
        return self.num_records

    def __repr__(self) -> str:
        return f"GeneratorSource({self.name}, num_records={self.num_records})"

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        out = self.fn(index)
        get = out.get if isinstance(out, dict) else lambda k, d=None: getattr(out, k, d)
        labels = get("labels")
        if labels is None:
            raise ValueError(f"{self!r}: record {index} has no 'labels'")
        return _record(labels, get("points"), index=index, sequence=-1, frame_id=index)


def _synthetic_record(index: int, *, seed: int, kwargs: tuple) -> dict:
    from voxdet_jax.data.synthetic import generate_scene

    scene = generate_scene(seed + index, **dict(kwargs))
    return {"labels": scene.labels, "points": scene.points}


def synthetic_source(num_records: int, *, seed: int = 0, **generate_kwargs: Any) -> GeneratorSource:
    """:class:`GeneratorSource` of ``voxdet_jax.data.synthetic.generate_scene(seed + index, **generate_kwargs)``."""
    kw = tuple(sorted(generate_kwargs.items()))
    fn = functools.partial(_synthetic_record, seed=int(seed), kwargs=kw)
    return GeneratorSource(fn, num_records, name=f"synthetic(seed={seed}, {dict(kw)})")


# ----------------------------------------------------------------------------------------------------------------
# Config and transforms


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Input pipeline settings.

    Attributes:
      batch_size: per-process batch size B.
      max_points: fixed P per sample (sampling without replacement above, padding below).
      point_cloud_range: metric range of the grid ``(x_min, y_min, z_min, x_max, y_max, z_max)``.
      occ_size: label grid (X, Y, Z) the model sees (after ``label_downsample``).
      coarse_ratio: label voxels per feature voxel (feature grid = ``occ_size // coarse_ratio``).
      label_downsample: LMSCNet downsampling factor applied to source labels (1 = none; 2 for a
        128x128x16 preset read from 256x256x32 files).
      keep_full_labels: with ``label_downsample > 1``, also yield the labels as read, ``labels_full`` (for
        scoring at the dataset's grid; validation only, they are ``label_downsample**3`` times larger).
      flip_y: augmentation (training only): each record mirrored left-right (:func:`voxdet_jax.data.lidar.mirror_y`
        about the centre of ``point_cloud_range``'s y interval) with probability 1/2, drawn from grain's per-record
        rng (deterministic, like the point sampling).
      shuffle, seed, num_epochs: sampler (``num_epochs=None`` = repeat forever).
      drop_remainder: drop the last incomplete batch (keeps shapes static).
      worker_count, worker_buffer_size: grain multiprocessing (0 = in the main process). With workers, each
        worker batches its own share of the sampled records, so batch composition depends on
        ``worker_count`` (each record's content does not); a state restores only at the same worker count.
      read_threads, prefetch_buffer_size: grain ``ReadOptions`` per process (grain's defaults, 16 threads and
        500 records read ahead, would hold ~1 GB of full-size labels; these are small on purpose).
      shard_by_jax_process: give each JAX process its own shard (multi-host).
    """

    batch_size: int = 1
    max_points: int = 65536
    point_cloud_range: tuple[float, ...] = POINT_CLOUD_RANGE
    occ_size: tuple[int, int, int] = GRID_SHAPE
    coarse_ratio: int = 2
    label_downsample: int = 1
    keep_full_labels: bool = False
    flip_y: bool = False
    shuffle: bool = True
    seed: int = 0
    num_epochs: int | None = None
    drop_remainder: bool = True
    worker_count: int = 0
    worker_buffer_size: int = 1
    read_threads: int = 2
    prefetch_buffer_size: int = 8
    shard_by_jax_process: bool = False

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {self.batch_size}")
        if self.max_points is None or self.max_points < 1:
            raise ValueError(f"max_points: expected a positive int, got {self.max_points}")
        if self.label_downsample < 1:
            raise ValueError(f"label_downsample: expected >= 1, got {self.label_downsample}")
        grid_geometry(self.point_cloud_range, self.occ_size, self.coarse_ratio)  # validates


class _PrepareLabels(grain.transforms.Map):
    """Downsample (optional) and check the shape."""

    def __init__(self, config: PipelineConfig) -> None:
        self.config = config

    def map(self, element: dict) -> dict:
        cfg = self.config
        el = dict(element)
        labels = np.asarray(el["labels"])
        if labels.dtype != np.uint8:
            if not np.issubdtype(labels.dtype, np.integer) or labels.min() < 0 or labels.max() > 255:
                raise ValueError(f"record {int(el['index'])}: labels must be integers in 0..255, got {labels.dtype}")
            labels = labels.astype(np.uint8)
        if cfg.label_downsample > 1:
            if cfg.keep_full_labels:
                el["labels_full"] = labels
            labels = downsample_labels(labels, cfg.label_downsample)
        if labels.shape != tuple(cfg.occ_size):
            raise ValueError(
                f"record {int(el['index'])}: labels have shape {labels.shape} after downsampling by "
                f"{cfg.label_downsample}, expected occ_size {tuple(cfg.occ_size)}"
            )
        el["labels"] = labels
        return el


class _RandomFlipY(grain.transforms.RandomMap):
    """Mirror the record left-right with probability 1/2 (``PipelineConfig.flip_y``)."""

    def __init__(self, config: PipelineConfig) -> None:
        self.config = config

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        if rng.random() < 0.5:
            return element
        el = dict(element)
        el["labels"], el["points"] = mirror_y(el["labels"], el.get("points"), self.config.point_cloud_range)
        return el


class _PreprocessPoints(grain.transforms.RandomMap):
    """VoxDet-L point preprocessing to ``max_points`` (rng from grain, per record)."""

    def __init__(self, config: PipelineConfig) -> None:
        self.config = config

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        cfg = self.config
        el = dict(element)
        pts = el.pop("points", None)
        if pts is None:
            pts = np.zeros((0, 4), np.float32)
        out = preprocess_points(
            pts,
            max_points=cfg.max_points,
            rng=rng,
            point_cloud_range=cfg.point_cloud_range,
            occ_size=cfg.occ_size,
            coarse_ratio=cfg.coarse_ratio,
        )
        el.update(out)
        return el


_watching_parent = False
_watch_lock = threading.Lock()


def exit_with_parent() -> None:
    """In a ``multiprocessing`` child: end this process (``os._exit(1)``) as soon as its parent process is gone.

    A daemon thread waits on the parent's sentinel (a pipe the parent holds open while it lives, so a ``kill -9``
    of the parent wakes it too; a parent already gone ends the process at once). Idempotent; does nothing in a
    process that multiprocessing did not start.
    """
    global _watching_parent
    parent = multiprocessing.parent_process()
    with _watch_lock:
        if _watching_parent or parent is None:
            return
        _watching_parent = True

    def watch() -> None:
        parent.join()  # returns once the parent has exited
        os._exit(1)

    threading.Thread(target=watch, name="voxdet-exit-with-parent", daemon=True).start()


class _ExitWithParent(grain.transforms.Map):
    """First operation of a pipeline with workers (operations run in the workers): :func:`exit_with_parent`."""

    def map(self, element: dict) -> dict:
        exit_with_parent()
        return element


def make_operations(config: PipelineConfig) -> list:
    """The grain operations of the pipeline: (with workers) exit with the parent, (``flip_y``) the random mirror,
    labels, points, then ``Batch``."""
    return [
        *([_ExitWithParent()] if config.worker_count > 0 else []),
        *([_RandomFlipY(config)] if config.flip_y else []),
        _PrepareLabels(config),
        _PreprocessPoints(config),
        grain.transforms.Batch(config.batch_size, drop_remainder=config.drop_remainder),
    ]


def make_data_loader(source: Any, config: PipelineConfig) -> grain.DataLoader:
    """A ``grain.DataLoader`` over ``source`` with the pipeline's sampler and operations."""
    shard = (
        grain.sharding.ShardByJaxProcess(drop_remainder=True)
        if config.shard_by_jax_process
        else grain.sharding.NoSharding()
    )
    sampler = grain.samplers.IndexSampler(
        num_records=len(source),
        shard_options=shard,
        shuffle=config.shuffle,
        num_epochs=config.num_epochs,
        seed=config.seed,
    )
    return grain.DataLoader(
        data_source=source,
        sampler=sampler,
        operations=make_operations(config),
        worker_count=config.worker_count,
        worker_buffer_size=config.worker_buffer_size,
        read_options=grain.ReadOptions(
            num_threads=config.read_threads, prefetch_buffer_size=config.prefetch_buffer_size
        ),
    )


class InputPipeline:
    """Iterable of batches (see the module docstring for the keys) with checkpointable state.

    ``for batch in pipe`` / ``next(pipe)``; ``pipe.iterator_state()`` -> JSON-able dict;
    ``pipe.restore(state)`` continues from it (a fresh pipeline built with the same source and config).
    """

    def __init__(self, source: Any, config: PipelineConfig = PipelineConfig()) -> None:
        self.source = source
        self.config = config
        self.loader = make_data_loader(source, config)
        self._it: Any = None

    def __iter__(self) -> InputPipeline:
        if self._it is None:
            self._it = iter(self.loader)
        return self

    def __len__(self) -> int:
        """Batches of a finite pipeline (``num_epochs`` set) read in one process; ``TypeError`` when unknown
        (endless, sharded by JAX process, or several workers, whose batch count depends on the worker split)."""
        cfg = self.config
        if cfg.num_epochs is None or cfg.shard_by_jax_process or cfg.worker_count > 1:
            raise TypeError(f"this pipeline has no known length ({cfg.num_epochs=}, {cfg.worker_count=})")
        records = len(self.source) * cfg.num_epochs
        return records // cfg.batch_size if cfg.drop_remainder else -(-records // cfg.batch_size)

    def __next__(self) -> dict[str, np.ndarray]:
        if self._it is None:
            self._it = iter(self.loader)
        return next(self._it)

    def iterator_state(self) -> dict[str, Any]:
        """``{"grain": <grain iterator state, str>, "config": <asdict(config)>}`` (JSON-serialisable)."""
        if self._it is None:
            self._it = iter(self.loader)
        raw = self._it.get_state()
        return {"grain": raw.decode() if isinstance(raw, bytes) else raw, "config": _config_json(self.config)}

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from a state returned by :meth:`iterator_state` (raises ``ValueError`` on a config mismatch)."""
        saved = _with_added_keys(_without_removed_keys(state.get("config")))
        if saved is not None and saved != _config_json(self.config):
            raise ValueError(
                f"state: saved with pipeline config {saved}, this pipeline has {_config_json(self.config)}"
            )
        self._it = iter(self.loader)
        raw = state["grain"]
        self._it.set_state(raw.encode() if isinstance(raw, str) else raw)

    def save_state(self, path: str | os.PathLike) -> Path:
        """Write :meth:`iterator_state` as JSON (atomic)."""
        from voxdet_jax.io_utils import atomic_write_text

        return atomic_write_text(path, json.dumps(self.iterator_state()))

    def load_state(self, path: str | os.PathLike) -> None:
        """:meth:`restore` from a JSON file written by :meth:`save_state`."""
        self.restore(json.loads(Path(path).read_text()))


def _config_json(config: PipelineConfig) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config)))


# PipelineConfig fields of earlier releases, with the value that meant "labels as read" (host-side targets are gone)
_REMOVED_FIELDS = {"voxnt": "off", "gt_refine": False, "car_class": 1, "car_scale_filter_max": 30}


# PipelineConfig fields added since earlier releases, with the value a state saved before them meant
_ADDED_FIELDS = {"keep_full_labels": False, "flip_y": False}


def _with_added_keys(saved: dict[str, Any] | None) -> dict[str, Any] | None:
    """A saved config with the fields added since its release at the value they had then."""
    return None if saved is None else {**_ADDED_FIELDS, **saved}


def _without_removed_keys(saved: dict[str, Any] | None) -> dict[str, Any] | None:
    """A saved config without the removed fields (a state of an earlier release restores if it used none)."""
    if saved is None:
        return None
    used = {k: saved[k] for k, off in _REMOVED_FIELDS.items() if k in saved and saved[k] != off}
    if used:
        raise ValueError(f"state: saved with host-side targets {used}, which this release computes on device only")
    return {k: v for k, v in saved.items() if k not in _REMOVED_FIELDS}
