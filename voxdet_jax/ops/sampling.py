"""Torch-exact sampling and resizing, channel-last.

* :func:`grid_sample` -- ``torch.nn.functional.grid_sample`` for 2-D and 3-D inputs (bilinear/trilinear and
  nearest; zeros, border and reflection padding; both ``align_corners``), on ``(B, *spatial, C)`` arrays.
* :func:`resize` -- ``torch.nn.functional.interpolate`` (linear/bilinear/trilinear with ``align_corners=False``,
  and nearest), including torch's rule that a *given* ``scale_factor`` defines the coordinate map.
* :func:`gather_combine` -- the primitive under both: ``out[n] = sum_k w[n, k] * table[idx[n, k]]`` with a
  hand-written VJP (used by :mod:`voxdet_jax.ops.aggregation` too).

Both samplers are hand-written rather than taken from a library on purpose: ``jax.scipy.ndimage.map_coordinates``
is channel-first per call and has no torch padding/normalisation semantics, and ``jax.image.resize`` antialiases
when downsampling (it is not ``F.interpolate``). See ``shared/spec/official_voxdet.md`` §11.1-11.3.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np

from voxdet_jax.ops.schedule import after

__all__ = ["gather_combine", "grid_sample", "linear_taps", "resize", "source_coordinate"]

GRID_SAMPLE_MODES = ("bilinear", "nearest")
PADDING_MODES = ("zeros", "border", "reflection")
RESIZE_MODES = ("linear", "bilinear", "trilinear", "nearest")


# ---------------------------------------------------------------------------------------------------------------
# gather_combine: the weighted row gather with a scatter-based VJP
# ---------------------------------------------------------------------------------------------------------------


@jax.custom_vjp
def gather_combine(table: jax.Array, idx: jax.Array, w: jax.Array) -> jax.Array:
    """``out[n, :] = sum_k w[n, k] * table[idx[n, k], :]``.

    Args:
      table: ``(P, C)`` float rows (channel-last, so each tap fetches ``C`` contiguous values).
      idx: ``(N, K)`` int32 row indices, each in ``[0, P)`` (callers clip out-of-range taps and give them weight 0).
      w: ``(N, K)`` float weights (same dtype as ``table``).

    Returns:
      ``(N, C)``.

    Hand-written VJP (measured faster than autodiff on CPU): the table cotangent is one scatter-add per tap
    ``k`` of the ``(N, C)`` weighted cotangent rows (never an ``(N, K, C)`` temporary), and the weight cotangent is
    ``dot(g[n], table[idx[n, k]])`` (a fused gather-dot). ``idx`` gets no cotangent.
    """
    return _gather_combine_fwd_impl(table, idx, w)


def _gather_combine_fwd_impl(table, idx, w):
    out = None
    for k in range(idx.shape[1]):
        term = table.at[idx[:, k]].get(mode="promise_in_bounds") * w[:, k, None]
        out = term if out is None else out + term
    return out


def _gather_combine_fwd(table, idx, w):
    return _gather_combine_fwd_impl(table, idx, w), (table, idx, w)


def _gather_combine_bwd(res, g):
    # After g: the re-gather of rows for the weight cotangent must not be CSE'd with (or hoisted to) the forward
    # pass's gathers, which would keep K gathered (N, C) row arrays alive from the forward pass until here.
    table, w = after((res[0], res[2]), g)
    idx = res[1]
    g = g.astype(table.dtype)
    gtable = jnp.zeros_like(table)
    gw = []
    for k in range(idx.shape[1]):
        # Materialising the weighted rows first (optimization_barrier) keeps XLA from fusing the multiply into the
        # scatter, which made the scatter ~5x slower on CPU; idx is in bounds by contract. Tap k's rows wait for
        # tap k-1's scatter (after): one (N, C) row array alive at a time, not K.
        gk = after(g, gtable) if k else g
        upd = jax.lax.optimization_barrier(gk * w[:, k, None])
        gtable = gtable.at[idx[:, k]].add(upd, mode="promise_in_bounds")
        rows = table.at[idx[:, k]].get(mode="promise_in_bounds")
        gw.append(jnp.sum(rows * gk, axis=-1))
    gw = jnp.stack(gw, axis=1).astype(w.dtype)
    return gtable, None, gw


gather_combine.defvjp(_gather_combine_fwd, _gather_combine_bwd)


# ---------------------------------------------------------------------------------------------------------------
# grid_sample
# ---------------------------------------------------------------------------------------------------------------


def _clip_coordinates(c: jax.Array, size: int) -> jax.Array:
    """torch ``clip_coordinates``; gradient 0 at and beyond both limits (``clip_coordinates_set_grad``)."""
    hi = float(size - 1)
    return jnp.where(c <= 0.0, jnp.zeros_like(c), jnp.where(c >= hi, jnp.full_like(c, hi), c))


def _reflect_coordinates(c: jax.Array, twice_low: int, twice_high: int) -> jax.Array:
    """torch ``reflect_coordinates`` (with the gradient sign of ``reflect_coordinates_set_grad``)."""
    if twice_low == twice_high:
        return jnp.zeros_like(c) * c
    lo = twice_low / 2.0
    span = (twice_high - twice_low) / 2.0
    d = c - lo
    sign_in = jnp.where(d < 0, -1.0, 1.0).astype(c.dtype)
    a = d * sign_in  # |d| with torch's gradient (+1 at d == 0)
    extra = jnp.fmod(a, span)
    flips = jnp.floor(a / span)
    even = jnp.fmod(flips, 2.0) == 0
    return jnp.where(even, extra + lo, span - extra + lo)


def source_coordinate(g: jax.Array, size: int, padding_mode: str, align_corners: bool) -> jax.Array:
    """torch ``grid_sampler_compute_source_index``: unnormalise, then apply the padding's coordinate map.

    ``g``: normalised coordinates (any shape, float) along an axis of ``size`` voxels; returns the source voxel
    coordinates (same shape and dtype) that :func:`linear_taps` turns into interpolation taps.
    """
    if align_corners:
        c = (g + 1.0) / 2.0 * (size - 1)
    else:
        c = ((g + 1.0) * size - 1.0) / 2.0
    if padding_mode == "border":
        c = _clip_coordinates(c, size)
    elif padding_mode == "reflection":
        if align_corners:
            c = _reflect_coordinates(c, 0, 2 * (size - 1))
        else:
            c = _reflect_coordinates(c, -1, 2 * size - 1)
        c = _clip_coordinates(c, size)
    return c


def _check_float(name: str, a: jax.Array) -> None:
    if not jnp.issubdtype(a.dtype, jnp.floating):
        raise ValueError(f"{name} must be a floating array, got dtype {a.dtype}")


def linear_taps(c: jax.Array, size: int) -> list[tuple[jax.Array, jax.Array]]:
    """The two linear-interpolation taps of source coordinates ``c`` on an axis of ``size`` voxels.

    Returns ``[(i0, 1 - f), (i0 + 1, f)]`` with ``i0 = floor(c)``, ``f = c - i0``: int32 indices clipped into
    ``[0, size - 1]`` and float weights that are 0 for a tap outside the axis (torch's zeros padding, no
    renormalisation). The weights are differentiable w.r.t. ``c`` (``floor`` is not), as in torch's
    ``grid_sampler`` backward.
    """
    i0 = jnp.floor(jax.lax.stop_gradient(c))
    f = c - i0
    taps = []
    for off, wt in ((0, 1.0 - f), (1, f)):
        i = i0 + off
        ok = (i >= 0) & (i <= size - 1)
        taps.append((jnp.clip(i, 0, size - 1).astype(jnp.int32), jnp.where(ok, wt, jnp.zeros_like(wt))))
    return taps


def _grid_sample_taps(grid, spatial, *, mode, padding_mode, align_corners):
    """Flat row indices ``(B, N, K)`` into ``(B*P, C)`` and weights ``(B, N, K)`` for every grid point."""
    b = grid.shape[0]
    nd = len(spatial)
    g = grid.reshape(b, -1, nd)
    n = g.shape[1]
    # torch: grid component 0 indexes the LAST spatial axis.
    coords = [source_coordinate(g[..., nd - 1 - a], spatial[a], padding_mode, align_corners) for a in range(nd)]
    strides = [int(np.prod(spatial[a + 1 :], dtype=np.int64)) for a in range(nd)]
    p = int(np.prod(spatial, dtype=np.int64))
    base = (jnp.arange(b, dtype=jnp.int32) * p)[:, None]

    if mode == "nearest":
        valid = None
        flat = base
        for a in range(nd):
            i = jnp.round(jax.lax.stop_gradient(coords[a]))  # nearbyint: round half to even, like torch
            ok = (i >= 0) & (i <= spatial[a] - 1)
            valid = ok if valid is None else valid & ok
            flat = flat + jnp.clip(i, 0, spatial[a] - 1).astype(jnp.int32) * strides[a]
        w = valid.astype(grid.dtype)
        return flat[..., None], w[..., None], n

    # (bi/tri)linear: per axis the two taps floor(c), floor(c) + 1 with weights 1 - f and f.
    per_axis = [[(i * strides[a], w) for i, w in linear_taps(coords[a], spatial[a])] for a in range(nd)]
    idx_list, w_list = [], []
    for corner in np.ndindex(*([2] * nd)):
        flat = base
        w = None
        for a, t in enumerate(corner):
            ia, wa = per_axis[a][t]
            flat = flat + ia
            w = wa if w is None else w * wa
        idx_list.append(flat)
        w_list.append(w)
    return jnp.stack(idx_list, axis=-1), jnp.stack(w_list, axis=-1).astype(grid.dtype), n


def grid_sample(
    x: jax.Array,
    grid: jax.Array,
    *,
    mode: str = "bilinear",
    padding_mode: str = "zeros",
    align_corners: bool = False,
) -> jax.Array:
    """``torch.nn.functional.grid_sample`` on channel-last arrays.

    Args:
      x: ``(B, *spatial, C)`` float, 2 or 3 spatial dims (torch: ``(N, C, H, W)`` / ``(N, C, D, H, W)``).
      grid: ``(B, *out_spatial, nd)`` float with ``nd = len(spatial)`` and ``len(out_spatial) == nd``, values
        normalised to ``[-1, 1]``; torch's component order: component 0 indexes the LAST spatial axis (W),
        component ``nd - 1`` the first (D for 3-D).
      mode: ``"bilinear"`` (trilinear for 3-D inputs) or ``"nearest"`` (torch's ``nearbyint``: round half to
        even).
      padding_mode: ``"zeros"`` (out-of-range taps contribute 0, no renormalisation), ``"border"`` (coordinates
        clipped to ``[0, size - 1]``) or ``"reflection"``.
      align_corners: torch's flag: True maps -1/1 to the centres of the corner voxels, False to their outer edges
        (``pix = ((g + 1) * size - 1) / 2``).

    Returns:
      ``(B, *out_spatial, C)`` in ``x.dtype``. Differentiable w.r.t. ``x`` and ``grid`` with torch's gradients
      (including zero grid gradient where ``border``/``reflection`` clip a coordinate); ``nearest`` has zero
      grid gradient, as in torch.

    Implementation: every output point gathers its ``2**nd`` corner rows (``C`` contiguous floats each) from the
    flattened ``(B * prod(spatial), C)`` input with weights computed once; the VJP w.r.t. ``x`` is a per-corner
    scatter-add (:func:`gather_combine`).
    """
    x = jnp.asarray(x)
    grid = jnp.asarray(grid)
    if x.ndim not in (4, 5):
        raise ValueError(f"x must be (B, H, W, C) or (B, D, H, W, C) (rank 4 or 5), got shape {x.shape}")
    nd = x.ndim - 2
    if grid.ndim != x.ndim:
        raise ValueError(f"grid must have rank {x.ndim} (B, *out_spatial, {nd}) for x {x.shape}, got {grid.shape}")
    if grid.shape[-1] != nd:
        raise ValueError(f"grid's last dim must be {nd} for {nd}-D sampling, got grid shape {grid.shape}")
    if grid.shape[0] != x.shape[0]:
        raise ValueError(f"grid batch {grid.shape[0]} != x batch {x.shape[0]} (x {x.shape}, grid {grid.shape})")
    _check_float("x", x)
    _check_float("grid", grid)
    if mode not in GRID_SAMPLE_MODES:
        raise ValueError(f"mode must be one of {GRID_SAMPLE_MODES}, got {mode!r}")
    if padding_mode not in PADDING_MODES:
        raise ValueError(f"padding_mode must be one of {PADDING_MODES}, got {padding_mode!r}")
    if any(s == 0 for s in x.shape[1:-1]):
        raise ValueError(f"x has an empty spatial axis: {x.shape}")
    chex.assert_rank(grid, x.ndim)

    b, spatial, c = x.shape[0], tuple(x.shape[1:-1]), x.shape[-1]
    out_spatial = tuple(grid.shape[1:-1])
    dtype = jnp.result_type(x.dtype, grid.dtype)
    idx, w, n = _grid_sample_taps(
        grid.astype(dtype), spatial, mode=mode, padding_mode=padding_mode, align_corners=align_corners
    )
    table = x.astype(dtype).reshape(-1, c)
    out = gather_combine(table, idx.reshape(b * n, -1), w.reshape(b * n, -1))
    return out.reshape(b, *out_spatial, c).astype(x.dtype)


# ---------------------------------------------------------------------------------------------------------------
# resize
# ---------------------------------------------------------------------------------------------------------------


def _as_tuple(v, n: int, name: str):
    if isinstance(v, (int, float, np.integer, np.floating)):
        return (v,) * n
    v = tuple(v)
    if len(v) != n:
        raise ValueError(f"{name} must have {n} entries (one per spatial axis), got {v}")
    return v


def _linear_plan(n_in: int, n_out: int, scale: float | None):
    """torch ``upsample_linear`` taps for one axis (align_corners=False): (i0, i1, w0, w1) as float32 NumPy.

    An axis whose output size equals its input size is copied, whatever the given scale (torch's kernels copy
    there, forward and backward).
    """
    if n_out == n_in:
        ar = np.arange(n_in)
        return ar, ar, np.ones(n_in, np.float32), np.zeros(n_in, np.float32)
    # compute_scales_value: (float)(1.0 / scale) if a scale_factor was given, else (float)in / out.
    if scale is not None and scale > 0:
        s = np.float32(1.0 / scale)
    else:
        s = np.float32(n_in) / np.float32(n_out)
    dst = np.arange(n_out, dtype=np.float32)
    src = s * (dst + np.float32(0.5)) - np.float32(0.5)
    src = np.maximum(src, np.float32(0.0))
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.where(i0 < n_in - 1, i0 + 1, i0)
    w1 = np.clip(src - i0.astype(np.float32), np.float32(0), np.float32(1)).astype(np.float32)
    w0 = (np.float32(1.0) - w1).astype(np.float32)
    return i0, i1, w0, w1


def _nearest_plan(n_in: int, n_out: int, scale: float | None, shortcuts: bool = True) -> np.ndarray:
    """Source index per output index of torch's legacy nearest: ``min(floor(dst * s), in - 1)`` in float32 with
    ``s = 1 / scale_factor`` (or ``in / out``); with ``shortcuts``, torch's ``nearest_idx``, which copies when
    ``out == in`` and takes ``dst >> 1`` when ``out == 2 * in`` whatever the given scale. torch's kernels use the
    shortcuts in the 2-D forward and in every backward, not in the 1-D and 3-D forwards.
    """
    if shortcuts and n_out == n_in:
        return np.arange(n_out)
    if shortcuts and n_out == 2 * n_in:
        return np.arange(n_out) >> 1
    s = np.float32(1.0 / scale) if scale is not None and scale > 0 else np.float32(n_in) / np.float32(n_out)
    src = np.floor(np.arange(n_out, dtype=np.float32) * s).astype(np.int64)
    return np.minimum(src, n_in - 1)


def _is_double_plan(plan, n_in: int) -> bool:
    """True if ``plan`` is torch's exact x2 map: out[2i] = .25 x[i-1] + .75 x[i], out[2i+1] = .75 x[i] + .25 x[i+1]."""
    i0, i1, w0, w1 = plan
    i = np.arange(n_in)
    want_i0 = np.stack([np.maximum(i - 1, 0), i], 1).ravel()
    want_w1 = np.stack([np.where(i == 0, 0.0, 0.75), np.full(n_in, 0.25)], 1).ravel().astype(np.float32)
    return bool(np.array_equal(i0, want_i0) and np.array_equal(w1, want_w1))


