"""``CGFormerSegDepth``: the camera model's depth pretraining (image backbone + neck + depth net + 2-D seg head).

Spec ``official_voxdet.md`` §7 ("Initialisation and pretraining"); the official detector
``mmdet3d_plugin/models/detectors/CGFormerSegDepth.py`` with ``configs/depth_pretrain.py`` (50k steps, lr 3e-4,
batch 8; preset ``depth_pretrain``). The released camera VoxDet starts from this checkpoint, loaded non-strictly
(:func:`voxdet_jax.porting.init_from.init_from`): it covers ``img_backbone``, ``img_neck`` and ``depth_net``, which
are built here by the same code as in :class:`~voxdet_jax.models.voxdet_camera.VoxDetCamera`
(:class:`~voxdet_jax.models.camera_front_end.CameraFrontEnd`). Module tree (torch attribute names)::

    img_backbone   CustomResNet (timm ResNet-50d, drop path 0.0)   -> 4 stage maps
    img_neck       SECONDFPN                                        -> (B, fH, fW, 4 * neck_channels)
    depth_net      GeometryDepth_Net                                -> context (B, fH, fW, C), depth (B, fH, fW, D)
    plugin_head    plugin_segmentation_head(C, seg_channels, classes) -> seg_logits (B, H, W, num_classes)

``(H, W)`` is the input size, ``(fH, fW) = (H / 8, W / 8)``; the seg head's three stride-2 deconvolutions bring
the 1/8 context back to the input resolution, where the LiDAR-projected labels ``gt_semantics`` are.

For the project's train step, two pure functions (the official ``forward_train`` split into forward and loss):

* :func:`forward` ``(model, batch) -> {"depth", "seg_logits"}``;
* :func:`loss` ``(outputs, batch, cfg) -> (total, {"loss_depth", "loss_voxel_ce"})`` =
  :func:`voxdet_jax.losses.depth_pretrain_loss` with the config's weights.

Batch keys (:data:`BATCH_KEYS`): ``img (B, H, W, 3)`` (or ``(B, 1, H, W, 3)``) float32 normalised, ``rots (B, 1,
3, 3)``, ``trans (B, 1, 3)``, ``intrins (B, 1, 4, 4)``, ``post_rots (B, 1, 3, 3)``, ``post_trans (B, 1, 3)``,
``bda (B, 4, 4)``, ``stereo_depth (B, H, W)`` metres, ``gt_depths (B, H, W)`` float32 LiDAR depth (0 = none),
``gt_semantics (B, H, W)`` uint8 (255 = none).

Difference from the official code, not numerical: ``forward_train`` computes the losses inside the model; here
the model returns its outputs and :func:`loss` computes them (as for the VoxDet models).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from voxdet_jax import losses
from voxdet_jax.configs.model import IMG_DOWNSAMPLE, DepthPretrainConfig
from voxdet_jax.models.camera_front_end import CAMERA_PARAM_NAMES, CameraFrontEnd
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.nn.seg_head import plugin_segmentation_head

__all__ = ["BATCH_KEYS", "CGFormerSegDepth", "forward", "loss", "seg_confusion"]

BATCH_KEYS = ("img", *CAMERA_PARAM_NAMES, "stereo_depth", "gt_depths", "gt_semantics")
"""The batch entries :func:`forward` and :func:`loss` read."""


class CGFormerSegDepth(CameraFrontEnd, nnx.Module):
    """The official ``CGFormerSegDepth``, configured by a :class:`~voxdet_jax.configs.model.DepthPretrainConfig`.

    ``__call__(img, cam_params, stereo_depth)`` with the inputs of :class:`~voxdet_jax.models.VoxDetCamera`
    (``img (B, 1, H, W, 3)`` or ``(B, H, W, 3)``, ``cam_params`` the six ``img_inputs[1:7]`` arrays or a mapping,
    ``stereo_depth (B, H, W)``; checked by :meth:`check_inputs`) -> ``{"depth": (B, fH, fW, D) float32, the
    aggregated depth distribution (official ``depth`` ``(B * N, D, fH, fW)``), "seg_logits": (B, H, W,
    num_classes)}`` (official ``segmentation`` ``(B, C, H, W)``; ``forward_test``'s ``pred``).

    Training mode (as ``build_model`` returns it): BatchNorm batch statistics (the depth net's camera-vector
    BatchNorm1d needs a batch of >= 2 images, as torch), the ASPP dropout (``dropout`` RNG stream); eval mode
    (``model.eval()``): running statistics, no dropout.
    """

    def __init__(self, config: DepthPretrainConfig, *, rngs: nnx.Rngs):
        if not isinstance(config, DepthPretrainConfig):
            raise ValueError(f"config must be a DepthPretrainConfig, got {type(config).__name__}")
        self.config = config
        self.options = BuildOptions(conv_impl=config.conv_impl, remat=config.remat, dtype=config.dtype)
        self._build_front_end(config, self.options, rngs)  # img_backbone, img_neck, depth_net
        self.plugin_head = plugin_segmentation_head(config.channels, config.seg_channels, config.num_classes, rngs=rngs)

    def __call__(self, img: jax.Array, cam_params, stereo_depth: jax.Array) -> dict[str, jax.Array]:
        img, cams, stereo_depth = self.check_inputs(img, cam_params, stereo_depth)
        context, depth = self.image_features(img, cams, stereo_depth)  # N = 1: (B, fH, fW, C), (B, fH, fW, D)
        seg_logits = self.plugin_head(context)
        return {"depth": depth.astype(jnp.float32), "seg_logits": seg_logits}


def _check_batch(batch, keys) -> None:
    missing = [k for k in keys if k not in batch]
    if missing:
        raise ValueError(f"batch: missing {missing} for the depth pretraining (needs {list(keys)})")


def forward(model: CGFormerSegDepth, batch) -> dict[str, jax.Array]:
    """The train / eval forward of the depth pretraining: ``model(img, cam params, stereo_depth)`` from ``batch``
    (keys :data:`BATCH_KEYS` but the targets) -> ``{"depth", "seg_logits"}``."""
    _check_batch(batch, BATCH_KEYS[:-2])
    return model(batch["img"], tuple(batch[k] for k in CAMERA_PARAM_NAMES), batch["stereo_depth"])


def _pretrain_config(cfg) -> DepthPretrainConfig:
    model_cfg = getattr(cfg, "model", cfg)  # an ExperimentConfig or the model config itself
    if not isinstance(model_cfg, DepthPretrainConfig):
        raise ValueError(
            f"cfg must be a DepthPretrainConfig (or an ExperimentConfig holding one), got {type(model_cfg).__name__}"
        )
    return model_cfg


def loss(outputs, batch, cfg) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The depth-pretraining loss of ``outputs`` (of :func:`forward`) against ``batch["gt_depths"]`` and
    ``batch["gt_semantics"]``: :func:`voxdet_jax.losses.depth_pretrain_loss` with ``cfg``'s ``dbound``,
    ``depth_loss_weight``, ``seg_loss_weight`` and ``depth_target`` (``cfg``: a
    :class:`~voxdet_jax.configs.model.DepthPretrainConfig` or an ``ExperimentConfig`` holding one).

    Returns ``(total, {"loss_depth": w_d * KLD, "loss_voxel_ce": w_s * CE})`` (the released loss-dict keys).
    """
    c = _pretrain_config(cfg)
    _check_batch(batch, ("gt_depths", "gt_semantics"))
    return losses.depth_pretrain_loss(
        outputs,
        batch["gt_depths"],
        batch["gt_semantics"],
        downsample=IMG_DOWNSAMPLE,
        dbound=c.dbound,
        depth_weight=c.depth_loss_weight,
        seg_weight=c.seg_loss_weight,
        depth_target=c.depth_target,
    )


def seg_confusion(outputs, batch, num_classes: int) -> jax.Array:
    """Confusion matrix ``(num_classes, num_classes)`` int32 (rows: label, columns: prediction) of the seg head's
    argmax on the pixels the loss counts (LiDAR depth > 0 and a label != 255): the validation signal of a
    pretraining run (the official validation logs nothing for it)."""
    pred = jnp.argmax(outputs["seg_logits"], axis=-1).astype(jnp.int32)
    target = batch["gt_semantics"].astype(jnp.int32)
    valid = (batch["gt_depths"] > 0) & (target != losses.IGNORE_INDEX) & (target < num_classes)
    idx = jnp.where(valid, target * num_classes + pred, 0)
    counts = jnp.zeros((num_classes * num_classes,), jnp.int32).at[idx.ravel()].add(valid.ravel().astype(jnp.int32))
    return counts.reshape(num_classes, num_classes)
