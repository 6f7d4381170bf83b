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

Camera batches (``config.camera_input_size = (H, W)`` set; spec §2.1) hold no ``points`` / ``grid_ind`` /
``point_mask``; instead (``N = 1`` camera, :func:`voxdet_jax.data.camera.camera_inputs`):

================  ==========================  ===========================================================
key               shape / dtype               meaning
================  ==========================  ===========================================================
``img``           ``(B, H, W, 3)`` float32    the left image resized / cropped to ``(H, W)``, ImageNet-normalised
                                              (ColorJitter first with ``config.color_jitter``)
``rots``          ``(B, 1, 3, 3)`` float32    camera -> lidar rotation (``inverse(Tr)[:3, :3]``)
``trans``         ``(B, 1, 3)`` float32       camera -> lidar translation (``inverse(Tr)[:3, 3]``)
``intrins``       ``(B, 1, 4, 4)`` float32    ``P2`` (4x4)
``post_rots``     ``(B, 1, 3, 3)`` float32    ``diag(r, r, 1)``, ``r`` the resize factor
``post_trans``    ``(B, 1, 3)`` float32       ``(-crop_w, -crop_h, 0)``
``bda``           ``(B, 4, 4)`` float32       identity (no BEV augmentation)
``stereo_depth``  ``(B, H, W)`` float32       stereo depth through the same resize / crop, metres (0 = none)
``gt_depths``     ``(B, H, W)`` float32       (``config.depth_targets``) sparse LiDAR depth, 0 = no point
``gt_semantics``  ``(B, H, W)`` uint8         (``config.depth_targets``) the point's learning id, 255 = none
================  ==========================  ===========================================================

plus ``labels`` (and ``labels_full``), ``index``, ``sequence``, ``frame_id`` as above.

