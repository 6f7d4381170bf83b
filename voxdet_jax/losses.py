"""VoxDet training objectives, exactly as the released code computes them (spec ``official_voxdet.md`` §5).

All functions are pure, channel-last and vectorised over classes (no Python loop over classes). The public losses
are wrapped in ``jax.jit`` (static keyword arguments: ``ignore_index``, ``empty_index``, ``fidelity``, ``weights``)
so eager calls compile once per shape; inside a jitted train step they simply inline.

* :func:`weighted_cross_entropy` -- ``nn.CrossEntropyLoss(weight=w, ignore_index=255, reduction='mean')``.
* :func:`sem_scal_loss` / :func:`geo_scal_loss` -- the MonoScene scene-class affinity losses
  (``semkitti.py``: ``sem_scal_loss``, ``geo_scal_loss``) with their per-class skip rules and torch's BCE.
* :func:`regression_loss` -- ``VoxDetHead.reg_loss`` in two fidelities (``official``: the released, unmasked form;
  ``paper``: a masked mean over valid voxels).
* :class:`LossWeights` and :func:`voxdet_loss` -- the weighted sum with the released loss-dict keys.
* the camera depth pretraining (``CGFormerSegDepth``, spec §7): :func:`depth_kld_loss` (``GeometryDepth_Net``'s
  KLD depth loss, target :func:`gaussian_depth_target`), :func:`masked_segmentation_loss` (the 2-D segmentation
  head's CE on LiDAR pixels) and their sum :func:`depth_pretrain_loss`.

Losses are always computed in float32 (bfloat16 logits are upcast first), whatever the compute dtype of the model.
Class weights are an argument (``1 / ln(freq + 0.001)``, see ``voxdet_jax.data.labels``); this module does not import
``data/`` (layering).

Where torch would produce NaN or raise on a degenerate batch (no valid voxel at all), these functions return a
finite value with a finite gradient instead; each docstring says what torch does there.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from typing import Literal

import chex
import jax
import jax.numpy as jnp

from voxdet_jax.choices import FIDELITIES, check_choice
from voxdet_jax.ops.schedule import after

__all__ = [
    "IGNORE_INDEX",
    "LossWeights",
    "LIDAR_SEMANTICKITTI",
    "CAMERA_SEMANTICKITTI",
    "CAMERA_KITTI360",
    "bce_target_one",
    "classification_losses",
    "weighted_cross_entropy",
    "sem_scal_loss",
    "geo_scal_loss",
    "regression_loss",
    "voxdet_loss",
    "DEPTH_PRETRAIN_TERMS",
    "gaussian_depth_target",
    "depth_kld_loss",
    "masked_segmentation_loss",
    "depth_pretrain_loss",
]

IGNORE_INDEX = 255
Fidelity = Literal["official", "paper"]


# ----------------------------------------------------------------------------------------------------------------
# validation helpers
# ----------------------------------------------------------------------------------------------------------------


def _check_logits_target(logits, target, name_logits: str = "logits", name_target: str = "target") -> None:
    if logits.ndim != 5:
        raise ValueError(f"{name_logits}: expected shape (B, X, Y, Z, C), got {tuple(logits.shape)}")
    if not jnp.issubdtype(logits.dtype, jnp.floating):
        raise ValueError(f"{name_logits}: expected a floating dtype, got {logits.dtype}")
    if tuple(target.shape) != tuple(logits.shape[:-1]):
        raise ValueError(
            f"{name_target}: expected shape {tuple(logits.shape[:-1])} (the logits without C), got {tuple(target.shape)}"
        )
    if not jnp.issubdtype(target.dtype, jnp.integer):
        raise ValueError(f"{name_target}: expected an integer dtype (labels, 255 = ignore), got {target.dtype}")


def _safe_div(num: jax.Array, den: jax.Array) -> jax.Array:
    """``num / den`` where ``den != 0``, else 0 -- with a finite gradient on both branches."""
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


# ----------------------------------------------------------------------------------------------------------------
# torch's binary cross-entropy against a target of 1
# ----------------------------------------------------------------------------------------------------------------


@jax.custom_jvp
def bce_target_one(x: jax.Array) -> jax.Array:
    """``F.binary_cross_entropy(x, ones_like(x))`` elementwise: ``-max(log x, -100)``.

    Args:
      x: float array of probabilities in [0, 1] (any shape).

    Returns:
      Same shape and dtype. The derivative reproduces torch's ``binary_cross_entropy_backward``:
      ``(x - 1) / max(x (1 - x), 1e-12)``, i.e. ``-1/x`` inside (0, 1), 0 at ``x == 1`` and ``-1e12`` at ``x == 0``
      (hand-written for fidelity: plain autodiff of the clamp would give -1 at x == 1 and 0 at x == 0).
    """
    return -jnp.maximum(jnp.log(x), -100.0)


@bce_target_one.defjvp
def _bce_target_one_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y = bce_target_one(x)
    grad = (x - 1.0) / jnp.maximum(x * (1.0 - x), 1e-12)
    return y, grad * dx


# ----------------------------------------------------------------------------------------------------------------
# classification losses
# ----------------------------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("ignore_index",))
def weighted_cross_entropy(
    logits: jax.Array,
    target: jax.Array,
    class_weights: jax.Array,
    ignore_index: int = IGNORE_INDEX,
) -> jax.Array:
    """Class-weighted cross-entropy, the batch's weighted mean over non-ignored voxels.

    Torch counterpart: ``nn.CrossEntropyLoss(weight=class_weights, ignore_index=255, reduction='mean')`` on
    ``(B, C, X, Y, Z)`` logits (``CE_ssc_loss`` in the official ``semkitti.py``):
    ``sum_v w[y_v] * (-log softmax(logits_v)[y_v]) / sum_v w[y_v]`` over voxels with ``y_v != ignore_index``.

    Args:
      logits: ``(B, X, Y, Z, C)`` float logits (upcast to float32).
      target: ``(B, X, Y, Z)`` integer labels in ``[0, C)`` or ``ignore_index``.
      class_weights: ``(C,)`` float weights (the official ``1/ln(freq + 0.001)``).
      ignore_index: label value that is skipped.

    Returns:
      Scalar float32. If every voxel is ignored torch returns NaN (0/0); this returns 0 with a zero gradient.
    """
    _check_logits_target(logits, target)
    num_classes = logits.shape[-1]
    if tuple(class_weights.shape) != (num_classes,):
        raise ValueError(f"class_weights: expected shape ({num_classes},), got {tuple(class_weights.shape)}")
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    valid = target != ignore_index
    safe_t = jnp.where(valid, target, 0).astype(jnp.int32)
    # one-hot contraction instead of take_along_axis: fuses with the log-softmax (no gather, no index constant)
    onehot = safe_t[..., None] == jnp.arange(num_classes, dtype=safe_t.dtype)
    nll = -jnp.sum(jnp.where(onehot, logp, 0.0), axis=-1)
    w = jnp.where(valid, class_weights.astype(jnp.float32)[safe_t], 0.0)
    return _safe_div(jnp.sum(w * nll), jnp.sum(w))


def _class_probs(logits: jax.Array) -> jax.Array:
    return jax.nn.softmax(logits.astype(jnp.float32), axis=-1)


@functools.partial(jax.jit, static_argnames=("ignore_index",))
def sem_scal_loss(logits: jax.Array, target: jax.Array, ignore_index: int = IGNORE_INDEX) -> jax.Array:
    """MonoScene semantic scene-class affinity loss (official ``sem_scal_loss``), vectorised over classes.

    With ``P = softmax(logits)`` restricted to voxels whose label is not ``ignore_index`` (flattened over batch and
    space), for every class ``i`` (empty included) with ``t = [y == i]`` and ``sum t > 0``:
    ``BCE(sum P_i t / sum P_i)`` (only if ``sum P_i > 0``) ``+ BCE(sum P_i t / sum t)``
    ``+ BCE(sum (1-P_i)(1-t) / sum (1-t))`` (only if ``sum (1-t) > 0``); the loss is the sum over present classes
    divided by their number. ``BCE(x) = -max(log x, -100)`` (:func:`bce_target_one`).

    Args:
      logits: ``(B, X, Y, Z, C)`` float logits (upcast to float32).
      target: ``(B, X, Y, Z)`` integer labels, ``ignore_index`` = ignore.
      ignore_index: label value that is skipped.

    Returns:
      Scalar float32. If no class is present (every voxel ignored) torch raises ``ZeroDivisionError``
      (``0 / count`` with integer count 0); this returns 0 with a zero gradient.
    """
    _check_logits_target(logits, target)
    num_classes = logits.shape[-1]
    probs = _class_probs(logits).reshape(-1, num_classes)  # (N, C)
    y = target.reshape(-1)
    valid = y != ignore_index  # (N,)
    classes = jnp.arange(num_classes, dtype=y.dtype)
    t = (y[:, None] == classes[None, :]) & valid[:, None]  # masked one-hot, (N, C) bool (fused, never stored)
    sum_t = jnp.sum(t, axis=0, dtype=jnp.int32).astype(jnp.float32)  # (C,) exact counts
    sum_not_t = jnp.sum(valid, dtype=jnp.int32).astype(jnp.float32) - sum_t
    nominator = jnp.sum(jnp.where(t, probs, 0.0), axis=0)
    sum_p = jnp.sum(jnp.where(valid[:, None], probs, 0.0), axis=0)
    return _sem_scal_from_sums(nominator, sum_p, sum_t, sum_not_t)


def _sem_scal_from_sums(nominator, sum_p, sum_t, sum_not_t) -> jax.Array:
    """:func:`sem_scal_loss` from its per-class sums ``(C,)``: ``sum P t``, ``sum P``, ``sum t``, ``sum (1-t)``."""
    # sum (1 - P)(1 - t) over valid voxels = sum (1 - t) - (sum P - sum P t): one fewer pass over (N, C)
    spec_num = sum_not_t - (sum_p - nominator)
    present = sum_t > 0
    loss_prec = jnp.where(sum_p > 0, bce_target_one(_safe_div(nominator, sum_p)), 0.0)
    loss_rec = bce_target_one(_safe_div(nominator, sum_t))
    loss_spec = jnp.where(sum_not_t > 0, bce_target_one(_safe_div(spec_num, sum_not_t)), 0.0)
    per_class = jnp.where(present, loss_prec + loss_rec + loss_spec, 0.0)
    count = jnp.sum(present.astype(jnp.float32))
    return _safe_div(jnp.sum(per_class), count)


@functools.partial(jax.jit, static_argnames=("empty_index", "ignore_index"))
def geo_scal_loss(
    logits: jax.Array,
    target: jax.Array,
    empty_index: int = 0,
    ignore_index: int = IGNORE_INDEX,
) -> jax.Array:
    """MonoScene geometric scene-class affinity loss (official ``geo_scal_loss(..., non_empty_idx=0)``).

    ``pe = P_empty``, ``po = 1 - pe``, ``t = [y != empty_index]``, all restricted to ``y != ignore_index``:
    ``BCE(sum t po / (sum po + 1e-5)) + BCE(sum t po / (sum t + 1e-5)) + BCE(sum (1-t) pe / (sum (1-t) + 1e-5))``.

    Args:
      logits: ``(B, X, Y, Z, C)`` float logits (upcast to float32).
      target: ``(B, X, Y, Z)`` integer labels, ``ignore_index`` = ignore.
      empty_index: the class index of "empty" (the official ``non_empty_idx=0`` really is the empty index).
      ignore_index: label value that is skipped.

    Returns:
      Scalar float32. With no valid voxel every ratio is 0/1e-5 = 0, so the loss is 300 -- as in torch.
    """
    _check_logits_target(logits, target)
    num_classes = logits.shape[-1]
    if not 0 <= empty_index < num_classes:
        raise ValueError(f"empty_index: expected a class in [0, {num_classes}), got {empty_index}")
    probs = _class_probs(logits)
    valid = (target != ignore_index).astype(jnp.float32)
    pe = probs[..., empty_index]
    po = 1.0 - pe
    t = (target != empty_index).astype(jnp.float32) * valid
    not_t = (1.0 - t) * valid
    return _geo_scal_from_sums(jnp.sum(t * po), jnp.sum(po * valid), jnp.sum(not_t * pe), jnp.sum(t), jnp.sum(not_t))


def _geo_scal_from_sums(inter, sum_po, spec_num, sum_t, sum_not_t) -> jax.Array:
    """:func:`geo_scal_loss` from its sums: ``sum t po``, ``sum po``, ``sum (1-t) pe``, ``sum t``, ``sum (1-t)``."""
    precision = inter / (sum_po + 1e-5)
    recall = inter / (sum_t + 1e-5)
    spec = spec_num / (sum_not_t + 1e-5)
    return bce_target_one(precision) + bce_target_one(recall) + bce_target_one(spec)


# ----------------------------------------------------------------------------------------------------------------
# the three classification terms in one pass
# ----------------------------------------------------------------------------------------------------------------

# sums over voxels that the three terms are functions of: differentiable ones (linear in P or log P) ...
_DIFF_SUMS = ("nll", "nominator", "sum_p", "inter", "sum_po", "spec_num")
# ... and label counts (constants)
_COUNT_SUMS = ("count", "sum_not_t", "sum_tg", "sum_ntg")


def _classification_masks(target: jax.Array, num_classes: int, ignore_index: int, empty_index: int):
    """``(N,)`` labels -> masked one-hot ``t (N, C)`` bool, ``valid (N,)`` and geo's ``tg``/``ntg`` ``(N,)`` f32."""
    valid = target != ignore_index
    t = (target[:, None] == jnp.arange(num_classes, dtype=target.dtype)[None, :]) & valid[:, None]
    vf = valid.astype(jnp.float32)
    tg = (target != empty_index).astype(jnp.float32) * vf
    return t, valid, tg, (1.0 - tg) * vf


