"""Pure ``train_step`` / ``eval_step`` and their sharded ``jax.jit`` over a device ``Mesh``.

``train_step(state, batch) -> (state, metrics)`` is a pure function of pytrees; :func:`jit_train_step` compiles
it with explicit ``in_shardings`` / ``out_shardings`` (``pjit`` in today's JAX is ``jax.jit``) and donates the
state. The mesh has a ``data`` axis for the batch and a ``spatial`` axis that shards the X axis of the label
volumes and of the output logits (for samples too large for one device). Parameters and optimiser state are
replicated. Under ``jit`` every reduction is global, so BatchNorm statistics are SyncBatchNorm's and the
confusion matrix of ``eval_step`` sums exactly over devices.

Batch keys (see :mod:`voxdet_jax.data.pipeline`), LiDAR (:data:`LIDAR_BATCH_KEYS`): ``points (B, P, 6)
float32``, ``grid_ind (B, P, 3) int32``, ``point_mask (B, P) bool``; camera (:data:`CAMERA_BATCH_KEYS`, a batch
with ``img``): ``img (B, H, W, 3) float32``, the camera parameters ``rots (B, 1, 3, 3)``, ``trans (B, 1, 3)``,
``intrins (B, 1, 4, 4)``, ``post_rots (B, 1, 3, 3)``, ``post_trans (B, 1, 3)``, ``bda (B, 4, 4)`` and
``stereo_depth (B, H, W) float32``; both: ``labels (B, X, Y, Z) uint8`` (255 = ignore), and for evaluation
optionally ``labels_full (B, fX, fY, fZ) uint8``: the dataset's labels before the ``data.label_downsample`` by
``f``, which ``eval_step`` scores against instead. The two detectors share everything after their forward.
The depth pretraining (``StepConfig.task = "depth_pretrain"``, :mod:`voxdet_jax.models.cgformer_seg_depth`) takes
camera batches with ``gt_depths (B, H, W) float32`` and ``gt_semantics (B, H, W) uint8`` instead of ``labels``
(:data:`DEPTH_PRETRAIN_BATCH_KEYS`): its loss is the KLD depth loss plus the 2-D segmentation loss, its
``eval_step`` matrix the segmentation's on the LiDAR pixels. With ``StepConfig.voxnt_target = "instance"`` a
training batch also holds ``instances (B, X, Y, Z) int32`` (the ground-truth instance ids on the label grid,
sharded like ``labels``), from which the regression targets are taken (:func:`regression_run_lengths`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from voxdet_jax import losses, metrics
from voxdet_jax.choices import VOXNT_TARGETS, check_choice
from voxdet_jax.models import cgformer_seg_depth
from voxdet_jax.models.voxdet_camera import CAMERA_PARAM_NAMES
from voxdet_jax.ops import voxnt
from voxdet_jax.train.state import ModelDefs, TrainState, merge_model

LIDAR_BATCH_KEYS = ("points", "grid_ind", "point_mask", "labels")
CAMERA_BATCH_KEYS = ("img", *CAMERA_PARAM_NAMES, "stereo_depth", "labels")
DEPTH_PRETRAIN_BATCH_KEYS = cgformer_seg_depth.BATCH_KEYS
BATCH_KEYS = LIDAR_BATCH_KEYS  # the keys of a LiDAR batch (earlier releases' name)
INSTANCES_KEY = "instances"
OPTIONAL_BATCH_KEYS = ("labels_full", INSTANCES_KEY)
TASKS = ("occupancy", "depth_pretrain")


def batch_keys(batch) -> tuple[str, ...]:
    """The required keys of ``batch``: :data:`DEPTH_PRETRAIN_BATCH_KEYS` when it holds ``gt_depths``,
    :data:`CAMERA_BATCH_KEYS` when it holds ``img``, else the LiDAR ones."""
    if "gt_depths" in batch:
        return DEPTH_PRETRAIN_BATCH_KEYS
    return CAMERA_BATCH_KEYS if "img" in batch else LIDAR_BATCH_KEYS


@dataclass(frozen=True)
class StepConfig:
    """Static settings of the steps (hashable, closed over by ``jit``).

    ``task``: ``"occupancy"`` (the detectors: VoxDet losses, voxel confusion matrix) or ``"depth_pretrain"``
    (:mod:`voxdet_jax.models.cgformer_seg_depth`, whose loss reads ``model_config``, the run's frozen
    :class:`~voxdet_jax.configs.model.DepthPretrainConfig`). ``voxnt_target``: one of
    :data:`voxdet_jax.choices.VOXNT_TARGETS`, where the regression targets come from
    (:func:`regression_run_lengths`); ``"instance"`` makes ``instances`` a required key of the training batch.
    """

    num_classes: int
    class_weights: tuple[float, ...]
    loss_weights: losses.LossWeights
    loss_fidelity: str = "official"
    gt_refine: bool = True
    task: str = "occupancy"
    model_config: object = None
    voxnt_target: str = "released"

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")
        check_choice("voxnt_target", self.voxnt_target, VOXNT_TARGETS)
        if self.voxnt_target == "instance" and self.task != "occupancy":
            raise ValueError(f"voxnt_target: 'instance' is a target of the occupancy task, not of {self.task!r}")


def make_mesh(data: int = -1, spatial: int = 1, devices=None) -> Mesh:
    """A ``(data, spatial)`` mesh over ``devices`` (default: all). ``data=-1`` uses every device left."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if spatial < 1 or n % spatial:
        raise ValueError(f"mesh spatial size must divide the {n} available devices, got {spatial}")
    if data == -1:
        data = n // spatial
    if data * spatial != n:
        raise ValueError(f"mesh data x spatial = {data} x {spatial} must equal the {n} available devices")
    return Mesh(np.asarray(devices).reshape(data, spatial), ("data", "spatial"))


