"""Panoptic quality (PQ, SQ, RQ, PQ-dagger) for semantic scene completion and 3-D box AP (issue 21). NumPy only.

Everything here works on host NumPy arrays of ONE frame and accumulates over frames: :class:`PanopticStats` adds
with ``+``, :class:`BoxAPAccumulator` keeps the per-frame box lists. No JAX: the integer bookkeeping (segments,
matching, ranking) is irregular and cheap next to the model.

Panoptic quality -- the rules and where each one comes from
-----------------------------------------------------------
The reference is PaSCo (Cao et al., "PaSCo: Urban 3D Panoptic Scene Completion with Uncertainty Awareness", CVPR
2024; github astra-vision/PaSCo): ``pasco/loss/panoptic_quality.py`` (``pq_compute_single_core``,
``PQStat.pq_average``), the masking in ``pasco/models/net_panoptic_sparse.py`` (``evaluate_panoptic``), the
ground-truth segments of ``pasco/data/semantic_kitti/kitti_dataset.py`` (``prepare_mask_label``) and
``label_gen/gen_instance_labels.py``. Written here from those rules, not copied.

1. **Ignored voxels** (PaSCo ``evaluate_panoptic``): voxels whose ground truth is ``ignore_index`` (255) are
   removed from BOTH sides before anything is counted (PaSCo sets the predicted and the GT panoptic id to 0 there
   and drops segments that no longer have a voxel). A predicted segment lying entirely in ignored voxels
   therefore does not exist (no false positive); one lying partly there is cropped to the evaluated voxels.
   *Differs from Kirillov et al. 2019*, where void pixels are subtracted from the union and a predicted segment
   is exempt from being a false positive when more than half of it is void; PaSCo has no 50 % rule: a cropped,
   unmatched segment is a false positive however much of it was ignored.
2. **Empty is not a segment** (PaSCo ``prepare_target(ignore_labels=[0, 255])``,
   ``convert_mask_label_to_panoptic_output`` skips class 0, ``pq_average(ignore_cat_id=0)``): voxels of class 0
   belong to no segment on either side; class 0 never enters the means. A predicted segment spilling into GT
   empty space is penalised through its larger area (the union), as in PaSCo.
3. **Stuff = one segment per class per frame** (PaSCo "merge stuff regions"), on both sides; instance ids of
   stuff voxels are not looked at.
4. **Things = one segment per (class, instance id)** on both sides (PaSCo: one mask per GT instance id, class
   from the semantics). Keying by the pair means an instance id that spans two thing classes makes two segments
   (PaSCo would take the class of the id's first voxel; the instance files here are class-pure, so the two agree).
5. **Thing voxels without an instance id (id 0)** -- our definition, PaSCo never has them in its GT: a *GT*
   thing voxel with id 0 is ignored like 255 (rule 1), which is what PaSCo's label generation does to the voxels
   of instances it drops; a *predicted* thing voxel with id 0 belongs to no predicted segment (PaSCo's predicted
   panoptic id 0 is void: never matched, never a false positive).
6. **Minimum size**: PaSCo's metric has none; its label generation turns GT instances of fewer than 8 voxels
   (26-connected components at 1:1) into 255. ``min_gt_size`` reproduces that (default 0: off); predicted
   segments are never filtered (PaSCo does not either).
7. **Matching** (PaSCo ``pq_compute_single_core``): a GT and a predicted segment of the same class match when
   ``IoU > 0.5`` (strictly; exactly 0.5 is no match). Segments of one side are disjoint, so such a match is
   unique (Kirillov et al.'s argument). ``IoU = |P & G| / (|P| + |G| - |P & G|)`` with areas counted on the
   evaluated voxels. TP: matched pairs (their IoU summed); FN: unmatched GT segments; FP: unmatched predicted
   segments.
8. **Stuff quirk** (PaSCo, kept on purpose): a predicted STUFF segment that overlaps the GT segment of its class
   at all counts as matched for the FP count, even at IoU <= 0.5 (the GT still counts as FN then). Every such
   overlapping stuff pair adds its IoU to ``stuff_iou_sum`` and 1 to ``stuff_pairs`` (PaSCo ``all_iou`` /
   ``all_n``). *Differs from Kirillov et al.*, where that prediction is also a false positive.
9. **Scores** (PaSCo ``pq_average``, the COCO panopticapi formulas): per class ``PQ = iou_sum / (tp + fp/2 +
   fn/2)``, ``SQ = iou_sum / tp`` (0 when ``tp = 0``), ``RQ = tp / (tp + fp/2 + fn/2)``; means over the classes
   with ``tp + fp + fn > 0`` (a class absent from the GT and the prediction of every frame is left out of the
   means and gets no per-class keys; no class at all gives 0, never NaN); ``_things`` / ``_stuff`` restrict the
   mean to the thing / stuff classes.
10. **PQ-dagger** (Porzi et al., "Seamless Scene Segmentation", CVPR 2019, as PaSCo computes it): the mean over
    the same classes as PQ of PQ for thing classes and, for stuff classes, ``stuff_iou_sum / max(stuff_pairs,
    1)``, i.e. the mean over frames of the per-frame IoU of the overlapping stuff segments. *Differs from Porzi
    et al.*, whose stuff term is the dataset-level semantic IoU; PaSCo's is a per-frame mean that skips frames
    where the class's predicted and GT segments do not overlap.

Box AP
------
Axis-aligned 3-D boxes ``(x0, x1, y0, y1, z0, z1)``, half-open (voxel ``i`` covers ``[i, i + 1)``), any unit.
Per thing class, predictions of all frames are ranked by score (descending, ties in input order); each is
matched to the still-unmatched GT box of the same frame and class with the highest IoU ``>= threshold`` (COCO's
greedy rule; VOC / VoteNet's ``eval_det`` instead take the best GT overall and make the prediction a false
positive when that one is taken, and use ``> threshold``). AP is the area under the precision-recall curve with
all-point interpolation (precision made monotone from the right, summed over the recall steps: VOC2010+,
ScanNet / VoteNet ``voc_ap(use_07_metric=False)``). ``ap25`` / ``ap50`` are the means over the thing classes
that have at least one GT box (a class with GT and no prediction scores 0); predictions of classes without GT,
and of non-thing classes, are not scored.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

__all__ = [
    "PanopticStats",
    "panoptic_stats",
    "panoptic_scores",
    "box_iou_3d",
    "boxes_from_instances",
    "average_precision",
    "box_ap",
    "BoxAPAccumulator",
    "InstanceScorer",
]

MATCH_IOU = 0.5
"""PQ matching threshold: a pair matches when its IoU is strictly above it (PaSCo, Kirillov et al.)."""


# --------------------------------------------------------------------------------------------------- validation
def _int_volume(name: str, arr, shape=None) -> np.ndarray:
    arr = np.asarray(arr)
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name}: expected an integer array, got dtype {arr.dtype}")
    if shape is None and arr.ndim != 3:
        raise ValueError(f"{name}: expected an (X, Y, Z) volume, got shape {arr.shape}")
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name}: expected the shape of gt_sem {shape}, got {arr.shape}")
    return arr.astype(np.int64, copy=False)


def _thing_mask(num_classes: int, thing_ids) -> np.ndarray:
    ids = np.asarray(tuple(thing_ids))
    if ids.size and (not np.issubdtype(ids.dtype, np.integer) or ids.min() < 1 or ids.max() >= num_classes):
        raise ValueError(f"thing_ids: expected class ids in [1, {num_classes}), got {ids.tolist()}")
    mask = np.zeros(num_classes, bool)
    mask[ids.astype(np.int64)] = True
    return mask


def _boxes(name: str, boxes) -> np.ndarray:
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 6:
        raise ValueError(f"{name}: expected (N, 6) boxes (x0, x1, y0, y1, z0, z1), got shape {b.shape}")
    if not np.isfinite(b).all():
        raise ValueError(f"{name}: boxes must be finite")
    if (b[:, 1::2] < b[:, 0::2]).any():
        raise ValueError(f"{name}: expected x0 <= x1, y0 <= y1, z0 <= z1 in every box")
    return b


def _vector(name: str, arr, n: int, integer: bool) -> np.ndarray:
    a = np.asarray(arr)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},) (one per box), got {a.shape}")
    if integer and a.size and not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name}: expected integer class ids, got dtype {a.dtype}")
    return a.astype(np.int64 if integer else np.float64)


# ------------------------------------------------------------------------------------------------------ panoptic
@dataclasses.dataclass(frozen=True)
class PanopticStats:
    """Per-class panoptic counts, summed over frames with ``+`` (or ``sum(frames)``).

    Fields, all ``(C,)`` over the learning classes (class 0, empty, stays 0):
      tp, fp, fn: int64 matched pairs / unmatched predicted / unmatched GT segments (module docstring, rule 7).
      iou_sum: float64 sum of the IoUs of the matched pairs.
      stuff_iou_sum, stuff_pairs: float64 / int64 sum and count of the IoUs of overlapping same-class STUFF pairs,
        any IoU (PaSCo ``all_iou`` / ``all_n``, rule 8; PQ-dagger's stuff term).

    Counterpart: PaSCo ``PQStat`` / ``PQStatCat`` (a dict of per-class records there).
    """

    tp: np.ndarray
    fp: np.ndarray
    fn: np.ndarray
    iou_sum: np.ndarray
    stuff_iou_sum: np.ndarray
    stuff_pairs: np.ndarray

    @classmethod
    def zeros(cls, num_classes: int) -> PanopticStats:
        """Empty stats for ``num_classes`` classes (the start of an accumulation)."""
        if num_classes < 1:
            raise ValueError(f"num_classes: expected >= 1, got {num_classes}")
        i, f = np.zeros(num_classes, np.int64), np.zeros(num_classes, np.float64)
        return cls(i, i.copy(), i.copy(), f, f.copy(), i.copy())

    @property
    def num_classes(self) -> int:
        return int(self.tp.shape[0])

    def __add__(self, other: PanopticStats) -> PanopticStats:
        if not isinstance(other, PanopticStats):
            return NotImplemented
        if other.num_classes != self.num_classes:
            raise ValueError(f"other: expected stats of {self.num_classes} classes, got {other.num_classes}")
        return PanopticStats(
            **{f.name: getattr(self, f.name) + getattr(other, f.name) for f in dataclasses.fields(self)}
        )

    def __radd__(self, other):
        return self if isinstance(other, int) and other == 0 else self.__add__(other)


def _segments(sem: np.ndarray, inst: np.ndarray, is_thing: np.ndarray, stride: int) -> np.ndarray:
    """Segment key per evaluated voxel: ``class * stride + instance`` for things (id > 0), ``class * stride``
    for stuff, -1 for empty and for thing voxels without an instance id (rules 2-5)."""
    thing = is_thing[sem]
    key = sem * stride + np.where(thing, inst, 0)
    return np.where((sem == 0) | (thing & (inst == 0)), -1, key)


def panoptic_stats(
    pred_sem,
    pred_inst,
    gt_sem,
    gt_inst,
    *,
    num_classes: int,
    thing_ids: Sequence[int],
    ignore_index: int = 255,
    min_gt_size: int = 0,
) -> PanopticStats:
    """Panoptic counts of ONE frame (PaSCo's rules, module docstring 1-8).

    Args:
      pred_sem: ``(X, Y, Z)`` integer predicted classes in ``[0, C)`` (values at ignored voxels are not read).
      pred_inst: ``(X, Y, Z)`` integer predicted instance ids, ``>= 0`` (0 = none; read at thing voxels only).
      gt_sem: ``(X, Y, Z)`` integer GT classes in ``[0, C)`` or ``ignore_index``.
      gt_inst: ``(X, Y, Z)`` integer GT instance ids, ``>= 0`` (0 = none: a GT thing voxel with id 0 is ignored).
      num_classes: ``C`` (empty = class 0 included).
      thing_ids: the thing classes (``LabelSet.thing_ids()``); every other class ``1..C-1`` is stuff.
      ignore_index: GT label of the voxels left out on both sides.
      min_gt_size: GT thing segments with fewer evaluated voxels are turned into ignored voxels first (PaSCo's
        label generation uses 8 at 1:1; default 0 = keep all).

    Returns:
      :class:`PanopticStats` of this frame (int64 / float64 ``(C,)`` arrays).

    Raises:
      ValueError: naming the argument, for non-integer arrays, shapes other than ``gt_sem``'s ``(X, Y, Z)``,
      classes outside ``[0, C)`` (GT: besides ``ignore_index``), negative instance ids, bad ``thing_ids``.
    """
    gt_sem = _int_volume("gt_sem", gt_sem)
    shape = gt_sem.shape
    pred_sem, pred_inst, gt_inst = (
        _int_volume(n, a, shape) for n, a in (("pred_sem", pred_sem), ("pred_inst", pred_inst), ("gt_inst", gt_inst))
    )
    if num_classes < 1:
        raise ValueError(f"num_classes: expected >= 1, got {num_classes}")
    is_thing = _thing_mask(num_classes, thing_ids)
    for name, inst in (("pred_inst", pred_inst), ("gt_inst", gt_inst)):
        if inst.size and inst.min() < 0:
            raise ValueError(f"{name}: instance ids must be >= 0 (0 = no instance), found {int(inst.min())}")

    valid = gt_sem != ignore_index
    for name, sem, where in (("gt_sem", gt_sem, valid), ("pred_sem", pred_sem, valid)):
        bad = where & ((sem < 0) | (sem >= num_classes))
        if bad.any():
            raise ValueError(
                f"{name}: classes must be in [0, {num_classes}) at evaluated voxels, found "
                f"{np.unique(sem[bad])[:10].tolist()}"
            )
    gs, gi, ps, pi = gt_sem[valid], gt_inst[valid], pred_sem[valid], pred_inst[valid]
    gt_thing = is_thing[gs]
    keep = ~(gt_thing & (gi == 0))  # rule 5: GT thing voxels without an id are ignored
    stride = int(max(gi.max(initial=0), pi.max(initial=0))) + 1
    if min_gt_size > 0:
        key = _segments(gs, gi, is_thing, stride)
        ukey, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        small = (cnt < min_gt_size) & (ukey >= 0) & is_thing[np.maximum(ukey, 0) // stride]
        keep &= ~small[inv.reshape(-1)]
    gs, gi, ps, pi = gs[keep], gi[keep], ps[keep], pi[keep]

    gkey, pkey = _segments(gs, gi, is_thing, stride), _segments(ps, pi, is_thing, stride)
    g_ids, g_inv, g_area = np.unique(gkey, return_inverse=True, return_counts=True)
    p_ids, p_inv, p_area = np.unique(pkey, return_inverse=True, return_counts=True)
    g_inv, p_inv = g_inv.reshape(-1), p_inv.reshape(-1)
    g_real, p_real = g_ids >= 0, p_ids >= 0
    g_cls, p_cls = np.maximum(g_ids, 0) // stride, np.maximum(p_ids, 0) // stride

    # intersections of same-class pairs of real segments
    both = g_real[g_inv] & p_real[p_inv] & (gs == ps)
    pair, inter = np.unique(g_inv[both] * p_ids.size + p_inv[both], return_counts=True)
    gi_pair, pi_pair = pair // p_ids.size, pair % p_ids.size
    iou = inter / (g_area[gi_pair] + p_area[pi_pair] - inter)
    cls = g_cls[gi_pair]
    match = iou > MATCH_IOU
    stuff_pair = ~is_thing[cls]

    C = num_classes
    g_matched = np.zeros(g_ids.size, bool)
    g_matched[gi_pair[match]] = True
    p_matched = np.zeros(p_ids.size, bool)
    p_matched[pi_pair[match | stuff_pair]] = True  # rule 8: any overlap clears a stuff prediction
    return PanopticStats(
        tp=np.bincount(cls[match], minlength=C).astype(np.int64),
        fp=np.bincount(p_cls[p_real & ~p_matched], minlength=C).astype(np.int64),
        fn=np.bincount(g_cls[g_real & ~g_matched], minlength=C).astype(np.int64),
        iou_sum=np.bincount(cls[match], weights=iou[match], minlength=C).astype(np.float64),
        stuff_iou_sum=np.bincount(cls[stuff_pair], weights=iou[stuff_pair], minlength=C).astype(np.float64),
        stuff_pairs=np.bincount(cls[stuff_pair], minlength=C).astype(np.int64),
    )


def panoptic_scores(stats: PanopticStats, class_names: Sequence[str], thing_ids: Sequence[int]) -> dict[str, float]:
    """PQ, SQ, RQ, PQ-dagger over all / thing / stuff classes and per class (module docstring, rules 9-10).

    Args:
      stats: accumulated :class:`PanopticStats` (``C`` classes).
      class_names: ``C`` names (``LabelSet.class_names``), used in the per-class keys.
      thing_ids: the thing classes (as given to :func:`panoptic_stats`).

    Returns:
      Python floats in ``[0, 1]``: ``pq, sq, rq, pq_dagger`` and ``n_classes`` (classes in the means);
      ``pq_things, sq_things, rq_things, n_things``; ``pq_stuff, sq_stuff, rq_stuff, n_stuff``; and for every
      class in the means ``pq_<name>, sq_<name>, rq_<name>`` (classes with ``tp + fp + fn = 0`` and class 0 have
      no keys). Means over no class are 0.0. Counterpart: PaSCo ``PQStat.pq_average`` (All / Things / Stuff).
    """
    if not isinstance(stats, PanopticStats):
        raise ValueError(f"stats: expected PanopticStats, got {type(stats).__name__}")
    C = stats.num_classes
    if len(class_names) != C:
        raise ValueError(f"class_names: expected {C} names, got {len(class_names)}")
    is_thing = _thing_mask(C, thing_ids)
    tp, fp, fn = (x.astype(np.float64) for x in (stats.tp, stats.fp, stats.fn))
    denom = tp + 0.5 * fp + 0.5 * fn
    present = denom > 0
    present[0] = False
    safe = np.where(present, denom, 1.0)
    pq = np.where(present, stats.iou_sum / safe, 0.0)
    rq = np.where(present, tp / safe, 0.0)
    sq = np.where(tp > 0, stats.iou_sum / np.maximum(tp, 1.0), 0.0)
    stuff_iou = stats.stuff_iou_sum / np.maximum(stats.stuff_pairs, 1)
    dagger = np.where(is_thing, pq, stuff_iou)

    def mean(values: np.ndarray, sel: np.ndarray) -> float:
        return float(values[sel].mean()) if sel.any() else 0.0

    out: dict[str, float] = {}
    for suffix, sel in (("", present), ("_things", present & is_thing), ("_stuff", present & ~is_thing)):
        out[f"pq{suffix}"], out[f"sq{suffix}"], out[f"rq{suffix}"] = mean(pq, sel), mean(sq, sel), mean(rq, sel)
        out["n_classes" if not suffix else f"n{suffix}"] = float(sel.sum())
    out["pq_dagger"] = mean(dagger, present)
    for c in np.flatnonzero(present):
        name = class_names[c]
        out[f"pq_{name}"], out[f"sq_{name}"], out[f"rq_{name}"] = float(pq[c]), float(sq[c]), float(rq[c])
    return out


# ------------------------------------------------------------------------------------------------------- boxes
def box_iou_3d(a, b) -> np.ndarray:
    """IoU of every pair of axis-aligned 3-D boxes.

    Args:
      a: ``(N, 6)`` boxes ``(x0, x1, y0, y1, z0, z1)`` (half-open, any unit; ``x0 <= x1`` etc.).
      b: ``(M, 6)`` boxes in the same unit.

    Returns:
      ``(N, M)`` float64 IoU in ``[0, 1]``; a pair whose union has zero volume (both boxes flat) gives 0, not NaN.
    """
    a, b = _boxes("a", a), _boxes("b", b)
    lo = np.maximum(a[:, None, 0::2], b[None, :, 0::2])
    hi = np.minimum(a[:, None, 1::2], b[None, :, 1::2])
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=-1)
    va, vb = np.prod(a[:, 1::2] - a[:, 0::2], axis=1), np.prod(b[:, 1::2] - b[:, 0::2], axis=1)
    union = va[:, None] + vb[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def boxes_from_instances(sem, inst, thing_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tight boxes of the thing instances of one frame (the GT boxes of the box AP).

    One box per (thing class, instance id > 0) present -- the segments of :func:`panoptic_stats` (rule 4); voxels
    of other classes (255 included) and with id 0 are left out. Voxel ``(i, j, k)`` covers ``[i, i+1) x [j, j+1)
    x [k, k+1)``, so a box is ``(min i, max i + 1, min j, max j + 1, min k, max k + 1)`` in voxel units
    (``voxdet_jax.ops.instances.boxes_to_metres`` converts).

    Args:
      sem: ``(X, Y, Z)`` integer classes (any values; only ``thing_ids`` are read).
      inst: ``(X, Y, Z)`` integer instance ids (0 = none).
      thing_ids: the thing classes.

    Returns:
      ``boxes (N, 6) float32``, ``classes (N,) int32``, ``ids (N,) int32``, sorted by (class, id). An id repeats
      only if it spans two thing classes.
    """
    sem = _int_volume("sem", sem)
    inst = _int_volume("inst", inst, sem.shape)
    things = np.asarray(tuple(thing_ids), dtype=np.int64)
    sel = np.isin(sem, things) & (inst > 0)
    coords = np.stack(np.nonzero(sel), axis=1)
    cls, ids = sem[sel], inst[sel]
    if coords.shape[0] == 0:
        return np.zeros((0, 6), np.float32), np.zeros(0, np.int32), np.zeros(0, np.int32)
    order = np.lexsort((ids, cls))
    coords, cls, ids = coords[order], cls[order], ids[order]
    start = np.flatnonzero(np.r_[True, (np.diff(cls) != 0) | (np.diff(ids) != 0)])
    lo = np.minimum.reduceat(coords, start, axis=0)
    hi = np.maximum.reduceat(coords, start, axis=0) + 1
    boxes = np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1], lo[:, 2], hi[:, 2]], axis=1)
    return boxes.astype(np.float32), cls[start].astype(np.int32), ids[start].astype(np.int32)


