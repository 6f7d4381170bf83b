"""VoxNT: voxel class labels -> instance-level offset targets, instance scales and GT refinement.

VoxDet (NeurIPS 2025) §3.3 "Regression Loss" and its appendix (VoxNT Trick); released behaviour in
``shared/spec/official_voxdet.md`` §6 (``compute_all_direction_distances`` and the ``use_gt_refine`` block).

Layout is channel-last: labels ``(B, X, Y, Z)`` integers with ``255 = ignore``; run lengths and offsets
``(B, X, Y, Z, 6)`` ordered ``(x+, x-, y+, y-, z+, z-)``; scales ``(B, X, Y, Z, 3)`` ordered ``(x, y, z)``.

Conventions (official, "run lengths"): ``R+[i]`` counts the consecutive voxels with ``i``'s label from ``i``
(counted, so ``>= 1``) to the end of its run along ``+axis``; ``R-`` likewise towards ``-axis``. Every label
value, 0 and 255 included, is a class; the volume border ends a run. At 0-based position ``p`` of a run of
length ``n``: ``R+ = n - p``, ``R- = p + 1``, official scale ``R+ + R- = n + 1``. The paper's distance to the
boundary is ``d = R - 1`` (:func:`boundary_distance`).

:func:`run_lengths` is a segmented ``jax.lax.associative_scan`` per axis (default: running max of run-start
positions in uint8, ``method="start_max"``; ``"count_monoid"``: the packed count monoid), tuned for XLA:CPU;
the variants, layouts and measurements are in ``docs/performance.md`` ("VoxNT") and ``experiments/bench_voxnt.py``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = [
    "CAR_FILTER",
    "ScaleFilter",
    "boundary_distance",
    "instance_run_lengths",
    "instance_scales",
    "official_offsets",
    "refine_labels",
    "refine_labels_official",
    "run_lengths",
    "scale_outlier_masks",
]

IGNORE = 255
"""Label value set by :func:`refine_labels` (the ignore index of every loss and metric)."""

CHANNELS = ("x+", "x-", "y+", "y-", "z+", "z-")
NUM_CHANNELS = len(CHANNELS)
"""Channel order of run lengths / offsets (the official ``[B, 6, X, Y, Z]`` order, channel-last here)."""


# ---------------------------------------------------------------------------------------------------------------
# validation


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _check_labels(labels, name: str = "labels"):
    """Rank/dtype checks always; value range checks only for concrete (non-traced) inputs."""
    if not (hasattr(labels, "shape") and hasattr(labels, "dtype")):
        labels = np.asarray(labels)
    shape = tuple(labels.shape)
    if len(shape) != 4:
        raise ValueError(f"{name}: expected a 4-D integer label array (B, X, Y, Z), got shape {shape}")
    dtype = np.dtype(labels.dtype)
    if dtype == np.bool_ or not np.issubdtype(dtype, np.integer):
        raise ValueError(
            f"{name}: expected integer labels (uint8, int32 or int64) of shape (B, X, Y, Z), got dtype {dtype}"
        )
    if min(shape) == 0:
        raise ValueError(f"{name}: expected non-empty axes (B, X, Y, Z), got shape {shape}")
    if dtype != np.uint8 and not _is_traced(labels):
        if isinstance(labels, np.ndarray):
            lo, hi = int(labels.min()), int(labels.max())
        else:
            lo, hi = (int(v) for v in jax.device_get((jnp.min(labels), jnp.max(labels))))
        if lo < 0 or hi > 255:
            raise ValueError(
                f"{name}: expected label values in [0, 255] (255 = ignore), got min {lo} max {hi} (dtype {dtype})"
            )
    return labels


def _check_run_lengths(rl, name: str = "run_lengths"):
    shape = tuple(rl.shape)
    if len(shape) != 5 or shape[-1] != 6:
        raise ValueError(
            f"{name}: expected shape (B, X, Y, Z, 6) ordered (x+, x-, y+, y-, z+, z-), got {shape} "
            "(torch's (B, 6, X, Y, Z) must be transposed to channel-last first)"
        )
    dtype = np.dtype(rl.dtype)
    if dtype == np.bool_ or not np.issubdtype(dtype, np.integer):
        raise ValueError(f"{name}: expected integer run lengths (from run_lengths), got dtype {dtype}")


# ---------------------------------------------------------------------------------------------------------------
# the segmented-count scan


def _packed_dtype(max_count: int):
    """Narrowest integer dtype holding ``flag * F + count`` for counts ``<= max_count``, and its flag ``F``."""
    if max_count < 0x80:
        return jnp.uint8, 0x80
    if max_count < 0x4000:
        return jnp.int16, 0x4000
    if max_count < 1 << 30:
        return jnp.int32, 1 << 30
    raise ValueError(f"run_lengths: axis of length {max_count} is too long (< 2**30 supported)")


def _segmented_count_combine(flag):
    """The segmented-count monoid on packed elements ``f * flag + c`` (``a`` precedes ``b`` in scan order).

    ``(c_a, f_a) . (c_b, f_b) = (c_b, 1) if f_b else (c_a + c_b, f_a)``. Associative with identity ``0``;
    ``a + b`` keeps ``a``'s flag bit because counts never reach ``flag`` (see :func:`_packed_dtype`).
    """

    def combine(a, b):
        return jnp.where(b >= flag, b, a + b)

    return combine


def _both_directions(start: jax.Array, end: jax.Array, axis: int) -> tuple[jax.Array, jax.Array]:
    """Run lengths ``(R+, R-)`` along ``axis`` from bool "voxel starts a run" / "voxel ends a run" flags.

    One associative scan over ``concat([start, reverse(end)], axis)``: the first element of the reversed half is
    the end flag of the last voxel, always set (the border ends a run), so the two halves cannot mix.
    Returns ``R+`` and ``R-`` in the packed dtype, flag bit cleared.
    """
    n = start.shape[axis]
    dtype, flag = _packed_dtype(n)
    one, started = jnp.asarray(1, dtype), jnp.asarray(flag + 1, dtype)
    elems = jnp.concatenate([jnp.where(start, started, one), lax.rev(jnp.where(end, started, one), (axis,))], axis=axis)
    scanned = lax.associative_scan(_segmented_count_combine(jnp.asarray(flag, dtype)), elems, axis=axis)
    counts = scanned & jnp.asarray(flag - 1, dtype)
    minus = lax.slice_in_dim(counts, 0, n, axis=axis)
    plus = lax.rev(lax.slice_in_dim(counts, n, 2 * n, axis=axis), (axis,))
    return plus, minus


def _start_end_flags(labels: jax.Array, axis: int, instances: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Bool "voxel starts a run" / "voxel ends a run" along ``axis``: where the label (or, with ``instances``, the
    label or the instance id) differs from the neighbour's, and at the border."""
    n = labels.shape[axis]

    def changes(a):
        return lax.slice_in_dim(a, 1, n, axis=axis) != lax.slice_in_dim(a, 0, n - 1, axis=axis)

    change = changes(labels) if instances is None else changes(labels) | changes(instances)
    border = jnp.ones(labels.shape[:axis] + (1,) + labels.shape[axis + 1 :], bool)
    return jnp.concatenate([border, change], axis=axis), jnp.concatenate([change, border], axis=axis)


