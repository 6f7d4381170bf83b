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
# # Camera VoxDet: from one image to voxels
#
# The camera model (`VoxDetCamera`, the released VoxDet-C built on CGFormer's lifting, spec `official_voxdet.md`
# §2) sees one left colour image, its stereo depth map (MobileStereoNet in the released setup) and the calibration.
# It lifts the image into a voxel volume in four steps, each of which this notebook draws for one held-out scene of
# the synthetic camera benchmark:
#
# 1. the **depth net** predicts, for every pixel of the 1/8 feature map, a distribution over 112 depth bins
#    (2-58 m, 0.5 m) next to a context feature;
# 2. the **LSS view transformer** (lift-splat-shoot) spreads each context feature along its pixel's ray,
#    weighted by that distribution, and sums what falls into each voxel: the *LSS volume*;
# 3. the **voxel proposal** marks the voxels that the *stereo* depth map hits (unprojected pixels);
# 4. the **VoxFormer head** refines the proposed voxels with 3 layers of depth-aware deformable cross-attention
#    (DFA3D) into the image: each voxel query is projected into the image (its *reference point*) and samples
#    the feature map at 8 points per head around it; the other voxels keep an MLP of their LSS feature.
#
# The 3-D half that follows (ResNet3D + SD-FPN + VoxDet head with its VoxNT offsets) is VoxDet-L's (notebook 02).
#
# The model is the `tiny_camera_synthetic` preset (the camera model at the widths of the official e2e fixture:
# 96x320 input images, 16 channels, 32x32x8 labels of 0.8 m), trained here briefly in a temporary folder: 150
# steps on 16 scenes (the preset: 500 on 32). **Under CI** (`CI=true`, as the test suite sets it) the notebook
# trains the `tiny_camera_smoke` preset instead (the camera model at its smallest: 64x96 images, 8 channels,
# 16x16x8 labels; its train step compiles in a fraction of the time) 30 steps on 4 scenes, to check that every
# cell runs. Both are far too short to learn semantics, so read the pictures as "what each stage
# computes", not as what a trained model predicts.

# %%
# %matplotlib inline
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from flax import nnx

from voxdet_jax.configs import apply_overrides, get_experiment
from voxdet_jax.data import render, scene_bank
from voxdet_jax.data.camera import IMAGENET_MEAN, IMAGENET_STD
from voxdet_jax.data.labels import SEMANTIC_KITTI
from voxdet_jax.models.voxdet_camera import CAMERA_PARAM_NAMES
from voxdet_jax.ops.voxformer import point_sampling
from voxdet_jax.train import checkpoint as ckpt_lib
from voxdet_jax.train import data as data_lib
from voxdet_jax.train.loop import baseline_name, build_run, train
from voxdet_jax.train.state import merge_model

t_start = time.time()
NAMES = SEMANTIC_KITTI.class_names
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
STEPS, N_TRAIN, N_VAL = (30, 4, 2) if IN_CI else (150, 16, 4)
cfg = apply_overrides(
    get_experiment("tiny_camera_smoke" if IN_CI else "tiny_camera_synthetic"),
    [
        f"train.steps={STEPS}",
        f"train.eval_every={STEPS}",
        f"train.log_every={max(1, STEPS // 10)}",
        f"train.checkpoint_every={STEPS}",
        f"data.num_train_scenes={N_TRAIN}",
        f"data.num_val_scenes={N_VAL}",
    ],
)
m = cfg.model
print(f"{cfg.name}: {STEPS} steps of batch {cfg.data.batch_size} on {N_TRAIN} scenes, {N_VAL} held out")
print(
    f"input {m.input_size}, feature map {m.feature_map_shape}, {m.depth_bins} depth bins {m.dbound}, "
    f"labels {m.label_shape} over {m.point_cloud_range} m, VoxFormer grid {m.feature_shape}"
)

