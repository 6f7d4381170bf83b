"""NATTEN neighbourhood cross-attention of the camera depth net, channel-last, official attribute names.

torch counterparts (released VoxDet camera code, natten 0.14.6; spec ``official_voxdet.md`` section 2.3,
``depth_aggregation``; fixture ``natten_cross_attention.npz``):

* ``NeighborhoodCrossAttention2D(dim, num_heads, kernel_size)`` (``NeighborhoodAttention.py``): ``q`` Linear
  ``(dim, dim)``, ``kv`` Linear ``(dim, 2 dim)`` whose output splits as ``(2, heads, head_dim)`` (first ``dim``
  channels the keys, head-major), ``rpb (heads, 2k-1, 2k-1)``, ``proj`` Linear ``(dim, dim)``; queries scaled by
  ``head_dim ** -0.5`` before the dot products; heads concatenated head-major before ``proj``. Dropouts are 0 in
  the released model and are not modelled.
* ``Attention(embed_dims, kernel_size)`` (``Stereo_Depth_Net_modules``): one head, ``y = gamma * NA(q, kv) + kv``
  with ``gamma (1,)`` initialised to 0; the depth aggregation's ``mono_stereo_attention`` /
  ``stereo_mono_attention``. Its child keeps the official spelling ``neighbor_atttention``.

Inputs and outputs are channel-last ``(B, H, W, C)`` (the official ``Attention`` takes NCHW and permutes; the
numbers are the same). Maps smaller than the kernel raise ``ValueError``: the official padding branch for
``H`` or ``W < kernel_size`` references an undefined variable (NameError), so no official behaviour exists there.
Computation runs in the inputs' dtype (parameters float32, cast like :class:`~voxdet_jax.nn.layers.Linear`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.nn.layers import Linear
from voxdet_jax.ops.neighborhood_attention import DEFAULT_TILE, neighborhood_attention_2d

__all__ = ["Attention", "NeighborhoodCrossAttention2D"]


def _check_pair(q, kv, dim: int, kernel_size: int) -> None:
    for name, x in (("q", q), ("kv", kv)):
        if x.ndim != 4 or x.shape[-1] != dim:
            raise ValueError(f"{name} must be (B, H, W, {dim}) channel-last, got shape {x.shape}")
        if x.shape[1] < kernel_size or x.shape[2] < kernel_size:
            raise ValueError(
                f"{name}: H and W must be >= kernel_size ({kernel_size}); the official module's padding branch for "
                f"smaller maps is broken (NameError), got shape {x.shape}"
            )
    if q.shape != kv.shape:
        raise ValueError(f"q and kv must have the same shape, got {q.shape} and {kv.shape}")


class NeighborhoodCrossAttention2D(nnx.Module):
    """Neighbourhood cross-attention: queries from ``q``, keys and values from ``kv``, NATTEN windows.

    ``__call__(q (B, H, W, dim), kv (B, H, W, dim)) -> (B, H, W, dim)``; see
    :func:`voxdet_jax.ops.neighborhood_attention.neighborhood_attention_2d` for the window and bias rule.
    Init as the official module: torch Linear defaults, ``rpb`` truncated normal (std 0.02, cut at +-2).
    ``tile`` is the op's query tile (implementation only).
    """

    TORCH_LAYOUT = {"rpb": ("rpb", "identity")}

    def __init__(
        self,
        dim: int,
        num_heads: int,
        kernel_size: int,
        *,
        tile: tuple[int, int] = DEFAULT_TILE,
        rngs: nnx.Rngs,
    ):
        if dim < 1 or num_heads < 1 or dim % num_heads:
            raise ValueError(f"dim ({dim}) must be a positive multiple of num_heads ({num_heads})")
        if kernel_size < 3 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd and >= 3 (as in NATTEN), got {kernel_size}")
        self.dim, self.num_heads, self.kernel_size, self.tile = dim, num_heads, kernel_size, tuple(tile)
        self.head_dim = dim // num_heads
        self.scale = self.head_dim**-0.5
        self.q = Linear(dim, dim, rngs=rngs)
        self.kv = Linear(dim, 2 * dim, rngs=rngs)
        n = 2 * kernel_size - 1
        self.rpb = nnx.Param(0.02 * jax.random.truncated_normal(rngs.params(), -100.0, 100.0, (num_heads, n, n)))
        self.proj = Linear(dim, dim, rngs=rngs)

    def __call__(self, q: jax.Array, kv: jax.Array) -> jax.Array:
        _check_pair(q, kv, self.dim, self.kernel_size)
        B, H, W, C = q.shape
        heads, hd = self.num_heads, self.head_dim
        qh = (self.q(q) * self.scale).reshape(B, H, W, heads, hd)
        kvh = self.kv(kv).reshape(B, H, W, 2, heads, hd)
        out = neighborhood_attention_2d(
            qh, kvh[..., 0, :, :], kvh[..., 1, :, :], self.rpb[...], self.kernel_size, tile=self.tile
        )
        return self.proj(out.reshape(B, H, W, C))


class Attention(nnx.Module):
    """The official ``Attention(embed_dims, kernel_size)`` wrapper: ``gamma * NA(q, kv) + kv``, one head.

    ``__call__(q (B, H, W, C), kv (B, H, W, C)) -> (B, H, W, C)``. ``gamma (1,)`` starts at 0 (the official init),
    so a fresh block returns ``kv``.
    """

    TORCH_LAYOUT = {"gamma": ("gamma", "identity")}

    def __init__(self, embed_dims: int, kernel_size: int, *, tile: tuple[int, int] = DEFAULT_TILE, rngs: nnx.Rngs):
        self.embed_dims = embed_dims
        self.neighbor_atttention = NeighborhoodCrossAttention2D(embed_dims, 1, kernel_size, tile=tile, rngs=rngs)
        self.gamma = nnx.Param(jnp.zeros((1,), jnp.float32))

    def __call__(self, q: jax.Array, kv: jax.Array) -> jax.Array:
        y = self.neighbor_atttention(q, kv)
        return self.gamma[...].astype(y.dtype) * y + kv
