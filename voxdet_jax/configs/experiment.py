"""Experiment configuration: model + data + optimisation, JSON round trips and ``--set key=value`` overrides.

An :class:`ExperimentConfig` bundles a model config (any class of :data:`voxdet_jax.configs.model.MODEL_CONFIGS`,
tagged by its ``kind`` in JSON), a :class:`DataConfig` and a :class:`TrainConfig`. Overrides use dotted paths::

    apply_overrides(cfg, ["model.num_inst_layer=2", "train.steps=100", "data.batch_size=2"])

Unknown keys and values of the wrong type raise ``ValueError`` naming the key. ``config.json`` files written by
earlier releases (no ``model.kind``; ``data.gt_refine``, now ``train.gt_refine``) still load.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field

from voxdet_jax.choices import (
    DATASETS,
    FIDELITIES,
    LABEL_DOWNSAMPLES,
    LOSS_WEIGHT_PRESETS,
    NONFINITE_POINTS,
    VOXNT_TARGETS,
)
from voxdet_jax.configs._fields import check, from_fields
from voxdet_jax.configs.model import OccupancyConfig, model_config_from_dict, model_config_to_dict

__all__ = ["DataConfig", "ExperimentConfig", "TrainConfig", "apply_overrides", "override_keys"]

# keys of earlier releases: old section.key -> current section.key (config.json files and --set alike)
RENAMED_KEYS = {"data.gt_refine": "train.gt_refine"}


@dataclass(frozen=True)
class DataConfig:
    """Where samples come from and how they are batched.

    Attributes:
      root: a SemanticKITTI-layout directory (real or written by ``voxdet-jax synth``); ``None`` = the built-in
        synthetic benchmark generated on the fly.
      train_split / val_split: split names (``train``, ``val``, ...) or comma-separated sequences for ``root``.
      num_train_scenes / num_val_scenes: synthetic scenes (seeds ``seed + i`` and ``seed + 100000 + i``).
      label_downsample: 1 = the dataset's label grid; 2 or 4 = LMSCNet-style downsampled labels (small presets).
      max_points: points per sample after cropping (padding + validity mask, random subset when more).
      flip_y: augment the training samples: each mirrored left-right with probability 1/2
        (:func:`voxdet_jax.data.lidar.mirror_y`); validation is never flipped.
      batch_size: global batch (split over the mesh's ``data`` axis).
      worker_count: grain worker processes (0 = in the main process).
      seed: shuffling and sampling seed.
      nonfinite_points: points of a ``velodyne/*.bin`` with a NaN / infinite x, y, z or remission: ``"drop"``
        (removed and counted, a warning names the file) or ``"error"`` (the file is refused).
      dataset: one of :data:`voxdet_jax.choices.DATASETS`: the class table and, with ``root``, the tree's layout
        (``semantickitti``: ``sequences/SS/...``; ``kitti360``: SSCBench-KITTI-360 ``data_2d_raw/<drive>/...``).
      stereo_depth_root: camera models: the folder holding ``sequences/SS/FFFFFF.npy`` stereo depth maps
        (the official ``stereo_depth_root``); ``None`` = ``<root>/depth`` (where ``voxdet-jax synth --camera``
        writes them).
      label_root: KITTI-360: the SSCBench preprocessed ``<drive>/FFFFFF_1_1.npy`` labels (``None`` = built from
        the raw voxel files).
      color_jitter: camera models: the released training ``ColorJitter(0.4, 0.4, 0.4)`` (spec §2.1, §7); never
        applied to validation or prediction.
    """

    root: str | None = None
    train_split: str = "train"
    val_split: str = "val"
    num_train_scenes: int = 48
    num_val_scenes: int = 8
    label_downsample: int = 1
    max_points: int = 120_000
    flip_y: bool = False
    batch_size: int = 1
    worker_count: int = 0
    seed: int = 0
    nonfinite_points: str = "drop"
    dataset: str = "semantickitti"
    stereo_depth_root: str | None = None
    label_root: str | None = None
    color_jitter: bool = True

    def __post_init__(self):
        check(self.label_downsample in LABEL_DOWNSAMPLES, "data.label_downsample", "1, 2 or 4", self.label_downsample)
        check(self.max_points > 0, "data.max_points", "> 0", self.max_points)
        check(self.batch_size > 0, "data.batch_size", "> 0", self.batch_size)
        check(self.num_train_scenes > 0, "data.num_train_scenes", "> 0", self.num_train_scenes)
        check(self.num_val_scenes > 0, "data.num_val_scenes", "> 0", self.num_val_scenes)
        check(self.worker_count >= 0, "data.worker_count", ">= 0", self.worker_count)
        check(
            self.nonfinite_points in NONFINITE_POINTS,
            "data.nonfinite_points",
            f"one of {NONFINITE_POINTS}",
            self.nonfinite_points,
        )
        check(self.dataset in DATASETS, "data.dataset", f"one of {DATASETS}", self.dataset)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, training targets, logging, checkpointing and parallelism.

    The compute dtype (``model.dtype``) and rematerialisation (``model.remat``) belong to the model config.
    Defaults follow the released code (spec §7): AdamW b1 0.9, b2 0.999 (the paper says 0.99), weight decay 0.01
    on every parameter, OneCycleLR with ``total_steps = steps + 10``, pct_start 0.05, no gradient clipping.
    ``gt_refine`` applies the released car filter to the training target inside the train step (spec §6.2);
    ``init_from``: a fresh run's parameters and BatchNorm statistics start, non-strictly, from this work directory
    or checkpoint file (the camera recipe's depth-pretraining checkpoint, spec §7: a ``depth_pretrain`` /
    ``tiny_depth_pretrain_synthetic`` work directory or an official torch ``.pth``; what it lacks keeps its init;
    :func:`voxdet_jax.porting.init_from.init_from`);
    ``loss_fidelity`` is one of :data:`voxdet_jax.choices.FIDELITIES`, ``loss_weights`` one of
    :data:`voxdet_jax.choices.LOSS_WEIGHT_PRESETS` (spec §5);
    ``voxnt_target`` one of :data:`voxdet_jax.choices.VOXNT_TARGETS`: the regression targets from the released run
    lengths (``"released"``, a run ends where the class changes, spec §6) or from the instance-aware ones
    (``"instance"``: it also ends where the ground-truth instance id changes,
    :func:`voxdet_jax.ops.voxnt.instance_run_lengths`; the training data must carry instance ids: the built-in
    synthetic benchmark, or a tree with ``voxels/*.inst`` files). The official normalisation and the GT refinement
    (released run lengths) are unchanged.
    """

    steps: int = 25_000
    max_lr: float = 3e-4
    pct_start: float = 0.05
    total_steps_extra: int = 10
    b1: float = 0.9
    b2: float = 0.999
    weight_decay: float = 0.01
    clip_norm: float | None = None
    loss_fidelity: str = "official"
    loss_weights: str = "lidar_semantickitti"
    gt_refine: bool = True
    eval_every: int = 1000
    checkpoint_every: int = 1000
    keep_checkpoints: int = 2
    log_every: int = 10
    seed: int = 42
    mesh_data: int = -1
    mesh_spatial: int = 1
    max_eval_batches: int | None = None
    init_from: str | None = None
    voxnt_target: str = "released"

    def __post_init__(self):
        check(self.steps > 0, "train.steps", "> 0", self.steps)
        check(self.max_lr > 0, "train.max_lr", "> 0", self.max_lr)
        check(0 < self.pct_start < 1, "train.pct_start", "in (0, 1)", self.pct_start)
        check(self.voxnt_target in VOXNT_TARGETS, "train.voxnt_target", f"one of {VOXNT_TARGETS}", self.voxnt_target)
        check(self.loss_fidelity in FIDELITIES, "train.loss_fidelity", f"one of {FIDELITIES}", self.loss_fidelity)
        check(
            self.loss_weights in LOSS_WEIGHT_PRESETS,
            "train.loss_weights",
            f"one of {LOSS_WEIGHT_PRESETS}",
            self.loss_weights,
        )
        check(self.eval_every > 0, "train.eval_every", "> 0", self.eval_every)
        check(self.checkpoint_every > 0, "train.checkpoint_every", "> 0", self.checkpoint_every)
        check(self.keep_checkpoints >= 1, "train.keep_checkpoints", ">= 1", self.keep_checkpoints)
        check(self.mesh_spatial >= 1, "train.mesh_spatial", ">= 1", self.mesh_spatial)
        check(
            self.mesh_data == -1 or self.mesh_data >= 1, "train.mesh_data", "-1 (all devices) or >= 1", self.mesh_data
        )
        check(self.clip_norm is None or self.clip_norm > 0, "train.clip_norm", "None or > 0", self.clip_norm)
        check(
            self.max_eval_batches is None or self.max_eval_batches > 0,
            "train.max_eval_batches",
            "None or > 0",
            self.max_eval_batches,
        )

    @property
    def total_steps(self) -> int:
        """OneCycleLR's ``total_steps`` (the released code uses ``training_steps + 10``)."""
        return self.steps + self.total_steps_extra


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything a training run needs; saved next to every checkpoint as ``config.json``.

    ``model`` is any registered model config (:data:`voxdet_jax.configs.model.MODEL_CONFIGS`); its ``kind`` is
    written into the JSON so that :meth:`from_dict` rebuilds the right class.
    """

    name: str
    model: OccupancyConfig  # VoxDetLiDARConfig or VoxDetCameraConfig (MODEL_CONFIGS)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "model": model_config_to_dict(self.model),
            "data": dataclasses.asdict(self.data),
            "train": dataclasses.asdict(self.train),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> ExperimentConfig:
        """Inverse of :meth:`to_dict`; also reads the ``config.json`` of earlier releases (see module docstring)."""
        if not isinstance(d, dict):
            raise ValueError(f"experiment config must be a mapping, got {type(d).__name__}")
        sections = {}
        for k in ("data", "train"):
            if not isinstance(d.get(k, {}), dict):
                raise ValueError(f"{k} config must be a mapping, got {type(d[k]).__name__}")
            sections[k] = dict(d.get(k, {}))
        try:
            for old, new in RENAMED_KEYS.items():
                (osec, okey), (nsec, nkey) = old.split("."), new.split(".")
                if okey in sections[osec]:
                    sections[nsec].setdefault(nkey, sections[osec].pop(okey))
            return cls(
                name=d["name"],
                model=model_config_from_dict(d["model"], "model"),
                data=from_fields(DataConfig, sections["data"], "data"),
                train=from_fields(TrainConfig, sections["train"], "train"),
            )
        except KeyError as err:
            raise ValueError(f"experiment config is missing the key {err.args[0]!r}") from None


def override_keys(cfg: ExperimentConfig) -> dict[str, list[str]]:
    """The keys ``--set`` accepts for ``cfg``, per section (``{"model": [...], "data": [...], "train": [...]}``)."""
    return {s: [f.name for f in dataclasses.fields(getattr(cfg, s))] for s in ("model", "data", "train")}


def _parse_value(raw: str, typ, key: str):
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin in (typing.Union, types.UnionType):
        if raw.lower() in ("none", "null") and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        return _parse_value(raw, non_none[0], key)
    try:
        if typ is bool:
            low = raw.lower()
            if low in ("true", "1", "yes"):
                return True
            if low in ("false", "0", "no"):
                return False
            raise ValueError
        if typ is int:
            return int(raw)
        if typ is float:
            return float(raw)
        if typ is str:
            return raw
        if origin is tuple:
            value = ast.literal_eval(raw)
            if not isinstance(value, (tuple, list)):
                raise ValueError
            return tuple(value)
    except (ValueError, SyntaxError):
        raise ValueError(f"--set {key}: cannot parse {raw!r} as {getattr(typ, '__name__', typ)}") from None
    return ast.literal_eval(raw)


def apply_overrides(cfg: ExperimentConfig, overrides: list[str]) -> ExperimentConfig:
    """Apply ``section.key=value`` overrides (sections ``model``, ``data``, ``train``); ``ValueError`` naming the key."""
    sections = {"model": cfg.model, "data": cfg.data, "train": cfg.train}
    changes: dict[str, dict] = {k: {} for k in sections}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        key = RENAMED_KEYS.get(key.strip(), key.strip())
        section, _, name = key.partition(".")
        if section not in sections or not name:
            raise ValueError(f"--set {key}: keys look like model.X, data.X or train.X")
        obj = sections[section]
        names = {f.name for f in dataclasses.fields(obj)}
        if name not in names:
            raise ValueError(f"--set {key}: unknown key; valid {section} keys: {', '.join(sorted(names))}")
        changes[section][name] = _parse_value(raw.strip(), typing.get_type_hints(type(obj))[name], key)
    return dataclasses.replace(
        cfg,
        model=dataclasses.replace(cfg.model, **changes["model"]),
        data=dataclasses.replace(cfg.data, **changes["data"]),
        train=dataclasses.replace(cfg.train, **changes["train"]),
    )
