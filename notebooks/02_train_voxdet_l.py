# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Training a small VoxDet-L on the synthetic benchmark
#
# VoxDet (NeurIPS 2025) treats semantic occupancy as dense object detection: besides the class of each voxel, the
# head regresses for every voxel the distances to the boundary of its instance in the six axis directions (the
# VoxNT targets, notebook 01) and uses them to aggregate features from the instance's extent. This notebook runs
# the README's main job -- the `tiny_synthetic` preset: VoxDet-L with 16 channels on 64 x 64 x 8 label grids (the
# synthetic 256 x 256 x 32 scenes downsampled 4x), lr 8e-3 -- on a shorter schedule, then looks at what it learned.
#
# The main job trains 1500 batch-1 steps on 64 scenes (~9.5 minutes on a quiet 2-core CPU); here it is 400 steps on
# 16 training scenes and 4 held-out ones, so the notebook stays a few minutes. Scores are taken as the main job
# takes them: on the held-out scenes at the dataset's 256 x 256 x 32 grid (the prediction upsampled by voxel
# repetition), official rule.
#
# **Under CI** (`CI=true` in the environment, as the test suite's CI sets it) the notebook runs a 40-step schedule
# (validation every 10 steps) on 6 training and 2 held-out scenes: the test only checks that every cell runs, so
# the curves are short and the printed numbers are those of an almost untrained model, not the 400-step run the
# text describes.

# %%
# %matplotlib inline
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from flax import nnx

from voxdet_jax.configs import apply_overrides, get_experiment
from voxdet_jax.data import render
from voxdet_jax.data.labels import SEMANTIC_KITTI
from voxdet_jax.ops import voxnt
from voxdet_jax.ops.sampling import resize
from voxdet_jax.train import checkpoint as ckpt_lib
from voxdet_jax.train import data as data_lib
from voxdet_jax.train.loop import build_run, train
from voxdet_jax.train.state import merge_model

t_start = time.time()
NAMES = SEMANTIC_KITTI.class_names

# %% [markdown]
# ## Configuration
#
# The main job's preset plus command-line style overrides (`voxdet-jax train --preset tiny_synthetic --set ...`
# accepts the same strings). The work directory is a fresh temporary folder, never the repository.

# %%
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
STEPS = 40 if IN_CI else 400  # CI checks that every cell runs; the text describes the 400-step run
SCENES = (6, 2) if IN_CI else (16, 4)  # (training, held-out)
cfg = apply_overrides(
    get_experiment("tiny_synthetic"),
    [
        f"train.steps={STEPS}",
        f"train.eval_every={STEPS // 4}",
        f"train.log_every={STEPS // 20}",
        f"train.checkpoint_every={STEPS}",
        f"data.num_train_scenes={SCENES[0]}",
        f"data.num_val_scenes={SCENES[1]}",
    ],
)
workdir = Path(tempfile.mkdtemp(prefix="voxdet_nb02_"))
print(workdir)
print(json.dumps({"model": {k: getattr(cfg.model, k) for k in ("num_classes", "sampler")}, "train": {
    k: getattr(cfg.train, k) for k in ("steps", "max_lr", "loss_fidelity")}}, indent=1))  # fmt: skip

# %% [markdown]
# ## Train
#
# `train` generates the scenes (in worker processes), compiles the pure sharded `train_step`, validates at step 0,
# every 100 steps (10 under CI) and at the end, and writes `log.jsonl`, `metrics.json` and orbax checkpoints (the
# terminal's progress line, with steps/s, ETA and the last validation, is off here). This is the slow cell (about 3 minutes
# on a quiet 2-core CPU: ~15 s of scene generation, ~50 s of compilation, ~0.3 s per step).

# %%
t = time.time()
report = train(cfg, workdir, progress=False, render=False)  # we render below
print(f"trained in {time.time() - t:.0f} s")

# %% [markdown]
# ## Curves from `log.jsonl`
#
# One JSON object per line: `kind="train"` rows carry the loss terms, `kind="val"` rows the validation scores.

# %%
log = [json.loads(line) for line in (workdir / "log.jsonl").read_text().splitlines()]
tr = [r for r in log if r["kind"] == "train"]
va = [r for r in log if r["kind"] == "val"]
loss_keys = [k for k in tr[0] if k.startswith("loss")]
fig, axes = plt.subplots(1, 3, figsize=(16, 4))
for k in loss_keys:
    axes[0].plot([r["step"] for r in tr], [r[k] for r in tr], label=k)
