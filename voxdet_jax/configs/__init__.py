"""Configurations: frozen dataclasses, JAX-free (importable before any heavy import, e.g. to validate a CLI call).

* :mod:`.model` -- one config class per model, tagged by ``kind`` (``"voxdet_l"``: VoxDet-L,
  ``"voxdet_c"``: camera VoxDet, ``"cgformer_seg_depth"``: its depth pretraining), and the registry
  :data:`MODEL_CONFIGS` that ``config.json`` files and :func:`voxdet_jax.models.build_model` dispatch on;
* :mod:`.experiment` -- :class:`ExperimentConfig` = model + :class:`DataConfig` + :class:`TrainConfig`, JSON
  round trips (``config.json`` of every work directory, older files included) and ``--set`` overrides;
* :mod:`.presets` -- the one registry of named presets (:data:`PRESETS`), each a whole experiment.
"""

from voxdet_jax.configs.experiment import DataConfig, ExperimentConfig, TrainConfig, apply_overrides, override_keys
from voxdet_jax.configs.model import (
    ABLATION_ROWS,
    MODEL_CONFIGS,
    CameraFrontEndConfig,
    DepthPretrainConfig,
    OccupancyConfig,
    VoxDetCameraConfig,
    VoxDetLiDARConfig,
    model_config_from_dict,
)
from voxdet_jax.configs.presets import PRESETS, get_experiment, get_model_config, preset_names

__all__ = [
    "ABLATION_ROWS",
    "MODEL_CONFIGS",
    "PRESETS",
    "CameraFrontEndConfig",
    "DataConfig",
    "DepthPretrainConfig",
    "ExperimentConfig",
    "OccupancyConfig",
    "TrainConfig",
    "VoxDetCameraConfig",
    "VoxDetLiDARConfig",
    "apply_overrides",
    "get_experiment",
    "get_model_config",
    "model_config_from_dict",
    "override_keys",
    "preset_names",
]