def batch_shardings(mesh: Mesh, keys: tuple[str, ...] = BATCH_KEYS) -> dict[str, NamedSharding]:
    """Shardings of the batch entries ``keys``: batch over ``data``; label X (both grids) over ``spatial``."""
    per_sample = NamedSharding(mesh, P("data"))
    known = {k: per_sample for k in (*LIDAR_BATCH_KEYS, *CAMERA_BATCH_KEYS, *DEPTH_PRETRAIN_BATCH_KEYS)}
    known["labels"] = known["labels_full"] = known[INSTANCES_KEY] = NamedSharding(mesh, P("data", "spatial"))
    unknown = sorted(set(keys) - set(known))
    if unknown:
        raise ValueError(f"batch: unknown keys {unknown}; expected {sorted(known)}")
    return {k: known[k] for k in keys}


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def regression_run_lengths(labels: jax.Array, instances: jax.Array | None, voxnt_target: str) -> jax.Array:
    """The run lengths the regression targets are normalised from: ``"released"``:
    :func:`voxdet_jax.ops.voxnt.run_lengths` of the (unrefined) labels, as the released code; ``"instance"``:
    :func:`voxdet_jax.ops.voxnt.instance_run_lengths` of the labels and the batch's ``instances`` (a run also ends
    where the instance id changes, so touching same-class objects get their own targets). ``(B, X, Y, Z, 6)``
    int32 either way."""
    check_choice("voxnt_target", voxnt_target, VOXNT_TARGETS)
    if voxnt_target == "released":
        return voxnt.run_lengths(labels)
    if instances is None:
        raise ValueError(
            "batch: voxnt_target='instance' needs the ground-truth 'instances' (B, X, Y, Z) int32 in the batch "
            "(the pipeline's with_instances, voxdet_jax.train.data.wants_instances)"
        )
    return voxnt.instance_run_lengths(labels, instances)


