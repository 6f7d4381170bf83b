"""Tri-perspective-view (TPV) dense projection of a volume onto three planes, and the broadcast-sum back.

torch counterpart: ``DensePooling`` and the fuse sum of ``TPVDecoupleModule`` in the official VoxDet code
(spec ``official_voxdet.md`` section 1.5). Channel-last: volumes ``(B, X, Y, Z, C)``, planes ``xy (B, X, Y, C)``,
``yz (B, Y, Z, C)``, ``zx (B, X, Z, C)``.

Channel assignment of the per-voxel weight logits ``(B, X, Y, Z, 3)`` is the RELEASED code's (spec 10.9):

* channel 0 -> softmax over Z -> ``xy``;
* channel 1 -> softmax over X -> ``yz``;
* channel 2 -> softmax over Y -> ``zx``.

The paper's equation names the weights 1 -> Z, 2 -> Y, 3 -> X (so its 2nd and 3rd channels are swapped relative to
the code). Only the naming differs, but it matters when porting ``weights_conv`` from a torch checkpoint: use the
released order, as here.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["tpv_project", "tpv_broadcast_sum"]


def _check_float(name: str, a: jax.Array) -> None:
    if not jnp.issubdtype(a.dtype, jnp.floating):
        raise ValueError(f"{name} must be floating point, got dtype {a.dtype}")


def _slice(a, i):
    return lax.dynamic_index_in_dim(a, i, axis=1, keepdims=False)


@jax.custom_vjp
def _pool3(x, p_z, p_x, p_y):
    """Weighted sums over Z, X and Y: x (B, X, Y, Z, C), p_* (B, X, Y, Z) -> xy (B,X,Y,C), yz (B,Y,Z,C), zx (B,X,Z,C).

    Hand-written for speed on CPU: a scan over the X slices (each (B, Y, Z, C), cache-sized), with per-slice
    batched contractions; XLA:CPU's whole-array reductions over non-minor axes were ~100x slower (see
    ``experiments/bench_ops.py``). Backward likewise, with a hand-written VJP (autodiff of the scan would store
    every slice product).
    """
    B, X, Y, Z, C = x.shape

    def body(yz, i):
        xi = _slice(x, i)
        xy_i = jnp.einsum("byz,byzc->byc", _slice(p_z, i), xi)
        zx_i = jnp.einsum("byz,byzc->bzc", _slice(p_y, i), xi)
        return yz + _slice(p_x, i)[..., None] * xi, (xy_i, zx_i)

    yz, (xy, zx) = lax.scan(body, jnp.zeros((B, Y, Z, C), x.dtype), jnp.arange(X))
    return jnp.swapaxes(xy, 0, 1), yz, jnp.swapaxes(zx, 0, 1)


def _pool3_fwd(x, p_z, p_x, p_y):
    return _pool3(x, p_z, p_x, p_y), (x, p_z, p_x, p_y)


def _pool3_bwd(res, g):
    x, p_z, p_x, p_y = res
    g_xy, g_yz, g_zx = g
    X = x.shape[1]

    def body(d_x, i):
        xi = _slice(x, i)
        g_xy_i = _slice(g_xy, i)
        g_zx_i = _slice(g_zx, i)
        pz, px, py = _slice(p_z, i), _slice(p_x, i), _slice(p_y, i)
        d_xi = pz[..., None] * g_xy_i[:, :, None, :] + px[..., None] * g_yz + py[..., None] * g_zx_i[:, None, :, :]
        d_pz = jnp.einsum("byzc,byc->byz", xi, g_xy_i)
        d_px = jnp.einsum("byzc,byzc->byz", xi, g_yz)
        d_py = jnp.einsum("byzc,bzc->byz", xi, g_zx_i)
        d_x = lax.dynamic_update_index_in_dim(d_x, d_xi, i, axis=1)
        return d_x, (d_pz, d_px, d_py)

    d_x, d_ps = lax.scan(body, jnp.zeros_like(x), jnp.arange(X))
    d_pz, d_px, d_py = (jnp.swapaxes(d, 0, 1) for d in d_ps)
    return d_x, d_pz, d_px, d_py


_pool3.defvjp(_pool3_fwd, _pool3_bwd)


def tpv_project(x: jax.Array, weight_logits: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Softmax-weighted projection of a volume onto the xy, yz and zx planes (paper Eq. proj, released channels).

    Args:
      x: ``(B, X, Y, Z, C)`` floating volume.
      weight_logits: ``(B, X, Y, Z, 3)`` per-voxel logits (the output of ``weights_conv``), broadcast over channels.

    Returns:
      ``(xy, yz, zx)``:

      * ``xy = sum_z softmax_Z(w[..., 0]) * x`` -> ``(B, X, Y, C)``;
      * ``yz = sum_x softmax_X(w[..., 1]) * x`` -> ``(B, Y, Z, C)``;
      * ``zx = sum_y softmax_Y(w[..., 2]) * x`` -> ``(B, X, Z, C)``.

      Each softmax runs over the single pooled axis, independently at every other position. Output dtype is
      ``result_type(x, weight_logits)``; the softmax is computed in at least float32.

    torch counterpart: ``DensePooling(dim)(x_ncxyz, weights_n3xyz)`` returning ``(feat_xy, feat_yz, feat_zx)`` in
    (N, C, ...) layout.
    """
    x = jnp.asarray(x)
    weight_logits = jnp.asarray(weight_logits)
    if x.ndim != 5:
        raise ValueError(f"tpv_project: x must have shape (B, X, Y, Z, C), got {x.shape}")
    if weight_logits.shape != x.shape[:4] + (3,):
        raise ValueError(
            f"tpv_project: weight_logits must have shape (B, X, Y, Z, 3) = {x.shape[:4] + (3,)}, "
            f"got {weight_logits.shape}"
        )
    _check_float("tpv_project: x", x)
    _check_float("tpv_project: weight_logits", weight_logits)
    xy, yz, zx = _project(x, weight_logits)
    B, X, Y, Z, C = x.shape
    chex.assert_shape(xy, (B, X, Y, C))
    chex.assert_shape(yz, (B, Y, Z, C))
    chex.assert_shape(zx, (B, X, Z, C))
    return xy, yz, zx


