"""Model configurations, one frozen dataclass per model, tagged by ``kind``; JAX-free.

:class:`VoxDetLiDARConfig` (``kind = "voxdet_l"``): VoxDet-L, spec §1 (the released
``configs/voxdet-semnatickitti-lidar.py``), §4.8 (parameter counts), §10.15. Its ablation switches, after the
paper's ablation table (rows (a)-(f), :data:`ABLATION_ROWS`; the released code only contains the full model, so
the row mapping is our reading of the table, spec §4.8 / open question 6):

* ``use_reg_branch=False`` -- no regression branch (no ``bbox_convs``, no ``offsets`` output, no aggregation);
* ``use_cls_aggregation=False`` -- no offset-guided classification aggregation (no ``refine_conv``);
* ``sve`` -- the occupancy-encoder neck, one of :data:`voxdet_jax.choices.SVE_MODES`: ``"decoupled"`` (released:
  separate cls/reg FPN branches, each with TPV modules), ``"shared"`` (one FPN branch with TPV modules feeding
  both tasks), ``"cls"`` / ``"reg"`` (TPV modules only in that branch), ``"none"`` (one plain FPN branch).

:class:`VoxDetCameraConfig` (``kind = "voxdet_c"``): the camera VoxDet (official ``VoxDet`` with
``configs/voxdet-semantickitti-cam.py`` / ``voxdet-kitt360-cam.py``), spec §2, §4.8. Both extend
:class:`OccupancyConfig`, the one home of the fields of the shared 3-D half (occupancy encoder, SD-FPN, heads),
and both take the ablation switches above. The camera model's image / depth front end has its own home,
:class:`CameraFrontEndConfig`, shared with

:class:`DepthPretrainConfig` (``kind = "cgformer_seg_depth"``): the camera model's depth pretraining (official
``CGFormerSegDepth`` with ``configs/depth_pretrain.py``), spec §7: the front end plus a 2-D segmentation head.

:data:`MODEL_CONFIGS` maps each ``kind`` to its class; :func:`model_config_from_dict` reads a ``config.json``
model section (files written before the tag existed have no ``kind`` and are VoxDet-L).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

from voxdet_jax.choices import CONV_IMPLS, DTYPES, FIDELITIES, SAMPLERS, SVE_MODES, check_choice
from voxdet_jax.configs._fields import from_fields, int_tuple

__all__ = [
    "ABLATION_ROWS",
    "FRONT_END_FIELDS",
    "MODEL_CONFIGS",
    "CameraFrontEndConfig",
    "DepthPretrainConfig",
    "LabelGridConfig",
    "OccupancyConfig",
    "VoxDetCameraConfig",
    "VoxDetLiDARConfig",
    "model_config_from_dict",
    "model_config_to_dict",
]


def _check_occupancy(cfg) -> None:
    """Validate and normalise (in place: the dataclass is frozen) the shared 3-D-half fields of ``cfg``."""
    set_ = object.__setattr__
    set_(cfg, "occ_encoder_layers", int_tuple(cfg.occ_encoder_layers, 3, "occ_encoder_layers"))
    if cfg.num_classes < 2:
        raise ValueError(f"num_classes must be >= 2, got {cfg.num_classes}")
    if any(s <= 0 or s % 8 for s in cfg.label_shape):
        raise ValueError(f"label_shape entries must be positive multiples of 8, got {cfg.label_shape}")
    if cfg.channels <= 0 or cfg.channels % cfg.num_groups:
        raise ValueError(f"channels ({cfg.channels}) must be a positive multiple of num_groups ({cfg.num_groups})")
    hc = cfg.head_width
    if hc <= 0 or hc % cfg.num_groups:
        raise ValueError(f"head_channels ({hc}) must be a positive multiple of num_groups ({cfg.num_groups})")
    if min(cfg.occ_encoder_layers) < 1:
        raise ValueError(f"every ResNet3D stage needs >= 1 block, got occ_encoder_layers={cfg.occ_encoder_layers}")
    if not 0.0 <= cfg.drop_path_rate < 1.0:
        raise ValueError(f"drop_path_rate must be in [0, 1), got {cfg.drop_path_rate}")
    if cfg.num_inst_layer < 0:
        raise ValueError(f"num_inst_layer must be >= 0, got {cfg.num_inst_layer}")
    for name, value, allowed in (
        ("sampler", cfg.sampler, SAMPLERS),
        ("sve", cfg.sve, SVE_MODES),
        ("conv_impl", cfg.conv_impl, CONV_IMPLS),
        ("dtype", cfg.dtype, DTYPES),
    ):
        check_choice(name, value, allowed)
    if cfg.use_cls_aggregation and not cfg.use_reg_branch:
        raise ValueError("use_cls_aggregation=True needs use_reg_branch=True (it samples at the regressed offsets)")
    if not cfg.use_reg_branch and cfg.sve not in ("shared", "none"):
        raise ValueError(
            f"sve={cfg.sve!r} builds a separate regression FPN branch; without use_reg_branch use sve='shared' "
            "or 'none'"
        )


@dataclass(frozen=True)
class _ModelConfigBase:
    """What every model config shares: :meth:`replace` and the end of the cooperative ``__post_init__`` chain
    (a config class may combine :class:`OccupancyConfig` and :class:`CameraFrontEndConfig`)."""

    def __post_init__(self):
        pass

    def replace(self, **overrides):
        """A copy with ``overrides`` applied (validated again); unknown names raise ``ValueError``."""
        names = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise ValueError(f"unknown {type(self).__name__} field(s) {bad}; valid: {sorted(names)}")
        return dataclasses.replace(self, **overrides)


@dataclass(frozen=True)
class LabelGridConfig(_ModelConfigBase):
    """The label grid, one home: the 3-D half's output grid (:class:`OccupancyConfig`) and the scene grid a model's
    data is read at (the depth pretraining's, :class:`DepthPretrainConfig`: its data pipeline reads the same scenes
    as the camera model's, as the official ``depth_pretrain.py`` keeps ``occ_size`` / ``point_cloud_range``).

      label_shape: label grid ``(X, Y, Z)`` (256, 256, 32).
      point_cloud_range: ``(xmin, ymin, zmin, xmax, ymax, zmax)`` metres of the label grid.
    """

    label_shape: tuple[int, int, int] = (256, 256, 32)
    point_cloud_range: tuple[float, float, float, float, float, float] = (0.0, -25.6, -2.0, 51.2, 25.6, 4.4)

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "label_shape", int_tuple(self.label_shape, 3, "label_shape"))
        if min(self.label_shape) < 1:
            raise ValueError(f"label_shape entries must be positive, got {self.label_shape}")
        pcr = tuple(float(v) for v in self.point_cloud_range)
        if len(pcr) != 6 or any(pcr[i] >= pcr[i + 3] for i in range(3)):
            raise ValueError(f"point_cloud_range must be (xmin, ymin, zmin, xmax, ymax, zmax), got {pcr}")
        set_(self, "point_cloud_range", pcr)
        super().__post_init__()

    @property
    def voxel_size(self) -> tuple[float, float, float]:
        """Label voxel size in metres per axis (released 0.2 m)."""
        r = self.point_cloud_range
        return tuple((r[i + 3] - r[i]) / self.label_shape[i] for i in range(3))  # type: ignore[return-value]


@dataclass(frozen=True)
class OccupancyConfig(LabelGridConfig):
    """The fields of the 3-D half every detector shares (:mod:`voxdet_jax.models.occupancy`), one home.

    Not a model config by itself (no ``kind``): :class:`VoxDetLiDARConfig` and :class:`VoxDetCameraConfig` extend
    it with their front end's fields. Defaults are the released values (spec §1.5-1.7, §2.7).

    Fields:
      num_classes: semantic classes incl. empty (20 for SemanticKITTI, 19 for KITTI-360).
      channels: feature width of every 3-D stage (128); the camera model's context / VoxFormer width too.
      label_shape, point_cloud_range: of :class:`LabelGridConfig`; the feature grid is ``label_shape // 2``, the
        offsets live at ``label_shape // 4``; here ``label_shape`` must be divisible by 8.
      occ_encoder_layers: blocks per stage of ``local_encoder_backbone`` (ResNet3D, GN downsample): LiDAR
        (3, 3, 3), camera (2, 2, 2).
      drop_path_rate: max drop-path rate of the ResNet3Ds (0.3).
      num_groups: GroupNorm groups of the 3-D half (32).
      head_channels: hidden width of the head / aux head conv branches; ``None`` = ``channels // 2`` (the
        official rule, 64 at 128).
      num_inst_layer: offset-guided aggregation layers (4).
      sampler: ``"official"`` / ``"paper"`` aggregation sampling (spec §10).
      use_reg_branch, use_cls_aggregation, sve: ablation switches (module docstring, :data:`ABLATION_ROWS`).
      aux_head: build the auxiliary OccHead (training only).
      conv_impl: one of :data:`voxdet_jax.choices.CONV_IMPLS` (``"xla"`` portable; ``"fold"`` / ``"winograd"``
        written for XLA:CPU, same numbers up to float32 rounding; ``docs/performance.md`` compares them).
      dtype: compute dtype ``"float32"`` / ``"bfloat16"`` (parameters stay float32).
      remat: recompute activations in the backward pass (``jax.checkpoint``) per residual block and per head
        stage: less memory, more compute.
    """

    num_classes: int = 20
    channels: int = 128
    occ_encoder_layers: tuple[int, ...] = (3, 3, 3)
    drop_path_rate: float = 0.3
    num_groups: int = 32
    head_channels: int | None = 64
    num_inst_layer: int = 4
    sampler: str = "official"
    use_reg_branch: bool = True
    use_cls_aggregation: bool = True
    sve: str = "decoupled"
    aux_head: bool = True
    conv_impl: str = "xla"
    dtype: str = "float32"
    remat: bool = False

    def __post_init__(self):
        super().__post_init__()  # LabelGridConfig normalises the grid first
        _check_occupancy(self)

    # derived shapes ------------------------------------------------------------------------------------------
    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """The coarse feature grid ``label_shape // 2`` (released 128x128x16)."""
        return tuple(s // 2 for s in self.label_shape)  # type: ignore[return-value]

    @property
    def offset_shape(self) -> tuple[int, int, int]:
        """The offsets' grid ``label_shape // 4`` (released 64x64x8)."""
        return tuple(s // 4 for s in self.label_shape)  # type: ignore[return-value]

    @property
    def head_width(self) -> int:
        """``head_channels`` or ``channels // 2``."""
        return int(self.head_channels) if self.head_channels is not None else self.channels // 2


@dataclass(frozen=True)
class VoxDetLiDARConfig(OccupancyConfig):
    """Hyper-parameters of :class:`voxdet_jax.models.voxdet_lidar.VoxDetLiDAR` (released values as defaults).

    ``kind = "voxdet_l"`` tags it in ``config.json`` and :data:`MODEL_CONFIGS`. The shared 3-D-half fields are
    those of :class:`OccupancyConfig` (occupancy encoder ``(3, 3, 3)`` here); the LiDAR front end adds:

      point_in_channels: per-point features (6).
      backbone_layers: blocks per stage of ``voxel_backbone`` (ResNet3D, BN downsample) (2, 2, 2).

    The feature grid ``label_shape // 2`` is the LiDAR encoder's ``coarse_ratio=2``.
    """

    kind: ClassVar[str] = "voxdet_l"

    point_in_channels: int = 6
    backbone_layers: tuple[int, ...] = (2, 2, 2)

    def __post_init__(self):
        object.__setattr__(self, "backbone_layers", int_tuple(self.backbone_layers, 3, "backbone_layers"))
        if min(self.backbone_layers) < 1:
            raise ValueError(f"every ResNet3D stage needs >= 1 block, got backbone_layers={self.backbone_layers}")
        if self.point_in_channels < 1:
            raise ValueError(f"point_in_channels must be >= 1, got {self.point_in_channels}")
        super().__post_init__()


# The camera model's fixed structure (spec §2): the depth net's camera vector, the SECONDFPN strides (stage
# strides 4, 8, 16, 32 -> all at 1/8), the feature stride.
CAMERA_CHANNELS = 33
IMG_NECK_UPSAMPLE_STRIDES = (0.5, 1, 2, 4)
IMG_DOWNSAMPLE = 8


@dataclass(frozen=True)
class CameraFrontEndConfig(_ModelConfigBase):
    """The fields of the image / depth front end (CGFormer's ``img_backbone``, ``img_neck``, ``depth_net``), one
    home for the camera VoxDet (:class:`VoxDetCameraConfig`) and its depth pretraining
    (:class:`DepthPretrainConfig`), so a pretraining run and the camera model it initialises agree by construction.

    Not a model config by itself (no ``kind``). Defaults are the released values (spec §2.1-2.3, §4.8):

      input_size: network input ``(H, W)`` (384, 1280) (KITTI-360: (384, 1408)); multiples of 32 whose feature
        map ``(H / 8, W / 8)`` is a multiple of 4 (the stereo and 3-D U-Nets halve it twice).
      dbound: ``(min, max, step)`` depth bins in metres (2, 58, 0.5) -> :attr:`depth_bins` = 112 (the depth
        aggregation's ``Attention(112)`` is hard-coded to this count in the official code).
      img_stem_width: ResNet-50d deep-stem width (timm ``stem_width``, 32).
      img_widths: bottleneck widths per stage (timm ``channels``, (64, 128, 256, 512)); the stage outputs are 4x.
      img_layers: bottlenecks per stage ((3, 4, 6, 3): ResNet-50).
      img_drop_path_rate: timm ``drop_path_rate`` of the image backbone (0.5, the ``CustomResNet`` default; the
        depth pretraining sets 0.0).
      neck_channels: ``SECONDFPN`` output width per level (128; concatenated 4 x 128 = ``numC_input`` 512).
      depth_agg_channels: ``DepthAggregation`` embed width (32).
      aspp_dropout: the depth net's ASPP ``Dropout`` rate (0.5), train mode only; 0 makes it deterministic.

    The context width ``numC_Trans`` is the model config's ``channels``. Derived: :attr:`feature_map_shape`
    (48, 160), :attr:`depth_bins`, :attr:`img_neck_in_channels`.
    """

    input_size: tuple[int, int] = (384, 1280)
    dbound: tuple[float, float, float] = (2.0, 58.0, 0.5)
    img_stem_width: int = 32
    img_widths: tuple[int, ...] = (64, 128, 256, 512)
    img_layers: tuple[int, ...] = (3, 4, 6, 3)
    img_drop_path_rate: float = 0.5
    neck_channels: int = 128
    depth_agg_channels: int = 32
    aspp_dropout: float = 0.5

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "input_size", int_tuple(self.input_size, 2, "input_size"))
        set_(self, "img_widths", int_tuple(self.img_widths, 4, "img_widths"))
        set_(self, "img_layers", int_tuple(self.img_layers, 4, "img_layers"))
        db = tuple(float(v) for v in self.dbound)
        if len(db) != 3 or not (db[2] > 0 and db[1] > db[0]):
            raise ValueError(f"dbound must be (min, max, step) with max > min and step > 0, got {db}")
        set_(self, "dbound", db)
        h, w = self.input_size
        fh, fw = h // IMG_DOWNSAMPLE, w // IMG_DOWNSAMPLE
        if h <= 0 or w <= 0 or h % 32 or w % 32 or fh % 4 or fw % 4:
            raise ValueError(
                f"input_size must be (H, W) multiples of 32 with H/8 and W/8 multiples of 4, got {self.input_size}"
            )
        for name in ("img_stem_width", "neck_channels", "depth_agg_channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if min(self.img_widths) < 1 or min(self.img_layers) < 1:
            raise ValueError(f"img_widths / img_layers must be >= 1, got {self.img_widths} / {self.img_layers}")
        for name in ("img_drop_path_rate", "aspp_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if self.depth_agg_channels % 2 or self.depth_agg_channels < 8:
            raise ValueError(
                f"depth_agg_channels must be even (GroupNorm(2) in its U-Net) and >= 8 (its channel gate squeezes to "
                f"depth_agg_channels // 8), got {self.depth_agg_channels}"
            )
        super().__post_init__()

    @property
    def feature_map_shape(self) -> tuple[int, int]:
        """The image feature map ``(H / 8, W / 8)`` (released 48x160)."""
        return (self.input_size[0] // IMG_DOWNSAMPLE, self.input_size[1] // IMG_DOWNSAMPLE)

    @property
    def depth_bins(self) -> int:
        """``len(arange(*dbound))`` (released 112), computed like torch/NumPy ``arange``."""
        lo, hi, step = self.dbound
        return max(int(math.ceil((hi - lo) / step)), 0)

    @property
    def img_neck_in_channels(self) -> tuple[int, ...]:
        """The backbone stage outputs ``4 * img_widths`` (released 256, 512, 1024, 2048)."""
        return tuple(4 * w for w in self.img_widths)


FRONT_END_FIELDS = tuple(f.name for f in dataclasses.fields(CameraFrontEndConfig))
"""The names of the :class:`CameraFrontEndConfig` fields (what a pretraining and its camera model share)."""


@dataclass(frozen=True)
class VoxDetCameraConfig(CameraFrontEndConfig, OccupancyConfig):
    """Hyper-parameters of :class:`voxdet_jax.models.voxdet_camera.VoxDetCamera` (official ``VoxDet`` with
    ``configs/voxdet-semantickitti-cam.py``; released values as defaults, spec §2, §4.8).

    ``kind = "voxdet_c"``. The shared 3-D-half fields are those of :class:`OccupancyConfig` (occupancy encoder
    ``(2, 2, 2)`` here; ``channels`` is also the depth net's context width ``numC_Trans`` and the VoxFormer
    ``embed_dims``); the image / depth front end's are those of :class:`CameraFrontEndConfig`. The camera model
    adds:

      voxformer_layers, voxformer_heads, voxformer_points: VoxFormer encoder layers (3), DFA3D heads (8) and
        sampling points (8) (one level, one camera).
      voxformer_dropout: the VoxFormer layers' attention-output and FFN dropout (0.1). Train mode only; 0 makes
        training deterministic (the official fixtures' setting, with ``aspp_dropout=0``).
      voxformer_max_queries: the VoxFormer head's static query capacity per sample (``max_queries`` of
        :class:`voxdet_jax.nn.voxformer.VoxFormerHeadCrossAttention`: less memory, the all-voxel path as the
        fallback when a sample has more proposal voxels), or ``None`` (every voxel is a query slot).
      visibility_mask: the VoxFormer encoder's visibility mask, ``"official"`` (the released view bug: the depth
        test on the normalised depth, spec §2.6) or ``"paper"`` (depth > 1e-5 m).

    Derived: :attr:`feature_map_shape` (48, 160), :attr:`depth_bins`, :attr:`grid_config` (the LSS grid at the
    feature resolution ``label_shape // 2``).
    """

    kind: ClassVar[str] = "voxdet_c"

    occ_encoder_layers: tuple[int, ...] = (2, 2, 2)
    voxformer_layers: int = 3
    voxformer_heads: int = 8
    voxformer_points: int = 8
    voxformer_dropout: float = 0.1
    voxformer_max_queries: int | None = None
    visibility_mask: str = "official"

    def __post_init__(self):
        for name in ("voxformer_layers", "voxformer_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.voxformer_heads < 1 or self.channels % self.voxformer_heads:
            raise ValueError(
                f"channels ({self.channels}) must be a multiple of voxformer_heads ({self.voxformer_heads})"
            )
        if not 0.0 <= self.voxformer_dropout < 1.0:
            raise ValueError(f"voxformer_dropout must be in [0, 1), got {self.voxformer_dropout}")
        check_choice("visibility_mask", self.visibility_mask, FIDELITIES)
        if self.voxformer_max_queries is not None and self.voxformer_max_queries < 1:
            raise ValueError(f"voxformer_max_queries must be None or >= 1, got {self.voxformer_max_queries}")
        super().__post_init__()  # CameraFrontEndConfig, then OccupancyConfig

    @property
    def grid_config(self) -> dict[str, tuple[float, float, float]]:
        """The official ``grid_config``: ``xbound/ybound/zbound`` = (min, max, 2 x label voxel) per axis, ``dbound``."""
        r, vs = self.point_cloud_range, self.voxel_size
        out = {f"{a}bound": (r[i], r[i + 3], 2 * vs[i]) for i, a in enumerate("xyz")}
        out["dbound"] = self.dbound
        return out


# The depth pretraining's segmentation head: three stride-2 deconvolutions from the 1/8 feature map back to the
# input resolution (the official plugin_segmentation_head with out_channel_list of length 3).
SEG_HEAD_UPSAMPLINGS = 3


@dataclass(frozen=True)
class DepthPretrainConfig(CameraFrontEndConfig, LabelGridConfig):
    """Hyper-parameters of :class:`voxdet_jax.models.cgformer_seg_depth.CGFormerSegDepth`, the camera model's depth
    pretraining (official ``CGFormerSegDepth`` with ``configs/depth_pretrain.py``; released values as defaults,
    spec §7 "Initialisation and pretraining").

    ``kind = "cgformer_seg_depth"``. The image / depth front end's fields are those of
    :class:`CameraFrontEndConfig` (``img_drop_path_rate`` 0.0 here, as released); :meth:`from_camera` takes them
    from a :class:`VoxDetCameraConfig`, so the pretrained ``img_backbone`` / ``img_neck`` / ``depth_net`` load into
    that camera model (:func:`voxdet_jax.porting.init_from.init_from`). The pretraining adds:

      num_classes: classes of the 2-D segmentation head (20; KITTI-360 19).
      channels: the depth net's context width ``numC_Trans`` (128), the segmentation head's input.
      seg_channels: the segmentation head's ``out_channel_list`` ((128, 64, 32)): one stride-2 deconvolution
        each, 3 of them (1/8 -> the input resolution, where the LiDAR-projected labels are).
      depth_loss_weight: ``GeometryDepth_Net(loss_depth_weight=...)`` (1.0, the default the config keeps).
      seg_loss_weight: weight of the head's ``loss_voxel_ce`` (1.0: the Lightning module sums the loss dict).
      depth_target: the KLD depth target, ``"official"`` (the released ``generate_guassian_depth_target``: the
        Gaussian's mean and std are divided by the bin width but the bin edges are not, so for the released 0.5 m
        bins the target peaks at twice the LiDAR depth) or ``"paper"`` (edges and mean in the same unit: the
        target peaks at the LiDAR depth); see :func:`voxdet_jax.losses.depth_kld_loss`.
      conv_impl, dtype, remat: build options of the front end, as in :class:`OccupancyConfig`.

    ``label_shape`` / ``point_cloud_range`` (:class:`LabelGridConfig`) are not used by the model: they say which
    grid the data pipeline reads the scenes at (the camera model's, by :meth:`from_camera`).
    """

    kind: ClassVar[str] = "cgformer_seg_depth"

    num_classes: int = 20
    channels: int = 128
    img_drop_path_rate: float = 0.0
    seg_channels: tuple[int, ...] = (128, 64, 32)
    depth_loss_weight: float = 1.0
    seg_loss_weight: float = 1.0
    depth_target: str = "official"
    conv_impl: str = "xla"
    dtype: str = "float32"
    remat: bool = False

    def __post_init__(self):
        object.__setattr__(self, "seg_channels", int_tuple(self.seg_channels, SEG_HEAD_UPSAMPLINGS, "seg_channels"))
        if min(self.seg_channels) < 1:
            raise ValueError(f"seg_channels must be >= 1, got {self.seg_channels}")
        if self.num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {self.num_classes}")
        if self.channels < 1:
            raise ValueError(f"channels must be >= 1, got {self.channels}")
        for name in ("depth_loss_weight", "seg_loss_weight"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name, value, allowed in (
            ("depth_target", self.depth_target, FIDELITIES),
            ("conv_impl", self.conv_impl, CONV_IMPLS),
            ("dtype", self.dtype, DTYPES),
        ):
            check_choice(name, value, allowed)
        super().__post_init__()

    @classmethod
    def from_camera(cls, camera: VoxDetCameraConfig, **overrides) -> DepthPretrainConfig:
        """The pretraining of ``camera``: its front-end fields, label grid, ``num_classes``, ``channels`` and build
        options, ``img_drop_path_rate=0.0`` (released), then ``overrides`` (e.g. ``seg_channels``)."""
        if not isinstance(camera, VoxDetCameraConfig):
            raise ValueError(f"camera must be a VoxDetCameraConfig, got {type(camera).__name__}")
        shared = {name: getattr(camera, name) for name in FRONT_END_FIELDS}
        shared.update(
            label_shape=camera.label_shape,
            point_cloud_range=camera.point_cloud_range,
            num_classes=camera.num_classes,
            channels=camera.channels,
            conv_impl=camera.conv_impl,
            dtype=camera.dtype,
            remat=camera.remat,
            img_drop_path_rate=0.0,
        )
        return cls(**{**shared, **overrides})


# Ablation rows of the paper's table, as overrides of a base config (our reading; see the module docstring).
ABLATION_ROWS: dict[str, dict[str, Any]] = {
    "a": dict(use_reg_branch=False, use_cls_aggregation=False, sve="none"),  # baseline, plain FPN
    "b": dict(use_reg_branch=True, use_cls_aggregation=False, sve="none"),  # + regression branch
    "c": dict(use_reg_branch=True, use_cls_aggregation=True, sve="none"),  # + offset-guided aggregation
    "d": dict(use_reg_branch=True, use_cls_aggregation=True, sve="shared"),  # + task-shared SVE
    "e": dict(use_reg_branch=True, use_cls_aggregation=True, sve="cls"),  # + decoupled FPN, TPV on cls only
    "f": dict(use_reg_branch=True, use_cls_aggregation=True, sve="decoupled"),  # full VoxDet
}


# kind -> config class; a new model registers its config here (and its module in voxdet_jax.models.MODELS)
MODEL_CONFIGS: dict[str, type] = {
    VoxDetLiDARConfig.kind: VoxDetLiDARConfig,
    VoxDetCameraConfig.kind: VoxDetCameraConfig,
    DepthPretrainConfig.kind: DepthPretrainConfig,
}


def model_config_from_dict(d: dict, where: str = "model"):
    """The model config of a ``config.json`` model section: ``d["kind"]`` picks the class (absent: VoxDet-L)."""
    if not isinstance(d, dict):
        raise ValueError(f"{where} config must be a mapping, got {type(d).__name__}")
    d = dict(d)
    kind = d.pop("kind", VoxDetLiDARConfig.kind)
    if kind not in MODEL_CONFIGS:
        raise ValueError(f"{where}.kind must be one of {tuple(MODEL_CONFIGS)}, got {kind!r}")
    return from_fields(MODEL_CONFIGS[kind], d, where)


def model_config_to_dict(config) -> dict:
    """``config`` as a JSON-ready dict with its ``kind`` first (inverse of :func:`model_config_from_dict`)."""
    return {"kind": type(config).kind, **dataclasses.asdict(config)}