def _targets(
    labels: jax.Array, gt_refine: bool, instances: jax.Array | None = None, voxnt_target: str = "released"
) -> tuple[jax.Array, jax.Array]:
    """(refined target, official-normalised VoxNT offsets of the unrefined labels), as the released code; with
    ``voxnt_target="instance"`` the offsets come from the instance-aware run lengths. The GT refinement always
    uses the released run lengths (its car filter is defined on class runs: the released rule, unchanged)."""
    rl = voxnt.run_lengths(labels)
    reg = rl if voxnt_target == "released" else regression_run_lengths(labels, instances, voxnt_target)
    offsets = voxnt.official_offsets(reg)
    target = voxnt.refine_labels_official(labels, rl) if gt_refine else labels
    return target.astype(jnp.int32), offsets


def _forward(model, batch, key: jax.Array | None = None):
    """The detector's forward on a LiDAR or a camera batch (``key``: the camera voxel proposal's fallback RNG)."""
    if "img" in batch:
        return model(batch["img"], tuple(batch[k] for k in CAMERA_PARAM_NAMES), batch["stereo_depth"], key=key)
    return model(batch["points"], batch["grid_ind"], batch["point_mask"])


def _loss(cfg: StepConfig, model, batch, step: jax.Array, logits_sharding: NamedSharding | None):
    """``(total, weighted terms)`` of one forward in training mode (the task's losses)."""
    if cfg.task == "depth_pretrain":
        outputs = cgformer_seg_depth.forward(model, batch)
        outputs = {k: v.astype(jnp.float32) for k, v in outputs.items()}
        return cgformer_seg_depth.loss(outputs, batch, cfg.model_config)
    target, gt_offsets = _targets(batch["labels"], cfg.gt_refine, batch.get(INSTANCES_KEY), cfg.voxnt_target)
    outputs = _forward(model, batch, jax.random.fold_in(jax.random.key(0), step))
    if logits_sharding is not None:
        outputs = dict(outputs)
        outputs["logits"] = jax.lax.with_sharding_constraint(outputs["logits"], logits_sharding)
    outputs = {k: v.astype(jnp.float32) for k, v in outputs.items()}
    class_weights = jnp.asarray(cfg.class_weights, jnp.float32)
    return losses.voxdet_loss(outputs, target, gt_offsets, class_weights, cfg.loss_weights, cfg.loss_fidelity)


