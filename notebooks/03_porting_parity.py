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
# # Porting parity: the official torch modules, reproduced module by module
#
# `shared/fixtures/torch_official/*.npz` hold the parameters, inputs and outputs of the released PyTorch VoxDet
# modules (vita-epfl/VoxDet, run in float32 on CPU, small non-cubic shapes; their README gives the tolerances:
# rtol 1e-4 / atol 1e-5 for conv/GN chains, integer outputs exact). This notebook loads the torch-layout
# parameters into the Flax NNX modules (`voxdet_jax.porting`), runs JAX on the same inputs and compares, from the
# ops up to the whole VoxDet-L model.
#
# Errors are reported in the torch layout as `max |jax - torch|` and the relative error
# `max |jax - torch| / max |torch|` (relative to the reference's scale, as `voxdet-jax parity` reports it).

# %%
# %matplotlib inline
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from flax import nnx

from voxdet_jax.nn.head import OccHead, VoxDetHead, VoxelAttentionAggregation
from voxdet_jax.nn.lidar_encoder import LidarEncoder
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.nn.sdfpn import SpatiallyDecoupledFPN
from voxdet_jax.nn.tpv import TPVDecoupleModule
from voxdet_jax.ops import voxnt
from voxdet_jax.ops.sampling import grid_sample, resize
from voxdet_jax.porting import convert, parity
from voxdet_jax.porting.torch_state import load_torch_state_dict, state_dict_from_fixture

t_start = time.time()
REPO = next((p for p in (Path.cwd(), *Path.cwd().parents) if (p / "pyproject.toml").exists()), Path.cwd())
FIXTURES = Path(os.environ.get("VOXDET_FIXTURES", REPO.parent / "shared" / "fixtures" / "torch_official"))
if not (FIXTURES / "voxdet_lidar_e2e.npz").exists():
    raise FileNotFoundError(
        f"official fixtures not found in {FIXTURES}: set VOXDET_FIXTURES to the folder holding "
        "voxdet_lidar_e2e.npz and the other *.npz (shared/fixtures/torch_official)"
    )
print("fixtures:", FIXTURES, sorted(p.stem for p in FIXTURES.glob("*.npz")))
jax.config.update("jax_default_matmul_precision", "highest")  # the torch CPU reference has no TF32

# %% [markdown]
# Two small helpers: load a fixture the way `tests/conftest.py` does, and score one array. JAX arrays are
# channel-last `(B, X, Y, Z, C)`; the fixtures are torch's `(B, C, X, Y, Z)`.


# %%
def load_fixture(name):
    with np.load(FIXTURES / f"{name}.npz", allow_pickle=False) as z:
        fx = {k: z[k] for k in z.files}
    fx["meta"] = json.loads(str(fx.pop("meta_json")))
    return fx


def t2c(a):  # torch (N, C, ...) -> channel-last
    return jnp.asarray(np.moveaxis(np.asarray(a), 1, -1))


def c2t(a):  # channel-last -> torch (N, C, ...)
    return np.moveaxis(np.asarray(a), -1, 1)


ROWS = []


def compare(group, name, got, want):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, (name, got.shape, want.shape)
    err = float(np.max(np.abs(got - want))) if got.size else 0.0
    rel = err / max(float(np.max(np.abs(want))), 1e-30)
    ROWS.append({"group": group, "name": name, "max_abs": err, "max_rel": rel})


# %% [markdown]
# ## Ops: VoxNT, grid_sample, interpolate
#
# VoxNT run lengths and the refined labels are integers and must match exactly; `grid_sample` and trilinear
# `interpolate` are the released code's sampling primitives (with torch's `align_corners` and `scale_factor`
# conventions).

# %%
fx = load_fixture("voxnt")
for case in ("a", "b"):
    compare("ops", f"voxnt {case}_dist", c2t(voxnt.run_lengths(fx[f"in/{case}_label"])), fx[f"out/{case}_dist"])
compare("ops", "voxnt refined label", voxnt.refine_labels_official(fx["in/b_label"]), fx["out/b_refined_label"])