def _classification_sums(z: jax.Array, target: jax.Array, ignore_index: int, empty_index: int) -> dict:
    """Every per-class / scalar sum of CE, sem_scal and geo_scal from ``z (N, C)`` float32 logits."""
    num_classes = z.shape[-1]
    t, valid, tg, ntg = _classification_masks(target, num_classes, ignore_index, empty_index)
    logp = jax.nn.log_softmax(z, axis=-1)
    probs = jax.nn.softmax(z, axis=-1)
    count = jnp.sum(t, axis=0, dtype=jnp.int32).astype(jnp.float32)
    vf = valid.astype(jnp.float32)
    pe = probs[:, empty_index]
    po = 1.0 - pe
    return {
        "nll": jnp.sum(jnp.where(t, -logp, 0.0), axis=0),
        "nominator": jnp.sum(jnp.where(t, probs, 0.0), axis=0),
        "sum_p": jnp.sum(jnp.where(valid[:, None], probs, 0.0), axis=0),
        "inter": jnp.sum(tg * po),
        "sum_po": jnp.sum(po * vf),
        "spec_num": jnp.sum(ntg * pe),
        "count": count,
        "sum_not_t": jnp.sum(valid, dtype=jnp.int32).astype(jnp.float32) - count,
        "sum_tg": jnp.sum(tg),
        "sum_ntg": jnp.sum(ntg),
    }


