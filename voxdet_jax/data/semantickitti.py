"""SemanticKITTI semantic-scene-completion files: readers and (atomic) writers for the official layout.

Layout (``shared/spec/semantickitti_format.md`` §1)::

    ROOT/sequences/SS/calib.txt, poses.txt
    ROOT/sequences/SS/image_2/NNNNNN.png           left colour camera (camera model, voxdet_jax.data.camera)
    ROOT/sequences/SS/velodyne/NNNNNN.bin          float32 (N, 4) x, y, z, remission
    ROOT/sequences/SS/labels/NNNNNN.label          uint32 per point (semantic = & 0xFFFF, instance = >> 16)
    ROOT/sequences/SS/voxels/NNNNNN.bin|.invalid|.occluded   1 bit per voxel, 262,144 bytes
    ROOT/sequences/SS/voxels/NNNNNN.label          uint16 raw id per voxel, 4,194,304 bytes
    ROOT/sequences/SS/voxels/NNNNNN.inst           uint16 instance id per voxel, 0 = none (synthetic trees only)
    DEPTH/sequences/SS/NNNNNN.npy                  stereo depth, float32 (H0, W0) metres (DEPTH = ROOT/depth)

``ROOT`` is the folder holding ``sequences/`` (the official ``dataset/`` folder). Every per-voxel file is C-order
``[x, y, z]`` with z fastest (flat index ``(i * 256 + j) * 32 + k``). Bit files store voxel ``n`` in byte
``n // 8`` at bit ``7 - n % 8`` (first voxel = most significant bit), i.e. ``numpy.packbits`` with the default
big bit order; a bit is 1 where the value is > 0. SSC files exist for every 5th scan (the frame list is the
glob of ``voxels/*.bin``).

Training target (MonoScene / VoxDet / CGFormer ``tools/preprocess.py``): ``target = remap_lut[raw]``, then
``target[invalid == 1] = 255`` -> :func:`make_target` / :meth:`SemanticKittiLayout.load_target`, uint8
``(256, 256, 32)``.

Every reader checks the file size first and raises ``ValueError`` naming the file, the expected and the found
size (truncated downloads are the common failure); a missing file or folder raises ``FileNotFoundError`` naming
it. Every writer goes through :mod:`voxdet_jax.io_utils` (temp file + rename).
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from voxdet_jax.choices import NONFINITE_POINTS, check_choice
from voxdet_jax.data import labels as _labels
from voxdet_jax.io_utils import atomic_write_bytes, atomic_write_text

GRID_SHAPE: tuple[int, int, int] = (256, 256, 32)
"""Voxel grid (X, Y, Z) of the SSC files."""
VOXEL_SIZE: float = 0.2
"""Voxel edge in metres."""
VOX_ORIGIN: tuple[float, float, float] = (0.0, -25.6, -2.0)
"""Metric position of the corner of voxel (0, 0, 0), velodyne frame."""
POINT_CLOUD_RANGE: tuple[float, float, float, float, float, float] = (0.0, -25.6, -2.0, 51.2, 25.6, 4.4)
"""(x_min, y_min, z_min, x_max, y_max, z_max) covered by the grid (VoxDet ``point_cloud_range``)."""
FRAME_STRIDE: int = 5
"""SSC files are written for every 5th scan."""

SPLITS: Mapping[str, tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"),
    "val": ("08",),
    "test": ("11", "12", "13", "14", "15", "16", "17", "18", "19", "20", "21"),
}
"""The standard splits (semantic-kitti.yaml). VoxDet's own ``val`` and ``test`` are both 08 and its
``test_submit`` is 11-21; use ``SPLITS["val"]`` / ``SPLITS["test"]`` for those."""

CALIB_KEYS: tuple[str, ...] = ("P0", "P1", "P2", "P3", "Tr")

_STEM_RE = re.compile(r"^\d{6}$")


# ----------------------------------------------------------------------------------------------------------------
# Bit packing


def _check_shape(shape: Sequence[int], name: str = "shape") -> tuple[int, ...]:
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) <= 0:
        raise ValueError(f"{name}: expected 3 positive ints (X, Y, Z), got {shape}")
    return shape


def pack_bits(volume: np.ndarray) -> np.ndarray:
    """Pack a voxel volume into the official 1-bit format.

    Args:
      volume: any-shaped array (normally ``(X, Y, Z)``); a voxel's bit is 1 where its value is > 0. The number
        of voxels must be a multiple of 8.

    Returns:
      uint8 ``(volume.size // 8,)``, first voxel (C order) in the most significant bit of byte 0.

    Official counterpart: the voxelizer's ``pack`` (inverse of semantic-kitti-api ``SSCDataset.unpack``).
    """
    volume = np.asarray(volume)
    if volume.size % 8:
        raise ValueError(f"volume: number of voxels must be a multiple of 8, got {volume.size} ({volume.shape})")
    return np.packbits((volume > 0).reshape(-1), bitorder="big")


def unpack_bits(packed: np.ndarray, shape: Sequence[int] = GRID_SHAPE) -> np.ndarray:
    """Unpack 1-bit voxels (first voxel = MSB) to a uint8 0/1 volume of ``shape`` (C order ``[x, y, z]``).

    Official counterpart: semantic-kitti-api ``SSCDataset.unpack`` + ``reshape(256, 256, 32)``.
    """
    shape = _check_shape(shape)
    packed = np.asarray(packed, dtype=np.uint8).reshape(-1)
    n = int(np.prod(shape))
    if packed.size * 8 != n:
        raise ValueError(f"packed: expected {n // 8} bytes for a {shape} grid, got {packed.size}")
    return np.unpackbits(packed, bitorder="big").reshape(shape)


# ----------------------------------------------------------------------------------------------------------------
# Raw file helpers


def _read_exact(path: str | os.PathLike, expected_bytes: int, what: str) -> bytes:
    """Read a whole file and check its size, naming the file and both sizes in the error."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file {str(path)!r} not found")
    size = path.stat().st_size
    if size != expected_bytes:
        kind = "truncated" if size < expected_bytes else "too large"
        raise ValueError(f"{what} file {str(path)!r} is {kind}: expected {expected_bytes} bytes, found {size} bytes")
    return path.read_bytes()


