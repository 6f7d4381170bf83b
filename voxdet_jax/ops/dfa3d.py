"""DFA3D depth-weighted deformable attention (trilinear sampling of value x depth distribution), channel-last.

torch counterpart: ``MultiScale3DDeformableAttnFunction_fp32.apply(value, value_dpt_dist, spatial_shapes_3D,
level_start_index, sampling_locations, attention_weights, im2col_step)`` of the official VoxDet code
(``transformer_utils/multi_scale_3ddeformable_attn_function.py``), i.e. the CUDA kernels
``ms_depth_score_sample_forward`` (per-corner depth scores) and ``wms_deform_attn_forward`` (depth-weighted
bilinear deformable attention) of ``packages/DFA3D``. Spec: ``shared/spec/official_voxdet.md`` §2.6 and §10.9;
fixture: ``torch_official_camera/dfa3d_attention.npz`` (README behaviour 4).

Kernel semantics, reproduced exactly (per batch ``b``, query ``q``, head ``m``, level ``l`` of size ``(H, W)``,
point ``p`` with sampling location ``(x, y, z)``; ``D`` depth bins):

* pixel coordinates ``h = y * H - 0.5``, ``w = x * W - 0.5``, ``d = z * D - 0.5`` (align_corners=False);
* the point is skipped (contributes 0) unless ``-1 < h < H``, ``-1 < w < W`` and ``-1 < d < D``;
* the 4 bilinear pixel corners, in the kernel's slot order ``0: (h0, w0)``, ``1: (h0, w0 + 1)``,
  ``2: (h0 + 1, w0 + 1)``, ``3: (h0 + 1, w0)`` with ``h0 = floor(h)``, ``w0 = floor(w)``; a corner outside the map
  contributes 0 (zero padding, no renormalisation);
* the depth score of a corner is the linear interpolation of THAT corner's own distribution at ``d``:
  ``(1 - ld) * P[d0] + ld * P[d0 + 1]`` with ``d0 = floor(d)``, ``ld = d - d0`` and ``P`` zero outside
  ``[0, D - 1]``;
* ``out[b, q, m] = sum_{l, p} A[b, q, m, l, p] * sum_corners bilinear_w * score * value[b, corner, m]``.

Derivatives are the kernels' exact ones (``d score / d(x, y) = 0``, ``d score / dz = D * (P[d0 + 1] - P[d0])``
per corner, the bilinear weights' derivatives for ``x``, ``y``); autodiff of :func:`dfa3d_attention` gives the same
(``floor`` has no gradient and the score depends on ``(x, y)`` only through the corner indices).

Implementation: every ``(b, q, m)`` row gathers ``L * P * 4`` rows of ``d`` contiguous channels from the per-head
value table ``(B * S * heads, d)`` with one combined weight ``A * bilinear * score`` per tap
(:func:`voxdet_jax.ops.sampling.gather_combine`, whose VJP scatter-adds the value cotangent one tap at a time);
the depth scores are two scalar gathers per corner from the ``(B * S * D,)`` distribution table. Nothing of size
``(rows, taps, d)`` is ever materialised. ``impl="vjp"`` (the default) is a hand-written ``jax.custom_vjp`` that
saves only the inputs and runs block by block of queries (forward ``lax.map``, backward ``lax.scan`` that
recomputes the block's taps and accumulates the value / distribution cotangents), so beyond the inputs and
cotangents only one block's tap arrays are alive; ``impl="autodiff"`` lets JAX differentiate the unblocked tap
arithmetic (it keeps every tap's weights, scores and gathered depths as residuals). Which is faster and leaner:
``experiments/_bench_camera_dfa3d.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from voxdet_jax.ops.sampling import gather_combine
from voxdet_jax.ops.schedule import after

__all__ = ["DFA3D_IMPLS", "dfa3d_attention", "dfa3d_depth_score"]

DFA3D_IMPLS = ("vjp", "autodiff")
_DEFAULT_BLOCK_CPU = 2048  # queries per block of impl="vjp" on CPU (1024-4096 measured within noise)


# ---------------------------------------------------------------------------------------------------------------
# argument checks
# ---------------------------------------------------------------------------------------------------------------


def _static_shapes(spatial_shapes) -> tuple[tuple[int, int], ...]:
    try:
        shapes = tuple((int(h), int(w)) for h, w in np.asarray(spatial_shapes).reshape(-1, 2).tolist())
    except (TypeError, ValueError) as err:
        raise ValueError(f"spatial_shapes must be a static sequence of (H, W) pairs, got {spatial_shapes!r}") from err
    if not shapes or np.asarray(spatial_shapes).ndim != 2 or any(h <= 0 or w <= 0 for h, w in shapes):
        raise ValueError(
            f"spatial_shapes must be a non-empty sequence of positive (H, W) pairs, got {spatial_shapes!r}"
        )
    return shapes


def _check_float(name: str, a) -> None:
    if not jnp.issubdtype(jnp.result_type(a), jnp.floating):
        raise ValueError(f"{name} must be a floating array, got dtype {jnp.result_type(a)}")


def _check_locations(sampling_locations, shapes, batched: bool):
    rank = 6 if batched else 5
    if sampling_locations.ndim != rank or sampling_locations.shape[-1] != 3:
        lead = "(B, " if batched else "("
        raise ValueError(
            f"sampling_locations must be {lead}Q, heads, L, P, 3) (x=w, y=h, z=d in [0, 1]), "
            f"got shape {sampling_locations.shape}"
        )
    if sampling_locations.shape[-3] != len(shapes):
        raise ValueError(
            f"sampling_locations has {sampling_locations.shape[-3]} levels (axis -3) but spatial_shapes has "
            f"{len(shapes)}: {shapes}"
        )
    _check_float("sampling_locations", sampling_locations)


def _check_dist(depth_dist, num_value: int, batch: int | None):
    want = "(B, S, D)" if batch is not None else "(S, D)"
    if depth_dist.ndim != (3 if batch is not None else 2) or depth_dist.shape[-2] != num_value:
        raise ValueError(f"depth_dist must be {want} with S = {num_value}, got shape {depth_dist.shape}")
    if batch is not None and depth_dist.shape[0] != batch:
        raise ValueError(f"depth_dist batch {depth_dist.shape[0]} != {batch} (shape {depth_dist.shape})")
    _check_float("depth_dist", depth_dist)


# ---------------------------------------------------------------------------------------------------------------
# taps
# ---------------------------------------------------------------------------------------------------------------


class _Taps(NamedTuple):
    """Per-corner taps of every sampling point, shapes ``(B, Q, M, L, P, 4)`` / ``(B, Q, M, L, P)``."""

    pix: jax.Array  # int32 flat pixel index into [0, S) of each corner (clipped; see ok)
    ok: jax.Array  # bool: the point passes the skip rule and the corner lies inside its level's map
    bw: jax.Array  # bilinear weight of each corner, 0 where not ok
    lh: jax.Array  # fractional parts of h, w, d (differentiable w.r.t. the locations)
    lw: jax.Array
    ld: jax.Array
    d0: jax.Array  # int32 floor of the depth coordinate (unclipped)


def _level_taps(loc, h_size: int, w_size: int, depth: int, start: int):
    """The taps of one level; ``loc`` ``(B, Q, M, P, 3)``."""
    x, y, z = loc[..., 0], loc[..., 1], loc[..., 2]
    h = y * h_size - 0.5
    w = x * w_size - 0.5
    d = z * depth - 0.5
    valid = (h > -1) & (h < h_size) & (w > -1) & (w < w_size) & (d > -1) & (d < depth)
    h0 = jnp.floor(jax.lax.stop_gradient(h))
    w0 = jnp.floor(jax.lax.stop_gradient(w))
    d0 = jnp.floor(jax.lax.stop_gradient(d))
    lh, lw, ld = h - h0, w - w0, d - d0
    hh, hw = 1.0 - lh, 1.0 - lw
    pix, oks, bw = [], [], []
    # the kernel's corner slot order: (h0, w0), (h0, w0 + 1), (h0 + 1, w0 + 1), (h0 + 1, w0)
    for dh, dw, wt in ((0, 0, hh * hw), (0, 1, hh * lw), (1, 1, lh * lw), (1, 0, lh * hw)):
        hc, wc = h0 + dh, w0 + dw
        ok = valid & (hc >= 0) & (hc <= h_size - 1) & (wc >= 0) & (wc <= w_size - 1)
        flat = jnp.clip(hc, 0, h_size - 1) * w_size + jnp.clip(wc, 0, w_size - 1)
        pix.append(flat.astype(jnp.int32) + start)
        oks.append(ok)
        bw.append(jnp.where(ok, wt, jnp.zeros_like(wt)))
    return _Taps(jnp.stack(pix, -1), jnp.stack(oks, -1), jnp.stack(bw, -1), lh, lw, ld, d0.astype(jnp.int32))


def _taps(loc, shapes, depth: int) -> _Taps:
    """All levels' taps stacked along the level axis (axis 3)."""
    starts = np.cumsum([0] + [h * w for h, w in shapes])[:-1]
    per = [
        _level_taps(loc[:, :, :, li], h, w, depth, int(s))
        for li, ((h, w), s) in enumerate(zip(shapes, starts, strict=True))
    ]
    return _Taps(*(jnp.stack(parts, axis=3) for parts in zip(*per, strict=True)))


