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
# # VoxNT: instance-level targets for free
#
# VoxDet's claim (§3.3 and the appendix "Algorithmic details of the VoxNT Trick"): the semantic labels of an
# occupancy volume already contain instance-level information. Walking from a voxel along each of the six axis
# directions until the class changes gives, per voxel, the distances to the boundary of the object it belongs to
# (a 6-channel "offset" field), and their sums give the instance's extent along x, y and z. No instance
# annotation is needed, and the same walk exposes **wrong labels**: a car 10 m long or a lone voxel of some class in
# free space has an instance scale no real object has.
#
# This notebook does it on the built-in synthetic street scenes, which can inject exactly those two label faults
# (`faults=True`: `"smear"`, the trace a moving car leaves when scans are aggregated; `"isolated"`, single
# voxels of a wrong class) and record where they are, so the detection can be scored against the truth.
#
# Everything used here is public API: `voxdet_jax.ops.voxnt`, `voxdet_jax.data.synthetic`,
# `voxdet_jax.audit`, `voxdet_jax.data.render`.

# %%
# %matplotlib inline
import time

import matplotlib.pyplot as plt
import numpy as np

from voxdet_jax import audit
from voxdet_jax.data import render
from voxdet_jax.data.labels import SEMANTIC_KITTI
from voxdet_jax.data.synthetic import generate_scene
from voxdet_jax.ops import voxnt

NAMES = SEMANTIC_KITTI.class_names
CLS = {name: i for i, name in enumerate(NAMES)}
t_start = time.time()

# %% [markdown]
# ## The convention on a toy row
#
# The released code (`compute_all_direction_distances`) counts the voxel itself, so a voxel on the boundary has
# run length 1 and the per-axis scale `R+ + R-` is the run length **plus one**. The paper describes an
# accumulator that starts at zero (`boundary_distance = R - 1`). Here is one row along x: two empty voxels, a
# 4-voxel car, a road voxel.

# %%
row = np.array([0, 0, 1, 1, 1, 1, 9], np.uint8).reshape(1, 7, 1, 1)
rl = voxnt.run_lengths(row)
print("labels          ", row.ravel())
print("R x+            ", np.asarray(rl[0, :, 0, 0, 0]))
print("R x-            ", np.asarray(rl[0, :, 0, 0, 1]))
print("boundary dist x+", np.asarray(voxnt.boundary_distance(rl)[0, :, 0, 0, 0]))
print("scale l_x       ", np.asarray(voxnt.instance_scales(rl)[0, :, 0, 0, 0]), "(run length + 1)")
print("official target ", np.round(np.asarray(voxnt.official_offsets(rl)[0, :, 0, 0, 0]), 3), "(R / X)")

# %% [markdown]
# ## Synthetic scenes with injected label faults
#
# Three full-size scenes (256 x 256 x 32 voxels of 0.2 m, about a second each). `labels` is the training target
# (annotation with faults, never-observed voxels set to 255), `labels_clean` the truth, `fault_masks` the
# injected errors.

# %%
scenes = [generate_scene(seed, faults=True) for seed in range(3)]
labels = np.stack([s.labels for s in scenes])  # (B, X, Y, Z) uint8, the training target
clean = np.stack([s.labels_clean for s in scenes])  # the truth
annotated = np.stack([s.labels_annotated for s in scenes])  # truth + faults, before the invalid voxels become 255
injected = {k: np.stack([s.fault_masks[k] for s in scenes]) & (labels != voxnt.IGNORE) for k in ("smear", "isolated")}
print("labels", labels.shape, labels.dtype)
print({k: int(v.sum()) for k, v in injected.items()}, "injected wrong voxels (that training does not ignore)")

# %% [markdown]
# ## VoxNT on a whole scene
#
# `run_lengths` is a `lax.associative_scan` (log depth), not the released sequential loop; the result is the
# same (the test suite checks it against the official fixture and a NumPy port of the loop).

# %%
t = time.time()
rl = voxnt.run_lengths(labels)
rl.block_until_ready()
print(f"run_lengths {labels.shape} -> {rl.shape} {rl.dtype} in {time.time() - t:.2f} s (first call compiles)")
offsets = voxnt.official_offsets(rl)  # (B, X, Y, Z, 6) float32, R / (X, X, Y, Y, Z, Z): the regression target
scales = np.asarray(voxnt.instance_scales(rl))  # (B, X, Y, Z, 3): l_x, l_y, l_z
print("offsets", offsets.shape, offsets.dtype, "max", float(offsets.max()))

