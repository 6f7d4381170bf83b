"""Official mmdet-style ``model`` config dicts -> :class:`~voxdet_jax.configs.VoxDetLiDARConfig`, JAX-free.

Kept apart from :mod:`voxdet_jax.porting.convert` (which needs JAX and Flax) so that ``voxdet-jax convert`` can
build and check the config of a conversion before anything heavy is imported.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from voxdet_jax.configs import VoxDetLiDARConfig

__all__ = ["config_from_official", "converted_experiment"]


def config_from_official(model_cfg: Mapping[str, Any] | str, **overrides) -> VoxDetLiDARConfig:
    """A :class:`VoxDetLiDARConfig` from an official mmdet-style ``model`` config dict.

    ``model_cfg`` is the ``model = dict(type="VoxDetLiDAR", ...)`` of an official config as a dict, or a
    fixture's ``meta_json`` (a JSON string or dict with a ``"model_cfg"`` entry). Read: ``lidar_tokenizer``
    (``in_channels``, ``out_channels``, ``grid_size`` = feature grid), ``lidar_backbone.num_layer`` /
    ``drop_path_rate``, ``occ_encoder_backbone.local_aggregator.local_encoder_backbone.num_layer``,
    ``local_encoder_neck.share_fpn``, ``pts_bbox_head`` (``out_channel``, ``occ_size`` = label grid,
    ``num_inst_layer``, ``num_groups``) and the presence of ``pts_bbox_head_aux``. The head width is the official
    ``in_channels // 2``. ``overrides`` are applied last (``VoxDetLiDARConfig.replace``).
    """
    if isinstance(model_cfg, str):
        try:
            model_cfg = json.loads(model_cfg)
        except json.JSONDecodeError as err:
            raise ValueError(f"model_cfg: not valid JSON: {err}") from None
    if not isinstance(model_cfg, Mapping):
        raise ValueError(f"model_cfg must be a dict, got {type(model_cfg).__name__}")
    if "model_cfg" in model_cfg:
        model_cfg = model_cfg["model_cfg"]
    kind = model_cfg.get("type")
    if kind != "VoxDetLiDAR":
        raise ValueError(
            f"model_cfg: type {kind!r} is not supported; voxdet-jax implements only the LiDAR model 'VoxDetLiDAR'"
        )
    try:
        tok = model_cfg["lidar_tokenizer"]
        bb = model_cfg["lidar_backbone"]
        agg = model_cfg["occ_encoder_backbone"]["local_aggregator"]
        head = model_cfg["pts_bbox_head"]
        grid = tuple(int(v) for v in tok["grid_size"])
        occ = tuple(int(v) for v in head["occ_size"])
        if tuple(2 * g for g in grid) != occ:
            raise ValueError(
                f"model_cfg: lidar_tokenizer.grid_size {grid} must be half of pts_bbox_head.occ_size {occ}"
            )
        channels = int(tok["out_channels"])
        share = bool(agg["local_encoder_neck"].get("share_fpn", False))
        kwargs = dict(
            num_classes=int(head["out_channel"]),
            channels=channels,
            label_shape=occ,
            point_in_channels=int(tok["in_channels"]),
            backbone_layers=tuple(bb["num_layer"]),
            occ_encoder_layers=tuple(agg["local_encoder_backbone"]["num_layer"]),
            drop_path_rate=float(bb.get("drop_path_rate", 0.0)),
            num_groups=int(head.get("num_groups", head.get("norm_cfg", {}).get("num_groups", 32))),
            head_channels=channels // 2,
            num_inst_layer=int(head.get("num_inst_layer", 4)),
            sve="shared" if share else "decoupled",
            aux_head="pts_bbox_head_aux" in model_cfg and model_cfg["pts_bbox_head_aux"] is not None,
            sampler="official",
        )
    except (KeyError, TypeError) as err:
        raise ValueError(f"model_cfg: missing or malformed entry {err}") from None
    return VoxDetLiDARConfig(**kwargs).replace(**overrides)


def converted_experiment(config: VoxDetLiDARConfig, preset_name: str | None = None):
    """The ``ExperimentConfig`` saved with converted weights: the experiment preset ``preset_name`` (data and
    optimisation settings) when there is one, else defaults; model = ``config``; ``train.loss_fidelity`` official.
    """
    import dataclasses

    from voxdet_jax.configs import PRESETS, ExperimentConfig, TrainConfig, get_experiment

    if preset_name in PRESETS:
        exp = get_experiment(preset_name)
        train = dataclasses.replace(exp.train, loss_fidelity="official")
        return dataclasses.replace(exp, name=f"converted_{preset_name}", model=config, train=train)
    name = f"converted_{preset_name or 'official_config'}"
    return ExperimentConfig(name=name, model=config, train=TrainConfig(loss_fidelity="official"))
