"""Image neck of camera VoxDet: mmdet3d ``SECONDFPN``, channel-last.

Spec: ``official_voxdet.md`` §2.2; fixture ``torch_official_camera/img_neck.npz`` (README behaviour 13). The
official file is ``packages/mmdetection3d/mmdet3d/models/necks/second_fpn.py`` (shipped in the VoxDet repo).

Each input level ``i`` goes through ``deblocks.i = [up, BN(eps 1e-3, momentum 0.01), ReLU]`` with

* ``upsample_strides[i] >= 1`` (``== 1`` unless ``use_conv_for_no_stride``): ``ConvTranspose2d(k = s = stride,
  no bias)`` (torch weight ``(I, O, k, k)``, layout ``"conv_transpose"``);
* ``upsample_strides[i] < 1``: ``Conv2d(k = s = round(1 / stride), no bias)``;

and the results are concatenated on channels in level order. Released (``in_channels=[256, 512, 1024, 2048]``,
``upsample_strides=[0.5, 1, 2, 4]``, ``out_channels=[128] * 4``): ``[B, 48, 160, 512]`` from the four ResNet-50d
stages. mmdet3d's ``init_cfg`` (Kaiming for ConvTranspose2d) is never applied by VoxDet (``init_weights`` is not
called), so the layers keep torch's default init here too.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from voxdet_jax.nn.layers import BatchNorm, Conv2d, ConvTranspose2d, Sequential, assert_channels_last, relu

__all__ = ["SECONDFPN"]


class SECONDFPN(nnx.Module):
    """mmdet3d ``SECONDFPN(in_channels, out_channels, upsample_strides)``; see the module docstring.

    Args:
      in_channels, out_channels: per-level channel counts (same length as ``upsample_strides``).
      upsample_strides: per-level factors; integers >= 1 upsample with a transposed conv, values < 1 downsample
        with a strided conv of stride ``round(1 / s)``.
      use_conv_for_no_stride: mmdet3d's flag: a stride of 1 uses a 1x1 ``Conv2d`` instead of a ``ConvTranspose2d``.
      bn_eps, bn_momentum: mmdet3d's ``norm_cfg=dict(type="BN", eps=1e-3, momentum=0.01)``.

    ``xs``: sequence of ``(B, H_i, W_i, in_channels[i])`` maps whose resampled sizes agree ->
    ``(B, H, W, sum(out_channels))`` float. The official forward returns the one-element list ``[out]`` (VoxDet
    takes ``[0]``); this returns ``out`` itself. Torch keys: ``deblocks.{i}.0.weight``, ``deblocks.{i}.1.*``.
    """

    def __init__(
        self,
        in_channels: Sequence[int] = (128, 128, 256),
        out_channels: Sequence[int] = (256, 256, 256),
        upsample_strides: Sequence[float] = (1, 2, 4),
        *,
        use_conv_for_no_stride: bool = False,
        bn_eps: float = 1e-3,
        bn_momentum: float = 0.01,
        rngs: nnx.Rngs,
    ):
        in_channels, out_channels = tuple(in_channels), tuple(out_channels)
        upsample_strides = tuple(upsample_strides)
        if not (len(in_channels) == len(out_channels) == len(upsample_strides)) or not in_channels:
            raise ValueError(
                f"in_channels {in_channels}, out_channels {out_channels} and upsample_strides {upsample_strides} "
                "must be non-empty and of the same length"
            )
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.upsample_strides = upsample_strides
        deblocks = []
        for cin, cout, stride in zip(in_channels, out_channels, upsample_strides, strict=True):
            if not stride > 0:
                raise ValueError(f"upsample_strides must be positive, got {upsample_strides}")
            if stride > 1 or (stride == 1 and not use_conv_for_no_stride):
                if stride != int(stride):
                    raise ValueError(f"upsample_strides >= 1 must be integers, got {upsample_strides}")
                k = int(stride)
                up = ConvTranspose2d(cin, cout, k, stride=k, use_bias=False, rngs=rngs)
            else:
                k = int(np.round(1 / stride))
                up = Conv2d(cin, cout, k, stride=k, use_bias=False, rngs=rngs)
            deblocks.append(Sequential(up, BatchNorm(cout, eps=bn_eps, momentum=bn_momentum), relu))
        self.deblocks = nnx.List(deblocks)

    def __call__(self, xs: Sequence[jax.Array]) -> jax.Array:
        if isinstance(xs, jax.Array) or len(xs) != len(self.in_channels):
            raise ValueError(f"SECONDFPN expects a sequence of {len(self.in_channels)} feature maps xs")
        ups = []
        for i, (x, deblock) in enumerate(zip(xs, self.deblocks, strict=True)):
            assert_channels_last(x, 4, self.in_channels[i], f"SECONDFPN input xs[{i}]")
            ups.append(deblock(x))
        sizes = {u.shape[:3] for u in ups}
        if len(sizes) != 1:
            raise ValueError(
                "SECONDFPN inputs xs must resample to one (B, H, W); got "
                + ", ".join(f"xs[{i}] {x.shape} -> {u.shape[:3]}" for i, (x, u) in enumerate(zip(xs, ups)))
            )
        return ups[0] if len(ups) == 1 else jnp.concatenate(ups, axis=-1)
