"""VoxDet-L point preprocessing and LMSCNet-style label downsampling (host NumPy).

:func:`preprocess_points` reproduces ``LidarPointsPreProcess_SemanticKitti`` (``official_voxdet.md`` §1.1,
``semantickitti_format.md`` §4), all arithmetic in float32 like the torch code:

1. strict crop ``min < p < max`` on x, y, z (``point_cloud_range`` as float32; no minimum range);
2. ``grid_len = ((max - min) / occ_size) * coarse_ratio`` (0.4 m for the official 256x256x32 / ratio 2);
3. ``grid_ind = floor((xyz - min) / grid_len)`` as int32, (x, y, z) order, into the coarse grid
   ``occ_size // coarse_ratio`` (128x128x16);
4. 6 features ``[x - cx, y - cy, z - cz, x, y, remission]`` with ``c = (grid_ind + 0.5) * grid_len + min``.

The official pipeline keeps a variable number of points (batch size 1 per GPU). For static shapes under jit we
additionally bring every sample to exactly ``max_points`` points: random sampling without replacement (seeded
``rng``; the kept points stay in their original order) when there are more, zero padding plus
``point_mask = False`` when there are fewer. Padded rows have ``points = 0`` and ``grid_ind = 0``: consumers
must use ``point_mask`` (e.g. features to -inf before the scatter-max). The official encoder shuffles the points
first; that has no effect on its max-pool, so it is not reproduced. ``voxel_position_grid_coarse`` is unused by
the model and not produced.

:func:`downsample_labels` is LMSCNet's ``_downsample_label`` (MonoScene/VoxDet ``_1_2.npy``), vectorised.
:func:`mirror_y` is a training augmentation (not in the released code): a sample mirrored left-right.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from voxdet_jax.data.labels import IGNORE
from voxdet_jax.data.semantickitti import GRID_SHAPE, POINT_CLOUD_RANGE

NUM_POINT_FEATURES: int = 6


def grid_geometry(
    point_cloud_range: Sequence[float] = POINT_CLOUD_RANGE,
    occ_size: Sequence[int] = GRID_SHAPE,
    coarse_ratio: int = 2,
) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]]:
    """``(min_bound float32 (3,), grid_len float32 (3,), coarse grid shape)`` as the official code computes them.

    ``grid_len = ((max - min) / occ_size) * coarse_ratio`` in float32 (0.4 m for the defaults) and the coarse
    grid is ``occ_size // coarse_ratio`` (128, 128, 16).
    """
    pcr = np.asarray(point_cloud_range, np.float32)
    if pcr.shape != (6,):
        raise ValueError(f"point_cloud_range: expected 6 numbers (min xyz, max xyz), got shape {pcr.shape}")
    occ = np.asarray(occ_size)
    if occ.shape != (3,) or (occ <= 0).any():
        raise ValueError(f"occ_size: expected 3 positive ints, got {tuple(np.ravel(occ_size))}")
    if int(coarse_ratio) < 1 or (occ % int(coarse_ratio)).any():
        raise ValueError(f"coarse_ratio: must be >= 1 and divide occ_size {tuple(occ)}, got {coarse_ratio}")
    if not (pcr[3:] > pcr[:3]).all():
        raise ValueError(f"point_cloud_range: max must exceed min on every axis, got {tuple(pcr)}")
    min_bound = pcr[:3]
    grid_len = ((pcr[3:] - pcr[:3]) / occ.astype(np.float32)) * np.float32(coarse_ratio)
    coarse = tuple(int(s) // int(coarse_ratio) for s in occ)
    return min_bound, grid_len.astype(np.float32), coarse  # type: ignore[return-value]


def preprocess_points(
    points: np.ndarray,
    *,
    max_points: int | None,
    rng: np.random.Generator | int | None = None,
    point_cloud_range: Sequence[float] = POINT_CLOUD_RANGE,
    occ_size: Sequence[int] = GRID_SHAPE,
    coarse_ratio: int = 2,
) -> dict[str, np.ndarray]:
    """VoxDet-L point features and coarse grid indices, at a fixed number of points.

    Args:
      points: float32 ``(N, 4)`` (x, y, z, remission), velodyne frame (``velodyne/NNNNNN.bin``). Extra columns
        beyond 4 are ignored.
      max_points: P, the fixed output size. ``None`` keeps every point in the range (official behaviour;
        shapes then vary per sample).
      rng: ``numpy.random.Generator`` (or int seed) used only when more than P points are in range; required
        then.
      point_cloud_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)``.
      occ_size: label grid (X, Y, Z); the feature grid is ``occ_size // coarse_ratio``.
      coarse_ratio: label voxels per feature voxel along each axis.

    Returns:
      dict with ``points`` float32 ``(P, 6)`` ``[x-cx, y-cy, z-cz, x, y, remission]``, ``grid_ind`` int32
      ``(P, 3)`` (x, y, z) indices into the coarse grid, ``point_mask`` bool ``(P,)`` (False on padding).

    Raises:
      ValueError: a point in range with a NaN / infinite remission (the official code would propagate it into
        every feature of the frame; the file sources drop such points first, with a warning naming the file).
        NaN / infinite x, y, z fall outside the strict crop, as in the official code.

    Official counterpart: ``LidarPointsPreProcess_SemanticKitti`` (crop, grid_ind, features).
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 4:
        raise ValueError(f"points: expected shape (N, 4) float32, got {pts.shape} {pts.dtype}")
    if not np.issubdtype(pts.dtype, np.floating):
        raise ValueError(f"points: expected a float array, got dtype {pts.dtype}")
    if max_points is not None and int(max_points) <= 0:
        raise ValueError(f"max_points: expected a positive int or None, got {max_points}")
    pts = pts[:, :4].astype(np.float32, copy=False)
    min_bound, grid_len, coarse = grid_geometry(point_cloud_range, occ_size, coarse_ratio)
    max_bound = np.asarray(point_cloud_range, np.float32)[3:]

    xyz = pts[:, :3]
    keep = np.all((xyz > min_bound) & (xyz < max_bound), axis=1)
    pts = pts[keep]
    if not np.isfinite(pts[:, 3]).all():
        raise ValueError(
            f"points: {int((~np.isfinite(pts[:, 3])).sum())} of the {len(pts)} points in range have a non-finite "
            "remission (it would make every feature of the frame NaN); drop them first "
            "(voxdet_jax.data.semantickitti.finite_points)"
        )
    n = pts.shape[0]
    if max_points is not None and n > max_points:
        if rng is None:
            raise ValueError(
                f"rng: {n} points are in range but max_points={max_points}; pass a numpy Generator or seed to "
                "sample them"
            )
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        sel = np.sort(gen.choice(n, size=int(max_points), replace=False))
        pts = pts[sel]
        n = int(max_points)

    xyz = pts[:, :3]
    grid_ind = np.floor((xyz - min_bound) / grid_len).astype(np.int32)
    # Guard float32 edge cases (the spec checked values just below max never reach the end; keep it safe).
    np.clip(grid_ind, 0, np.asarray(coarse, np.int32) - 1, out=grid_ind)
    centre = (grid_ind.astype(np.float32) + np.float32(0.5)) * grid_len + min_bound
    feats = np.concatenate([xyz - centre, xyz[:, :2], pts[:, 3:4]], axis=1).astype(np.float32)

    p = n if max_points is None else int(max_points)
    out_points = np.zeros((p, NUM_POINT_FEATURES), np.float32)
    out_ind = np.zeros((p, 3), np.int32)
    mask = np.zeros((p,), bool)
    out_points[:n] = feats
    out_ind[:n] = grid_ind
    mask[:n] = True
    return {"points": out_points, "grid_ind": out_ind, "point_mask": mask}