def _depth_taps(dist, t: _Taps):
    """Flat indices into ``dist.reshape(-1)`` of ``P[d0]``, ``P[d0 + 1]`` of every corner, and their masks."""
    b, s, depth = dist.shape
    base = (_batch_base(b, s) + t.pix) * depth  # (B, Q, M, L, P, 4)
    d0 = t.d0[..., None]
    i0 = base + jnp.clip(d0, 0, depth - 1)
    i1 = base + jnp.clip(d0 + 1, 0, depth - 1)
    ok0 = t.ok & (d0 >= 0)
    ok1 = t.ok & (d0 + 1 <= depth - 1)
    return i0, i1, ok0, ok1


def _depth_values(dist, t: _Taps):
    """``P[d0]`` and ``P[d0 + 1]`` of every corner's own distribution (0 outside ``[0, D - 1]`` and where not ok)."""
    i0, i1, ok0, ok1 = _depth_taps(dist, t)
    flat = dist.reshape(-1)
    p0 = flat.at[i0].get(mode="promise_in_bounds")
    p1 = flat.at[i1].get(mode="promise_in_bounds")
    zero = jnp.zeros_like(p0)
    return jnp.where(ok0, p0, zero), jnp.where(ok1, p1, zero)


def _batch_base(b: int, s: int):
    return (jnp.arange(b, dtype=jnp.int32) * s).reshape(b, 1, 1, 1, 1, 1)


