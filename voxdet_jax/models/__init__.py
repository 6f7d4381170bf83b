"""Whole networks assembled from :mod:`voxdet_jax.nn` blocks; :func:`build_model` builds one from its config.

Configs live in :mod:`voxdet_jax.configs` (JAX-free); :data:`MODELS` maps a config's ``kind`` to its module.
"""

from __future__ import annotations

from flax import nnx

from voxdet_jax.models.cgformer_seg_depth import CGFormerSegDepth
from voxdet_jax.models.voxdet_camera import VoxDetCamera
from voxdet_jax.models.voxdet_lidar import VoxDetLiDAR

__all__ = ["MODELS", "CGFormerSegDepth", "VoxDetCamera", "VoxDetLiDAR", "build_model"]

# config kind (voxdet_jax.configs.model.MODEL_CONFIGS) -> model class
MODELS: dict[str, type[nnx.Module]] = {
    "voxdet_l": VoxDetLiDAR,
    "voxdet_c": VoxDetCamera,
    "cgformer_seg_depth": CGFormerSegDepth,  # the camera model's depth pretraining (spec §7)
}


def build_model(config, *, seed: int = 0) -> nnx.Module:
    """A freshly initialised model for ``config`` (``params`` RNG ``seed``, ``dropout`` RNG ``seed + 1``).

    ``config`` is any registered model config (:class:`voxdet_jax.configs.VoxDetLiDARConfig`,
    :class:`voxdet_jax.configs.VoxDetCameraConfig`, :class:`voxdet_jax.configs.DepthPretrainConfig`). For a
    parameter count without materialising the weights: ``nnx.eval_shape(lambda: build_model(cfg))``.
    """
    kind = getattr(type(config), "kind", None)
    if kind not in MODELS:
        raise ValueError(
            f"config must be a registered model config (kinds {tuple(MODELS)}), got {type(config).__name__}"
        )
    return MODELS[kind](config, rngs=nnx.Rngs(params=seed, dropout=seed + 1))
