"""The camera model's VoxFormer head: voxel queries from the LSS volume, refined by 3 DFA3D cross-attention layers.

torch counterpart: ``VoxFormerHeadCrossAttention`` (the detector's ``VoxFormer_head``) with
``PerceptionTransformer_DFA3D`` -> ``VoxFormerEncoder_DFA3D`` -> ``VoxFormerLayer`` (official VoxDet,
``mmdet3d_plugin/models/img2bev``; spec ``official_voxdet.md`` section 2.6; fixture
``torch_official_camera/voxformer_head.npz``, README behaviours 1, 2, 3, 5). Attribute names mirror the torch
module tree, so the state-dict keys are ``cross_transformer.{level_embeds, cams_embeds}``,
``cross_transformer.encoder.layers.{i}.{attentions.0.*, norms.{0,1}, ffns.0.layers.{0.0,1}}``,
``mlp_lss.{0,1,3}``, ``mlp_prior.{0,1,3}`` and the buffers ``image_grid``, ``vox_coords``, ``ref_3d``.

Batched, where torch is not: the official head runs per sample (``PerceptionTransformer_DFA3D`` asserts bs == 1,
the detector loops over the batch) and gathers the proposal voxels into a query list of varying length. Here every
one of the ``X * Y * Z`` voxels is a query slot in every sample, and masks select: the attention sees the
visibility mask AND the proposal mask (a slot that is not a query is treated like an invisible query, so its
sampling never runs on garbage), and the output takes the encoder result at proposal voxels and
``mlp_prior(mlp_lss(lss))`` elsewhere. Cross-attention, LayerNorm and the FFN act on each query on its own (the
encoder has no self-attention), so a slot never influences another: the numbers at the query voxels are the
per-sample torch numbers, and varying proposal counts never change a shape (no recompilation). The cost is the
encoder running on all voxels instead of the proposal ones.

Static query capacity (``max_queries = K``, opt-in; ``None`` keeps the all-voxel slots above): each sample's
query voxels are gathered into ``K`` slots (:func:`~voxdet_jax.ops.voxformer.gather_query_slots`, in the voxel order; slots past the
sample's count are padding, invisible, and dropped on the way back), the encoder runs on ``(B, K)`` queries --
what torch computes, at the cost of the proposals rather than of every voxel -- and the results are scattered back
into ``(B, X*Y*Z)``. If any sample of the batch has more than ``K`` query voxels (a sample on the ``sum < 2``
fallback has ``X*Y*Z``), the whole batch takes the all-voxel path instead: ``lax.cond`` (``nnx.cond``) on the
batch maximum, both branches compiled once, so the result is exact either way, no query is ever dropped and a
varying count never recompiles. Under ``jax.vmap`` over the head a batched predicate turns the cond into a
select that runs BOTH branches (JAX's documented ``lax.cond`` batching rule): call the head batched, not vmapped.
Under sharding (``jit`` with a sharded batch) the predicate is a global reduction and the cond is one program for
all devices, as JAX documents for ``lax.cond``. In train mode the dropout masks are drawn per slot, so the two
paths draw different (identically distributed) masks; in eval mode they agree to float rounding.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.choices import FIDELITIES, check_choice
from voxdet_jax.nn.dfa3d_attention import DeformCrossAttention_DFA3D, MSDeformableAttention3D_DFA3D
from voxdet_jax.nn.layers import Frozen, LayerNorm, Linear, Sequential, relu
from voxdet_jax.ops.lss import create_image_grid
from voxdet_jax.ops.voxformer import gather_query_slots, point_sampling, voxel_indices

__all__ = [
    "FFN",
    "PerceptionTransformer_DFA3D",
    "VoxFormerEncoder_DFA3D",
    "VoxFormerHeadCrossAttention",
    "VoxFormerLayer",
]

SEMANTICKITTI_PC_RANGE = (0.0, -25.6, -2.0, 51.2, 25.6, 4.4)


def leaky_relu(x: jax.Array) -> jax.Array:
    """``nn.LeakyReLU()`` (negative slope 0.01)."""
    return jax.nn.leaky_relu(x, 0.01)


def _mlp(in_dims: int, hidden: int, out_dims: int, rngs: nnx.Rngs) -> Sequential:
    """``nn.Sequential(Linear, LayerNorm, LeakyReLU, Linear)`` -- the head's ``mlp_lss`` / ``mlp_prior``."""
    return Sequential(
        Linear(in_dims, hidden, rngs=rngs), LayerNorm(hidden), leaky_relu, Linear(hidden, out_dims, rngs=rngs)
    )