# %% [markdown]
# ## 1. One synthetic camera scene
#
# The synthetic street scenes (notebook 01) gain KITTI's left colour camera: every pixel of a 1241x376 image is
# ray-cast through the voxel scene (`voxdet_jax.data.synthetic_camera`), shaded from a per-class albedo with
# per-instance colours, texture noise and a per-scene sun and exposure, so classes are distinguishable but not by
# colour alone. The stereo-like depth is the true depth perturbed in *disparity* (so its error grows with the
# square of the distance, as a stereo matcher's does), with flying pixels at depth edges and holes in the sky and
# in random blobs. `scene_bank.synthetic_scenes` generates the held-out scenes once per process; the training
# below reuses them.
#
# The pipeline then applies the released input transform (spec §2.1: resize to the input width, PIL bicubic,
# crop the bottom rows, ImageNet normalisation) to get the 96x320 network input.

# %%
grid = data_lib.file_grid(cfg)  # the synthetic scenes' 0.2 m grid, 4x the model's label grid
val_seed = cfg.data.seed + data_lib.VAL_SEED_OFFSET
scenes = scene_bank.synthetic_scenes(val_seed, N_VAL, grid, desc="val", generator=scene_bank.generate_camera)
scene = scenes[0]
print({k: (v.shape, v.dtype.name) for k, v in scene.items()})

fig, axes = plt.subplots(2, 2, figsize=(15, 6.5), gridspec_kw={"width_ratios": [3.3, 1]})
axes[0, 0].imshow(scene["image"])
axes[0, 0].set_title(f"rendered image {scene['image'].shape[1]}x{scene['image'].shape[0]}")
depth_raw = np.where(scene["stereo_depth_raw"] > 0, scene["stereo_depth_raw"], np.nan)
im = axes[1, 0].imshow(depth_raw, cmap="turbo", vmin=0, vmax=40)
axes[1, 0].set_title("stereo-like depth (m; white = hole)")
fig.colorbar(im, ax=axes[1, 0], fraction=0.02)
axes[0, 1].imshow(render.render_bev(scene["labels"]), interpolation="nearest")
axes[0, 1].set_title(f"true labels, BEV {scene['labels'].shape}")
labels_model = data_lib.val_batches(cfg)[0]["labels"][0]
axes[1, 1].imshow(render.render_bev(labels_model), interpolation="nearest")
axes[1, 1].set_title(f"at the model's grid {labels_model.shape}")
for ax in axes.ravel():
    ax.axis("off")
plt.tight_layout()
plt.show()
present = np.unique(scene["labels"][(scene["labels"] > 0) & (scene["labels"] != 255)])
print("classes in the scene:", [NAMES[c] for c in present])
print("BEV: forward up, left on the left, the camera at the bottom centre; white = empty")

# %% [markdown]
# ## 2. A short training run
#
# `train` is the same loop as for VoxDet-L: the pure sharded train step (losses of spec §5 with the camera loss
# weights, gradient clipping at 20 as the released camera configs set it, colour jitter on the training images),
# orbax checkpoints, `log.jsonl` and `metrics.json`. It validates at step 0 and at the end, and scores a trivial
# baseline on the same held-out scenes: every voxel the stereo depth hits gets the most frequent class of the
# training labels, everything else is empty. This is the slow cell: the train step's compilation alone takes 1-2
# minutes on this 2-core CPU, then each batch-2 step 1-2 s.

# %%
workdir = Path(tempfile.mkdtemp(prefix="voxdet_nb04_"))
t = time.time()
report = train(cfg, workdir, progress=False, render=False)
t_train = time.time() - t
print(f"trained in {t_train:.0f} s (work directory {workdir})")

# %%
log = [json.loads(line) for line in (workdir / "log.jsonl").read_text().splitlines()]
tr = [r for r in log if r["kind"] == "train"]
metrics = json.loads((workdir / "metrics.json").read_text())
BASE = baseline_name(cfg)
fig, ax = plt.subplots(figsize=(7, 3.5))
for k in [k for k in tr[0] if k.startswith("loss")]:
    ax.plot([r["step"] for r in tr], [r[k] for r in tr], label=k)
ax.set_yscale("log")
ax.set_xlabel("step")
ax.set_title("training losses")
ax.legend(fontsize=7, ncol=2)
plt.tight_layout()
plt.show()
print(f"{'held-out scenes (%)':<28}{'completion IoU':>15}{'precision':>10}{'recall':>8}{'mIoU':>7}")
for key, title in (("start", "start (random init)"), (BASE, "trivial baseline (stereo)"), ("end", f"step {STEPS}")):
    s = metrics[key]
    print(
        f"{title:<28}{100 * s['completion_iou']:>15.2f}{100 * s['completion_precision']:>10.1f}"
        f"{100 * s['completion_recall']:>8.1f}{100 * s['miou']:>7.2f}"
    )