def _upsample2_forward(x: jax.Array, axis: int) -> jax.Array:
    n = x.shape[axis]
    prev = jnp.concatenate(
        [jax.lax.slice_in_dim(x, 0, 1, axis=axis), jax.lax.slice_in_dim(x, 0, n - 1, axis=axis)], axis
    )
    nxt = jnp.concatenate(
        [jax.lax.slice_in_dim(x, 1, n, axis=axis), jax.lax.slice_in_dim(x, n - 1, n, axis=axis)], axis
    )
    even = 0.25 * prev + 0.75 * x
    odd = 0.75 * x + 0.25 * nxt
    y = jnp.stack([even, odd], axis=axis + 1)
    return y.reshape(x.shape[:axis] + (2 * n,) + x.shape[axis + 1 :]).astype(x.dtype)


@partial(jax.custom_vjp, nondiff_argnums=(1,))
def _upsample2_axis(x: jax.Array, axis: int) -> jax.Array:
    """torch's x2 linear upsampling along ``axis`` by shifted slices (edge-clamped), interleaved: no gather, no
    matmul. Border outputs equal torch's ``1 * x[0]`` / ``.75 x + .25 x``.

    Custom VJP, the exact transpose written out (``dx[i] = .75 (g[2i] + g[2i+1]) + .25 g[2i+2] + .25 g[2i-1]``,
    edge taps folded back; on the leading spatial axis a matmul with the banded matrix, whose output XLA must
    materialise): autodiff's transpose is a chain of pads that XLA:CPU fused into, and re-evaluated inside, every
    consumer of the gradient (``docs/performance.md``).
    """
    return _upsample2_forward(x, axis)