# %% [markdown]
# The six channels on a horizontal slice about 0.8 m above the road (z = 5), computed here on the annotation before
# the unobserved voxels become 255 (in the training target, 255 is a class of its own and cuts runs short):
# log colour scale, forward up. Building facades are long along the street and short across it, car runs are a
# car long, the thin poles and trunks give short x and y runs but long z runs.

# %%
channels = ["x+", "x-", "y+", "y-", "z+", "z-"]
z = 5
lab_z = annotated[0, :, :, z]
r0 = np.asarray(voxnt.run_lengths(annotated[:1]))[0, :, :, z]
fig, axes = plt.subplots(1, 7, figsize=(21, 3.4))
axes[0].imshow(SEMANTIC_KITTI.colors[lab_z][::-1, ::-1])
axes[0].set_title(f"labels, slice z={z}")
for c, ax in enumerate(axes[1:]):
    field = np.where(lab_z > 0, r0[..., c], np.nan)
    im = ax.imshow(np.log2(field)[::-1, ::-1], cmap="viridis")  # same orientation as render_bev
    ax.set_title(f"run length {channels[c]} (log2)")
    fig.colorbar(im, ax=ax, fraction=0.046)
for ax in axes:
    ax.axis("off")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## Per-class instance-scale distributions (the appendix figure)
#
# Exact histograms of `l_x`, `l_y`, `l_z` per class (`audit.ScaleHistogram`), for the clean truth and for the
# annotation with its faults (both before the invalid voxels become 255, so only the faults differ). On the truth,
# cars stay below ~25 voxels (a 4.4 m car is 22 voxels long, plus one); poles and trunks are thin in x and y and
# tall in z; road and building spread to the size of the grid. The faults add a tail of car voxels at `l_x` > 30
# (the smeared traces, red line: the released threshold) and mass at `l = 2` on every axis (the isolated voxels,
# which also split the runs they sit in).

# %%
hist_clean, hist_noisy = audit.ScaleHistogram(), audit.ScaleHistogram()
for b in range(len(scenes)):
    hist_clean.add(clean[b], audit.instance_scales(clean[b]))
    hist_noisy.add(annotated[b], audit.instance_scales(annotated[b]))

show = ["car", "road", "building", "pole", "vegetation", "trunk"]
fig, axes = plt.subplots(len(show), 3, figsize=(13, 2.3 * len(show)), sharex=True)
for i, name in enumerate(show):
    for a, axis_name in enumerate("xyz"):
        ax = axes[i, a]
        for hist, lab, style in ((hist_clean, "truth", "-"), (hist_noisy, "with faults", "--")):
            h = hist.counts[CLS[name], a].astype(float)
            ax.step(np.arange(h.size), np.where(h > 0, h, np.nan), style, where="mid", label=lab)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"{name}: l_{axis_name}", fontsize=9)
        if name == "car":
            ax.axvline(30, color="r", lw=0.8)
axes[0, 0].legend(fontsize=8)
for ax in axes[-1]:
    ax.set_xlabel("instance scale (voxels, official n + 1)")
plt.tight_layout()
plt.show()

# %%
print(f"{'class':<11}{'labels':<12}" + "".join(f"{'median l_' + a:>12}{'p95 l_' + a:>10}" for a in "xyz"))
for name in show:
    for hist, which in ((hist_clean, "truth"), (hist_noisy, "with faults")):
        s = hist.summary(NAMES)[name]
        print(f"{name:<11}{which:<12}" + "".join(f"{s[a]['median']:>12.0f}{s[a]['p95']:>10.0f}" for a in "xyz"))

# %% [markdown]
# ## Finding the wrong labels
#
# Two scale rules, both from `voxnt.scale_outlier_masks`:
#
# * **over-long cars**: car voxels with scale `> 30` on any axis, the released `use_gt_refine` filter
#   (`voxnt.CAR_FILTER`, `car_scale_filter_max=[30, 30, 30]`; strict `>` on `n + 1`, the paper writes `>= K_max`);
# * **too small on every axis**: voxels of a class (1..19) with scale `< 3` on all three axes, i.e. no same-class
#   6-neighbour (`k_min=3`). The paper describes a `K_min` rule; the released configs do not enable one.
#
# and, for comparison, `audit.isolated_mask`, the stricter 26-neighbour test that `voxdet-jax audit-labels` reports.
# Each is scored against the injected mask it targets (voxels training ignores excluded).