print(
    "per-class IoU at the end (%):",
    {n: round(100 * metrics["end"][f"iou_{n}"], 1) for n in NAMES[1:] if metrics["end"][f"iou_{n}"] >= 5e-4}
    or "none above 0.05",
)

# %% [markdown]
# ## 3. Inside the forward pass, on a held-out image
#
# The checkpoint is restored into the structure `build_run` gives and `merge_model` turns it into an NNX module
# in eval mode. One jitted function runs the model with `intermediates=True` (the depth net's distribution, the
# LSS volume, the proposal and the VoxFormer output come back in `out["mid"]`) and, from the same tensors, the
# VoxFormer geometry the head computes internally:
#
# * `point_sampling` (the pure op the head calls) projects the centre of every voxel of the VoxFormer grid into
#   the image: the queries' reference points `(u, v, d)` normalised to `[0, 1]`, and the visibility mask;
# * the first encoder layer's `sampling` (the module method its forward calls) turns each query (`mlp_lss` of the
#   LSS feature, the first layer's input) into its 8 heads x 8 sampling locations around the reference point.
#
# Nothing of the module is changed: these are the same calls on the same inputs.

# %%
run = build_run(cfg)
ckpt = ckpt_lib.Checkpointer(workdir, read_only=True)
state, _, meta = ckpt.restore(ckpt_lib.abstract_like(run.state), which="latest")
ckpt.close()
model = merge_model(run.defs, state, train=False)
batch = data_lib.val_batches(cfg)[0]  # the scenes are cached in this process: no regeneration
cams = tuple(jnp.asarray(batch[k]) for k in CAMERA_PARAM_NAMES)


@nnx.jit
def forward(model, img, cams, stereo_depth, key):
    out = model(img, cams, stereo_depth, intermediates=True, key=key)
    mid, head = out["mid"], model.VoxFormer_head
    lss = mid["img_view_transformer:out"]  # (B, X, Y, Z, C)
    queries = head.mlp_lss(lss.reshape(lss.shape[0], -1, lss.shape[-1]))  # the first encoder layer's input
    ref, visible = point_sampling(
        head.ref_3d[...],
        *cams,
        pc_range=head.pc_range,
        input_size=head.input_size,
        d_bound=head.d_bound,
        fidelity=head.fidelity,
    )
    fh, fw = mid["depth_net:context"].shape[2:4]
    attn = head.cross_transformer.encoder.layers[0].attentions[0].deformable_attention
    loc, weights = attn.sampling(queries, ref[:, 0, :, None], ((fh, fw),), mid["depth_net:depth"].shape[-1])  # 1 anchor
    is_query = head.query_mask(mid["proposal_layer:out"])
    return out, {
        "ref": ref[:, 0],
        "visible": visible[:, 0],
        "loc": loc[:, :, :, 0],
        "weights": weights[:, :, :, 0],
        "is_query": is_query,
    }


t = time.time()
out, geo = forward(model, jnp.asarray(batch["img"]), cams, jnp.asarray(batch["stereo_depth"]), jax.random.key(0))
jax.block_until_ready(out)
t_forward = time.time() - t
print(f"forward compiled and run in {t_forward:.0f} s (checkpoint step {meta['step']})")
print(
    {
        k: tuple(v.shape)
        for k, v in out["mid"].items()
        if k.split(":")[0] in ("depth_net", "img_view_transformer", "proposal_layer", "VoxFormer_head")
    }
)
mid = {k: np.asarray(v) for k, v in out["mid"].items()}
geo = {k: np.asarray(v[0]) for k, v in geo.items()}
img_show = np.clip(batch["img"][0] * np.asarray(IMAGENET_STD) + np.asarray(IMAGENET_MEAN), 0, 1)  # un-normalised

