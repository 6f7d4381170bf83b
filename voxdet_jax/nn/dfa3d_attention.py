"""DFA3D deformable cross-attention modules of the camera VoxFormer encoder, batched and channel-last.

torch counterparts (official ``transformer_utils/deformable_cross_attention.py``):

* :class:`MSDeformableAttention3D_DFA3D` -- ``MSDeformableAttention3D_DFA3D`` (parameters ``sampling_offsets``,
  ``sampling_offsets_depth``, ``attention_weights``, ``value_proj``; no ``output_proj``: its output is NOT
  projected);
* :class:`DeformCrossAttention_DFA3D` -- ``DeformCrossAttention_DFA3D`` (``deformable_attention`` +
  ``output_proj``, dropout 0.1 on the projected slots, + the query as residual).

Spec ``shared/spec/official_voxdet.md`` §2.6, fixture ``torch_official_camera/dfa3d_attention.npz`` (cfg/, l2/,
dca/; README behaviour 4). The array work is :func:`voxdet_jax.ops.dfa3d.dfa3d_attention`.

Batching. The official wrapper gathers the visible queries of each camera into a padded batch, runs the
attention on them and scatters the results back (``bs == 1`` is asserted upstream, so VoxDet loops over the
batch). Every query's output depends only on that query, its reference point and the value map, so here the
attention runs on ALL queries of a ``(B, Q, E)`` batch and the visibility mask selects afterwards: the same
numbers for the visible queries, zero slots for the others, and no recompilation when the number of visible
queries changes (it is data, not a shape).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from voxdet_jax.nn.layers import Linear
from voxdet_jax.ops.dfa3d import DFA3D_IMPLS, dfa3d_attention, dfa3d_depth_score

__all__ = ["DeformCrossAttention_DFA3D", "MSDeformableAttention3D_DFA3D"]


def _xavier_uniform_linear(layer: Linear, rngs: nnx.Rngs) -> None:
    """mmcv ``xavier_init(m, distribution='uniform', bias=0.)``: U(+-sqrt(6 / (fan_in + fan_out))), bias 0."""
    fan_in, fan_out = layer.in_features, layer.out_features
    bound = math.sqrt(6.0 / (fan_in + fan_out))
    layer.weight.set_value(jax.random.uniform(rngs.params(), (fan_in, fan_out), jnp.float32, -bound, bound))
    layer.bias.set_value(jnp.zeros((fan_out,), jnp.float32))


def _zero_linear(layer: Linear, bias: np.ndarray | None = None) -> None:
    """mmcv ``constant_init(m, 0.)``, then the given bias (the direction grids)."""
    layer.weight.set_value(jnp.zeros(layer.weight.shape, jnp.float32))
    b = np.zeros(layer.bias.shape, np.float32) if bias is None else np.asarray(bias, np.float32).reshape(-1)
    layer.bias.set_value(jnp.asarray(b))


def _uv_grid_bias(num_heads: int, num_levels: int, num_points: int) -> np.ndarray:
    """``MSDeformableAttention3D.init_weights``: (cos, sin) / max(|cos|, |sin|) of 2 pi m / heads, x (i + 1)."""
    thetas = np.arange(num_heads, dtype=np.float32) * np.float32(2.0 * math.pi / num_heads)
    grid = np.stack([np.cos(thetas), np.sin(thetas)], -1).astype(np.float32)
    grid = grid / np.abs(grid).max(-1, keepdims=True)
    grid = np.tile(grid[:, None, None, :], (1, num_levels, num_points, 1))
    grid = grid * np.arange(1, num_points + 1, dtype=np.float32)[None, None, :, None]
    return grid.astype(np.float32)


def _depth_grid_bias(num_heads: int, num_levels: int, num_points: int) -> np.ndarray:
    """``init_smpl_off_weights``: (cos + sin) / 2 of 2 pi m / heads, x (i + 1)."""
    thetas = np.arange(num_heads, dtype=np.float32) * np.float32(2.0 * math.pi / num_heads)
    grid = ((np.cos(thetas) + np.sin(thetas)) / 2).astype(np.float32)
    grid = np.tile(grid[:, None, None, None], (1, num_levels, num_points, 1))
    grid = grid * np.arange(1, num_points + 1, dtype=np.float32)[None, None, :, None]
    return grid.astype(np.float32)


def _static_shapes(spatial_shapes, num_levels: int) -> tuple[tuple[int, int], ...]:
    shapes = tuple((int(h), int(w)) for h, w in np.asarray(spatial_shapes).reshape(-1, 2).tolist())
    if len(shapes) != num_levels:
        raise ValueError(f"spatial_shapes must have num_levels = {num_levels} (H, W) pairs, got {spatial_shapes!r}")
    return shapes


class MSDeformableAttention3D_DFA3D(nnx.Module):  # noqa: N801 - the official class name (conversion table)
    """Depth-weighted multi-scale deformable attention (official ``MSDeformableAttention3D_DFA3D``).

    ``__call__(query (B, Q, E), value (B, S, E), value_dpt_dist (B, S, D), reference_points (B, Q, Z, 3) or
    (B, Q, 3), spatial_shapes) -> (B, Q, E)`` -- NOT output-projected (the wrapper's ``output_proj`` does that).

    * ``value_proj(value)`` split into ``heads`` heads of ``E / heads`` channels (channel ``m * d + c``);
    * ``sampling_offsets(query)`` ``(B, Q, heads, L, P, 2)`` (x, y) and ``sampling_offsets_depth(query)``
      ``(B, Q, heads, L, P, 1)`` (z), divided by ``(W_l, H_l, D)`` of their level (x, y, z order) and added to
      the reference points ``(u, v, d)`` normalised to ``[0, 1]``; with ``Z`` anchors per query, point ``p`` of
      ``P`` uses anchor ``p % Z`` (torch's ``view(..., P // Z, Z, 3)``);
    * ``softmax(attention_weights(query))`` over the ``L * P`` points of each head;
    * :func:`~voxdet_jax.ops.dfa3d.dfa3d_attention` (trilinear sampling of value x depth distribution).

    ``spatial_shapes`` is static: ``((H, W), ...)`` per level, levels concatenated along ``S`` (row-major).
    ``D`` (the depth bins of ``value_dpt_dist``) is the same for every level. Official init: offset and
    attention weights 0, the direction-grid biases, ``value_proj`` xavier-uniform with bias 0.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_heads: int = 8,
        num_levels: int = 4,
        num_points: int = 8,
        *,
        impl: str = "vjp",
        rngs: nnx.Rngs,
    ):
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims must be divisible by num_heads, got {embed_dims} and {num_heads}")
        if impl not in DFA3D_IMPLS:
            raise ValueError(f"impl must be one of {DFA3D_IMPLS}, got {impl!r}")
        self.embed_dims, self.num_heads, self.num_levels, self.num_points = (
            embed_dims,
            num_heads,
            num_levels,
            num_points,
        )
        self.impl = impl
        n = num_heads * num_levels * num_points
        self.sampling_offsets = Linear(embed_dims, n * 2, rngs=rngs)
        self.attention_weights = Linear(embed_dims, n, rngs=rngs)
        self.value_proj = Linear(embed_dims, embed_dims, rngs=rngs)
        self.sampling_offsets_depth = Linear(embed_dims, n, rngs=rngs)
        _zero_linear(self.sampling_offsets, _uv_grid_bias(num_heads, num_levels, num_points))
        _zero_linear(self.attention_weights)
        _xavier_uniform_linear(self.value_proj, rngs)
        _zero_linear(self.sampling_offsets_depth, _depth_grid_bias(num_heads, num_levels, num_points))

    def _check(self, query, value, value_dpt_dist, reference_points):
        e = self.embed_dims
        if query.ndim != 3 or query.shape[-1] != e:
            raise ValueError(f"query must be (B, Q, {e}), got shape {query.shape}")
        b, q = query.shape[:2]
        if value.ndim != 3 or value.shape[0] != b or value.shape[-1] != e:
            raise ValueError(f"value must be ({b}, S, {e}) for query {query.shape}, got shape {value.shape}")
        if value_dpt_dist.ndim != 3 or value_dpt_dist.shape[:2] != value.shape[:2]:
            raise ValueError(f"value_dpt_dist must be {value.shape[:2]} + (D,), got shape {value_dpt_dist.shape}")
        if reference_points.ndim == 3:
            reference_points = reference_points[:, :, None]
        if reference_points.ndim != 4 or reference_points.shape[:2] != (b, q) or reference_points.shape[-1] != 3:
            raise ValueError(
                f"reference_points must be ({b}, {q}, Z, 3) or ({b}, {q}, 3), got {reference_points.shape}"
            )
        if self.num_points % reference_points.shape[2]:
            raise ValueError(
                f"num_points = {self.num_points} must be a multiple of the {reference_points.shape[2]} anchors "
                f"of reference_points {reference_points.shape}"
            )
        return reference_points

    def sampling(self, query, reference_points, spatial_shapes, depth: int):
        """Sampling locations ``(B, Q, heads, L, P, 3)`` and softmaxed attention weights ``(B, Q, heads, L, P)``."""
        b, q, _ = query.shape
        m, nl, p = self.num_heads, self.num_levels, self.num_points
        shapes = _static_shapes(spatial_shapes, nl)
        off = jnp.concatenate(
            [
                self.sampling_offsets(query).reshape(b, q, m, nl, p, 2),
                self.sampling_offsets_depth(query).reshape(b, q, m, nl, p, 1),
            ],
            axis=-1,
        )
        norm = np.array([[w, h, depth] for h, w in shapes], np.float32)  # (L, 3): (W, H, D)
        off = off / jnp.asarray(norm, off.dtype)[None, None, None, :, None, :]
        z = reference_points.shape[2]
        off = off.reshape(b, q, m, nl, p // z, z, 3)
        loc = (reference_points[:, :, None, None, None].astype(off.dtype) + off).reshape(b, q, m, nl, p, 3)
        attn = jax.nn.softmax(self.attention_weights(query).reshape(b, q, m, nl * p), axis=-1)
        return loc, attn.reshape(b, q, m, nl, p)

    def __call__(
        self,
        query: jax.Array,
        value: jax.Array,
        value_dpt_dist: jax.Array,
        reference_points: jax.Array,
        spatial_shapes: Sequence[tuple[int, int]],
        *,
        return_weight_update: bool = False,
    ):
        """``(B, Q, E)``; with ``return_weight_update`` also the official (unused) ``weight_update`` ``(B, Q, heads, 1)``
        ``= sum_{l, p} mean_corners(depth_score) * A``."""
        query, value, value_dpt_dist = jnp.asarray(query), jnp.asarray(value), jnp.asarray(value_dpt_dist)
        reference_points = self._check(query, value, value_dpt_dist, jnp.asarray(reference_points))
        shapes = _static_shapes(spatial_shapes, self.num_levels)
        b, s, _ = value.shape
        v = self.value_proj(value).reshape(b, s, self.num_heads, -1)
        loc, attn = self.sampling(query, reference_points, shapes, value_dpt_dist.shape[-1])
        out = dfa3d_attention(v, value_dpt_dist, shapes, loc, attn, impl=self.impl)
        if not return_weight_update:
            return out
        score = dfa3d_depth_score(value_dpt_dist, shapes, loc)
        update = jnp.sum((jnp.mean(score, -1) * attn).reshape(*attn.shape[:3], -1), -1, keepdims=True)
        return out, update


class DeformCrossAttention_DFA3D(nnx.Module):  # noqa: N801 - the official class name (conversion table)
    """The VoxFormer encoder's cross-attention wrapper (official ``DeformCrossAttention_DFA3D``), batched.

    Contract (``num_cams = 1``, the released model):

    ``__call__(query (B, Q, E), value (B, S, E), value_dpt_dist (B, S, D), reference_points_cam (B, Q, Z, 3) or
    (B, Q, 3), bev_mask (B, Q) or (B, Q, Z) bool, spatial_shapes) -> (B, Q, E)``

    * ``value`` is the camera feature map flattened row-major (``S = H * W`` per level, levels concatenated),
      with whatever embeddings the caller adds (the official transformer adds ``cams_embeds[0] +
      level_embeds[0]``); ``value_dpt_dist`` its depth distribution (softmax over ``D`` bins);
    * ``reference_points_cam`` = ``(u, v, d)`` normalised to ``[0, 1]`` (``u = u_px / W_img``, ``v = v_px / H_img``,
      ``d = (depth - 2) / 56`` in the released model);
    * a query is visible where ``bev_mask`` is True (for any of its ``Z`` anchors);
    * ``slots = where(visible, deformable_attention(...), 0) / clamp(count, 1)`` (count = 1 or 0 with one camera),
      ``y = dropout(output_proj(slots)) + query`` (dropout 0.1, active only in train mode: ``module.train()``
      and a ``dropout`` RNG stream in ``rngs``). Invisible queries therefore get ``output_proj.bias + query``.

    The official module takes ``key`` = ``value`` ``(num_cams, S, bs, E)``, ``reference_points_cam``
    ``(num_cams, bs, Q, Z, 3)``, ``bev_mask`` ``(num_cams, bs, Q, Z)`` and ``value_dpt_dist``
    ``(num_cams, bs, S, D)``, and needs ``bs == 1``; squeeze the camera axis to call this one with a batch.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_cams: int = 1,
        deformable_attention: MSDeformableAttention3D_DFA3D | None = None,
        *,
        dropout: float = 0.1,
        rngs: nnx.Rngs,
    ):
        if num_cams != 1:
            raise ValueError(f"num_cams must be 1 (the released camera model has one camera), got {num_cams}")
        if deformable_attention is None:
            deformable_attention = MSDeformableAttention3D_DFA3D(embed_dims, rngs=rngs)
        if deformable_attention.embed_dims != embed_dims:
            raise ValueError(
                f"deformable_attention has embed_dims {deformable_attention.embed_dims}, expected {embed_dims}"
            )
        self.embed_dims, self.num_cams = embed_dims, num_cams
        self.deformable_attention = deformable_attention
        self.output_proj = Linear(embed_dims, embed_dims, rngs=rngs)
        _xavier_uniform_linear(self.output_proj, rngs)
        self.dropout = nnx.Dropout(dropout, rngs=rngs)

    def __call__(
        self,
        query: jax.Array,
        value: jax.Array,
        value_dpt_dist: jax.Array,
        reference_points_cam: jax.Array,
        bev_mask: jax.Array,
        spatial_shapes: Sequence[tuple[int, int]],
    ) -> jax.Array:
        query = jnp.asarray(query)
        bev_mask = jnp.asarray(bev_mask)
        if bev_mask.dtype != jnp.bool_:
            raise ValueError(f"bev_mask must be a bool array, got dtype {bev_mask.dtype}")
        if bev_mask.ndim == 3:
            bev_mask = jnp.any(bev_mask, axis=-1)
        if bev_mask.shape != query.shape[:2]:
            raise ValueError(f"bev_mask must be {query.shape[:2]} or {query.shape[:2]} + (Z,), got {bev_mask.shape}")
        out = self.deformable_attention(query, value, value_dpt_dist, reference_points_cam, spatial_shapes)
        visible = bev_mask[..., None]
        count = jnp.maximum(visible.astype(out.dtype), 1.0)  # torch.clamp(count, min=1) with one camera
        slots = jnp.where(visible, out, jnp.zeros_like(out)) / count
        return self.dropout(self.output_proj(slots)) + query
