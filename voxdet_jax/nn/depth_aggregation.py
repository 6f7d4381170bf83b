"""The stereo half of the camera model's depth branch: the stereo volume encoder and the mono/stereo depth fusion.

* :class:`StereoVolumeEncoder` -- 2-D conv stem + :class:`~voxdet_jax.nn.unet.SimpleUnet` + 1x1 conv on the stereo
  depth one-hot (channels = depth bins); official ``StereoVolumeEncoder`` (``GeometryDepth_Net.py``).
* :class:`ChannelAttention3D` -- official ``ChannelAttention3D`` (squeeze-excitation gate over a 3-D volume, gated
  residual ``input + layer_scale * out``).
* :class:`DepthAggregation` -- official ``DepthAggregation``: two neighbourhood cross-attentions (mono queries on
  stereo keys/values and the reverse), stacked as 2 channels of a ``(D, H, W)`` volume, 3-D stem,
  :class:`~voxdet_jax.nn.unet.SimpleUnet3D`, :class:`ChannelAttention3D`, 3-D output conv -> depth logits.

torch counterparts in ``mmdet3d_plugin/models/img2bev/modules/Stereo_Depth_Net_modules.py`` and
``GeometryDepth_Net.py``; spec ``official_voxdet.md`` §2; fixture ``torch_official_camera/depth_net.npz`` sub-cases
``stereo/`` and ``agg/`` (README behaviour 8). Channel-last: depth volumes are ``(B, H, W, D)`` maps with the depth
bins as channels; inside :class:`DepthAggregation` the 3-D volume is ``(B, D, H, W, C)`` -- torch's
``(B, C, D, H, W)`` with the channels moved last -- so the official ``Conv3d`` kernels ``(kD, kH, kW)`` convert by
the plain conv layout.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.nn.layers import Conv2d, Conv3d, GroupNorm, Sequential, maybe_remat
from voxdet_jax.nn.neighborhood_attention import Attention
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.nn.unet import UNET_GROUPS, SimpleUnet, SimpleUnet3D, convbn

__all__ = ["NA_DEPTH_CHANNELS", "ChannelAttention3D", "DepthAggregation", "StereoVolumeEncoder", "gelu"]

NA_DEPTH_CHANNELS = 112
"""The depth bins the official ``DepthAggregation`` hard-codes (``Attention(112, kernel_size=5)``)."""


def gelu(x: jax.Array) -> jax.Array:
    """``nn.GELU()``: the exact (erf) GELU."""
    return jax.nn.gelu(x, approximate=False)


class StereoVolumeEncoder(nnx.Module):
    """Official ``StereoVolumeEncoder(in_channels, out_channels)`` on the stereo one-hot, channel-last.

    ``stem`` = ``convbn_2d`` (3x3 conv no bias + GroupNorm(2)), ``Unet`` = ``Sequential(SimpleUnet(out))``,
    ``conv_out`` = 1x1 conv with bias. ``x (B, H, W, in_channels)`` -> logits ``(B, H, W, out_channels)``
    (``GeometryDepth_Net`` applies the softmax over them); ``H``, ``W`` multiples of 4.
    """

    def __init__(self, in_channels: int, out_channels: int, *, rngs: nnx.Rngs):
        self.in_channels = in_channels
        self.stem = convbn(in_channels, out_channels, 3, 1, 1, ndim=2, rngs=rngs)
        self.Unet = Sequential(SimpleUnet(out_channels, ndim=2, rngs=rngs))
        self.conv_out = Conv2d(out_channels, out_channels, 1, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != 4 or x.shape[-1] != self.in_channels:
            raise ValueError(f"StereoVolumeEncoder expects x of shape (B, H, W, {self.in_channels}), got {x.shape}")
        return self.conv_out(self.Unet(self.stem(x)))


class ChannelAttention3D(nnx.Module):
    """Official ``ChannelAttention3D(embed_dims)`` on ``(B, X, Y, Z, E)``.

    ``x = conv1(input)`` (3x3x3 conv + GELU + GroupNorm(1 group)); ``y = sigmoid(conv2(mean_xyz(x)))`` (1x1 convs
    E -> E//8 -> E, GELU after each); ``out = conv(y * x)`` (3x3x3 conv + GELU + GroupNorm(2)); returns
    ``input + layer_scale * out``. ``layer_scale`` (torch ``nn.Parameter(torch.zeros(1))``) is a parameter of this
    module itself. Same shape out.
    """

    TORCH_LAYOUT = {"layer_scale": ("layer_scale", "identity")}

    def __init__(self, embed_dims: int, *, options: BuildOptions = BuildOptions(), rngs: nnx.Rngs):
        if embed_dims < 8:
            raise ValueError(f"embed_dims must be >= 8 (the gate squeezes to embed_dims // 8), got {embed_dims}")
        e, impl = embed_dims, options.conv_impl
        self.embed_dims = e
        self.conv1 = Sequential(Conv3d(e, e, 3, padding=1, impl=impl, rngs=rngs), gelu, GroupNorm(1, e))
        self.conv2 = Sequential(Conv3d(e, e // 8, 1, rngs=rngs), gelu, Conv3d(e // 8, e, 1, rngs=rngs), gelu)
        self.conv = Sequential(Conv3d(e, e, 3, padding=1, impl=impl, rngs=rngs), gelu, GroupNorm(UNET_GROUPS, e))
        self.layer_scale = nnx.Param(jnp.zeros((1,), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != 5 or x.shape[-1] != self.embed_dims:
            raise ValueError(f"ChannelAttention3D expects x of shape (B, X, Y, Z, {self.embed_dims}), got {x.shape}")
        feat = self.conv1(x)
        gate = jax.nn.sigmoid(self.conv2(jnp.mean(feat, axis=(1, 2, 3), keepdims=True)))
        out = self.conv(gate * feat)
        return x + self.layer_scale[...].astype(x.dtype) * out


class DepthAggregation(nnx.Module):
    """Official ``DepthAggregation(embed_dims, out_channels)``: fuse the mono and stereo depth distributions.

    Attributes (official names): ``mono_stereo_attention`` / ``stereo_mono_attention`` (the NA ``Attention(112,
    kernel_size=5)`` wrapper, ``gamma * proj(NA(q, kv)) + kv``), ``stem`` (Conv3d 2 -> E, bias), ``UNet_3D``
    (:class:`~voxdet_jax.nn.unet.SimpleUnet3D`), ``channel_attention`` (:class:`ChannelAttention3D`),
    ``out_conv`` (Conv3d E -> out_channels, bias).

    Call ``(depth_mono, depth_stereo)``, both ``(B, H, W, 112)`` (probabilities over the depth bins) -> logits
    ``(B, H, W, 112)`` for ``out_channels == 1`` (torch's ``squeeze(1)``), else ``(B, H, W, 112, out_channels)``.
    NB the official ``forward(depth_stereo, depth_mono)`` takes them the other way round; here they are named
    arguments of the same meaning: ``ms = mono_stereo_attention(q=mono, kv=stereo)``,
    ``sm = stereo_mono_attention(q=stereo, kv=mono)``, stacked ``[ms, sm]`` as channels 0, 1 of the
    ``(B, D, H, W, 2)`` volume; ``relu(stem)``, ``UNet_3D``, ``channel_attention``, ``out_conv``.
    ``D`` must be 112 (hard-coded attention width); ``H``, ``W`` multiples of 4 (the U-Net) and >= 5 (the NA
    window); ``ValueError`` otherwise. ``options.remat`` recomputes the 3-D U-Net's and the channel attention's
    activations in the backward pass (the ``(B, 112, H, W, E)`` volumes dominate the branch's memory);
    ``options.conv_impl`` picks the 3-D conv implementation.
    """

    def __init__(
        self,
        embed_dims: int = 32,
        out_channels: int = 1,
        *,
        kernel_size: int = 5,
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        d, impl = NA_DEPTH_CHANNELS, options.conv_impl
        self.embed_dims = embed_dims
        self.out_channels = out_channels
        self.remat = options.remat
        self.stem = Conv3d(2, embed_dims, 3, padding=1, impl=impl, rngs=rngs)
        self.mono_stereo_attention = Attention(d, kernel_size=kernel_size, rngs=rngs)
        self.stereo_mono_attention = Attention(d, kernel_size=kernel_size, rngs=rngs)
        self.UNet_3D = SimpleUnet3D(embed_dims, options=options, rngs=rngs)
        self.channel_attention = ChannelAttention3D(embed_dims, options=options, rngs=rngs)
        self.out_conv = Conv3d(embed_dims, out_channels, 3, padding=1, impl=impl, rngs=rngs)

    def __call__(self, depth_mono: jax.Array, depth_stereo: jax.Array) -> jax.Array:
        d = NA_DEPTH_CHANNELS
        for name, v in (("depth_mono", depth_mono), ("depth_stereo", depth_stereo)):
            if v.ndim != 4 or v.shape[-1] != d:
                raise ValueError(
                    f"{name} must have shape (B, H, W, {d}) (the hard-coded 112 depth bins), got {v.shape}"
                )
        if depth_mono.shape != depth_stereo.shape:
            raise ValueError(
                f"depth_mono and depth_stereo must have the same shape, got {depth_mono.shape} and {depth_stereo.shape}"
            )
        ms = self.mono_stereo_attention(depth_mono, depth_stereo)
        sm = self.stereo_mono_attention(depth_stereo, depth_mono)
        feat = jnp.stack([ms, sm], axis=-1)  # (B, H, W, D, 2)
        feat = jnp.transpose(feat, (0, 3, 1, 2, 4))  # (B, D, H, W, 2): torch (B, 2, D, H, W) channel-last
        feat = jax.nn.relu(self.stem(feat))
        feat = maybe_remat(self.UNet_3D, feat, remat=self.remat)
        feat = maybe_remat(self.channel_attention, feat, remat=self.remat)
        out = jnp.transpose(self.out_conv(feat), (0, 2, 3, 1, 4))  # (B, H, W, D, out_channels)
        return out[..., 0] if self.out_channels == 1 else out