def _score(p0, p1, t: _Taps):
    ld = t.ld[..., None]
    return (1.0 - ld) * p0 + ld * p1


def _prepare(value, depth_dist, spatial_shapes, sampling_locations, attention_weights):
    """Validate, add the batch axis and return the tables and shapes the two implementations share."""
    value = jnp.asarray(value)
    if value.ndim not in (3, 4):
        raise ValueError(f"value must be (B, S, heads, d) or (S, heads, d), got shape {value.shape}")
    batched = value.ndim == 4
    if not batched:
        value = value[None]
    depth_dist = jnp.asarray(depth_dist)
    sampling_locations = jnp.asarray(sampling_locations)
    attention_weights = jnp.asarray(attention_weights)
    b, s, m, _ = value.shape
    shapes = _static_shapes(spatial_shapes)
    if sum(h * w for h, w in shapes) != s:
        raise ValueError(f"value has S = {s} pixels but spatial_shapes {shapes} sum to {sum(h * w for h, w in shapes)}")
    _check_float("value", value)
    _check_dist(depth_dist, s, b if batched else None)
    _check_locations(sampling_locations, shapes, batched)
    if not batched:
        depth_dist, sampling_locations, attention_weights = (
            depth_dist[None],
            sampling_locations[None],
            attention_weights[None],
        )
    if sampling_locations.shape[0] != b or sampling_locations.shape[2] != m:
        raise ValueError(
            f"sampling_locations {sampling_locations.shape} must have batch {b} and {m} heads (axis 2) for value "
            f"{value.shape}"
        )
    want = sampling_locations.shape[:-1]
    if attention_weights.shape != want:
        raise ValueError(
            f"attention_weights must have shape {want} ((B,) Q, heads, L, P), got {attention_weights.shape}"
        )
    _check_float("attention_weights", attention_weights)
    chex.assert_rank([value, depth_dist, sampling_locations, attention_weights], [4, 3, 6, 5])
    return value, depth_dist, sampling_locations, attention_weights, shapes, batched


