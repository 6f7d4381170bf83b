"""SSCBench-KITTI-360: layout, splits, hard-coded calibration and its label preprocessing
(``semantickitti_format.md`` §3, ``official_voxdet.md`` §2.8 / §9.2).

Layout::

    ROOT/data_2d_raw/2013_05_28_drive_00XX_sync/image_00/data_rect/NNNNNN.png   (376 x 1408)
    ROOT/data_2d_raw/2013_05_28_drive_00XX_sync/voxels/NNNNNN.bin|.label|.invalid  (no .occluded)
    ROOT/data_3d_raw/2013_05_28_drive_00XX_sync/velodyne_points/data/NNNNNNNNNN.bin  (float32 N x 4)
    LABELS/2013_05_28_drive_00XX_sync/NNNNNN_1_1.npy     preprocessed targets (0..18 / 255)
    DEPTH/sequences/2013_05_28_drive_00XX_sync/NNNNNN.npy  stereo depth, float32 (376, 1408) (DEPTH = ROOT/depth)

Same 256 x 256 x 32 grid, 0.2 m, origin (0, -25.6, -2) as SemanticKITTI; every 5th frame; the frame list is the
glob of ``voxels/*.bin``. Classes: :data:`voxdet_jax.data.labels.KITTI360` (19, 0 = empty).

Preprocessing differs from SemanticKITTI (:func:`make_target`): SSCBench reads ``.invalid`` as **one byte per
voxel** (no unpacking) and **clears invalid wherever the raw label is non-zero**, then applies the remap LUT and
invalid -> 255. The spec marks the byte-per-voxel ``.invalid`` (and whether ``.bin`` is bit-packed) as inferred
from SSCBench code only, so :func:`read_voxel_mask` accepts either encoding and decides by file size
(2,097,152 bytes = one byte per voxel, 262,144 bytes = 1 bit per voxel MSB-first); any other size raises.

The velodyne file of SSC frame ``NNNNNN`` is assumed to be ``data_3d_raw/<drive>/velodyne_points/data/`` with the
same frame index written with 10 digits (KITTI-360's raw naming). VoxDet uses the points only for depth
supervision.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from voxdet_jax.data import labels as _labels
from voxdet_jax.data.npfile import load_npy
from voxdet_jax.data.semantickitti import (
    GRID_SHAPE,
    finite_points,
    read_label,
    read_points,
    remap_label_file,
    unpack_bits,
)

SPLITS: Mapping[str, tuple[str, ...]] = {
    "train": tuple(f"2013_05_28_drive_{d:04d}_sync" for d in (0, 2, 3, 4, 5, 7, 10)),
    "val": ("2013_05_28_drive_0006_sync",),
    "test": ("2013_05_28_drive_0009_sync",),
}
"""SSCBench splits. VoxDet's KITTI-360 configs use ``test`` (drive 0009) for both validation and test."""

IMAGE_SIZE: tuple[int, int] = (376, 1408)
"""(H, W) of ``image_00/data_rect``."""

# VoxDet / CGFormer ``KITTI360Dataset.read_calib`` (hard-coded: no calib file is read).
P2: np.ndarray = np.array(
    [[552.554261, 0.0, 682.049453, 0.0], [0.0, 552.554261, 238.769549, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1]],
    np.float64,
)
"""Left rectified camera projection (4x4)."""
P3: np.ndarray = P2.copy()
P3[0, 3] = -328.318735
"""Right rectified camera projection (4x4): P2 with ``P3[0, 3] = -328.318735`` (stereo baseline)."""
CAM2VELO: np.ndarray = np.array(
    [
        [0.04307104361, -0.08829286498, 0.995162929, 0.8043914418],
        [-0.999004371, 0.007784614041, 0.04392796942, 0.2993489574],
        [-0.01162548558, -0.9960641394, -0.08786966659, -0.1770225824],
        [0.0, 0.0, 0.0, 1.0],
    ],
    np.float64,
)
"""Fixed camera -> velodyne transform; ``Tr = inv(CAM2VELO)`` maps velodyne points into the camera frame."""

for _m in (P2, P3, CAM2VELO):
    _m.setflags(write=False)

_STEM_RE = re.compile(r"^\d{6}$")
NUM_VOXELS = int(np.prod(GRID_SHAPE))


def calib() -> dict[str, np.ndarray]:
    """The hard-coded calibration as 4x4 float64: ``{"P2", "P3", "Tr"}`` (``Tr = inv(CAM2VELO)``)."""
    return {"P2": P2.copy(), "P3": P3.copy(), "Tr": np.linalg.inv(CAM2VELO)}


def drive_name(drive: int | str) -> str:
    """``9`` / ``"09"`` / ``"0009"`` / ``"2013_05_28_drive_0009_sync"`` -> ``"2013_05_28_drive_0009_sync"``."""
    s = str(drive)
    if s.isdigit():
        return f"2013_05_28_drive_{int(s):04d}_sync"
    if re.fullmatch(r"\d{4}_\d{2}_\d{2}_drive_\d{4}_sync", s):
        return s
    raise ValueError(f"drive: expected a drive number or '2013_05_28_drive_00XX_sync', got {drive!r}")