axes[0].set_yscale("log")
axes[0].set_title("training losses")
axes[0].legend(fontsize=7)
steps = [r["step"] for r in va]
axes[1].plot(steps, [100 * r["completion_iou"] for r in va], "o-", label="completion IoU")
axes[1].plot(steps, [100 * r["miou"] for r in va], "o-", label="mIoU")
base = report["baseline_lidar_majority"]
axes[1].axhline(100 * base["completion_iou"], ls="--", color="C0", lw=0.8, label="baseline IoU")
axes[1].axhline(100 * base["miou"], ls="--", color="C1", lw=0.8, label="baseline mIoU")
axes[1].set_title("validation (%)")
axes[1].legend(fontsize=7)
for name in ("road", "sidewalk", "terrain", "building", "car", "vegetation"):
    axes[2].plot(steps, [100 * r[f"iou_{name}"] for r in va], "o-", label=name)
axes[2].set_title("validation IoU per class (%)")
axes[2].legend(fontsize=7)
for ax in axes:
    ax.set_xlabel("step")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## Final metrics against the trivial baseline
#
# The baseline (computed by `train` on the same validation scenes) labels every voxel that contains a LiDAR point
# with the most frequent class of the training labels and everything else empty: what a model gets for knowing
# nothing beyond the input.

# %%
metrics = json.loads((workdir / "metrics.json").read_text())
print(f"{'':<28}{'completion IoU':>15}{'mIoU':>8}")
for key, title in (("start", "start (random init)"), ("baseline_lidar_majority", "trivial baseline"), ("end", "end")):
    print(f"{title:<28}{100 * metrics[key]['completion_iou']:>15.2f}{100 * metrics[key]['miou']:>8.2f}")
end = metrics["end"]
print("per-class IoU at the end (%):")
print({n: round(100 * end[f"iou_{n}"], 1) for n in NAMES[1:] if end[f"iou_{n}"] > 0})

# %% [markdown]
# ## Restore the trained model and run it on one validation scene
#
# `build_run` builds the model definitions, optimiser and jitted steps from the config; the checkpoint is restored
# into that structure and `merge_model` turns the pure state back into an NNX module (eval mode: BatchNorm running
# statistics, no drop path). `nnx.jit` compiles its forward pass once (calling the module directly also works, but
# runs it op by op, which takes longer than compiling it).

# %%
run = build_run(cfg)
ckpt = ckpt_lib.Checkpointer(workdir, read_only=True)
state, _, meta = ckpt.restore(ckpt_lib.abstract_like(run.state), which="latest")
ckpt.close()
model = merge_model(run.defs, state, train=False)
batch = data_lib.val_batches(cfg)[0]  # the scenes are cached in this process: no regeneration
forward = nnx.jit(lambda m, points, grid_ind, mask: m(points, grid_ind, mask))  # one compilation, not op by op
out = forward(model, jnp.asarray(batch["points"]), jnp.asarray(batch["grid_ind"]), jnp.asarray(batch["point_mask"]))
labels = np.asarray(batch["labels"][0])
pred = np.asarray(jnp.argmax(out["logits"][0], -1)).astype(np.uint8)
print("step", meta["step"], {k: v.shape for k, v in out.items()})

# %%
fig, axes = plt.subplots(1, 3, figsize=(15, 5))
for ax, img, title in (
    (axes[0], render.render_bev(labels), "ground truth (BEV)"),
    (axes[1], render.render_bev(pred), "prediction (BEV)"),
    (axes[2], render.render_error_bev(labels, pred), "errors"),
):
    ax.imshow(img, interpolation="nearest")
    ax.set_title(title)
    ax.axis("off")
plt.tight_layout()
plt.show()
print("error colours:", render.ERROR_COLORS)

# %% [markdown]
# ## The learned offset field
#
# `outputs["offsets"]` is `(B, x, y, z, 6)` on the head's grid (half the label grid), in the official units: a
# fraction of the full label axis (`R / X` for x+ and x-, ...). The VoxNT targets are
# `official_offsets(run_lengths(labels))`, downsampled (nearest) to the same grid, as the released loss does. Below:
# the x+ and x- channels in voxels of the label grid, at the top-most occupied voxel of each column (a bird's-eye
# view; empty columns grey).

