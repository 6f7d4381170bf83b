"""The camera-aware monocular ``DepthNet`` of ``GeometryDepth_Net`` (BEVDepth style) and its blocks, channel-last.

torch counterpart: ``mmdet3d_plugin/models/img2bev/modules/Mono_DepthNet_modules.py`` of the official VoxDet code
(``Mlp``, ``SELayer``, ``_ASPPModule``, ``ASPP``, ``DepthNet``), mmdet's ``BasicBlock`` and mmcv's ``DCN``
(``DeformConv2dPack``). Spec ``official_voxdet.md`` section 2.3 and 4.8; fixture
``torch_official_camera/depth_net.npz`` sub-case ``mono/`` (README behaviour 7). Attribute names mirror the torch
tree (``reduce_conv.0.weight``, ``depth_conv.3.aspp2.atrous_conv.weight``, ``depth_conv.4.conv_offset.bias``, ...)
so that a torch state dict loads through :mod:`voxdet_jax.porting.torch_state` as a table.

Released size: ``DepthNet(512, 512, 128, 112, cam_channels=33)``, 6,122,324 parameters.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.nn.layers import BatchNorm, Conv2d, Linear, Sequential, assert_channels_last, maybe_remat, relu
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.nn.tpv import DeformConv2d

__all__ = ["ASPP", "DCN", "ASPPModule", "BasicBlock", "DepthNet", "Mlp", "SELayer"]


def _kaiming_normal_fan_in_(conv: Conv2d, rngs: nnx.Rngs) -> None:
    """torch ``kaiming_normal_(w)`` (fan_in, gain sqrt(2)): the ASPP's ``_init_weight`` of its convs."""
    fan_in = conv.weight.shape[-2] * conv.kernel_size[0] * conv.kernel_size[1]
    conv.weight[...] = math.sqrt(2.0 / fan_in) * jax.random.normal(rngs.params(), conv.weight.shape)