def _upsample2_fwd(x, axis):
    return _upsample2_forward(x, axis), None


def _plan_matrix(plan, n_in: int) -> np.ndarray:
    """The ``(n_out, n_in)`` float32 interpolation matrix of a 2-tap plan: ``out = M @ x`` along the axis."""
    i0, i1, w0, w1 = plan
    ar = np.arange(len(i0))
    m = np.zeros((len(i0), n_in), np.float32)
    np.add.at(m, (ar, i0), w0)
    np.add.at(m, (ar, i1), w1)
    return m


def _upsample2_bwd(axis, _, g):
    n = g.shape[axis] // 2
    if axis == 1:
        # The leading spatial axis (the last one the backward pass reaches): one exact matmul M^T (n, 2n) @ g.
        # A dot's output is always materialised, so the transposes of the later axes are computed once instead of
        # being fused into -- and re-evaluated inside -- every consumer of the gradient (XLA:CPU strips
        # optimization barriers; docs/performance.md).
        mt = jnp.asarray(_plan_matrix(_linear_plan(n, 2 * n, None), n).T, g.dtype)
        dx = jax.lax.dot_general(mt, g, (((1,), (1,)), ((), ())), precision=jax.lax.Precision.HIGHEST)
        return (jnp.moveaxis(dx, 0, 1),)
    pairs = g.reshape(g.shape[:axis] + (n, 2) + g.shape[axis + 1 :])
    ge = jax.lax.index_in_dim(pairs, 0, axis + 1, keepdims=False)
    go = jax.lax.index_in_dim(pairs, 1, axis + 1, keepdims=False)
    # dx[i] gets .25 of the even output to its right (i + 1 reads x[i] as prev; the last one: the clamped next of
    # odd[n-1]) and .25 of the odd output to its left (i - 1 reads x[i] as next; the first: prev of even[0]).
    right = jnp.concatenate(
        [jax.lax.slice_in_dim(ge, 1, n, axis=axis), jax.lax.slice_in_dim(go, n - 1, n, axis=axis)], axis
    )
    left = jnp.concatenate(
        [jax.lax.slice_in_dim(ge, 0, 1, axis=axis), jax.lax.slice_in_dim(go, 0, n - 1, axis=axis)], axis
    )
    return ((0.75 * (ge + go) + 0.25 * (right + left)).astype(g.dtype),)