def _classification_from_sums(sums: dict, class_weights: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    cw = class_weights.astype(jnp.float32)
    ce = _safe_div(jnp.sum(cw * sums["nll"]), jnp.sum(cw * sums["count"]))
    sem = _sem_scal_from_sums(sums["nominator"], sums["sum_p"], sums["count"], sums["sum_not_t"])
    geo = _geo_scal_from_sums(sums["inter"], sums["sum_po"], sums["spec_num"], sums["sum_tg"], sums["sum_ntg"])
    return ce, sem, geo


VOXEL_CHUNK = 1 << 16
"""Voxels per step of :func:`classification_losses`' loops (5 MB per float32 ``(chunk, 20)`` temporary)."""


def _voxel_chunks(logits: jax.Array, target: jax.Array, ignore_index: int) -> tuple[jax.Array, jax.Array]:
    """``(B, X, Y, Z, C)``, ``(B, X, Y, Z)`` -> ``(K, chunk, C)`` logits and ``(K, chunk)`` labels, padded with ignored
    voxels (which add nothing to any sum) when ``B*X*Y*Z`` is not a multiple of the chunk."""
    num_classes = logits.shape[-1]
    z, y = logits.reshape(-1, num_classes), target.reshape(-1)
    n = z.shape[0]
    chunk = min(VOXEL_CHUNK, n)
    pad = -n % chunk
    if pad:
        z = jnp.pad(z, ((0, pad), (0, 0)))
        y = jnp.pad(y, (0, pad), constant_values=ignore_index)
    return z.reshape(-1, chunk, num_classes), y.reshape(-1, chunk)


def _chunked_sums(logits, target, ignore_index, empty_index) -> dict:
    zs, ys = _voxel_chunks(logits, target, ignore_index)

    def step(acc, chunk):
        z, y = chunk
        part = _classification_sums(z.astype(jnp.float32), y, ignore_index, empty_index)
        return jax.tree.map(jnp.add, acc, part), None

    zero = jax.tree.map(
        jnp.zeros_like,
        jax.eval_shape(lambda: _classification_sums(zs[0].astype(jnp.float32), ys[0], ignore_index, empty_index)),
    )
    sums, _ = jax.lax.scan(step, zero, (zs, ys))
    return sums


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _classification_losses(logits, target, class_weights, ignore_index, empty_index):
    return _classification_from_sums(_chunked_sums(logits, target, ignore_index, empty_index), class_weights)


def _classification_losses_fwd(logits, target, class_weights, ignore_index, empty_index):
    sums = _chunked_sums(logits, target, ignore_index, empty_index)
    return _classification_from_sums(sums, class_weights), (logits, target, class_weights, sums)


def _classification_logits_grad(z, y, d, ignore_index, empty_index):
    """``dL/dz`` of one chunk ``z (n, C)`` float32 from the cotangents ``d`` of the sums (see the bwd)."""
    num_classes = z.shape[-1]
    t, valid, tg, ntg = _classification_masks(y, num_classes, ignore_index, empty_index)
    probs = jax.nn.softmax(z, axis=-1)
    is_empty = jnp.arange(num_classes) == empty_index
    d_pe = -d["inter"] * tg - d["sum_po"] * valid.astype(jnp.float32) + d["spec_num"] * ntg  # (n,)
    d_p = (
        jnp.where(t, d["nominator"], 0.0)
        + jnp.where(valid[:, None], d["sum_p"], 0.0)
        + jnp.where(is_empty, d_pe[:, None], 0.0)
    )
    d_nll = jnp.sum(jnp.where(t, d["nll"], 0.0), axis=-1, keepdims=True)  # (n, 1): d nll[y] on valid voxels
    # d(-log P_y)/dz = P - onehot(y); sum_P terms through the softmax Jacobian
    return probs * (d_p - jnp.sum(probs * d_p, axis=-1, keepdims=True)) + d_nll * jnp.where(t, probs - 1.0, probs)


def _classification_losses_bwd(ignore_index, empty_index, res, g):
    logits, target, class_weights, sums = res
    # cotangents of the sums: autodiff of the small (C,)-sized functions (same derivative rules as the separate
    # losses: bce_target_one's, _safe_div's)
    diff = {k: sums[k] for k in _DIFF_SUMS}

    def from_diff(diff, cw):
        return _classification_from_sums({**sums, **diff}, cw)

    _, vjp = jax.vjp(from_diff, diff, class_weights)
    d, d_cw = vjp(tuple(g))
    # per voxel chunk: dL/dP from the sums linear in P, through the softmax; CE's sum is linear in log P. The loop
    # keeps every temporary chunk-sized; it starts once the sums' cotangents exist (``after``), not in the forward.
    zs, ys = _voxel_chunks(after(logits, d), target, ignore_index)
    dz = jax.lax.map(
        lambda c: _classification_logits_grad(c[0].astype(jnp.float32), c[1], d, ignore_index, empty_index).astype(
            logits.dtype
        ),
        (zs, ys),
    )
    n = logits.size // logits.shape[-1]
    dz = dz.reshape(-1, logits.shape[-1])[:n].reshape(logits.shape)
    return dz, None, d_cw.astype(class_weights.dtype)


_classification_losses.defvjp(_classification_losses_fwd, _classification_losses_bwd)


@functools.partial(jax.jit, static_argnames=("ignore_index", "empty_index"))
def classification_losses(
    logits: jax.Array,
    target: jax.Array,
    class_weights: jax.Array,
    ignore_index: int = IGNORE_INDEX,
    empty_index: int = 0,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(weighted_cross_entropy, sem_scal_loss, geo_scal_loss)`` of the same logits, in one pass, less memory.

    Same values as the three functions (up to float summation order: CE sums per class first) and the same
    gradients, which a custom VJP writes as one elementwise pass: every term is a function of per-class sums
    linear in ``P = softmax(logits)`` (or ``log P`` for CE), so ``dL/dlogits = P (G - sum_c P G) + r (P - t)``
    with ``G = dL/dP`` built from the sums' cotangents (autodiff of the small per-class functions, so
    :func:`bce_target_one`'s and the zero-division rules are kept) and ``r`` CE's per-voxel weight. Autodiff of
    the three separate losses keeps ~6 logits-sized temporaries alive at the peak of the backward; here the sums and the gradient are loops over chunks of :data:`VOXEL_CHUNK` voxels, so
    only the logits and their gradient are full-sized. Hand-written for memory.

    Args:
      logits: ``(B, X, Y, Z, C)`` float logits (upcast to float32).
      target: ``(B, X, Y, Z)`` integer labels, ``ignore_index`` = ignore.
      class_weights: ``(C,)`` CE class weights.
      ignore_index, empty_index: as :func:`weighted_cross_entropy` / :func:`geo_scal_loss`.

    Returns:
      Three float32 scalars. Torch counterparts: ``CE_ssc_loss``, ``sem_scal_loss``, ``geo_scal_loss`` (MonoScene).
    """
    _check_logits_target(logits, target)
    num_classes = logits.shape[-1]
    if tuple(class_weights.shape) != (num_classes,):
        raise ValueError(f"class_weights: expected shape ({num_classes},), got {tuple(class_weights.shape)}")
    if not 0 <= empty_index < num_classes:
        raise ValueError(f"empty_index: expected a class in [0, {num_classes}), got {empty_index}")
    return _classification_losses(logits, target, class_weights, ignore_index, empty_index)


# ----------------------------------------------------------------------------------------------------------------
# regression loss
# ----------------------------------------------------------------------------------------------------------------


def _nearest_strides(full: tuple[int, ...], coarse: tuple[int, ...], name: str) -> tuple[int, int, int]:
    strides = []
    for n_full, n_coarse in zip(full, coarse):
        s = n_full // n_coarse if n_coarse > 0 else 0
        if s < 1 or n_full // s != n_coarse:
            raise ValueError(
                f"{name}: spatial shape {tuple(coarse)} is not an integer nearest-downsampling of the label grid "
                f"{tuple(full)}"
            )
        strides.append(s)
    return tuple(strides)  # type: ignore[return-value]


@functools.partial(jax.jit, static_argnames=("fidelity", "ignore_index"))
def regression_loss(
    pred_offsets: jax.Array,
    gt_offsets_full: jax.Array,
    target_refined: jax.Array,
    *,
    fidelity: Fidelity = "official",
    ignore_index: int = IGNORE_INDEX,
) -> jax.Array:
    """L1 loss on the six normalised VoxNT distances (official ``VoxDetHead.reg_loss``), in two fidelities.

    Both the targets and the validity mask are nearest-downsampled from the label grid to the offset grid:
    voxel ``(s_x i, s_y j, s_z k)`` with ``s = X // x`` per axis (torch ``F.interpolate(scale_factor=0.25,
    mode='nearest')`` picks ``(4i, 4j, 4k)``). ``N_valid`` counts non-ignored voxels of the downsampled refined
    target over the whole batch.

    * ``official``: ``sum_{b,x,y,z,c} |pred - gt_down| / (2 N_valid + 1e-6)`` -- the released code's
      ``mask.shape[0] > 1`` quirk never applies the mask, so ignored voxels count in the numerator and each valid
      voxel weighs 3 channel-means. With ``N_valid == 0`` this is ``sum / 1e-6`` (finite, as in torch).
    * ``paper``: ``sum mask |pred - gt_down| / (6 N_valid)``, the mean over valid voxels and channels
      (0 with a zero gradient when ``N_valid == 0``).

    Args:
      pred_offsets: ``(B, x, y, z, 6)`` float predicted offsets (sigmoid outputs), order (x+, x-, y+, y-, z+, z-).
      gt_offsets_full: ``(B, X, Y, Z, 6)`` float VoxNT run lengths normalised by ``(X, X, Y, Y, Z, Z)`` of the
        full label grid, computed from the UNrefined labels (``voxdet_jax.ops.voxnt.official_offsets``).
      target_refined: ``(B, X, Y, Z)`` integer labels after GT refinement (255 = ignore).
      fidelity: ``"official"`` or ``"paper"``.
      ignore_index: label value that is invalid.

    Returns:
      Scalar float32.
    """
    if fidelity not in ("official", "paper"):
        raise ValueError(f"fidelity: expected 'official' or 'paper', got {fidelity!r}")
    if pred_offsets.ndim != 5 or pred_offsets.shape[-1] != 6:
        raise ValueError(f"pred_offsets: expected shape (B, x, y, z, 6), got {tuple(pred_offsets.shape)}")
    if target_refined.ndim != 4 or not jnp.issubdtype(target_refined.dtype, jnp.integer):
        raise ValueError(
            f"target_refined: expected integer labels of shape (B, X, Y, Z), got {tuple(target_refined.shape)} "
            f"{target_refined.dtype}"
        )
    if tuple(gt_offsets_full.shape) != tuple(target_refined.shape) + (6,):
        raise ValueError(
            f"gt_offsets_full: expected shape {tuple(target_refined.shape) + (6,)}, got {tuple(gt_offsets_full.shape)}"
        )
    if not jnp.issubdtype(gt_offsets_full.dtype, jnp.floating):
        raise ValueError(
            "gt_offsets_full: expected float offsets normalised by (X, X, Y, Y, Z, Z) "
            f"(voxdet_jax.ops.voxnt.official_offsets), got dtype {gt_offsets_full.dtype}"
        )
    if pred_offsets.shape[0] != target_refined.shape[0]:
        raise ValueError(
            f"pred_offsets: batch {pred_offsets.shape[0]} does not match target_refined batch {target_refined.shape[0]}"
        )
    sx, sy, sz = _nearest_strides(tuple(target_refined.shape[1:]), tuple(pred_offsets.shape[1:4]), "pred_offsets")
    x, y, z = pred_offsets.shape[1:4]
    gt_down = gt_offsets_full[:, : x * sx : sx, : y * sy : sy, : z * sz : sz, :].astype(jnp.float32)
    tgt_down = target_refined[:, : x * sx : sx, : y * sy : sy, : z * sz : sz]
    chex.assert_equal_shape([gt_down, pred_offsets])
    valid = (tgt_down != ignore_index).astype(jnp.float32)
    n_valid = jnp.sum(valid)
    abs_diff = jnp.abs(pred_offsets.astype(jnp.float32) - gt_down)
    if fidelity == "official":
        return jnp.sum(abs_diff) / (2.0 * n_valid + 1e-6)
    return _safe_div(jnp.sum(abs_diff * valid[..., None]), 6.0 * n_valid)


# ----------------------------------------------------------------------------------------------------------------
# weighted total
# ----------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Per-term loss weights of a released config (spec §5 table; ``loss_weight_cfg`` of the heads).

    Fields: ``ce``, ``sem_scal``, ``geo_scal``, ``reg`` (head, ``loss_voxel_ctr``) and ``aux_ce``, ``aux_sem_scal``,
    ``aux_geo_scal`` (the auxiliary ``OccHead``). Presets: :data:`LIDAR_SEMANTICKITTI`,
    :data:`CAMERA_SEMANTICKITTI`, :data:`CAMERA_KITTI360`, or ``LossWeights.preset(name)``.
    """

    ce: float = 3.0
    sem_scal: float = 1.0
    geo_scal: float = 5.0
    reg: float = 1.0
    aux_ce: float = 0.5
    aux_sem_scal: float = 0.5
    aux_geo_scal: float = 0.5

    @classmethod
    def preset(cls, name: str) -> LossWeights:
        """``"lidar_semantickitti"``, ``"camera_semantickitti"`` or ``"camera_kitti360"``."""
        try:
            return _PRESETS[name]
        except KeyError:
            raise ValueError(f"LossWeights preset: expected one of {sorted(_PRESETS)}, got {name!r}") from None


