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
  computes them, as for VoxDet-L. The depth loss is off in the released model (``depth_loss=False``) and not
  provided.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax.configs.model import CAMERA_CHANNELS, IMG_DOWNSAMPLE, IMG_NECK_UPSAMPLE_STRIDES, VoxDetCameraConfig
from voxdet_jax.models.occupancy import OccupancyDetector
from voxdet_jax.nn.geometry_depth import GeometryDepth_Net
from voxdet_jax.nn.image_backbone import CustomResNet
from voxdet_jax.nn.lss import LSSViewTransformer, VoxelProposalLayer
from voxdet_jax.nn.second_fpn import SECONDFPN
from voxdet_jax.nn.voxformer import VoxFormerHeadCrossAttention

__all__ = ["CAMERA_PARAM_NAMES", "VoxDetCamera"]

# img_inputs[1:7] of the official data pipeline, in that order
CAMERA_PARAM_NAMES = ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")


def _set_dropout_rate(module: nnx.Module, rate: float) -> None:
    """Set every ``nnx.Dropout`` under ``module`` to ``rate`` (the depth net's only one is the ASPP's, built with
    the official 0.5; ``VoxDetCameraConfig.aspp_dropout`` sets it, 0 for deterministic training)."""
    for _, node in nnx.iter_graph(module):
        if isinstance(node, nnx.Dropout):
            node.rate = float(rate)


class VoxDetCamera(OccupancyDetector):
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
        neck_out = (cfg.neck_channels,) * len(IMG_NECK_UPSAMPLE_STRIDES)
        self.img_backbone = CustomResNet(
            stem_width=cfg.img_stem_width,
            channels=cfg.img_widths,
            layers=cfg.img_layers,
            drop_path_rate=cfg.img_drop_path_rate,
            options=options,
            rngs=rngs,
        )
        self.img_neck = SECONDFPN(cfg.img_neck_in_channels, neck_out, IMG_NECK_UPSAMPLE_STRIDES, rngs=rngs)
        self.depth_net = GeometryDepth_Net(
            IMG_DOWNSAMPLE,
            sum(neck_out),
            c,
            CAMERA_CHANNELS,
            dbound=cfg.dbound,
            aggregation_dims=cfg.depth_agg_channels,
            options=options,
            rngs=rngs,
        )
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
        _set_dropout_rate(self.depth_net, cfg.aspp_dropout)

    # -- inputs ---------------------------------------------------------------------------------------------
    def check_inputs(self, img, cam_params, stereo_depth):
        """Normalise and validate the inputs: ``(img (B, N, H, W, 3), cams tuple, stereo_depth (B, H, W))``.

        ``ValueError`` naming the argument, the expected and the received shape: an image of another size than
        the config's ``input_size``, camera parameters of the wrong shape (e.g. 3x3 intrinsics), a stereo depth
        map of another resolution than the image.
        """
        cfg = self.config
        h, w = cfg.input_size
        img = jnp.asarray(img)
        if img.ndim == 4:
            img = img[:, None]
        if img.ndim != 5 or img.shape[1] != 1 or img.shape[-1] != 3 or not jnp.issubdtype(img.dtype, jnp.floating):
            raise ValueError(
                f"img must be a float image (B, 1, H, W, 3) (one camera, channel-last; (B, H, W, 3) also accepted), "
                f"got shape {tuple(img.shape)} dtype {img.dtype}"
            )
        if img.shape[2:4] != (h, w):
            raise ValueError(
                f"img must be {h}x{w} (the preset's input_size (H, W) = {cfg.input_size}), got {img.shape[2]}x"
                f"{img.shape[3]} (shape {tuple(img.shape)})"
            )
        b, n = img.shape[:2]
        if isinstance(cam_params, dict):
            missing = [k for k in CAMERA_PARAM_NAMES if k not in cam_params]
            if missing:
                raise ValueError(f"cam_params: missing {missing}; expected the keys {CAMERA_PARAM_NAMES}")
            cam_params = [cam_params[k] for k in CAMERA_PARAM_NAMES]
        if len(cam_params) != len(CAMERA_PARAM_NAMES):
            raise ValueError(
                f"cam_params must be the {len(CAMERA_PARAM_NAMES)} arrays {CAMERA_PARAM_NAMES} (img_inputs[1:7]), "
                f"got {len(cam_params)}"
            )
        expected = {
            "rots": (b, n, 3, 3),
            "trans": (b, n, 3),
            "intrins": (b, n, 4, 4),
            "post_rots": (b, n, 3, 3),
            "post_trans": (b, n, 3),
            "bda": (b, 4, 4),
        }
        cams = []
        for name, arr in zip(CAMERA_PARAM_NAMES, cam_params, strict=True):
            arr = jnp.asarray(arr)
            if tuple(arr.shape) != expected[name] or not jnp.issubdtype(arr.dtype, jnp.floating):
                hint = " (the 4x4 P2 padded with [0, 0, 0, 1])" if name == "intrins" else ""
                raise ValueError(
                    f"cam_params {name} must be float {expected[name]}{hint} for img {tuple(img.shape)}, "
                    f"got shape {tuple(arr.shape)} dtype {arr.dtype}"
                )
            cams.append(arr.astype(jnp.float32))
        depth = jnp.asarray(stereo_depth)
        if depth.ndim == 4 and depth.shape[1] == 1:
            depth = depth[:, 0]
        if tuple(depth.shape) != (b, h, w) or not jnp.issubdtype(depth.dtype, jnp.floating):
            raise ValueError(
                f"stereo_depth must be a float depth map (B, H, W) = {(b, h, w)} in metres at the image resolution "
                f"((B, 1, H, W) also accepted), got shape {tuple(depth.shape)} dtype {depth.dtype}"
            )
        return img, tuple(cams), depth.astype(jnp.float32)

    # -- forward --------------------------------------------------------------------------------------------
    def extract_img_feat(self, img, cams, stereo_depth, *, key=None, mid: dict | None = None):
        """Official ``extract_img_feat``: ``img_voxel_feats (B, X/2, Y/2, Z/2, C)`` (inputs as :meth:`check_inputs`
        returns them)."""
        b, n, h, w, _ = img.shape
        x = img.reshape(b * n, h, w, 3).astype(self.options.jnp_dtype)
        feats = self.img_neck(self.img_backbone(x))  # (B*N, fH, fW, 4 * neck_channels)
        mlp_input = self.depth_net.get_mlp_input(*cams)  # (B, N, 33)
        context, depth = self.depth_net(feats, mlp_input.reshape(b * n, -1), stereo_depth)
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
