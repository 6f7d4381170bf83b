"""Image backbone of camera VoxDet: ``CustomResNet`` = timm ``resnet50d.a1_in1k`` (ResNet-D), channel-last.

Spec: ``official_voxdet.md`` §2.2 and §10.14; fixture ``torch_official_camera/img_backbone.npz`` (README behaviour
13). The official ``CustomResNet`` (``mmdet3d_plugin/models/backbones/CustomResNet.py``) builds
``timm.create_model("resnet50d.a1_in1k", pretrained=True, drop_path_rate=0.5)`` and keeps its stem and stages under
new names: timm ``conv1`` -> ``conv1``, ``bn1`` -> ``norm1``, ``act1`` -> ``relu``, ``maxpool`` -> ``maxpool``,
``layer1..4`` -> ``res_layers.0..3`` (``fc`` and the global pool are dropped). The attribute names here are the
official ones, so its state-dict keys are this module's paths; :mod:`voxdet_jax.porting.timm` maps timm's own keys.

Architecture (timm ``ResNet(block=Bottleneck, layers=(3, 4, 6, 3), stem_width=32, stem_type="deep",
avg_down=True)``):

* deep stem ``conv1`` = ``[Conv 3x3 s2 3->w, BN, ReLU, Conv 3x3 w->w, BN, ReLU, Conv 3x3 w->2w]`` (children
  0, 1, 3, 4, 6; 2 and 5 are the parameter-free ReLUs), then ``norm1`` BN, ReLU, max-pool 3x3 s2 p1;
* stage ``s`` of ``layers[s]`` ``Bottleneck`` blocks of width ``channels[s]``, output ``4 * channels[s]``; stride
  2 in the first block of stages 1..3 (in ``conv2``, the 3x3); BatchNorm after every conv;
* ResNet-D shortcut of a stage's first block when the stride or the width changes: ``downsample = [AvgPool2d(2,
  stride, ceil_mode=True, count_include_pad=False)`` (``Identity`` at stride 1)``, Conv 1x1, BN]`` (keys
  ``downsample.1`` / ``downsample.2``);
* ``out = relu(drop_path(bn3(conv3(...))) + shortcut)``; drop path (timm ``DropPath``, per sample, scaled by
  1/keep) with timm's linear rule ``drop_path_rate * b / (total_blocks - 1)`` over the global block index ``b``
  (block 0 has none; released 0.5 * b / 15, the last block 0.5);
* every BatchNorm is trained (batch statistics and running-stat update in ``train()``, eps 1e-5, momentum 0.1).

The returned stage maps are channel-last ``(B, H/4, W/4, 4 c0)``, ``(B, H/8, W/8, 4 c1)``, ``(B, H/16, W/16,
4 c2)``, ``(B, H/32, W/32, 4 c3)`` (ceil division at each stride-2 step); released at 384x1280: ``256@96x320``,
``512@48x160``, ``1024@24x80``, ``2048@12x40``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from voxdet_jax.nn.layers import BatchNorm, Conv2d, DropPath, Sequential, assert_channels_last, maybe_remat, relu
from voxdet_jax.nn.options import BuildOptions

__all__ = [
    "Bottleneck",
    "CustomResNet",
    "avg_pool2d_ceil",
    "max_pool2d",
    "resnet_drop_path_rates",
]

RESNET50D_LAYERS = (3, 4, 6, 3)
RESNET50D_CHANNELS = (64, 128, 256, 512)
RESNET50D_STEM_WIDTH = 32
EXPANSION = 4  # timm Bottleneck.expansion


# ----------------------------------------------------------------------------------------------------------
# pooling (pure functions)


def max_pool2d(x: jax.Array, kernel_size: int = 3, stride: int = 2, padding: int = 1) -> jax.Array:
    """Max pooling over H, W with implicit ``-inf`` padding; torch ``nn.MaxPool2d(kernel_size, stride, padding)``.

    ``x (B, H, W, C)`` float -> ``(B, (H + 2p - k) // s + 1, (W + 2p - k) // s + 1, C)``, same dtype. The gradient
    goes to one maximum of each window (torch: the first; they differ only on exact ties).
    """
    chex.assert_rank(x, 4)
    k, s, p = kernel_size, stride, padding
    init = np.array(-np.inf, x.dtype)  # a concrete init selects the differentiable max-pool primitive
    return jax.lax.reduce_window(x, init, jax.lax.max, (1, k, k, 1), (1, s, s, 1), ((0, 0), (p, p), (p, p), (0, 0)))


def _ceil_pool_plan(size: int, kernel: int, stride: int) -> tuple[int, np.ndarray]:
    """torch ``ceil_mode=True`` output length (padding 0) and the valid element count of each window."""
    out = -(-(size - kernel) // stride) + 1 if size >= kernel else 1
    if (out - 1) * stride >= size:  # torch: the last window must start inside the input
        out -= 1
    starts = np.arange(out) * stride
    counts = np.minimum(starts + kernel, size) - starts
    return out, counts


def avg_pool2d_ceil(x: jax.Array, kernel_size: int = 2, stride: int = 2) -> jax.Array:
    """Average pooling with ``ceil_mode=True, count_include_pad=False`` (padding 0), the ResNet-D shortcut pool.

    torch counterpart: ``nn.AvgPool2d(kernel_size, stride, ceil_mode=True, count_include_pad=False)``. A window that
    overhangs the bottom / right border averages only its elements inside the map.
    ``x (B, H, W, C)`` float -> ``(B, Ho, Wo, C)`` with ``Ho = ceil((H - k) / s) + 1`` (for ``H >= k``), same dtype.
    """
    chex.assert_rank(x, 4)
    _, h, w, _ = x.shape
    k, s = kernel_size, stride
    ho, ch = _ceil_pool_plan(h, k, s)
    wo, cw = _ceil_pool_plan(w, k, s)
    pad_h = max((ho - 1) * s + k - h, 0)
    pad_w = max((wo - 1) * s + k - w, 0)
    xp = jnp.pad(x, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)))
    total = jax.lax.reduce_window(xp, np.array(0, x.dtype), jax.lax.add, (1, k, k, 1), (1, s, s, 1), "VALID")
    total = total[:, :ho, :wo]
    counts = (ch[:, None] * cw[None, :]).astype(np.float32)[None, :, :, None]
    return (total / jnp.asarray(counts, x.dtype)).astype(x.dtype)


@dataclass(frozen=True)
class _AvgPool:
    """The shortcut's ``nn.AvgPool2d(2, stride, ceil_mode=True, count_include_pad=False)`` (no parameters;
    hashable by value, so that it is a static part of the module's graph)."""

    stride: int

    def __call__(self, x: jax.Array) -> jax.Array:
        return avg_pool2d_ceil(x, 2, self.stride)


def _identity(x: jax.Array) -> jax.Array:
    """``nn.Identity``."""
    return x


# ----------------------------------------------------------------------------------------------------------
# blocks


def resnet_drop_path_rates(layers: Sequence[int], drop_path_rate: float) -> list[list[float]]:
    """Per-stage, per-block drop-path rates of timm's ``make_blocks``: ``rate * b / (total - 1)`` over global b.

    ``resnet_drop_path_rates((3, 4, 6, 3), 0.5)`` -> 16 rates ``0, 0.5/15, ..., 0.5`` (timm builds no DropPath
    where the rate is 0).
    """
    total = int(sum(layers))
    out, b = [], 0
    for n in layers:
        out.append([drop_path_rate * (b + i) / (total - 1) if total > 1 else 0.0 for i in range(n)])
        b += n
    return out


class Bottleneck(nnx.Module):
    """timm ``Bottleneck`` (expansion 4, cardinality 1) with the ResNet-D avg-pool shortcut.

    Args:
      inplanes: input channels.
      planes: width of the 1x1 / 3x3 convs; the output has ``4 * planes`` channels.
      stride: stride of ``conv2`` (3x3) and of the shortcut's average pool.
      downsample: build the shortcut ``[pool, Conv 1x1, BN]`` (timm: when ``stride != 1`` or
        ``inplanes != 4 * planes``); otherwise the identity shortcut.
      drop_path: drop-path rate of the residual branch (0 = identity).

    ``x (B, H, W, inplanes)`` -> ``(B, ceil(H/s), ceil(W/s), 4 * planes)``.
    Torch keys: ``conv1.weight``, ``bn1.*``, ``conv2.weight``, ``bn2.*``, ``conv3.weight``, ``bn3.*``,
    ``downsample.1.weight``, ``downsample.2.*``.
    """

    def __init__(
        self,
        inplanes: int,
        planes: int,
        *,
        stride: int = 1,
        downsample: bool = False,
        drop_path: float = 0.0,
        rngs: nnx.Rngs,
    ):
        outplanes = planes * EXPANSION
        if not downsample and (stride != 1 or inplanes != outplanes):
            raise ValueError(f"a block with stride {stride} or {inplanes}->{outplanes} channels needs a downsample")
        self.inplanes = inplanes
        kw = dict(use_bias=False, init="kaiming_fan_out", rngs=rngs)  # timm init_weights: kaiming_normal fan_out
        self.conv1 = Conv2d(inplanes, planes, 1, **kw)
        self.bn1 = BatchNorm(planes)
        self.conv2 = Conv2d(planes, planes, 3, stride=stride, padding=1, **kw)
        self.bn2 = BatchNorm(planes)
        self.conv3 = Conv2d(planes, outplanes, 1, **kw)
        self.bn3 = BatchNorm(outplanes)
        self.bn3.weight[...] = jnp.zeros_like(self.bn3.weight[...])  # timm zero_init_last
        if downsample:
            pool = _AvgPool(stride) if stride != 1 else _identity
            self.downsample = Sequential(pool, Conv2d(inplanes, outplanes, 1, **kw), BatchNorm(outplanes))
        else:
            self.downsample = None
        self.drop_path = DropPath(drop_path, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        assert_channels_last(x, 4, self.inplanes, "Bottleneck input x")
        shortcut = x if self.downsample is None else self.downsample(x)
        y = relu(self.bn1(self.conv1(x)))
        y = relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return relu(self.drop_path(y) + shortcut)


class CustomResNet(nnx.Module):
    """Official ``CustomResNet`` (timm ``resnet50d.a1_in1k``), channel-last; see the module docstring.

    Args:
      stem_width: timm ``stem_width`` (released 32; the stem outputs ``2 * stem_width`` channels).
      channels: timm ``channels``, the stage widths (released ``(64, 128, 256, 512)``; outputs 4x these).
      layers: blocks per stage (released ``(3, 4, 6, 3)``).
      in_channels: image channels (3).
      num_stages: stages kept (official ``res_layers[:num_stages]``; drop-path rates still follow all
        ``layers``, as timm builds the whole network first).
      out_indices: which stage outputs to return (released ``(0, 1, 2, 3)``).
      drop_path_rate: timm ``drop_path_rate``: 0.5 in the released model (the official constructor passes its
        default 0.5 on the ``pretrained`` path the config takes; with ``pretrained=None`` timm's default 0).
      options: :class:`~voxdet_jax.nn.options.BuildOptions`; ``remat`` recomputes each block in the backward pass
        (:func:`~voxdet_jax.nn.layers.remat_call`).

    ``x (B, H, W, in_channels)`` float (the normalised image, ``(B*N, 3, H, W)`` in torch) -> tuple of the stage
    maps of ``out_indices``, channel-last. Use ``model.eval()`` for running-stat BN and no drop path;
    ``model.train()`` (the default state) for batch-stat BN, running-stat updates and drop path (RNG stream
    ``dropout``).
    """

    def __init__(
        self,
        *,
        stem_width: int = RESNET50D_STEM_WIDTH,
        channels: Sequence[int] = RESNET50D_CHANNELS,
        layers: Sequence[int] = RESNET50D_LAYERS,
        in_channels: int = 3,
        num_stages: int = 4,
        out_indices: Sequence[int] = (0, 1, 2, 3),
        drop_path_rate: float = 0.5,
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        channels, layers, out_indices = tuple(channels), tuple(layers), tuple(out_indices)
        if len(channels) != len(layers) or not layers:
            raise ValueError(f"channels {channels} and layers {layers} must be non-empty and of the same length")
        if any(n < 1 for n in layers):
            raise ValueError(f"every stage needs at least one block, got layers={layers}")
        if not 1 <= num_stages <= len(layers):
            raise ValueError(f"num_stages must be in [1, {len(layers)}], got {num_stages}")
        if not out_indices or any(not 0 <= i < num_stages for i in out_indices):
            raise ValueError(f"out_indices must be non-empty and in [0, num_stages={num_stages}), got {out_indices}")
        self.in_channels = in_channels
        self.out_indices = out_indices
        self.options = options
        kw = dict(use_bias=False, init="kaiming_fan_out", rngs=rngs)
        s = stem_width
        self.conv1 = Sequential(
            Conv2d(in_channels, s, 3, stride=2, padding=1, **kw),
            BatchNorm(s),
            relu,
            Conv2d(s, s, 3, padding=1, **kw),
            BatchNorm(s),
            relu,
            Conv2d(s, 2 * s, 3, padding=1, **kw),
        )
        self.norm1 = BatchNorm(2 * s)
        rates = resnet_drop_path_rates(layers, drop_path_rate)
        inplanes = 2 * s
        stages = []
        for i in range(num_stages):
            planes, stride = channels[i], (1 if i == 0 else 2)
            blocks = []
            for b in range(layers[i]):
                st = stride if b == 0 else 1
                blocks.append(
                    Bottleneck(
                        inplanes,
                        planes,
                        stride=st,
                        downsample=st != 1 or inplanes != planes * EXPANSION,
                        drop_path=rates[i][b],
                        rngs=rngs,
                    )
                )
                inplanes = planes * EXPANSION
            stages.append(Sequential(*blocks))
        self.res_layers = nnx.List(stages)

    def __call__(self, x: jax.Array) -> tuple[jax.Array, ...]:
        if x.ndim != 4 or x.shape[-1] != self.in_channels or not jnp.issubdtype(x.dtype, jnp.floating):
            raise ValueError(
                f"CustomResNet input x must be a float image (B, H, W, {self.in_channels}) channel-last, "
                f"got shape {x.shape} dtype {x.dtype}"
            )
        x = relu(self.norm1(self.conv1(x)))
        x = max_pool2d(x, 3, 2, 1)
        outs = []
        for i, stage in enumerate(self.res_layers):
            for b in range(stage.num_layers):
                x = maybe_remat(stage[b], x, remat=self.options.remat)
            if i in self.out_indices:
                outs.append(x)
        return tuple(outs)