# ---------------------------------------------------------------------------------------------------------------
# public functions
# ---------------------------------------------------------------------------------------------------------------


def dfa3d_depth_score(depth_dist, spatial_shapes: Sequence[tuple[int, int]], sampling_locations) -> jax.Array:
    """The kernel's per-corner depth scores (``ms_depth_score_sample_forward``; fixture ``mid/depth_score``).

    Args:
      depth_dist: ``(B, S, D)`` (or ``(S, D)``) float, every pixel's depth distribution, levels concatenated
        along ``S`` in ``spatial_shapes`` order (row-major ``h * W + w`` within a level).
      spatial_shapes: static ``((H, W), ...)``, one per level.
      sampling_locations: ``(B, Q, heads, L, P, 3)`` (or without ``B``) float, ``(x, y, z)`` normalised.

    Returns:
      ``(B, Q, heads, L, P, 4)`` (or without ``B``): corner slots ``0: (h0, w0)``, ``1: (h0, w0 + 1)``,
      ``2: (h0 + 1, w0 + 1)``, ``3: (h0 + 1, w0)``; 0 for skipped points and out-of-map corners.
    """
    depth_dist = jnp.asarray(depth_dist)
    sampling_locations = jnp.asarray(sampling_locations)
    shapes = _static_shapes(spatial_shapes)
    batched = depth_dist.ndim == 3
    s = sum(h * w for h, w in shapes)
    _check_dist(depth_dist, s, depth_dist.shape[0] if batched else None)
    _check_locations(sampling_locations, shapes, batched)
    if not batched:
        depth_dist, sampling_locations = depth_dist[None], sampling_locations[None]
    t = _taps(sampling_locations.astype(depth_dist.dtype), shapes, depth_dist.shape[-1])
    score = _score(*_depth_values(depth_dist, t), t)
    return score if batched else score[0]


def dfa3d_attention(
    value,
    depth_dist,
    spatial_shapes: Sequence[tuple[int, int]],
    sampling_locations,
    attention_weights,
    *,
    impl: str = "vjp",
    block_queries: int | None = None,
) -> jax.Array:
    """DFA3D: ``out = sum_points A * sum_corners bilinear_w * depth_score * value`` (see the module docstring).

    Args:
      value: ``(B, S, heads, d)`` (or ``(S, heads, d)``) float, the projected value split per head, levels
        concatenated along ``S`` (torch: ``value`` ``(bs, num_value, heads, d)``, the same layout).
      depth_dist: ``(B, S, D)`` (or ``(S, D)``) float, every pixel's depth distribution (shared by the heads;
        torch repeats it per head). ``D`` is the same for every level.
      spatial_shapes: static ``((H, W), ...)`` per level (torch ``spatial_shapes`` (L, 2) as (h, w)).
      sampling_locations: ``(B, Q, heads, L, P, 3)`` (or without ``B``) float, ``(x, y, z)`` with x along W, y
        along H, z along depth, normalised to ``[0, 1]`` (values outside are allowed: those points are skipped).
      attention_weights: ``(B, Q, heads, L, P)`` (or without ``B``) float.
      impl: ``"vjp"`` (hand-written VJP that saves only the inputs and works block by block of queries) or
        ``"autodiff"`` (JAX differentiates the unblocked tap arithmetic).
      block_queries: queries per block of ``impl="vjp"`` (forward ``lax.map``, backward ``lax.scan``; the last
        block is padded with skipped points). Default: ``2048`` on CPU (cache-sized tap arrays), one block on
        accelerators.

    Returns:
      ``(B, Q, heads * d)`` (or ``(Q, heads * d)``) in ``value.dtype``; channel ``m * d + c`` is head ``m``'s
      channel ``c`` (torch's output layout).
    """
    if impl not in DFA3D_IMPLS:
        raise ValueError(f"impl must be one of {DFA3D_IMPLS}, got {impl!r}")
    value, dist, loc, attn, shapes, batched = _prepare(
        value, depth_dist, spatial_shapes, sampling_locations, attention_weights
    )
    dtype = jnp.result_type(value.dtype, dist.dtype, loc.dtype, attn.dtype)
    b, s, m, c = value.shape
    q = loc.shape[1]
    args = (value.astype(dtype), dist.astype(dtype), loc.astype(dtype), attn.astype(dtype), shapes)
    if impl == "vjp":
        if block_queries is None:
            block_queries = _DEFAULT_BLOCK_CPU if jax.default_backend() == "cpu" else max(q, 1)
        if int(block_queries) < 1:
            raise ValueError(f"block_queries must be a positive int, got {block_queries!r}")
        out = _dfa3d_vjp(*args, int(block_queries))
    else:
        out = _dfa3d_core(*args)
    out = out.reshape(b, q, m * c).astype(value.dtype)
    return out if batched else out[0]


