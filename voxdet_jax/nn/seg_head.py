"""``plugin_segmentation_head``: the depth pretraining's 2-D segmentation head, channel-last.

torch counterpart: ``plugin_segmentation_head`` in ``mmdet3d_plugin/models/dense_heads/plugin_segmentation_head.py``
of the official VoxDet code, as ``configs/depth_pretrain.py`` builds it (``in_channels = numC_Trans = 128``,
``out_channel_list = [128, 64, 32]``, ``num_class = 20``), spec ``official_voxdet.md`` §7. Its loss is
:func:`voxdet_jax.losses.masked_segmentation_loss` (``plugin_head.loss``).

Module tree (torch attribute names, so a torch state dict loads through :mod:`voxdet_jax.porting.torch_state` as a
table)::

    deconv_blocks.{i}.0   ConvTranspose2d(k=2, s=2, bias=False)   mmcv build_upsample_layer(dict(type='deconv'))
    deconv_blocks.{i}.1   BatchNorm(eps=1e-3, momentum=0.01)      build_norm_layer(dict(type='BN', ...))
    deconv_blocks.{i}.2   ReLU
    pred                  Conv2d 1x1 with bias -> num_class logits

The head owns no parameters itself: its layers (``ConvTranspose2d``, ``BatchNorm``, ``Conv2d`` of
:mod:`voxdet_jax.nn.layers`) declare their ``TORCH_LAYOUT``, which gives the torch keys
``deconv_blocks.0.0.weight``, ``deconv_blocks.0.1.running_mean``, ``pred.weight``, ... Torch's default
initialisation (the official code calls no ``init_weights`` on it).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
from flax import nnx

from voxdet_jax.nn.layers import BatchNorm, Conv2d, ConvTranspose2d, Sequential, assert_channels_last, relu

__all__ = ["plugin_segmentation_head"]


class plugin_segmentation_head(nnx.Module):  # noqa: N801 - the official class name, so the converter stays a table
    """The official ``plugin_segmentation_head(in_channels, out_channel_list, num_class)``.

    Args:
      in_channels: channels of the context features (``numC_Trans``, released 128).
      out_channel_list: widths of the stride-2 deconvolution blocks (released (128, 64, 32): three blocks, 8x up).
      num_class: segmentation classes (released 20).
      bn_eps, bn_momentum: the official ``norm_cfg=dict(type='BN', eps=1e-3, momentum=0.01)``.

    Call ``x (B, h, w, in_channels)`` -> logits ``(B, h * 2**n, w * 2**n, num_class)`` (``n = len(out_channel_list)``;
    the official ``(B, C, H, W)``), float in the input's dtype. Train / eval (BatchNorm statistics) via
    ``model.train()`` / ``model.eval()``.
    """

    def __init__(
        self,
        in_channels: int = 128,
        out_channel_list: Sequence[int] = (128, 64, 32),
        num_class: int = 20,
        *,
        bn_eps: float = 1e-3,
        bn_momentum: float = 0.01,
        rngs: nnx.Rngs,
    ):
        out_channel_list = tuple(int(c) for c in out_channel_list)
        if not out_channel_list or min(out_channel_list) < 1 or in_channels < 1 or num_class < 1:
            raise ValueError(
                f"plugin_segmentation_head: in_channels ({in_channels}), out_channel_list ({out_channel_list}) and "
                f"num_class ({num_class}) must be positive (out_channel_list non-empty)"
            )
        self.in_channels = in_channels
        self.out_channel_list = out_channel_list
        self.num_class = num_class
        blocks, cin = [], in_channels
        for cout in out_channel_list:
            up = ConvTranspose2d(cin, cout, 2, stride=2, use_bias=False, rngs=rngs)
            blocks.append(Sequential(up, BatchNorm(cout, eps=bn_eps, momentum=bn_momentum), relu))
            cin = cout
        self.deconv_blocks = nnx.List(blocks)
        self.pred = Conv2d(cin, num_class, 1, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        assert_channels_last(x, 4, self.in_channels, "plugin_segmentation_head input x")
        for block in self.deconv_blocks:
            x = block(x)
        return self.pred(x)
