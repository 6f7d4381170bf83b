"""Experiment configuration: frozen dataclasses, named presets, ``--set key=value`` overrides.

An :class:`ExperimentConfig` bundles the model (:class:`voxdet_jax.models.presets.VoxDetLiDARConfig`), the data
(:class:`DataConfig`) and the optimisation (:class:`TrainConfig`). Presets are named after the paper setting they
reproduce (``voxdet_l_semantickitti``: the released LiDAR config, spec §7) or the CPU job they serve
(``tiny_synthetic``: the README's main job). Overrides use dotted paths::

    apply_overrides(cfg, ["model.num_inst_layer=2", "train.steps=100", "data.batch_size=2"])

Unknown keys and values of the wrong type raise ``ValueError`` naming the key.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field

from voxdet_jax.models.presets import VoxDetLiDARConfig, get_preset


@dataclass(frozen=True)
class DataConfig:
    """Where samples come from and how they are batched.

    Attributes:
      root: a SemanticKITTI-layout directory (real or written by ``voxdet-jax synth``); ``None`` = the built-in
        synthetic benchmark generated on the fly.
      train_split / val_split: split names (``train``, ``val``, ...) or comma-separated sequences for ``root``.
      num_train_scenes / num_val_scenes: synthetic scenes (seeds ``seed + i`` and ``seed + 100000 + i``).
      label_downsample: 1 = the dataset's label grid; 2 = the LMSCNet-style 1/2 labels (small presets).
      max_points: points per sample after cropping (padding + validity mask, random subset when more).
      batch_size: global batch (split over the mesh's ``data`` axis).
      worker_count: grain worker processes (0 = in the main process).
      gt_refine: apply the released car filter to the training target (spec §6.2).
      seed: shuffling and sampling seed.
    """

    root: str | None = None
    train_split: str = "train"
    val_split: str = "val"
    num_train_scenes: int = 48
    num_val_scenes: int = 8
    label_downsample: int = 1
    max_points: int = 120_000
    batch_size: int = 1
    worker_count: int = 0
    gt_refine: bool = True
    seed: int = 0

    def __post_init__(self):
        _check(self.label_downsample in (1, 2, 4), "data.label_downsample", "1, 2 or 4", self.label_downsample)
        _check(self.max_points > 0, "data.max_points", "> 0", self.max_points)
        _check(self.batch_size > 0, "data.batch_size", "> 0", self.batch_size)
        _check(self.num_train_scenes > 0, "data.num_train_scenes", "> 0", self.num_train_scenes)
        _check(self.num_val_scenes > 0, "data.num_val_scenes", "> 0", self.num_val_scenes)
        _check(self.worker_count >= 0, "data.worker_count", ">= 0", self.worker_count)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, logging, checkpointing and parallelism.

    The compute dtype (``model.dtype``: float32 / bfloat16) and rematerialisation (``model.remat``) belong to
    the model config.

    Defaults follow the released code (spec §7): AdamW b1 0.9, b2 0.999 (the paper says 0.99), weight decay 0.01
    on every parameter, OneCycleLR with ``total_steps = steps + 10``, pct_start 0.05, no gradient clipping.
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
    eval_every: int = 1000
    checkpoint_every: int = 1000
    keep_checkpoints: int = 2
    log_every: int = 10
    seed: int = 42
    mesh_data: int = -1
    mesh_spatial: int = 1
    max_eval_batches: int | None = None

    def __post_init__(self):
        _check(self.steps > 0, "train.steps", "> 0", self.steps)
        _check(self.max_lr > 0, "train.max_lr", "> 0", self.max_lr)
        _check(0 < self.pct_start < 1, "train.pct_start", "in (0, 1)", self.pct_start)
        _check(
            self.loss_fidelity in ("official", "paper"),
            "train.loss_fidelity",
            "'official' or 'paper'",
            self.loss_fidelity,
        )
        weights = ("lidar_semantickitti", "camera_semantickitti", "camera_kitti360")
        _check(self.loss_weights in weights, "train.loss_weights", f"one of {weights}", self.loss_weights)
        _check(self.eval_every > 0, "train.eval_every", "> 0", self.eval_every)
        _check(self.checkpoint_every > 0, "train.checkpoint_every", "> 0", self.checkpoint_every)
        _check(self.keep_checkpoints >= 1, "train.keep_checkpoints", ">= 1", self.keep_checkpoints)
        _check(self.mesh_spatial >= 1, "train.mesh_spatial", ">= 1", self.mesh_spatial)
        _check(
            self.mesh_data == -1 or self.mesh_data >= 1, "train.mesh_data", "-1 (all devices) or >= 1", self.mesh_data
        )
        _check(self.clip_norm is None or self.clip_norm > 0, "train.clip_norm", "None or > 0", self.clip_norm)

    @property
    def total_steps(self) -> int:
        """OneCycleLR's ``total_steps`` (the released code uses ``training_steps + 10``)."""
        return self.steps + self.total_steps_extra


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything a training run needs; saved next to every checkpoint as JSON."""

    name: str
    model: VoxDetLiDARConfig
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> ExperimentConfig:
        try:
            return cls(
                name=d["name"],
                model=_from_dict(VoxDetLiDARConfig, d["model"], "model"),
                data=_from_dict(DataConfig, d.get("data", {}), "data"),
                train=_from_dict(TrainConfig, d.get("train", {}), "train"),
            )
        except KeyError as err:
            raise ValueError(f"experiment config is missing the key {err.args[0]!r}") from None


def _check(ok: bool, key: str, expected: str, got) -> None:
    if not ok:
        raise ValueError(f"{key} must be {expected}, got {got!r}")


def _from_dict(klass, d: dict, where: str):
    names = {f.name for f in dataclasses.fields(klass)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"unknown {where} config keys: {', '.join(unknown)}")
    kwargs = {}
    for f in dataclasses.fields(klass):
        if f.name in d:
            value = d[f.name]
            if isinstance(value, list):
                value = tuple(value)
            kwargs[f.name] = value
    return klass(**kwargs)


# ---------------------------------------------------------------------------------------------------------------
# presets


def _tiny_synthetic() -> ExperimentConfig:
    # The README's main job: fits 10 minutes on a 2-core CPU including compilation. The auxiliary OccHead is
    # off here: its three full-resolution losses double the step time of this small model.
    return ExperimentConfig(
        name="tiny_synthetic",
        model=get_preset("tiny_synthetic").replace(aux_head=False),
        data=DataConfig(num_train_scenes=32, num_val_scenes=4, label_downsample=2, max_points=16_384, batch_size=1),
        train=TrainConfig(
            steps=200, max_lr=3e-3, pct_start=0.1, eval_every=100, checkpoint_every=100, log_every=10, seed=0
        ),
    )


def _synthetic_study() -> ExperimentConfig:
    # The paper-analysis studies (experiments/ablation.py, alpha_sweep.py, fidelity.py) and notebook 02: 64x64x8
    # labels (the synthetic 256x256x32 scenes downsampled 4x), 16 channels, 800 batch-1 steps: ~2.5 minutes per
    # run on a 2-core CPU including compilation, and long enough to learn the large classes (road, sidewalk,
    # terrain, car, building).
    return ExperimentConfig(
        name="synthetic_study",
        model=get_preset("synthetic_study").replace(aux_head=False),
        data=DataConfig(num_train_scenes=32, num_val_scenes=8, label_downsample=4, max_points=8192, batch_size=1),
        train=TrainConfig(
            steps=800, max_lr=3e-3, pct_start=0.1, eval_every=200, checkpoint_every=400, log_every=20, seed=0
        ),
    )


def _voxdet_l_semantickitti() -> ExperimentConfig:
    return ExperimentConfig(
        name="voxdet_l_semantickitti",
        model=get_preset("voxdet_l_semantickitti"),
        data=DataConfig(batch_size=4, max_points=130_000, worker_count=4),
        train=TrainConfig(steps=25_000, max_lr=3e-4, eval_every=958, checkpoint_every=958, seed=42),
    )


EXPERIMENTS = {
    "tiny_synthetic": _tiny_synthetic,
    "synthetic_study": _synthetic_study,
    "voxdet_l_semantickitti": _voxdet_l_semantickitti,
}


def get_experiment(name: str) -> ExperimentConfig:
    """The named experiment preset (``ValueError`` listing the valid names otherwise)."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown config preset {name!r}; valid: {', '.join(sorted(EXPERIMENTS))}")
    return EXPERIMENTS[name]()


def _field_type(klass, name):
    hints = typing.get_type_hints(klass)
    return hints[name]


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
    """Apply ``section.key=value`` overrides (sections ``model``, ``data``, ``train``)."""
    sections = {"model": cfg.model, "data": cfg.data, "train": cfg.train}
    changes: dict[str, dict] = {k: {} for k in sections}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        key = key.strip()
        section, _, name = key.partition(".")
        if section not in sections or not name:
            raise ValueError(f"--set {key}: keys look like model.X, data.X or train.X")
        obj = sections[section]
        names = {f.name for f in dataclasses.fields(obj)}
        if name not in names:
            raise ValueError(f"--set {key}: unknown key; valid {section} keys: {', '.join(sorted(names))}")
        changes[section][name] = _parse_value(raw.strip(), _field_type(type(obj), name), key)
    return dataclasses.replace(
        cfg,
        model=dataclasses.replace(cfg.model, **changes["model"]),
        data=dataclasses.replace(cfg.data, **changes["data"]),
        train=dataclasses.replace(cfg.train, **changes["train"]),
    )