fx = load_fixture("grid_sample_3d")
for case, ac in (("ac0", False), ("ac1", True)):
    y = grid_sample(t2c(fx["in/input"]), jnp.asarray(fx["in/grid"]), align_corners=ac)
    compare("ops", f"grid_sample {case}", c2t(y), fx[f"{case}/out/y"])

fx = load_fixture("interpolate_trilinear")
for case in ("down_sf0.5", "down_size332", "up_size2x", "up_sf2"):
    m = fx["meta"][case]
    y = resize(t2c(fx["in/x"]), size=m.get("size"), scale_factor=m.get("scale_factor"), mode="linear")
    compare("ops", f"interpolate {case}", c2t(y), fx[f"out/{case}"])
print(f"{len(ROWS)} op arrays compared")

# %% [markdown]
# ## A module layer by layer: `TPVDecoupleModule`
#
# The fixture hooked every sub-module of the TPV block (`mid/<submodule>:out`). Here is the same forward, step by
# step, with the NNX sub-modules, which carry the torch attribute names (`conv1x1_xy`, `offset_xy`,
# `defconv_xy`, ...), so the converter is only a table of renames and transposes.

# %%
fx = load_fixture("tpv_decouple")
kw = fx["meta"]["kwargs"]
tpv = TPVDecoupleModule(
    kw["in_channels"], mid_channels=kw["mid_channels"], kernel_size=kw["kernel_size"],
    options=BuildOptions(num_groups=kw["gn_groups"]), rngs=nnx.Rngs(0),
)  # fmt: skip
load_torch_state_dict(tpv, state_dict_from_fixture(fx))  # strict: every key used once, every parameter filled
x = t2c(fx["in/x"])
compare("tpv_decouple", "weights_conv:out", c2t(tpv.weights_conv(x)), fx["mid/weights_conv:out"])
fused = 0
for p, plane in zip(("xy", "yz", "zx"), tpv.project(x)):
    compare("tpv_decouple", f"conv1x1_{p}:in", c2t(plane), fx[f"mid/conv1x1_{p}:in"])
    h = getattr(tpv, f"conv1x1_{p}")(plane)
    compare("tpv_decouple", f"conv1x1_{p}:out", c2t(h), fx[f"mid/conv1x1_{p}:out"])
    off = getattr(tpv, f"offset_{p}")(jax.nn.relu(h))
    compare("tpv_decouple", f"offset_{p}:out", c2t(off), fx[f"mid/offset_{p}:out"])
    g = getattr(tpv, f"defconv_{p}")(jax.nn.relu(h), off)
    compare("tpv_decouple", f"defconv_{p}:out", c2t(g), fx[f"mid/defconv_{p}:out"])
    g = getattr(tpv, f"gn_{p}")(g)
    compare("tpv_decouple", f"gn_{p}:out", c2t(g), fx[f"mid/gn_{p}:out"])
    d = jax.nn.relu(g)
    fused = fused + {"xy": d[:, :, :, None], "yz": d[:, None], "zx": d[:, :, None]}[p]
compare("tpv_decouple", "fuse_conv:in", c2t(fused), fx["mid/fuse_conv:in"])
compare("tpv_decouple", "y (module output)", c2t(tpv(x)), fx["out/y"])

# %% [markdown]
# ## The other modules of VoxDet-L: outputs
#
# Point encoder (eval mode, BatchNorm running statistics), the spatially decoupled FPN with its TPV branches, the
# offset-guided voxel attention, the VoxDet head (logits and the 6-direction offsets) and the auxiliary OccHead.

# %%
fx = load_fixture("lidar_encoder")
kw = fx["meta"]["kwargs"]
enc = LidarEncoder(kw["grid_size"], kw["in_channels"], kw["out_channels"], rngs=nnx.Rngs(0))
load_torch_state_dict(enc, state_dict_from_fixture(fx))
enc.eval()
dense = enc(jnp.asarray(fx["in/points"][0]), jnp.asarray(fx["in/grid_ind"][None]))
compare("modules", "lidar_encoder dense (eval)", c2t(dense), fx["out/dense_eval"])