class Mlp(nnx.Module):
    """``Mlp``: ``fc2(drop(relu(fc1(x))))`` with dropout ``drop`` (0 in DepthNet). ``(..., in)`` -> ``(..., out)``."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int, *, drop: float = 0.0, rngs):
        self.fc1 = Linear(in_features, hidden_features, rngs=rngs)
        self.drop1 = nnx.Dropout(drop, rngs=rngs)
        self.fc2 = Linear(hidden_features, out_features, rngs=rngs)
        self.drop2 = nnx.Dropout(drop, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.drop2(self.fc2(self.drop1(jax.nn.relu(self.fc1(x)))))


class SELayer(nnx.Module):
    """Camera-aware squeeze-excitation: ``x * sigmoid(conv_expand(relu(conv_reduce(x_se))))``.

    ``x (B, H, W, C)``, ``x_se (B, 1, 1, C)`` (the Mlp output of the camera vector) -> ``(B, H, W, C)``.
    """

    def __init__(self, channels: int, *, rngs: nnx.Rngs):
        self.conv_reduce = Conv2d(channels, channels, 1, rngs=rngs)
        self.conv_expand = Conv2d(channels, channels, 1, rngs=rngs)

    def __call__(self, x: jax.Array, x_se: jax.Array) -> jax.Array:
        gate = jax.nn.sigmoid(self.conv_expand(jax.nn.relu(self.conv_reduce(x_se))))
        return x * gate.astype(x.dtype)


class BasicBlock(nnx.Module):
    """mmdet ``BasicBlock`` (expansion 1, stride 1): ``relu(bn2(conv2(relu(bn1(conv1(x))))) + downsample(x))``.

    3x3 convs without bias; ``downsample`` is a module (the DepthNet's first block: a bare ``Conv2d`` 3x3 with bias)
    or ``None`` (identity shortcut). ``(B, H, W, inplanes)`` -> ``(B, H, W, planes)``.
    """

    def __init__(self, inplanes: int, planes: int, *, downsample: nnx.Module | None = None, rngs: nnx.Rngs):
        if downsample is None and inplanes != planes:
            raise ValueError(f"BasicBlock needs a downsample when inplanes ({inplanes}) != planes ({planes})")
        self.conv1 = Conv2d(inplanes, planes, 3, padding=1, use_bias=False, rngs=rngs)
        self.bn1 = BatchNorm(planes)
        self.conv2 = Conv2d(planes, planes, 3, padding=1, use_bias=False, rngs=rngs)
        self.bn2 = BatchNorm(planes)
        self.downsample = downsample

    def __call__(self, x: jax.Array) -> jax.Array:
        out = jax.nn.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        identity = x if self.downsample is None else self.downsample(x)
        return jax.nn.relu(out + identity)


class ASPPModule(nnx.Module):
    """``_ASPPModule``: ``relu(bn(atrous_conv(x)))``, conv without bias, ``padding = dilation`` for 3x3."""

    def __init__(self, inplanes: int, planes: int, kernel_size: int, padding: int, dilation: int, *, rngs):
        self.atrous_conv = Conv2d(
            inplanes, planes, kernel_size, padding=padding, dilation=dilation, use_bias=False, rngs=rngs
        )
        _kaiming_normal_fan_in_(self.atrous_conv, rngs)
        self.bn = BatchNorm(planes)

    def __call__(self, x: jax.Array) -> jax.Array:
        return jax.nn.relu(self.bn(self.atrous_conv(x)))


def _global_avg_pool(x: jax.Array) -> jax.Array:
    """``nn.AdaptiveAvgPool2d((1, 1))``: ``(B, H, W, C)`` -> ``(B, 1, 1, C)`` (mean in float32)."""
    return jnp.mean(x.astype(jnp.float32), axis=(1, 2), keepdims=True).astype(x.dtype)


class ASPP(nnx.Module):
    """DeepLab ASPP as the official: dilations 1, 6, 12, 18 plus an image-pooling branch, 1x1 fuse, dropout 0.5.

    ``global_avg_pool`` = Sequential(pool, Conv2d 1x1 no bias, BN, ReLU); its (B, 1, 1, C) output is upsampled
    bilinearly with ``align_corners=True`` to (H, W), which from a 1x1 map is an exact broadcast. ``dropout``
    (``nnx.Dropout(0.5)``, RNG stream ``dropout``) is active in train mode only. ``(B, H, W, inplanes)`` ->
    ``(B, H, W, mid_channels)``.
    """

    def __init__(self, inplanes: int, mid_channels: int = 256, *, dropout: float = 0.5, rngs: nnx.Rngs):
        self.aspp1 = ASPPModule(inplanes, mid_channels, 1, padding=0, dilation=1, rngs=rngs)
        self.aspp2 = ASPPModule(inplanes, mid_channels, 3, padding=6, dilation=6, rngs=rngs)
        self.aspp3 = ASPPModule(inplanes, mid_channels, 3, padding=12, dilation=12, rngs=rngs)
        self.aspp4 = ASPPModule(inplanes, mid_channels, 3, padding=18, dilation=18, rngs=rngs)
        pool_conv = Conv2d(inplanes, mid_channels, 1, use_bias=False, rngs=rngs)
        _kaiming_normal_fan_in_(pool_conv, rngs)
        self.global_avg_pool = Sequential(_global_avg_pool, pool_conv, BatchNorm(mid_channels), relu)
        self.conv1 = Conv2d(5 * mid_channels, mid_channels, 1, use_bias=False, rngs=rngs)
        _kaiming_normal_fan_in_(self.conv1, rngs)
        self.bn1 = BatchNorm(mid_channels)
        self.dropout = nnx.Dropout(dropout, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        branches = [self.aspp1(x), self.aspp2(x), self.aspp3(x), self.aspp4(x)]
        branches.append(jnp.broadcast_to(self.global_avg_pool(x), branches[0].shape))
        y = jax.nn.relu(self.bn1(self.conv1(jnp.concatenate(branches, axis=-1))))
        return self.dropout(y)


class DCN(DeformConv2d):
    """mmcv ``DCN`` (``DeformConv2dPack``): a deformable conv that predicts its own offsets with ``conv_offset``.

    ``conv_offset`` = Conv2d(in, 2 * deform_groups * kh * kw, same kernel / stride / padding / dilation, bias),
    zero-initialised as mmcv's ``init_offset``; offsets in mmcv's (= torchvision's) channel order (channel
    ``2 * (i * kw + j)`` is dy, ``+1`` dx), see :func:`voxdet_jax.ops.deform.deform_conv2d`. ``weight``
    ``(kh, kw, in // groups, out)`` here, torch ``(out, in // groups, kh, kw)``, mmcv's init U(+-1/sqrt(in*kh*kw)),
    no bias. ``(B, H, W, in)`` -> ``(B, Ho, Wo, out)``.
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
        deform_groups: int = 1,
        rngs: nnx.Rngs,
    ):
        super().__init__(
            in_channels,
            out_channels,
            kernel_size,
            stride=stride,
            padding=padding,
            dilation=dilation,
            groups=groups,
            offset_groups=deform_groups,
            use_bias=False,
            rngs=rngs,
        )
        bound = 1.0 / math.sqrt(in_channels * self.kernel_size[0] * self.kernel_size[1])
        self.weight[...] = jax.random.uniform(rngs.params(), self.weight.shape, jnp.float32, -bound, bound)
        self.conv_offset = Conv2d(
            in_channels,
            2 * deform_groups * self.kernel_size[0] * self.kernel_size[1],
            kernel_size,
            stride=stride,
            padding=padding,
            dilation=dilation,
            rngs=rngs,
        )
        self.conv_offset.weight[...] = jnp.zeros_like(self.conv_offset.weight[...])
        self.conv_offset.bias[...] = jnp.zeros_like(self.conv_offset.bias[...])

    def __call__(self, x: jax.Array) -> jax.Array:  # type: ignore[override]
        return super().__call__(x, self.conv_offset(x))


class DepthNet(nnx.Module):
    """The camera-aware depth/context net: ``(x (B, H, W, in), mlp_input (B, cam)) -> (B, H, W, D + C)``.

    Args:
      in_channels, mid_channels, context_channels (C), depth_channels (D): as the official
        ``DepthNet(512, 512, 128, 112)``.
      cam_channels: length of the camera vector (33 released, :func:`voxdet_jax.ops.camera.camera_mlp_input`).
      options: :class:`~voxdet_jax.nn.options.BuildOptions`: ``dtype`` (compute dtype of the image path) and
        ``remat`` (recompute the residual blocks and the ASPP in the backward pass).

    Forward (official ``DepthNet.forward``): ``mlp = bn(mlp_input)`` (BatchNorm1d: in train mode the camera vector
    is normalised over the batch, so a batch of one raises, as torch does); ``x = reduce_conv(x)``;
    ``context = context_conv(context_se(x, context_mlp(mlp)))``; ``depth = depth_conv(depth_se(x,
    depth_mlp(mlp)))`` with ``depth_conv`` = 3 BasicBlocks (the first with a Conv2d 3x3 downsample when
    ``mid != D``), ASPP (dropout 0.5 in train mode, RNG stream ``dropout``), mmcv DCN (3x3, ``groups=4``, one
    deform group) and a 1x1 Conv2d. Returns ``concat[depth logits (D), context (C)]`` on the last axis (the
    official's channel order); the softmax over the D logits is the caller's (``GeometryDepth_Net``).

    ``mlp_input`` may also be ``(B', N, cam)`` with ``B' * N == B`` (the official ``reshape(-1, cam)``; images
    are ``B' * N`` in the batch axis of ``x``). Train / eval via ``model.train()`` / ``model.eval()``.
    """

    def __init__(
        self,
        in_channels: int,
        mid_channels: int,
        context_channels: int,
        depth_channels: int,
        cam_channels: int = 33,
        *,
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        self.in_channels = in_channels
        self.cam_channels = cam_channels
        self.options = options
        self.reduce_conv = Sequential(
            Conv2d(in_channels, mid_channels, 3, padding=1, rngs=rngs), BatchNorm(mid_channels), relu
        )
        self.context_conv = Conv2d(mid_channels, context_channels, 1, rngs=rngs)
        self.bn = BatchNorm(cam_channels)
        self.depth_mlp = Mlp(cam_channels, mid_channels, mid_channels, rngs=rngs)
        self.depth_se = SELayer(mid_channels, rngs=rngs)
        self.context_mlp = Mlp(cam_channels, mid_channels, mid_channels, rngs=rngs)
        self.context_se = SELayer(mid_channels, rngs=rngs)
        downsample = (
            Conv2d(mid_channels, depth_channels, 3, padding=1, rngs=rngs) if mid_channels != depth_channels else None
        )
        self.depth_conv = Sequential(
            BasicBlock(mid_channels, depth_channels, downsample=downsample, rngs=rngs),
            BasicBlock(depth_channels, depth_channels, rngs=rngs),
            BasicBlock(depth_channels, depth_channels, rngs=rngs),
            ASPP(depth_channels, depth_channels, rngs=rngs),
            DCN(depth_channels, depth_channels, 3, padding=1, groups=4, deform_groups=1, rngs=rngs),
            Conv2d(depth_channels, depth_channels, 1, rngs=rngs),
        )

    def __call__(self, x: jax.Array, mlp_input: jax.Array) -> jax.Array:
        assert_channels_last(x, 4, self.in_channels, "DepthNet input x")
        B = x.shape[0]
        if mlp_input.shape[-1:] != (self.cam_channels,) or math.prod(mlp_input.shape[:-1]) != B:
            raise ValueError(
                f"DepthNet: mlp_input must be (B, {self.cam_channels}) (or (B', N, {self.cam_channels}) with "
                f"B' * N = B) for x with B = {B}, got {tuple(mlp_input.shape)}"
            )
        if B == 1 and not self.bn.use_running_average:
            raise ValueError(
                "DepthNet: mlp_input has one camera vector (B = 1), but in train mode BatchNorm1d normalises it "
                "over the batch (torch: 'Expected more than 1 value per channel when training'); use eval mode "
                "or a batch of >= 2 images"
            )
        mlp = self.bn(mlp_input.reshape(B, self.cam_channels).astype(jnp.float32))
        x = x.astype(self.options.jnp_dtype)
        x = self.reduce_conv(x)
        context_se = self.context_mlp(mlp)[:, None, None, :]
        context = self.context_conv(self.context_se(x, context_se))
        depth_se = self.depth_mlp(mlp)[:, None, None, :]
        depth = self.depth_se(x, depth_se)
        for i in range(self.depth_conv.num_layers):
            layer = self.depth_conv[i]
            remat = self.options.remat and isinstance(layer, (BasicBlock, ASPP))
            depth = maybe_remat(layer, depth, remat=remat)
        return jnp.concatenate([depth, context.astype(depth.dtype)], axis=-1)