def average_precision(recall, precision) -> float:
    """Area under the precision-recall curve, all-point interpolation (VOC2010+, ScanNet / VoteNet ``voc_ap``).

    Args:
      recall: ``(K,)`` non-decreasing recall after each ranked prediction.
      precision: ``(K,)`` precision after each ranked prediction.

    Returns:
      ``sum_k (r_k - r_{k-1}) * max_{j >= k} p_j`` with ``r_0 = 0`` (a float; 0.0 for ``K = 0``).
    """
    r = np.concatenate([[0.0], np.asarray(recall, np.float64), [1.0]])
    p = np.concatenate([[0.0], np.asarray(precision, np.float64), [0.0]])
    if r.shape != p.shape:
        raise ValueError(f"precision: expected the shape of recall {r.shape[0] - 2}, got {p.shape[0] - 2}")
    p = np.maximum.accumulate(p[::-1])[::-1]
    step = np.flatnonzero(r[1:] != r[:-1])
    return float(np.sum((r[step + 1] - r[step]) * p[step + 1]))


def box_ap(
    preds: Sequence[tuple],
    gts: Sequence[tuple],
    *,
    class_names: Sequence[str],
    thing_ids: Sequence[int],
    thresholds: Sequence[float] = (0.25, 0.5),
) -> dict[str, float]:
    """Box AP over many frames at 3-D IoU thresholds (module docstring, "Box AP").

    Args:
      preds: per frame ``(boxes (N, 6), classes (N,) int, scores (N,) float)`` (e.g. ``Instances.boxes,
        .classes, .scores``).
      gts: per frame ``(boxes (M, 6), classes (M,) int)`` (e.g. :func:`boxes_from_instances`), same length and
        unit as ``preds``.
      class_names: names of all classes (``LabelSet.class_names``), for the per-class keys.
      thing_ids: the classes scored.
      thresholds: IoU thresholds; a threshold ``t`` gives keys ``ap{round(100 t)}``.

    Returns:
      Python floats: ``ap25``, ``ap50`` (means over the thing classes with GT; 0.0 when none has), per class with
      GT ``ap25_<name>``, ``ap50_<name>``, and ``n_ap_classes`` (how many classes the means cover).
    """
    if len(preds) != len(gts):
        raise ValueError(f"preds: expected one entry per frame of gts ({len(gts)}), got {len(preds)}")
    things = np.flatnonzero(_thing_mask(len(class_names), thing_ids)).tolist()
    frames = []
    for f, (pred, gt) in enumerate(zip(preds, gts, strict=True)):
        if len(pred) != 3:
            raise ValueError(f"preds[{f}]: expected (boxes, classes, scores)")
        if len(gt) != 2:
            raise ValueError(f"gts[{f}]: expected (boxes, classes)")
        pb = _boxes(f"preds[{f}] boxes", pred[0])
        pc = _vector(f"preds[{f}] classes", pred[1], pb.shape[0], True)
        ps = _vector(f"preds[{f}] scores", pred[2], pb.shape[0], False)
        gb = _boxes(f"gts[{f}] boxes", gt[0])
        gc = _vector(f"gts[{f}] classes", gt[1], gb.shape[0], True)
        frames.append((pb, pc, ps, gb, gc))

    out: dict[str, float] = {}
    keys = [f"ap{round(100 * t)}" for t in thresholds]
    per_key: dict[str, list[float]] = {k: [] for k in keys}
    for c in things:
        n_gt = sum(int((gc == c).sum()) for *_, gc in frames)
        if n_gt == 0:
            continue
        # every prediction of class c: (frame, score, IoU row against that frame's class-c GT boxes)
        rows = []
        for f, (pb, pc, ps, gb, gc) in enumerate(frames):
            sel = np.flatnonzero(pc == c)
            ious = box_iou_3d(pb[sel], gb[gc == c])
            rows += [(f, ps[i], ious[k]) for k, i in enumerate(sel)]
        order = sorted(range(len(rows)), key=lambda k: -rows[k][1])  # stable: ties keep input order
        for t, key in zip(thresholds, keys, strict=True):
            taken = {f: np.zeros(int((fr[4] == c).sum()), bool) for f, fr in enumerate(frames)}
            hit = np.zeros(len(rows), bool)
            for rank, k in enumerate(order):
                f, _, iou = rows[k]
                cand = np.where(taken[f] | (iou < t), -1.0, iou)
                if cand.size and cand.max() >= 0:
                    taken[f][int(np.argmax(cand))] = True
                    hit[rank] = True
            tp = np.cumsum(hit)
            ap = average_precision(tp / n_gt, tp / np.arange(1, len(rows) + 1)) if rows else 0.0
            out[f"{key}_{class_names[c]}"] = ap
            per_key[key].append(ap)
    for key in keys:
        out[key] = float(np.mean(per_key[key])) if per_key[key] else 0.0
    out["n_ap_classes"] = float(len(per_key[keys[0]])) if keys else 0.0
    return out