fx = load_fixture("spatially_decoupled_fpn")
kw = fx["meta"]["kwargs"]
sdfpn = SpatiallyDecoupledFPN(
    tuple(kw["in_channels"]), kw["out_channels"], share_fpn=kw["share_fpn"],
    options=BuildOptions(num_groups=kw["num_groups"]), rngs=nnx.Rngs(0),
)  # fmt: skip
load_torch_state_dict(sdfpn, state_dict_from_fixture(fx))
cls, reg = sdfpn([t2c(fx[f"in/x{i}"]) for i in range(3)])
for name, o in (("cls0", cls[0]), ("cls1", cls[1]), ("reg0", reg[0]), ("reg1", reg[1])):
    compare("modules", f"sdfpn {name}", c2t(o), fx[f"out/{name}"])

fx = load_fixture("voxel_attention")
kw = fx["meta"]["kwargs"]
vaa = VoxelAttentionAggregation(kw["in_channels"], options=BuildOptions(num_groups=kw["num_groups"]), rngs=nnx.Rngs(0))
load_torch_state_dict(vaa, state_dict_from_fixture(fx))
compare("modules", "voxel_attention y", c2t(vaa(t2c(fx["in/x"]), t2c(fx["in/offsets"]))), fx["out/y"])

fx = load_fixture("voxdet_head")
kw = fx["meta"]["kwargs"]
head = VoxDetHead(
    kw["in_channels"][0], kw["out_channel"], num_inst_layer=kw["num_inst_layer"], out_shape=kw["occ_size"],
    options=BuildOptions(num_groups=kw["num_groups"]), rngs=nnx.Rngs(0),
)  # fmt: skip
load_torch_state_dict(head, state_dict_from_fixture(fx))
out = head(t2c(fx["in/cls_feat"]), t2c(fx["in/reg_feat"]))
compare("modules", "voxdet_head logits", c2t(out["logits"]), fx["out/output_voxels"])
compare("modules", "voxdet_head offsets", c2t(out["offsets"]), fx["out/output_bbox"])

fx = load_fixture("occ_head")
kw = fx["meta"]["kwargs"]
occ = OccHead(
    kw["in_channels"][0],
    kw["out_channel"],
    out_shape=kw["occ_size"],
    options=BuildOptions(num_groups=8),
    rngs=nnx.Rngs(0),
)
load_torch_state_dict(occ, state_dict_from_fixture(fx))
compare("modules", "occ_head logits", c2t(occ(t2c(fx["in/x"]))), fx["out/output_voxels"])

# %% [markdown]
# ## The whole model: a converted official VoxDet-L
#
# `voxdet_lidar_e2e.npz` holds a complete (small) official `VoxDetLiDAR`: its config, its full state dict (431
# tensors) and the eval-mode outputs on a point cloud. `convert.from_torch` builds the NNX model from the state dict
# with strict accounting, and `parity.run_parity` is what `voxdet-jax parity --ckpt DIR --reference FILE.npz` runs.

# %%
e2e = load_fixture("voxdet_lidar_e2e")
sd = state_dict_from_fixture(e2e)
cfg = convert.config_from_official(e2e["meta"])
report = convert.check_state_dict(sd, cfg)  # the accounting from_torch does, without building anything
print(
    f"{len(sd)} tensors: {len(report.missing)} missing, {len(report.unexpected)} unexpected, {len(report.mismatched)} mis-shaped"
)
model = convert.from_torch(sd, cfg)
rows = parity.run_parity(model, e2e)
print(parity.format_rows(rows))
for r in rows:
    ROWS.append(
        {"group": "VoxDet-L e2e", "name": r.name.removeprefix("out/eval/"), "max_abs": r.max_abs, "max_rel": r.max_rel}
    )