def _index_dtype(n: int):
    """Narrowest unsigned/signed integer dtype holding positions ``0 .. n - 1``."""
    if n <= 0x100:
        return jnp.uint8
    if n <= 0x8000:
        return jnp.int16
    return jnp.int32


def _both_directions_start_max(start: jax.Array, end: jax.Array, axis: int) -> tuple[jax.Array, jax.Array]:
    """``(R+ - 1, R- - 1)`` along ``axis`` as running maxima of segment-boundary positions.

    The segmented count has a closed form: ``R-[i] - 1 = i - max{j <= i : start[j]}`` and ``R+[i] - 1 =
    max{j >= i : end[j]}`` mirrored, i.e. ``(n-1-i) - max{r <= n-1-i : end[n-1-r]}`` on the reversed axis. Both
    maxima are one ``associative_scan(jnp.maximum)`` each over positions ``0 .. n-1`` in the narrowest dtype
    (uint8 up to 256 voxels), so the scans move 2-4x fewer bytes than the packed count monoid and the combine
    is a single max. Returned in that dtype (``R - 1`` fits it; ``+ 1`` happens after widening).
    """
    n = start.shape[axis]
    dtype = _index_dtype(n)
    shape = [1] * start.ndim
    shape[axis] = n
    pos = lax.broadcasted_iota(dtype, tuple(shape), axis)
    rpos = jnp.asarray(n - 1, dtype) - pos
    zero = jnp.zeros((), dtype)
    last_start = lax.associative_scan(jnp.maximum, jnp.where(start, pos, zero), axis=axis)
    last_end_rev = lax.associative_scan(jnp.maximum, lax.rev(jnp.where(end, rpos, zero), (axis,)), axis=axis)
    minus = pos - last_start
    plus = rpos - lax.rev(last_end_rev, (axis,))
    return plus, minus


