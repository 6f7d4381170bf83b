"""Official mmdet-style ``model`` config dicts -> voxdet-jax model configs, JAX-free.

``type="VoxDetLiDAR"`` -> :class:`~voxdet_jax.configs.VoxDetLiDARConfig`; ``type="VoxDet"`` (the camera model)
-> :class:`~voxdet_jax.configs.VoxDetCameraConfig`.

Kept apart from :mod:`voxdet_jax.porting.convert` (which needs JAX and Flax) so that ``voxdet-jax convert`` can
build and check the config of a conversion before anything heavy is imported.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from voxdet_jax.configs import OccupancyConfig, VoxDetCameraConfig, VoxDetLiDARConfig
from voxdet_jax.configs.model import IMG_DOWNSAMPLE, IMG_NECK_UPSAMPLE_STRIDES

__all__ = ["config_from_official", "converted_experiment"]


def config_from_official(
    model_cfg: Mapping[str, Any] | str, *, state_dict: Mapping[str, Any] | None = None, **overrides
) -> OccupancyConfig:
    """The voxdet-jax model config of an official mmdet-style ``model`` config dict.

    ``model_cfg`` is the ``model = dict(type=..., ...)`` of an official config as a dict, or a fixture's
    ``meta_json`` (a JSON string or dict with a ``"model_cfg"`` entry). ``type="VoxDetLiDAR"`` reads
    ``lidar_tokenizer`` (``in_channels``, ``out_channels``, ``grid_size`` = feature grid),
    ``lidar_backbone.num_layer`` / ``drop_path_rate`` and the shared 3-D half; ``type="VoxDet"`` (camera) reads
    the image size (``img_view_transformer.data_config.input_size``), ``depth_net`` (``numC_Trans``,
    ``grid_config.dbound``), ``img_neck`` (``in_channels`` = 4 x the backbone widths, ``out_channels``), the
    VoxFormer encoder (layers, points) and the shared 3-D half. The shared half:
    ``occ_encoder_backbone.local_aggregator.local_encoder_backbone.num_layer`` / ``drop_path_rate``,
    ``local_encoder_neck.share_fpn``, ``pts_bbox_head`` (``out_channel``, ``occ_size`` = label grid,
    ``num_inst_layer``, ``num_groups``) and the presence of ``pts_bbox_head_aux``; the head width is the official
    ``in_channels // 2``.

    ``state_dict`` (optional, keys with or without ``model.``; values with a ``.shape``) supplies what the
    camera config does not state: the ResNet-50d stem width (timm's ``stem_width``, from
    ``img_backbone.conv1.0.weight``; the released 32 without it). ``overrides`` are applied last (``replace``).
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
    if kind not in ("VoxDetLiDAR", "VoxDet"):
        raise ValueError(
            f"model_cfg: type {kind!r} is not supported; voxdet-jax implements 'VoxDetLiDAR' (LiDAR) and 'VoxDet' "
            "(camera)"
        )
    try:
        shared = _occupancy_kwargs(model_cfg)
        if kind == "VoxDetLiDAR":
            tok = model_cfg["lidar_tokenizer"]
            bb = model_cfg["lidar_backbone"]
            grid = tuple(int(v) for v in tok["grid_size"])
            if tuple(2 * g for g in grid) != shared["label_shape"]:
                raise ValueError(
                    f"model_cfg: lidar_tokenizer.grid_size {grid} must be half of pts_bbox_head.occ_size "
                    f"{shared['label_shape']}"
                )
            if int(tok["out_channels"]) != shared["channels"]:
                raise ValueError(
                    f"model_cfg: lidar_tokenizer.out_channels {tok['out_channels']} must equal the occupancy "
                    f"encoder's numC_input {shared['channels']}"
                )
            shared["drop_path_rate"] = float(bb.get("drop_path_rate", 0.0))  # one rate for both ResNet3Ds
            return VoxDetLiDARConfig(
                **shared, point_in_channels=int(tok["in_channels"]), backbone_layers=tuple(bb["num_layer"])
            ).replace(**overrides)
        return VoxDetCameraConfig(**shared, **_camera_kwargs(model_cfg, shared, state_dict)).replace(**overrides)
    except (KeyError, TypeError) as err:
        raise ValueError(f"model_cfg: missing or malformed entry {err}") from None