_upsample2_axis.defvjp(_upsample2_fwd, _upsample2_bwd)


def _is_pair_mean_plan(plan, n_in: int) -> bool:
    """Whether an axis' plan is exactly the mean of pairs ``(2 d, 2 d + 1)`` covering the whole (even) axis."""
    i0, i1, _, w1 = plan
    n_out = len(i0)
    ar = np.arange(n_out)
    return n_in == 2 * n_out and np.array_equal(i0, 2 * ar) and np.array_equal(i1, 2 * ar + 1) and np.all(w1 == 0.5)


def _linear_axis(x: jax.Array, axis: int, plan) -> jax.Array:
    """Apply one axis' 2-tap plan: identity, exact pair-average, or a banded interpolation-matrix matmul."""
    i0, i1, w0, w1 = plan
    n_in, n_out = x.shape[axis], len(i0)
    ar = np.arange(n_out)
    if n_in == n_out and np.array_equal(i0, ar) and np.all(w1 == 0):
        return x
    if 2 * n_out <= n_in and np.array_equal(i0, 2 * ar) and np.array_equal(i1, 2 * ar + 1) and np.all(w1 == 0.5):
        # The x0.5 case: exactly the mean of pairs (2 d, 2 d + 1), i.e. average pooling.
        xs = jax.lax.slice_in_dim(x, 0, 2 * n_out, axis=axis)
        shape = x.shape[:axis] + (n_out, 2) + x.shape[axis + 1 :]
        return (jnp.sum(xs.reshape(shape), axis=axis + 1) * 0.5).astype(x.dtype)
    if n_out == 2 * n_in and n_in >= 2 and _is_double_plan(plan, n_in):
        return _upsample2_axis(x, axis)
    # Banded matmul: exact (the zeros add nothing), and its gradient is a matmul too (no scatter).
    m = jnp.asarray(_plan_matrix(plan, n_in), dtype=x.dtype)
    y = jnp.tensordot(m, x, axes=[[1], [axis]], precision=jax.lax.Precision.HIGHEST)
    return jnp.moveaxis(y, 0, axis)


