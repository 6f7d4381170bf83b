"""3-D residual backbone of VoxDet: ``BasicBlock3D`` and ``ResNet3D`` (official ``CustomResNet3D``).

Spec: ``official_voxdet.md`` §1.3, §1.5, §4.2, §10.16. Channel-last ``(B, X, Y, Z, C)``.

Official quirks reproduced here:

* the two convolutions inside a block are ALWAYS ``ConvModule(Conv3d 3x3x3, BN3d)`` (``conv1`` with ReLU,
  ``conv2`` without), whatever ``norm`` says; ``norm`` only selects the per-stage downsample's norm
  (``"bn"`` for the LiDAR ``voxel_backbone``, ``"gn"`` for the occupancy encoder's ``local_encoder_backbone``);
* the FIRST block of every stage has a downsample ``ConvModule(Conv3d 3x3x3, stride s, norm, no act)`` -- also
  stage 0, whose stride is 1 and whose channels do not change;
* drop path (timm, per sample, scaled by 1/keep) on the residual branch, rate of global block ``b`` (0-based over
  all blocks) ``drop_path_rate * b / total_blocks`` (block 0 has none);
* ``out = relu(drop_path(conv2(conv1(x))) + identity)``; all stage outputs are returned.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
from flax import nnx

from voxdet_jax.nn.layers import ConvModule, DropPath, Sequential, assert_channels_last, maybe_remat
from voxdet_jax.nn.options import BuildOptions

__all__ = ["BasicBlock3D", "ResNet3D", "drop_path_rates"]


def drop_path_rates(num_layers: Sequence[int], drop_path_rate: float) -> list[list[float]]:
    """Per-stage, per-block drop-path rates of ``CustomResNet3D``: ``rate * b / total`` over global block index b.

    ``drop_path_rates([2, 2, 2], 0.3)`` -> ``[[0, .05], [.1, .15], [.2, .25]]``.
    """
    total = int(sum(num_layers))
    out, b = [], 0
    for n in num_layers:
        out.append([drop_path_rate * (b + i) / total for i in range(n)])
        b += n
    return out


class BasicBlock3D(nnx.Module):
    """Residual block ``relu(drop_path(conv2(conv1(x))) + downsample(x))``; official ``BasicBlock3D``.

    Args:
      in_channels, out_channels: channel counts.
      stride: stride of ``conv1`` (and of the downsample).
      downsample_norm: ``None`` for no downsample (identity shortcut, needs ``stride == 1`` and equal channels),
        else ``"bn"`` / ``"gn"``: a ``ConvModule(Conv3d 3x3x3, stride, norm, act=None)`` shortcut.
      drop_path: drop-path rate of the residual branch (0 = identity).
      options: :class:`~voxdet_jax.nn.options.BuildOptions` (conv implementation, groups of a ``"gn"``
        downsample).

    Input ``(B, X, Y, Z, in_channels)`` -> ``(B, ceil(X/s), ceil(Y/s), ceil(Z/s), out_channels)``.
    Torch keys: ``conv1.conv.weight``, ``conv1.bn.*``, ``conv2.conv.weight``, ``conv2.bn.*``,
    ``downsample.conv.weight``, ``downsample.{bn,gn}.*``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        stride: int = 1,
        downsample_norm: str | None = None,
        drop_path: float = 0.0,
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        if downsample_norm is None and (stride != 1 or in_channels != out_channels):
            raise ValueError(
                f"a block with stride {stride} or {in_channels}->{out_channels} channels needs a downsample"
            )
        self.in_channels = in_channels
        self.out_channels = out_channels
        kw = dict(ndim=3, padding=1, options=options, rngs=rngs)
        self.conv1 = ConvModule(in_channels, out_channels, 3, stride=stride, norm="bn", act="relu", **kw)
        self.conv2 = ConvModule(out_channels, out_channels, 3, stride=1, norm="bn", act=None, **kw)
        if downsample_norm is not None:
            self.downsample = ConvModule(
                in_channels, out_channels, 3, stride=stride, norm=downsample_norm, act=None, **kw
            )
        else:
            self.downsample = None
        self.drop_path = DropPath(drop_path, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        assert_channels_last(x, 5, self.in_channels, "BasicBlock3D input x")
        identity = x if self.downsample is None else self.downsample(x)
        out = self.drop_path(self.conv2(self.conv1(x)))
        return jax.nn.relu(out + identity)


class ResNet3D(nnx.Module):
    """Official ``CustomResNet3D``: stages of :class:`BasicBlock3D`, every stage output returned.

    Args:
      in_channels: ``numC_input``.
      num_layers: blocks per stage (LiDAR backbone ``(2, 2, 2)``, occupancy encoder ``(3, 3, 3)``).
      num_channels: output channels per stage (``(128,) * 3`` released).
      strides: per-stage stride of the first block (``(1, 2, 2)`` released).
      drop_path_rate: max drop-path rate (``0.3``), schedule :func:`drop_path_rates`.
      norm: the stage-downsample norm, ``"bn"`` (``voxel_backbone``) or ``"gn"`` (``local_encoder_backbone``).
      options: :class:`~voxdet_jax.nn.options.BuildOptions`: conv implementation, GroupNorm groups for
        ``norm="gn"`` (32 released), ``remat`` (each block recomputed in the backward pass,
        :func:`~voxdet_jax.nn.layers.remat_call`; BatchNorm statistics updated as in the plain call).

    ``x (B, X, Y, Z, in_channels)`` -> list of stage outputs, e.g. released at 128x128x16:
    ``[(B,128,128,16,128), (B,64,64,8,128), (B,32,32,4,128)]``.
    Torch keys: ``layers.{s}.{b}.*`` (``layers`` is a list of ``nn.Sequential``).
    """

    def __init__(
        self,
        in_channels: int,
        *,
        num_layers: Sequence[int] = (2, 2, 2),
        num_channels: Sequence[int] = (128, 128, 128),
        strides: Sequence[int] = (1, 2, 2),
        drop_path_rate: float = 0.0,
        norm: str = "bn",
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        if not (len(num_layers) == len(num_channels) == len(strides)):
            raise ValueError(
                f"num_layers {tuple(num_layers)}, num_channels {tuple(num_channels)} and strides {tuple(strides)} "
                "must have the same length"
            )
        if norm not in ("bn", "gn"):
            raise ValueError(f"norm must be 'bn' or 'gn', got {norm!r}")
        if any(n < 1 for n in num_layers):
            raise ValueError(f"every stage needs at least one block, got num_layers={tuple(num_layers)}")
        self.in_channels = in_channels
        self.options = options
        rates = drop_path_rates(num_layers, drop_path_rate)
        stages = []
        cin = in_channels
        for s, (n, cout, stride) in enumerate(zip(num_layers, num_channels, strides, strict=True)):
            blocks = [
                BasicBlock3D(
                    cin,
                    cout,
                    stride=stride,
                    downsample_norm=norm,
                    drop_path=rates[s][0],
                    options=options,
                    rngs=rngs,
                )
            ]
            for b in range(1, n):
                blocks.append(BasicBlock3D(cout, cout, drop_path=rates[s][b], options=options, rngs=rngs))
            stages.append(Sequential(*blocks))
            cin = cout
        self.layers = nnx.List(stages)

    def __call__(self, x: jax.Array) -> list[jax.Array]:
        assert_channels_last(x, 5, self.in_channels, "ResNet3D input x")
        outs = []
        for stage in self.layers:
            for i in range(stage.num_layers):
                block = stage[i]
                x = maybe_remat(block, x, remat=self.options.remat)
            outs.append(x)
        return outs
