"""Semantic scene completion metrics from a confusion matrix (spec ``official_voxdet.md`` §8,
``semantickitti_format.md`` §2).

The only per-batch work is :func:`confusion_matrix` (jit-able, ``jnp.bincount`` over masked ``pred * C + target``
indices). Confusion matrices add exactly, so accumulating over batches, devices (a ``psum`` or a sum of per-device
matrices) and hosts gives the dataset matrix; every score is then a function of that matrix:

* :func:`completion_scores` -- binary occupancy (class > 0) IoU / precision / recall;
* :func:`semantic_scores` -- per-class IoU and the mIoU over classes ``1..C-1`` (empty left out), with
  ``rule="official"`` (``evaluate_completion.py`` / ``np_ioueval.py`` of semantic-kitti-api: ``1e-15`` in the
  denominator, so an absent class scores 0 and still counts in the mean) or ``rule="voxdet"`` (MonoScene / VoxDet
  ``SSCMetrics``: ``1e-5`` in the denominator);
* :func:`update` / :func:`summarize` -- a small state-free API: the state is the ``(C, C)`` int64 NumPy matrix.

Convention (as ``evaluate_completion.py``): ``cm[p, t]`` counts voxels predicted ``p`` with ground truth ``t``
(rows = prediction, columns = ground truth); voxels whose ground truth is ``ignore_index`` are not counted.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "confusion_matrix",
    "completion_scores",
    "semantic_scores",
    "update",
    "summarize",
]

Rule = Literal["official", "voxdet"]
_FLOAT32_EPS = float(np.finfo(np.float32).eps)


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def confusion_matrix(
    pred: jax.Array,
    target: jax.Array,
    num_classes: int,
    ignore_index: int = 255,
) -> jax.Array:
    """Confusion matrix of one batch, ``cm[p, t]`` = #voxels with prediction ``p`` and ground truth ``t``.

    Official counterpart: ``iouEval.addBatch`` of semantic-kitti-api (``np.add.at`` on (pred, target)); the
    per-class TP/FP/FN of ``SSCMetrics.get_score_semantic_and_completion`` are its diagonal, row and column sums.

    Args:
      pred: ``(B, X, Y, Z)`` (any shape) integer predicted classes in ``[0, C)``.
      target: integer labels of the same shape, ``ignore_index`` = not evaluated.
      num_classes: ``C`` (static).
      ignore_index: label value excluded from the matrix (predictions there never count).

    Returns:
      ``(C, C)`` int32 counts (jit-able; exact to 2**31 - 1 voxels per call -- accumulate across batches with
      :func:`update`, which sums in int64 on the host).

    Raises:
      ValueError: on shape/dtype mismatch and -- when the inputs are concrete (not traced) -- on a prediction or a
      non-ignored target outside ``[0, C)`` (the official script crashes there too). Under ``jit`` such voxels are
      dropped from the matrix.
    """
    if tuple(pred.shape) != tuple(target.shape):
        raise ValueError(f"pred: expected the target's shape {tuple(target.shape)}, got {tuple(pred.shape)}")
    for name, arr in (("pred", pred), ("target", target)):
        if not jnp.issubdtype(arr.dtype, jnp.integer):
            raise ValueError(f"{name}: expected an integer dtype, got {arr.dtype}")
    if num_classes < 1:
        raise ValueError(f"num_classes: expected >= 1, got {num_classes}")
    pred = jnp.asarray(pred).astype(jnp.int32).reshape(-1)
    target = jnp.asarray(target).astype(jnp.int32).reshape(-1)
    valid = target != ignore_index
    in_range = valid & (target >= 0) & (target < num_classes) & (pred >= 0) & (pred < num_classes)
    if _is_concrete(pred) and _is_concrete(target):
        bad_t = valid & ((target < 0) | (target >= num_classes))
        if bool(jnp.any(bad_t)):
            raise ValueError(
                f"target: labels must be in [0, {num_classes}) or {ignore_index}, found "
                f"{np.unique(np.asarray(target)[np.asarray(bad_t)])[:10].tolist()}"
            )
        bad_p = valid & ((pred < 0) | (pred >= num_classes))
        if bool(jnp.any(bad_p)):
            raise ValueError(
                f"pred: classes must be in [0, {num_classes}) at evaluated voxels, found "
                f"{np.unique(np.asarray(pred)[np.asarray(bad_p)])[:10].tolist()}"
            )
    idx = jnp.where(in_range, pred * num_classes + target, num_classes * num_classes)
    counts = jnp.bincount(idx, length=num_classes * num_classes + 1)[:-1]
    return counts.reshape(num_classes, num_classes).astype(jnp.int32)


def _as_cm(cm) -> np.ndarray:
    cm = np.asarray(cm)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1]:
        raise ValueError(f"cm: expected a square (C, C) confusion matrix, got shape {cm.shape}")
    return cm.astype(np.int64)


def completion_scores(cm, rule: Rule = "official") -> dict[str, float]:
    """Scene-completion (binary occupancy, class > 0) IoU, precision and recall from a confusion matrix.

    A voxel is occupied if its class is in ``1..C-1``; a wrong class among occupied voxels still counts as a TP.
    ``TP = sum cm[1:, 1:]``, ``FP = sum cm[1:, 0]``, ``FN = sum cm[0, 1:]``.

    * ``official`` (``evaluate_completion.py``): ``precision = TP / (TP + FP + eps32)``,
      ``recall = TP / (TP + FN + eps32)``, ``iou = TP / (sum cm - cm[0, 0])`` (the script divides by zero when no
      voxel is occupied in prediction or ground truth; this returns 0 there).
    * ``voxdet`` (``SSCMetrics.get_stats``): plain ratios, all three 0 when ``TP == 0``.

    Args:
      cm: ``(C, C)`` integer confusion matrix (rows prediction, columns ground truth).
      rule: ``"official"`` or ``"voxdet"``.

    Returns:
      ``{"iou", "precision", "recall"}`` as Python floats (computed in float64).
    """
    cm = _as_cm(cm)
    tp = float(cm[1:, 1:].sum())
    fp = float(cm[1:, 0].sum())
    fn = float(cm[0, 1:].sum())
    if rule == "official":
        union = tp + fp + fn
        return {
            "iou": tp / union if union > 0 else 0.0,
            "precision": tp / (tp + fp + _FLOAT32_EPS),
            "recall": tp / (tp + fn + _FLOAT32_EPS),
        }
    if rule == "voxdet":
        if tp == 0:
            return {"iou": 0.0, "precision": 0.0, "recall": 0.0}
        return {"iou": tp / (tp + fp + fn), "precision": tp / (tp + fp), "recall": tp / (tp + fn)}
    raise ValueError(f"rule: expected 'official' or 'voxdet', got {rule!r}")


def semantic_scores(cm, rule: Rule = "official") -> tuple[np.ndarray, float]:
    """Per-class IoU and the mIoU over classes ``1..C-1`` (empty class 0 left out).

    ``iou_c = TP_c / (TP_c + FP_c + FN_c + eps)`` with ``TP_c = cm[c, c]``, ``FP_c = sum_t cm[c, t] - TP_c``
    (FP includes voxels whose ground truth is empty), ``FN_c = sum_p cm[p, c] - TP_c``.

    * ``official`` (``np_ioueval.iouEval.getIoU``, empty ignore list): ``eps = 1e-15``, so a class absent from both
      prediction and ground truth scores 0 and still counts in the mean (``class_jaccard[1:].mean()``).
    * ``voxdet`` (``SSCMetrics``): ``eps = 1e-5`` (biases rare classes by about ``1e-5 / union``); absent classes
      also score 0 and count.

    Args:
      cm: ``(C, C)`` integer confusion matrix (rows prediction, columns ground truth), ``C >= 2``.
      rule: ``"official"`` or ``"voxdet"``.

    Returns:
      ``(iou (C,) float64 NumPy array, miou Python float)``.
    """
    cm = _as_cm(cm)
    if cm.shape[0] < 2:
        raise ValueError(f"cm: semantic scores need at least 2 classes (empty + one), got shape {cm.shape}")
    if rule == "official":
        eps = 1e-15
    elif rule == "voxdet":
        eps = 1e-5
    else:
        raise ValueError(f"rule: expected 'official' or 'voxdet', got {rule!r}")
    tp = np.diag(cm).astype(np.float64)
    fp = cm.sum(axis=1) - tp
    fn = cm.sum(axis=0) - tp
    iou = tp / (tp + fp + fn + eps)
    return iou, float(iou[1:].mean())


def update(cm, pred: jax.Array, target: jax.Array, *, num_classes: int | None = None, ignore_index: int = 255):
    """Accumulate one batch into a running confusion matrix (host side, int64 -- exact for any dataset size).

    Args:
      cm: running ``(C, C)`` matrix, or ``None`` to start (then ``num_classes`` is required).
      pred, target: as :func:`confusion_matrix`; or pass a precomputed per-batch/per-device matrix as ``pred`` with
        ``target=None`` (e.g. the output of a jitted eval step), which is simply added.
      num_classes: ``C`` when ``cm`` is ``None``.
      ignore_index: label value excluded.

    Returns:
      ``(C, C)`` int64 NumPy matrix (a new array; the input is not modified).
    """
    if cm is None:
        if num_classes is None:
            raise ValueError("num_classes: required when cm is None")
        cm = np.zeros((num_classes, num_classes), np.int64)
    cm = _as_cm(cm)
    c = cm.shape[0]
    if num_classes is not None and num_classes != c:
        raise ValueError(f"num_classes: {num_classes} does not match cm of shape {cm.shape}")
    if target is None:
        batch = _as_cm(pred)
        if batch.shape != cm.shape:
            raise ValueError(f"pred: expected a {cm.shape} confusion matrix, got shape {batch.shape}")
    else:
        batch = np.asarray(confusion_matrix(jnp.asarray(pred), jnp.asarray(target), c, ignore_index)).astype(np.int64)
    return cm + batch


def summarize(
    cm,
    rule: Rule = "official",
    class_names: Sequence[str] | None = None,
) -> dict[str, float]:
    """All scores of a confusion matrix as a flat dict of Python floats.

    Keys: ``completion_iou``, ``completion_precision``, ``completion_recall``, ``miou`` and ``iou_<name>`` for every
    class (``iou_<index>`` without ``class_names``; class 0 included, although the mIoU leaves it out).

    Args:
      cm: ``(C, C)`` confusion matrix.
      rule: ``"official"`` (semantic-kitti-api) or ``"voxdet"`` (SSCMetrics), for both completion and semantics.
      class_names: optional ``C`` names.
    """
    cm = _as_cm(cm)
    if class_names is not None and len(class_names) != cm.shape[0]:
        raise ValueError(f"class_names: expected {cm.shape[0]} names, got {len(class_names)}")
    comp = completion_scores(cm, rule)
    iou, miou = semantic_scores(cm, rule)
    out = {
        "completion_iou": comp["iou"],
        "completion_precision": comp["precision"],
        "completion_recall": comp["recall"],
        "miou": miou,
    }
    names = class_names if class_names is not None else [str(i) for i in range(cm.shape[0])]
    for name, v in zip(names, iou):
        out[f"iou_{name}"] = float(v)
    return out
