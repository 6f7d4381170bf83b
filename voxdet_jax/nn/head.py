"""VoxDet heads: offset-guided voxel attention aggregation, the VoxDet detection head, the auxiliary OccHead.

torch counterparts (``mmdet3d_plugin/models/dense_heads/det_head.py`` / ``occ_head.py`` of the released code;
spec ``official_voxdet.md`` §1.6, §1.7, §4.5, §4.6, §10.1-10.4): ``VoxelAttentionAggregation``, ``VoxDetHead``
(forward only; its losses live in :mod:`voxdet_jax.losses`), ``OccHead``. Channel-last throughout: features
``(B, X, Y, Z, C)``, logits ``(B, X, Y, Z, num_classes)``, offsets ``(B, x, y, z, 6)`` ordered (x+, x-, y+, y-,
z+, z-).

Resolution bookkeeping (released LiDAR model): features 128x128x16, offsets and attention at 64x64x8 (a 2x2x2 mean
of the features, ``F.interpolate(scale_factor=0.5)``), logits upsampled to the label grid 256x256x32.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.choices import SAMPLERS, check_choice
from voxdet_jax.nn.layers import Conv3d, GroupNorm, Sequential, assert_channels_last, maybe_remat, relu
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.ops.aggregation import direction_attention, sample_directions
from voxdet_jax.ops.sampling import resize

__all__ = ["VoxelAttentionAggregation", "VoxDetHead", "OccHead"]

NUM_DIRECTIONS = 6


def _out_shape(out_shape: Sequence[int]) -> tuple[int, int, int]:
    s = tuple(int(v) for v in out_shape)
    if len(s) != 3 or min(s) <= 0:
        raise ValueError(f"out_shape must be 3 positive ints (X, Y, Z), got {out_shape}")
    return s  # type: ignore[return-value]


def _conv_gn_relu_conv(cin: int, mid: int, cout: int, options: BuildOptions, rngs: nnx.Rngs) -> Sequential:
    """``nn.Sequential(Conv3d(cin, mid, 3, p1, no bias), GN(num_groups, mid), ReLU, Conv3d(mid, cout, 1, no bias))``.

    Keys ``.0.weight``, ``.1.weight``, ``.1.bias``, ``.3.weight`` as torch; torch-default conv init (plain
    ``build_conv_layer``), GN weight 1 bias 0.
    """
    return Sequential(
        Conv3d(cin, mid, 3, padding=1, use_bias=False, impl=options.conv_impl, rngs=rngs),
        GroupNorm(options.num_groups, mid),
        relu,
        Conv3d(mid, cout, 1, use_bias=False, impl=options.conv_impl, rngs=rngs),
    )


class VoxelAttentionAggregation(nnx.Module):
    """Official ``VoxelAttentionAggregation``: attention over the 6 features sampled at the regressed boundaries.

    For ``x (B, X, Y, Z, C)`` (even X, Y, Z) and ``offsets (B, X/2, Y/2, Z/2, 6)`` (sigmoid outputs):

    1. ``f = resize(x, scale_factor=0.5)`` -- the 2x2x2 mean (torch ``F.interpolate(×0.5, trilinear)``);
    2. ``s = sample_directions(f, offsets, sampler)`` ``(B, 6, X/2, Y/2, Z/2, C)``: ``"official"`` reproduces
       ``generate_grid`` + ``F.grid_sample`` (axis-scrambled, spec §10.1), ``"paper"`` samples each direction's
       boundary voxel along its own axis;
    3. ``q = GN_q(Wq f)``, ``k_d = GN_k(Wk s_d)``, ``v_d = GN_v(Wv s_d)`` with the K / V GroupNorm statistics per
       (sample, direction) (torch runs them on the ``(B*6, C, ...)`` reshape);
    4. ``agg = sum_d softmax_d(<q, k_d> / sqrt(C)) v_d`` (:func:`voxdet_jax.ops.aggregation.direction_attention`);
    5. ``out = GN_o(Wo(resize(agg -> (X, Y, Z)) + x))`` -- no activation, no residual after ``Wo``.

    Args:
      channels: ``C`` (torch ``in_channels``).
      kernel_size: kernel of ``out_conv`` (padding ``kernel_size // 2``; released 1).
      use_bias: bias of the four convs (released False).
      options: :class:`~voxdet_jax.nn.options.BuildOptions` (``num_groups``, released 32; ``conv_impl``).
      rngs: parameter RNG.

    Attributes (torch names): ``{query,key,value,out}_conv``, ``{query,key,value,out}_norm``.
    ``dropout_rate`` is 0 in every released config (``nn.Identity``) and not offered.
    """

    def __init__(
        self,
        channels: int,
        *,
        kernel_size: int = 1,
        use_bias: bool = False,
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        num_groups = options.num_groups
        if channels % num_groups:
            raise ValueError(f"channels ({channels}) must be divisible by num_groups ({num_groups})")
        self.channels = channels
        self.options = options
        kw = dict(use_bias=use_bias, impl=options.conv_impl, rngs=rngs)
        self.query_conv = Conv3d(channels, channels, 1, **kw)
        self.key_conv = Conv3d(channels, channels, 1, **kw)
        self.value_conv = Conv3d(channels, channels, 1, **kw)
        self.out_conv = Conv3d(channels, channels, kernel_size, padding=kernel_size // 2, **kw)
        self.query_norm = GroupNorm(num_groups, channels)
        self.key_norm = GroupNorm(num_groups, channels)
        self.value_norm = GroupNorm(num_groups, channels)
        self.out_norm = GroupNorm(num_groups, channels)

    def __call__(self, x: jax.Array, offsets: jax.Array, *, sampler: str = "official") -> jax.Array:
        """``x (B, X, Y, Z, C)``, ``offsets (B, X/2, Y/2, Z/2, 6)`` -> ``(B, X, Y, Z, C)`` in ``x.dtype``."""
        assert_channels_last(x, 5, self.channels, "VoxelAttentionAggregation input x")
        b, nx, ny, nz, c = x.shape
        f = resize(x, scale_factor=0.5, mode="linear")
        ds = f.shape[1:4]
        if tuple(offsets.shape) != (b, *ds, NUM_DIRECTIONS):
            raise ValueError(
                f"offsets must be (B, X/2, Y/2, Z/2, 6) = {(b, *ds, NUM_DIRECTIONS)} for x {x.shape}, "
                f"got {offsets.shape}"
            )
        s = sample_directions(f, offsets, sampler=sampler)  # (B, 6, x, y, z, C)
        q = self.query_norm(self.query_conv(f))
        s_flat = s.reshape(b * NUM_DIRECTIONS, *ds, c)  # direction-major within a sample, as torch's view
        k = self.key_norm(self.key_conv(s_flat)).reshape(b, NUM_DIRECTIONS, *ds, c)
        v = self.value_norm(self.value_conv(s_flat)).reshape(b, NUM_DIRECTIONS, *ds, c)
        agg = direction_attention(q, k, v)
        up = resize(agg, size=(nx, ny, nz), mode="linear")
        return self.out_norm(self.out_conv(up.astype(x.dtype) + x))


class VoxDetHead(nnx.Module):
    """Official ``VoxDetHead`` forward (``pts_bbox_head``), with the paper's ablation switches.

    Args:
      in_channels: ``C`` of both input features (released 128).
      num_classes: output classes (torch ``out_channel``; 20 for SemanticKITTI).
      head_channels: width of the two conv branches (``None`` -> ``in_channels // 2``, the official rule; 64 at
        C = 128).
      num_inst_layer: number of :class:`VoxelAttentionAggregation` layers (``refine_conv.0..``; released 4).
      sampler: ``"official"`` (released axis-scrambled sampling) or ``"paper"`` (see
        :func:`voxdet_jax.ops.aggregation.sample_directions`); can be overridden per call.
      use_reg_branch: build the regression branch ``bbox_convs`` and return ``offsets``. ``False`` (ablation
        without the regression branch) also means no offset-guided aggregation, so it requires
        ``use_cls_aggregation=False``.
      use_cls_aggregation: build and run the ``refine_conv`` layers (``False``: ablation without the offset-guided
        classification aggregation; the offsets are still regressed and returned).
      out_shape: label grid ``(X, Y, Z)`` the logits are trilinearly upsampled to (torch ``occ_size``).
      kernel_size, use_bias: of the VAA ``out_conv`` / convs (released 1, False).
      options: :class:`~voxdet_jax.nn.options.BuildOptions`: ``num_groups`` everywhere (released 32),
        ``conv_impl`` of the 3-D convs, ``remat``: each aggregation layer recomputed in the backward pass
        (:func:`~voxdet_jax.nn.layers.remat_call`, the official ``with_cp``; same numbers, less memory). The two
        conv branches are not recomputed: their saved activations are small next to re-running a 3x3x3 conv.
      rngs: parameter RNG.

    ``__call__(cls_feat, box_feat, *, offset_scale=1.0, sampler=None)`` with both features ``(B, X, Y, Z, C)``
    (even X, Y, Z) returns ``{"logits": (B, *out_shape, num_classes), "offsets": (B, X/2, Y/2, Z/2, 6)}``
    (``offsets`` absent without the regression branch). ``offsets = sigmoid(resize(r, ×0.5))`` with
    ``r = bbox_convs.0(box_feat)`` -- the average is taken before the sigmoid; the official ``offset_scale``
    attribute is 1.0 in the shipped config and not a constructor option. The call-time ``offset_scale`` (the
    paper's alpha sweep at evaluation) multiplies the offsets used for SAMPLING only; the returned ``offsets`` (what
    the regression loss sees) are unscaled. No ``stop_gradient``: the classification loss back-propagates into the
    regression branch through the sampling positions, as in torch.

    Attributes (torch names): ``bbox_convs.0.{0,1,3}``, ``cls_convs.0.{0,1,3}``, ``refine_conv.{i}``.
    Parameters (released): 710,528.
    """

    def __init__(
        self,
        in_channels: int,
        num_classes: int,
        *,
        head_channels: int | None = None,
        num_inst_layer: int = 4,
        sampler: str = "official",
        use_reg_branch: bool = True,
        use_cls_aggregation: bool = True,
        out_shape: Sequence[int] = (256, 256, 32),
        kernel_size: int = 1,
        use_bias: bool = False,
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        check_choice("sampler", sampler, SAMPLERS)
        num_groups = options.num_groups
        if use_cls_aggregation and not use_reg_branch:
            raise ValueError(
                "use_cls_aggregation=True needs the regression branch (use_reg_branch=True): the aggregation samples "
                "at the regressed offsets"
            )
        if num_inst_layer < 0:
            raise ValueError(f"num_inst_layer must be >= 0, got {num_inst_layer}")
        mid = int(head_channels) if head_channels is not None else in_channels // 2
        if mid <= 0 or mid % num_groups:
            raise ValueError(f"head_channels ({mid}) must be positive and divisible by num_groups ({num_groups})")
        self.in_channels = in_channels
        self.num_classes = num_classes
        self.sampler = sampler
        self.out_shape = _out_shape(out_shape)
        self.use_reg_branch = use_reg_branch
        self.use_cls_aggregation = use_cls_aggregation
        self.options = options
        if use_reg_branch:
            self.bbox_convs = nnx.List([_conv_gn_relu_conv(in_channels, mid, NUM_DIRECTIONS, options, rngs)])
        self.cls_convs = nnx.List([_conv_gn_relu_conv(in_channels, mid, num_classes, options, rngs)])
        if use_cls_aggregation:
            self.refine_conv = nnx.List(
                [
                    VoxelAttentionAggregation(
                        in_channels,
                        kernel_size=kernel_size,
                        use_bias=use_bias,
                        options=options,
                        rngs=rngs,
                    )
                    for _ in range(num_inst_layer)
                ]
            )

    def regress_offsets(self, box_feat: jax.Array) -> jax.Array:
        """``sigmoid(resize(bbox_convs.0(box_feat), ×0.5))``: ``(B, X, Y, Z, C)`` -> ``(B, X/2, Y/2, Z/2, 6)``."""
        r = self.bbox_convs[0](box_feat)
        return jax.nn.sigmoid(resize(r, scale_factor=0.5, mode="linear"))

    def __call__(
        self,
        cls_feat: jax.Array,
        box_feat: jax.Array | None = None,
        *,
        offset_scale: float | jax.Array = 1.0,
        sampler: str | None = None,
    ) -> dict[str, jax.Array]:
        sampler = self.sampler if sampler is None else sampler
        check_choice("sampler", sampler, SAMPLERS)
        assert_channels_last(cls_feat, 5, self.in_channels, "VoxDetHead cls_feat")
        out: dict[str, jax.Array] = {}
        feats = cls_feat
        if self.use_reg_branch:
            if box_feat is None:
                raise ValueError("VoxDetHead with a regression branch needs box_feat (B, X, Y, Z, C)")
            assert_channels_last(box_feat, 5, self.in_channels, "VoxDetHead box_feat")
            if box_feat.shape != cls_feat.shape:
                raise ValueError(f"box_feat {box_feat.shape} must have the shape of cls_feat {cls_feat.shape}")
            if any(s % 2 for s in cls_feat.shape[1:4]):
                raise ValueError(f"VoxDetHead needs even X, Y, Z (offsets at half resolution), got {cls_feat.shape}")
            offsets = self.regress_offsets(box_feat)
            out["offsets"] = offsets
            if self.use_cls_aggregation:
                grid_offsets = offsets * jnp.asarray(offset_scale, offsets.dtype)
                for layer in self.refine_conv:
                    feats = maybe_remat(layer, feats, grid_offsets, remat=self.options.remat, sampler=sampler)
        logits = self.cls_convs[0](feats)
        out["logits"] = resize(logits, size=self.out_shape, mode="linear")
        return out


class OccHead(nnx.Module):
    """Official auxiliary ``OccHead`` (``pts_bbox_head_aux``): conv3 -> GN -> ReLU -> conv1, trilinear upsample.

    Args:
      in_channels: input channels (released 128).
      num_classes: output classes (torch ``out_channel``).
      head_channels: hidden width (``None`` -> ``in_channels // 2``, the official rule; 64 at C = 128).
      out_shape: label grid the logits are upsampled to (torch ``occ_size``).
      options: :class:`~voxdet_jax.nn.options.BuildOptions`: ``num_groups`` (released 32), ``conv_impl``,
        ``remat`` (the conv branch recomputed in the backward pass, :func:`~voxdet_jax.nn.layers.remat_call`; the
        official ``with_cp=True``).
      rngs: parameter RNG.

    ``__call__(x (B, X, Y, Z, C)) -> (B, *out_shape, num_classes)``. Attribute ``occ_convs.0.{0,1,3}``.
    Parameters (released): 222,592. The official ``with_cp`` is ``remat`` here.
    """

    def __init__(
        self,
        in_channels: int,
        num_classes: int,
        *,
        head_channels: int | None = None,
        out_shape: Sequence[int] = (256, 256, 32),
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        num_groups = options.num_groups
        mid = int(head_channels) if head_channels is not None else in_channels // 2
        if mid <= 0 or mid % num_groups:
            raise ValueError(f"head_channels ({mid}) must be positive and divisible by num_groups ({num_groups})")
        self.in_channels = in_channels
        self.num_classes = num_classes
        self.out_shape = _out_shape(out_shape)
        self.options = options
        self.occ_convs = nnx.List([_conv_gn_relu_conv(in_channels, mid, num_classes, options, rngs)])

    def __call__(self, x: jax.Array) -> jax.Array:
        assert_channels_last(x, 5, self.in_channels, "OccHead input x")
        return resize(maybe_remat(self.occ_convs[0], x, remat=self.options.remat), size=self.out_shape, mode="linear")