def mirror_y(
    labels: np.ndarray, points: np.ndarray | None, point_cloud_range: Sequence[float] = POINT_CLOUD_RANGE
) -> tuple[np.ndarray, np.ndarray | None]:
    """One sample mirrored left-right: the label grid reversed along Y, each point's ``y`` reflected about the
    centre of the range's y interval (``y -> y_min + y_max - y``), so every point stays in the voxel it was in.

    Args:
      labels: ``(X, Y, Z)`` labels (any dtype, 255 kept).
      points: ``(N, C)`` with ``y`` in column 1 (``(x, y, z, remission)`` velodyne points), or ``None``.
      point_cloud_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` the label grid covers.

    Returns:
      ``(labels, points)`` new arrays (the inputs are not modified); ``points`` float32 (``None`` stays ``None``).
    """
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise ValueError(f"labels: expected shape (X, Y, Z), got {labels.shape}")
    flipped = np.ascontiguousarray(labels[:, ::-1, :])
    if points is None:
        return flipped, None
    pts = np.array(points, np.float32, copy=True)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points: expected shape (N, C >= 2), got {pts.shape}")
    pcr = np.asarray(point_cloud_range, np.float32)
    pts[:, 1] = (pcr[1] + pcr[4]) - pts[:, 1]
    return flipped, pts