def _nearest_axis(x: jax.Array, axis: int, fwd: np.ndarray, bwd: np.ndarray) -> jax.Array:
    """Gather ``fwd`` along ``axis``; the gradient scatters with ``bwd`` (torch's index rule of the backward)."""
    if np.array_equal(fwd, bwd) or not jnp.issubdtype(x.dtype, jnp.floating):
        if np.array_equal(fwd, np.arange(x.shape[axis])):
            return x
        return jnp.take(x, jnp.asarray(fwd, jnp.int32), axis=axis)
    return _take_with_other_transpose(x, axis, x.shape[axis], tuple(int(i) for i in fwd), tuple(int(i) for i in bwd))


@partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3, 4))
def _take_with_other_transpose(x, axis: int, n_in: int, fwd: tuple, bwd: tuple):
    return jnp.take(x, jnp.asarray(fwd, jnp.int32), axis=axis)


def _take_with_other_transpose_fwd(x, axis, n_in, fwd, bwd):
    return _take_with_other_transpose(x, axis, n_in, fwd, bwd), None


def _take_with_other_transpose_bwd(axis, n_in, fwd, bwd, _, g):
    dx = jax.ops.segment_sum(jnp.moveaxis(g, axis, 0), jnp.asarray(bwd, jnp.int32), num_segments=n_in)
    return (jnp.moveaxis(dx, 0, axis).astype(g.dtype),)


