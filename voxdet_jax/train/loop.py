"""The training loop: progress bar, periodic validation, TensorBoard + JSON-lines logs, checkpoints, report.

:func:`train` is what ``voxdet-jax train`` runs; :func:`evaluate` what ``voxdet-jax evaluate`` runs. Both build
the model from an :class:`~voxdet_jax.configs.ExperimentConfig`, place the state on a ``(data, spatial)``
mesh and call the jitted pure steps of :mod:`voxdet_jax.train.step`.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import time
from collections.abc import Iterable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from voxdet_jax import losses, metrics
from voxdet_jax.configs import ExperimentConfig
from voxdet_jax.data import labels as label_tables
from voxdet_jax.data.lidar import upsample_labels
from voxdet_jax.io_utils import atomic_write_text, check_writable_dir
from voxdet_jax.models import build_model
from voxdet_jax.train import checkpoint as ckpt_lib
from voxdet_jax.train import data as data_lib
from voxdet_jax.train.optim import make_optimizer
from voxdet_jax.train.state import TrainState, create_train_state
from voxdet_jax.train.step import (
    CAMERA_BATCH_KEYS,
    DEPTH_PRETRAIN_BATCH_KEYS,
    LIDAR_BATCH_KEYS,
    StepConfig,
    jit_eval_step,
    jit_train_step,
    make_mesh,
    put_batch,
    state_shardings,
)


@dataclasses.dataclass
class Run:
    """Everything built from a config: mesh, model definitions, optimiser, jitted steps, state."""

    cfg: ExperimentConfig
    mesh: jax.sharding.Mesh
    defs: object
    tx: object
    step_cfg: StepConfig
    state: TrainState
    train_step: object
    eval_step: object


def make_tx(cfg: ExperimentConfig):
    """The run's optax optimiser (AdamW + OneCycleLR) from ``cfg.train``."""
    t = cfg.train
    return make_optimizer(max_lr=t.max_lr, total_steps=t.total_steps, b1=t.b1, b2=t.b2, weight_decay=t.weight_decay,
                          clip_norm=t.clip_norm, pct_start=t.pct_start)  # fmt: skip


def step_config(cfg: ExperimentConfig) -> StepConfig:
    """The static settings of the train / eval steps of ``cfg``."""
    labelset = label_tables.get_labelset(data_lib.labelset_name(cfg))
    pretrain = data_lib.is_depth_pretrain(cfg)
    return StepConfig(
        num_classes=cfg.model.num_classes,
        class_weights=tuple(float(w) for w in label_tables.class_weights(labelset)),
        loss_weights=losses.LossWeights.preset(cfg.train.loss_weights),
        loss_fidelity=cfg.train.loss_fidelity,
        gt_refine=cfg.train.gt_refine,
        task="depth_pretrain" if pretrain else "occupancy",
        model_config=cfg.model if pretrain else None,
        voxnt_target=cfg.train.voxnt_target,
    )


def build_run(cfg: ExperimentConfig, devices=None, *, abstract: bool = False) -> Run:
    """Build model, optimiser and jitted steps for ``cfg``; the state is placed (replicated) on the mesh.

    ``devices`` restricts the mesh (default: all devices, ``train.mesh_data`` x ``train.mesh_spatial``). With
    ``abstract`` no initialiser runs and ``state`` holds ``jax.ShapeDtypeStruct`` leaves with the mesh's
    shardings (the target of a checkpoint restore). The steps are ``jax.jit`` functions, compiled on first use
    (a second build of the same config compiles again, served by the persistent XLA compilation cache).
    """
    mesh = make_mesh(cfg.train.mesh_data, cfg.train.mesh_spatial, devices=devices)
    if abstract:
        model = nnx.eval_shape(lambda: build_model(cfg.model, seed=cfg.train.seed))
    else:
        model = build_model(cfg.model, seed=cfg.train.seed)
    tx = make_tx(cfg)
    defs, state = create_train_state(model, tx, abstract=abstract)
    shardings = state_shardings(state, mesh)
    state = ckpt_lib.abstract_like(state, shardings) if abstract else jax.device_put(state, shardings)
    step_cfg = step_config(cfg)
    return Run(
        cfg=cfg,
        mesh=mesh,
        defs=defs,
        tx=tx,
        step_cfg=step_cfg,
        state=state,
        train_step=jit_train_step(defs, tx, step_cfg, mesh, state, keys=batch_keys_of(cfg)),
        eval_step=jit_eval_step(defs, step_cfg, mesh, state),
    )