# %% [markdown]
# ## Errors per module
#
# Every float comparison lands at float32 round-off (1e-8 .. 1e-5), several orders of magnitude inside the
# fixtures' tolerance (dashed line: atol 1e-5). Exact zeros are drawn as the shortest bars (at 1e-10): the integer
# outputs (run lengths, refined labels, the e2e argmax prediction) and a few float ones.

# %%
floor = 1e-10
names = [f"{r['group']}: {r['name']}" for r in ROWS]
colors = {g: f"C{i}" for i, g in enumerate(dict.fromkeys(r["group"] for r in ROWS))}
fig, axes = plt.subplots(1, 2, figsize=(14, 0.24 * len(ROWS) + 1.5), sharey=True)
for ax, key, title in (
    (axes[0], "max_abs", "max |jax - torch|"),
    (axes[1], "max_rel", "max |jax - torch| / max |torch|"),
):
    ax.barh(names, [max(r[key], floor) for r in ROWS], color=[colors[r["group"]] for r in ROWS], left=floor / 10)
    ax.set_xscale("log")
    ax.set_xlim(floor / 10, 1e-3)
    ax.set_title(title)
axes[0].invert_yaxis()  # shared y axis: once, so the first comparison is on top
axes[0].axvline(1e-5, ls="--", color="k", lw=0.8)
plt.tight_layout()
plt.show()
worst = max(ROWS, key=lambda r: r["max_rel"])
print(f"{len(ROWS)} arrays; exact: {sum(r['max_abs'] == 0 for r in ROWS)}; worst relative: {worst}")
assert all(r["max_abs"] < 1e-4 for r in ROWS)

# %% [markdown]
# ## One output up close: the e2e logits
#
# JAX against torch for every logit of the converted model (all voxels, 20 classes), and the error against the
# value: the points sit on the diagonal; the errors are float32 round-off accumulated through the network, 1e-7 to
# 2e-6 whatever the value (red: one float32 spacing at the value; identical values are drawn at 1e-12).

# %%
jax_out = parity.eval_outputs(model, e2e)
got = c2t(jax_out["logits"]).ravel()
want = e2e["out/eval/output_voxels"].ravel()
fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
axes[0].scatter(want, got, s=1, alpha=0.3)
lim = [want.min(), want.max()]
axes[0].plot(lim, lim, "k--", lw=0.8)
axes[0].set_xlabel("torch logit")
axes[0].set_ylabel("JAX logit")
axes[0].set_title(f"{want.size} logits")
axes[1].scatter(want, np.abs(got - want) + 1e-12, s=1, alpha=0.3)
xs = np.linspace(*lim, 201)
axes[1].plot(xs, np.abs(xs) * np.finfo(np.float32).eps, "r-", lw=0.8, label="float32 eps x |value|")
axes[1].set_yscale("log")
axes[1].set_xlabel("torch logit")
axes[1].set_ylabel("|JAX - torch|")
axes[1].legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# ## Round trip of the state dict
#
# `convert.to_torch` writes the model back into the official key set and layouts; it must reproduce the fixture's
# state dict bit for bit. When torch is installed (the `test` extra installs a CPU build), the exported dict also
# goes through real `torch.save` / `torch.load` and back into a second NNX model.

# %%
back = convert.to_torch(model, prefix="")
assert set(back) == set(sd), set(back) ^ set(sd)
mismatch = [k for k in sd if not np.array_equal(np.asarray(back[k]), sd[k])]
print(f"to_torch: {len(back)} tensors, {len(mismatch)} differ from the official state dict")
try:
    import io

    import torch
except ImportError:
    torch = None
    print("torch not installed: skipping the torch.save / torch.load round trip")
if torch is not None:
    buf = io.BytesIO()
    torch.save({k: torch.from_numpy(np.array(v)) for k, v in back.items()}, buf)  # np.array keeps 0-d shapes
    buf.seek(0)
    model2 = convert.from_torch(torch.load(buf), cfg)
    again = convert.to_torch(model2, prefix="")
    print("torch round trip identical:", all(np.array_equal(again[k], back[k]) for k in back))
assert not mismatch
print(f"notebook ran in {time.time() - t_start:.0f} s")