# %%
offsets = np.asarray(out["offsets"][0])  # (x, y, z, 6) on the head's grid
target = voxnt.official_offsets(voxnt.run_lengths(batch["labels"]))
target = np.asarray(resize(target, size=offsets.shape[:3], mode="nearest")[0])
lab_ds = np.asarray(resize(jnp.asarray(batch["labels"])[..., None], size=offsets.shape[:3], mode="nearest")[0, ..., 0])
occ = (lab_ds > 0) & (lab_ds != voxnt.IGNORE)
ztop = (occ.shape[-1] - 1 - np.argmax(occ[..., ::-1], axis=-1))[..., None, None]  # top-most occupied voxel
column = occ.any(-1)
scale = np.repeat(np.asarray(labels.shape, np.float32), 2)  # fraction of the axis -> voxels of the label grid


def top_view(field, c):
    return np.where(column, np.take_along_axis(field, ztop, axis=2)[:, :, 0, c] * scale[c], np.nan)


fig, axes = plt.subplots(2, 3, figsize=(14, 8.5))
for row, c in enumerate((0, 1)):
    t_c, p_c = top_view(target, c), top_view(offsets, c)
    vmax = np.nanmax(t_c)
    for ax, img, title in ((axes[row, 0], t_c, "VoxNT target"), (axes[row, 1], p_c, "predicted")):
        im = ax.imshow(img[::-1, ::-1], vmin=0, vmax=vmax, cmap="viridis")  # forward up, left on the left
        ax.set_title(f"{voxnt.CHANNELS[c]} {title} (voxels)")
        ax.axis("off")
        fig.colorbar(im, ax=ax, fraction=0.046)
    ax = axes[row, 2]
    ax.scatter(t_c.ravel(), p_c.ravel(), s=6, alpha=0.5)
    ax.plot([0, vmax], [0, vmax], "k--", lw=0.8)
    ax.set_xlabel("target")
    ax.set_ylabel("predicted")
    ax.set_title(f"{voxnt.CHANNELS[c]}: predicted vs target, top voxel of each column")
plt.tight_layout()
plt.show()
print(f"on all {int(occ.sum())} occupied voxels of the head's grid, in voxels of the label grid:")
for c, name in enumerate(voxnt.CHANNELS[:4]):  # z has only 2 levels on this grid
    t_c, p_c = target[..., c][occ] * scale[c], offsets[..., c][occ] * scale[c]
    print(
        f"{name}: mean target {t_c.mean():6.2f}  mean |pred - target| {np.abs(p_c - t_c).mean():6.2f}  "
        f"(a constant at the mean: {np.abs(t_c.mean() - t_c).mean():6.2f})  correlation {np.corrcoef(t_c, p_c)[0, 1]:+.2f}"
    )

# %% [markdown]
# ## What this short run does and does not learn
#
# The numbers quoted here are from the 400-step run on a quiet 2-core CPU (2026-12-18; 3 min 39 s for the whole
# notebook); the seed is fixed, so a rerun gives them again up to the machine's thread timing.
#
# * **Geometry: yes.** Completion IoU ends at 31.5, against 11.5 for the trivial baseline and 7.2 at the random
#   start, at the dataset's 256 x 256 x 32 grid. That is close to what any model on 64 x 64 x 8 labels can score
#   there (33.4 for the held-out scenes' own labels downsampled and upsampled back,
#   `experiments/results/main_job_recipe.md`): an occupied 0.8 m block fills 64 voxels where the surface has a few.
# * **Semantics: the ground and the large surfaces.** mIoU 2.3 (baseline 0.4): road 17, sidewalk 11, building 8,
#   terrain 7, the other classes 0. The main job itself (1500 steps on 64 scenes, the README's Quickstart) ends at
#   mIoU 8.1 with cars at 14 IoU; the paper's results are for 25k steps of batch 4 on SemanticKITTI with 128
#   channels.
# * **Offsets: not yet.** Compare the printed errors with "a constant at the mean": at this length the regressed
#   x / y distances are no better than a constant, and their correlation with the VoxNT targets is near zero. The
#   regression loss is a small term next to the classification losses and needs far longer training (the
#   instance study, `experiments/results/instances.md`, trains 1500 steps on 0.4 m labels for that). Whether the
#   instance-level regression helps the semantics (the paper's claim) cannot be read from a run this short;
#   `experiments/` holds the ablations for that.

# %%
shutil.rmtree(workdir)  # the run was only for this notebook; comment out to keep it for `voxdet-jax evaluate`
print(f"notebook ran in {time.time() - t_start:.0f} s")