# %% [markdown]
# ### The depth distribution
#
# `depth_net:depth` is a softmax over the 112 bins at each pixel of the 12x40 feature map. Left: the depth of its
# most probable bin; middle: the stereo depth the network also reads (CGFormer's depth net takes the stereo map as
# a geometric prior), averaged over each 8x8 feature cell; right: the whole distribution along the rays of three
# feature cells (marked on the maps, chosen where the stereo depth is near 6, 12 and 20 m), with the stereo depth
# of that cell as a dashed line.

# %%
H, W = m.input_size
fh, fw = m.feature_map_shape
lo, hi, step = m.dbound
bins = lo + step * np.arange(m.depth_bins)
prob = mid["depth_net:depth"][0]  # (fH, fW, D)
argmax_depth = bins[prob.argmax(-1)]
sd = batch["stereo_depth"][0].reshape(fh, H // fh, fw, W // fw)
valid = (sd > 0).sum((1, 3))
stereo_cell = np.where(valid > 0, sd.sum((1, 3)) / np.maximum(valid, 1), np.nan)
pix = []  # three feature cells whose stereo depth is near 6, 12 and 20 m: (row, col) on the feature map
for target in (6.0, 12.0, 20.0):
    gap = np.abs(np.nan_to_num(stereo_cell, nan=1e9) - target)
    for r, c in pix:
        gap[r, c] = np.inf
    pix.append(np.unravel_index(np.argmin(gap), gap.shape))

fig = plt.figure(figsize=(16, 7.5))
gs = fig.add_gridspec(3, 2, width_ratios=[1.3, 1])
ax0 = fig.add_subplot(gs[0, 0])
ax0.imshow(img_show)
ax0.set_title("network input (un-normalised)")
ax0.axis("off")
for i, (mapping, title) in enumerate(
    ((argmax_depth, "argmax of the predicted depth (m)"), (stereo_cell, "stereo depth, feature-cell mean (m)"))
):
    ax = fig.add_subplot(gs[i + 1, 0])
    im = ax.imshow(mapping, cmap="turbo", vmin=lo, vmax=30, interpolation="nearest")
    ax.set_title(title)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(im, ax=ax, fraction=0.03)
    for j, (r, c) in enumerate(pix):
        ax.plot(c, r, "o", mfc="none", mec="w", ms=9, mew=2)
        ax.text(c + 0.8, r - 0.8, "abc"[j], color="w", fontsize=11, weight="bold")
ax = fig.add_subplot(gs[:, 1])
for j, (r, c) in enumerate(pix):
    ax.plot(bins, prob[r, c], color=f"C{j}", label=f"cell {'abc'[j]} (row {r}, column {c})")
    if np.isfinite(stereo_cell[r, c]):
        ax.axvline(stereo_cell[r, c], color=f"C{j}", ls="--", lw=0.8)
ax.set_xlabel("depth (m)")
ax.set_ylabel("probability")
ax.set_xlim(lo, 40)
ax.set_title("depth distribution along three rays (dashed: stereo)")
ax.legend(fontsize=8)
plt.tight_layout()
plt.show()
ok = np.isfinite(stereo_cell)
print(
    f"|argmax depth - stereo| over the feature cells with stereo depth: median "
    f"{np.median(np.abs(argmax_depth - stereo_cell)[ok]):.2f} m; peak probability median "
    f"{np.median(prob.max(-1)):.2f} (uniform: {1 / m.depth_bins:.3f})"
)

# %% [markdown]
# ### The LSS volume and the voxel proposals
#
# Both live on the VoxFormer grid, half the label grid (16x16x4 voxels of 1.6 m here). Left: the LSS volume's
# feature norm, maximum over height, in the BEV orientation of the label pictures (camera at the bottom centre):
# the features land in the camera's frustum, concentrated where the depth distribution puts its mass. Middle: the
# voxel proposals, the voxels holding at least one unprojected stereo pixel. Right: the true occupancy at the same
# grid. Both shaded by the height of the top-most voxel of each column (the ground is the lowest level, so a
# light column is ground only). The proposals are the VoxFormer queries; they come from the stereo input alone
# (no parameters), so they cover only what the camera sees: nothing behind the first surface, nothing outside
# the frustum.


# %%
def bev(a):  # (X, Y) -> image: forward up, left on the left (render.render_bev's orientation)
    return np.ascontiguousarray(a[::-1, ::-1])


lss_norm = np.linalg.norm(mid["img_view_transformer:out"][0], axis=-1)  # (X, Y, Z)
proposal = mid["proposal_layer:out"][0, ..., 0] > 0
X2, Y2, Z2 = proposal.shape
lab = batch["labels"][0]
f = tuple(s // t for s, t in zip(lab.shape, proposal.shape))
occ = ((lab > 0) & (lab != 255)).reshape(X2, f[0], Y2, f[1], Z2, f[2]).any((1, 3, 5))


def top_z(v):  # (X, Y, Z) bool -> 1 + the index of the top-most True voxel of each column, 0 for none
    return np.where(v.any(-1), v.shape[-1] - np.argmax(v[..., ::-1], -1), 0)


fig, axes = plt.subplots(1, 3, figsize=(14, 4.6))
im = axes[0].imshow(bev(lss_norm.max(-1)), cmap="magma", interpolation="nearest")
axes[0].set_title("LSS volume: max over z of the feature norm")
fig.colorbar(im, ax=axes[0], fraction=0.046)
for ax, v, title in ((axes[1], proposal, "stereo voxel proposals"), (axes[2], occ, "true occupancy")):
    im = ax.imshow(bev(top_z(v)), cmap="Blues", vmin=0, vmax=Z2, interpolation="nearest")
    ax.set_title(f"{title} ({int(v.sum())} voxels)")
    fig.colorbar(im, ax=ax, fraction=0.046, label="top voxel (1 + z index; 0 = none)")
for ax in axes:
    ax.axis("off")
plt.tight_layout()
plt.show()
hit = (proposal & occ).sum()
print(
    f"proposals: precision {hit / max(proposal.sum(), 1):.2f}, recall {hit / max(occ.sum(), 1):.2f} "
    f"against the true occupied voxels of the {proposal.shape} grid; "
    f"{int(geo['is_query'].sum())} VoxFormer queries, {int(geo['visible'].sum())} voxels visible"
)

# %% [markdown]
# ### VoxFormer: where the queries look
#
# Six proposal voxels (queries) chosen across the image, each in its own colour: the large dot is the voxel
# centre projected into the image (the reference point), the small dots are the first layer's 8 heads x 8 sampling
# locations, their size the attention weight. DFA3D samples in 3-D `(u, v, d)`: the feature at `(u, v)` is
# weighted by the depth distribution's probability at `d`, so a location far off in depth contributes little
# even where it lands on the right pixel. At initialisation the offsets form a fixed star around the reference
# point (the official direction-grid bias); a short run moves them little.

# %%
ref, loc, weights = geo["ref"], geo["loc"], geo["weights"]  # (Q, 3), (Q, heads, P, 3), (Q, heads, P)
d_lo, d_hi = model.VoxFormer_head.d_bound  # the encoder's depth normalisation (2, 58)
u, v = ref[:, 0], ref[:, 1]
cand = np.flatnonzero(geo["is_query"] & geo["visible"] & (u > 0.05) & (u < 0.95) & (v > 0.1) & (v < 0.9))
chosen = cand[np.argsort(ref[cand, 0])][np.linspace(0, len(cand) - 1, 6).astype(int)] if len(cand) else cand
xyz = np.stack(np.unravel_index(chosen, proposal.shape), -1)
fig, ax = plt.subplots(figsize=(14, 4.8))
ax.imshow(img_show, extent=(0, W, H, 0))
for i, q in enumerate(chosen):
    c = plt.cm.tab10(i)
    s = 4 + 300 * weights[q].ravel()
    ax.scatter(loc[q, ..., 0].ravel() * W, loc[q, ..., 1].ravel() * H, s=s, color=c, alpha=0.7, lw=0)
    ax.scatter(
        ref[q, 0] * W,
        ref[q, 1] * H,
        s=120,
        color=c,
        edgecolor="k",
        label=f"voxel {tuple(int(v) for v in xyz[i])}: depth {d_lo + ref[q, 2] * (d_hi - d_lo):.1f} m",
    )
ax.set_xlim(0, W)
ax.set_ylim(H, 0)
ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
ax.set_title("reference points (large) and first-layer sampling locations (small) of six queries")
plt.tight_layout()
plt.show()
spread = np.abs(loc[chosen, ..., :2] - ref[chosen, None, None, :2]) * np.asarray([W, H])
print(
    f"sampling locations lie a median {np.median(spread):.1f} px from their reference point "
    f"(the feature map's cell is {W // fw} px)"
)

# %% [markdown]
# ### The prediction against the ground truth
#
# The predicted classes (argmax of the logits at the 32x32x8 label grid) next to the labels, in BEV, with the
# error picture (`render.render_error_bev`). The scores printed are those of `metrics.json`: on the held-out
# scenes, scored at the dataset's 128x128x32 grid (the prediction upsampled, as the evaluation does).

# %%
pred = np.asarray(jnp.argmax(out["logits"][0], -1)).astype(np.uint8)
fig, axes = plt.subplots(1, 4, figsize=(17, 4.6), gridspec_kw={"width_ratios": [3.3, 1, 1, 1]})
for ax, image, title in (
    (axes[0], img_show, "input"),
    (axes[1], render.render_bev(lab), "ground truth (BEV)"),
    (axes[2], render.render_bev(pred), f"prediction after {meta['step']} steps"),
    (axes[3], render.render_error_bev(lab, pred), "errors"),
):
    ax.imshow(image, interpolation="nearest")
    ax.set_title(title)
    ax.axis("off")
plt.tight_layout()
plt.show()
print("error colours:", render.ERROR_COLORS)
for key, title in ((BASE, "trivial baseline (stereo)"), ("end", f"this run, step {STEPS}")):
    print(
        f"{title:<28} completion IoU {100 * metrics[key]['completion_iou']:6.2f}   "
        f"mIoU {100 * metrics[key]['miou']:5.2f}"
    )
print("predicted classes:", {NAMES[c]: int((pred == c).sum()) for c in np.unique(pred) if c})

# %% [markdown]
# ## What a short CPU run shows, and what it does not
#
# * The **geometry** of the lifting is there from the first step, because it is fixed arithmetic: the reference
#   points and the proposals follow from the calibration and the stereo map. What training has to learn is the
#   rest: a depth distribution that puts its mass where the surface is, sampling offsets that look at the right
#   image evidence, and the 3-D half's completion and classes.
# * **Short runs learn none of that yet**, and their scores swing between two failure modes: a prediction
#   occupied almost everywhere with one or two classes (completion IoU above the stereo baseline, all of it recall,
#   mIoU ~0) or almost everything empty. Which one this run is in, the precision and recall printed above say.
#   Measured while writing this notebook (at the preset's earlier lr of 2e-3): 30 steps ended occupied everywhere
#   (IoU 35 %, precision 40 %, mIoU 0), 150 steps almost empty (IoU 0.6 %). The full preset (500 steps, lr 5e-3:
#   the README's camera quickstart) ends well above the baseline in both scores; its numbers are in the README.
# * **The depth is not supervised here.** The argmax depth stays far from the stereo depth (a median error of
#   5-6 m in both runs): the camera training, as released, has no depth loss (`depth_loss=False`), so the depth
#   net only learns what the 3-D losses push back through the LSS volume. That is why the released recipe first
#   pretrains the front end with LiDAR depth and 2-D semantics (`depth_pretrain`). The LSS volume here puts the
#   features wherever that unsupervised distribution does, and the sampling offsets stay near their initial star.
# * Longer runs (`--set train.steps=...`; the full preset, `voxdet-jax train --preset tiny_camera_synthetic`,
#   500 steps on 32 scenes, is the README's camera quickstart) are what to compare against the baseline. Even
#   those learn coarse geometry and the large classes at best: the released model trains 25k steps at 384x1280,
#   128 channels, from a depth-pretrained front end (`depth_pretrain`, loaded non-strictly with
#   `voxdet_jax.porting.init_from`), which no CPU run reproduces.

# %%
shutil.rmtree(workdir)  # the run was only for this notebook; comment out to keep it for `voxdet-jax evaluate`
print(f"notebook ran in {time.time() - t_start:.0f} s (training {t_train:.0f} s, forward {t_forward:.0f} s)")
