"""Instances and axis-aligned 3-D boxes from VoxDet's semantics and 6-direction offset field.

VoxDet regresses, per voxel of its offset grid, the VoxNT run lengths of the voxel's own class along the six axis
directions (spec §5 ``reg_loss``, §6.1). Read as distances to the instance boundary, every offset cell is a box
proposal, and proposals of one object agree on its extent; this module turns them into instances:

1. :func:`offset_proposals` (jit-able, dense): at every offset cell ``q`` the anchor voxel ``a = s q`` of the label
   grid (``s`` = label grid / offset grid per axis; the nearest x1/4 downsampling of the released targets picks
   exactly that voxel), its predicted class ``argmax logits[a]``, its box ``[a - R- + 1, a + R+)`` per axis from the
   de-normalised run lengths ``R = sigmoid offset * (X, X, Y, Y, Z, Z)`` (the released normalisation by the label
   grid, :func:`voxdet_jax.ops.voxnt.official_offsets`), and its score ``p(class) * centerness`` with the FCOS
   centerness in 3-D, ``(prod_axes min(R+, R-) / max(R+, R-)) ** (1/3)``.
2. :func:`group_proposals` (NumPy): class-aware greedy 3-D NMS in score order; every proposal whose box overlaps a
   kept box of its class by at least ``overlap`` joins that kept box's group. The overlap is the intersection over
   the smaller box (IoMin), not the IoU: proposals of a rotated or composite object (a car's cross-sections, a
   truck's cabin and box) nest inside each other with a small IoU, while two touching objects' boxes share no
   volume. Groups whose union boxes overlap that much again, or stand one on the other, are merged
   (:func:`merge_groups`), until stable.
3. :func:`extract_instances`: every voxel predicted as a thing joins the group of its own cell's anchor when the
   anchor has the voxel's class and the anchor's box contains the voxel, otherwise the highest-scoring group of its class whose box (the union of the
   group's proposal boxes) contains it; voxels no group claims (objects too small to hold an anchor, e.g. a pole
   between anchors, or the corners of a rotated car outside its cross-section boxes) are split into connected
   components per class: a component touching groups of its class goes to them, each voxel to the group of its
   nearest grouped voxel; the others become instances of their own, so no predicted thing voxel is lost.

The baseline, :func:`connected_components`, labels the 26-connected components of each thing class of a semantic
volume (predicted or ground truth). Both return :class:`Instances`, whose box is the tight extent of the
instance's voxels (the offsets decide the grouping; the extent of what was grouped is the box).

No released SSC method does this (the paper names instance outputs as future work); the grouping is hand-written
NumPy because its steps are irregular (a data-dependent number of proposals and groups). ``scipy.ndimage.label``
does the connected components.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Instances",
    "boxes_to_metres",
    "centerness",
    "connected_components",
    "extract_instances",
    "group_proposals",
    "merge_groups",
    "offset_proposals",
    "semantics_and_confidence",
]

DEFAULT_OVERLAP = 0.3
"""Proposals of one class overlapping a kept box at least this much (intersection over the smaller box) are the
same instance (chosen on ground-truth semantics and offsets of synthetic scenes: ``experiments/instances.py``
sweeps it, ``experiments/results/instances.md``)."""
DEFAULT_MIN_SCORE = 0.05
"""Proposals scoring below this (class probability x centerness) are dropped before grouping."""


@dataclasses.dataclass(frozen=True)
class Instances:
    """The instances of one frame (NumPy arrays).

    Attributes:
      ids: ``(X, Y, Z) int32`` instance id per voxel, 0 = no instance; instance ``k`` (1..N) is row ``k - 1``.
      classes: ``(N,) int32`` learning id of each instance.
      scores: ``(N,) float32`` confidence in ``[0, 1]`` (ids are assigned in descending score order).
      boxes: ``(N, 6) float32`` ``(x0, x1, y0, y1, z0, z1)`` in voxel index coordinates, half-open (voxel ``i``
        covers ``[i, i + 1)``): the tight extent of the instance's voxels.
      sizes: ``(N,) int64`` voxel count of each instance.
    """

    ids: np.ndarray
    classes: np.ndarray
    scores: np.ndarray
    boxes: np.ndarray
    sizes: np.ndarray

    def __len__(self) -> int:
        return int(self.classes.shape[0])


def boxes_to_metres(boxes, voxel_size: float | Sequence[float], origin: Sequence[float]) -> np.ndarray:
    """Voxel-coordinate boxes ``(N, 6)`` ``(x0, x1, y0, y1, z0, z1)`` -> metres: ``origin + coordinate * size``.

    ``voxel_size``: one edge or ``(sx, sy, sz)``; ``origin``: ``(x, y, z)`` of the grid's corner (the first three
    values of a ``point_cloud_range``). Returns float64 ``(N, 6)``.
    """
    boxes = np.asarray(boxes, np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 6:
        raise ValueError(f"boxes: expected shape (N, 6) (x0, x1, y0, y1, z0, z1), got {boxes.shape}")
    size = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,))
    org = np.asarray(origin, np.float64)
    if org.shape != (3,):
        raise ValueError(f"origin: expected (x, y, z), got shape {org.shape}")
    return np.repeat(org, 2) + boxes * np.repeat(size, 2)


# ----------------------------------------------------------------------------------------------------------------
# dense: proposals per offset cell (JAX)


def centerness(run_lengths: jax.Array) -> jax.Array:
    """FCOS centerness in 3-D from six distances ``(..., 6)`` ordered (x+, x-, y+, y-, z+, z-):
    ``(prod_a min(d_a+, d_a-) / max(d_a+, d_a-)) ** (1/3)`` in ``[0, 1]`` (1 at the box centre, 0 where a
    distance is 0). FCOS (Tian et al. 2019) uses the square root of the two ratios in 2-D; the cube root keeps
    the 3-D product on the same scale."""
    d = jnp.maximum(jnp.asarray(run_lengths, jnp.float32), 0.0)
    lo, hi = jnp.minimum(d[..., 0::2], d[..., 1::2]), jnp.maximum(d[..., 0::2], d[..., 1::2])
    ratio = jnp.where(hi > 0, lo / jnp.where(hi > 0, hi, 1.0), 0.0)
    return jnp.cbrt(jnp.prod(ratio, axis=-1))


def _strides(label_shape: Sequence[int], offset_shape: Sequence[int]) -> tuple[int, int, int]:
    strides = []
    for n, m in zip(label_shape, offset_shape, strict=True):
        if m < 1 or n % m:
            raise ValueError(
                f"offsets: spatial shape {tuple(offset_shape)} must divide the logits' label grid "
                f"{tuple(label_shape)} on every axis"
            )
        strides.append(n // m)
    return tuple(strides)


def _check_inputs(logits, offsets) -> None:
    if logits.ndim != 5:
        raise ValueError(f"logits: expected shape (B, X, Y, Z, C), got {tuple(logits.shape)}")
    if offsets.ndim != 5 or offsets.shape[-1] != 6:
        raise ValueError(
            f"offsets: expected shape (B, X', Y', Z', 6) ordered (x+, x-, y+, y-, z+, z-), got {tuple(offsets.shape)}"
        )
    if offsets.shape[0] != logits.shape[0]:
        raise ValueError(f"offsets: batch {offsets.shape[0]} does not match logits batch {logits.shape[0]}")
    for name, a in (("logits", logits), ("offsets", offsets)):
        if not np.issubdtype(np.dtype(a.dtype), np.floating):
            raise ValueError(f"{name}: expected a floating array, got dtype {a.dtype}")


def offset_proposals(logits, offsets) -> dict[str, jax.Array]:
    """One box proposal per offset cell, from the anchor voxel's class and the de-normalised offsets (step 1).

    Args:
      logits: ``(B, X, Y, Z, C)`` float class scores on the label grid (``outputs["logits"]``).
      offsets: ``(B, X', Y', Z', 6)`` float sigmoid offsets, (x+, x-, y+, y-, z+, z-), released normalisation by
        ``(X, X, Y, Y, Z, Z)`` (``outputs["offsets"]``; torch ``output_bbox`` transposed channel-last); every
        ``X'`` divides ``X``.

    Returns:
      ``{"classes": (B, X', Y', Z') int32`` argmax class at the anchor, ``"scores": (B, X', Y', Z') float32``
      softmax probability of that class x :func:`centerness`, ``"boxes": (B, X', Y', Z', 6) float32``
      ``(x0, x1, y0, y1, z0, z1)`` half-open in label-grid voxel coordinates, ``"sem": (B, X, Y, Z) int32`` the
      argmax of ``logits``, ``"conf": (B, X, Y, Z) float32`` its softmax probability, ``"centerness": (B, X', Y',
      Z') float32``}``. Jitted; no official
      counterpart (the released code stops at occupancy).
    """
    _check_inputs(logits, offsets)
    strides = _strides(logits.shape[1:4], offsets.shape[1:4])
    return _offset_proposals(jnp.asarray(logits), jnp.asarray(offsets), strides)


def _semantics_and_confidence(logits):
    sem = jnp.argmax(logits, axis=-1).astype(jnp.int32)
    conf = jnp.exp(jnp.max(jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1), axis=-1))
    return sem, conf


@jax.jit
def semantics_and_confidence(logits) -> tuple[jax.Array, jax.Array]:
    """``logits (..., C)`` -> ``(argmax class int32, its softmax probability float32)``, each ``(...)``: the
    classes and per-voxel scores :func:`connected_components` takes for a prediction. Jitted."""
    return _semantics_and_confidence(logits)


@partial(jax.jit, static_argnums=2)
def _offset_proposals(logits, offsets, strides):
    sx, sy, sz = strides
    grid = np.asarray(logits.shape[1:4], np.float32)
    sem, conf = _semantics_and_confidence(logits)
    rl = offsets.astype(jnp.float32) * jnp.asarray(np.repeat(grid, 2))
    rl = jnp.maximum(rl, 1.0)  # a run counts its own voxel (spec §6.1): at least 1
    anchors = [jnp.arange(n, dtype=jnp.float32) * s for n, s in zip(offsets.shape[1:4], strides, strict=True)]
    shape = offsets.shape[:4]
    boxes = []
    for ax in range(3):
        a = jnp.broadcast_to(anchors[ax].reshape([-1 if i == ax else 1 for i in range(3)]), shape)
        boxes += [a - rl[..., 2 * ax + 1] + 1.0, a + rl[..., 2 * ax]]
    cls = sem[:, ::sx, ::sy, ::sz]
    ctr = centerness(rl)
    return {"classes": cls, "scores": conf[:, ::sx, ::sy, ::sz] * ctr, "centerness": ctr,
            "boxes": jnp.stack(boxes, -1), "sem": sem, "conf": conf}  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# grouping (NumPy)


def _overlap(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Intersection over the smaller box of one box ``(6,)`` with ``(N, 6)`` boxes, half-open
    ``(x0, x1, y0, y1, z0, z1)``; 0 where either box has no volume."""
    inter = np.ones(len(boxes))
    for a in range(3):
        lo = np.maximum(box[2 * a], boxes[:, 2 * a])
        hi = np.minimum(box[2 * a + 1], boxes[:, 2 * a + 1])
        inter *= np.clip(hi - lo, 0.0, None)
    vol = np.prod(np.clip(boxes[:, 1::2] - boxes[:, 0::2], 0.0, None), axis=-1)
    smaller = np.minimum(np.prod(np.clip(box[1::2] - box[0::2], 0.0, None)), vol)
    return np.where(smaller > 0, inter / np.where(smaller > 0, smaller, 1.0), 0.0)


def _stacked(box: np.ndarray, boxes: np.ndarray, overlap: float) -> np.ndarray:
    """Which of ``boxes (N, 6)`` stand on or under ``box (6,)``: footprints (x, y) overlapping by at least
    ``overlap`` (intersection over the smaller footprint) and z ranges touching or overlapping."""
    inter = np.ones(len(boxes))
    for a in range(2):
        inter *= np.clip(
            np.minimum(box[2 * a + 1], boxes[:, 2 * a + 1]) - np.maximum(box[2 * a], boxes[:, 2 * a]), 0, None
        )
    area = np.prod(np.clip(boxes[:, 1:4:2] - boxes[:, 0:4:2], 0, None), axis=-1)
    smaller = np.minimum(area, np.prod(np.clip(box[1:4:2] - box[0:4:2], 0, None)))
    footprint = np.where(smaller > 0, inter / np.where(smaller > 0, smaller, 1.0), 0.0)
    gap = np.maximum(box[4], boxes[:, 4]) - np.minimum(box[5], boxes[:, 5])
    return (footprint >= overlap) & (gap <= 0)


def _check_overlap(overlap: float) -> None:
    if not 0.0 < overlap <= 1.0:
        raise ValueError(f"overlap: expected a value in (0, 1], got {overlap}")


def group_proposals(boxes, classes, scores, *, overlap: float = DEFAULT_OVERLAP):
    """Class-aware greedy 3-D NMS that also groups (step 2).

    Proposals are visited in descending score; an unvisited one becomes a kept box, and every unvisited proposal
    of its class overlapping it by at least ``overlap`` (intersection over the smaller box) joins its group (a
    proposal is never re-assigned).

    Args:
      boxes: ``(N, 6)`` float ``(x0, x1, y0, y1, z0, z1)``. classes: ``(N,)`` int. scores: ``(N,)`` float.
      overlap: in ``(0, 1]``.

    Returns:
      ``(group (N,) int64`` index into the kept list for every proposal, ``kept (K,) int64`` proposal index of
      each group's kept box; groups in descending score of their kept box``)``.
    """
    boxes = np.asarray(boxes, np.float64)
    classes, scores = np.asarray(classes), np.asarray(scores, np.float64)
    n = len(scores)
    if boxes.shape != (n, 6) or classes.shape != (n,):
        raise ValueError(
            f"boxes / classes / scores: expected (N, 6) / (N,) / (N,), got {boxes.shape} / {classes.shape} / "
            f"{scores.shape}"
        )
    _check_overlap(overlap)
    group = np.full(n, -1, np.int64)
    kept: list[int] = []
    order = np.argsort(-scores, kind="stable")
    for c in np.unique(classes):
        idx = order[classes[order] == c]
        while idx.size:
            k = idx[0]
            group[idx[_overlap(boxes[k], boxes[idx]) >= overlap]] = len(kept)
            group[k] = len(kept)
            kept.append(int(k))
            idx = idx[group[idx] < 0]
    kept_arr = np.asarray(kept, np.int64)
    rank = np.argsort(-scores[kept_arr], kind="stable")  # groups in descending score, across classes
    remap = np.empty_like(rank)
    remap[rank] = np.arange(len(rank))
    return (remap[group] if n else group), kept_arr[rank]


def merge_groups(group, boxes, classes, *, overlap: float = DEFAULT_OVERLAP):
    """Merge groups of one class whose boxes overlap by at least ``overlap`` (IoMin), or stand one on the other
    (footprints overlapping that much, z ranges touching: a car's cabin on its body; same-class objects do not stack
    in a street, while they do stand side by side), repeatedly, until stable.

    Args:
      group: ``(N,)`` int group of every proposal (:func:`group_proposals`), groups in descending score.
      boxes: ``(K, 6)`` float box of every group (the union of its proposals). classes: ``(K,)`` int.
      overlap: in ``(0, 1]``.

    Returns:
      ``(group (N,)`` the merged group of every proposal, ``boxes (K', 6)`` the merged union boxes, ``roots (K',)``
      the original group each merged group keeps (its best-scoring member, so the order stays by score)``)``.
    """
    _check_overlap(overlap)
    boxes = np.array(boxes, np.float64)
    classes = np.asarray(classes)
    k = len(boxes)
    root = np.arange(k)
    changed = True
    while changed:
        changed = False
        for a in range(k):
            if root[a] != a:
                continue
            cand = np.flatnonzero((root == np.arange(k)) & (classes == classes[a]) & (np.arange(k) > a))
            if cand.size:
                hit = cand[(_overlap(boxes[a], boxes[cand]) >= overlap) | _stacked(boxes[a], boxes[cand], overlap)]
            else:
                hit = cand
            if hit.size:
                root[np.isin(root, hit)] = a
                boxes[a, 0::2] = np.minimum(boxes[a, 0::2], boxes[hit, 0::2].min(0))
                boxes[a, 1::2] = np.maximum(boxes[a, 1::2], boxes[hit, 1::2].max(0))
                changed = True
    roots = np.flatnonzero(root == np.arange(k))
    remap = np.full(k, -1, np.int64)
    remap[roots] = np.arange(len(roots))
    return remap[root[group]] if len(group) else np.asarray(group, np.int64), boxes[roots], roots


# ----------------------------------------------------------------------------------------------------------------
# assembling instances


_STRUCTURE_26 = np.ones((3, 3, 3), bool)


def _check_semantics(semantics, name: str = "semantics") -> np.ndarray:
    sem = np.asarray(semantics)
    if sem.ndim != 3 or not np.issubdtype(sem.dtype, np.integer):
        raise ValueError(f"{name}: expected an integer (X, Y, Z) class volume, got {sem.dtype} {sem.shape}")
    return sem


def _check_things(thing_ids) -> tuple[int, ...]:
    ids = tuple(int(t) for t in thing_ids)
    if not ids or min(ids) < 1:
        raise ValueError(f"thing_ids: expected learning ids >= 1 (LabelSet.thing_ids()), got {tuple(thing_ids)}")
    return ids


def _class_components(sem: np.ndarray, things: tuple[int, ...]) -> tuple[np.ndarray, list[int]]:
    """26-connected components of every thing class of ``sem`` -> ``(ids int32, class of each id)``, each class
    labelled on the bounding box of its voxels (found from one pass over the volume, not one per class)."""
    from scipy import ndimage

    ids = np.zeros(sem.shape, np.int32)
    classes: list[int] = []
    coords = np.nonzero(np.isin(sem, things))
    if not coords[0].size:
        return ids, classes
    values = sem[coords]
    for c in things:
        at = values == c
        if not at.any():
            continue
        sl = tuple(slice(int(i[at].min()), int(i[at].max()) + 1) for i in coords)
        lab, n = ndimage.label(sem[sl] == c, structure=_STRUCTURE_26)
        sub = ids[sl]
        sub[lab > 0] = lab[lab > 0] + len(classes)
        classes += [c] * int(n)
    return ids, classes


def _finish(ids: np.ndarray, classes, scores) -> Instances:
    """Instances from a raw id volume (1..M, 0 = none) and per-raw-id class/score: drop empty ids, renumber
    1..N in descending score, compute tight boxes and sizes."""
    from scipy import ndimage

    classes = np.asarray(classes, np.int32)
    scores = np.asarray(scores, np.float32)
    m = len(classes)
    sizes = np.bincount(ids.ravel(), minlength=m + 1)[1:].astype(np.int64)
    live = np.flatnonzero(sizes > 0)
    order = live[np.argsort(-scores[live], kind="stable")]
    remap = np.zeros(m + 1, np.int32)
    remap[order + 1] = np.arange(1, len(order) + 1, dtype=np.int32)
    new_ids = remap[ids]
    boxes = np.zeros((len(order), 6), np.float32)
    for k, sl in enumerate(ndimage.find_objects(new_ids, max_label=len(order))):
        if sl is not None:
            boxes[k] = [v for s in sl for v in (s.start, s.stop)]
    return Instances(ids=new_ids, classes=classes[order], scores=scores[order], boxes=boxes, sizes=sizes[order])


def connected_components(semantics, *, thing_ids, scores=None) -> Instances:
    """The baseline: class-aware 26-connected components of the thing voxels of a semantic volume.

    Args:
      semantics: ``(X, Y, Z)`` integer learning ids (a prediction's argmax, or ground truth; 255 is never a
        thing).
      thing_ids: the classes to make instances of (``LabelSet.thing_ids()``).
      scores: optional ``(X, Y, Z)`` float per-voxel confidence; an instance's score is its mean (1 without).

    Returns:
      :class:`Instances`. No official counterpart.
    """
    sem = _check_semantics(semantics)
    things = _check_things(thing_ids)
    if scores is not None:
        scores = np.asarray(scores, np.float32)
        if scores.shape != sem.shape:
            raise ValueError(f"scores: expected shape {sem.shape} like semantics, got {scores.shape}")
    ids, classes = _class_components(sem, things)
    if scores is None:
        inst_scores = np.ones(len(classes), np.float32)
    else:
        total = np.bincount(ids.ravel(), weights=scores.ravel(), minlength=len(classes) + 1)[1:]
        count = np.bincount(ids.ravel(), minlength=len(classes) + 1)[1:]
        inst_scores = (total / np.maximum(count, 1)).astype(np.float32)
    return _finish(ids, classes, inst_scores)


def _frame_instances(sem, conf, cls, score, boxes, strides, things, overlap, min_score) -> Instances:
    """Steps 2-3 for one frame (NumPy): group the thing proposals, assign the thing voxels, fall back to
    connected components for the voxels no group claims."""
    from scipy import ndimage

    shape = sem.shape
    is_thing = np.isin(cls, things) & (score >= min_score)
    cells = np.flatnonzero(is_thing.ravel())  # flat index into the offset grid
    p_boxes = boxes.reshape(-1, 6)[cells]
    p_cls = cls.ravel()[cells]
    p_score = score.ravel()[cells]
    group, kept = group_proposals(p_boxes, p_cls, p_score, overlap=overlap)
    k = len(kept)
    g_cls = p_cls[kept] if k else np.zeros(0, np.int32)
    g_score = p_score[kept] if k else np.zeros(0, np.float32)
    g_box = np.zeros((k, 6))  # union of each group's proposal boxes
    if k:
        g_box[:, 0::2] = np.inf
        g_box[:, 1::2] = -np.inf
        np.minimum.at(g_box[:, 0::2], group, p_boxes[:, 0::2])
        np.maximum.at(g_box[:, 1::2], group, p_boxes[:, 1::2])
        group, g_box, roots = merge_groups(group, g_box, g_cls, overlap=overlap)
        k, g_cls, g_score = len(roots), g_cls[roots], g_score[roots]

    voxel_mask = np.isin(sem, things)
    vi, vj, vk = np.nonzero(voxel_mask)
    v_cls = sem[vi, vj, vk]
    ids = np.zeros(shape, np.int32)
    assigned = np.full(vi.shape, -1, np.int64)
    if k:
        # (a) the group of the voxel's own cell's anchor, when the anchor has the voxel's class and its box
        # contains the voxel (a cell can straddle two touching objects)
        cell_prop = np.full(cls.size, -1, np.int64)
        cell_prop[cells] = np.arange(len(cells))
        sx, sy, sz = strides
        gx, gy, gz = cls.shape
        own = cell_prop[((vi // sx) * gy + vj // sy) * gz + vk // sz]
        ok = own >= 0
        centre = np.stack([vi, vj, vk], 1) + 0.5
        pb = p_boxes[own[ok]]
        ok[ok] = (p_cls[own[ok]] == v_cls[ok]) & np.all((centre[ok] >= pb[:, 0::2]) & (centre[ok] < pb[:, 1::2]), 1)
        assigned[ok] = group[own[ok]]
        # (b) else the best-scoring group of the voxel's class whose union box contains the voxel centre
        rest = np.flatnonzero(~ok)
        if rest.size:
            c = centre[rest]
            inside = (g_cls[None, :] == v_cls[rest, None]) & np.all(
                (c[:, None, :] >= g_box[None, :, 0::2]) & (c[:, None, :] < g_box[None, :, 1::2]), -1
            )
            # groups are in descending score: the first containing one is the best
            first = np.where(inside.any(1), inside.argmax(1), -1)
            assigned[rest] = first
    hit = assigned >= 0
    ids[vi[hit], vj[hit], vk[hit]] = (assigned[hit] + 1).astype(np.int32)
    classes = list(g_cls)
    inst_scores = list(g_score)
    # (c) leftovers: connected components per class. A component touching groups of its class goes to them, each
    # voxel to the group of its nearest grouped voxel (an object's corners outside its boxes join it; a leftover
    # strip between two touching objects is split between them, not given whole to one); the others become
    # instances of their own
    if (~hit).any():
        left = np.zeros(shape, np.int32)
        left[vi[~hit], vj[~hit], vk[~hit]] = v_cls[~hit]
        cc = connected_components(left, thing_ids=things, scores=conf)
        for n, sl in enumerate(_grown_slices(cc.boxes, shape)):
            sub = ids[sl]  # a view: writes go to ids
            comp = cc.ids[sl] == n + 1
            ring = ndimage.binary_dilation(comp, structure=_STRUCTURE_26) & ~comp
            touch = np.unique(sub[ring])
            touch = touch[touch > 0]
            touch = touch[np.asarray(classes, np.int64)[touch - 1] == cc.classes[n]]
            if touch.size == 1:
                sub[comp] = touch[0]
            elif touch.size:
                seeds = np.isin(sub, touch)
                nearest = ndimage.distance_transform_edt(~seeds, return_distances=False, return_indices=True)
                sub[comp] = sub[tuple(nearest)][comp]
            else:
                classes.append(int(cc.classes[n]))
                inst_scores.append(float(cc.scores[n]))
                sub[comp] = len(classes)
    return _finish(ids, classes, inst_scores)


def _grown_slices(boxes: np.ndarray, shape) -> list[tuple[slice, slice, slice]]:
    """The slices of voxel boxes ``(N, 6)`` grown by one voxel (clipped to ``shape``)."""
    return [
        tuple(slice(max(0, int(b[2 * a]) - 1), min(shape[a], int(b[2 * a + 1]) + 1)) for a in range(3)) for b in boxes
    ]


def extract_instances(
    logits,
    offsets,
    *,
    thing_ids,
    overlap: float = DEFAULT_OVERLAP,
    min_score: float = DEFAULT_MIN_SCORE,
    semantics=None,
) -> list[Instances]:
    """Instances of every frame from VoxDet's outputs: offset proposals, grouping, voxel assignment (module doc).

    Args:
      logits: ``(B, X, Y, Z, C)`` float class scores on the label grid.
      offsets: ``(B, X', Y', Z', 6)`` float sigmoid offsets (released normalisation), ``X'`` dividing ``X``.
      thing_ids: classes to make instances of (``LabelSet.thing_ids()``; ``optional=True`` adds trunk, pole and
        traffic-sign).
      overlap: grouping overlap (IoMin) of :func:`group_proposals` and :func:`merge_groups`. min_score:
        proposals scoring below it are dropped.
      semantics: optional ``(B, X, Y, Z)`` integer classes to use instead of ``argmax(logits)`` (e.g. ground-truth
        semantics with predicted offsets; 255 and non-things are ignored); anchors then take these classes, and
        scores are the centerness alone (the voxel confidence is taken as 1).

    Returns:
      One :class:`Instances` per frame, at the label grid ``(X, Y, Z)``.
    """
    props = offset_proposals(logits, offsets)
    things = _check_things(thing_ids)
    strides = _strides(logits.shape[1:4], offsets.shape[1:4])
    host = jax.device_get(props)
    if semantics is not None:
        sem_all = np.asarray(semantics)
        if sem_all.shape != tuple(logits.shape[:4]) or not np.issubdtype(sem_all.dtype, np.integer):
            raise ValueError(
                f"semantics: expected integer classes of shape {tuple(logits.shape[:4])}, got "
                f"{sem_all.dtype} {sem_all.shape}"
            )
        sx, sy, sz = strides
        host["sem"] = sem_all.astype(np.int32)
        host["classes"] = host["sem"][:, ::sx, ::sy, ::sz]
        host["conf"] = np.ones(host["sem"].shape, np.float32)
        host["scores"] = host["centerness"]
    return [
        _frame_instances(
            host["sem"][b],
            host["conf"][b],
            host["classes"][b],
            host["scores"][b],
            host["boxes"][b],
            strides,
            things,
            overlap,
            min_score,
        )  # fmt: skip
        for b in range(logits.shape[0])
    ]