LIDAR_SEMANTICKITTI = LossWeights(3.0, 1.0, 5.0, 1.0, 0.5, 0.5, 0.5)
CAMERA_SEMANTICKITTI = LossWeights(3.0, 1.0, 1.0, 1.0, 0.2, 0.2, 0.2)
CAMERA_KITTI360 = LossWeights(4.0, 4.0, 4.0, 1.0, 0.2, 0.2, 0.2)
_PRESETS = {
    "lidar_semantickitti": LIDAR_SEMANTICKITTI,
    "camera_semantickitti": CAMERA_SEMANTICKITTI,
    "camera_kitti360": CAMERA_KITTI360,
}


_TERM_ORDER = (
    "loss_voxel_sem_scal",
    "loss_voxel_geo_scal",
    "loss_voxel_ce",
    "loss_voxel_ctr",
    "loss_aux_voxel_ce",
    "loss_aux_voxel_sem_scal",
    "loss_aux_voxel_geo_scal",
)


def voxdet_loss(
    outputs: Mapping[str, jax.Array],
    target_refined: jax.Array,
    gt_offsets_full: jax.Array | None,
    class_weights: jax.Array,
    weights: LossWeights = LIDAR_SEMANTICKITTI,
    fidelity: Fidelity = "official",
    ignore_index: int = IGNORE_INDEX,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The VoxDet training loss: the sum of the weighted terms of the released loss dict.

    Torch counterpart: ``VoxDetHead.loss`` + ``OccHead.loss`` summed by the Lightning model.

    Args:
      outputs: ``logits (B, X, Y, Z, C)``; optional ``offsets (B, x, y, z, 6)`` (absent: the ablation without the
        regression branch, no ``loss_voxel_ctr``); optional ``aux_logits (B, X, Y, Z, C)`` (the aux ``OccHead``).
      target_refined: ``(B, X, Y, Z)`` integer labels after GT refinement (255 = ignore), used by every term.
      gt_offsets_full: ``(B, X, Y, Z, 6)`` normalised VoxNT offsets of the unrefined labels; may be ``None`` when
        ``outputs`` has no ``offsets``.
      class_weights: ``(C,)`` CE class weights.
      weights: per-term weights (:class:`LossWeights` preset).
      fidelity: regression-loss fidelity, ``"official"`` or ``"paper"``.
      ignore_index: label value that is skipped.

    Returns:
      ``(total, terms)``: scalar float32 total and a dict of the *weighted* scalar terms with keys
      ``loss_voxel_sem_scal``, ``loss_voxel_geo_scal``, ``loss_voxel_ce``, ``loss_voxel_ctr`` (if offsets),
      ``loss_aux_voxel_ce``, ``loss_aux_voxel_sem_scal``, ``loss_aux_voxel_geo_scal`` (if aux_logits).
    """
    if "logits" not in outputs:
        raise ValueError(f"outputs: expected a 'logits' entry, got keys {sorted(outputs)}")
    if outputs.get("offsets") is not None and gt_offsets_full is None:
        raise ValueError("gt_offsets_full: required when outputs has 'offsets' (the regression branch)")
    outputs = {k: outputs.get(k) for k in ("logits", "offsets", "aux_logits")}
    total, terms = _voxdet_loss_jit(
        outputs,
        target_refined,
        gt_offsets_full,
        class_weights,
        weights=weights,
        fidelity=fidelity,
        ignore_index=ignore_index,
    )
    return total, {k: terms[k] for k in _TERM_ORDER if k in terms}  # jit sorts dict keys; restore the released order


@functools.partial(jax.jit, static_argnames=("weights", "fidelity", "ignore_index"))
def _voxdet_loss_jit(outputs, target_refined, gt_offsets_full, class_weights, *, weights, fidelity, ignore_index):
    logits = outputs["logits"]
    terms: dict[str, jax.Array] = {}
    ce, sem, geo = classification_losses(logits, target_refined, class_weights, ignore_index=ignore_index)
    terms["loss_voxel_sem_scal"] = weights.sem_scal * sem
    terms["loss_voxel_geo_scal"] = weights.geo_scal * geo
    terms["loss_voxel_ce"] = weights.ce * ce
    if outputs.get("offsets") is not None:
        terms["loss_voxel_ctr"] = weights.reg * regression_loss(
            outputs["offsets"], gt_offsets_full, target_refined, fidelity=fidelity, ignore_index=ignore_index
        )
    aux = outputs.get("aux_logits")
    if aux is not None:
        _check_logits_target(aux, target_refined, "aux_logits", "target_refined")
        ce, sem, geo = classification_losses(aux, target_refined, class_weights, ignore_index=ignore_index)
        terms["loss_aux_voxel_ce"] = weights.aux_ce * ce
        terms["loss_aux_voxel_sem_scal"] = weights.aux_sem_scal * sem
        terms["loss_aux_voxel_geo_scal"] = weights.aux_geo_scal * geo
    total = sum(terms.values(), jnp.zeros((), jnp.float32))
    return total, terms


# ----------------------------------------------------------------------------------------------------------------
# depth pretraining (CGFormerSegDepth, spec §7): the KLD depth loss and the 2-D segmentation loss
# ----------------------------------------------------------------------------------------------------------------

KLD_DEPTH_STD = 0.5
"""``GeometryDepth_Net.constant_std``: the std (metres) of the Gaussian depth target (the released KLD path)."""
KLD_LOG_EPS = 1e-4
"""``torch.log(depth_preds + 1e-4)`` of the official KLD loss."""


def _depth_edges(dbound, num_bins: int) -> jax.Array:
    """The ``D + 1`` bin edges ``torch.arange(start - step / 2, stop, step)`` of the Gaussian target (float32)."""
    start, stop, step = (float(v) for v in dbound)
    lo = start - step / 2
    n = int(math.ceil((stop - lo) / step))
    if n != num_bins + 1:
        raise ValueError(
            f"dbound {tuple(dbound)}: the official Gaussian target has arange(start - step/2, stop, step) = {n} edges, "
            f"which does not give the {num_bins} depth bins of the predictions ({num_bins + 1} edges needed)"
        )
    return (lo + step * jnp.arange(n, dtype=jnp.float32)).astype(jnp.float32)


def _check_depth_map(x, name: str, ndim: int = 3) -> None:
    if x.ndim != ndim or not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name}: expected a float array of rank {ndim}, got shape {tuple(x.shape)} dtype {x.dtype}")


def _patch_min_depth(gt_depths: jax.Array, downsample: int) -> jax.Array:
    """The minimum non-zero depth of every ``downsample x downsample`` patch, 0 where the patch has none:
    ``(B, H, W)`` -> ``(B, H / downsample, W / downsample)`` (the official ``F.unfold`` + ``min`` with 1e10 for the
    empty entries, then 0 for an empty patch)."""
    b, h, w = gt_depths.shape
    if h % downsample or w % downsample:
        raise ValueError(f"gt_depths: H and W must be multiples of downsample={downsample}, got (H, W) = ({h}, {w})")
    p = gt_depths.astype(jnp.float32).reshape(b, h // downsample, downsample, w // downsample, downsample)
    m = jnp.min(jnp.where(p != 0.0, p, 1e10), axis=(2, 4))
    return jnp.where(m == 1e10, 0.0, m)


def gaussian_depth_target(
    gt_depths: jax.Array,
    *,
    downsample: int = 8,
    dbound=(2.0, 58.0, 0.5),
    std: float = KLD_DEPTH_STD,
    fidelity: Fidelity = "official",
) -> tuple[jax.Array, jax.Array]:
    """The Gaussian depth target of the KLD depth loss: ``(target (B, h, w, D), min_depth (B, h, w))``.

    torch counterpart: ``generate_guassian_depth_target(depth, stride, cam_depth_range, constant_std=0.5)``
    (``mmdet3d_plugin/utils/gaussian.py``; the released config always passes ``constant_std``, so the branch that
    estimates the std from the patch is not ported). Per ``downsample x downsample`` patch, ``min_depth`` is the
    nearest LiDAR depth (0: none) and ``target[k] = cdf(e[k + 1]) - cdf(e[k])`` over the edges
    ``e = arange(start - step / 2, stop, step)`` (metres) of a Normal distribution:

    * ``"official"``: ``Normal(min_depth / step, std / step)`` evaluated at the edges in metres (as released: the
      mean and std are in bin units, the edges are not; with the released 0.5 m bins the target peaks near
      ``2 * min_depth`` and holds little mass for ``min_depth`` beyond ~29 m);
    * ``"paper"``: ``Normal(min_depth, std)`` at the same edges, the target peaks at ``min_depth``.

    Args:
      gt_depths: ``(B, H, W)`` float LiDAR depth in metres at the input resolution, 0 = none (official ``(B, N, H,
        W)`` with ``N = 1``).
      downsample: feature stride (8); ``H``, ``W`` multiples of it.
      dbound: ``(start, stop, step)`` of the ``D`` depth bins.
      std: ``constant_std`` in metres (0.5).
      fidelity: ``"official"`` or ``"paper"`` (above).

    Returns float32 arrays without gradient (a target).
    """
    _check_depth_map(gt_depths, "gt_depths")
    check_choice("fidelity", fidelity, FIDELITIES)
    start, stop, step = (float(v) for v in dbound)
    num_bins = int(math.ceil((stop - start) / step))
    edges = _depth_edges(dbound, num_bins)
    min_depth = jax.lax.stop_gradient(_patch_min_depth(gt_depths, downsample))
    loc, scale = (min_depth / step, std / step) if fidelity == "official" else (min_depth, std)
    # torch Normal.cdf: 0.5 * (1 + erf((value - loc) * scale.reciprocal() / sqrt(2)))
    cdf = 0.5 * (1.0 + jax.lax.erf((edges - loc[..., None]) * (1.0 / scale) / math.sqrt(2.0)))
    target = cdf[..., 1:] - cdf[..., :-1]
    return jax.lax.stop_gradient(target), min_depth


def depth_kld_loss(
    depth_probs: jax.Array,
    gt_depths: jax.Array,
    *,
    downsample: int = 8,
    dbound: tuple[float, float, float] = (2.0, 58.0, 0.5),
    fidelity: Fidelity = "official",
) -> jax.Array:
    """The depth net's KLD depth loss (``loss_depth_type='kld'``), unweighted.

    torch counterpart: ``GeometryDepth_Net.get_klv_depth_loss(depth_labels, depth_preds)``
    (``mmdet3d_plugin/models/img2bev/GeometryDepth_Net.py``, under ``@force_fp32``): the Gaussian target of
    :func:`gaussian_depth_target` (``constant_std=0.5``), the feature pixels whose nearest LiDAR depth lies in
    ``[start, stop - step]`` (``fg_mask``) and ``F.kl_div(log(depth_probs + 1e-4), target, reduction='batchmean')``
    over them: ``sum_fg sum_k t_k (log t_k - log(p_k + 1e-4)) / n_fg`` (``xlogy``: a zero target contributes 0).

    Args:
      depth_probs: ``(B, h, w, D)`` float depth distribution (the depth net's softmax ``depth``; official ``(B, D,
        h, w)``), upcast to float32.
      gt_depths: ``(B, h * downsample, w * downsample)`` float LiDAR depth in metres, 0 = none.
      downsample, dbound, fidelity: as :func:`gaussian_depth_target` (static arguments of the jitted core).

    Returns:
      Scalar float32. Without any foreground pixel torch returns NaN (0 / 0); this returns 0 with a zero
      gradient. A bin whose target rounds below 0 (two float32 CDFs in the wrong order; torch: NaN) counts 0.
    """
    dbound = tuple(float(v) for v in dbound)  # hashable, for the static argument
    return _depth_kld_loss(depth_probs, gt_depths, downsample=int(downsample), dbound=dbound, fidelity=fidelity)


@functools.partial(jax.jit, static_argnames=("downsample", "dbound", "fidelity"))
def _depth_kld_loss(depth_probs, gt_depths, *, downsample, dbound, fidelity):
    _check_depth_map(depth_probs, "depth_probs", 4)
    _check_depth_map(gt_depths, "gt_depths")
    b, h, w, d = depth_probs.shape
    if tuple(gt_depths.shape) != (b, h * downsample, w * downsample):
        raise ValueError(
            f"gt_depths: expected shape {(b, h * downsample, w * downsample)} (depth_probs {tuple(depth_probs.shape)} "
            f"x downsample {downsample}), got {tuple(gt_depths.shape)}"
        )
    target, min_depth = gaussian_depth_target(gt_depths, downsample=downsample, dbound=dbound, fidelity=fidelity)
    if target.shape[-1] != d:
        raise ValueError(f"depth_probs: expected {target.shape[-1]} depth bins for dbound {dbound}, got {d}")
    start, stop, step = (float(v) for v in dbound)
    fg = (min_depth >= start) & (min_depth <= stop - step)
    t = jnp.maximum(target, 0.0)
    logp = jnp.log(depth_probs.astype(jnp.float32) + KLD_LOG_EPS)
    pointwise = jax.scipy.special.xlogy(t, t) - t * logp
    total = jnp.sum(jnp.where(fg[..., None], pointwise, 0.0))
    return _safe_div(total, jnp.sum(fg).astype(jnp.float32))


@functools.partial(jax.jit, static_argnames=("ignore_index",))
def masked_segmentation_loss(
    seg_logits: jax.Array, target: jax.Array, depth: jax.Array, ignore_index: int = IGNORE_INDEX
) -> jax.Array:
    """The 2-D segmentation head's loss on the pixels with LiDAR depth, unweighted.

    torch counterpart: ``plugin_segmentation_head.loss(pred, target, depth)``
    (``mmdet3d_plugin/models/dense_heads/plugin_segmentation_head.py``): for every sample, ``nn.CrossEntropyLoss(
    weight=None, ignore_index=255, reduction='mean')`` over the pixels with ``depth > 0`` (the LiDAR-projected
    pixels), then the sum over samples divided by ``B``: ``mean_b [sum_{p: depth > 0, y != 255} -log softmax(z_p)[y_p]
    / #{p: depth > 0, y != 255}]``. No class weights.

    Args:
      seg_logits: ``(B, H, W, C)`` float logits at the input resolution (official ``(B, C, H, W)``), upcast to
        float32.
      target: ``(B, H, W)`` integer projected labels in ``[0, C)`` or ``ignore_index`` (official ``gt_semantics[:,
        0]``).
      depth: ``(B, H, W)`` float LiDAR depth (official ``gt_depths[:, 0]``); only ``depth > 0`` counts.
      ignore_index: label value that is skipped (255).

    Returns:
      Scalar float32. A sample without any counted pixel contributes 0 (torch: NaN, 0 / 0) and still counts in
      the division by ``B``.
    """
    if seg_logits.ndim != 4 or not jnp.issubdtype(seg_logits.dtype, jnp.floating):
        raise ValueError(
            f"seg_logits: expected a float array (B, H, W, C), got shape {tuple(seg_logits.shape)} dtype "
            f"{seg_logits.dtype}"
        )
    if tuple(target.shape) != tuple(seg_logits.shape[:-1]) or not jnp.issubdtype(target.dtype, jnp.integer):
        raise ValueError(
            f"target: expected integer labels of shape {tuple(seg_logits.shape[:-1])}, got shape {tuple(target.shape)} "
            f"dtype {target.dtype}"
        )
    if tuple(depth.shape) != tuple(target.shape):
        raise ValueError(f"depth: expected shape {tuple(target.shape)} (as target), got {tuple(depth.shape)}")
    c = seg_logits.shape[-1]
    logp = jax.nn.log_softmax(seg_logits.astype(jnp.float32), axis=-1)
    valid = (depth > 0) & (target != ignore_index)
    safe_t = jnp.where(valid, target, 0).astype(jnp.int32)
    onehot = safe_t[..., None] == jnp.arange(c, dtype=jnp.int32)
    nll = -jnp.sum(jnp.where(onehot, logp, 0.0), axis=-1)
    per_sample = _safe_div(
        jnp.sum(jnp.where(valid, nll, 0.0), axis=(1, 2)), jnp.sum(valid, axis=(1, 2)).astype(jnp.float32)
    )
    return jnp.mean(per_sample)


DEPTH_PRETRAIN_TERMS = ("loss_depth", "loss_voxel_ce")
"""The released loss-dict keys of ``CGFormerSegDepth.forward_train``."""


def depth_pretrain_loss(
    outputs: Mapping[str, jax.Array],
    gt_depths: jax.Array,
    gt_semantics: jax.Array,
    *,
    downsample: int = 8,
    dbound: tuple[float, float, float] = (2.0, 58.0, 0.5),
    depth_weight: float = 1.0,
    seg_weight: float = 1.0,
    depth_target: Fidelity = "official",
    ignore_index: int = IGNORE_INDEX,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The depth-pretraining loss: ``(total, {"loss_depth", "loss_voxel_ce"})`` (weighted terms; total = sum).

    torch counterpart: ``CGFormerSegDepth.forward_train`` (``loss_depth = depth_net.get_depth_loss(gt_depths,
    depth)`` with ``loss_depth_weight``; ``plugin_head.loss(segmentation, gt_semantics[:, 0:1], gt_depths[:, 0:1])``),
    summed by the Lightning module (spec §7).

    Args:
      outputs: ``depth (B, h, w, D)`` (the aggregated depth distribution) and ``seg_logits (B, H, W, C)``.
      gt_depths: ``(B, H, W)`` float LiDAR depth (metres, 0 = none) at the input resolution.
      gt_semantics: ``(B, H, W)`` integer projected labels (255 = none).
      downsample, dbound, depth_target: of :func:`depth_kld_loss`; depth_weight, seg_weight: the term weights.
    """
    missing = [k for k in ("depth", "seg_logits") if k not in outputs]
    if missing:
        raise ValueError(f"outputs: missing {missing} (CGFormerSegDepth outputs), got keys {sorted(outputs)}")
    kld = depth_kld_loss(outputs["depth"], gt_depths, downsample=downsample, dbound=dbound, fidelity=depth_target)
    ce = masked_segmentation_loss(outputs["seg_logits"], gt_semantics, gt_depths, ignore_index=ignore_index)
    terms = {"loss_depth": depth_weight * kld, "loss_voxel_ce": seg_weight * ce}
    return terms["loss_depth"] + terms["loss_voxel_ce"], terms