_take_with_other_transpose.defvjp(_take_with_other_transpose_fwd, _take_with_other_transpose_bwd)


def resize(
    x: jax.Array,
    size: int | Sequence[int] | None = None,
    scale_factor: float | Sequence[float] | None = None,
    *,
    mode: str = "linear",
) -> jax.Array:
    """``torch.nn.functional.interpolate`` on channel-last arrays (``align_corners=False``, no antialias).

    Args:
      x: ``(B, *spatial, C)`` with 1-3 spatial dims (torch: ``(N, C, *spatial)``). Float for the linear modes;
        any dtype (e.g. int labels) for ``"nearest"``.
      size: output spatial size (int or one per axis). Exactly one of ``size`` / ``scale_factor``.
      scale_factor: float or one per axis; the output size is ``floor(in * s)`` and -- as torch does with
        ``recompute_scale_factor=None`` -- the GIVEN factor defines the coordinate map (``src = (dst + .5) / s - .5``
        for linear, ``floor(dst / s)`` for nearest), not ``in / out``.
      mode: ``"linear"`` (separable linear over all spatial axes; ``"bilinear"`` / ``"trilinear"`` are accepted
        aliases, whatever the rank) or ``"nearest"`` (torch's legacy nearest: ``min(floor(dst * in / out), in - 1)``).
        Edge rules as torch's CPU kernels: a linear axis whose output size equals its input size is copied; nearest
        copies / halves the index where ``out`` is ``in`` / ``2 in`` in the 2-D forward and in every backward, but
        not in the 1-D and 3-D forwards (:func:`_nearest_plan`).

    Returns:
      ``(B, *out_spatial, C)`` in ``x.dtype``.

    Implementation: separable, one axis at a time. Each axis is an identity, an exact pair mean (the ×0.5 on even
    sizes, i.e. 2×2×2 average pooling, the head's downsampling), torch's x2 map by shifted slices (the head's
    upsampling), or otherwise a banded interpolation-matrix matmul with torch's float32 weights (gradient: a
    matmul, no scatter). Nearest is a static gather per axis.
    """
    x = jnp.asarray(x)
    if x.ndim not in (3, 4, 5):
        raise ValueError(f"x must be (B, *spatial, C) with 1-3 spatial dims (rank 3-5), got shape {x.shape}")
    if mode not in RESIZE_MODES:
        raise ValueError(f"mode must be one of {RESIZE_MODES}, got {mode!r}")
    if (size is None) == (scale_factor is None):
        raise ValueError("exactly one of size and scale_factor must be given")
    nd = x.ndim - 2
    spatial = tuple(x.shape[1:-1])
    if size is not None:
        size = tuple(int(s) for s in _as_tuple(size, nd, "size"))
        scales = (None,) * nd
        out = size
    else:
        scales = tuple(float(s) for s in _as_tuple(scale_factor, nd, "scale_factor"))
        if any(not math.isfinite(s) or s <= 0 for s in scales):
            raise ValueError(f"scale_factor must be positive and finite, got {scale_factor}")
        out = tuple(int(math.floor(float(n) * s)) for n, s in zip(spatial, scales, strict=True))
    if any(o <= 0 for o in out) or any(n <= 0 for n in spatial):
        raise ValueError(f"input {spatial} and output {out} spatial sizes must be positive")
    if mode == "nearest":
        y = x
        for a in range(nd):
            fwd = _nearest_plan(spatial[a], out[a], scales[a], shortcuts=nd == 2)
            bwd = _nearest_plan(spatial[a], out[a], scales[a], shortcuts=True)
            y = _nearest_axis(y, a + 1, fwd, bwd)
        return y
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"mode={mode!r} needs a floating x, got dtype {x.dtype} (integer labels: use mode='nearest')")
    plans = [_linear_plan(spatial[a], out[a], scales[a]) for a in range(nd)]
    if all(_is_pair_mean_plan(p, n) for p, n in zip(plans, spatial)):
        # x0.5 on every axis (even sizes): 2x2x2 average pooling as ONE sum over the pair axes instead of three
        # separable pair means, each a reduction kernel writing a full intermediate (docs/performance.md); same
        # values up to the order of the 8 additions.
        b, c = x.shape[0], x.shape[-1]
        pairs = x.reshape((b, *[v for o in out for v in (o, 2)], c))
        y = (jnp.sum(pairs, axis=tuple(range(2, 2 * nd + 1, 2))) * (0.5**nd)).astype(x.dtype)
    else:
        y = x
        for a in range(nd):
            y = _linear_axis(y, a + 1, plans[a])
    chex.assert_shape(y, (x.shape[0], *out, x.shape[-1]))
    return y