def batch_keys_of(cfg: ExperimentConfig) -> tuple[str, ...]:
    """The batch keys ``cfg``'s model trains on (:data:`~voxdet_jax.train.step.CAMERA_BATCH_KEYS`, the LiDAR ones
    or, for the depth pretraining, :data:`~voxdet_jax.train.step.DEPTH_PRETRAIN_BATCH_KEYS`)."""
    if data_lib.is_depth_pretrain(cfg):
        return DEPTH_PRETRAIN_BATCH_KEYS
    return CAMERA_BATCH_KEYS if data_lib.is_camera(cfg) else LIDAR_BATCH_KEYS


def workdir_config(workdir: str | Path, data: dict | None = None) -> ExperimentConfig:
    """The :class:`ExperimentConfig` of a work directory's ``config.json``, with ``data`` overriding ``cfg.data``
    fields (e.g. ``{"root": ..., "val_split": ...}``); reads one small file."""
    cfg = ExperimentConfig.from_dict(ckpt_lib.read_config(Path(workdir)))
    if data:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **data))
    return cfg


def restore_from_workdir(
    workdir: str | Path, which: str = "best", *, data: dict | None = None, devices=None
) -> tuple[Run, dict, str]:
    """The run of a work directory with its ``checkpoints/<which>`` state restored: ``(run, meta, which)``.

    Args:
      workdir: a directory written by :func:`train` or ``voxdet-jax convert`` (``config.json`` + checkpoints).
      which: ``"best"`` (falls back to ``"latest"`` when there is no best checkpoint) or ``"latest"``.
      data: overrides of ``cfg.data`` (e.g. ``{"root": ..., "val_split": ...}``); the model is unaffected.
      devices: restrict the mesh (as :func:`build_run`).

    Returns the :class:`Run` (restored state on the mesh), the checkpoint's ``meta`` (``step``, ...) and the
    checkpoint actually read. No initialiser runs (the state is built abstractly).
    """
    if which not in ("best", "latest"):
        raise ValueError(f"which: expected 'best' or 'latest', got {which!r}")
    workdir = Path(workdir)
    cfg = workdir_config(workdir, data)
    run = build_run(cfg, devices, abstract=True)
    ckpt = ckpt_lib.Checkpointer(workdir, keep=cfg.train.keep_checkpoints, read_only=True)
    try:
        if which == "best" and ckpt.best_step() is None:
            which = "latest"
        run.state, _, meta = ckpt.restore(run.state, which=which)
    finally:
        ckpt.close()
    return run, meta, which


def compile_step(name: str, fn, *args, verbose: bool = True):
    """``fn.lower(*args).compile()``: compile a jitted step ahead of time, as its own visible phase.

    Prints ``compiling NAME ... done in N s`` (with ``verbose``); returns the compiled executable, called like
    ``fn`` with arguments of the same shapes, dtypes and shardings.
    """
    if verbose:
        print(f"compiling {name} ...", end=" ", flush=True)
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    if verbose:
        print(f"done in {time.perf_counter() - t0:.1f} s", flush=True)
    return compiled


def run_evaluation(run: Run, batches: Iterable[dict], *, progress: bool = False, keep_predictions: int = 1):
    """Confusion matrix over ``batches`` and the first ``keep_predictions`` (labels, prediction) pairs.

    The matrix is at the dataset's grid when the batches hold ``labels_full`` (as :func:`data_lib.val_batches`
    gives them for a downsampled model grid; see :func:`voxdet_jax.train.step.eval_step`); the kept pairs are at
    the model's grid.
    """
    c = run.cfg.model.num_classes
    cm = np.zeros((c, c), np.int64)
    kept = []
    for batch in tqdm(batches, desc="eval", disable=not progress, leave=False):
        dev = put_batch(batch, run.mesh)
        batch_cm, pred = run.eval_step(run.state, dev)
        cm += np.asarray(jax.device_get(batch_cm), np.int64)
        if len(kept) < keep_predictions:
            kept.append((np.asarray(batch["labels"][0]), np.asarray(jax.device_get(pred)[0])))
    return cm, kept


def baseline_name(cfg: ExperimentConfig) -> str:
    """The key of the trivial baseline's scores in ``metrics.json``: ``baseline_lidar_majority`` (LiDAR models)
    or ``baseline_stereo_majority`` (camera models)."""
    return "baseline_stereo_majority" if data_lib.is_camera(cfg) else "baseline_lidar_majority"