def _occupancy_kwargs(model_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The shared 3-D-half fields (:class:`~voxdet_jax.configs.OccupancyConfig`) of an official model dict."""
    agg = model_cfg["occ_encoder_backbone"]["local_aggregator"]
    enc = agg["local_encoder_backbone"]
    head = model_cfg["pts_bbox_head"]
    channels = int(enc["numC_input"])
    share = bool(agg["local_encoder_neck"].get("share_fpn", False))
    out = dict(
        num_classes=int(head["out_channel"]),
        channels=channels,
        label_shape=tuple(int(v) for v in head["occ_size"]),
        occ_encoder_layers=tuple(enc["num_layer"]),
        drop_path_rate=float(enc.get("drop_path_rate", 0.0)),
        num_groups=int(head.get("num_groups", head.get("norm_cfg", {}).get("num_groups", 32))),
        head_channels=channels // 2,
        num_inst_layer=int(head.get("num_inst_layer", 4)),
        sve="shared" if share else "decoupled",
        aux_head="pts_bbox_head_aux" in model_cfg and model_cfg["pts_bbox_head_aux"] is not None,
        sampler="official",
    )
    pcr = model_cfg.get("proposal_layer", {}).get("point_cloud_range")
    if pcr is not None:
        out["point_cloud_range"] = tuple(float(v) for v in pcr)
    return out


def _camera_kwargs(model_cfg: Mapping[str, Any], shared: dict, state_dict: Mapping[str, Any] | None) -> dict:
    """The camera front end's :class:`~voxdet_jax.configs.VoxDetCameraConfig` fields (see config_from_official)."""
    depth = model_cfg["depth_net"]
    neck = model_cfg["img_neck"]
    lss = model_cfg["img_view_transformer"]
    head = model_cfg["VoxFormer_head"]
    encoder = head["cross_transformer"]["encoder"]
    attn = encoder["transformerlayers"]["attn_cfgs"][0]["deformable_attention"]
    c = shared["channels"]
    problems = []
    for name, value in (
        ("depth_net.numC_Trans", depth["numC_Trans"]),
        ("VoxFormer_head.embed_dims", head["embed_dims"]),
    ):
        if int(value) != c:
            problems.append(f"{name} {value} must equal the occupancy encoder's numC_input {c}")
    if tuple(float(s) for s in neck["upsample_strides"]) != IMG_NECK_UPSAMPLE_STRIDES:
        problems.append(
            f"img_neck.upsample_strides {neck['upsample_strides']} must be {list(IMG_NECK_UPSAMPLE_STRIDES)}"
        )
    outs = {int(v) for v in neck["out_channels"]}
    if len(outs) != 1 or int(depth["numC_input"]) != sum(int(v) for v in neck["out_channels"]):
        problems.append(f"img_neck.out_channels {neck['out_channels']} must be equal and sum to depth_net.numC_input")
    for name, ds in (("depth_net", depth.get("downsample", 8)), ("img_view_transformer", lss.get("downsample", 8))):
        if int(ds) != IMG_DOWNSAMPLE:
            problems.append(f"{name}.downsample {ds} must be {IMG_DOWNSAMPLE}")
    feat = tuple(s // 2 for s in shared["label_shape"])
    vol = (int(head["volume_h"]), int(head["volume_w"]), int(head["volume_z"]))
    dims = tuple(int(v) for v in model_cfg["proposal_layer"]["input_dimensions"])
    if vol != feat or dims != feat:
        problems.append(f"VoxFormer_head volume {vol} and proposal_layer.input_dimensions {dims} must be half of "
                        f"pts_bbox_head.occ_size {shared['label_shape']}")  # fmt: skip
    if problems:
        raise ValueError("model_cfg: " + "; ".join(problems))
    in_ch = tuple(int(v) for v in neck["in_channels"])
    stem = 32
    if state_dict is not None:
        w = state_dict.get("img_backbone.conv1.0.weight", state_dict.get("model.img_backbone.conv1.0.weight"))
        if w is not None:
            stem = int(w.shape[0])
    return dict(
        input_size=tuple(int(v) for v in lss["data_config"]["input_size"]),
        dbound=tuple(float(v) for v in depth["grid_config"]["dbound"]),
        img_widths=tuple(v // 4 for v in in_ch),
        img_stem_width=stem,
        neck_channels=outs.pop(),
        voxformer_layers=int(encoder["num_layers"]),
        voxformer_heads=int(attn.get("num_heads", 8)),
        voxformer_points=int(attn.get("num_points", 8)),
    )


def converted_experiment(config: OccupancyConfig, preset_name: str | None = None):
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
    weights = "camera_semantickitti" if isinstance(config, VoxDetCameraConfig) else "lidar_semantickitti"
    return ExperimentConfig(name=name, model=config, train=TrainConfig(loss_fidelity="official", loss_weights=weights))
