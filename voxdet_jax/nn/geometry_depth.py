"""``GeometryDepth_Net``: the camera model's depth branch (mono DepthNet + stereo volume + their aggregation).

torch counterpart: ``GeometryDepth_Net`` in ``mmdet3d_plugin/models/img2bev/GeometryDepth_Net.py`` (spec
``official_voxdet.md`` §2; fixtures ``torch_official_camera/depth_net.npz`` for the pieces and
``voxdet_camera_e2e.npz`` (``sd/depth_net.*``, ``mid/eval/context`` / ``mid/eval/depth_b0``) for the whole).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.nn.depth_aggregation import NA_DEPTH_CHANNELS, DepthAggregation, StereoVolumeEncoder
from voxdet_jax.nn.depth_net import DepthNet
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.ops.camera import camera_mlp_input
from voxdet_jax.ops.depth import depth_bins, downsampled_depth_one_hot

__all__ = ["GeometryDepth_Net"]


class GeometryDepth_Net(nnx.Module):  # noqa: N801 - the official class name, so the converter stays a table
    """The official ``GeometryDepth_Net`` (its ``get_depth_loss`` with ``loss_depth_type='kld'``, used by the
    depth pretraining, is :func:`voxdet_jax.losses.depth_kld_loss`), channel-last, one camera per sample.

    Args:
      downsample: image pixels per feature-map pixel (8): the stereo depth is ``downsample`` times the feature
        map in each direction.
      numC_input: channels of the image features ``x`` (released 512 = the SECONDFPN's 4 x 128), also the
        DepthNet's mid channels.
      numC_Trans: context channels ``C`` (released 128).
      cam_channels: length of the camera vector (33 for KITTI's 4x4 intrinsics and 4x4 bda).
      dbound: ``grid_config['dbound']`` = ``(start, stop, step)`` of the depth bins; ``D = len(arange(*dbound))``
        must be 112 (the official ``DepthAggregation`` hard-codes ``Attention(112)``).
      aggregation_dims: ``DepthAggregation(embed_dims=...)``, hard-coded 32 in the official code (kept as the
        default; smaller only for synthetic CPU presets, which then have no official counterpart).
      options: :class:`~voxdet_jax.nn.options.BuildOptions` (``conv_impl`` of the 3-D convs; the DepthNet's
        ``dtype`` / ``remat``).

    Attributes (official names): ``depth_net`` (:class:`~voxdet_jax.nn.depth_net.DepthNet`),
    ``stereo_volume_encoder`` (:class:`~voxdet_jax.nn.depth_aggregation.StereoVolumeEncoder` (D, D)),
    ``depth_aggregation`` (:class:`~voxdet_jax.nn.depth_aggregation.DepthAggregation`).

    Call ``(x, mlp_input, stereo_depth)``:
      x: ``(B, H, W, numC_input)`` image features (the official ``(B, N, C, H, W)`` with ``N = 1``).
      mlp_input: ``(B, cam_channels)`` camera vectors (:meth:`get_mlp_input`; ``(B, 1, cam_channels)`` also).
      stereo_depth: ``(B, H * downsample, W * downsample)`` float stereo depth in metres, 0 = none
        (``img_metas['stereo_depth']``, ``(B, N, H, W)`` with ``N = 1`` there).

    Returns ``(context (B, H, W, numC_Trans), depth (B, H, W, D))`` in the official order ``(img_feat,
    depth_volume)``: ``mono = softmax(depth_net logits)``; ``stereo = softmax(stereo_volume_encoder(one_hot))``
    with the one-hot of :func:`~voxdet_jax.ops.depth.downsampled_depth_one_hot`; ``depth =
    softmax(depth_aggregation(mono, stereo))``, softmaxes over the depth bins. ``H``, ``W`` must be multiples of
    4 (the U-Nets) and >= 5 (the NA window). Batched: every sample is independent except through the DepthNet's
    BatchNorm in train mode (the camera vector normalised over the batch, as torch).
    """

    def __init__(
        self,
        downsample: int = 8,
        numC_input: int = 512,  # noqa: N803 - official keyword names
        numC_Trans: int = 64,  # noqa: N803
        cam_channels: int = 33,
        *,
        dbound: Sequence[float] = (2.0, 58.0, 0.5),
        aggregation_dims: int = 32,
        options: BuildOptions = BuildOptions(),
        rngs: nnx.Rngs,
    ):
        d = depth_bins(dbound)
        if d != NA_DEPTH_CHANNELS:
            raise ValueError(
                f"dbound must give {NA_DEPTH_CHANNELS} depth bins (the official DepthAggregation hard-codes "
                f"Attention({NA_DEPTH_CHANNELS})), got {d} from dbound={tuple(dbound)}"
            )
        self.downsample = downsample
        self.numC_input = numC_input
        self.numC_Trans = numC_Trans
        self.cam_channels = cam_channels
        self.dbound = tuple(float(v) for v in dbound)
        self.D = d
        self.stereo_volume_encoder = StereoVolumeEncoder(d, d, rngs=rngs)
        self.depth_net = DepthNet(numC_input, numC_input, numC_Trans, d, cam_channels, options=options, rngs=rngs)
        self.depth_aggregation = DepthAggregation(aggregation_dims, 1, options=options, rngs=rngs)

    @staticmethod
    def get_mlp_input(rots, trans, intrins, post_rots, post_trans, bda=None) -> jax.Array:
        """Official ``get_mlp_input``: :func:`voxdet_jax.ops.camera.camera_mlp_input` -> ``(B, N, cam_channels)``."""
        return camera_mlp_input(rots, trans, intrins, post_rots, post_trans, bda)

    def stereo_volume(self, stereo_depth: jax.Array) -> jax.Array:
        """The stereo depth one-hot ``(B, H, W, D)`` of ``stereo_depth (B, H * downsample, W * downsample)``."""
        return downsampled_depth_one_hot(stereo_depth, downsample=self.downsample, dbound=self.dbound)

    def __call__(self, x: jax.Array, mlp_input: jax.Array, stereo_depth: jax.Array) -> tuple[jax.Array, jax.Array]:
        if x.ndim != 4 or x.shape[-1] != self.numC_input:
            raise ValueError(f"x must have shape (B, H, W, {self.numC_input}), got {x.shape}")
        b, h, w, _ = x.shape
        want = (b, h * self.downsample, w * self.downsample)
        if tuple(stereo_depth.shape) != want:
            raise ValueError(
                f"stereo_depth must have shape (B, H * {self.downsample}, W * {self.downsample}) = {want} for x of "
                f"shape {x.shape}, got {tuple(stereo_depth.shape)}"
            )
        out = self.depth_net(x, mlp_input)
        mono = jax.nn.softmax(out[..., : self.D].astype(jnp.float32), axis=-1)
        context = out[..., self.D : self.D + self.numC_Trans]
        stereo = self.stereo_volume_encoder(self.stereo_volume(stereo_depth))
        stereo = jax.nn.softmax(stereo, axis=-1)
        depth = jax.nn.softmax(self.depth_aggregation(mono, stereo), axis=-1)
        return context, depth