class FFN(nnx.Module):
    """mmcv ``FFN`` (num_fcs 2, ReLU, ``add_identity``): ``x + Drop(Linear(Drop(ReLU(Linear(x)))))``.

    Keys ``layers.0.0`` (E -> F) and ``layers.1`` (F -> E); dropout ``ffn_drop`` after the ReLU and after the second
    linear (train mode only), the residual inside. ``x (..., E)`` -> ``(..., E)``.
    """

    def __init__(self, embed_dims: int, feedforward_channels: int, *, ffn_drop: float = 0.0, rngs: nnx.Rngs):
        self.layers = Sequential(
            Sequential(Linear(embed_dims, feedforward_channels, rngs=rngs), relu, nnx.Dropout(ffn_drop, rngs=rngs)),
            Linear(feedforward_channels, embed_dims, rngs=rngs),
            nnx.Dropout(ffn_drop, rngs=rngs),
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        return x + self.layers(x)


class VoxFormerLayer(nnx.Module):
    """One encoder layer, post-norm ``('cross_attn', 'norm', 'ffn', 'norm')``: ``q = LN(attn(q)); q = LN(FFN(q))``.

    ``attentions.0`` is :class:`~voxdet_jax.nn.dfa3d_attention.DeformCrossAttention_DFA3D` (its residual and
    dropout inside), ``ffns.0`` the FFN ``E -> 2E -> E`` (the deprecated layer kwargs ``feedforward_channels`` and
    ``ffn_dropout=0.1`` of the released config override ``ffn_cfgs``' 1024 / 0, behaviour 5), ``norms.{0,1}``
    LayerNorm eps 1e-5. torch counterpart: ``VoxFormerLayer`` (``MyCustomBaseTransformerLayer``, pre_norm False).
    """

    def __init__(
        self,
        embed_dims: int,
        *,
        num_cams: int = 1,
        num_heads: int = 8,
        num_levels: int = 1,
        num_points: int = 8,
        feedforward_channels: int | None = None,
        dropout: float = 0.1,
        ffn_dropout: float = 0.1,
        rngs: nnx.Rngs,
    ):
        attn = MSDeformableAttention3D_DFA3D(
            embed_dims, num_heads=num_heads, num_levels=num_levels, num_points=num_points, rngs=rngs
        )
        self.attentions = nnx.List(
            [
                DeformCrossAttention_DFA3D(
                    embed_dims, num_cams=num_cams, dropout=dropout, deformable_attention=attn, rngs=rngs
                )
            ]
        )
        self.norms = nnx.List([LayerNorm(embed_dims), LayerNorm(embed_dims)])
        ffc = 2 * embed_dims if feedforward_channels is None else feedforward_channels
        self.ffns = nnx.List([FFN(embed_dims, ffc, ffn_drop=ffn_dropout, rngs=rngs)])

    def __call__(self, query, value, value_dpt_dist, reference_points_cam, bev_mask, spatial_shapes):
        q = self.attentions[0](
            query,
            value,
            value_dpt_dist=value_dpt_dist,
            reference_points_cam=reference_points_cam,
            bev_mask=bev_mask,
            spatial_shapes=spatial_shapes,
        )
        q = self.norms[0](q)
        return self.norms[1](self.ffns[0](q))


class VoxFormerEncoder_DFA3D(nnx.Module):
    """``num_layers`` :class:`VoxFormerLayer` in sequence (``layers.{i}``), the encoder output that of the last.

    The reference-point projection (``point_sampling``) lives in :func:`voxdet_jax.ops.voxformer.point_sampling`
    and is run once by :class:`PerceptionTransformer_DFA3D`. torch counterpart: ``VoxFormerEncoder_DFA3D``
    (return_intermediate False).
    """

    def __init__(self, embed_dims: int, *, num_layers: int = 3, rngs: nnx.Rngs, **layer_kwargs):
        self.layers = nnx.List([VoxFormerLayer(embed_dims, rngs=rngs, **layer_kwargs) for _ in range(num_layers)])

    def __call__(
        self, query, value, value_dpt_dist, reference_points_cam, bev_mask, spatial_shapes, return_intermediate=False
    ):
        """``query (B, Q, E)`` -> ``(B, Q, E)``, or ``(num_layers, B, Q, E)`` (every layer's output) with
        ``return_intermediate`` (static). The other arguments go to every layer's cross-attention."""
        outs = []
        for layer in self.layers:
            query = layer(query, value, value_dpt_dist, reference_points_cam, bev_mask, spatial_shapes)
            outs.append(query)
        return jnp.stack(outs) if return_intermediate else query


class PerceptionTransformer_DFA3D(nnx.Module):
    """``level_embeds (4, E)``, ``cams_embeds (num_cams, E)`` and the encoder; adds the embeddings to the value.

    ``value = context + cams_embeds[cam] + level_embeds[0]`` (behaviour 2: the value only, no query position).

    Init of the embeddings: the official module creates both with ``torch.Tensor(...)`` and never calls its
    ``init_weights`` (spec open question 2), so a fresh torch model holds whatever memory it got. We use what that
    ``init_weights`` would apply, ``normal_`` = N(0, 1) (BEVFormer's PerceptionTransformer): it is the code's evident
    intent and the spec's recommendation. Zeros (the neutral choice) or N(0, 0.02) would also train -- with one level
    and one camera the two vectors only add one constant vector to every value token, i.e. a bias ``W e`` in front
    of ``value_proj`` -- but they would make a fresh port a different model from the intended one, with nothing to
    gain. Converted checkpoints carry their values (the fixtures' 0.5 N(0, 1) included).
    """

    TORCH_LAYOUT = {
        "level_embeds": ("level_embeds", "identity"),
        "cams_embeds": ("cams_embeds", "identity"),
    }

    def __init__(
        self,
        embed_dims: int,
        *,
        num_feature_levels: int = 4,
        num_cams: int = 1,
        num_layers: int = 3,
        rngs: nnx.Rngs,
        **layer_kwargs,
    ):
        self.embed_dims = embed_dims
        self.num_cams = num_cams
        key_l, key_c = jax.random.split(rngs.params())
        self.level_embeds = nnx.Param(jax.random.normal(key_l, (num_feature_levels, embed_dims), jnp.float32))
        self.cams_embeds = nnx.Param(jax.random.normal(key_c, (num_cams, embed_dims), jnp.float32))
        self.encoder = VoxFormerEncoder_DFA3D(
            embed_dims, num_layers=num_layers, num_cams=num_cams, rngs=rngs, **layer_kwargs
        )

    def __call__(self, query, context, depth, reference_points_cam, bev_mask, return_intermediate=False):
        """Encoder output for every query slot.

        Args:
          query: ``(B, Q, E)`` voxel queries.
          context: ``(B, N, H_f, W_f, E)`` image features (one level; torch ``mlvl_feats[0] (B, N, E, H, W)``).
          depth: ``(B, N, H_f, W_f, D)`` depth distributions (torch ``mlvl_dpt_dists[0] (B, N, D, H, W)``).
          reference_points_cam: ``(B, N, Q, 3)`` from :func:`~voxdet_jax.ops.voxformer.point_sampling`.
          bev_mask: ``(B, N, Q)`` bool (visible and a query).

        Returns ``(B, Q, E)`` (``(num_layers, B, Q, E)`` with ``return_intermediate``).
        """
        B, N, H, W, E = context.shape
        if N != 1:  # DeformCrossAttention_DFA3D (num_cams = 1) refuses more at construction
            raise ValueError(f"context must hold one camera, (B, 1, H_f, W_f, E), got {context.shape}")
        value = (
            context[:, 0]
            + self.cams_embeds[...][0].astype(context.dtype)
            + self.level_embeds[...][0].astype(context.dtype)
        )
        value = value.reshape(B, H * W, E)
        dpt = depth[:, 0].reshape(B, H * W, depth.shape[-1])
        reference_points_cam, bev_mask = reference_points_cam[:, 0], bev_mask[:, 0]
        return self.encoder(query, value, dpt, reference_points_cam, bev_mask, ((H, W),), return_intermediate)


def _encode_all(transformer, queries, context, depth, points, visible, is_query, return_intermediate):
    """The encoder on every voxel slot; non-query slots are masked out of the attention like invisible queries."""
    bev_mask = visible & is_query[:, None, :]
    return transformer(queries, context, depth, points, bev_mask, return_intermediate)  # f32 points


def _encode_capped(transformer, capacity, queries, context, depth, points, visible, is_query, return_intermediate):
    """The encoder on the first ``capacity`` query voxels of each sample, scattered back into ``(B, Q, E)`` (0 at
    the other voxels; with ``return_intermediate`` ``(num_layers, B, Q, E)``)."""
    B, Q, E = queries.shape
    index, valid = gather_query_slots(is_query, capacity)
    take = jnp.minimum(index, Q - 1)  # padding slots read a real voxel (finite numbers) and are masked out
    q_k = jnp.take_along_axis(queries, take[..., None], axis=1)
    points_k = jnp.take_along_axis(points, take[:, None, :, None], axis=2)
    bev_mask = jnp.take_along_axis(visible, take[:, None, :], axis=2) & valid[:, None, :]
    seed_k = transformer(q_k, context, depth, points_k, bev_mask, return_intermediate)
    rows = jnp.arange(B)[:, None]
    if return_intermediate:
        seed = jnp.zeros((seed_k.shape[0], B, Q, E), seed_k.dtype)
        return seed.at[:, rows, index].set(seed_k, mode="drop")
    return jnp.zeros((B, Q, E), seed_k.dtype).at[rows, index].set(seed_k, mode="drop")


def _cond_encode(transformer, capped, capacity, args, return_intermediate):
    """``lax.cond(capped, _encode_capped, _encode_all)`` with the transformer's state threaded through.

    Memory: differentiated, a ``lax.cond`` keeps the residuals of BOTH branches (the untaken one's as zeros), so
    the all-voxel branch is rematerialised (``jax.checkpoint``: it saves only its inputs and recomputes its forward
    in the backward pass). The capped branch, the common one, keeps its K-slot residuals and runs at full speed;
    the fallback costs one extra encoder forward over ``max_queries=None`` in training, with the same peak.

    The only state the encoder changes is its dropout RNG streams (train mode); they go through the cond and are
    written back (both branches call every dropout once, so the states have one structure). In eval mode nothing
    is written back. (``nnx.cond`` writes every variable back, which fails for a module merged inside a
    ``jax.grad`` of a ``jax.jit``: "Cannot mutate RngCount from a different trace level".)
    """
    graphdef, rng_state, rest = nnx.split(transformer, nnx.RngState, ...)
    training = any(
        isinstance(m, nnx.Dropout) and not m.deterministic and m.rate > 0 for _, m in nnx.iter_graph(transformer)
    )

    def branch(fn):
        def run(rng_state, rest, *a):
            t = nnx.merge(graphdef, rng_state, rest)
            out = fn(t, *a)
            return out, nnx.state(t, nnx.RngState)

        return run

    seed, new_rng = jax.lax.cond(
        capped,
        branch(lambda t, *a: _encode_capped(t, capacity, *a, return_intermediate)),
        jax.checkpoint(branch(lambda t, *a: _encode_all(t, *a, return_intermediate))),
        rng_state,
        rest,
        *args,
    )
    if training:
        nnx.update(transformer, new_rng)
    return seed


class VoxFormerHeadCrossAttention(nnx.Module):
    """The camera model's ``VoxFormer_head``: LSS volume + proposal + image features -> voxel features.

    Args:
      volume_shape: ``(X, Y, Z)`` voxel grid (released ``(128, 128, 16)``; torch ``volume_h, volume_w, volume_z``).
      input_size: ``(H_img, W_img)`` of the network input (released ``(384, 1280)``).
      pc_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` (released ``[0, -25.6, -2, 51.2, 25.6, 4.4]``).
      embed_dims: channels (released 128).
      num_layers, num_heads, num_levels, num_points: encoder / DFA3D sizes (released 3, 8, 1, 8).
      num_cams: cameras (1).
      d_bound: the encoder's depth normalisation ``(d_min, d_max)``, default ``(2, 58)`` (behaviour 3).
      fidelity: ``"official"`` (released visibility mask with the view bug) or ``"paper"``; see
        :func:`~voxdet_jax.ops.voxformer.point_sampling`.
      dropout: attention-output and FFN dropout (0.1, train mode only).
      max_queries: static query capacity ``K`` per sample (see the module docstring), or ``None`` (default): every
        voxel is a query slot. A batch whose samples all have at most ``K`` query voxels runs the encoder on
        ``K`` slots per sample; otherwise the all-voxel path runs. Exact either way. ``K >= X*Y*Z`` is the same
        as ``None``. The released size with ~10 % proposals: ``K = 32768`` of 262,144 voxels.

    Buffers (:class:`~voxdet_jax.nn.layers.Frozen`, torch ``register_buffer``; in the state dict, not parameters):
    ``vox_coords (X*Y*Z, 4)`` int32 (int64 in torch), ``ref_3d (X*Y*Z, 3)``, ``image_grid (1, H_img, W_img, 2)``
    (torch ``(1, 2, H_img, W_img)``, unused by the forward as in torch). The forward reads ``ref_3d`` (as torch does,
    so a converted checkpoint's values act); ``vox_coords[:, 3]`` is the identity permutation of the voxel order
    and is not needed by the batched formulation.
    """

    TORCH_LAYOUT = {
        "image_grid": ("image_grid", "channels_last"),
        "vox_coords": ("vox_coords", "identity"),
        "ref_3d": ("ref_3d", "identity"),
    }

    def __init__(
        self,
        volume_shape: Sequence[int] = (128, 128, 16),
        input_size: Sequence[int] = (384, 1280),
        pc_range: Sequence[float] = SEMANTICKITTI_PC_RANGE,
        embed_dims: int = 128,
        *,
        num_layers: int = 3,
        num_heads: int = 8,
        num_levels: int = 1,
        num_points: int = 8,
        num_cams: int = 1,
        d_bound: Sequence[float] = (2.0, 58.0),
        fidelity: str = "official",
        dropout: float = 0.1,
        max_queries: int | None = None,
        rngs: nnx.Rngs,
    ):
        check_choice("fidelity", fidelity, FIDELITIES)
        if max_queries is not None and (
            isinstance(max_queries, bool) or not isinstance(max_queries, int) or max_queries < 1
        ):
            raise ValueError(f"max_queries must be a positive int or None, got {max_queries!r}")
        if len(pc_range) != 6:
            raise ValueError(f"pc_range must have 6 values, got {tuple(pc_range)}")
        self.volume_shape = tuple(int(s) for s in volume_shape)
        self.input_size = tuple(int(s) for s in input_size)
        self.pc_range = tuple(float(v) for v in pc_range)
        self.d_bound = tuple(float(v) for v in d_bound)
        self.embed_dims = embed_dims
        self.num_cams = num_cams
        self.fidelity = fidelity
        n_voxels = self.volume_shape[0] * self.volume_shape[1] * self.volume_shape[2]
        self.max_queries = None if max_queries is None or max_queries >= n_voxels else int(max_queries)
        vox_coords, ref_3d = voxel_indices(self.volume_shape)
        self.image_grid = Frozen(jnp.asarray(create_image_grid(self.input_size))[None])
        self.vox_coords = Frozen(jnp.asarray(vox_coords))
        self.ref_3d = Frozen(jnp.asarray(ref_3d))
        self.cross_transformer = PerceptionTransformer_DFA3D(
            embed_dims,
            num_cams=num_cams,
            num_layers=num_layers,
            num_heads=num_heads,
            num_levels=num_levels,
            num_points=num_points,
            feedforward_channels=2 * embed_dims,
            dropout=dropout,
            ffn_dropout=dropout,
            rngs=rngs,
        )
        self.mlp_lss = _mlp(embed_dims, embed_dims, embed_dims, rngs)
        self.mlp_prior = _mlp(embed_dims, embed_dims // 2, embed_dims, rngs)

    def query_mask(self, proposal: jax.Array) -> jax.Array:
        """``(B, X, Y, Z[, 1])`` proposal -> ``(B, X*Y*Z)`` bool: the voxels that are queries (proposal > 0), or
        every voxel of a sample whose proposal sums to less than 2 (the official fallback, per sample)."""
        B = proposal.shape[0]
        p = proposal.reshape(B, -1)
        few = jnp.sum(p.astype(jnp.float32), axis=-1, keepdims=True) < 2
        return (p > 0) | few

    def __call__(
        self,
        context: jax.Array,
        depth: jax.Array,
        lss_volume: jax.Array,
        proposal: jax.Array,
        cam_params: Sequence[jax.Array],
    ) -> jax.Array:
        """Voxel features ``(B, X, Y, Z, E)``: :meth:`features` ``["vox_feats"]``."""
        return self.features(context, depth, lss_volume, proposal, cam_params)["vox_feats"]

    def features(
        self,
        context: jax.Array,
        depth: jax.Array,
        lss_volume: jax.Array,
        proposal: jax.Array,
        cam_params: Sequence[jax.Array],
        *,
        return_intermediate: bool = False,
    ) -> dict[str, jax.Array]:
        """The forward pass with its intermediates (for layer-by-layer comparisons with torch).

        Args:
          context: ``(B, N, H_f, W_f, E)`` image features (torch ``mlvl_feats[0] (B, N, E, H_f, W_f)``).
          depth: ``(B, N, H_f, W_f, D)`` per-pixel depth distributions (torch ``mlvl_dpt_dists[0]``, i.e. the
            depth net's ``(B, D, H_f, W_f)`` with a camera axis).
          lss_volume: ``(B, X, Y, Z, E)`` the lifted volume (torch ``(B, E, X, Y, Z)``).
          proposal: ``(B, X, Y, Z)`` or ``(B, X, Y, Z, 1)`` 0/1 voxel proposal (torch ``(B, 1, X, Y, Z)``).
          cam_params: ``(rots (B, N, 3, 3), trans (B, N, 3), intrins (B, N, 4, 4), post_rots (B, N, 3, 3),
            post_trans (B, N, 3), bda (B, 4, 4))`` in the official order.

        Returns a dict: ``vox_feats (B, X, Y, Z, E)`` (the output); ``queries (B, X*Y*Z, E)`` (``mlp_lss`` of
        the volume, torch ``mid/mlp_lss:out``); ``is_query (B, X*Y*Z)`` bool (the proposal voxels after the
        fallback); ``reference_points_cam (B, N, X*Y*Z, 3)`` and ``visible (B, N, X*Y*Z)`` (point_sampling of
        every voxel); ``seed (B, X*Y*Z, E)`` (the encoder output, meaningful at query voxels only: elsewhere the
        all-voxel path leaves a non-query slot's output, the capped path 0; with ``return_intermediate``
        ``(num_layers, B, X*Y*Z, E)``, every layer's); ``prior (B, X*Y*Z, E)`` (``mlp_prior(queries)``, used at
        the other voxels); ``capped ()`` bool (whether the encoder ran on the ``max_queries`` slots).

        torch counterpart: ``VoxFormerHeadCrossAttention.forward`` called once per sample by ``VoxDet``.
        """
        X, Y, Z = self.volume_shape
        E = self.embed_dims
        if lss_volume.ndim != 5 or lss_volume.shape[1:] != (X, Y, Z, E):
            raise ValueError(f"lss_volume must have shape (B, {X}, {Y}, {Z}, {E}), got {tuple(lss_volume.shape)}")
        B = lss_volume.shape[0]
        if proposal.shape not in ((B, X, Y, Z), (B, X, Y, Z, 1)):
            raise ValueError(f"proposal must have shape ({B}, {X}, {Y}, {Z}) or (..., 1), got {tuple(proposal.shape)}")
        if context.ndim != 5 or context.shape[0] != B or context.shape[1] != self.num_cams or context.shape[-1] != E:
            raise ValueError(
                f"context must have shape ({B}, {self.num_cams}, H_f, W_f, {E}), got {tuple(context.shape)}"
            )
        if depth.ndim != 5 or depth.shape[:4] != context.shape[:4]:
            raise ValueError(
                f"depth must have shape {tuple(context.shape[:4])} + (D,) (the context's feature map), "
                f"got {tuple(depth.shape)}"
            )
        if len(cam_params) != 6:
            raise ValueError(
                f"cam_params must be (rots, trans, intrins, post_rots, post_trans, bda), got {len(cam_params)} arrays"
            )
        points, visible = point_sampling(
            self.ref_3d[...],
            *cam_params,
            pc_range=self.pc_range,
            input_size=self.input_size,
            d_bound=self.d_bound,
            fidelity=self.fidelity,
        )  # first: it validates the camera parameters
        queries = self.mlp_lss(lss_volume.reshape(B, X * Y * Z, E))
        is_query = self.query_mask(proposal)
        args = (queries, context, depth, points, visible, is_query)
        ri = return_intermediate
        if self.max_queries is None:
            capped = jnp.asarray(False)
            seed = _encode_all(self.cross_transformer, *args, ri)
        else:
            K = self.max_queries
            capped = jnp.max(jnp.sum(is_query, axis=-1)) <= K
            seed = _cond_encode(self.cross_transformer, capped, K, args, ri)
        prior = self.mlp_prior(queries)
        out = jnp.where(is_query[..., None], seed[-1] if return_intermediate else seed, prior)
        return {
            "vox_feats": out.reshape(B, X, Y, Z, E),
            "queries": queries,
            "is_query": is_query,
            "reference_points_cam": points,
            "visible": visible,
            "seed": seed,
            "prior": prior,
            "capped": capped,
        }