def majority_baseline(batches: Iterable[dict], train_counts: np.ndarray, cfg: ExperimentConfig) -> np.ndarray:
    """Confusion matrix of a trivial baseline on ``batches``.

    Every label voxel the sensor input shows occupied is labelled with the most frequent non-empty class of the
    training labels; every other voxel is empty. A model that learned nothing about geometry or semantics cannot
    beat this by much. Scored on ``labels_full`` (the dataset's grid) when the batches hold them, as the model is.

    * LiDAR: the voxels holding a point (:func:`voxdet_jax.train.data.points_occupancy`), at the grid scored.
    * Camera: the voxels holding a pixel of the stereo depth map unprojected as the model's voxel proposal does
      (:func:`voxdet_jax.train.data.stereo_occupancy`), taken at the model's label grid and upsampled to the grid
      scored as the model's prediction is (:func:`voxdet_jax.train.step.upsample_prediction`'s rule). Stereo
      depth errs by 0.1-0.4 m at 10-20 m, more than a 0.2 m voxel: taken at the 0.2 m grid directly, the
      baseline loses most of its surface voxels (completion IoU 3 % instead of 13 % on the synthetic camera
      benchmark), which would flatter the model.
    """
    c = cfg.model.num_classes
    majority = int(np.argmax(train_counts[1:]) + 1)
    cm = np.zeros((c, c), np.int64)
    for batch in batches:
        labels = np.asarray(batch.get("labels_full", batch["labels"]))
        if data_lib.is_camera(cfg):
            occupied = data_lib.stereo_occupancy(batch, batch["labels"].shape[1:], cfg)
            for axis, (n, m) in enumerate(zip(labels.shape[1:], occupied.shape[1:], strict=True), start=1):
                occupied = occupied.repeat(n // m, axis=axis)
        else:
            occupied = data_lib.points_occupancy(batch, labels.shape[1:], cfg)
        pred = np.where(occupied, majority, 0).astype(np.uint8)
        cm = metrics.update(cm, pred, labels, num_classes=c)
    return cm


class _Logger:
    """JSON lines (``log.jsonl``) plus TensorBoard scalars (``tb/``), written by process 0 only.

    A run continuing from checkpoint ``start_step`` first drops what an interrupted earlier run logged after that
    step (it is logged again), so a resumed run's logs read like an uninterrupted run's: ``log.jsonl`` keeps its
    records of steps ``<= start_step`` (none for a fresh start, ``start_step == 0``, which logs step 0 again) and
    TensorBoard hides the events of later steps (``purge_step``).
    """

    def __init__(self, workdir: Path, enabled: bool, start_step: int = 0):
        self.enabled = enabled
        self.path = workdir / "log.jsonl"
        self.tb = None
        if enabled:
            self._keep_through(start_step if start_step > 0 else -1)
            try:
                from tensorboardX import SummaryWriter

                self.tb = SummaryWriter(str(workdir / "tb"), purge_step=start_step + 1 if start_step > 0 else 0)
            except Exception as err:  # TensorBoard is optional at runtime
                print(f"tensorboardX unavailable ({err}); logging JSON lines only")

    def _keep_through(self, step: int) -> None:
        """Rewrite ``log.jsonl`` (atomically) with its records of steps ``<= step``; a torn last line goes too."""
        if not self.path.exists():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                if int(json.loads(line)["step"]) <= step:
                    kept.append(line + "\n")
            except (ValueError, KeyError, TypeError):  # a line cut short by a kill
                continue
        atomic_write_text(self.path, "".join(kept))

    def log(self, step: int, kind: str, values: dict) -> None:
        if not self.enabled:
            return
        rec = {"step": int(step), "kind": kind, "time": time.time(), **{k: _py(v) for k, v in values.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and math.isfinite(float(v)):
                    self.tb.add_scalar(f"{kind}/{k}", float(v), int(step))

    def close(self):
        if self.tb is not None:
            self.tb.close()


def _py(v):
    if isinstance(v, (np.generic, np.ndarray, jax.Array)):
        return np.asarray(v).item()
    return v


def _scores(cm: np.ndarray, class_names, cfg: ExperimentConfig) -> dict:
    """The official scores of ``cm`` plus ``grid``: the label grid they were taken on (the dataset's); for the
    depth pretraining the image size ``(H, W)`` (its matrix counts the pixels holding a LiDAR point)."""
    grid = cfg.model.input_size if data_lib.is_depth_pretrain(cfg) else data_lib.file_grid(cfg)
    return {**metrics.summarize(cm, "official", class_names), "grid": list(grid)}


def _print_scores(title: str, s: dict) -> None:
    grid = "x".join(map(str, s["grid"]))
    if len(s["grid"]) == 2:  # the depth pretraining's 2-D segmentation
        print(f"{title}: segmentation mIoU {100 * s['miou']:.2f}  (LiDAR pixels of {grid} images)")
        return
    print(f"{title}: completion IoU {100 * s['completion_iou']:.2f}  mIoU {100 * s['miou']:.2f}  (at {grid})")


class StepMeter:
    """Steps/s and ETA from completed steps only: compilation, validation and checkpoint pauses are excluded.

    Call :meth:`mark` when a step is dispatched after a pause (and before the first), :meth:`complete` each time a
    step has finished (steps are waited on one behind dispatch, so consecutive completions are one step apart).
    ``rate`` is the mean over the last ``window`` completed steps; ``None`` until one step completed.
    """

    def __init__(self, total: int, done: int = 0, window: int = 20, clock=time.perf_counter):
        self.total, self.done, self.clock = int(total), int(done), clock
        self.durations: collections.deque[float] = collections.deque(maxlen=window)
        self._since: float | None = None

    def mark(self, now: float | None = None) -> None:
        self._since = self.clock() if now is None else now

    def complete(self, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        if self._since is not None:
            self.durations.append(now - self._since)
        self._since = now
        self.done += 1

    @property
    def rate(self) -> float | None:
        total = sum(self.durations)
        return len(self.durations) / total if self.durations and total > 0 else None

    @property
    def eta_s(self) -> float | None:
        rate = self.rate
        return None if rate is None else max(self.total - self.done, 0) / rate


def progress_postfix(
    meter: StepMeter, loss: float | None = None, scores: dict | None = None, val_step: int | None = None
) -> str:
    """The progress line's tail: ``sps 1.85 | eta 1:02:03 | loss 0.123 | val@400 IoU 53.71 mIoU 1.21``.

    ``scores`` are the last validation's (taken at step ``val_step``, named after ``val@`` when given)."""
    rate, eta = meter.rate, meter.eta_s
    parts = [f"sps {rate:.2f}" if rate is not None else "sps ?"]
    parts.append(f"eta {_hms(eta)}" if eta is not None else "eta ?")
    if loss is not None:
        parts.append(f"loss {loss:.3f}")
    if scores is not None:
        at = "" if val_step is None else f"@{val_step}"
        parts.append(f"val{at} IoU {100 * scores['completion_iou']:.2f} mIoU {100 * scores['miou']:.2f}")
    return " | ".join(parts)


def _hms(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


_BAR_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]"  # tqdm prefixes ", "


def _check_workdir(workdir: Path, cfg: ExperimentConfig) -> None:
    if (workdir / "config.json").exists():
        old = ckpt_lib.read_config(workdir)
        if old.get("model") != json.loads(cfg.to_json())["model"]:
            raise ValueError(
                f"{str(workdir)!r} holds a run of an incompatible model config (preset {old.get('name')!r}); "
                "use another --workdir"
            )


def _resume(run: Run, ckpt: ckpt_lib.Checkpointer, train_data, workdir: Path) -> tuple[int, dict]:
    """Restore the latest checkpoint into ``run`` and ``train_data``: the step to continue from (0: none) and the
    checkpoint's ``meta``."""
    if ckpt.latest_step() is None:
        return 0, {}
    run.state, data_state, meta = ckpt.restore(ckpt_lib.abstract_like(run.state))
    train_data.restore(data_state)
    print(f"resumed from step {int(meta['step'])} in {workdir}")
    return int(meta["step"]), meta


def _start_report(run: Run, val_batches, class_names, logger: _Logger) -> dict:
    """Scores of the initial model and of the trivial baseline on the validation scenes."""
    cfg = run.cfg
    s0 = _scores(run_evaluation(run, val_batches)[0], class_names, run.cfg)
    _print_scores("start (step 0)", s0)
    logger.log(0, "val", s0)
    if data_lib.is_depth_pretrain(cfg):  # no occupancy, no occupancy baseline
        return {"start": s0}
    counts = data_lib.train_class_counts(cfg)
    base = _scores(majority_baseline(val_batches, counts, cfg), class_names, cfg)
    seen = "stereo-depth-seen" if data_lib.is_camera(cfg) else "LiDAR-seen"
    _print_scores(f"trivial baseline ({seen} voxels -> most frequent class)", base)
    return {"start": s0, baseline_name(cfg): base}


def _log_train(run: Run, done: int, m: dict, rate: float | None, logger: _Logger) -> float:
    """Log the metrics of step ``done`` (a completed step); returns its loss."""
    m = {k: float(v) for k, v in jax.device_get(m).items()}
    if not math.isfinite(m["loss"]):
        raise FloatingPointError(f"loss became {m['loss']} at step {done}")
    m["lr"] = float(run_lr(run, done - 1))
    m["steps_per_s"] = rate
    logger.log(done, "train", m)
    return m["loss"]


def _validate(run: Run, done: int, val_batches, class_names, logger: _Logger) -> dict:
    scores = _scores(run_evaluation(run, val_batches)[0], class_names, run.cfg)
    logger.log(done, "val", scores)
    return scores


def _save(ckpt: ckpt_lib.Checkpointer, run: Run, done: int, train_data, scores: dict | None,
          start_report: dict) -> None:  # fmt: skip
    """Checkpoint step ``done``; ``scores`` (validation at this very step, or ``None``) rank the best one.

    ``start_report`` (the scores at step 0 and of the baseline) travels in the checkpoint's meta, so a resumed
    run's ``metrics.json`` reports them as an uninterrupted run's does.
    """
    val_metrics = {"miou": scores["miou"]} if scores is not None else None
    meta = {"step": done, "config": run.cfg.name, "metrics": val_metrics or {}, "start_report": start_report}
    ckpt.save(done, run.state, train_data.state(), meta, val_metrics)


def _train_steps(run, train_fn, first_batch, train_data, val_batches, ckpt, logger, class_names, *, start_step,
                 end_step, show: bool, start_report: dict) -> None:  # fmt: skip
    """Steps ``start_step + 1 .. end_step`` with validation, logging and checkpoints at their intervals.

    Step ``k`` is dispatched before step ``k - 1`` is waited on, so the device always has the next step queued;
    the bar advances as steps complete.
    """
    t = run.cfg.train
    meter = StepMeter(t.steps, start_step)
    bar = tqdm(total=t.steps, initial=start_step, desc="train", disable=not show, bar_format=_BAR_FORMAT)
    bar.set_postfix_str(progress_postfix(meter))
    loss, scores, val_step, pending = None, None, None, None

    def finish(done: int, m: dict) -> None:
        nonlocal loss
        jax.block_until_ready(m)
        meter.complete()
        if done % t.log_every == 0 or done == t.steps:
            loss = _log_train(run, done, m, meter.rate, logger)
        bar.set_postfix_str(progress_postfix(meter, loss, scores, val_step), refresh=False)
        bar.update(1)

    meter.mark()
    for step in range(start_step, end_step):
        batch = first_batch if step == start_step else put_batch(next(train_data), run.mesh)
        run.state, m = train_fn(run.state, batch)
        done = step + 1
        if pending is not None:
            finish(*pending)
        pending = (done, m)
        validate = done % t.eval_every == 0 or done == t.steps
        checkpoint = done % t.checkpoint_every == 0 or done in (t.steps, end_step)
        if validate or checkpoint:
            finish(*pending)
            pending = None
            if validate:
                scores, val_step = _validate(run, done, val_batches, class_names, logger), done
                what = "seg" if len(scores["grid"]) == 2 else f"completion IoU {100 * scores['completion_iou']:.2f}"
                bar.write(f"step {done}: val {what} mIoU {100 * scores['miou']:.2f}")
                bar.set_postfix_str(progress_postfix(meter, loss, scores, val_step))
            if checkpoint:
                _save(ckpt, run, done, train_data, scores if validate else None, start_report)
            meter.mark()
    if pending is not None:
        finish(*pending)
    bar.close()


def _final_report(run: Run, val_batches, class_names, ckpt, workdir: Path, *, is_main: bool, render: bool) -> dict:
    """Final validation, ``metrics.json`` and ``predictions.png`` (process 0)."""
    cfg = run.cfg
    cm, kept = run_evaluation(run, val_batches, keep_predictions=1)
    final = _scores(cm, class_names, cfg)
    _print_scores(f"end (step {cfg.train.steps})", final)
    out = {"end": final, "best_step": ckpt.best_step(), "latest_step": ckpt.latest_step()}
    if is_main and render and kept and not data_lib.is_depth_pretrain(cfg):
        try:
            from voxdet_jax.data import render as render_lib

            gt, pred = kept[0]
            title = f"{cfg.name} step {cfg.train.steps}"
            render_lib.save_comparison(workdir / "predictions.png", gt, pred, title=title)
        except ImportError as err:
            print(f"rendering skipped: {err}")
    return out


def train(
    cfg: ExperimentConfig,
    workdir: str | Path,
    *,
    resume: bool = True,
    progress: bool = True,
    render: bool = True,
    stop_at: int | None = None,
    init_state=None,
) -> dict:
    """Train ``cfg`` in ``workdir`` (resuming from its latest checkpoint), validate, report.

    Writes ``workdir/{config.json, log.jsonl, tb/, checkpoints/, metrics.json, predictions.png}`` and returns
    the metrics report (also printed): completion IoU / mIoU at the start, the end, the best checkpoint, and the
    trivial majority baseline (:func:`majority_baseline`: LiDAR- or stereo-seen voxels) computed on the same
    validation scenes. ``stop_at`` stops after that many
    steps (with a checkpoint), as a preemption would; a later call resumes exactly. The train and eval steps are
    compiled ahead of time, each announced with its compile time; the progress line shows steps/s and ETA of
    completed steps and the last validation scores.

    ``init_state(state) -> state`` initialises a fresh run's state (never a resumed one): what
    ``train.init_from`` asks for, the camera recipe's non-strict load of a depth-pretraining checkpoint. The CLI
    passes :func:`voxdet_jax.porting.init_from.init_train_state` on ``train.init_from``; a Python caller with
    ``train.init_from`` set passes it too (``functools.partial(init_train_state, source=cfg.train.init_from,
    config=cfg.model)``, returning ``(state, report)`` or a state), else ``ValueError``.

    The built-in synthetic scenes are generated in spawned worker processes: call ``train`` from a script under
    ``if __name__ == "__main__":`` (notebooks and the CLI need nothing).
    """
    workdir = Path(workdir)
    is_main = jax.process_index() == 0
    if cfg.train.init_from is not None and init_state is None:
        raise ValueError(
            f"train.init_from={cfg.train.init_from!r} needs init_state (e.g. functools.partial("
            "voxdet_jax.porting.init_from.init_train_state, source=cfg.train.init_from, config=cfg.model)); "
            "`voxdet-jax train` passes it"
        )
    check_writable_dir(workdir, "workdir")
    _check_workdir(workdir, cfg)
    # Data first: a missing or truncated file fails here (every frame checked by stat), before anything is written.
    train_data = data_lib.train_iterator(cfg)
    val_batches = data_lib.val_batches(cfg)
    run = build_run(cfg)
    class_names = label_tables.get_labelset(data_lib.labelset_name(cfg)).class_names
    workdir.mkdir(parents=True, exist_ok=True)
    if is_main:
        ckpt_lib.write_config(workdir, cfg.to_json())
    ckpt = ckpt_lib.Checkpointer(workdir, keep=cfg.train.keep_checkpoints)
    logger = None
    try:
        start_step, meta = _resume(run, ckpt, train_data, workdir) if resume else (0, {})
        if start_step == 0 and init_state is not None:
            got = init_state(run.state)
            run.state = got[0] if isinstance(got, tuple) else got
        logger = _Logger(workdir, is_main, start_step)
        end_step = cfg.train.steps if stop_at is None else min(stop_at, cfg.train.steps)
        report: dict = {"config": cfg.name, "steps": cfg.train.steps}
        run.eval_step = compile_step("eval step", run.eval_step, run.state, put_batch(val_batches[0], run.mesh),
                                     verbose=is_main)  # fmt: skip
        if start_step == 0:
            start_report = _start_report(run, val_batches, class_names, logger)
        else:  # the step-0 and baseline scores of the first run (checkpoints of earlier releases have none)
            start_report = meta.get("start_report", {})
        report.update(start_report)
        if start_step < end_step:
            first = put_batch(next(train_data), run.mesh)
            train_fn = compile_step("train step", run.train_step, run.state, first, verbose=is_main)
            _train_steps(run, train_fn, first, train_data, val_batches, ckpt, logger, class_names,
                         start_step=start_step, end_step=end_step, show=progress and is_main,
                         start_report=start_report)  # fmt: skip
        if end_step < cfg.train.steps:
            print(f"stopped at step {end_step} (checkpoint saved); run again to resume")
            report["stopped_at"] = end_step
            return report
        report.update(_final_report(run, val_batches, class_names, ckpt, workdir, is_main=is_main, render=render))
        if is_main:
            atomic_write_text(workdir / "metrics.json", json.dumps(report, indent=2, sort_keys=True))
        return report
    finally:
        if logger is not None:
            logger.close()
        ckpt.close()


def run_lr(run: Run, step: int) -> float:
    """The learning rate the schedule gives at 0-based update ``step``."""
    from voxdet_jax.train.optim import one_cycle_lr

    sched = one_cycle_lr(run.cfg.train.max_lr, run.cfg.train.total_steps, pct_start=run.cfg.train.pct_start)
    return float(sched(jnp.asarray(step)))


def evaluate(
    workdir: str | Path, *, data_root: str | None = None, which: str = "best", progress: bool = True,
    verbose: bool = True,
) -> dict:  # fmt: skip
    """Evaluate a work directory's checkpoint (``best`` or ``latest``) on the validation split.

    Returns the official scores (:func:`voxdet_jax.metrics.summarize`) at the dataset's label grid (the prediction
    upsampled as ``predict`` writes it when the model's grid is downsampled), plus ``grid`` (that grid), ``step``
    and ``which`` (the checkpoint read). ``verbose`` prints a one-line summary. The validation data is read first
    (a bad file fails, naming it, before the model is restored).
    """
    data = None if data_root is None else {"root": str(data_root)}
    batches = data_lib.val_batches(workdir_config(workdir, data))
    run, meta, which = restore_from_workdir(workdir, which, data=data)
    class_names = label_tables.get_labelset(data_lib.labelset_name(run.cfg)).class_names
    cm, _ = run_evaluation(run, batches, progress=progress)
    scores = _scores(cm, class_names, run.cfg)
    scores["step"] = int(meta["step"])
    scores["which"] = which
    if verbose:
        _print_scores(f"{which} checkpoint (step {meta['step']})", scores)
    return scores


def predict(
    workdir: str | Path,
    out: str | Path,
    *,
    data_root: str | None = None,
    split: str | None = None,
    which: str = "best",
    submission: bool = False,
    progress: bool = True,
) -> Path:
    """Write ``OUT/sequences/SS/predictions/NNNNNN.label`` (raw uint16 ids, 256x256x32) for a split.

    Predictions of presets on a downsampled label grid are upsampled by voxel repetition to the file grid.
    Without ``data_root`` the run's own data is used (the synthetic validation scenes are written as sequence
    ``08``, frames ``000000, 000005, ...``). No ground truth is read (a test split has none). With ``submission``
    a CodaLab zip ``OUT/submission.zip`` is built (checked against the dataset's ``voxels/*.bin`` when a real data
    root is given; only a prediction of all the test sequences 11..21 can pass the official validator).

    Before the model is restored: ``OUT`` must be writable, the split's frames must exist and, for a submission,
    the voxel folders of the predicted test sequences must be ones the validator accepts
    (:func:`voxdet_jax.data.submission.check_submission_dataset`).
    """
    from voxdet_jax.data import submission as sub

    out = check_writable_dir(out, "out")
    repl = {k: str(v) for k, v in (("root", data_root), ("val_split", split)) if v is not None}
    cfg = workdir_config(workdir, repl)
    pipe = data_lib.prediction_batches(cfg)
    if submission and cfg.data.root is not None:
        test = [s for s in data_lib.prediction_sequences(cfg) if s in sub.TEST_SEQUENCES]
        sub.check_submission_dataset(cfg.data.root, test)
    run, _, _ = restore_from_workdir(workdir, which, data=repl)
    f = cfg.data.label_downsample
    sequences = set()
    for batch in tqdm(pipe, desc="predict", total=len(pipe), disable=not progress):
        _, pred = run.eval_step(run.state, put_batch(batch, run.mesh))
        pred = np.asarray(jax.device_get(pred))[0]
        pred = upsample_labels(pred, f)
        seq_name, frame_no = batch_frame(batch)
        sequences.add(seq_name)
        sub.write_prediction(out, seq_name, frame_no, pred, grid_shape=pred.shape)
    print(f"wrote predictions for sequences {sorted(sequences)} under {out}")
    if submission:
        zpath = sub.make_submission_zip(
            out,
            out / "submission.zip",
            dataset_root=cfg.data.root,
            sequences=sorted(sequences),
            description={"name": f"voxdet-jax {cfg.name}"},
        )
        print(f"wrote {zpath}")
    return out


def batch_frame(batch: dict) -> tuple[str, int]:
    """``(sequence name, frame number)`` of a batch of one frame, as ``predict`` names its files: the built-in
    synthetic validation scenes (``sequence < 0``) are sequence ``"08"``, frames ``0, 5, 10, ...``."""
    seq = int(batch["sequence"][0])
    frame = int(batch["frame_id"][0])
    return ("08", 5 * frame) if seq < 0 else (f"{seq:02d}", frame)


@dataclasses.dataclass(frozen=True)
class FrameOutputs:
    """The eval-mode model outputs of one frame, on the host (see :func:`frame_outputs`).

    ``logits (X, Y, Z, C) float32`` at the model's label grid; ``offsets (X', Y', Z', 6) float32`` the regression
    branch's sigmoid outputs at its own grid (``label_shape // 4``), ``None`` for a model without the branch;
    ``batch`` the host batch it was computed from.
    """

    sequence: str
    frame: int
    logits: np.ndarray
    offsets: np.ndarray | None
    batch: dict


def jit_forward(run: Run):
    """``jax.jit`` of the eval-mode forward of ``run``'s detector (LiDAR or camera): ``fn(state, batch) ->
    {"logits": (B, X, Y, Z, C) float32, "offsets": (B, X', Y', Z', 6) float32}`` (``offsets`` only with the
    regression branch), everything the model returns that ``eval_step`` reduces to a class map. Refuses a
    depth-pretraining run (it predicts no occupancy)."""
    from voxdet_jax.train.state import merge_model
    from voxdet_jax.train.step import _forward

    if run.step_cfg.task != "occupancy":
        raise ValueError(f"run: a {run.step_cfg.task!r} run predicts no occupancy (no logits / offsets)")

    def fn(state, batch):
        out = _forward(merge_model(run.defs, state, train=False), batch)
        return {k: out[k].astype(jnp.float32) for k in ("logits", "offsets") if out.get(k) is not None}

    return jax.jit(fn)


def frame_outputs(
    workdir: str | Path,
    *,
    data_root: str | None = None,
    split: str | None = None,
    which: str = "best",
    progress: bool = True,
    desc: str = "forward",
):
    """The model outputs of every frame of a split, one at a time: ``(cfg, iterator of FrameOutputs)``.

    The split's batches are read (``val_split`` replaced by ``split``, ``data.root`` by ``data_root``) and the
    work directory's ``which`` checkpoint restored before this returns; the iterator then runs the forward
    (:func:`jit_forward`, compiled on the first frame) per frame, under a progress bar over the frames. No ground
    truth is read (:func:`voxdet_jax.train.data.prediction_batches`, as ``predict``: the batches' ``labels`` are
    zeros for a data root, the scenes' labels for the built-in synthetic ones). Frames are named like
    ``predict``'s files (:func:`batch_frame`). Used by ``voxdet-jax instances``; the released code has no counterpart (its test
    hook returns class maps only).
    """
    repl = {k: str(v) for k, v in (("root", data_root), ("val_split", split)) if v is not None}
    cfg = workdir_config(workdir, repl)
    if data_lib.is_depth_pretrain(cfg):
        raise ValueError(f"workdir {str(workdir)!r}: a depth-pretraining run predicts no occupancy")
    batches = data_lib.prediction_batches(cfg)
    run, _, _ = restore_from_workdir(workdir, which, data=repl)
    forward = jit_forward(run)

    def frames():
        for batch in tqdm(batches, desc=desc, total=len(batches), disable=not progress):
            out = jax.device_get(forward(run.state, put_batch(batch, run.mesh)))
            seq, frame = batch_frame(batch)
            offsets = out.get("offsets")
            yield FrameOutputs(seq, frame, np.asarray(out["logits"][0]),
                               None if offsets is None else np.asarray(offsets[0]), batch)  # fmt: skip

    return cfg, frames()
