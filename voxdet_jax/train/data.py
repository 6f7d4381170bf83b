"""Data for the training loop: the input pipeline configured from an :class:`ExperimentConfig`.

With ``data.root`` set, batches come from a SemanticKITTI-layout directory (real, or written by
``voxdet-jax synth``) through :class:`voxdet_jax.data.pipeline.SemanticKittiSource`. Without it, from the
built-in synthetic benchmark: ``num_train_scenes`` / ``num_val_scenes`` scenes generated once per process, up
front (:mod:`voxdet_jax.data.scene_bank`; seeds ``data.seed + i`` and ``data.seed + 100000 + i``, about a second
each) and kept in memory, so epochs and grain workers do not regenerate them. Worker-side code lives in
:mod:`voxdet_jax.data` (no JAX); this module is the device-facing glue. Labels are downsampled to the model's
label grid with the LMSCNet rule when ``data.label_downsample > 1``; the validation batches then also hold the
labels at the dataset's grid (``labels_full``), where scores are taken. GT refinement and VoxNT targets are
computed on device by the train step. With ``train.voxnt_target = "instance"`` the training batches also hold the
ground-truth ``instances`` (:func:`wants_instances`): from ``voxels/*.inst`` under ``data.root`` (a tree written by
``voxdet-jax synth``), or from :func:`voxdet_jax.data.scene_bank.generate_with_instances` for the built-in scenes.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from voxdet_jax.configs.model import CameraFrontEndConfig, DepthPretrainConfig
from voxdet_jax.data import labels as label_tables
from voxdet_jax.data import pipeline as pl
from voxdet_jax.data import scene_bank
from voxdet_jax.data.lidar import grid_geometry
from voxdet_jax.data.scene_bank import SceneList

VAL_SEED_OFFSET = 100_000


def is_camera(cfg) -> bool:
    """Whether ``cfg``'s model takes camera batches (image, camera parameters, stereo depth) instead of points:
    the camera detector and its depth pretraining."""
    return isinstance(cfg.model, CameraFrontEndConfig)


def is_depth_pretrain(cfg) -> bool:
    """Whether ``cfg`` is a depth-pretraining run (``CGFormerSegDepth``: batches with the LiDAR depth targets)."""
    return isinstance(cfg.model, DepthPretrainConfig)


def labelset_name(cfg) -> str:
    """The class table of the run (``data.dataset``); ``ValueError`` when the model's class count differs."""
    name = cfg.data.dataset
    n = len(label_tables.get_labelset(name).class_names)
    if cfg.model.num_classes != n:
        raise ValueError(f"model.num_classes is {cfg.model.num_classes}, but data.dataset {name!r} has {n} classes")
    return name