def _both_directions_count(start: jax.Array, end: jax.Array, axis: int) -> tuple[jax.Array, jax.Array]:
    """``(R+ - 1, R- - 1)`` with the packed segmented-count monoid (:func:`_both_directions`)."""
    plus, minus = _both_directions(start, end, axis)
    one = jnp.asarray(1, plus.dtype)
    return plus - one, minus - one


_METHODS = {"start_max": _both_directions_start_max, "count_monoid": _both_directions_count}

# scan layout per spatial axis: (permutation of (B, X, Y, Z) to scan in, scan axis in that layout). Every layout
# but "native" then scans the 3-D view (outer, L, inner) of that layout. "transposed" (the default) gives every
# scan a long contiguous inner extent: x on (B, X, Y*Z), y on the labels transposed to (B, Y, X*Z), z on the
# labels transposed to (B*X, Z, Y). "y_in_place" scans y on (B*X, Y, Z) instead (the default until it measured
# slower: 32-voxel rows); "native" scans every axis in place (z along the minor axis). Both kept for the benchmark.
_LAYOUTS = {
    "transposed": {1: ((0, 1, 2, 3), 1), 2: ((0, 2, 1, 3), 1), 3: ((0, 1, 3, 2), 2)},
    "y_in_place": {1: ((0, 1, 2, 3), 1), 2: ((0, 1, 2, 3), 2), 3: ((0, 1, 3, 2), 2)},
    "native": {1: ((0, 1, 2, 3), 1), 2: ((0, 1, 2, 3), 2), 3: ((0, 1, 2, 3), 3)},
}
DEFAULT_LAYOUT, DEFAULT_METHOD = "transposed", "start_max"


