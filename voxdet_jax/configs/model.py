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

:data:`MODEL_CONFIGS` maps each ``kind`` to its class; :func:`model_config_from_dict` reads a ``config.json``
model section (files written before the tag existed have no ``kind`` and are VoxDet-L).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

from voxdet_jax.choices import CONV_IMPLS, DTYPES, SAMPLERS, SVE_MODES, check_choice
from voxdet_jax.configs._fields import from_fields, int_tuple

__all__ = ["ABLATION_ROWS", "MODEL_CONFIGS", "VoxDetLiDARConfig", "model_config_from_dict", "model_config_to_dict"]


@dataclass(frozen=True)
class VoxDetLiDARConfig:
    """Hyper-parameters of :class:`voxdet_jax.models.voxdet_lidar.VoxDetLiDAR` (released values as defaults).

    ``kind = "voxdet_l"`` tags it in ``config.json`` and :data:`MODEL_CONFIGS`.

    Fields:
      num_classes: semantic classes incl. empty (20 for SemanticKITTI).
      channels: feature width of every 3-D stage (128).
      label_shape: label grid ``(X, Y, Z)`` (256, 256, 32); the feature grid is ``label_shape // 2`` (the LiDAR
        encoder's ``coarse_ratio=2``), the offsets live at ``label_shape // 4``. Must be divisible by 8.
      point_cloud_range: ``(xmin, ymin, zmin, xmax, ymax, zmax)`` metres (for the data pipeline's ``grid_ind``).
      point_in_channels: per-point features (6).
      backbone_layers: blocks per stage of ``voxel_backbone`` (ResNet3D, BN downsample) (2, 2, 2).
      occ_encoder_layers: blocks per stage of ``local_encoder_backbone`` (ResNet3D, GN downsample) (3, 3, 3).
      drop_path_rate: max drop-path rate of both ResNet3Ds (0.3).
      num_groups: GroupNorm groups everywhere (32).
      head_channels: hidden width of the head / aux head conv branches; ``None`` = ``channels // 2`` (the
        official rule, 64 at 128).
      num_inst_layer: offset-guided aggregation layers (4).
      sampler: ``"official"`` / ``"paper"`` aggregation sampling (spec §10).
      use_reg_branch, use_cls_aggregation, sve: ablation switches (module docstring, :data:`ABLATION_ROWS`).
      aux_head: build the auxiliary OccHead on the LSS-FPN output (training only).
      conv_impl: one of :data:`voxdet_jax.choices.CONV_IMPLS` (``"xla"`` portable; ``"fold"`` / ``"winograd"``
        written for XLA:CPU, same numbers up to float32 rounding; ``docs/performance.md`` compares them).
      dtype: compute dtype ``"float32"`` / ``"bfloat16"`` (parameters stay float32).
      remat: recompute activations in the backward pass (``jax.checkpoint``) per residual block and per head
        stage: less memory, more compute.
    """

    kind: ClassVar[str] = "voxdet_l"

    num_classes: int = 20
    channels: int = 128
    label_shape: tuple[int, int, int] = (256, 256, 32)
    point_cloud_range: tuple[float, float, float, float, float, float] = (0.0, -25.6, -2.0, 51.2, 25.6, 4.4)
    point_in_channels: int = 6
    backbone_layers: tuple[int, ...] = (2, 2, 2)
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
        set_ = object.__setattr__  # frozen: normalise lists to tuples in place
        set_(self, "label_shape", int_tuple(self.label_shape, 3, "label_shape"))
        set_(self, "backbone_layers", int_tuple(self.backbone_layers, 3, "backbone_layers"))
        set_(self, "occ_encoder_layers", int_tuple(self.occ_encoder_layers, 3, "occ_encoder_layers"))
        pcr = tuple(float(v) for v in self.point_cloud_range)
        if len(pcr) != 6 or any(pcr[i] >= pcr[i + 3] for i in range(3)):
            raise ValueError(f"point_cloud_range must be (xmin, ymin, zmin, xmax, ymax, zmax), got {pcr}")
        set_(self, "point_cloud_range", pcr)
        if self.num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {self.num_classes}")
        if any(s <= 0 or s % 8 for s in self.label_shape):
            raise ValueError(f"label_shape entries must be positive multiples of 8, got {self.label_shape}")
        if self.channels <= 0 or self.channels % self.num_groups:
            raise ValueError(
                f"channels ({self.channels}) must be a positive multiple of num_groups ({self.num_groups})"
            )
        hc = self.head_width
        if hc <= 0 or hc % self.num_groups:
            raise ValueError(f"head_channels ({hc}) must be a positive multiple of num_groups ({self.num_groups})")
        if min(self.backbone_layers) < 1 or min(self.occ_encoder_layers) < 1:
            raise ValueError(
                f"every ResNet3D stage needs >= 1 block, got {self.backbone_layers} / {self.occ_encoder_layers}"
            )
        if not 0.0 <= self.drop_path_rate < 1.0:
            raise ValueError(f"drop_path_rate must be in [0, 1), got {self.drop_path_rate}")
        if self.num_inst_layer < 0:
            raise ValueError(f"num_inst_layer must be >= 0, got {self.num_inst_layer}")
        if self.point_in_channels < 1:
            raise ValueError(f"point_in_channels must be >= 1, got {self.point_in_channels}")
        for name, value, allowed in (
            ("sampler", self.sampler, SAMPLERS),
            ("sve", self.sve, SVE_MODES),
            ("conv_impl", self.conv_impl, CONV_IMPLS),
            ("dtype", self.dtype, DTYPES),
        ):
            check_choice(name, value, allowed)
        if self.use_cls_aggregation and not self.use_reg_branch:
            raise ValueError("use_cls_aggregation=True needs use_reg_branch=True (it samples at the regressed offsets)")
        if not self.use_reg_branch and self.sve not in ("shared", "none"):
            raise ValueError(
                f"sve={self.sve!r} builds a separate regression FPN branch; without use_reg_branch use sve='shared' "
                "or 'none'"
            )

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

    @property
    def voxel_size(self) -> tuple[float, float, float]:
        """Label voxel size in metres per axis (released 0.2 m)."""
        r = self.point_cloud_range
        return tuple((r[i + 3] - r[i]) / self.label_shape[i] for i in range(3))  # type: ignore[return-value]

    def replace(self, **overrides) -> VoxDetLiDARConfig:
        """A copy with ``overrides`` applied (validated again); unknown names raise ``ValueError``."""
        names = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise ValueError(f"unknown VoxDetLiDARConfig field(s) {bad}; valid: {sorted(names)}")
        return dataclasses.replace(self, **overrides)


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
MODEL_CONFIGS: dict[str, type] = {VoxDetLiDARConfig.kind: VoxDetLiDARConfig}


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