def _rows(t: _Taps, b: int, s: int, m: int):
    """Row index into the per-head value table ``(B * S * heads, d)`` of every corner, ``(B*Q*M, L*P*4)``."""
    heads = jnp.arange(m, dtype=jnp.int32).reshape(1, 1, m, 1, 1, 1)
    rows = (_batch_base(b, s) + t.pix) * m + heads
    return rows.reshape(-1, int(np.prod(rows.shape[3:])))


def _dfa3d_core(value, dist, loc, attn, shapes):
    """Autodiff implementation: tap weights ``A * bilinear * score`` combined by :func:`gather_combine`."""
    b, s, m, c = value.shape
    t = _taps(loc, shapes, dist.shape[-1])
    score = _score(*_depth_values(dist, t), t)
    w = attn[..., None] * t.bw * score
    rows = _rows(t, b, s, m)
    return gather_combine(value.reshape(-1, c), rows, w.reshape(rows.shape))


def _blocks(x, nb: int, blk: int, fill: float):
    """``(B, Q, ...)`` -> ``(nb, B, blk, ...)``, the query axis padded with ``fill`` to ``nb * blk``."""
    b, q = x.shape[:2]
    pad = nb * blk - q
    if pad:
        x = jnp.concatenate([x, jnp.full((b, pad, *x.shape[2:]), fill, x.dtype)], axis=1)
    return jnp.moveaxis(x.reshape(b, nb, blk, *x.shape[2:]), 1, 0)


def _unblocks(x, q: int):
    """``(nb, B, blk, ...)`` -> ``(B, Q, ...)`` (padding dropped)."""
    x = jnp.moveaxis(x, 0, 1)
    return x.reshape(x.shape[0], -1, *x.shape[3:])[:, :q]


# padded queries sample far outside every map (skipped: weight 0) with attention weight 0
_PAD_LOCATION = -8.0