def _scan_axes(
    labels: jax.Array, layout: str = DEFAULT_LAYOUT, method: str = DEFAULT_METHOD, instances: jax.Array | None = None
) -> tuple:
    """Stage 1 of :func:`run_lengths`: the six ``R - 1`` fields ``(x+, x-, y+, y-, z+, z-)``, each ``(B, X, Y, Z)``
    in the narrow dtype of its scan (uint8 for axes up to 256 voxels), in the labels' own layout.

    ``layout`` picks where each axis is scanned (:data:`_LAYOUTS`), ``method`` the scan (``"start_max"``: running
    maxima of segment-boundary positions, the default; ``"count_monoid"``: the packed segmented-count monoid).
    With ``instances`` (same shape as ``labels``) a run also ends where the instance id changes
    (:func:`instance_run_lengths`).
    """
    chex.assert_rank(labels, 4)
    both_directions = _METHODS[method]
    outs = []
    for axis in (1, 2, 3):
        perm, scan_axis = _LAYOUTS[layout][axis]
        # transpose the uint8 labels (once), not the two bool flag arrays (measured 2-3x cheaper)
        lab = labels if perm == (0, 1, 2, 3) else jnp.transpose(labels, perm)
        inst = None if instances is None or perm == (0, 1, 2, 3) else jnp.transpose(instances, perm)
        start, end = _start_end_flags(lab, scan_axis, instances if inst is None else inst)
        shape = start.shape
        if layout != "native":
            # scan a 3-D view (outer, L, inner): XLA:CPU emits much tighter loops than for the 4-D array whose
            # minor dim is short (measured ~2x on the u8/int16 scans at 256x256x32)
            view = (int(np.prod(shape[:scan_axis])), shape[scan_axis], int(np.prod(shape[scan_axis + 1 :])))
            start, end, scan_axis = start.reshape(view), end.reshape(view), 1
        plus, minus = both_directions(start, end, scan_axis)
        plus, minus = plus.reshape(shape), minus.reshape(shape)
        if perm != (0, 1, 2, 3):
            inv = tuple(int(i) for i in np.argsort(perm))
            plus, minus = jnp.transpose(plus, inv), jnp.transpose(minus, inv)
        outs += [plus, minus]
    return tuple(outs)


def _channel_last(parts: Sequence[jax.Array]) -> jax.Array:
    """Stage 2 of :func:`run_lengths`: six narrow ``R - 1`` fields -> ``(B, X, Y, Z, 6)`` int32 run lengths.

    The six are stacked channel-first and turned channel-last by ONE 2-D transpose fused with the widening to
    int32 and the ``+ 1`` (a minor-axis ``stack`` of six int32 operands is ~3x slower on XLA:CPU,
    ``docs/performance.md``).
    """
    dtype = jnp.result_type(*parts)
    shape = parts[0].shape
    narrow = jnp.stack([p.astype(dtype) for p in parts], axis=0).reshape(NUM_CHANNELS, -1)
    out = (narrow.T.astype(jnp.int32) + 1).reshape(shape + (NUM_CHANNELS,))
    chex.assert_shape(out, shape + (6,))
    return out


def _run_lengths_impl(labels: jax.Array, layout: str = DEFAULT_LAYOUT, method: str = DEFAULT_METHOD) -> jax.Array:
    """Traceable core of :func:`run_lengths` (no validation): both stages as one function."""
    return _channel_last(_scan_axes(labels, layout, method))


def _run_lengths_pair_monoid(labels: jax.Array) -> jax.Array:
    """Unpacked reference variant: the same monoid on ``(int32 count, bool flag)`` pairs, one scan per direction,
    every axis scanned in place. Slower; kept for tests and ``experiments/bench_voxnt.py``."""
    chex.assert_rank(labels, 4)

    def combine(a, b):
        (ca, fa), (cb, fb) = a, b
        return jnp.where(fb, cb, ca + cb), fa | fb

    ones = jnp.ones(labels.shape, jnp.int32)
    outs = []
    for axis in (1, 2, 3):
        start, end = _start_end_flags(labels, axis)
        plus, _ = lax.associative_scan(combine, (ones, end), axis=axis, reverse=True)
        minus, _ = lax.associative_scan(combine, (ones, start), axis=axis)
        outs += [plus, minus]
    return jnp.stack(outs, axis=-1)


_run_lengths_jit = jax.jit(_run_lengths_impl, static_argnames=("layout", "method"))
"""Both stages in one XLA program: what :func:`run_lengths` becomes inside an enclosing ``jit``."""
_scan_axes_jit = jax.jit(_scan_axes, static_argnames=("layout", "method"))
_channel_last_jit = jax.jit(_channel_last)


def _run_lengths_two_programs(labels: jax.Array, layout: str = DEFAULT_LAYOUT, method: str = DEFAULT_METHOD):
    """:func:`run_lengths` as two XLA programs: the scans, then the channel-last output (faster eagerly on
    XLA:CPU than one fused program, ``docs/performance.md``). Inside an enclosing ``jit`` both are inlined."""
    return _channel_last_jit(_scan_axes_jit(labels, layout=layout, method=method))