def downsample_labels(labels: np.ndarray, factor: int = 2) -> np.ndarray:
    """LMSCNet-style label downsampling (the ``_1_2`` labels of MonoScene / VoxDet ``tools/preprocess.py``).

    For each ``factor``^3 block: if ``#0 + #255 > 0.95 * factor**3`` the block is 0 when ``#0 > #255`` and 255
    otherwise (ties -> 255); else it is the most frequent label among ``1..254`` (ties -> the smallest id,
    ``np.argmax(np.bincount(...))``). For factor 2 that means a block is empty/unknown only when all 8 voxels
    are 0/255, and one occupied voxel decides the block.

    Args:
      labels: integer ``(X, Y, Z)`` (uint8 learning ids with 255), each dim divisible by ``factor``; a leading
        batch dim ``(B, X, Y, Z)`` is also accepted.
      factor: block edge (1 returns a copy).

    Returns:
      uint8 ``(X/f, Y/f, Z/f)`` (or ``(B, ...)``).

    Official counterpart: LMSCNet ``_downsample_label`` (a Python loop over blocks; vectorised here).
    """
    labels = np.asarray(labels)
    if labels.ndim == 4:
        return np.stack([downsample_labels(x, factor) for x in labels])
    if labels.ndim != 3:
        raise ValueError(f"labels: expected shape (X, Y, Z) or (B, X, Y, Z), got {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels: expected an integer array, got dtype {labels.dtype}")
    f = int(factor)
    if f < 1 or any(s % f for s in labels.shape):
        raise ValueError(f"factor: must be >= 1 and divide labels.shape {labels.shape}, got {factor}")
    if labels.size and (int(labels.min()) < 0 or int(labels.max()) > 255):
        raise ValueError(f"labels: values must be in 0..255, got [{labels.min()}, {labels.max()}]")
    if f == 1:
        return labels.astype(np.uint8, copy=True)
    x, y, z = (s // f for s in labels.shape)
    blocks = labels.reshape(x, f, y, f, z, f).transpose(0, 2, 4, 1, 3, 5).reshape(x * y * z, f**3)
    blocks = blocks.astype(np.int64)
    n0 = (blocks == 0).sum(1)
    n255 = (blocks == IGNORE).sum(1)
    empty = (n0 + n255) > 0.95 * f**3
    out = np.where(n0 > n255, 0, IGNORE).astype(np.uint8)

    occ = (blocks > 0) & (blocks < IGNORE)
    if occ.any():
        k = int(blocks[occ].max()) + 1
        rows = np.broadcast_to(np.arange(blocks.shape[0])[:, None], blocks.shape)[occ]
        counts = np.bincount(rows * k + blocks[occ], minlength=blocks.shape[0] * k).reshape(-1, k)
        counts[:, 0] = -1  # never the majority "class" of an occupied block
        mode = counts.argmax(1).astype(np.uint8)
        out = np.where(empty, out, mode)
    return out.reshape(x, y, z)


def upsample_labels(volume: np.ndarray, factor: int) -> np.ndarray:
    """A model-grid volume ``(X, Y, Z)`` (classes, instance ids) -> ``(fX, fY, fZ)``, every voxel repeated
    ``factor`` times per axis: how ``voxdet-jax predict`` and ``instances`` bring a downsampled preset's output to
    the dataset's file grid (the device-side twin is :func:`voxdet_jax.train.step.upsample_prediction`).
    ``factor = 1`` returns the volume itself."""
    volume = np.asarray(volume)
    if volume.ndim != 3:
        raise ValueError(f"volume: expected shape (X, Y, Z), got {volume.shape}")
    f = int(factor)
    if f < 1:
        raise ValueError(f"factor: expected an integer >= 1, got {factor}")
    return volume if f == 1 else volume.repeat(f, 0).repeat(f, 1).repeat(f, 2)


def downsample_instances(
    labels_full: np.ndarray, instances: np.ndarray, factor: int = 2, labels_down: np.ndarray | None = None
) -> np.ndarray:
    """Instance ids on the grid of :func:`downsample_labels`, consistent with the downsampled labels (issue 21).

    For each ``factor``^3 block whose downsampled label ``c = labels_down[block]`` is a class (not 0, not 255): the
    most frequent instance id among the block's voxels whose full-resolution label is ``c`` (id 0 counts like any
    other; ties -> the smallest id, as :func:`downsample_labels`). Blocks labelled 0 or 255 get 0, and so does a
    block whose ``c`` voxels carry no id (stuff classes: ids exist only on things). With ``factor = 1`` this is
    ``instances`` with 0 wherever ``labels_full`` is 0 or 255 (so ids never sit on ignored voxels).

    Args:
      labels_full: integer ``(X, Y, Z)`` labels the ids belong to (uint8 learning ids with 255), each dim
        divisible by ``factor``.
      instances: integer ``(X, Y, Z)`` ids, 0 = none (``voxels/*.inst``,
        :func:`voxdet_jax.data.semantickitti.read_instances`).
      factor: block edge.
      labels_down: ``downsample_labels(labels_full, factor)``; computed when omitted.

    Returns:
      int32 ``(X/f, Y/f, Z/f)``. Vectorised (one ``np.unique`` over the voxels of blocks that hold an id);
      no official counterpart (the released pipeline has no instances).
    """
    labels_full, instances = np.asarray(labels_full), np.asarray(instances)
    if labels_full.ndim != 3:
        raise ValueError(f"labels_full: expected shape (X, Y, Z), got {labels_full.shape}")
    if instances.shape != labels_full.shape or not np.issubdtype(instances.dtype, np.integer):
        raise ValueError(
            f"instances: expected integer ids of the labels' shape {labels_full.shape}, got {instances.shape} "
            f"{instances.dtype}"
        )
    if instances.size and int(instances.min()) < 0:
        raise ValueError(f"instances: ids must be >= 0 (0 = none), got min {instances.min()}")
    if labels_down is None:
        labels_down = downsample_labels(labels_full, factor)
    f = int(factor)
    shape = tuple(s // f for s in labels_full.shape)
    labels_down = np.asarray(labels_down)
    if labels_down.shape != shape:
        raise ValueError(
            f"labels_down: expected shape {shape} (labels_full {labels_full.shape} / {f}), got {labels_down.shape}"
        )
    x, y, z = shape
    lab_b = labels_full.reshape(x, f, y, f, z, f).transpose(0, 2, 4, 1, 3, 5).reshape(x * y * z, f**3)
    inst_b = instances.reshape(x, f, y, f, z, f).transpose(0, 2, 4, 1, 3, 5).reshape(x * y * z, f**3)
    down = labels_down.reshape(-1).astype(np.int64)
    out = np.zeros(x * y * z, np.int32)
    blocks = np.flatnonzero((down != 0) & (down != IGNORE) & (inst_b > 0).any(1))
    if blocks.size:
        member = lab_b[blocks] == down[blocks, None]
        rows, cols = np.nonzero(member)
        ids = inst_b[blocks][rows, cols].astype(np.int64)
        span = int(ids.max()) + 1
        keys, counts = np.unique(rows * span + ids, return_counts=True)
        row, ident = keys // span, keys % span
        order = np.lexsort((ident, -counts, row))  # per block: highest count first, then the smallest id
        row, ident = row[order], ident[order]
        first = np.ones(row.size, bool)
        first[1:] = row[1:] != row[:-1]
        out[blocks[row[first]]] = ident[first]
    return out.reshape(shape)
