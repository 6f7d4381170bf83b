"""The small U-Nets of the camera model's depth branch: ``SimpleUnet`` (2-D) and ``SimpleUnet3D``, channel-last.

torch counterpart: ``SimpleUnet`` / ``SimpleUnet3D`` in ``mmdet3d_plugin/models/img2bev/modules/
Stereo_Depth_Net_modules.py``; the stereo volume encoder uses the 2-D one on the stereo one-hot (channels = the
112 depth bins), the ``DepthAggregation`` the 3-D one on the stacked mono/stereo volume. Spec
``official_voxdet.md`` §2; fixture ``torch_official_camera/depth_net.npz`` sub-cases ``stereo/`` and ``agg/``
(README behaviour 8).

Structure (both ranks, ``c`` input channels): ``conv1`` (3x3 stride 2, c -> 2c), ``conv2`` (2c), ``conv3`` (stride 2,
2c -> 4c), ``conv4`` (4c), each ``Sequential(Sequential(conv no bias, GroupNorm(2)), ReLU)`` (the official
``convbn_2d/3d`` inside an ``nn.Sequential`` with the ReLU, hence the keys ``conv1.0.0.weight`` / ``conv1.0.1.*``);
``conv5`` / ``conv6`` = ``Sequential(ConvTranspose(3, stride 2, padding 1, output_padding 1, no bias), BatchNorm)``;
``redir1`` / ``redir2`` = ``Sequential(1x1 conv no bias, GroupNorm(2))``. Forward::

    conv5 = relu(conv5(conv4) + redir2(conv2));  out = relu(conv6(conv5) + redir1(x))

GroupNorm has 2 groups everywhere here (the official module-level ``norm_cfg``), independent of
``BuildOptions.num_groups``. The transposed convs double back exactly only when every spatial size is a multiple
of 4, which the modules check.
"""

from __future__ import annotations

import jax
from flax import nnx

from voxdet_jax.nn.layers import BatchNorm, Conv, ConvTranspose, GroupNorm, Sequential, relu
from voxdet_jax.nn.options import BuildOptions

__all__ = ["UNET_GROUPS", "SimpleUnet", "SimpleUnet3D", "convbn"]

UNET_GROUPS = 2
"""GroupNorm groups of the depth branch (official ``norm_cfg = dict(type='GN', num_groups=2)``)."""


def convbn(
    in_channels: int,
    out_channels: int,
    kernel_size: int,
    stride: int,
    pad: int,
    *,
    ndim: int,
    options: BuildOptions = BuildOptions(),
    rngs: nnx.Rngs,
) -> Sequential:
    """Official ``convbn_2d`` / ``convbn_3d``: ``Sequential(Conv (no bias, torch default init), GroupNorm(2))``.

    Despite the name there is no BatchNorm: the official ``norm_cfg`` is GN with 2 groups. A 3-D conv runs with
    ``options.conv_impl``. ``(B, *spatial, in_channels)`` -> ``(B, *spatial_out, out_channels)``.
    """
    conv = Conv(
        in_channels,
        out_channels,
        kernel_size,
        ndim=ndim,
        stride=stride,
        padding=pad,
        use_bias=False,
        impl=options.conv_impl if ndim == 3 else "xla",
        rngs=rngs,
    )
    return Sequential(conv, GroupNorm(UNET_GROUPS, out_channels))


class SimpleUnet(nnx.Module):
    """Official ``SimpleUnet`` (``ndim=2``, on ``(B, H, W, C)``) / ``SimpleUnet3D`` (``ndim=3``, on ``(B, X, Y, Z, C)``).

    Args:
      in_channels: ``c``; the bottleneck has ``4c`` channels at 1/4 resolution.
      ndim: 2 or 3.
      options: only ``conv_impl`` is used (for the 3-D convs and the phase convs of the 3-D transposed convs).

    ``x (B, *spatial, c)`` -> ``(B, *spatial, c)``; every spatial size must be a multiple of 4 (``ValueError``
    otherwise). BatchNorm (after the transposed convs) uses batch statistics in ``train()``, running ones in
    ``eval()``.
    """

    def __init__(self, in_channels: int, *, ndim: int = 2, options: BuildOptions = BuildOptions(), rngs: nnx.Rngs):
        if ndim not in (2, 3):
            raise ValueError(f"ndim must be 2 or 3, got {ndim!r}")
        c = in_channels
        self.in_channels = c
        self.ndim = ndim

        def block(cin, cout, stride):
            return Sequential(convbn(cin, cout, 3, stride, 1, ndim=ndim, options=options, rngs=rngs), relu)

        def up(cin, cout):
            deconv = ConvTranspose(
                cin,
                cout,
                3,
                ndim=ndim,
                stride=2,
                padding=1,
                output_padding=1,
                use_bias=False,
                impl=options.conv_impl if ndim == 3 else "xla",
                rngs=rngs,
            )
            return Sequential(deconv, BatchNorm(cout))

        self.conv1 = block(c, 2 * c, 2)
        self.conv2 = block(2 * c, 2 * c, 1)
        self.conv3 = block(2 * c, 4 * c, 2)
        self.conv4 = block(4 * c, 4 * c, 1)
        self.conv5 = up(4 * c, 2 * c)
        self.conv6 = up(2 * c, c)
        self.redir1 = convbn(c, c, 1, 1, 0, ndim=ndim, options=options, rngs=rngs)
        self.redir2 = convbn(2 * c, 2 * c, 1, 1, 0, ndim=ndim, options=options, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        spatial = "(B, H, W, C)" if self.ndim == 2 else "(B, X, Y, Z, C)"
        if x.ndim != self.ndim + 2 or x.shape[-1] != self.in_channels:
            raise ValueError(
                f"{type(self).__name__} expects x of shape {spatial} with C = {self.in_channels}, got {x.shape}"
            )
        if any(s % 4 for s in x.shape[1:-1]):
            raise ValueError(
                f"{type(self).__name__} needs every spatial size of x to be a multiple of 4 (two stride-2 levels "
                f"doubled back with output_padding=1), got x of shape {x.shape}"
            )
        conv1 = self.conv1(x)
        conv2 = self.conv2(conv1)
        conv3 = self.conv3(conv2)
        conv4 = self.conv4(conv3)
        conv5 = jax.nn.relu(self.conv5(conv4) + self.redir2(conv2))
        return jax.nn.relu(self.conv6(conv5) + self.redir1(x))


class SimpleUnet3D(SimpleUnet):
    """Official ``SimpleUnet3D``: :class:`SimpleUnet` with ``ndim=3`` on ``(B, X, Y, Z, C)``."""

    def __init__(self, in_channels: int, *, options: BuildOptions = BuildOptions(), rngs: nnx.Rngs):
        super().__init__(in_channels, ndim=3, options=options, rngs=rngs)
