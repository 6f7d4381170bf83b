"""``LidarEncoder`` (attribute ``lidar_tokenizer``): per-point MLP, then max-pooling into a dense coarse grid.

Spec: ``official_voxdet.md`` §1.1-1.2, §4.1. Channel-last output ``(B, X, Y, Z, C)``.

The released encoder (torch_scatter ``scatter_max`` over the sorted unique cells, then spconv ``.dense()``) only
runs with batch 1 and a variable point count. This port works on a padded, static-shape batch instead:
``points (B, P, 6)`` with a validity mask ``point_mask (B, P)``; BatchNorm statistics are taken over the valid
points only (all samples together, as SyncBatchNorm would), and the max-pool is one
``jax.ops.segment_max`` over flat cell ids ``((b * X + x) * Y + y) * Z + z``; padded points go to one extra dummy
segment that is dropped, so the function jits with static shapes. Cells without a point are 0 (spconv's dense);
an occupied cell keeps its max even when it is negative (as the released ``scatter_max`` + ``dense`` does).
The official ``torch.randperm`` of the points is omitted: max-pooling and batch statistics are order-invariant.
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.nn.layers import BatchNorm, Linear, Sequential, relu

__all__ = ["LidarEncoder", "scatter_max_dense"]


def scatter_max_dense(
    features: jax.Array, grid_ind: jax.Array, point_mask: jax.Array, grid_size: Sequence[int]
) -> jax.Array:
    """Max of point features per grid cell, as a dense channel-last volume (empty cells 0).

    Args:
      features: ``(B, P, C)`` float point features.
      grid_ind: ``(B, P, 3)`` int cell indices in (x, y, z) order.
      point_mask: ``(B, P)`` bool; False = padding. Points whose index is outside ``grid_size`` are also dropped
        (the released code would index out of bounds there).
      grid_size: ``(X, Y, Z)``.

    Returns:
      ``(B, X, Y, Z, C)`` in ``features.dtype``.
    torch counterpart: ``torch_scatter.scatter_max(feat, unq_inv, dim=0)`` + ``spconv.SparseConvTensor(...).dense()``
    (with the channel axis last).
    """
    chex.assert_rank([features, grid_ind, point_mask], [3, 3, 2])
    b, p, c = features.shape
    nx, ny, nz = (int(s) for s in grid_size)
    gi = grid_ind.astype(jnp.int32)
    inside = jnp.all((gi >= 0) & (gi < jnp.asarray([nx, ny, nz], jnp.int32)), axis=-1)
    valid = point_mask & inside
    n_cells = b * nx * ny * nz
    bidx = jnp.arange(b, dtype=jnp.int32)[:, None]
    flat = ((bidx * nx + gi[..., 0]) * ny + gi[..., 1]) * nz + gi[..., 2]
    flat = jnp.where(valid, flat, n_cells).reshape(-1)  # padded / outside points -> dummy segment n_cells
    feats = features.reshape(b * p, c)
    mx = jax.ops.segment_max(feats, flat, num_segments=n_cells + 1)[:n_cells]
    count = jax.ops.segment_sum(valid.reshape(-1).astype(jnp.int32), flat, num_segments=n_cells + 1)[:n_cells]
    dense = jnp.where(count[:, None] > 0, mx, jnp.zeros((), features.dtype))
    return dense.reshape(b, nx, ny, nz, c)


class LidarEncoder(nnx.Module):
    """Official ``LidarEncoder``: ``point_mlp`` per point, then scatter-max into ``grid_size``.

    ``point_mlp`` keeps the torch ``nn.Sequential`` indices: 0 ``BN1d(in)``, 1 ``Linear(in, 64)``, 2 BN, 3 ReLU,
    4 ``Linear(64, 128)``, 5 BN, 6 ReLU, 7 ``Linear(128, 256)``, 8 BN, 9 ReLU, 10 ``Linear(256, out)``.
    BatchNorm uses batch statistics over the valid points in training (``model.train()``) and running statistics
    in eval (``model.eval()``).

    Args:
      grid_size: ``(X, Y, Z)`` of the coarse grid (released ``(128, 128, 16)``).
      in_channels: point feature size (6: ``[x-cx, y-cy, z-cz, x, y, remission]``).
      out_channels: output channels (128).

    ``__call__(points (B, P, in_channels) float, grid_ind (B, P, 3) int, point_mask (B, P) bool | None)`` ->
    ``(B, X, Y, Z, out_channels)``. Torch keys ``point_mlp.{0,1,2,4,5,7,8,10}.*``.
    """

    def __init__(
        self,
        grid_size: Sequence[int],
        in_channels: int = 6,
        out_channels: int = 128,
        *,
        rngs: nnx.Rngs,
    ):
        self.grid_size = tuple(int(s) for s in grid_size)
        if len(self.grid_size) != 3 or min(self.grid_size) < 1:
            raise ValueError(f"grid_size must be 3 positive ints, got {grid_size}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.point_mlp = Sequential(
            BatchNorm(in_channels),
            Linear(in_channels, 64, rngs=rngs),
            BatchNorm(64),
            relu,
            Linear(64, 128, rngs=rngs),
            BatchNorm(128),
            relu,
            Linear(128, 256, rngs=rngs),
            BatchNorm(256),
            relu,
            Linear(256, out_channels, rngs=rngs),
        )

    def __call__(self, points: jax.Array, grid_ind: jax.Array, point_mask: jax.Array | None = None) -> jax.Array:
        if points.ndim != 3 or points.shape[-1] != self.in_channels:
            raise ValueError(f"points must be (B, P, {self.in_channels}), got shape {points.shape}")
        b, p = points.shape[:2]
        if grid_ind.shape != (b, p, 3):
            raise ValueError(f"grid_ind must be (B, P, 3) = {(b, p, 3)}, got shape {grid_ind.shape}")
        if not jnp.issubdtype(grid_ind.dtype, jnp.integer):
            raise ValueError(f"grid_ind must be an integer array, got dtype {grid_ind.dtype}")
        if point_mask is None:
            point_mask = jnp.ones((b, p), bool)
        if point_mask.shape != (b, p):
            raise ValueError(f"point_mask must be (B, P) = {(b, p)}, got shape {point_mask.shape}")
        point_mask = point_mask.astype(bool)
        x = points
        for i in range(self.point_mlp.num_layers):
            layer = self.point_mlp[i]
            x = layer(x, mask=point_mask) if isinstance(layer, BatchNorm) else layer(x)
        return scatter_max_dense(x, grid_ind, point_mask, self.grid_size)