def read_bitfile(path: str | os.PathLike, shape: Sequence[int] = GRID_SHAPE) -> np.ndarray:
    """Read a 1-bit voxel file (``.bin`` input occupancy, ``.invalid``, ``.occluded``).

    Returns:
      uint8 ``shape`` (default ``(256, 256, 32)``) of 0/1, C order ``[x, y, z]``.

    Raises ``ValueError`` if the file is not exactly ``prod(shape) / 8`` bytes (262,144 for the full grid).
    """
    shape = _check_shape(shape)
    n = int(np.prod(shape))
    if n % 8:
        raise ValueError(f"shape: number of voxels must be a multiple of 8, got {shape}")
    data = _read_exact(path, n // 8, f"1-bit voxel ({shape} grid)")
    return unpack_bits(np.frombuffer(data, np.uint8), shape)


def write_bitfile(path: str | os.PathLike, volume: np.ndarray) -> Path:
    """Write ``volume > 0`` as a 1-bit voxel file (atomic). ``volume``: ``(X, Y, Z)``, any dtype."""
    volume = np.asarray(volume)
    if volume.ndim != 3:
        raise ValueError(f"volume: expected shape (X, Y, Z), got {volume.shape}")
    return atomic_write_bytes(path, pack_bits(volume).tobytes())


def read_label(path: str | os.PathLike, shape: Sequence[int] = GRID_SHAPE) -> np.ndarray:
    """Read a voxel ``.label`` file: uint16 little-endian raw ids, returns uint16 ``shape`` (C order).

    Works for ground-truth ``voxels/*.label`` and for ``predictions/*.label`` (same format). Raises
    ``ValueError`` unless the file is exactly ``2 * prod(shape)`` bytes (4,194,304 for the full grid).
    """
    shape = _check_shape(shape)
    n = int(np.prod(shape))
    data = _read_exact(path, 2 * n, f"uint16 voxel label ({shape} grid)")
    return np.frombuffer(data, "<u2").astype(np.uint16).reshape(shape)


def write_label(path: str | os.PathLike, raw: np.ndarray) -> Path:
    """Write raw ids ``(X, Y, Z)`` as a uint16 little-endian voxel ``.label`` file (atomic).

    ``raw`` must be an integer array with values in 0..65535 (raw SemanticKITTI ids, not learning ids; use
    :func:`voxdet_jax.data.labels.learning_to_raw` first).
    """
    raw = np.asarray(raw)
    if raw.ndim != 3:
        raise ValueError(f"raw: expected shape (X, Y, Z), got {raw.shape}")
    if not np.issubdtype(raw.dtype, np.integer):
        raise ValueError(f"raw: expected an integer array, got dtype {raw.dtype}")
    if raw.size and (int(raw.min()) < 0 or int(raw.max()) > 0xFFFF):
        raise ValueError(f"raw: values must fit uint16, got range [{raw.min()}, {raw.max()}]")
    return atomic_write_bytes(path, np.ascontiguousarray(raw, dtype="<u2").tobytes())


MAX_INSTANCE_ID: int = 0xFFFF
"""Largest instance id a ``.inst`` file holds (uint16)."""


def read_instances(path: str | os.PathLike, grid_shape: Sequence[int] = GRID_SHAPE) -> np.ndarray:
    """Read a voxel instance file ``voxels/NNNNNN.inst`` (issue 21; not part of the SemanticKITTI release).

    Format: uint16 little-endian, one value per voxel in the order of ``.label`` (flat C order of ``(X, Y, Z)``,
    z fastest), ``0`` = no instance; ids are unique within the frame across classes (an id is one object of one
    class). Written by :func:`write_instances` (the synthetic benchmark, :func:`voxdet_jax.data.synthetic.save_frame`).

    Returns:
      int32 ``grid_shape`` (default ``(256, 256, 32)``).

    Raises ``FileNotFoundError`` naming the file when it is missing, ``ValueError`` naming it unless it is exactly
    ``2 * prod(grid_shape)`` bytes. No torch counterpart (the panoptic benchmarks store per-point instance ids in
    ``labels/*.label``; voxel-level ids are new here).
    """
    shape = _check_shape(grid_shape, "grid_shape")
    n = int(np.prod(shape))
    data = _read_exact(path, 2 * n, f"uint16 voxel instance ({shape} grid)")
    return np.frombuffer(data, "<u2").astype(np.int32).reshape(shape)


def write_instances(path: str | os.PathLike, instances: np.ndarray) -> Path:
    """Write instance ids ``(X, Y, Z)`` (integers in ``0 .. 65535``, 0 = none) as a uint16 ``.inst`` file (atomic).

    ``ValueError`` for another rank, a non-integer dtype or ids that do not fit uint16 (negative or > 65535).
    """
    instances = np.asarray(instances)
    if instances.ndim != 3:
        raise ValueError(f"instances: expected shape (X, Y, Z), got {instances.shape}")
    if not np.issubdtype(instances.dtype, np.integer):
        raise ValueError(f"instances: expected an integer array, got dtype {instances.dtype}")
    if instances.size and (int(instances.min()) < 0 or int(instances.max()) > MAX_INSTANCE_ID):
        raise ValueError(
            f"instances: ids must fit uint16 (0 .. {MAX_INSTANCE_ID}), got range [{instances.min()}, {instances.max()}]"
        )
    return atomic_write_bytes(path, np.ascontiguousarray(instances, dtype="<u2").tobytes())


MAX_POINT_RANGE: float = 1.0e4
"""Metres: a velodyne coordinate beyond this is not a LiDAR return (used to tell float64 files from float32)."""


def read_points(path: str | os.PathLike) -> np.ndarray:
    """Read ``velodyne/NNNNNN.bin``: float32 little-endian rows (x, y, z, remission) -> float32 ``(N, 4)``.

    Raises ``ValueError`` naming the file if the size is not a multiple of 16 bytes (a truncated file), or if
    the file is float64 rows: a size that is a multiple of 32 bytes fits both layouts, so there the values
    decide -- read as float32, a float64 file gives twice the points with coordinates beyond
    :data:`MAX_POINT_RANGE` (the halves of each double), while read as float64 it gives plausible ones.
    """
    path = Path(path)
    size = scan_size(path)
    data = np.fromfile(path, dtype=np.uint8)
    points = data.view("<f4").astype(np.float32, copy=False).reshape(-1, 4)
    if size and size % 32 == 0 and _beyond_range(points).any():
        as64 = data.view("<f8").reshape(-1, 4)
        if np.isfinite(as64).all() and not _beyond_range(as64).any():
            raise ValueError(
                f"velodyne point file {str(path)!r} holds float64 rows: read as float32 (x, y, z, remission) it "
                f"gives {len(points)} points with coordinates up to {float(np.nanmax(np.abs(points[:, :3]))):.3g} "
                f"m, read as float64 {len(as64)} points within {MAX_POINT_RANGE:g} m; write it with "
                "points.astype(np.float32).tofile(...)"
            )
    return points


def scan_size(path: Path) -> int:
    """The byte size of the velodyne file ``path``, checked by size alone (nothing decoded): ``FileNotFoundError``
    when it is missing, ``ValueError`` naming it when the size is not a multiple of 16 (4 float32 per point)."""
    if not path.is_file():
        raise FileNotFoundError(f"velodyne point file {str(path)!r} not found")
    size = path.stat().st_size
    if size % 16:
        raise ValueError(
            f"velodyne point file {str(path)!r} is truncated or corrupt: {size} bytes is not a multiple of "
            "16 (4 float32 per point)"
        )
    return size


def _beyond_range(points: np.ndarray) -> np.ndarray:
    """Rows whose x, y or z is beyond :data:`MAX_POINT_RANGE` (infinities included, NaN not)."""
    with np.errstate(invalid="ignore"):
        return (np.abs(points[:, :3]) > MAX_POINT_RANGE).any(axis=1)


def finite_points(points: np.ndarray, nonfinite: str, source: str) -> np.ndarray:
    """``points`` (N, 4) without the rows whose x, y, z or remission is NaN or infinite, by the ``nonfinite`` rule.

    ``"drop"``: such rows are removed and counted, with a ``UserWarning`` naming ``source`` (the file) and the
    count; ``"error"``: a ``ValueError`` naming ``source``. A file without such rows is returned as is. (The
    official crop drops non-finite x, y, z silently and keeps a non-finite remission, which then turns the whole
    frame's features into NaN.)
    """
    check_choice("nonfinite", nonfinite, NONFINITE_POINTS)
    bad = ~np.isfinite(points).all(axis=1)
    n_bad = int(bad.sum())
    if not n_bad:
        return points
    what = f"{source}: {n_bad} of {len(points)} points have a non-finite x, y, z or remission"
    if nonfinite == "error":
        raise ValueError(f"{what} (data.nonfinite_points='error'; 'drop' drops them)")
    warnings.warn(f"{what}; dropped them (data.nonfinite_points='drop')", UserWarning, stacklevel=2)
    return points[~bad]


def write_points(path: str | os.PathLike, points: np.ndarray) -> Path:
    """Write float32 ``(N, 4)`` points (x, y, z, remission) as a velodyne ``.bin`` (atomic)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points: expected shape (N, 4), got {points.shape}")
    return atomic_write_bytes(path, np.ascontiguousarray(points, dtype="<f4").tobytes())


def read_point_labels(path: str | os.PathLike, num_points: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read per-point ``labels/NNNNNN.label`` (uint32): returns ``(semantic uint16 (N,), instance uint16 (N,))``.

    ``semantic = value & 0xFFFF`` (raw id), ``instance = value >> 16``. With ``num_points`` the size is checked.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"point label file {str(path)!r} not found")
    size = path.stat().st_size
    if size % 4 or (num_points is not None and size != 4 * num_points):
        exp = f"{4 * num_points} bytes" if num_points is not None else "a multiple of 4 bytes"
        raise ValueError(f"point label file {str(path)!r}: expected {exp}, found {size} bytes")
    v = np.fromfile(path, dtype="<u4")
    return (v & 0xFFFF).astype(np.uint16), (v >> 16).astype(np.uint16)


def write_point_labels(path: str | os.PathLike, semantic: np.ndarray, instance: np.ndarray | None = None) -> Path:
    """Write per-point labels ``(instance << 16) | semantic`` as uint32 (atomic)."""
    semantic = np.asarray(semantic).reshape(-1).astype(np.uint32)
    inst = np.zeros_like(semantic) if instance is None else np.asarray(instance).reshape(-1).astype(np.uint32)
    if inst.shape != semantic.shape:
        raise ValueError(f"instance: expected shape {semantic.shape}, got {inst.shape}")
    return atomic_write_bytes(path, ((inst << 16) | (semantic & 0xFFFF)).astype("<u4").tobytes())


# ----------------------------------------------------------------------------------------------------------------
# calib.txt / poses.txt


def _pad44(m34: np.ndarray) -> np.ndarray:
    m = np.eye(4, dtype=np.float64)
    m[:3, :4] = m34.reshape(3, 4)
    return m


def read_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read ``calib.txt``: returns ``{"P0".."P3", "Tr": float64 (4, 4)}`` (3x4 row-major padded with [0 0 0 1]).

    Like the MonoScene / VoxDet readers it stops at the first blank line. Raises ``ValueError`` naming the file
    if a line does not hold 12 numbers or one of P0..P3, Tr is missing.
    Derived quantities: ``lidar2img = P2 @ Tr``, ``K = P2[:3, :3]``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {str(path)!r} not found")
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            break
        key, _, rest = line.partition(":")
        try:
            vals = np.array([float(v) for v in rest.split()], np.float64)
        except ValueError as e:
            raise ValueError(f"calibration file {str(path)!r} line {lineno}: {e}") from None
        if vals.size != 12:
            raise ValueError(
                f"calibration file {str(path)!r} line {lineno} ({key.strip()!r}): expected 12 numbers, "
                f"found {vals.size}"
            )
        out[key.strip()] = _pad44(vals)
    missing = [k for k in CALIB_KEYS if k not in out]
    if missing:
        raise ValueError(f"calibration file {str(path)!r}: missing {missing} (expected {list(CALIB_KEYS)})")
    return out


def write_calib(path: str | os.PathLike, calib: Mapping[str, np.ndarray]) -> Path:
    """Write ``calib.txt`` (atomic): one ``KEY: 12 floats`` line per P0..P3, Tr (3x4 or 4x4 matrices)."""
    lines = []
    for k in CALIB_KEYS:
        if k not in calib:
            raise ValueError(f"calib: missing key {k!r} (expected {list(CALIB_KEYS)})")
        m = np.asarray(calib[k], np.float64)
        if m.shape not in ((3, 4), (4, 4)):
            raise ValueError(f"calib[{k!r}]: expected shape (3, 4) or (4, 4), got {m.shape}")
        lines.append(f"{k}: " + " ".join(f"{v:.12e}" for v in m[:3, :4].reshape(-1)))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """Read ``poses.txt`` (one 3x4 row-major cam0 pose per scan) -> float64 ``(N, 4, 4)``.

    Raises ``ValueError`` naming the file and line when a line does not hold 12 numbers."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"poses file {str(path)!r} not found")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        vals = line.split()
        if len(vals) != 12:
            raise ValueError(f"poses file {str(path)!r} line {lineno}: expected 12 numbers, found {len(vals)}")
        try:
            rows.append(_pad44(np.array([float(v) for v in vals], np.float64)))
        except ValueError as e:
            raise ValueError(f"poses file {str(path)!r} line {lineno}: {e}") from None
    return np.stack(rows) if rows else np.zeros((0, 4, 4))


def write_poses(path: str | os.PathLike, poses: np.ndarray) -> Path:
    """Write ``(N, 3, 4)`` or ``(N, 4, 4)`` poses as ``poses.txt`` (atomic)."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"poses: expected shape (N, 3, 4) or (N, 4, 4), got {poses.shape}")
    text = "".join(" ".join(f"{v:.12e}" for v in p[:3, :4].reshape(-1)) + "\n" for p in poses)
    return atomic_write_text(path, text)


def poses_in_velodyne(poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """cam0 poses -> velodyne poses: ``Tr^-1 @ P @ Tr`` (semantic-kitti-api / voxelizer convention)."""
    tr = np.asarray(tr, np.float64)
    return np.linalg.inv(tr) @ np.asarray(poses, np.float64) @ tr


# ----------------------------------------------------------------------------------------------------------------
# Targets


def make_target(
    raw_label: np.ndarray,
    invalid: np.ndarray | None,
    labelset: _labels.LabelSet | str = _labels.SEMANTIC_KITTI,
    *,
    source: str | os.PathLike | None = None,
) -> np.ndarray:
    """Training / evaluation target: ``remap_lut[raw]``, then ``target[invalid == 1] = 255``.

    Args:
      raw_label: uint16 ``(X, Y, Z)`` raw ids (``voxels/*.label``).
      invalid: 0/1 ``(X, Y, Z)`` (``voxels/*.invalid``) or None.
      labelset: class table (SemanticKITTI by default).
      source: the ``.label`` file ``raw_label`` was read from, named in errors (raw ids ``>= 359``).

    Returns:
      uint8 ``(X, Y, Z)``: learning ids ``0..C-1`` or 255.

    Official counterpart: ``tools/preprocess.py`` (MonoScene / VoxDet / CGFormer); their ``_1_1.npy`` is the
    same values as float32.
    """
    target = remap_label_file(raw_label, labelset, source)
    if invalid is not None:
        invalid = np.asarray(invalid)
        if invalid.shape != target.shape:
            raise ValueError(f"invalid: expected shape {target.shape}, got {invalid.shape}")
        target = np.where(invalid == 1, np.uint8(_labels.IGNORE), target)
    return target


def remap_label_file(raw: np.ndarray, labelset: _labels.LabelSet | str, source: str | os.PathLike | None) -> np.ndarray:
    """:func:`voxdet_jax.data.labels.remap_raw_to_learning` whose error names the file ``source`` (if given)."""
    try:
        return _labels.remap_raw_to_learning(raw, labelset)
    except ValueError as err:
        if source is None:
            raise
        ls = _labels.get_labelset(labelset)
        raw = np.asarray(raw)
        bad = np.unique(raw[(raw < 0) | (raw >= ls.remap_lut.size)])[:10].tolist() if raw.dtype.kind in "iu" else []
        if not bad:
            raise ValueError(f"voxel label file {str(source)!r}: {err}") from None
        raise ValueError(
            f"voxel label file {str(source)!r} holds raw ids {bad} outside 0..{ls.remap_lut.size - 1} of the "
            f"{ls.name} remap LUT (not {ls.name} raw ids: another dataset's or learning-id-shifted labels, or "
            "a corrupt file)"
        ) from None


# ----------------------------------------------------------------------------------------------------------------
# Layout


def sequence_name(seq: int | str) -> str:
    """``8`` / ``"8"`` / ``"08"`` -> ``"08"``."""
    s = str(seq)
    if not s.isdigit():
        raise ValueError(f"sequence: expected a number like '08', got {seq!r}")
    return f"{int(s):02d}"


class SemanticKittiLayout:
    """Paths and readers for a SemanticKITTI tree (real or synthetic).

    Args:
      root: the folder holding ``sequences/`` (``ROOT/sequences/SS/...``).
      grid_shape: voxel grid of the files (default ``(256, 256, 32)``).
      labelset: class table used by :meth:`load_target`.

    Picklable (it only stores paths), so grain workers can hold it.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        grid_shape: Sequence[int] = GRID_SHAPE,
        labelset: _labels.LabelSet | str = _labels.SEMANTIC_KITTI,
    ) -> None:
        self.root = Path(root)
        self.grid_shape = _check_shape(grid_shape, "grid_shape")
        self.labelset = _labels.get_labelset(labelset)

    def __repr__(self) -> str:
        return f"SemanticKittiLayout(root={str(self.root)!r}, grid_shape={self.grid_shape})"

    # paths
    def sequence_dir(self, seq: int | str) -> Path:
        return self.root / "sequences" / sequence_name(seq)

    def voxel_path(self, seq: int | str, frame: str | int, ext: str) -> Path:
        """``sequences/SS/voxels/NNNNNN.<ext>`` with ext in ``bin, label, invalid, occluded`` (and ``inst``)."""
        return self.sequence_dir(seq) / "voxels" / f"{frame_name(frame)}.{ext}"

    def velodyne_path(self, seq: int | str, frame: str | int) -> Path:
        return self.sequence_dir(seq) / "velodyne" / f"{frame_name(frame)}.bin"

    def point_label_path(self, seq: int | str, frame: str | int) -> Path:
        """``sequences/SS/labels/NNNNNN.label`` (per-point uint32 labels, SemanticKITTI's segmentation task)."""
        return self.sequence_dir(seq) / "labels" / f"{frame_name(frame)}.label"

    def calib_path(self, seq: int | str) -> Path:
        return self.sequence_dir(seq) / "calib.txt"

    def image_path(self, seq: int | str, frame: str | int, camera: int = 2) -> Path:
        """``sequences/SS/image_<camera>/NNNNNN.png`` (2 = the left colour camera VoxDet-C reads, 3 = right)."""
        return self.sequence_dir(seq) / f"image_{int(camera)}" / f"{frame_name(frame)}.png"

    def stereo_depth_path(self, seq: int | str, frame: str | int, root: str | os.PathLike | None = None) -> Path:
        """``DEPTH/sequences/SS/NNNNNN.npy``, the stereo depth map (the official ``stereo_depth_root``, a folder
        apart from the dataset; default ``DEPTH = ROOT/depth``)."""
        base = self.root / "depth" if root is None else Path(root)
        return base / "sequences" / sequence_name(seq) / f"{frame_name(frame)}.npy"

    def poses_path(self, seq: int | str) -> Path:
        return self.sequence_dir(seq) / "poses.txt"

    # frame lists
    def sequences(self) -> list[str]:
        """Sequence folders present under ``ROOT/sequences`` (sorted)."""
        d = self.root / "sequences"
        if not d.is_dir():
            raise FileNotFoundError(f"SemanticKITTI folder {str(d)!r} not found (root must hold 'sequences/')")
        return sorted(p.name for p in d.iterdir() if p.is_dir() and p.name.isdigit())

    def frames(self, seq: int | str) -> list[str]:
        """Frame stems of ``sequences/SS/voxels/*.bin`` (the SSC frame list, every 5th scan), sorted."""
        d = self.sequence_dir(seq) / "voxels"
        if not d.is_dir():
            raise FileNotFoundError(f"voxel folder {str(d)!r} not found")
        return sorted(p.stem for p in d.glob("*.bin") if _STEM_RE.match(p.stem))

    def frame_list(self, split_or_sequences: str | Iterable[int | str]) -> list[tuple[str, str]]:
        """``[(sequence, frame), ...]`` for a split name (``train``/``val``/``test``) or explicit sequences.

        With a split name, sequences of the split that are absent on disk are skipped only if at least one
        exists (a synthetic tree may hold a subset); explicit sequences must all exist.
        """
        if isinstance(split_or_sequences, str) and not split_or_sequences.isdigit():
            if split_or_sequences not in SPLITS:
                raise ValueError(f"split: expected one of {sorted(SPLITS)} or sequences, got {split_or_sequences!r}")
            present = set(self.sequences())
            seqs = [s for s in SPLITS[split_or_sequences] if s in present]
            if not seqs:
                raise FileNotFoundError(
                    f"no sequence of split {split_or_sequences!r} {list(SPLITS[split_or_sequences])} under "
                    f"{str(self.root / 'sequences')!r}"
                )
        else:
            items = [split_or_sequences] if isinstance(split_or_sequences, str) else split_or_sequences
            seqs = [sequence_name(s) for s in items]
        return [(s, f) for s in seqs for f in self.frames(s)]

    def check_frames(
        self, frames: Iterable[tuple[str, str]], *, labels: bool = True, points: bool = True
    ) -> dict[str, list[Path]]:
        """Check the files of ``frames`` by stat only (no read): what a reader would refuse, up front.

        Raises ``FileNotFoundError`` / ``ValueError`` naming the first bad file: with ``labels`` a missing
        ``voxels/NNNNNN.label`` or one that is not 2 bytes per voxel, a missing ``.invalid`` or one that is not
        1 bit per voxel; with ``points`` a missing ``velodyne/NNNNNN.bin`` or one whose size is not a multiple of
        16 bytes. Returns what is readable but suspicious, for the caller to warn about: ``{"empty_scans": [...]
        (0-point velodyne files), "bad_occupancy": [...] (voxels/NNNNNN.bin not 1 bit per voxel; the LiDAR model
        does not read them)}``.
        """
        x, y, z = self.grid_shape
        label_bytes, bit_bytes = x * y * z * 2, x * y * z // 8
        grid = f"{x}x{y}x{z}"
        empty_scans: list[Path] = []
        bad_occupancy: list[Path] = []
        for seq, frame in frames:
            if labels:
                label = self.voxel_path(seq, frame, "label")
                if not label.is_file():
                    raise FileNotFoundError(f"label file {str(label)!r} missing")
                if label.stat().st_size != label_bytes:
                    raise ValueError(
                        f"{str(label)!r} has {label.stat().st_size} bytes, expected {label_bytes} (uint16 per voxel "
                        f"of a {grid} grid): truncated or another grid"
                    )
                invalid = self.voxel_path(seq, frame, "invalid")
                if not invalid.is_file() or invalid.stat().st_size != bit_bytes:
                    what = (
                        "missing" if not invalid.is_file() else f"{invalid.stat().st_size} bytes, expected {bit_bytes}"
                    )
                    raise ValueError(f"{str(invalid)!r} {what} (1 bit per voxel of a {grid} grid)")
            if points:
                scan = self.velodyne_path(seq, frame)
                if scan_size(scan) == 0:
                    empty_scans.append(scan)
            occ = self.voxel_path(seq, frame, "bin")
            if occ.stat().st_size != bit_bytes:
                bad_occupancy.append(occ)
        return {"empty_scans": empty_scans, "bad_occupancy": bad_occupancy}

    # readers
    def load_input_occupancy(self, seq: int | str, frame: str | int) -> np.ndarray:
        """``voxels/NNNNNN.bin`` -> uint8 0/1 ``grid_shape``."""
        return read_bitfile(self.voxel_path(seq, frame, "bin"), self.grid_shape)

    def load_raw_label(self, seq: int | str, frame: str | int) -> np.ndarray:
        """``voxels/NNNNNN.label`` -> uint16 raw ids ``grid_shape``."""
        return read_label(self.voxel_path(seq, frame, "label"), self.grid_shape)

    def load_invalid(self, seq: int | str, frame: str | int) -> np.ndarray:
        """``voxels/NNNNNN.invalid`` -> uint8 0/1 ``grid_shape``."""
        return read_bitfile(self.voxel_path(seq, frame, "invalid"), self.grid_shape)

    def load_occluded(self, seq: int | str, frame: str | int) -> np.ndarray:
        """``voxels/NNNNNN.occluded`` -> uint8 0/1 ``grid_shape``."""
        return read_bitfile(self.voxel_path(seq, frame, "occluded"), self.grid_shape)

    def load_instances(self, seq: int | str, frame: str | int) -> np.ndarray:
        """``voxels/NNNNNN.inst`` -> int32 instance ids ``grid_shape`` (:func:`read_instances`)."""
        return read_instances(self.voxel_path(seq, frame, "inst"), self.grid_shape)

    def load_target(self, seq: int | str, frame: str | int) -> np.ndarray:
        """Remapped target with invalid -> 255: uint8 ``grid_shape`` (see :func:`make_target`)."""
        return make_target(self.load_raw_label(seq, frame), self.load_invalid(seq, frame), self.labelset,
                           source=self.voxel_path(seq, frame, "label"))  # fmt: skip

    def load_points(self, seq: int | str, frame: str | int, nonfinite: str = "drop") -> np.ndarray:
        """``velodyne/NNNNNN.bin`` -> float32 ``(N, 4)`` (:func:`read_points`); rows with a NaN / infinite value are
        dropped with a warning or refused (``nonfinite``, see :func:`finite_points`).

        When the scan's per-point ``labels/NNNNNN.label`` exists (4 bytes per point), its point count must match:
        ``ValueError`` naming both files otherwise.
        """
        path = self.velodyne_path(seq, frame)
        points = read_points(path)
        per_point = self.point_label_path(seq, frame)
        if per_point.is_file() and per_point.stat().st_size != 4 * len(points):
            n = per_point.stat().st_size / 4
            raise ValueError(
                f"velodyne point file {str(path)!r} holds {len(points)} float32 points but its per-point labels "
                f"{str(per_point)!r} have {n:g} (4 bytes each): one of them is truncated or of another scan"
            )
        return finite_points(points, nonfinite, str(path))

    def load_calib(self, seq: int | str) -> dict[str, np.ndarray]:
        return read_calib(self.calib_path(seq))

    def load_poses(self, seq: int | str) -> np.ndarray:
        return read_poses(self.poses_path(seq))

    # writers
    def write_frame(
        self,
        seq: int | str,
        frame: str | int,
        *,
        raw_label: np.ndarray | None = None,
        invalid: np.ndarray | None = None,
        occupancy: np.ndarray | None = None,
        occluded: np.ndarray | None = None,
        points: np.ndarray | None = None,
        instances: np.ndarray | None = None,
    ) -> None:
        """Write any of a frame's files in the official formats (each atomically); ``instances`` goes to
        ``voxels/NNNNNN.inst`` (:func:`write_instances`)."""
        for arr, name in ((raw_label, "raw_label"), (invalid, "invalid"), (occupancy, "occupancy"),
                          (occluded, "occluded"), (instances, "instances")):  # fmt: skip
            if arr is not None and tuple(np.shape(arr)) != self.grid_shape:
                raise ValueError(f"{name}: expected shape {self.grid_shape}, got {np.shape(arr)}")
        if raw_label is not None:
            write_label(self.voxel_path(seq, frame, "label"), raw_label)
        if invalid is not None:
            write_bitfile(self.voxel_path(seq, frame, "invalid"), invalid)
        if occupancy is not None:
            write_bitfile(self.voxel_path(seq, frame, "bin"), occupancy)
        if occluded is not None:
            write_bitfile(self.voxel_path(seq, frame, "occluded"), occluded)
        if points is not None:
            write_points(self.velodyne_path(seq, frame), points)
        if instances is not None:
            write_instances(self.voxel_path(seq, frame, "inst"), instances)


def frame_name(frame: str | int) -> str:
    """``5`` / ``"5"`` / ``"000005"`` -> ``"000005"``."""
    s = str(frame)
    if not s.isdigit():
        raise ValueError(f"frame: expected a number like '000005', got {frame!r}")
    return f"{int(s):06d}"
