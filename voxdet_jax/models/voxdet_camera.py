"""Camera VoxDet (official ``VoxDet``): CGFormer's image-to-voxel lifting plus the shared 3-D half.

Spec: ``official_voxdet.md`` §2, §3.2, §4.7, §4.8; the official detector
``mmdet3d_plugin/models/detectors/VoxDet.py`` (``extract_img_feat``, ``forward_train`` / ``forward_test``).
Channel-last throughout. Module tree (torch attribute names, so a converted official checkpoint loads with
:func:`voxdet_jax.porting.convert.from_torch`)::

    img_backbone                            CustomResNet (timm ResNet-50d) -> 4 stage maps
    img_neck                                SECONDFPN                     -> (B*N, fH, fW, 4 * neck_channels)
    depth_net                               GeometryDepth_Net             -> context (B*N, fH, fW, C), depth (.., D)
    img_view_transformer                    LSSViewTransformer            -> lss_volume (B, X/2, Y/2, Z/2, C)
    proposal_layer                          VoxelProposalLayer            -> proposal (B, X/2, Y/2, Z/2, 1)
    VoxFormer_head                          VoxFormerHeadCrossAttention   -> img_voxel_feats (B, X/2, Y/2, Z/2, C)
    occ_encoder_backbone.local_aggregator   ResNet3D [2, 2, 2] + SD-FPN   -> (cls, reg)
    pts_bbox_head                           VoxDetHead                    -> logits, offsets
    pts_bbox_head_aux                       OccHead(img_voxel_feats)      -> aux_logits (training only)

where ``(X, Y, Z)`` is the label grid (released 256x256x32), ``(fH, fW)`` the feature map ``input_size / 8``
(48x160), ``D`` the depth bins (112), ``N = 1`` camera. The last three come from
:class:`voxdet_jax.models.occupancy.OccupancyDetector`, shared with VoxDet-L.

Differences from the official code, none of them numerical:

* the VoxFormer head runs on the whole batch with masks (torch loops over the samples because its transformer
  asserts ``bs == 1``), so different numbers of visible queries / proposals per sample never recompile;
* the official ``forward_train`` computes the losses; here the model returns the outputs and
  :func:`voxdet_jax.losses.voxdet_loss` (the same losses as VoxDet-L, spec §5, with the camera loss weights)
  computes them, as for VoxDet-L. The depth loss is off in the released model (``depth_loss=False``); it is
  used by the depth pretraining (:func:`voxdet_jax.losses.depth_kld_loss`,
  :mod:`voxdet_jax.models.cgformer_seg_depth`), whose checkpoint initialises this model.
"""

from __future__ import annotations

import jax
from flax import nnx

from voxdet_jax.configs.model import IMG_DOWNSAMPLE, VoxDetCameraConfig
from voxdet_jax.models.camera_front_end import CAMERA_PARAM_NAMES, CameraFrontEnd
from voxdet_jax.models.occupancy import OccupancyDetector
from voxdet_jax.nn.lss import LSSViewTransformer, VoxelProposalLayer
from voxdet_jax.nn.voxformer import VoxFormerHeadCrossAttention

__all__ = ["CAMERA_PARAM_NAMES", "VoxDetCamera"]


