"""Tri-perspective-view decoupling of a voxel volume: the ``TPVDecoupleModule`` of the official SD-FPN.

torch counterpart: ``TPVDecoupleModule`` in ``mmdet3d_plugin/models/necks/spatial_deocupled_fpn_dense.py`` of the
released VoxDet code (spec ``official_voxdet.md`` §1.5, §4.4, §10.9-10.10). Channel-last throughout.

Forward, for ``x (B, X, Y, Z, C)``:

1. ``w = weights_conv(x)`` (1x1x1 Conv3d ``C -> 3``, no bias), and the dense (softmax-weighted) projection onto the
   three planes (:func:`voxdet_jax.ops.tpv.tpv_project`): channel 0 pools over Z -> ``xy (B, X, Y, C)``, channel 1
   over X -> ``yz (B, Y, Z, C)``, channel 2 over Y -> ``zx (B, X, Z, C)``. With ``adaptive_pooling=False`` the
   planes are plain means and there is no ``weights_conv`` (the official option of the same name).
2. Per plane ``P``, separate weights: ``f = ReLU(conv1x1_P(plane))`` (Conv2d ``C -> mid``, kernel ``kernel_size``,
   padding ``kernel_size // 2``, WITH bias), ``off = offset_P(f)`` (Conv2d ``mid -> 18``, 3x3, padding 1, with bias),
   ``d_P = ReLU(gn_P(defconv_P(f, off)))`` (torchvision ``DeformConv2d(mid, mid, 3, padding=1, bias=False)``: DCNv1,
   one offset group). The 2-D "height" axis is the first spatial axis of each plane (X, Y, X), "width" the second.
3. ``out = ReLU(fuse_gn(fuse_conv(d_xy + d_yz + d_zx)))`` with the planes broadcast back over the pooled axis
   (:func:`voxdet_jax.ops.tpv.tpv_broadcast_sum`), fuse_conv a 1x1x1 Conv3d ``mid -> C`` without bias.
4. Return ``x + out`` (a residual that is not in the paper).

Parameter names are the torch ones, so ``load_torch_state_dict`` fills the module from an official checkpoint.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.nn.layers import Conv, Conv2d, Conv3d, GroupNorm, assert_channels_last
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.ops.deform import deform_conv2d
from voxdet_jax.ops.tpv import tpv_broadcast_sum, tpv_project

__all__ = ["DeformConv2d", "TPVDecoupleModule"]

PLANES = ("xy", "yz", "zx")


class DeformConv2d(Conv):
    """torchvision ``ops.DeformConv2d`` (DCNv1, no mask) as a layer: ``__call__(x (B,H,W,Cin), offset) -> (B,Ho,Wo,Cout)``.

    Parameters and init as torchvision (``weight`` kaiming-uniform(a=sqrt(5)) == torch's Conv default, stored
    channel-last ``(kh, kw, Cin // groups, Cout)``; torch ``(Cout, Cin // groups, kh, kw)``; optional ``bias``), so
    the torch key layout is the one of :class:`~voxdet_jax.nn.layers.Conv`. ``offset`` is
    ``(B, Ho, Wo, 2 * offset_groups * kh * kw)`` in torchvision's channel order (dy, dx per tap, row-major taps);
    see :func:`voxdet_jax.ops.deform.deform_conv2d`.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        *,
        stride: int = 1,
        padding: int = 0,
        dilation: int = 1,
        groups: int = 1,
        offset_groups: int = 1,
        use_bias: bool = True,
        rngs: nnx.Rngs,
    ):
        super().__init__(
            in_channels,
            out_channels,
            kernel_size,
            ndim=2,
            stride=stride,
            padding=padding,
            dilation=dilation,
            groups=groups,
            use_bias=use_bias,
            init="torch",
            rngs=rngs,
        )
        self.offset_groups = offset_groups

    def __call__(self, x: jax.Array, offset: jax.Array) -> jax.Array:  # type: ignore[override]
        assert_channels_last(x, 4, self.in_channels, "DeformConv2d input x")
        k = 2 * self.offset_groups * self.kernel_size[0] * self.kernel_size[1]
        if offset.ndim != 4 or offset.shape[-1] != k or offset.shape[0] != x.shape[0]:
            raise ValueError(f"DeformConv2d offset must be (B={x.shape[0]}, Ho, Wo, {k}), got {offset.shape}")
        bias = None if self.bias is None else self.bias[...].astype(x.dtype)
        return deform_conv2d(
            x,
            offset.astype(x.dtype),
            self.weight[...].astype(x.dtype),
            bias,
            stride=self.stride,
            padding=self.padding,
            dilation=self.dilation,
            offset_groups=self.offset_groups,
        )


class TPVDecoupleModule(nnx.Module):
    """Official ``TPVDecoupleModule``: dense TPV projection, per-plane 1x1 conv + deformable conv, fuse, residual.

    Args:
      channels: ``C``, input and output channels (torch ``in_channels``).
      mid_channels: plane feature width (torch ``mid_channels``; ``None`` -> ``channels``; the SD-FPN passes
        ``int(C // tpv_down_ratio)`` = C in the released config).
      kernel_size: kernel of the ``conv1x1_*`` plane convs (padding ``kernel_size // 2``, as the SD-FPN passes;
        ``weights_conv`` is always 1x1x1, as in the official code).
      use_bias: bias of ``weights_conv`` (torch ``use_bias``; False in every released config).
      adaptive_pooling: softmax-weighted projection (True, released) or plain means (no ``weights_conv``).
      options: :class:`~voxdet_jax.nn.options.BuildOptions`: ``num_groups`` of ``gn_*`` and ``fuse_gn`` (torch
        ``gn_groups``), ``conv_impl`` of the 3-D convs. (``remat`` is applied by the caller, the SD-FPN.)
      rngs: parameter RNG.

    ``__call__(x (B, X, Y, Z, C)) -> (B, X, Y, Z, C)`` in ``x.dtype``.

    Attributes (torch names): ``weights_conv``, ``conv1x1_{xy,yz,zx}``, ``offset_{xy,yz,zx}``,
    ``defconv_{xy,yz,zx}``, ``gn_{xy,yz,zx}``, ``fuse_conv``, ``fuse_gn``. 571,958 parameters at C = 128.
    """

    def __init__(
        self,
        channels: int,
        *,
        mid_channels: int | None = None,
        kernel_size: int = 1,
        use_bias: bool = False,
        adaptive_pooling: bool = True,
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        mid = int(mid_channels or channels)
        num_groups, conv_impl = options.num_groups, options.conv_impl
        if channels <= 0 or mid <= 0:
            raise ValueError(f"channels and mid_channels must be positive, got {channels}, {mid_channels}")
        if channels % num_groups or mid % num_groups:
            raise ValueError(
                f"channels ({channels}) and mid_channels ({mid}) must be divisible by num_groups ({num_groups})"
            )
        self.channels = channels
        self.mid_channels = mid
        self.options = options
        self.adaptive_pooling = adaptive_pooling
        if adaptive_pooling:
            self.weights_conv = Conv3d(channels, 3, 1, use_bias=use_bias, impl=conv_impl, rngs=rngs)
        pad = kernel_size // 2
        for p in PLANES:
            setattr(self, f"conv1x1_{p}", Conv2d(channels, mid, kernel_size, padding=pad, rngs=rngs))
        for p in PLANES:
            setattr(self, f"offset_{p}", Conv2d(mid, 2 * 3 * 3, 3, padding=1, rngs=rngs))
        for p in PLANES:
            setattr(self, f"defconv_{p}", DeformConv2d(mid, mid, 3, padding=1, use_bias=False, rngs=rngs))
        for p in PLANES:
            setattr(self, f"gn_{p}", GroupNorm(num_groups, mid))
        self.fuse_conv = Conv3d(mid, channels, 1, use_bias=False, impl=conv_impl, rngs=rngs)
        self.fuse_gn = GroupNorm(num_groups, channels)

    def project(self, x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The three pooled planes ``xy (B,X,Y,C)``, ``yz (B,Y,Z,C)``, ``zx (B,X,Z,C)`` (torch ``DensePooling``)."""
        if self.adaptive_pooling:
            return tpv_project(x, self.weights_conv(x))
        return jnp.mean(x, axis=3), jnp.mean(x, axis=1), jnp.mean(x, axis=2)

    def plane(self, name: str, feat: jax.Array) -> jax.Array:
        """One plane's ``ReLU(gn(defconv(f, offset(f))))`` with ``f = ReLU(conv1x1(feat))``; ``(B, H, W, mid)``."""
        f = jax.nn.relu(getattr(self, f"conv1x1_{name}")(feat))
        off = getattr(self, f"offset_{name}")(f)
        g = getattr(self, f"defconv_{name}")(f, off)
        return jax.nn.relu(getattr(self, f"gn_{name}")(g))

    def __call__(self, x: jax.Array) -> jax.Array:
        assert_channels_last(x, 5, self.channels, "TPVDecoupleModule input x")
        xy, yz, zx = self.project(x)
        d_xy = self.plane("xy", xy)
        d_yz = self.plane("yz", yz)
        d_zx = self.plane("zx", zx)
        fused = tpv_broadcast_sum(d_xy, d_yz, d_zx)
        out = jax.nn.relu(self.fuse_gn(self.fuse_conv(fused)))
        return x + out.astype(x.dtype)
