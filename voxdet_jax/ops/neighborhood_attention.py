"""2-D neighbourhood (cross-)attention with relative-position bias, NATTEN 0.14.6 semantics, channel-last.

torch counterpart: ``natten.functional.natten2dqkrpb`` / ``natten2dav`` of natten 0.14.6 (dilation 1), which the
official ``NeighborhoodCrossAttention2D`` of the camera depth net calls (spec section 2.3, ``depth_aggregation``;
fixture ``natten_cross_attention.npz``, README "Stand-ins ... NATTEN").

Semantics (dilation 1, odd ``kernel_size`` k >= 3 as NATTEN requires, radius ``r = k // 2``):

* window start along an axis of length ``L`` for index ``i``: ``s(i) = clip(i - r, 0, L - k)`` -- the k-window
  nearest to the query that lies fully inside the map (shifted at the borders, never zero-padded);
* ``logits[b, i, j, h, a*k + c] = <q[b, i, j, h], key[b, s(i)+a, s(j)+c, h]> + rpb[h, s(i)+a-i+k-1, s(j)+c-j+k-1]``
  (neighbours row-major, the bias indexed by the key's offset from the query; no scaling inside -- the module
  pre-scales ``q``);
* ``out[b, i, j, h] = sum_n attn[b, i, j, h, n] * value[b, neighbour n of (i, j), h]``.

Layout: channel-last ``(B, H, W, heads, head_dim)`` for q / key / value / output and ``(B, H, W, heads, k*k)``
for logits and attention weights. NATTEN (and the fixture's ``mid/*``) use ``(B, heads, H, W, ...)``; it is
``jnp.moveaxis(x, 3, 1)`` of ours. Channel-last is chosen because the module's Linear layers produce
``(B, H, W, heads * head_dim)``, which splits into heads with a free reshape, and so does the output.

Implementation (no per-query gather of key/value windows, no scatter): the queries are cut into tiles of
``tile = (th, tw)``; every query's window lies inside the ``(th + k - 1) x (tw + k - 1)`` key tile that starts at
the window start of the tile's first query (``s`` is non-decreasing with steps <= 1). One batched matmul per tile
gives the dot products of the tile's queries with all keys of its key tile, and a static gather picks the k*k of
each query (``band_select``); for ``av`` the attention weights are placed into the same tile layout (zeros
elsewhere, ``band_scatter``) and one batched matmul per tile contracts them with the value tile. The two static
index maps are inverse permutations of each other (plus zeros), so each is the other's VJP: the gradients are
gathers and matmuls only (``impl="vjp"``, the default; ``impl="autodiff"`` lets JAX transpose the gathers to
scatter-adds instead, kept for comparison -- same numbers, slower and more memory on XLA:CPU). The key / value tiles are overlapping slices (``(th+k-1)(tw+k-1) / (th tw)`` times the
map), gathered by one static row gather whose VJP is the inverse gather summed over the (at most 4 when
``th, tw >= k - 1``) tiles holding a position. The bias is two one-hot matmuls (separable in rows and columns), so its gradient
is a matmul too, not a scatter over ``(2k-1)^2`` bins. Work per query: ``(th+k-1)(tw+k-1)`` key dot products
instead of k*k (the price of using matmuls); timings in ``experiments/_bench_camera_na.py``.
All index arrays are NumPy, static given ``(H, W, heads, k, tile)``. jit / vmap / grad safe.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "DEFAULT_TILE",
    "na2d_av",
    "na2d_qk_rpb",
    "neighborhood_attention_2d",
    "window_starts",
]

# query tile (rows, columns); see the module docstring and experiments/_bench_camera_na.py
DEFAULT_TILE = (4, 8)


def window_starts(length: int, kernel_size: int) -> np.ndarray:
    """NATTEN's window start ``clip(i - k // 2, 0, length - k)`` for every index ``i`` of an axis, int ``(length,)``.

    natten 0.14.6 ``get_window_start`` with dilation 1 (csrc/cpu/natten_cpu_commons.h).
    """
    _check_kernel(kernel_size)
    if length < kernel_size:
        raise ValueError(f"length must be >= kernel_size ({kernel_size}), got {length}")
    return np.clip(np.arange(length) - kernel_size // 2, 0, length - kernel_size)


def _check_kernel(kernel_size) -> int:
    if not isinstance(kernel_size, (int, np.integer)) or isinstance(kernel_size, bool):
        raise ValueError(f"kernel_size must be an int, got {kernel_size!r}")
    if kernel_size < 3 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be odd and >= 3 (as in NATTEN), got {kernel_size}")
    return int(kernel_size)


def _check_tile(tile) -> tuple[int, int]:
    try:
        th, tw = (int(t) for t in tile)
    except (TypeError, ValueError):
        raise ValueError(f"tile must be a pair of positive ints, got {tile!r}") from None
    if th < 1 or tw < 1:
        raise ValueError(f"tile must be a pair of positive ints, got {tile!r}")
    return th, tw


def _check_impl(impl) -> None:
    if impl not in ("vjp", "autodiff"):
        raise ValueError(f"impl must be 'vjp' or 'autodiff', got {impl!r}")


def _check_map(name: str, x, kernel_size: int) -> None:
    if x.ndim != 5:
        raise ValueError(f"{name} must be (B, H, W, heads, head_dim), got shape {x.shape}")
    if x.shape[1] < kernel_size or x.shape[2] < kernel_size:
        raise ValueError(
            f"{name}: H and W must be >= kernel_size ({kernel_size}) (the official module's padding branch for "
            f"smaller maps is broken), got shape {x.shape}"
        )


# --------------------------------------------------------------------------------------------------------------------
# static geometry


class _Geometry:
    """Static index maps between the (H, W, heads, k*k) band and the (heads, T, Q, M) tile layout."""

    def __init__(self, H: int, W: int, heads: int, k: int, th: int, tw: int):
        th, tw = min(th, H), min(tw, W)
        self.H, self.W, self.heads, self.k, self.th, self.tw = H, W, heads, k, th, tw
        sh, sw = window_starts(H, k), window_starts(W, k)
        self.nth, self.ntw = -(-H // th), -(-W // tw)
        self.kth, self.ktw = th + k - 1, tw + k - 1  # key tile
        self.r0 = sh[np.arange(self.nth) * th]  # key tile starts
        self.c0 = sw[np.arange(self.ntw) * tw]
        T, Q, M = self.nth * self.ntw, th * tw, self.kth * self.ktw
        self.T, self.Q, self.M = T, Q, M
        i, j = np.arange(H), np.arange(W)
        ti, tj = i // th, j // tw
        a = np.arange(k)
        u = sh[:, None] + a[None, :] - self.r0[ti][:, None]  # (H, k) key-tile row of neighbour row a
        w = sw[:, None] + a[None, :] - self.c0[tj][:, None]  # (W, k)
        assert u.min() >= 0 and u.max() < self.kth and w.min() >= 0 and w.max() < self.ktw
        h = np.arange(heads)
        t = ti[:, None] * self.ntw + tj[None, :]  # (H, W)
        p = (i - ti * th)[:, None] * tw + (j - tj * tw)[None, :]  # (H, W)
        m = u[:, None, :, None] * self.ktw + w[None, :, None, :]  # (H, W, k, k)
        sel = ((h[None, None, :, None] * T + t[:, :, None, None]) * Q + p[:, :, None, None]) * M
        sel = sel + m.reshape(H, W, 1, k * k)  # (H, W, heads, k*k) -> flat (heads, T, Q, M)
        self.sel = sel.reshape(-1).astype(np.int32)
        scat = np.full(heads * T * Q * M, sel.size, np.int32)  # the zero slot
        scat[self.sel] = np.arange(sel.size, dtype=np.int32)
        self.scat = scat
        # key tiles: tile t slot (u, w) reads map row (r0[ti] + u, c0[tj] + w), or 0 past the map
        uu, ww = np.arange(self.kth), np.arange(self.ktw)
        rr = self.r0[:, None, None, None] + uu[None, None, :, None]  # (nth, 1, kth, 1)
        cc = self.c0[None, :, None, None] + ww[None, None, None, :]  # (1, ntw, 1, ktw)
        rr, cc = np.broadcast_arrays(rr, cc)  # (nth, ntw, kth, ktw)
        inside = (rr < H) & (cc < W)
        self.tile_rows = np.where(inside, rr * W + cc, H * W).reshape(-1).astype(np.int32)
        slots = np.flatnonzero(inside.reshape(-1))  # tile slots that read a map position
        order = np.argsort(self.tile_rows[slots], kind="stable")
        pos, slots = self.tile_rows[slots][order], slots[order]
        count = np.bincount(pos, minlength=H * W)
        rank = np.arange(pos.size) - np.repeat(np.cumsum(count) - count, count)
        self.tile_inv = np.full((H * W, int(count.max())), T * M, np.int32)  # T*M: out of range -> 0
        self.tile_inv[pos, rank] = slots
        # one-hot bias maps: row offset index s(i)+a-i+k-1 in [0, 2k-1)
        self.oh_r = np.eye(2 * k - 1, dtype=np.float32)[sh[:, None] + a[None, :] - i[:, None] + k - 1]  # (H, k, 2k-1)
        self.oh_c = np.eye(2 * k - 1, dtype=np.float32)[sw[:, None] + a[None, :] - j[:, None] + k - 1]  # (W, k, 2k-1)


@functools.lru_cache(maxsize=64)
def _geometry(H: int, W: int, heads: int, k: int, th: int, tw: int) -> _Geometry:
    return _Geometry(H, W, heads, k, th, tw)


@functools.lru_cache(maxsize=64)
def _band_ops(H: int, W: int, heads: int, k: int, th: int, tw: int, impl: str):
    """``select (B, heads*T*Q*M) -> (B, H*W*heads*k*k)`` and its inverse ``scatter``, each the other's VJP
    (``impl="autodiff"``: plain gathers, JAX transposes them to scatter-adds)."""
    g = _geometry(H, W, heads, k, th, tw)
    sel, scat = g.sel, g.scat

    def _take(x, idx):
        return jnp.take(x, idx, axis=1, mode="clip")  # indices are in bounds by construction

    def _pad0(x):
        return jnp.concatenate([x, jnp.zeros((x.shape[0], 1), x.dtype)], axis=1)

    if impl == "autodiff":
        return (lambda x: _take(x, sel)), (lambda y: _take(_pad0(y), scat))

    @jax.custom_vjp
    def select(x):
        return _take(x, sel)

    select.defvjp(lambda x: (select(x), None), lambda _, gy: (_take(_pad0(gy), scat),))

    @jax.custom_vjp
    def scatter(y):
        return _take(_pad0(y), scat)

    scatter.defvjp(lambda y: (scatter(y), None), lambda _, gx: (_take(gx, sel),))
    return select, scatter


def _query_tiles(x, g: _Geometry):
    """(B, H, W, h, d) -> (B, h, T, Q, d), zero-padded to whole tiles."""
    B, H, W, h, d = x.shape
    x = jnp.pad(x, ((0, 0), (0, g.nth * g.th - H), (0, g.ntw * g.tw - W), (0, 0), (0, 0)))
    x = x.reshape(B, g.nth, g.th, g.ntw, g.tw, h, d).transpose(0, 5, 1, 3, 2, 4, 6)
    return x.reshape(B, h, g.T, g.Q, d)


def _untile_queries(x, g: _Geometry):
    """(B, h, T, Q, d) -> (B, H, W, h, d)."""
    B, h, _, _, d = x.shape
    x = x.reshape(B, h, g.nth, g.ntw, g.th, g.tw, d).transpose(0, 2, 4, 3, 5, 1, 6)
    return x.reshape(B, g.nth * g.th, g.ntw * g.tw, h, d)[:, : g.H, : g.W]


@functools.lru_cache(maxsize=64)
def _key_tile_op(H: int, W: int, heads: int, k: int, th: int, tw: int, impl: str):
    """``tiles (B, H*W, C) -> (B, T*M, C)``: the overlapping key tiles as one static row gather (positions past
    the map read 0); its VJP is the inverse gather summed over the <= L tiles that hold a position (no scatter,
    no full-size padded copies)."""
    g = _geometry(H, W, heads, k, th, tw)
    fwd_idx, inv_idx = g.tile_rows, list(np.ascontiguousarray(g.tile_inv.T))  # NumPy: HLO constants

    def _take(x, idx):
        return jnp.take(x, idx, axis=1, mode="fill", fill_value=0)  # out-of-range index = a zero row

    if impl == "autodiff":
        return lambda x: _take(x, fwd_idx)

    @jax.custom_vjp
    def tiles(x):
        return _take(x, fwd_idx)

    def bwd(_, gt):
        gx = _take(gt, inv_idx[0])
        for idx in inv_idx[1:]:
            gx = gx + _take(gt, idx)
        return (gx,)

    tiles.defvjp(lambda x: (tiles(x), None), bwd)
    return tiles


def _key_tiles(x, g: _Geometry, impl: str):
    """(B, H, W, h, d) -> overlapping key tiles (B, h, T, M, d)."""
    B, H, W, h, d = x.shape
    op = _key_tile_op(H, W, g.heads, g.k, g.th, g.tw, impl)
    t = op(x.reshape(B, H * W, h * d)).reshape(B, g.T, g.M, h, d)
    return t.transpose(0, 3, 1, 2, 4)


def _rpb_bias(rpb, g: _Geometry, dtype):
    """rpb (heads, 2k-1, 2k-1) -> bias (H, W, heads, k*k) by two one-hot matmuls."""
    oh_r = jnp.asarray(g.oh_r, dtype)
    oh_c = jnp.asarray(g.oh_c, dtype)
    bias = jnp.einsum("iau,huv,jcv->ijhac", oh_r, rpb.astype(dtype), oh_c)
    return bias.reshape(g.H, g.W, g.heads, g.k * g.k)


# --------------------------------------------------------------------------------------------------------------------
# public ops


def na2d_qk_rpb(q, k, rpb, kernel_size: int, *, tile: tuple[int, int] = DEFAULT_TILE, impl: str = "vjp"):
    """Neighbourhood attention logits with relative-position bias (natten 0.14.6 ``natten2dqkrpb``, dilation 1).

    Args:
      q: queries ``(B, H, W, heads, head_dim)`` (already scaled; no scaling inside).
      k: keys, same shape as ``q``.
      rpb: relative-position bias ``(heads, 2k-1, 2k-1)``, or ``None`` for no bias.
      kernel_size: odd window size k >= 3; ``H, W >= k``.
      tile: query tile ``(rows, columns)`` of the implementation (numbers do not depend on it beyond rounding).
      impl: ``"vjp"`` (default: the static gathers' hand-written VJPs, no scatter) or ``"autodiff"`` (JAX
        transposes the gathers to scatter-adds; same numbers, slower and more memory on CPU).

    Returns:
      logits ``(B, H, W, heads, k*k)`` in q's dtype, neighbours row-major (see the module docstring).
    """
    ks = _check_kernel(kernel_size)
    th, tw = _check_tile(tile)
    _check_impl(impl)
    _check_map("q", q, ks)
    if k.shape != q.shape:
        raise ValueError(f"k must have q's shape {q.shape}, got {k.shape}")
    B, H, W, heads, _ = q.shape
    if rpb is not None and tuple(rpb.shape) != (heads, 2 * ks - 1, 2 * ks - 1):
        raise ValueError(f"rpb must be (heads, 2k-1, 2k-1) = {(heads, 2 * ks - 1, 2 * ks - 1)}, got {rpb.shape}")
    g = _geometry(H, W, heads, ks, th, tw)
    select, _ = _band_ops(H, W, heads, ks, th, tw, impl)
    dots = jnp.einsum("bhtqd,bhtmd->bhtqm", _query_tiles(q, g), _key_tiles(k.astype(q.dtype), g, impl))
    logits = select(dots.reshape(B, -1)).reshape(B, H, W, heads, ks * ks)
    if rpb is not None:
        logits = logits + _rpb_bias(rpb, g, logits.dtype)[None]
    chex.assert_shape(logits, (B, H, W, heads, ks * ks))
    return logits


def na2d_av(attn, v, kernel_size: int, *, tile: tuple[int, int] = DEFAULT_TILE, impl: str = "vjp"):
    """Neighbourhood attention output ``sum_n attn[..., n] * v[neighbour n]`` (natten 0.14.6 ``natten2dav``).

    Args:
      attn: attention weights ``(B, H, W, heads, k*k)`` (any values; softmax is the caller's), neighbours
        row-major.
      v: values ``(B, H, W, heads, head_dim)``.
      kernel_size: odd window size k >= 3; ``H, W >= k``.
      tile, impl: as for :func:`na2d_qk_rpb`.

    Returns:
      ``(B, H, W, heads, head_dim)`` in the dtype of ``attn * v``.
    """
    ks = _check_kernel(kernel_size)
    th, tw = _check_tile(tile)
    _check_impl(impl)
    _check_map("v", v, ks)
    B, H, W, heads, d = v.shape
    if attn.shape != (B, H, W, heads, ks * ks):
        raise ValueError(f"attn must be (B, H, W, heads, k*k) = {(B, H, W, heads, ks * ks)}, got {attn.shape}")
    dtype = jnp.result_type(attn.dtype, v.dtype)
    g = _geometry(H, W, heads, ks, th, tw)
    _, scatter = _band_ops(H, W, heads, ks, th, tw, impl)
    a = scatter(attn.astype(dtype).reshape(B, -1)).reshape(B, heads, g.T, g.Q, g.M)
    out = _untile_queries(jnp.einsum("bhtqm,bhtmd->bhtqd", a, _key_tiles(v.astype(dtype), g, impl)), g)
    chex.assert_shape(out, (B, H, W, heads, d))
    return out


def neighborhood_attention_2d(
    q, k, v, rpb, kernel_size: int, *, tile: tuple[int, int] = DEFAULT_TILE, impl: str = "vjp"
):
    """``na2d_av(softmax(na2d_qk_rpb(q, k, rpb)), v)``: NATTEN's neighbourhood attention, shapes as above.

    ``q`` is used as given (the caller pre-scales it by ``head_dim ** -0.5`` as the official module does);
    softmax over the k*k neighbours in at least float32, the weights then cast to ``v``'s dtype. Returns
    ``(B, H, W, heads, head_dim)``.
    """
    if v.shape != q.shape:
        raise ValueError(f"v must have q's shape {q.shape}, got {v.shape}")
    logits = na2d_qk_rpb(q, k, rpb, kernel_size, tile=tile, impl=impl)
    attn = jax.nn.softmax(logits.astype(jnp.promote_types(logits.dtype, jnp.float32)), axis=-1)
    return na2d_av(attn.astype(v.dtype), v, kernel_size, tile=tile, impl=impl)
