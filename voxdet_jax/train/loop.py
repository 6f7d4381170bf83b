"""The training loop: progress bar, periodic validation, TensorBoard + JSON-lines logs, checkpoints, report.

:func:`train` is what ``voxdet-jax train`` runs; :func:`evaluate` what ``voxdet-jax evaluate`` runs. Both build
the model from an :class:`~voxdet_jax.configs.ExperimentConfig`, place the state on a ``(data, spatial)``
mesh and call the jitted pure steps of :mod:`voxdet_jax.train.step`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Iterable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from voxdet_jax import losses, metrics
from voxdet_jax.configs import ExperimentConfig
from voxdet_jax.data import labels as label_tables
from voxdet_jax.io_utils import atomic_write_text
from voxdet_jax.models import build_model
from voxdet_jax.train import checkpoint as ckpt_lib
from voxdet_jax.train import data as data_lib
from voxdet_jax.train.optim import make_optimizer
from voxdet_jax.train.state import TrainState, create_train_state
from voxdet_jax.train.step import StepConfig, jit_eval_step, jit_train_step, make_mesh, put_batch, state_shardings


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


def build_run(cfg: ExperimentConfig, devices=None) -> Run:
    """Build model, optimiser and jitted steps for ``cfg``; the state is placed (replicated) on the mesh.

    ``devices`` restricts the mesh (default: all devices, ``train.mesh_data`` x ``train.mesh_spatial``). The
    jitted steps are pure functions of (state, batch), so they are shared by every run of the same config and
    mesh in this process (a resumed run or a second evaluation does not compile again); the state is fresh.
    """
    mesh = make_mesh(cfg.train.mesh_data, cfg.train.mesh_spatial, devices=devices)
    model = build_model(cfg.model, seed=cfg.train.seed)
    key = (cfg.to_json(), tuple(d.id for d in mesh.devices.flat), mesh.devices.shape)
    if key not in _STEP_CACHE:
        tx = make_optimizer(
            max_lr=cfg.train.max_lr,
            total_steps=cfg.train.total_steps,
            b1=cfg.train.b1,
            b2=cfg.train.b2,
            weight_decay=cfg.train.weight_decay,
            clip_norm=cfg.train.clip_norm,
            pct_start=cfg.train.pct_start,
        )
        defs, state = create_train_state(model, tx)
        state = jax.device_put(state, state_shardings(state, mesh))
        labelset = label_tables.get_labelset(data_lib.labelset_name(cfg))
        step_cfg = StepConfig(
            num_classes=cfg.model.num_classes,
            class_weights=tuple(float(w) for w in label_tables.class_weights(labelset)),
            loss_weights=losses.LossWeights.preset(cfg.train.loss_weights),
            loss_fidelity=cfg.train.loss_fidelity,
            gt_refine=cfg.train.gt_refine,
        )
        _STEP_CACHE[key] = (
            defs,
            tx,
            step_cfg,
            jit_train_step(defs, tx, step_cfg, mesh, state),
            jit_eval_step(defs, step_cfg, mesh, state),
        )
        if len(_STEP_CACHE) > 8:
            _STEP_CACHE.pop(next(iter(_STEP_CACHE)))
    else:
        defs, tx, step_cfg, _, _ = _STEP_CACHE[key]
        _, state = create_train_state(model, tx)
        state = jax.device_put(state, state_shardings(state, mesh))
    defs, tx, step_cfg, train_fn, eval_fn = _STEP_CACHE[key]
    return Run(
        cfg=cfg, mesh=mesh, defs=defs, tx=tx, step_cfg=step_cfg, state=state, train_step=train_fn, eval_step=eval_fn
    )


_STEP_CACHE: dict = {}


def run_evaluation(run: Run, batches: Iterable[dict], *, progress: bool = False, keep_predictions: int = 1):
    """Confusion matrix over ``batches`` and the first ``keep_predictions`` (labels, prediction) pairs."""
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


def lidar_majority_baseline(batches: Iterable[dict], train_counts: np.ndarray, cfg: ExperimentConfig) -> np.ndarray:
    """Confusion matrix of a trivial baseline on ``batches``.

    Every label voxel that contains a LiDAR point is labelled with the most frequent non-empty class of the
    training labels; every other voxel is empty. A model that learned nothing about geometry or semantics
    cannot beat this by much.
    """
    c = cfg.model.num_classes
    majority = int(np.argmax(train_counts[1:]) + 1)
    cm = np.zeros((c, c), np.int64)
    for batch in batches:
        labels = np.asarray(batch["labels"])
        occupied = data_lib.points_occupancy(batch, labels.shape[1:], cfg)
        pred = np.where(occupied, majority, 0).astype(np.uint8)
        cm = metrics.update(cm, pred, labels, num_classes=c)
    return cm


class _Logger:
    """JSON lines (``log.jsonl``) plus TensorBoard scalars (``tb/``), written by process 0 only."""

    def __init__(self, workdir: Path, enabled: bool):
        self.enabled = enabled
        self.path = workdir / "log.jsonl"
        self.tb = None
        if enabled:
            try:
                from tensorboardX import SummaryWriter

                self.tb = SummaryWriter(str(workdir / "tb"))
            except Exception as err:  # TensorBoard is optional at runtime
                print(f"tensorboardX unavailable ({err}); logging JSON lines only")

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


def _scores(cm: np.ndarray, class_names) -> dict:
    return metrics.summarize(cm, "official", class_names)


def _print_scores(title: str, s: dict) -> None:
    print(f"{title}: completion IoU {100 * s['completion_iou']:.2f}  mIoU {100 * s['miou']:.2f}")


def train(
    cfg: ExperimentConfig,
    workdir: str | Path,
    *,
    resume: bool = True,
    progress: bool = True,
    render: bool = True,
    stop_at: int | None = None,
) -> dict:
    """Train ``cfg`` in ``workdir`` (resuming from its latest checkpoint), validate, report.

    Writes ``workdir/{config.json, log.jsonl, tb/, checkpoints/, metrics.json, predictions.png}`` and returns
    the metrics report (also printed): completion IoU / mIoU at the start, the end, the best checkpoint, and the
    trivial LiDAR-majority baseline computed on the same validation scenes. ``stop_at`` stops after that many
    steps (with a checkpoint), as a preemption would; a later call resumes exactly.

    The built-in synthetic scenes are generated in spawned worker processes: call ``train`` from a script under
    ``if __name__ == "__main__":`` (notebooks and the CLI need nothing).
    """
    workdir = Path(workdir)
    is_main = jax.process_index() == 0
    cfg_json = cfg.to_json()
    if (workdir / "config.json").exists():
        old = ckpt_lib.read_config(workdir)
        if old.get("model") != json.loads(cfg_json)["model"]:
            raise ValueError(
                f"{str(workdir)!r} holds a run of an incompatible model config (preset {old.get('name')!r}); "
                "use another --workdir"
            )
    # Data first: a bad --data fails here, before anything is written.
    train_data = data_lib.train_iterator(cfg)
    val_batches = data_lib.val_batches(cfg)
    run = build_run(cfg)
    class_names = label_tables.get_labelset(data_lib.labelset_name(cfg)).class_names
    workdir.mkdir(parents=True, exist_ok=True)
    if is_main:
        ckpt_lib.write_config(workdir, cfg_json)
    ckpt = ckpt_lib.Checkpointer(workdir, keep=cfg.train.keep_checkpoints)
    start_step = 0
    if resume and ckpt.latest_step() is not None:
        abstract = ckpt_lib.abstract_like(run.state)
        run.state, data_state, meta = ckpt.restore(abstract)
        train_data.restore(data_state)
        start_step = int(meta["step"])
        print(f"resumed from step {start_step} in {workdir}")

    logger = _Logger(workdir, is_main)
    report: dict = {"config": cfg.name, "steps": cfg.train.steps}

    if start_step == 0:
        cm0, _ = run_evaluation(run, val_batches)
        s0 = _scores(cm0, class_names)
        _print_scores("start (step 0)", s0)
        logger.log(0, "val", s0)
        report["start"] = s0
        counts = data_lib.train_class_counts(cfg)
        base = _scores(lidar_majority_baseline(val_batches, counts, cfg), class_names)
        _print_scores("trivial baseline (LiDAR-seen voxels -> most frequent class)", base)
        report["baseline_lidar_majority"] = base

    bar = tqdm(total=cfg.train.steps, initial=start_step, desc="train", disable=not (progress and is_main))
    t0, n0 = time.time(), start_step
    step = start_step
    last_scores = None
    end_step = cfg.train.steps if stop_at is None else min(stop_at, cfg.train.steps)
    for step in range(start_step, end_step):
        batch = put_batch(next(train_data), run.mesh)
        run.state, m = run.train_step(run.state, batch)
        done = step + 1
        if done % cfg.train.log_every == 0 or done == cfg.train.steps:
            m = {k: float(v) for k, v in jax.device_get(m).items()}
            if not math.isfinite(m["loss"]):
                raise FloatingPointError(f"loss became {m['loss']} at step {done}")
            m["lr"] = float(run_lr(run, done - 1))
            rate = (done - n0) / max(time.time() - t0, 1e-9)
            m["steps_per_s"] = rate
            logger.log(done, "train", m)
            bar.set_postfix(loss=f"{m['loss']:.3f}", sps=f"{rate:.2f}")
        bar.update(1)
        if done % cfg.train.eval_every == 0 or done == cfg.train.steps:
            cm, _ = run_evaluation(run, val_batches)
            last_scores = _scores(cm, class_names)
            logger.log(done, "val", last_scores)
            bar.write(
                f"step {done}: val completion IoU {100 * last_scores['completion_iou']:.2f} "
                f"mIoU {100 * last_scores['miou']:.2f}"
            )
        if done % cfg.train.checkpoint_every == 0 or done == cfg.train.steps or done == end_step:
            val_metrics = (
                {"miou": last_scores["miou"]}
                if last_scores is not None and (done % cfg.train.eval_every == 0 or done == cfg.train.steps)
                else None
            )
            ckpt.save(
                done,
                run.state,
                train_data.state(),
                {"step": done, "config": cfg.name, "metrics": val_metrics or {}},
                val_metrics,
            )
    bar.close()
    if end_step < cfg.train.steps:
        print(f"stopped at step {end_step} (checkpoint saved); run again to resume")
        logger.close()
        ckpt.close()
        report["stopped_at"] = end_step
        return report

    cm, kept = run_evaluation(run, val_batches, keep_predictions=1)
    final = _scores(cm, class_names)
    _print_scores(f"end (step {cfg.train.steps})", final)
    report["end"] = final
    report["best_step"] = ckpt.best_step()
    report["latest_step"] = ckpt.latest_step()
    if is_main:
        atomic_write_text(workdir / "metrics.json", json.dumps(report, indent=2, sort_keys=True))
        if render and kept:
            try:
                from voxdet_jax.data import render as render_lib

                gt, pred = kept[0]
                render_lib.save_comparison(workdir / "predictions.png", gt, pred, title=f"{cfg.name} step {step + 1}")
            except ImportError as err:
                print(f"rendering skipped: {err}")
    logger.close()
    ckpt.close()
    return report


def run_lr(run: Run, step: int) -> float:
    """The learning rate the schedule gives at 0-based update ``step``."""
    from voxdet_jax.train.optim import one_cycle_lr

    sched = one_cycle_lr(run.cfg.train.max_lr, run.cfg.train.total_steps, pct_start=run.cfg.train.pct_start)
    return float(sched(jnp.asarray(step)))


def evaluate(workdir: str | Path, *, data_root: str | None = None, which: str = "best", progress: bool = True) -> dict:
    """Evaluate a work directory's checkpoint (``best`` or ``latest``) on the validation split."""
    workdir = Path(workdir)
    cfg = ExperimentConfig.from_dict(ckpt_lib.read_config(workdir))
    if data_root is not None:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=str(data_root)))
    run = build_run(cfg)
    ckpt = ckpt_lib.Checkpointer(workdir, keep=cfg.train.keep_checkpoints, read_only=True)
    if which == "best" and ckpt.best_step() is None:
        which = "latest"
    run.state, _, meta = ckpt.restore(ckpt_lib.abstract_like(run.state), which=which)
    class_names = label_tables.get_labelset(data_lib.labelset_name(cfg)).class_names
    cm, _ = run_evaluation(run, data_lib.val_batches(cfg), progress=progress)
    scores = _scores(cm, class_names)
    scores["step"] = int(meta["step"])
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
    ``08``, frames ``000000, 000005, ...``). With ``submission`` a CodaLab zip ``OUT/submission.zip`` is built
    (checked against the dataset's ``voxels/*.bin`` when a real data root is given).
    """
    from voxdet_jax.data import submission as sub

    workdir, out = Path(workdir), Path(out)
    cfg = ExperimentConfig.from_dict(ckpt_lib.read_config(workdir))
    repl = {}
    if data_root is not None:
        repl["root"] = str(data_root)
    if split is not None:
        repl["val_split"] = split
    if repl:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **repl))
    run = build_run(cfg)
    ckpt = ckpt_lib.Checkpointer(workdir, keep=cfg.train.keep_checkpoints, read_only=True)
    if which == "best" and ckpt.best_step() is None:
        which = "latest"
    run.state, _, _ = ckpt.restore(ckpt_lib.abstract_like(run.state), which=which)
    pipe = data_lib.prediction_batches(cfg)
    f = cfg.data.label_downsample
    sequences = set()
    for batch in tqdm(pipe, desc="predict", disable=not progress):
        _, pred = run.eval_step(run.state, put_batch(batch, run.mesh))
        pred = np.asarray(jax.device_get(pred))[0]
        if f > 1:
            pred = pred.repeat(f, 0).repeat(f, 1).repeat(f, 2)
        seq = int(batch["sequence"][0])
        frame = int(batch["frame_id"][0])
        seq_name, frame_no = ("08", 5 * frame) if seq < 0 else (f"{seq:02d}", frame)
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