def run_lengths(labels) -> jax.Array:
    """VoxNT run lengths of a label volume, in all six directions.

    Args:
      labels: ``(B, X, Y, Z)`` integer labels (uint8, int32 or int64; NumPy or JAX), values in ``[0, 255]``,
        ``255 = ignore``. Any spatial shape, including length-1 axes.

    Returns:
      ``(B, X, Y, Z, 6)`` int32, channels ``(x+, x-, y+, y-, z+, z-)``: the number of consecutive voxels with
      the voxel's own label from the voxel (counted, so ``>= 1``) to the end of its run in that direction. Every
      label value, 0 and 255 included, is a class; the volume border ends a run.

    Raises:
      ValueError: wrong rank, empty axes, non-integer (float, bool) dtype; for concrete (non-traced) inputs also
        values ``< 0`` or ``> 255``. Under ``jit``/``vmap`` the value check is skipped (values cannot be read
        while tracing); out-of-range values are then still handled exactly (each value is its own class), they
        are just not rejected.

    Official counterpart: ``compute_all_direction_distances(label)`` -> int32 ``(B, 6, X, Y, Z)`` (a sequential
    loop of ``L - 1`` sliced steps per direction, flips for ``-``); here ``jax.lax.associative_scan`` over the
    segmented scan that restarts at run starts (module docstring), jit- and vmap-safe. Called eagerly it runs
    as two XLA programs (scans, then the channel-last output: ~2x faster on CPU than one fused program).
    """
    labels = _check_labels(labels)
    if isinstance(labels, np.ndarray):
        labels = labels.astype(np.uint8)  # values checked: exact, and 4x less to transfer than int32/int64
    return _run_lengths_two_programs(labels)


_run_lengths_fn = run_lengths  # for functions whose ``run_lengths`` argument shadows the name


@jax.jit
def _instance_run_lengths_jit(labels: jax.Array, instances: jax.Array) -> jax.Array:
    return _channel_last(_scan_axes(labels, instances=instances))


def instance_run_lengths(labels, instances) -> jax.Array:
    """Instance-aware VoxNT run lengths: a run ends where the label **or** the instance id changes.

    The released targets (:func:`run_lengths`) end a run only where the class changes, so two same-class objects
    that touch (parked cars in a row) share one run and their regression targets span both. Where instance ids
    are known this variant separates them. Instance id 0 ("no instance": stuff, unannotated voxels) is an id like
    any other, so on a volume whose ids are all 0 -- or constant along every class run -- the result equals
    :func:`run_lengths` exactly; a class run that holds voxels with and without an id is split where the id
    changes.

    Args:
      labels: ``(B, X, Y, Z)`` integer labels, as :func:`run_lengths` (values in ``[0, 255]``, 255 = ignore).
      instances: ``(B, X, Y, Z)`` integer instance ids (int32 from the pipeline's ``"instances"``; any integer
        dtype), 0 = none.

    Returns:
      ``(B, X, Y, Z, 6)`` int32, channels ``(x+, x-, y+, y-, z+, z-)``, the conventions of :func:`run_lengths`
      (the voxel itself counted, the border ends a run). Jit- and vmap-safe (one XLA program; value checks on
      concrete inputs only, as :func:`run_lengths`).

    No official counterpart (issue 21, beyond the paper): ``compute_all_direction_distances`` with the
    comparison ``label[i] == label[i+1]`` replaced by ``(label, instance)[i] == (label, instance)[i+1]``.
    """
    labels = _check_labels(labels)
    if not (hasattr(instances, "shape") and hasattr(instances, "dtype")):
        instances = np.asarray(instances)
    dtype = np.dtype(instances.dtype)
    if dtype == np.bool_ or not np.issubdtype(dtype, np.integer):
        raise ValueError(f"instances: expected integer instance ids (int32) of shape (B, X, Y, Z), got dtype {dtype}")
    if tuple(instances.shape) != tuple(labels.shape):
        raise ValueError(f"instances: expected the labels' shape {tuple(labels.shape)}, got {tuple(instances.shape)}")
    if isinstance(labels, np.ndarray):
        labels = labels.astype(np.uint8)
    return _instance_run_lengths_jit(jnp.asarray(labels), jnp.asarray(instances))


