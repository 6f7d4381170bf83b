"""The 3-D half shared by the LiDAR and camera detectors: occupancy encoder, VoxDet head, auxiliary OccHead.

Spec ``official_voxdet.md`` §1.5-1.7 (LiDAR) and §2.7 (camera: the same modules, occupancy-encoder blocks
``[2, 2, 2]`` instead of ``[3, 3, 3]``). A detector is its front end (LiDAR: tokenizer, voxel backbone, neck)
producing one voxel feature volume ``(B, X, Y, Z, C)`` at half the label resolution, plus this part, attached by
:class:`OccupancyDetector` under the official attribute names::

    occ_encoder_backbone.local_aggregator
        .local_encoder_backbone             ResNet3D (GN downsample) -> e0, e1, e2
        .local_encoder_neck                 SpatiallyDecoupledFPN   -> (cls [C0, C1], reg [R0, R1])
    pts_bbox_head                           VoxDetHead(C0, R0)      -> logits, offsets
    pts_bbox_head_aux                       OccHead(voxel feats)    -> aux_logits (training only)
"""

from __future__ import annotations

import jax
from flax import nnx

from voxdet_jax.choices import SVE_MODES, check_choice
from voxdet_jax.nn.head import OccHead, VoxDetHead
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.nn.resnet3d import ResNet3D
from voxdet_jax.nn.sdfpn import SpatiallyDecoupledFPN

__all__ = ["OccEncoder", "OccupancyDetector", "VoxelAggregatorDual", "sdfpn_kwargs"]

_SDFPN_SWITCHES = {
    "decoupled": dict(share_fpn=False, tpv_cls=True, tpv_reg=True),
    "shared": dict(share_fpn=True, tpv_cls=True, tpv_reg=True),
    "cls": dict(share_fpn=False, tpv_cls=True, tpv_reg=False),
    "reg": dict(share_fpn=False, tpv_cls=False, tpv_reg=True),
    "none": dict(share_fpn=True, tpv_cls=False, tpv_reg=False),
}


def sdfpn_kwargs(sve: str) -> dict:
    """:class:`SpatiallyDecoupledFPN` switches for an ``sve`` mode (``voxdet_jax.choices.SVE_MODES``, spec §4.8)."""
    check_choice("sve", sve, SVE_MODES)
    return dict(_SDFPN_SWITCHES[sve])


class VoxelAggregatorDual(nnx.Module):
    """Official ``VoxelAggregatorDual``: ``local_encoder_neck(local_encoder_backbone(x))`` -> ``(cls, reg)``.

    ``x (B, X, Y, Z, C)`` -> two lists ``[level0 (B, X, Y, Z, C), level1 (B, X/2, Y/2, Z/2, C)]``.
    """

    def __init__(
        self,
        channels: int,
        *,
        num_layers,
        drop_path_rate: float,
        sve: str,
        options: BuildOptions,
        rngs: nnx.Rngs,
    ):
        c = channels
        self.local_encoder_backbone = ResNet3D(
            c,
            num_layers=num_layers,
            num_channels=(c, c, c),
            strides=(1, 2, 2),
            drop_path_rate=drop_path_rate,
            norm="gn",
            options=options,
            rngs=rngs,
        )
        self.local_encoder_neck = SpatiallyDecoupledFPN((c, c, c), c, options=options, rngs=rngs, **sdfpn_kwargs(sve))

    def __call__(self, x: jax.Array, mid: dict | None = None):
        levels = self.local_encoder_backbone(x)
        cls, reg = self.local_encoder_neck(levels)
        if mid is not None:
            for i, e in enumerate(levels):
                mid[f"local_encoder_backbone:out{i}"] = e
            mid["local_encoder_neck:cls0"] = cls[0]
            mid["local_encoder_neck:reg0"] = reg[0]
        return cls, reg


class OccEncoder(nnx.Module):
    """Official ``Ident`` wrapper (``occ_encoder_backbone``): calls ``local_aggregator``."""

    def __init__(self, channels: int, **kwargs):
        self.local_aggregator = VoxelAggregatorDual(channels, **kwargs)

    def __call__(self, x: jax.Array, mid: dict | None = None):
        return self.local_aggregator(x, mid)


class OccupancyDetector(nnx.Module):
    """Base of the detectors: attaches the shared 3-D half and runs it on the front end's voxel features.

    A subclass sets ``self.options`` (:class:`~voxdet_jax.nn.options.BuildOptions`; :meth:`_set_config` sets it
    with the config) and builds its front end,
    then calls :meth:`_build_occupancy` (which sets ``occ_encoder_backbone``, ``pts_bbox_head`` and
    ``pts_bbox_head_aux``, in that order), and in ``__call__`` passes its voxel features to
    :meth:`_occupancy_forward`. ``self.deterministic`` (``model.eval()`` sets it True) turns the aux head off.
    """

    options: BuildOptions

    def _set_config(self, config, config_class: type) -> BuildOptions:
        """Check ``config`` is a ``config_class``; set ``self.config``, ``self.deterministic = False`` (training
        mode, as ``build_model`` returns models) and ``self.options``; return the options."""
        if not isinstance(config, config_class):
            raise ValueError(f"config must be a {config_class.__name__}, got {type(config).__name__}")
        self.config = config
        self.deterministic = False
        self.options = BuildOptions.from_config(config)
        return self.options

    def _build_occupancy(self, cfg, *, occ_encoder_layers, rngs: nnx.Rngs) -> None:
        """Attach the shared modules from a model config (fields ``channels``, ``num_classes``, ``label_shape``,
        ``drop_path_rate``, ``sve``, ``head_width``, ``num_inst_layer``, ``sampler``, ``use_reg_branch``,
        ``use_cls_aggregation``, ``aux_head``), with ``occ_encoder_layers`` blocks per encoder stage."""
        c, options = cfg.channels, self.options
        self.occ_encoder_backbone = OccEncoder(
            c,
            num_layers=occ_encoder_layers,
            drop_path_rate=cfg.drop_path_rate,
            sve=cfg.sve,
            options=options,
            rngs=rngs,
        )
        self.pts_bbox_head = VoxDetHead(
            c,
            cfg.num_classes,
            head_channels=cfg.head_width,
            num_inst_layer=cfg.num_inst_layer,
            sampler=cfg.sampler,
            use_reg_branch=cfg.use_reg_branch,
            use_cls_aggregation=cfg.use_cls_aggregation,
            out_shape=cfg.label_shape,
            options=options,
            rngs=rngs,
        )
        if cfg.aux_head:
            self.pts_bbox_head_aux = OccHead(
                c, cfg.num_classes, head_channels=cfg.head_width, out_shape=cfg.label_shape, options=options, rngs=rngs
            )
        else:
            self.pts_bbox_head_aux = None

    def _occupancy_forward(
        self,
        voxel_feats: jax.Array,
        *,
        mid: dict | None = None,
        offset_scale: float | jax.Array = 1.0,
        sampler: str | None = None,
    ) -> dict:
        """``voxel_feats (B, X, Y, Z, C)`` -> ``{"logits", "offsets" (with the regression branch), "aux_logits"
        (training with the aux head)}``; intermediates into ``mid`` when given."""
        cls, reg = self.occ_encoder_backbone(voxel_feats, mid)
        use_reg = self.pts_bbox_head.use_reg_branch
        out = dict(self.pts_bbox_head(cls[0], reg[0] if use_reg else None, offset_scale=offset_scale, sampler=sampler))
        if self.pts_bbox_head_aux is not None and not self.deterministic:
            out["aux_logits"] = self.pts_bbox_head_aux(voxel_feats)
        return out
