"""VoxDet-L: the LiDAR VoxDet model (official ``VoxDetLiDAR``): a LiDAR front end plus the shared 3-D half.

Spec: ``official_voxdet.md`` §1, §3.1, §4. Channel-last throughout. Module tree (torch attribute names, so a
converted official checkpoint loads with :func:`voxdet_jax.porting.torch_state.load_torch_state_dict` under the
prefix ``"model."``)::

    lidar_tokenizer                         LidarEncoder            points -> (B, X/2, Y/2, Z/2, C)
    voxel_backbone                          ResNet3D (BN downsample) -> 3 levels
    voxel_neck                              GeneralizedLSSFPN       -> L0 = lidar_voxel_feats
    occ_encoder_backbone.local_aggregator
        .local_encoder_backbone             ResNet3D (GN downsample) -> e0, e1, e2
        .local_encoder_neck                 SpatiallyDecoupledFPN   -> (cls [C0, C1], reg [R0, R1])
    pts_bbox_head                           VoxDetHead(C0, R0)      -> logits (B, X, Y, Z, K), offsets (B, X/4, ..., 6)
    pts_bbox_head_aux                       OccHead(L0)             -> aux_logits (training only)

where ``(X, Y, Z)`` is the label grid (released 256x256x32); the last three come from
:class:`voxdet_jax.models.occupancy.OccupancyDetector`, shared with the camera model. Unlike the released code (batch 1 per GPU, variable
point count) the input is a padded static-shape batch with a point validity mask.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.configs.model import VoxDetLiDARConfig
from voxdet_jax.models.occupancy import OccupancyDetector
from voxdet_jax.nn.fpn import GeneralizedLSSFPN
from voxdet_jax.nn.lidar_encoder import LidarEncoder
from voxdet_jax.nn.resnet3d import ResNet3D

__all__ = ["VoxDetLiDAR"]


class VoxDetLiDAR(OccupancyDetector):
    """VoxDet-L (official ``VoxDetLiDAR``), configured by a :class:`VoxDetLiDARConfig`.

    ``__call__(points, grid_ind, point_mask=None, *, intermediates=False, offset_scale=1.0, sampler=None)``:

    * ``points (B, P, point_in_channels)`` float: per-point features ``[x-cx, y-cy, z-cz, x, y, remission]``;
    * ``grid_ind (B, P, 3)`` int32: each point's cell in the feature grid ``label_shape // 2`` (x, y, z);
    * ``point_mask (B, P)`` bool: False for padding (``None``: all valid).

    Returns ``{"logits": (B, *label_shape, num_classes), "offsets": (B, *label_shape // 4, 6)`` (absent without
    the regression branch), ``"aux_logits": (B, *label_shape, num_classes)`` (only in training, i.e. when
    ``self.deterministic`` is False -- ``model.eval()`` sets it True -- and the config has the aux head)``}``, plus
    ``"mid": {name: array}`` with ``intermediates=True`` (names ``<module>:<what>``, channel-last).

    Training mode uses BatchNorm batch statistics (over valid points / all voxels of the batch) and drop path
    (``dropout`` RNG stream); eval mode running statistics, no drop path, no aux head.
    """

    def __init__(self, config: VoxDetLiDARConfig, *, rngs: nnx.Rngs):
        options = self._set_config(config, VoxDetLiDARConfig)
        cfg = config
        c = cfg.channels
        self.lidar_tokenizer = LidarEncoder(cfg.feature_shape, cfg.point_in_channels, c, rngs=rngs)
        self.voxel_backbone = ResNet3D(
            c,
            num_layers=cfg.backbone_layers,
            num_channels=(c, c, c),
            strides=(1, 2, 2),
            drop_path_rate=cfg.drop_path_rate,
            norm="bn",
            options=options,
            rngs=rngs,
        )
        self.voxel_neck = GeneralizedLSSFPN((c, c, c), c, options=options, rngs=rngs)
        self._build_occupancy(cfg, occ_encoder_layers=cfg.occ_encoder_layers, rngs=rngs)

    def _check_inputs(self, points, grid_ind, point_mask):
        cfg = self.config
        if points.ndim != 3 or points.shape[-1] != cfg.point_in_channels:
            raise ValueError(f"points must be (B, P, {cfg.point_in_channels}) float, got shape {points.shape}")
        if not jnp.issubdtype(points.dtype, jnp.floating):
            raise ValueError(f"points must be floating point, got dtype {points.dtype}")
        b, p = points.shape[:2]
        if tuple(grid_ind.shape) != (b, p, 3) or not jnp.issubdtype(grid_ind.dtype, jnp.integer):
            raise ValueError(f"grid_ind must be (B, P, 3) = {(b, p, 3)} int, got {grid_ind.shape} {grid_ind.dtype}")
        if point_mask is not None and tuple(point_mask.shape) != (b, p):
            raise ValueError(f"point_mask must be (B, P) = {(b, p)} bool, got shape {point_mask.shape}")

    def __call__(
        self,
        points: jax.Array,
        grid_ind: jax.Array,
        point_mask: jax.Array | None = None,
        *,
        intermediates: bool = False,
        offset_scale: float | jax.Array = 1.0,
        sampler: str | None = None,
    ) -> dict:
        self._check_inputs(points, grid_ind, point_mask)
        mid: dict | None = {} if intermediates else None
        x = self.lidar_tokenizer(points.astype(self.options.jnp_dtype), grid_ind, point_mask)
        levels = self.voxel_backbone(x)
        lidar_voxel_feats = self.voxel_neck(levels)[0]
        out = self._occupancy_forward(lidar_voxel_feats, mid=mid, offset_scale=offset_scale, sampler=sampler)
        if mid is not None:
            mid["lidar_tokenizer:out"] = x
            for i, lv in enumerate(levels):
                mid[f"voxel_backbone:out{i}"] = lv
            mid["voxel_neck:out0"] = lidar_voxel_feats
            out["mid"] = mid
        return out