def _coarse_ratio(cfg) -> int:
    if is_depth_pretrain(cfg):
        return 2  # no voxel features (the pipeline's LiDAR cell grid is unused: camera batches hold no points)
    label, feat = cfg.model.label_shape, cfg.model.feature_shape
    ratios = {a // b for a, b in zip(label, feat, strict=True)}
    if len(ratios) != 1:
        raise ValueError(f"model label_shape {label} must be a uniform multiple of feature_shape {feat}")
    return ratios.pop()


def wants_instances(cfg, *, train: bool) -> bool:
    """Whether the ``train`` (or validation) stream of ``cfg`` carries ground-truth ``instances``: the training
    stream of a run with the instance-aware VoxNT target (``train.voxnt_target = "instance"``). ``ValueError`` for a
    model or dataset that cannot deliver them (camera models, KITTI-360)."""
    if not train or cfg.train.voxnt_target != "instance":
        return False
    if is_camera(cfg) or cfg.data.dataset != "semantickitti":
        raise ValueError(
            "train.voxnt_target='instance' needs ground-truth instance ids, which only the LiDAR pipeline on "
            "SemanticKITTI-layout data delivers (the built-in synthetic scenes, or a tree with voxels/*.inst files "
            f"from voxdet-jax synth); this run has a {type(cfg.model).__name__} on data.dataset={cfg.data.dataset!r}"
        )
    return True


def pipeline_config(cfg, *, train: bool) -> pl.PipelineConfig:
    """The :class:`~voxdet_jax.data.pipeline.PipelineConfig` for the train or validation stream (validation keeps
    the labels at the dataset's grid too, ``labels_full``, when the model's grid is downsampled)."""
    nproc = jax.process_count()
    if cfg.data.batch_size % nproc:
        raise ValueError(f"data.batch_size {cfg.data.batch_size} must be divisible by the {nproc} processes")
    return pl.PipelineConfig(
        batch_size=cfg.data.batch_size // nproc if train else 1,
        max_points=cfg.data.max_points,
        point_cloud_range=tuple(cfg.model.point_cloud_range),
        occ_size=tuple(cfg.model.label_shape),
        coarse_ratio=_coarse_ratio(cfg),
        label_downsample=cfg.data.label_downsample,
        keep_full_labels=not train,
        flip_y=cfg.data.flip_y and train,
        shuffle=train,
        seed=cfg.data.seed,
        num_epochs=None if train else 1,
        drop_remainder=train,
        worker_count=cfg.data.worker_count if train else 0,
        shard_by_jax_process=nproc > 1 and train,
        camera_input_size=tuple(cfg.model.input_size) if is_camera(cfg) else None,
        color_jitter=cfg.data.color_jitter and train and is_camera(cfg),
        depth_targets=is_depth_pretrain(cfg),
        with_instances=wants_instances(cfg, train=train),
    )


def file_grid(cfg) -> tuple[int, int, int]:
    """The label grid of the data files: the model's label grid times ``data.label_downsample``."""
    return tuple(s * cfg.data.label_downsample for s in cfg.model.label_shape)


def synthetic_point_cloud_range(grid: tuple[int, int, int]) -> tuple[float, ...]:
    """The metric range the synthetic generator covers with a ``grid`` of 0.2 m voxels (sensor at y = 0)."""
    x, y, z = grid
    return (0.0, -0.1 * y, -2.0, 0.2 * x, 0.1 * y, -2.0 + 0.2 * z)


def _source(cfg, *, train: bool, with_labels: bool = True):
    if cfg.data.root is None:
        grid = file_grid(cfg)
        expected = synthetic_point_cloud_range(grid)
        if not np.allclose(cfg.model.point_cloud_range, expected, atol=1e-4):
            raise ValueError(
                f"model.point_cloud_range {cfg.model.point_cloud_range} does not match the synthetic scenes of a "
                f"{grid} grid, which cover {expected}"
            )
        seed = cfg.data.seed + (0 if train else VAL_SEED_OFFSET)
        count = cfg.data.num_train_scenes if train else cfg.data.num_val_scenes
        generator = scene_bank.generate_camera if is_camera(cfg) else scene_bank.generate
        if wants_instances(cfg, train=train):
            generator = scene_bank.generate_with_instances
        fn = SceneList(seed, count, grid, "train" if train else "val", generator=generator)
        return pl.GeneratorSource(fn, count, name=repr(fn))
    split = _split(cfg.data.train_split if train else cfg.data.val_split)
    d = cfg.data
    common = dict(grid_shape=file_grid(cfg), with_labels=with_labels, nonfinite_points=d.nonfinite_points)
    camera = dict(stereo_depth_root=d.stereo_depth_root, with_points=is_depth_pretrain(cfg))
    if d.dataset == "kitti360":
        if is_camera(cfg):
            return pl.Kitti360CameraSource(d.root, split, label_root=d.label_root, **camera, **common)
        return pl.Kitti360Source(d.root, split, label_root=d.label_root, with_points=True, **common)
    if is_camera(cfg):
        return pl.SemanticKittiCameraSource(d.root, split, **camera, **common)
    return pl.SemanticKittiSource(d.root, split, with_instances=wants_instances(cfg, train=train), **common)


class TrainData:
    """Endless training batches with ``state()`` / ``restore(state)`` for exact resumption."""

    def __init__(self, cfg):
        self.pipe = pl.InputPipeline(_source(cfg, train=True), pipeline_config(cfg, train=True))

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        return next(self.pipe)

    def state(self) -> dict[str, Any]:
        return self.pipe.iterator_state()

    def restore(self, state: dict[str, Any]) -> None:
        if state:
            self.pipe.restore(state)


def train_iterator(cfg) -> TrainData:
    return TrainData(cfg)


def val_batches(cfg) -> list[dict[str, np.ndarray]]:
    """All validation batches (batch 1, no shuffle), materialised once."""
    pipe = pl.InputPipeline(_source(cfg, train=False), pipeline_config(cfg, train=False))
    return list(pipe)


def train_class_counts(cfg) -> np.ndarray:
    """Voxel counts per class over the training labels (on the model's label grid, 255 excluded)."""
    c = cfg.model.num_classes
    counts = np.zeros(c, np.int64)
    pcfg = dataclasses.replace(pipeline_config(cfg, train=False), keep_full_labels=False)
    pipe = pl.InputPipeline(_source(cfg, train=True), pcfg)
    for batch in pipe:
        lab = batch["labels"]
        counts += np.bincount(lab[lab != 255].ravel(), minlength=c)[:c]
    return counts


def stereo_occupancy(batch: dict, label_shape, cfg) -> np.ndarray:
    """``(B, X, Y, Z) bool``: voxels of a ``label_shape`` grid over the model's range that hold at least one pixel
    of the batch's stereo depth (``depth > 0``), unprojected as the model's voxel proposal does (official
    ``VoxelProposalLayer.depth2lidar``: :func:`voxdet_jax.ops.lss.unproject_depth`, the same range filter and
    quantisation, :func:`voxdet_jax.ops.lss.proposal_occupancy`, without its random fallback)."""
    import jax.numpy as jnp

    from voxdet_jax.ops import lss

    depth = np.asarray(batch["stereo_depth"], np.float32)
    grid = lss.create_image_grid(depth.shape[1:])
    cams = [np.asarray(batch[k], np.float32) for k in ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")]
    pts = np.array(lss.unproject_depth(jnp.asarray(depth), grid, *cams))
    pts[~(depth.reshape(depth.shape[0], -1) > 0)] = np.nan  # no depth: never kept
    occ = lss.proposal_occupancy(jnp.asarray(pts), tuple(cfg.model.point_cloud_range), tuple(label_shape))
    return np.asarray(occ) > 0


def points_occupancy(batch: dict, label_shape, cfg) -> np.ndarray:
    """``(B, X, Y, Z) bool``: voxels of a ``label_shape`` grid over the model's range (the model's label grid,
    or the dataset's) that contain at least one valid LiDAR point of the batch.

    Recovers absolute coordinates from the point features ``[x-cx, y-cy, z-cz, x, y, remission]`` and the
    coarse cell index (``cz = (gz + 0.5) * grid_len + z_min``, the model's feature grid).
    """
    pcr = np.asarray(cfg.model.point_cloud_range, np.float32)
    min_bound, grid_len, _ = grid_geometry(pcr, tuple(cfg.model.label_shape), _coarse_ratio(cfg))
    feats, ind, mask = batch["points"], batch["grid_ind"], batch["point_mask"]
    centre = (ind.astype(np.float32) + 0.5) * grid_len + min_bound
    xyz = feats[..., :3] + centre
    voxel = (pcr[3:] - pcr[:3]) / np.asarray(label_shape, np.float32)
    idx = np.floor((xyz - min_bound) / voxel).astype(np.int64)
    idx = np.clip(idx, 0, np.asarray(label_shape) - 1)
    out = np.zeros((feats.shape[0], *label_shape), bool)
    for b in range(feats.shape[0]):
        v = idx[b][mask[b]]
        out[b, v[:, 0], v[:, 1], v[:, 2]] = True
    return out


def _split(split: str):
    return [s.strip() for s in split.split(",")] if "," in split else split


def prediction_batches(cfg):
    """Batches (batch 1, in order) of the ``val_split`` to predict. No ground truth is read, whatever the split
    (a test split has none; the ``labels`` of the batches are zeros), so only ``voxels/*.bin`` (the frame list)
    and the velodyne scans need to exist."""
    if cfg.data.root is None:
        return val_batches(cfg)
    src = _source(cfg, train=False, with_labels=False)
    return pl.InputPipeline(src, dataclasses.replace(pipeline_config(cfg, train=False), keep_full_labels=False))


def prediction_sequences(cfg) -> list[str]:
    """The sequences (KITTI-360: drives) :func:`prediction_batches` covers (``["08"]`` for the built-in synthetic
    scenes)."""
    if cfg.data.root is None:
        return ["08"]
    return sorted({s for s, _ in _source(cfg, train=False, with_labels=False).frames})