class BoxAPAccumulator:
    """Collects the box lists frame by frame; :meth:`scores` runs :func:`box_ap` on them.

    ``acc.add(pred_boxes, pred_classes, pred_scores, gt_boxes, gt_classes)`` per frame (checked at once), then
    ``acc.scores(class_names, thing_ids)``.
    """

    def __init__(self) -> None:
        self.preds: list[tuple] = []
        self.gts: list[tuple] = []

    def add(self, pred_boxes, pred_classes, pred_scores, gt_boxes, gt_classes) -> None:
        pb, gb = _boxes("pred_boxes", pred_boxes), _boxes("gt_boxes", gt_boxes)
        pred = (
            pb,
            _vector("pred_classes", pred_classes, len(pb), True),
            _vector("pred_scores", pred_scores, len(pb), False),
        )
        self.preds.append(pred)
        self.gts.append((gb, _vector("gt_classes", gt_classes, len(gb), True)))

    def scores(
        self, class_names: Sequence[str], thing_ids: Sequence[int], thresholds: Sequence[float] = (0.25, 0.5)
    ) -> dict[str, float]:
        return box_ap(self.preds, self.gts, class_names=class_names, thing_ids=thing_ids, thresholds=thresholds)


class InstanceScorer:
    """Panoptic statistics and box AP of predicted instances, accumulated frame by frame.

    ``scorer.add(...)`` per frame with the prediction (semantics, instance ids and the instances' box list) and the
    ground truth (semantics with ``ignore_index``, instance ids; its boxes are :func:`boxes_from_instances`), then
    ``scorer.scores()`` -> :func:`panoptic_scores` and :func:`box_ap` in one dict. The prediction's thing segments
    are its ``(class, id)`` pairs (:func:`panoptic_stats`), so pass semantics whose thing voxels carry their
    instance's class (the argmax the instances were made from does).
    """

    def __init__(self, class_names: Sequence[str], thing_ids: Sequence[int], *, ignore_index: int = 255) -> None:
        self.class_names, self.thing_ids = tuple(class_names), tuple(int(t) for t in thing_ids)
        self.ignore_index = ignore_index
        self.stats = PanopticStats.zeros(len(self.class_names))
        self.boxes = BoxAPAccumulator()
        self.instances = 0

    def add(self, pred_sem, pred_ids, pred_boxes, pred_classes, pred_scores, gt_sem, gt_ids) -> None:
        """One frame: ``(X, Y, Z)`` integer volumes and the ``(N, 6)`` / ``(N,)`` / ``(N,)`` prediction box list."""
        self.stats = self.stats + panoptic_stats(pred_sem, pred_ids, gt_sem, gt_ids, num_classes=len(self.class_names),
                                                 thing_ids=self.thing_ids, ignore_index=self.ignore_index)  # fmt: skip
        gt_boxes, gt_classes, _ = boxes_from_instances(gt_sem, gt_ids, self.thing_ids)
        self.boxes.add(pred_boxes, pred_classes, pred_scores, gt_boxes, gt_classes)
        self.instances += len(np.asarray(pred_classes))

    def scores(self, thresholds: Sequence[float] = (0.25, 0.5)) -> dict[str, float]:
        return {**panoptic_scores(self.stats, self.class_names, self.thing_ids),
                **self.boxes.scores(self.class_names, self.thing_ids, thresholds)}  # fmt: skip