def read_voxel_mask(
    path: str | os.PathLike, shape: Sequence[int] = GRID_SHAPE, *, encoding: str = "auto"
) -> np.ndarray:
    """Read a KITTI-360 ``.invalid`` / ``.bin`` voxel mask -> uint8 ``shape`` (0/1 for bit files; bytes as stored).

    Args:
      path: the file.
      shape: voxel grid.
      encoding: ``"bytes"`` (one uint8 per voxel, SSCBench's reading of ``.invalid``), ``"bits"`` (1 bit per
        voxel, first voxel = MSB, like SemanticKITTI) or ``"auto"`` (decide by file size).

    Raises ``ValueError`` naming the file and the accepted sizes when the size matches neither.
    """
    path = Path(path)
    shape = tuple(int(s) for s in shape)
    n = int(np.prod(shape))
    if not path.is_file():
        raise FileNotFoundError(f"voxel mask file {str(path)!r} not found")
    size = path.stat().st_size
    sizes = {"bytes": n, "bits": n // 8}
    if encoding == "auto":
        found = [k for k, v in sizes.items() if v == size]
        if not found:
            raise ValueError(
                f"voxel mask file {str(path)!r}: expected {n} bytes (one byte per voxel) or {n // 8} bytes "
                f"(1 bit per voxel) for a {shape} grid, found {size} bytes"
            )
        encoding = found[0]
    if encoding not in sizes:
        raise ValueError(f"encoding: expected 'auto', 'bytes' or 'bits', got {encoding!r}")
    if size != sizes[encoding]:
        raise ValueError(
            f"voxel mask file {str(path)!r} ({encoding}): expected {sizes[encoding]} bytes, found {size} bytes"
        )
    data = np.fromfile(path, np.uint8)
    if encoding == "bits":
        return unpack_bits(data, shape)
    return data.reshape(shape)


def make_target(
    raw_label: np.ndarray,
    invalid: np.ndarray | None,
    labelset: _labels.LabelSet | str = _labels.KITTI360,
    *,
    source: str | os.PathLike | None = None,
) -> np.ndarray:
    """SSCBench-KITTI-360 target: clear invalid where ``raw != 0``, ``remap_lut[raw]``, invalid -> 255.

    Args:
      raw_label: uint16 ``(X, Y, Z)`` raw ids (``voxels/*.label``).
      invalid: ``(X, Y, Z)`` uint8 (non-zero = invalid), or None.
      source: the ``.label`` file ``raw_label`` was read from, named in errors (raw ids ``>= 359``).

    Returns:
      uint8 ``(X, Y, Z)`` with values ``0..18`` or 255.

    Official counterpart: SSCBench ``label_preprocess`` for KITTI-360 (kitti360.yaml map).
    """
    raw_label = np.asarray(raw_label)
    target = remap_label_file(raw_label, labelset, source)
    if invalid is not None:
        invalid = np.asarray(invalid)
        if invalid.shape != raw_label.shape:
            raise ValueError(f"invalid: expected shape {raw_label.shape}, got {invalid.shape}")
        inv = (invalid != 0) & (raw_label == 0)
        target = np.where(inv, np.uint8(_labels.IGNORE), target)
    return target


class Kitti360Layout:
    """Paths and readers for an SSCBench-KITTI-360 tree.

    Args:
      root: the dataset root holding ``data_2d_raw/`` (and ``data_3d_raw/``).
      label_root: folder of preprocessed ``<drive>/NNNNNN_1_1.npy`` (VoxDet's ``ann_file``); needed only by
        :meth:`load_preprocessed` (no default location is guessed).
      grid_shape: voxel grid (default 256 x 256 x 32).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        label_root: str | os.PathLike | None = None,
        grid_shape: Sequence[int] = GRID_SHAPE,
        labelset: _labels.LabelSet | str = _labels.KITTI360,
    ) -> None:
        self.root = Path(root)
        self.label_root = None if label_root is None else Path(label_root)
        self.grid_shape = tuple(int(s) for s in grid_shape)
        self.labelset = _labels.get_labelset(labelset)

    def __repr__(self) -> str:
        return f"Kitti360Layout(root={str(self.root)!r}, label_root={self.label_root!r})"

    def voxel_dir(self, drive: int | str) -> Path:
        return self.root / "data_2d_raw" / drive_name(drive) / "voxels"

    def voxel_path(self, drive: int | str, frame: str | int, ext: str) -> Path:
        return self.voxel_dir(drive) / f"{int(frame):06d}.{ext}"

    def image_path(self, drive: int | str, frame: str | int, camera: int = 0) -> Path:
        return (
            self.root / "data_2d_raw" / drive_name(drive) / f"image_0{camera}" / "data_rect" / f"{int(frame):06d}.png"
        )

    def stereo_depth_path(self, drive: int | str, frame: str | int, root: str | os.PathLike | None = None) -> Path:
        """``DEPTH/sequences/<drive>/NNNNNN.npy``, the stereo depth map (official ``stereo_depth_root``; default
        ``DEPTH = ROOT/depth``)."""
        base = self.root / "depth" if root is None else Path(root)
        return base / "sequences" / drive_name(drive) / f"{int(frame):06d}.npy"

    def velodyne_path(self, drive: int | str, frame: str | int) -> Path:
        return self.root / "data_3d_raw" / drive_name(drive) / "velodyne_points" / "data" / f"{int(frame):010d}.bin"

    def preprocessed_path(self, drive: int | str, frame: str | int, scale: str = "1_1") -> Path:
        if self.label_root is None:
            raise ValueError("label_root: not set; pass Kitti360Layout(root, label_root=...) to read _1_1.npy")
        return self.label_root / drive_name(drive) / f"{int(frame):06d}_{scale}.npy"

    def frames(self, drive: int | str) -> list[str]:
        """Stems of ``data_2d_raw/<drive>/voxels/*.bin``, sorted."""
        d = self.voxel_dir(drive)
        if not d.is_dir():
            raise FileNotFoundError(f"KITTI-360 voxel folder {str(d)!r} not found")
        return sorted(p.stem for p in d.glob("*.bin") if _STEM_RE.match(p.stem))

    def frame_list(self, split_or_drives: str | Iterable[int | str]) -> list[tuple[str, str]]:
        """``[(drive, frame), ...]`` for ``train`` / ``val`` / ``test`` or explicit drives (all must exist)."""
        if isinstance(split_or_drives, str) and split_or_drives in SPLITS:
            drives = list(SPLITS[split_or_drives])
        elif isinstance(split_or_drives, str):
            drives = [drive_name(split_or_drives)]
        else:
            drives = [drive_name(d) for d in split_or_drives]
        return [(d, f) for d in drives for f in self.frames(d)]

    def load_raw_label(self, drive: int | str, frame: str | int) -> np.ndarray:
        return read_label(self.voxel_path(drive, frame, "label"), self.grid_shape)

    def load_invalid(self, drive: int | str, frame: str | int, *, encoding: str = "auto") -> np.ndarray:
        return read_voxel_mask(self.voxel_path(drive, frame, "invalid"), self.grid_shape, encoding=encoding)

    def load_input_occupancy(self, drive: int | str, frame: str | int, *, encoding: str = "auto") -> np.ndarray:
        return read_voxel_mask(self.voxel_path(drive, frame, "bin"), self.grid_shape, encoding=encoding)

    def load_target(self, drive: int | str, frame: str | int) -> np.ndarray:
        """Target from the raw voxel files with SSCBench's rules (:func:`make_target`), uint8 ``grid_shape``."""
        return make_target(self.load_raw_label(drive, frame), self.load_invalid(drive, frame), self.labelset,
                           source=self.voxel_path(drive, frame, "label"))  # fmt: skip

    def load_preprocessed(self, drive: int | str, frame: str | int, scale: str = "1_1") -> np.ndarray:
        """``LABELS/<drive>/NNNNNN_1_1.npy`` (what VoxDet trains on) as uint8, values checked to be 0..18/255.

        An unreadable file, one holding Python objects (refused for safety) or a wrong shape raise ``ValueError``
        naming it (:func:`voxdet_jax.data.npfile.load_npy`)."""
        path = self.preprocessed_path(drive, frame, scale)
        if not path.is_file():
            raise FileNotFoundError(f"preprocessed KITTI-360 label {str(path)!r} not found")
        arr = load_npy(path, "preprocessed KITTI-360 label")
        if scale == "1_1" and arr.shape != self.grid_shape:
            raise ValueError(f"preprocessed label {str(path)!r}: expected shape {self.grid_shape}, got {arr.shape}")
        vals = np.unique(arr)
        if not np.array_equal(vals, np.round(vals)):
            raise ValueError(f"preprocessed label {str(path)!r}: holds non-integer values")
        vals = vals.astype(np.int64)
        bad = vals[(vals != _labels.IGNORE) & ((vals < 0) | (vals >= self.labelset.num_classes))]
        if bad.size:
            raise ValueError(
                f"preprocessed label {str(path)!r}: values {bad[:10].tolist()} are not KITTI-360 ids 0..18/255 "
                "(labels made with the wrong map, SSCBench issue #9? regenerate with kitti360.yaml)"
            )
        return arr.astype(np.uint8)

    def load_points(self, drive: int | str, frame: str | int, nonfinite: str = "drop") -> np.ndarray:
        """``velodyne_points/data/NNNNNNNNNN.bin`` -> float32 ``(N, 4)`` (non-finite rows: see
        :func:`voxdet_jax.data.semantickitti.finite_points`)."""
        path = self.velodyne_path(drive, frame)
        return finite_points(read_points(path), nonfinite, str(path))