# ---------------------------------------------------------------------------------------------------------------
# fields derived from run lengths


def official_offsets(run_lengths, grid_shape: Sequence[int] | None = None) -> jax.Array:
    """Official regression targets: run lengths divided by ``(X, X, Y, Y, Z, Z)`` of the label volume.

    Args:
      run_lengths: ``(B, X, Y, Z, 6)`` integer, from :func:`run_lengths`.
      grid_shape: ``(X, Y, Z)`` to normalise by; default the spatial shape of ``run_lengths`` (the full
        resolution label grid, as the released code takes it from the target shape).

    Returns:
      ``(B, X, Y, Z, 6)`` float32 ``R / (X, X, Y, Y, Z, Z)`` (e.g. ``n/256`` for x and y, ``n/32`` for z).

    Official counterpart: ``VoxDetHead.reg_loss`` step 2 (``official_voxdet.md`` §5): ``gt_offset[:, 0:2] / X``,
    ``[:, 2:4] / Y``, ``[:, 4:6] / Z`` (float32 true division). Bit-identical to torch: the quotients come
    from a correctly rounded lookup table because XLA:CPU's own float32 division can be 1 ulp off.
    """
    _check_run_lengths(run_lengths)
    if grid_shape is None:
        grid_shape = tuple(run_lengths.shape[1:4])
    grid_shape = tuple(int(s) for s in grid_shape)
    if len(grid_shape) != 3 or min(grid_shape) <= 0:
        raise ValueError(f"grid_shape: expected three positive sizes (X, Y, Z), got {grid_shape}")
    return _official_offsets_jit(jnp.asarray(run_lengths), grid_shape)