class VoxDetCamera(CameraFrontEnd, OccupancyDetector):
    """Camera VoxDet (official ``VoxDet``), configured by a :class:`~voxdet_jax.configs.VoxDetCameraConfig`.

    ``__call__(img, cam_params, stereo_depth, *, intermediates=False, offset_scale=1.0, sampler=None, key=None)``:

    * ``img (B, N, H, W, 3)`` float (``N = 1``; ``(B, H, W, 3)`` also accepted): the normalised image
      (ImageNet mean/std), torch ``img_inputs[0] (B, N, 3, H, W)``; ``(H, W)`` must be the config's
      ``input_size``;
    * ``cam_params``: ``(rots (B, N, 3, 3), trans (B, N, 3), intrins (B, N, 4, 4), post_rots (B, N, 3, 3),
      post_trans (B, N, 3), bda (B, 4, 4))``, torch ``img_inputs[1:7]`` (a mapping with these names also works);
    * ``stereo_depth (B, H, W)`` metres (``(B, 1, H, W)`` also accepted), torch ``img_metas['stereo_depth']``;
    * ``key``: PRNG key of the voxel proposal's "fewer than 10 points" fallback (torch's global RNG).

    Returns ``{"logits": (B, *label_shape, num_classes), "offsets": (B, *label_shape // 4, 6)`` (with the
    regression branch), ``"aux_logits": (B, *label_shape, num_classes)`` (training with the aux head), plus
    ``"mid"`` with ``intermediates=True``: ``depth_net:context (B, N, fH, fW, C)``, ``depth_net:depth (B * N, fH,
    fW, D)``, ``img_view_transformer:out (B, X/2, Y/2, Z/2, C)``, ``proposal_layer:out (B, X/2, Y/2, Z/2, 1)``,
    ``VoxFormer_head:out`` (img_voxel_feats) and the occupancy encoder's entries (names ``<module>:<what>``,
    channel-last).

    Training mode: BatchNorm batch statistics, drop path and dropout (``dropout`` RNG stream), the aux head;
    eval mode (``model.eval()``): running statistics, no stochastic layers, no aux head.
    """

    def __init__(self, config: VoxDetCameraConfig, *, rngs: nnx.Rngs):
        options = self._set_config(config, VoxDetCameraConfig)
        cfg = config
        c = cfg.channels
        self._build_front_end(cfg, options, rngs)  # img_backbone, img_neck, depth_net (camera_front_end.py)
        self.img_view_transformer = LSSViewTransformer(cfg.grid_config, cfg.input_size, IMG_DOWNSAMPLE)
        self.proposal_layer = VoxelProposalLayer(cfg.point_cloud_range, cfg.feature_shape, cfg.input_size)
        self.VoxFormer_head = VoxFormerHeadCrossAttention(
            cfg.feature_shape,
            cfg.input_size,
            cfg.point_cloud_range,
            c,
            num_layers=cfg.voxformer_layers,
            num_heads=cfg.voxformer_heads,
            num_levels=1,
            num_points=cfg.voxformer_points,
            num_cams=1,
            fidelity=cfg.visibility_mask,
            dropout=cfg.voxformer_dropout,
            max_queries=cfg.voxformer_max_queries,
            rngs=rngs,
        )
        self._build_occupancy(cfg, occ_encoder_layers=cfg.occ_encoder_layers, rngs=rngs)

    # -- forward --------------------------------------------------------------------------------------------
    def extract_img_feat(self, img, cams, stereo_depth, *, key=None, mid: dict | None = None):
        """Official ``extract_img_feat``: ``img_voxel_feats (B, X/2, Y/2, Z/2, C)`` (inputs as :meth:`check_inputs`
        returns them)."""
        b, n = img.shape[:2]
        context, depth = self.image_features(img, cams, stereo_depth)
        fh, fw = context.shape[1:3]
        context = context.reshape(b, n, fh, fw, -1)
        depth_bn = depth.reshape(b, n, fh, fw, -1)
        lss_volume = self.img_view_transformer(context, depth_bn, cams)
        proposal = self.proposal_layer(cams, stereo_depth, key=key)
        img_voxel_feats = self.VoxFormer_head(context, depth_bn, lss_volume, proposal, cams)
        if mid is not None:
            mid["depth_net:context"] = context
            mid["depth_net:depth"] = depth
            mid["img_view_transformer:out"] = lss_volume
            mid["proposal_layer:out"] = proposal
            mid["VoxFormer_head:out"] = img_voxel_feats
        return img_voxel_feats

    def __call__(
        self,
        img: jax.Array,
        cam_params,
        stereo_depth: jax.Array,
        *,
        intermediates: bool = False,
        offset_scale: float | jax.Array = 1.0,
        sampler: str | None = None,
        key: jax.Array | None = None,
    ) -> dict:
        img, cams, stereo_depth = self.check_inputs(img, cam_params, stereo_depth)
        mid: dict | None = {} if intermediates else None
        img_voxel_feats = self.extract_img_feat(img, cams, stereo_depth, key=key, mid=mid)
        out = self._occupancy_forward(img_voxel_feats, mid=mid, offset_scale=offset_scale, sampler=sampler)
        if mid is not None:
            out["mid"] = mid
        return out