def _dfa3d_blocked_forward(value, dist, loc, attn, shapes, blk: int):
    q = loc.shape[1]
    nb = -(-q // blk)
    if nb == 1:
        return _dfa3d_core(value, dist, loc, attn, shapes)
    out = jax.lax.map(
        lambda la: _dfa3d_core(value, dist, la[0], la[1], shapes),
        (_blocks(loc, nb, blk, _PAD_LOCATION), _blocks(attn, nb, blk, 0.0)),
    )  # (nb, B*blk*M, d)
    b, m, c = value.shape[0], value.shape[2], value.shape[3]
    return _unblocks(out.reshape(nb, b, blk, m, c), q).reshape(-1, c)


def _block_bwd(value, dist, loc, attn, g, shapes):
    """The kernels' col2im derivatives for one block of queries: ``(g_table, g_dist_flat, g_loc, g_attn)``."""
    b, s, m, c = value.shape
    depth = dist.shape[-1]
    t = _taps(loc, shapes, depth)
    p0, p1 = _depth_values(dist, t)
    score = _score(p0, p1, t)
    a = attn[..., None]
    rows = _rows(t, b, s, m)
    w = (a * t.bw * score).reshape(rows.shape)
    table = value.reshape(-1, c)
    g = g.reshape(rows.shape[0], c).astype(table.dtype)
    # One block's taps at once (measured ~25% faster on CPU than gather_combine's per-tap scatters): the tapped
    # rows (n, K, d) give the weight cotangent as a batched dot, and the value cotangent is ONE scatter-add.
    tapped = table.at[rows].get(mode="promise_in_bounds")
    g_w = jnp.einsum("nkc,nc->nk", tapped, g, precision=jax.lax.Precision.HIGHEST)
    upd = (w[..., None] * g[:, None, :]).reshape(-1, c)
    g_table = jnp.zeros_like(table).at[rows.reshape(-1)].add(upd, mode="promise_in_bounds")
    g_w = g_w.reshape(t.bw.shape)  # (B, Q, M, L, P, 4): d loss / d (A * bilinear * score) of each corner
    g_attn = jnp.sum(g_w * t.bw * score, axis=-1)
    g_score = g_w * a * t.bw  # 0 where the corner or the point does not count
    # bilinear weights (hh*hw, hh*lw, lh*lw, lh*hw) of slots 0..3 -> d/d lh, d/d lw, only where the corner counts
    g_bw = jnp.where(t.ok, g_w * a * score, 0.0)
    lh, lw = t.lh, t.lw
    g_lh = -g_bw[..., 0] * (1 - lw) - g_bw[..., 1] * lw + g_bw[..., 2] * lw + g_bw[..., 3] * (1 - lw)
    g_lw = -g_bw[..., 0] * (1 - lh) + g_bw[..., 1] * (1 - lh) + g_bw[..., 2] * lh - g_bw[..., 3] * lh
    g_ld = jnp.sum(g_score * (p1 - p0), axis=-1)  # d score / dd = P[d0 + 1] - P[d0]
    hs = np.array([h for h, _ in shapes], np.float32).reshape(1, 1, 1, -1, 1)
    ws = np.array([w for _, w in shapes], np.float32).reshape(1, 1, 1, -1, 1)
    g_loc = jnp.stack([g_lw * ws, g_lh * hs, g_ld * depth], -1)
    # the distribution's two depth taps (masked taps add 0 at a clipped, in-range index)
    i0, i1, ok0, ok1 = _depth_taps(dist, t)
    ld = t.ld[..., None]
    g0 = jnp.where(ok0, g_score * (1.0 - ld), 0.0)
    g1 = jnp.where(ok1, g_score * ld, 0.0)
    idx = jnp.concatenate([i0.reshape(-1), i1.reshape(-1)])
    upd = jnp.concatenate([g0.reshape(-1), g1.reshape(-1)])
    g_dist = jnp.zeros((dist.size,), dist.dtype).at[idx].add(upd, mode="promise_in_bounds")
    return g_table, g_dist, g_loc.astype(loc.dtype), g_attn.astype(attn.dtype)


@partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _dfa3d_vjp(value, dist, loc, attn, shapes, blk):
    return _dfa3d_blocked_forward(value, dist, loc, attn, shapes, blk)


def _dfa3d_vjp_fwd(value, dist, loc, attn, shapes, blk):
    return _dfa3d_blocked_forward(value, dist, loc, attn, shapes, blk), (value, dist, loc, attn)


def _dfa3d_vjp_bwd(shapes, blk, res, g):
    """``wms_deform_attn_backward`` + ``ms_depth_score_sample_backward``, block by block of queries.

    Every tap quantity is recomputed from the saved inputs (nothing tap-sized is kept from the forward pass), and
    the value / distribution cotangents are accumulated over the blocks, so the memory beyond inputs and
    cotangents is one block's taps.
    """
    # after(): the recomputation must wait for the cotangent, or XLA hoists it into the forward pass and keeps it.
    value, dist, loc, attn = after(res, g)
    b, q = loc.shape[:2]
    m, c = value.shape[2], value.shape[3]
    g = g.reshape(b, q, m, c)
    nb = -(-q // blk)
    if nb == 1:
        g_table, g_dist, g_loc, g_attn = _block_bwd(value, dist, loc, attn, g, shapes)
    else:

        def step(carry, xs):
            lo, at, gg = xs
            gt, gd, gl, ga = _block_bwd(value, dist, lo, at, gg, shapes)
            return (carry[0] + gt, carry[1] + gd), (gl, ga)

        init = (jnp.zeros((value.size // c, c), value.dtype), jnp.zeros((dist.size,), dist.dtype))
        xs = (_blocks(loc, nb, blk, _PAD_LOCATION), _blocks(attn, nb, blk, 0.0), _blocks(g, nb, blk, 0.0))
        (g_table, g_dist), (g_loc, g_attn) = jax.lax.scan(step, init, xs)
        g_loc, g_attn = _unblocks(g_loc, q), _unblocks(g_attn, q)
    return g_table.reshape(value.shape), g_dist.reshape(dist.shape), g_loc, g_attn


_dfa3d_vjp.defvjp(_dfa3d_vjp_fwd, _dfa3d_vjp_bwd)