# %%
_, overlong = voxnt.CAR_FILTER.masks(labels, rl)
small, _ = voxnt.scale_outlier_masks(labels, rl, k_min=3, classes=range(1, len(NAMES)))
isolated26 = np.stack([audit.isolated_mask(lab, sc) for lab, sc in zip(labels, scales)])
flags = {"over-long car": np.asarray(overlong), "scale < 3 (6-nbr)": np.asarray(small), "isolated (26-nbr)": isolated26}
rows = [(rule, f, "smear" if rule == "over-long car" else "isolated") for rule, f in flags.items()]
# the same 26-neighbour test on the annotation before the unobserved voxels become 255
rows.append(("isolated, no 255", np.stack([audit.isolated_mask(a) for a in annotated]), "isolated"))

print(f"{'rule':<20}{'fault':>10}{'flagged':>9}{'injected':>9}{'hits':>7}{'precision':>11}{'recall':>8}")
for rule, f, fault in rows:
    g = injected[fault]
    tp = int((f & g).sum())
    print(
        f"{rule:<20}{fault:>10}{int(f.sum()):>9}{int(g.sum()):>9}{tp:>7}"
        f"{tp / max(f.sum(), 1):>11.3f}{tp / max(g.sum(), 1):>8.3f}"
    )

# %% [markdown]
# What the numbers say (they are deterministic for these seeds):
#
# * The car filter finds about three quarters of the smeared voxels with high precision. Its misses are the parts
#   of a trace whose runs stay at 30 voxels (6 m) or less on every axis, e.g. where 255 cuts a trace into pieces;
#   its false hits (checked for these seeds) all lie in a car that touches a trace: the walk cannot tell where
#   the real car ends and its trace begins, so the released rule also drops that car from the loss.
# * Every injected isolated voxel has scale 2 on all axes, so recall is 1.0 for both isolation rules. Precision is
#   low, and almost all the false hits are made by the 255 of the training target: a voxel whose neighbours were
#   never observed has no same-class neighbour either (255 counts as another class). On the annotation before
#   the invalid mask, the 26-neighbour test is nearly exact (last row). Real thin structures (pole tips, sign
#   plates) would be hit by a global `K_min` too, which is presumably why the released configs enable only the
#   car rule.

# %% [markdown]
# ## Refining the labels
#
# `refine_labels` sets flagged voxels to 255 (ignored by every loss); `refine_labels_official` is exactly the
# released rule (cars only). The released loss still takes its **regression** targets from the unrefined labels.

# %%
refined_official = np.asarray(voxnt.refine_labels_official(labels, rl))
refined_both = np.asarray(voxnt.refine_labels(labels, flags["over-long car"] | flags["isolated (26-nbr)"]))
wrong = labels != clean
for name, lab in (("training target", labels), ("official refine", refined_official), ("car + isolated", refined_both)):
    still_wrong = int((wrong & (lab != voxnt.IGNORE)).sum())
    print(f"{name:<16} ignored {int((lab == voxnt.IGNORE).sum()):>8}  wrong labels still trained on {still_wrong:>6}")

# %% [markdown]
# Before / after for the first scene (bird's-eye view: top-most labelled voxel per column; grey = ignore). The
# third panel marks, on a light copy of the scene, the injected faults (red) and the voxels the two rules flag
# (blue; violet where both).

# %%
b = 0
fault_cols = (injected["smear"][b] | injected["isolated"][b]).any(-1)
flag_cols = (flags["over-long car"][b] | flags["isolated (26-nbr)"][b]).any(-1)
overlay = (0.35 * render.render_bev(clean[b]) + 0.65 * 255).astype(np.uint8)
marks = np.zeros(fault_cols.shape + (3,), np.uint8)
marks[fault_cols] = (230, 30, 30)
marks[flag_cols] = (40, 80, 230)
marks[fault_cols & flag_cols] = (150, 0, 170)
marked = fault_cols | flag_cols
overlay[marked[::-1, ::-1]] = marks[::-1, ::-1][marked[::-1, ::-1]]

fig, axes = plt.subplots(1, 3, figsize=(15, 5.2))
for ax, img, title in zip(
    axes,
    (render.render_bev(labels[b]), render.render_bev(refined_both[b]), overlay),
    ("training target (with faults)", "refined (car > 30 + isolated -> 255)", "red: injected, blue: flagged"),
):
    ax.imshow(img)
    ax.set_title(title)
    ax.axis("off")
plt.tight_layout()
plt.show()

# %% [markdown]
# The same in 3-D (isometric view of the first scene, before and after the official car filter).

# %%
fig, axes = plt.subplots(1, 2, figsize=(15, 6))
for ax, lab, title in ((axes[0], labels[b], "training target"), (axes[1], refined_official[b], "official refine")):
    ax.imshow(render.render_iso(lab, px_per_voxel=1.5))
    ax.set_title(title)
    ax.axis("off")
plt.tight_layout()
plt.show()
print(f"notebook ran in {time.time() - t_start:.0f} s")