@jax.jit
def _project(x, weight_logits):
    dt = jnp.result_type(x.dtype, weight_logits.dtype)
    sdt = jnp.promote_types(dt, jnp.float32)
    w = weight_logits.astype(sdt)
    p_z = jax.nn.softmax(w[..., 0], axis=3).astype(dt)  # (B, X, Y, Z), sums to 1 over Z
    p_x = jax.nn.softmax(w[..., 1], axis=1).astype(dt)  # over X
    p_y = jax.nn.softmax(w[..., 2], axis=2).astype(dt)  # over Y
    x = x.astype(dt)
    return _pool3(x, p_z, p_x, p_y)


def tpv_broadcast_sum(xy: jax.Array, yz: jax.Array, zx: jax.Array) -> jax.Array:
    """Broadcast the three planes back to a volume and sum them.

    Args:
      xy: ``(B, X, Y, C)`` (broadcast over Z), yz: ``(B, Y, Z, C)`` (broadcast over X),
      zx: ``(B, X, Z, C)`` (broadcast over Y).

    Returns:
      ``(B, X, Y, Z, C)`` with ``out[b, i, j, k] = xy[b, i, j] + yz[b, j, k] + zx[b, i, k]``.

    torch counterpart: the fuse sum in ``TPVDecoupleModule.forward``
    (``xy.unsqueeze(4) + yz.unsqueeze(2) + zx.unsqueeze(3)`` in (N, C, X, Y, Z) layout).
    """
    xy, yz, zx = (jnp.asarray(a) for a in (xy, yz, zx))
    for name, a in (("xy", xy), ("yz", yz), ("zx", zx)):
        if a.ndim != 4:
            raise ValueError(f"tpv_broadcast_sum: {name} must have rank 4 (B, ., ., C), got shape {a.shape}")
        _check_float(f"tpv_broadcast_sum: {name}", a)
    B, X, Y, C = xy.shape
    Z = yz.shape[2]
    if yz.shape != (B, Y, Z, C):
        raise ValueError(f"tpv_broadcast_sum: yz must have shape (B, Y, Z, C) = {(B, Y, 'Z', C)}, got {yz.shape}")
    if zx.shape != (B, X, Z, C):
        raise ValueError(f"tpv_broadcast_sum: zx must have shape (B, X, Z, C) = {(B, X, Z, C)}, got {zx.shape}")
    out = xy[:, :, :, None, :] + yz[:, None, :, :, :] + zx[:, :, None, :, :]
    chex.assert_shape(out, (B, X, Y, Z, C))
    return out