def loss_and_grads(
    defs: ModelDefs,
    cfg: StepConfig,
    state: TrainState,
    batch: dict[str, jax.Array],
    logits_sharding: NamedSharding | None = None,
):
    """Pure forward + backward: ``((total, terms), grads, new_batch_stats, new_other)``.

    ``grads`` has the tree of ``state.params``. The VoxNT targets and the GT refinement are computed here from
    ``batch["labels"]`` (regression targets from the unrefined labels, as released).
    """

    def loss_fn(params):
        # Fresh copies of the mutable state, created at this trace level so BatchNorm / RNG updates are allowed.
        batch_stats, other = jax.tree.map(lambda x: x, (state.batch_stats, state.other))
        model = nnx.merge(defs.train, params, batch_stats, other)
        total, terms = _loss(cfg, model, batch, state.step, logits_sharding)
        _, _, new_bs, new_other = nnx.split(model, nnx.Param, nnx.BatchStat, ...)
        return total, (terms, new_bs, new_other)

    (total, (terms, new_bs, new_other)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    return (total, terms), grads, new_bs, new_other


def train_step(
    defs: ModelDefs,
    tx: optax.GradientTransformation,
    cfg: StepConfig,
    state: TrainState,
    batch: dict[str, jax.Array],
    logits_sharding: NamedSharding | None = None,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimiser update. Pure: returns the new state and scalar metrics (weighted loss terms, ``loss``,
    ``grad_norm``)."""
    (total, terms), grads, new_bs, new_other = loss_and_grads(defs, cfg, state, batch, logits_sharding)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    new_state = TrainState(step=state.step + 1, params=params, opt_state=opt_state, batch_stats=new_bs, other=new_other)
    out = dict(terms)
    out["loss"] = total
    out["grad_norm"] = optax.tree.norm(grads)
    return new_state, out


def jit_loss_and_grads(
    defs: ModelDefs, cfg: StepConfig, mesh: Mesh, state: TrainState, keys: tuple[str, ...] = LIDAR_BATCH_KEYS
) -> Callable:
    """``jax.jit(loss_and_grads)`` with the train step's shardings (for gradient checks and accumulation);
    ``keys``: the batch's (:data:`LIDAR_BATCH_KEYS` or :data:`CAMERA_BATCH_KEYS`)."""
    s_sh = state_shardings(state, mesh)

    def fn(state, batch):
        return loss_and_grads(defs, cfg, state, batch)

    return jax.jit(fn, in_shardings=(s_sh, batch_shardings(mesh, _train_keys(cfg, keys))))


def _train_keys(cfg: StepConfig, keys: tuple[str, ...]) -> tuple[str, ...]:
    """The training batch's keys: ``keys`` plus ``instances`` when the regression targets need them."""
    if cfg.voxnt_target == "instance" and INSTANCES_KEY not in keys:
        return (*keys, INSTANCES_KEY)
    return tuple(keys)


def upsample_prediction(pred: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """``(B, X, Y, Z)`` classes -> ``shape = (B, fX, fY, fZ)`` by repeating every voxel ``f`` times per axis.

    The upsampling ``voxdet-jax predict`` writes prediction files with (``numpy.repeat`` along each axis), here
    as one broadcast on device. ``f`` must be the same integer on the three axes (``f = 1`` returns ``pred``).
    """
    b, x, y, z = pred.shape
    if len(shape) != 4 or shape[0] != b or any(t % s for s, t in zip((x, y, z), shape[1:], strict=True)):
        raise ValueError(f"shape: expected (B, fX, fY, fZ) for predictions of shape {pred.shape}, got {shape}")
    factors = {t // s for s, t in zip((x, y, z), shape[1:], strict=True)}
    if len(factors) != 1:
        raise ValueError(f"shape: {shape} is not one integer multiple of the prediction grid {pred.shape[1:]}")
    f = factors.pop()
    if f == 1:
        return pred
    up = jnp.broadcast_to(pred[:, :, None, :, None, :, None], (b, x, f, y, f, z, f))
    return up.reshape(shape)


def eval_step(
    defs: ModelDefs, cfg: StepConfig, state: TrainState, batch: dict[str, jax.Array]
) -> tuple[jax.Array, jax.Array]:
    """Forward in eval mode; returns ``(confusion matrix (C, C) int32, predictions (B, X, Y, Z) uint8)``.

    Evaluated against the raw labels (no refinement), as the released validation. With ``batch["labels_full"]``
    (the dataset's grid, ``f`` times the model's label grid) the matrix is taken there, on the prediction
    upsampled as ``predict`` writes it (:func:`upsample_prediction`): the benchmark's number. Without it, against
    ``batch["labels"]`` (the model's grid). The predictions stay at the model's grid. The depth pretraining
    returns its segmentation's matrix on the LiDAR pixels and the ``(B, H, W)`` segmentation.
    """
    model = merge_model(defs, state, train=False)
    if cfg.task == "depth_pretrain":  # the segmentation head on the LiDAR pixels (B, H, W)
        outputs = cgformer_seg_depth.forward(model, batch)
        pred = jnp.argmax(outputs["seg_logits"], axis=-1).astype(jnp.uint8)
        return cgformer_seg_depth.seg_confusion(outputs, batch, cfg.num_classes), pred
    outputs = _forward(model, batch)
    pred = jnp.argmax(outputs["logits"], axis=-1).astype(jnp.uint8)
    target = batch.get("labels_full", batch["labels"])
    cm = metrics.confusion_matrix(upsample_prediction(pred, target.shape), target, cfg.num_classes)
    return cm, pred


def state_shardings(state: TrainState, mesh: Mesh):
    """Every leaf of the state replicated over the mesh."""
    rep = replicated(mesh)
    return jax.tree.map(lambda _: rep, state)


def jit_train_step(
    defs: ModelDefs,
    tx,
    cfg: StepConfig,
    mesh: Mesh,
    state: TrainState,
    donate: bool = True,
    keys: tuple[str, ...] = LIDAR_BATCH_KEYS,
) -> Callable:
    """``jax.jit(train_step)`` with explicit shardings over ``mesh`` (state replicated, batch data-parallel);
    ``keys``: the batch's (:data:`LIDAR_BATCH_KEYS` or :data:`CAMERA_BATCH_KEYS`)."""
    s_sh = state_shardings(state, mesh)
    b_sh = batch_shardings(mesh, _train_keys(cfg, keys))
    logits_sh = NamedSharding(mesh, P("data", "spatial")) if mesh.shape["spatial"] > 1 else None

    def step(state, batch):
        return train_step(defs, tx, cfg, state, batch, logits_sh)

    return jax.jit(
        step,
        in_shardings=(s_sh, b_sh),
        out_shardings=(s_sh, replicated(mesh)),
        donate_argnums=(0,) if donate else (),
    )


class _EvalStep:
    """``jax.jit(eval_step)`` per set of batch keys (with or without ``labels_full``): call it or ``.lower`` it."""

    def __init__(self, defs: ModelDefs, cfg: StepConfig, mesh: Mesh, state: TrainState):
        self.defs, self.cfg, self.mesh = defs, cfg, mesh
        self.state_shardings = state_shardings(state, mesh)
        self.jitted: dict[tuple[str, ...], Callable] = {}

    def _jit(self, batch) -> Callable:
        keys = tuple(sorted(batch))
        if keys not in self.jitted:

            def step(state, batch):
                return eval_step(self.defs, self.cfg, state, batch)

            self.jitted[keys] = jax.jit(
                step,
                in_shardings=(self.state_shardings, batch_shardings(self.mesh, keys)),
                out_shardings=(replicated(self.mesh), NamedSharding(self.mesh, P("data", "spatial"))),
            )
        return self.jitted[keys]

    def __call__(self, state, batch):
        return self._jit(batch)(state, batch)

    def lower(self, state, batch):
        return self._jit(batch).lower(state, batch)


def jit_eval_step(defs: ModelDefs, cfg: StepConfig, mesh: Mesh, state: TrainState) -> Callable:
    """``jax.jit(eval_step)`` with explicit shardings; the confusion matrix comes back replicated.

    Called like ``eval_step`` (``fn(state, batch)``) or lowered (``fn.lower(state, batch)``); a batch with
    ``labels_full`` compiles its own executable.
    """
    return _EvalStep(defs, cfg, mesh, state)


def put_batch(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Place a host batch (global arrays on every process) onto the mesh with the batch shardings.

    Takes the keys of :func:`batch_keys` (all required; LiDAR or camera) and ``OPTIONAL_BATCH_KEYS`` present in
    ``batch``; other keys stay behind.
    """
    required = batch_keys(batch)
    missing = [k for k in required if k not in batch]
    if missing:
        raise ValueError(f"batch is missing keys {missing}; expected {list(required)}")
    keys = required + tuple(k for k in OPTIONAL_BATCH_KEYS if k in batch)
    sh = batch_shardings(mesh, keys)
    if jax.process_count() == 1:
        return {k: jax.device_put(np.asarray(batch[k]), sh[k]) for k in keys}
    return {
        k: jax.make_array_from_callback(np.shape(batch[k]), sh[k], lambda idx, a=np.asarray(batch[k]): a[idx])
        for k in keys
    }
