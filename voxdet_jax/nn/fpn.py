"""``GeneralizedLSSFPN``: the top-down 3-D FPN of the LiDAR branch (attribute ``voxel_neck``).

Spec: ``official_voxdet.md`` §1.4, §4.3. Channel-last ``(B, X, Y, Z, C)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.nn.layers import ConvModule, assert_channels_last
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.ops.sampling import resize

__all__ = ["GeneralizedLSSFPN"]


class GeneralizedLSSFPN(nnx.Module):
    """Official ``GeneralizedLSSFPN`` (mmdet3d-style, trilinear, ``align_corners=False``).

    For ``i = n-2 .. 0`` (top-down): ``L_i = fpn_convs[i](lateral_convs[i](cat[x_i, up(L_{i+1} -> size of x_i)]))``
    with ``L_{n-1} = x_{n-1}``, where ``lateral_convs[i]`` is ``ConvModule(Conv3d 1x1x1 (in_i + in_{i+1} or
    out) -> out, GN, ReLU)`` and ``fpn_convs[i]`` ``ConvModule(Conv3d 3x3x3 p1, GN, ReLU)``.

    Args:
      in_channels: channels of the input levels (released ``(128, 128, 128)``).
      out_channels: output channels (128).
      options: :class:`~voxdet_jax.nn.options.BuildOptions` (conv implementation, GroupNorm groups; 32
        released). ``options.remat`` is not applied here (the official neck has no ``with_cp``).

    ``__call__(feats)``: a list of ``(B, X_i, Y_i, Z_i, in_channels[i])`` from fine to coarse ->
    list ``[L_0, ..., L_{n-2}]`` of ``(B, X_i, Y_i, Z_i, out_channels)`` (VoxDetLiDAR keeps ``L_0``).
    Torch keys: ``lateral_convs.{i}.conv.weight``, ``lateral_convs.{i}.gn.*``, ``fpn_convs.{i}.*``.
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        out_channels: int,
        *,
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        in_channels = tuple(int(c) for c in in_channels)
        if len(in_channels) < 2:
            raise ValueError(f"in_channels needs at least 2 levels, got {in_channels}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.options = options
        n = len(in_channels)
        lat, fpn = [], []
        for i in range(n - 1):
            up_c = in_channels[i + 1] if i == n - 2 else out_channels
            lat.append(
                ConvModule(
                    in_channels[i] + up_c,
                    out_channels,
                    1,
                    norm="gn",
                    options=options,
                    rngs=rngs,
                )
            )
            fpn.append(
                ConvModule(
                    out_channels,
                    out_channels,
                    3,
                    padding=1,
                    norm="gn",
                    options=options,
                    rngs=rngs,
                )
            )
        self.lateral_convs = nnx.List(lat)
        self.fpn_convs = nnx.List(fpn)

    def __call__(self, feats: Sequence[jax.Array]) -> list[jax.Array]:
        if len(feats) != len(self.in_channels):
            raise ValueError(f"expected {len(self.in_channels)} feature levels, got {len(feats)}")
        for i, (f, c) in enumerate(zip(feats, self.in_channels, strict=True)):
            assert_channels_last(f, 5, c, f"GeneralizedLSSFPN feats[{i}]")
        n = len(feats)
        outs: list[jax.Array] = [None] * (n - 1)  # type: ignore[list-item]
        top = feats[n - 1]
        for i in range(n - 2, -1, -1):
            x = feats[i]
            up = resize(top, size=x.shape[1:4], mode="trilinear")
            y = self.fpn_convs[i](self.lateral_convs[i](jnp.concatenate([x, up.astype(x.dtype)], axis=-1)))
            outs[i] = y
            top = y
        return outs