@partial(jax.jit, static_argnums=1)
def _official_offsets_jit(rl, grid_shape):
    denoms = np.repeat(np.asarray(grid_shape, np.float32), 2)
    out = []
    for c in range(6):
        # XLA:CPU float32 division is not correctly rounded (1 ulp off for e.g. n/6); torch's is. Valid run lengths
        # are integers in [0, axis length], so look the correctly rounded quotients up in a NumPy-built table and
        # only fall back to division for out-of-range values.
        size = int(rl.shape[1 + c // 2])
        table = jnp.asarray(np.arange(size + 1, dtype=np.float32) / denoms[c])
        r = rl[..., c]
        exact = jnp.take(table, jnp.clip(r, 0, size).astype(jnp.int32))
        out.append(jnp.where((r >= 0) & (r <= size), exact, r.astype(jnp.float32) / denoms[c]))
    return jnp.stack(out, axis=-1)


def boundary_distance(run_lengths) -> jax.Array:
    """The paper's distance to the instance boundary, in voxels: ``d = R - 1``.

    The paper (appendix, VoxNT) walks from the voxel with an accumulator starting at **zero** and stops when the
    next voxel's class differs, so a voxel on its run's boundary has distance 0. The released code counts the
    voxel itself (:func:`run_lengths`, minimum 1); this is that count minus one.

    Args:
      run_lengths: ``(B, X, Y, Z, 6)`` integer from :func:`run_lengths`.

    Returns:
      ``(B, X, Y, Z, 6)`` int32, ``>= 0``, channels ``(x+, x-, y+, y-, z+, z-)``. No official counterpart (the
      released code uses the run lengths themselves; the ``paper`` fidelity uses this).
    """
    _check_run_lengths(run_lengths)
    return jnp.asarray(run_lengths).astype(jnp.int32) - 1


def instance_scales(run_lengths) -> jax.Array:
    """Per-axis instance scale ``l = d+ + d-`` in the official convention: ``R+ + R-`` = run length ``n`` + 1.

    With the paper's zero-based boundary distances ``l`` would be ``n - 1``; the released code sums its run
    lengths, which count the voxel twice, so ``l = n + 1`` (a lone voxel has scale 2). The GT-refinement
    thresholds (:class:`ScaleFilter`, :data:`CAR_FILTER`) are defined on this value.

    Args:
      run_lengths: ``(B, X, Y, Z, 6)`` integer from :func:`run_lengths`.

    Returns:
      ``(B, X, Y, Z, 3)`` int32, ``(l_x, l_y, l_z)``. Official counterpart: ``len_x = gt_offset[:, 0] +
      gt_offset[:, 1]`` (and y, z) in the ``use_gt_refine`` block of ``VoxDetLiDAR.forward_train``.
    """
    _check_run_lengths(run_lengths)
    rl = jnp.asarray(run_lengths).astype(jnp.int32)
    return rl[..., 0::2] + rl[..., 1::2]


# ---------------------------------------------------------------------------------------------------------------
# GT refinement


def _per_axis(value, name: str) -> tuple[int, int, int] | None:
    if value is None:
        return None
    arr = np.asarray(value)
    if arr.ndim == 0:
        arr = np.repeat(arr, 3)
    if arr.shape != (3,) or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: expected one number or three (x, y, z), got {value!r}")
    return tuple(float(v) if not float(v).is_integer() else int(v) for v in arr)


def scale_outlier_masks(
    labels,
    run_lengths=None,
    *,
    k_min: float | Sequence[float] | None = None,
    k_max: float | Sequence[float] | None = None,
    classes: Sequence[int] | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Masks of voxels whose instance scale is abnormally small or large (paper appendix, GT refinement).

    Args:
      labels: ``(B, X, Y, Z)`` integer labels (the UNrefined ones the run lengths come from).
      run_lengths: ``(B, X, Y, Z, 6)`` from :func:`run_lengths` of ``labels``; computed if omitted.
      k_min: one threshold or ``(x, y, z)``: ``small`` = scale ``< k_min`` on **all** axes. ``None``: no small
        mask (all False).
      k_max: one threshold or ``(x, y, z)``: ``large`` = scale ``> k_max`` on **any** axis (strict ``>`` as
        released; the paper writes ``>=``). ``None``: no large mask.
      classes: restrict both masks to voxels whose label is in this set (e.g. ``(1,)`` = car); ``None`` = all
        labels, 0 and 255 included.

    Scales are :func:`instance_scales` (``R+ + R-`` = run length + 1, official convention).

    Returns:
      ``(small, large)``, each ``(B, X, Y, Z)`` bool.

    Official counterpart: the ``use_gt_refine`` block of ``VoxDetLiDAR.forward_train`` (only the car max filter,
    ``car_scale_filter_max=[30, 30, 30]``, is active in the shipped configs; its unused ``*_min`` branches are
    buggy, see ``official_voxdet.md`` §6.2, and are not reproduced).
    """
    if k_min is None and k_max is None:
        raise ValueError("scale_outlier_masks: give k_min and/or k_max (both are None)")
    labels = _check_labels(labels)
    labels = jnp.asarray(labels)
    if run_lengths is None:
        run_lengths = _run_lengths_fn(labels)
    _check_run_lengths(run_lengths)
    if tuple(run_lengths.shape) != tuple(labels.shape) + (6,):
        raise ValueError(
            f"run_lengths: expected shape {tuple(labels.shape) + (6,)} to match labels, got {tuple(run_lengths.shape)}"
        )
    kmin, kmax = _per_axis(k_min, "k_min"), _per_axis(k_max, "k_max")
    cls = None
    if classes is not None:
        cls = tuple(int(c) for c in np.atleast_1d(np.asarray(classes)))
        if not cls:
            raise ValueError("classes: expected at least one class id (or None for all labels)")
    return _outlier_masks_jit(labels, jnp.asarray(run_lengths), kmin, kmax, cls)


@partial(jax.jit, static_argnums=(2, 3, 4))
def _outlier_masks_jit(labels, run_lengths, kmin, kmax, classes):
    rl = run_lengths.astype(jnp.int32)
    scales = rl[..., 0::2] + rl[..., 1::2]
    false = jnp.zeros(labels.shape, bool)
    small = jnp.all(scales < jnp.asarray(kmin), axis=-1) if kmin is not None else false
    large = jnp.any(scales > jnp.asarray(kmax), axis=-1) if kmax is not None else false
    if classes is not None:
        in_cls = jnp.isin(labels, jnp.asarray(classes, labels.dtype))
        small, large = small & in_cls, large & in_cls
    return small, large


def refine_labels(labels, mask) -> jax.Array:
    """Set the voxels selected by ``mask`` to 255 (ignore).

    Args:
      labels: ``(B, X, Y, Z)`` integer labels.
      mask: ``(B, X, Y, Z)`` bool (e.g. ``small | large`` from :func:`scale_outlier_masks`).

    Returns:
      ``(B, X, Y, Z)`` labels, same dtype, ``where(mask, 255, labels)``. Official counterpart: ``gt_occ[mask] =
      255`` in the ``use_gt_refine`` block.
    """
    labels = jnp.asarray(labels)
    mask = jnp.asarray(mask)
    if labels.ndim != 4 or not jnp.issubdtype(labels.dtype, jnp.integer):
        raise ValueError(f"labels: expected integer labels (B, X, Y, Z), got {labels.shape} {labels.dtype}")
    if mask.shape != labels.shape or mask.dtype != jnp.bool_:
        raise ValueError(f"mask: expected bool of shape {labels.shape}, got {mask.shape} {mask.dtype}")
    return _refine_jit(labels, mask)


@jax.jit
def _refine_jit(labels, mask):
    return jnp.where(mask, jnp.asarray(IGNORE, labels.dtype), labels)


@dataclasses.dataclass(frozen=True)
class ScaleFilter:
    """A GT-refinement rule: voxels of ``classes`` with scale ``< k_min`` on all axes or ``> k_max`` on any
    axis become 255. Thresholds are in the official scale convention (run length + 1), see
    :func:`scale_outlier_masks`."""

    classes: tuple[int, ...] | None = None
    k_min: float | tuple[float, float, float] | None = None
    k_max: float | tuple[float, float, float] | None = None

    def masks(self, labels, run_lengths=None) -> tuple[jax.Array, jax.Array]:
        """``(small, large)`` bool masks, :func:`scale_outlier_masks` with this filter's parameters."""
        return scale_outlier_masks(labels, run_lengths, k_min=self.k_min, k_max=self.k_max, classes=self.classes)

    def apply(self, labels, run_lengths=None) -> jax.Array:
        """Refined labels: flagged voxels set to 255 (same dtype as ``labels``)."""
        small, large = self.masks(labels, run_lengths)
        return refine_labels(labels, small | large)


CAR_FILTER = ScaleFilter(classes=(1,), k_max=30)
"""The released filter (``use_gt_refine=True, car_scale_filter_max=[30, 30, 30]``, both SemanticKITTI configs):
class 1 (car in SemanticKITTI learning ids, ``voxdet_jax.data.labels``) with scale ``> 30`` on any axis, i.e. a
run of 30 or more voxels (>= 6 m)."""


def refine_labels_official(labels, run_lengths=None) -> jax.Array:
    """The released GT refinement exactly: :data:`CAR_FILTER` applied to ``labels``.

    Args:
      labels: ``(B, X, Y, Z)`` integer labels (unrefined).
      run_lengths: optional ``(B, X, Y, Z, 6)`` from :func:`run_lengths` of the same labels.

    Returns:
      ``(B, X, Y, Z)`` refined labels (same dtype). Note the released loss still takes its regression targets
      from the UNrefined labels. Official counterpart: ``VoxDetLiDAR.forward_train`` ``use_gt_refine`` block
      (``fixtures/torch_official/voxnt.npz: out/b_refined_label``).
    """
    return CAR_FILTER.apply(labels, run_lengths)