With ``config.with_instances`` the batches also hold ``instances`` ``(B, X, Y, Z)`` int32: the ground-truth
instance ids (0 = none) on the model's label grid, downsampled with the labels
(:func:`voxdet_jax.data.lidar.downsample_instances`: per block the majority id of the voxels of the block's label;
0 wherever ``labels`` is 0 or 255) and mirrored with them by ``flip_y``. They come from ``voxels/*.inst``
(:class:`SemanticKittiSource` with ``with_instances``) or a generator's ``"instances"``
(:func:`voxdet_jax.data.scene_bank.generate_with_instances`, :func:`synthetic_source` with ``with_instances``).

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
* :class:`SemanticKittiCameraSource` / :class:`Kitti360CameraSource` - the same records plus the raw camera frame
  (``image``, ``stereo_depth_raw``, ``P2``, ``Tr``; :mod:`voxdet_jax.data.camera`), with ``point_labels`` when
  the points are read for the depth-pretraining targets.
* :class:`GeneratorSource` - any picklable callable ``index -> dict(labels=(X,Y,Z) uint8, points=(N,4) float32)``
  (or an object with ``.labels`` / ``.points``, e.g. ``voxdet_jax.data.synthetic.generate_scene``'s result);
  :func:`synthetic_source` wraps ``generate_scene(seed + index, ...)``. The raw camera fields
  (:data:`CAMERA_RECORD_KEYS`) a generator returns are kept.

Transforms (pure NumPy, in workers): label downsampling (LMSCNet rule, small presets), LiDAR preprocessing to a
fixed P (grain ``RandomMap``: the sampling rng is derived by grain from the seed and the record, so each record's
content is deterministic and independent of worker count; batch composition does depend on ``worker_count``);
with a camera config instead of the LiDAR preprocessing the camera transform (a ``RandomMap`` too: the colour
jitter is drawn from grain's per-record rng, so it is reproducible and resumes with the iterator state) and,
with ``depth_targets``, the LiDAR-projected depth / semantic maps.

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
from voxdet_jax.data import camera as _camera
from voxdet_jax.data import labels as _labels
from voxdet_jax.data.lidar import downsample_instances, downsample_labels, grid_geometry, mirror_y, preprocess_points
from voxdet_jax.data.semantickitti import (
    GRID_SHAPE,
    POINT_CLOUD_RANGE,
    SemanticKittiLayout,
    finite_points,
    read_point_labels,
    read_points,
)

BATCH_KEYS: tuple[str, ...] = ("points", "grid_ind", "point_mask", "labels", "index", "sequence", "frame_id")
"""Keys of every LiDAR batch."""

CAMERA_BATCH_KEYS: tuple[str, ...] = (
    "img", "rots", "trans", "intrins", "post_rots", "post_trans", "bda", "stereo_depth",
    "labels", "index", "sequence", "frame_id",
)  # fmt: skip
"""Keys of every camera batch (``PipelineConfig.camera_input_size`` set)."""
DEPTH_TARGET_KEYS: tuple[str, ...] = ("gt_depths", "gt_semantics")
"""Added to camera batches by ``PipelineConfig.depth_targets``."""

CAMERA_FRAME_KEYS: tuple[str, ...] = ("image", "stereo_depth_raw", "P2", "Tr")
"""The raw camera frame a camera record carries (COMMON interface; :func:`voxdet_jax.data.camera.camera_inputs`)."""
CAMERA_RECORD_KEYS: tuple[str, ...] = (*CAMERA_FRAME_KEYS, "point_labels")
"""Record fields besides labels / points that sources keep for the camera transform."""
INSTANCES_KEY: str = "instances"
"""Record / batch field of the ground-truth instance ids (``PipelineConfig.with_instances``)."""


# ----------------------------------------------------------------------------------------------------------------
# Sources


def _record(
    labels: np.ndarray, points: np.ndarray | None, *, index: int, sequence: int, frame_id: int,
    camera: dict | None = None,
) -> dict:  # fmt: skip
    rec = {
        "labels": np.asarray(labels),
        "index": np.int64(index),
        "sequence": np.int32(sequence),
        "frame_id": np.int32(frame_id),
    }
    if points is not None:
        rec["points"] = np.asarray(points, np.float32)
    for key, value in (camera or {}).items():
        if value is not None:
            rec[key] = np.asarray(value)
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
      with_instances: also read the ground-truth instance ids ``voxels/*.inst`` (int32 ``instances``,
        :func:`voxdet_jax.data.semantickitti.read_instances`; synthetic trees have them, the SemanticKITTI
        release does not). Needs ``with_labels``.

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
        with_instances: bool = False,
    ) -> None:
        check_choice("nonfinite_points", nonfinite_points, NONFINITE_POINTS)
        if with_instances and not with_labels:
            raise ValueError("with_instances: needs with_labels=True (the ids belong to the ground truth)")
        self.layout = SemanticKittiLayout(root, grid_shape=grid_shape, labelset=labelset)
        self.nonfinite_points = nonfinite_points
        self.with_instances = bool(with_instances)
        _init_frames(self, root, split, cache_dir, with_points, with_labels)
        # every frame's files by stat now, so a missing or truncated one fails here, before a run writes anything
        self.layout.check_frames(self.frames, labels=with_labels and self.cache is None, points=with_points)
        if self.with_instances:
            _check_instance_files(self.layout, self.frames)

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return (
            f"SemanticKittiSource(root={str(self.layout.root)!r}, split={self.split!r}, frames={len(self)}, "
            f"grid_shape={self.layout.grid_shape}, cache={self.cache is not None}"
            + (", instances=True)" if self.with_instances else ")")
        )

    def __getitem__(self, index: int) -> dict:
        return self._read(index, points=self.with_points)

    def _read(self, index: int, *, points: bool) -> dict:
        seq, frame = self.frames[int(index)]
        if not self.with_labels:
            labels = np.zeros(self.layout.grid_shape, np.uint8)
        elif self.cache is not None:
            labels = self.cache[int(index)]
        else:
            labels = self.layout.load_target(seq, frame)
        scan = self.layout.load_points(seq, frame, self.nonfinite_points) if points else None
        rec = _record(labels, scan, index=int(index), sequence=int(seq), frame_id=int(frame))
        if getattr(self, "with_instances", False):
            rec[INSTANCES_KEY] = self.layout.load_instances(seq, frame)
        return rec


def _check_instance_files(layout: SemanticKittiLayout, frames) -> None:
    """Every frame's ``voxels/NNNNNN.inst`` by stat: ``FileNotFoundError`` / ``ValueError`` naming the first
    missing or wrong-size one."""
    expected = 2 * int(np.prod(layout.grid_shape))
    for seq, frame in frames:
        path = layout.voxel_path(seq, frame, "inst")
        if not path.is_file():
            raise FileNotFoundError(
                f"instance file {str(path)!r} not found: instance ids (with_instances, train.voxnt_target="
                "'instance') need voxels/*.inst next to every .label (voxdet-jax synth writes them; the "
                "SemanticKITTI release has none)"
            )
        if path.stat().st_size != expected:
            raise ValueError(
                f"instance file {str(path)!r} has {path.stat().st_size} bytes, expected {expected} (uint16 per "
                f"voxel of a {'x'.join(map(str, layout.grid_shape))} grid): truncated or another grid"
            )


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


def _check_camera_files(src, image_path, depth_path) -> None:
    """Every frame's image and stereo depth file by stat (``FileNotFoundError`` naming the first missing one)."""
    for seq, frame in src.frames:
        for path, what in ((image_path(seq, frame), "camera image"), (depth_path(seq, frame), "stereo depth")):
            if not path.is_file():
                raise FileNotFoundError(
                    f"{what} file {str(path)!r} (frame {_camera.frame_label(seq, frame)}) not found"
                )


class SemanticKittiCameraSource(SemanticKittiSource):
    """:class:`SemanticKittiSource` records plus the raw camera frame (camera model, spec §2.1).

    Args (besides :class:`SemanticKittiSource`'s):
      stereo_depth_root: folder holding ``sequences/SS/FFFFFF.npy`` (the official ``stereo_depth_root``; default
        ``ROOT/depth``).
      with_points: read ``velodyne/*.bin`` (only for the depth-pretraining targets; off by default).
      with_point_labels: with the points, also their per-point labels (default: ``with_points``), read from
        ``sequences/SS/labels/FFFFFF.label`` (the SemanticKITTI release) or, with ``point_label_root``, from
        ``point_label_root/SS/labels/FFFFFF.label`` (the official depth pretraining reads ``ROOT/lidarseg/SS/labels``);
        mapped to learning ids with the yaml ``learning_map`` as the official
        (:func:`voxdet_jax.data.camera.point_labels_to_learning`).

    Records add ``image`` uint8 ``(H0, W0, 3)``, ``stereo_depth_raw`` float32 ``(H0, W0)``, ``P2`` / ``Tr`` float64
    ``(4, 4)`` and (with point labels) ``point_labels`` uint8 ``(N,)``. ``calib.txt`` of every sequence is read
    and every frame's image and depth file checked by stat when the source is built, so a calibration without P2 /
    Tr or a missing file fails then, naming it; a truncated image or a depth map of another shape fails when the
    record is read (:func:`voxdet_jax.data.camera.read_semantickitti_frame`).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str | Sequence[str],
        *,
        stereo_depth_root: str | os.PathLike | None = None,
        grid_shape: Sequence[int] = GRID_SHAPE,
        labelset: _labels.LabelSet | str = _labels.SEMANTIC_KITTI,
        cache_dir: str | os.PathLike | None = None,
        with_points: bool = False,
        with_labels: bool = True,
        with_point_labels: bool | None = None,
        point_label_root: str | os.PathLike | None = None,
        nonfinite_points: str = "drop",
    ) -> None:
        super().__init__(root, split, grid_shape=grid_shape, labelset=labelset, cache_dir=cache_dir,
                         with_points=with_points, with_labels=with_labels, nonfinite_points=nonfinite_points)  # fmt: skip
        self.with_point_labels = bool(with_points if with_point_labels is None else with_point_labels)
        if self.with_point_labels and not with_points:
            raise ValueError("with_point_labels: needs with_points=True (the labels belong to the scan's points)")
        self.stereo_depth_root = None if stereo_depth_root is None else str(stereo_depth_root)
        self.point_label_root = None if point_label_root is None else str(point_label_root)
        self.calibs = {seq: self.layout.load_calib(seq) for seq in sorted({s for s, _ in self.frames})}
        depth = functools.partial(self.layout.stereo_depth_path, root=self.stereo_depth_root)
        _check_camera_files(self, self.layout.image_path, depth)
        if self.with_point_labels:
            for seq, frame in self.frames:
                if not self._point_label_path(seq, frame).is_file():
                    raise FileNotFoundError(
                        f"point label file {str(self._point_label_path(seq, frame))!r} (frame "
                        f"{_camera.frame_label(seq, frame)}) not found (needed for the depth-pretraining semantics)"
                    )

    def __repr__(self) -> str:
        return (
            f"SemanticKittiCameraSource(root={str(self.layout.root)!r}, split={self.split!r}, frames={len(self)}, "
            f"grid_shape={self.layout.grid_shape}, cache={self.cache is not None}, "
            f"stereo_depth_root={self.stereo_depth_root!r}, points={self.with_points}, "
            f"point_labels={self.with_point_labels}, point_label_root={self.point_label_root!r})"
        )

    def _point_label_path(self, seq: str, frame: str) -> Path:
        if self.point_label_root is None:
            return self.layout.point_label_path(seq, frame)
        return Path(self.point_label_root) / seq / "labels" / f"{int(frame):06d}.label"

    def _points_and_labels(self, seq: str, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """The scan and its learning-id labels, rows with a non-finite value dropped from both (or refused)."""
        scan = self.layout.velodyne_path(seq, frame)
        points = read_points(scan)
        label_file = self._point_label_path(seq, frame)
        try:
            semantic, _ = read_point_labels(label_file, len(points))
        except ValueError as err:
            raise ValueError(f"{err} (velodyne point file {str(scan)!r} holds {len(points)} points)") from None
        finite = np.isfinite(points).all(axis=1)
        points = finite_points(points, self.nonfinite_points, str(scan))
        learning = _camera.point_labels_to_learning(semantic, self.layout.labelset, source=str(label_file))
        return points, learning[finite]

    def __getitem__(self, index: int) -> dict:
        rec = self._read(index, points=self.with_points and not self.with_point_labels)  # else read with the labels
        seq, frame = self.frames[int(index)]
        cam = _camera.read_semantickitti_frame(
            self.layout, seq, frame, stereo_depth_root=self.stereo_depth_root, calib=self.calibs[seq]
        )
        if self.with_point_labels:
            rec["points"], cam["point_labels"] = self._points_and_labels(seq, frame)
        return {**rec, **cam}


class Kitti360CameraSource(Kitti360Source):
    """:class:`Kitti360Source` records plus the raw camera frame (spec §2.8: ``image_00/data_rect``, the hard-coded
    calibration, stereo depth under ``stereo_depth_root/sequences/<drive>/FFFFFF.npy``, default ``ROOT/depth``).

    ``with_points`` (off by default) reads the velodyne scan for the depth targets; KITTI-360 has no per-point
    labels in the official depth pretraining (``CreateDepthFromLiDAR`` reads none for it), so records have no
    ``point_labels`` and ``gt_semantics`` is all 255. Every frame's image and depth file is checked by stat when
    the source is built.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str | Sequence[str],
        *,
        stereo_depth_root: str | os.PathLike | None = None,
        label_root: str | os.PathLike | None = None,
        grid_shape: Sequence[int] = GRID_SHAPE,
        cache_dir: str | os.PathLike | None = None,
        with_points: bool = False,
        with_labels: bool = True,
        nonfinite_points: str = "drop",
    ) -> None:
        super().__init__(root, split, label_root=label_root, grid_shape=grid_shape, cache_dir=cache_dir,
                         with_points=with_points, with_labels=with_labels, nonfinite_points=nonfinite_points)  # fmt: skip
        self.stereo_depth_root = None if stereo_depth_root is None else str(stereo_depth_root)
        depth = functools.partial(self.layout.stereo_depth_path, root=self.stereo_depth_root)
        _check_camera_files(self, self.layout.image_path, depth)

    def __repr__(self) -> str:
        return (
            f"Kitti360CameraSource(root={str(self.layout.root)!r}, split={self.split!r}, frames={len(self)}, "
            f"label_root={self.layout.label_root!r}, cache={self.cache is not None}, "
            f"stereo_depth_root={self.stereo_depth_root!r}, points={self.with_points})"
        )

    def __getitem__(self, index: int) -> dict:
        rec = super().__getitem__(index)
        drive, frame = self.frames[int(index)]
        cam = _camera.read_kitti360_frame(self.layout, drive, frame, stereo_depth_root=self.stereo_depth_root)
        return {**rec, **cam}


class GeneratorSource:
    """Source over a callable ``index -> record`` (in-memory generation, e.g. synthetic scenes).

    Args:
      fn: picklable callable (module-level function or ``functools.partial``) returning a dict with
        ``labels`` (X, Y, Z) uint8 and ``points`` (N, 4) float32, or an object with those attributes; a camera
        generator adds the raw frame (:data:`CAMERA_RECORD_KEYS`: ``image``, ``stereo_depth_raw``, ``P2``, ``Tr``,
        optionally ``point_labels``), which the records keep, and so are a dict's ``"instances"`` ((X, Y, Z)
        integer ids, for ``PipelineConfig.with_instances``).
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
        camera = {k: get(k) for k in CAMERA_RECORD_KEYS}
        if isinstance(out, dict) and out.get(INSTANCES_KEY) is not None:
            camera[INSTANCES_KEY] = out[INSTANCES_KEY]
        return _record(labels, get("points"), index=index, sequence=-1, frame_id=index, camera=camera)


def _synthetic_record(index: int, *, seed: int, kwargs: tuple, instances: bool = False) -> dict:
    from voxdet_jax.data.synthetic import frame_instances, generate_scene

    scene = generate_scene(seed + index, **dict(kwargs))
    rec = {"labels": scene.labels, "points": scene.points}
    if instances:
        rec[INSTANCES_KEY] = frame_instances(scene)
    return rec


def synthetic_source(
    num_records: int, *, seed: int = 0, with_instances: bool = False, **generate_kwargs: Any
) -> GeneratorSource:
    """:class:`GeneratorSource` of ``voxdet_jax.data.synthetic.generate_scene(seed + index, **generate_kwargs)``;
    ``with_instances`` adds the scene's ``instances`` (:func:`voxdet_jax.data.synthetic.frame_instances`, what
    ``voxels/*.inst`` holds)."""
    kw = tuple(sorted(generate_kwargs.items()))
    if with_instances:
        fn = functools.partial(_synthetic_record, seed=int(seed), kwargs=kw, instances=True)
        return GeneratorSource(fn, num_records, name=f"synthetic(seed={seed}, {dict(kw)}, instances=True)")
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
      camera_input_size: ``(H, W)`` of the camera model's image (released ``(384, 1280)``, KITTI-360 ``(384,
        1408)``): records carry a raw camera frame (a camera source or generator) and go through
        :func:`voxdet_jax.data.camera.camera_inputs` instead of the LiDAR point preprocessing (camera batches: see
        the module docstring). None (default) = the LiDAR pipeline, unchanged.
      color_jitter: (camera, training only) the released ``ColorJitter(0.4, 0.4, 0.4)``, drawn from grain's
        per-record rng.
      depth_targets: (camera) add the LiDAR-projected ``gt_depths`` / ``gt_semantics`` of the depth pretraining
        (records need ``points``; ``point_labels`` for the semantics, else they are all 255).
      with_instances: add ``instances`` (int32 ``(B, X, Y, Z)``, the ground-truth instance ids on the label grid;
        module docstring); every record must carry them (``ValueError`` naming the record otherwise). Off by
        default: records' ids are dropped and the batches are unchanged.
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
    camera_input_size: tuple[int, int] | None = None
    color_jitter: bool = False
    depth_targets: bool = False
    with_instances: bool = False

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {self.batch_size}")
        if self.max_points is None or self.max_points < 1:
            raise ValueError(f"max_points: expected a positive int, got {self.max_points}")
        if self.label_downsample < 1:
            raise ValueError(f"label_downsample: expected >= 1, got {self.label_downsample}")
        grid_geometry(self.point_cloud_range, self.occ_size, self.coarse_ratio)  # validates
        if self.camera_input_size is not None:
            object.__setattr__(self, "camera_input_size", _camera.check_input_size(self.camera_input_size))
            if self.flip_y:
                raise ValueError(
                    "flip_y: not available with camera_input_size (it would mirror the labels, not the image)"
                )
        else:
            for name in ("color_jitter", "depth_targets"):
                if getattr(self, name):
                    raise ValueError(f"{name}: needs camera_input_size (a camera pipeline)")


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
        full = labels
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
        instances = el.pop(INSTANCES_KEY, None)
        if cfg.with_instances:
            if instances is None:
                raise ValueError(
                    f"record {int(el['index'])}: with_instances needs the ground-truth instance ids, and this record "
                    "has none (a SemanticKITTI-layout tree needs voxels/*.inst files, which voxdet-jax synth writes; "
                    "a generator must return 'instances')"
                )
            try:
                el[INSTANCES_KEY] = downsample_instances(full, instances, cfg.label_downsample, labels)
            except ValueError as err:
                raise ValueError(f"record {int(el['index'])}: {err}") from None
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
        if el.get(INSTANCES_KEY) is not None:
            el[INSTANCES_KEY] = mirror_y(el[INSTANCES_KEY], None)[0]
        return el


class _PreprocessPoints(grain.transforms.RandomMap):
    """VoxDet-L point preprocessing to ``max_points`` (rng from grain, per record)."""

    def __init__(self, config: PipelineConfig) -> None:
        self.config = config

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        cfg = self.config
        el = {k: v for k, v in element.items() if k not in CAMERA_RECORD_KEYS}  # a camera record read for LiDAR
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


class _CameraInputs(grain.transforms.RandomMap):
    """The raw camera frame -> the camera record (:func:`voxdet_jax.data.camera.camera_inputs`; the colour jitter
    from grain's per-record rng) and, with ``depth_targets``, the LiDAR depth / semantic maps; the raw frame,
    ``points`` and ``point_labels`` leave the record."""

    def __init__(self, config: PipelineConfig) -> None:
        self.config = config

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        cfg = self.config
        el = dict(element)
        missing = [k for k in CAMERA_FRAME_KEYS if k not in el]
        if missing:
            raise ValueError(
                f"record {int(el['index'])}: a camera pipeline (camera_input_size={cfg.camera_input_size}) needs the "
                f"raw camera fields {list(CAMERA_FRAME_KEYS)}, missing {missing} (use a camera source or generator)"
            )
        cam = _camera.camera_inputs(
            el.pop("image"), el.pop("stereo_depth_raw"), el.pop("P2"), el.pop("Tr"), cfg.camera_input_size,
            train=cfg.color_jitter, jitter_rng=rng, color_jitter=_camera.COLOR_JITTER if cfg.color_jitter else None,
        )  # fmt: skip
        points, point_labels = el.pop("points", None), el.pop("point_labels", None)
        if cfg.depth_targets:
            if points is None:
                raise ValueError(f"record {int(el['index'])}: depth_targets needs the scan's points (with_points=True)")
            el["gt_depths"], el["gt_semantics"] = _camera.lidar_depth_targets(
                points, point_labels, cam["rots"], cam["trans"], cam["intrins"], cam["post_rots"], cam["post_trans"],
                cfg.camera_input_size,
            )  # fmt: skip
        el.update(cam)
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
    labels, points (camera: the camera transform instead), then ``Batch``."""
    camera = config.camera_input_size is not None
    return [
        *([_ExitWithParent()] if config.worker_count > 0 else []),
        *([_RandomFlipY(config)] if config.flip_y else []),
        _PrepareLabels(config),
        _CameraInputs(config) if camera else _PreprocessPoints(config),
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
_ADDED_FIELDS = {
    "keep_full_labels": False,
    "flip_y": False,
    "camera_input_size": None,
    "color_jitter": False,
    "depth_targets": False,
    "with_instances": False,
}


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
