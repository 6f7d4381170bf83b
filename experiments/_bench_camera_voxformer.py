"""The VoxFormer head: all-voxel query slots vs the static query capacity (``max_queries``) vs torch on proposals.

Part ``voxformer`` of ``experiments/bench_camera.py`` (``cases(quick)``); runnable alone:
``python experiments/_bench_camera_voxformer.py [--quick] [--volume X Y Z] [--layers N] [--cases fwd,fwdbwd]
[--skip-all]``.

Released width (spec section 2.6): embed 128, 3 encoder layers, 8 heads, 8 points, one value map 48x160 (input
384x1280), 112 depth bins, the released ``pc_range``. Released volume 128x128x16 = 262,144 voxels with a
proposal of 10 % (26,214 voxels) and capacity ``K = 32768``; ``quick``: a 32x32x4 volume (4,096 voxels, 410
proposals, ``K = 512``) and ONE encoder layer (the compile of the gradient dominates a smoke test), everything else
released. The proposal voxels are drawn among the voxels visible in the
camera (a KITTI-like pinhole camera looking along +x; the real proposal is unprojected stereo depth, so it is
visible almost by construction).

What is timed: the whole head (``VoxFormerHeadCrossAttention.features``, eval mode: ``mlp_lss`` and ``mlp_prior``
on every voxel, ``point_sampling``, the encoder, the merge) -- ``fwd`` = the output; ``fwdbwd`` = value and
gradients of ``sum(vox_feats * r)`` (fixed random ``r``) w.r.t. every parameter and the context, depth
distribution and LSS volume. Implementations:

* ``jax_all``: ``max_queries=None`` (every voxel a query slot; the encoder runs on X*Y*Z slots);
* ``jax_capped``: ``max_queries=K`` (the encoder runs on K slots per sample; the batch is within K, so the
  capped branch of the ``lax.cond`` runs);
* ``torch``: the official formulation in vectorised torch (float32, autograd): ``mlp_lss`` on every voxel, the
  encoder on the proposal voxels only and the DFA3D attention on the visible ones among them (the official
  ``queries_rebatch`` gather), ``mlp_prior`` on the other voxels; DFA3D as the gather implementation
  ``torch_dfa3d`` of ``_bench_camera_dfa3d.py`` (the official DFA3D op is CUDA-only). Same weights (exported
  from the JAX head); its output is checked against ``jax_capped``'s.

Measurement: medians of ``repeats`` (>= 3) wall-clock runs after one warm-up (compile) run, in this process (torch
first, then JAX). Memory: ``peak_rss_mb`` = peak RSS (sampled every 1 ms) during the timed runs minus the RSS just
before them (allocator-dependent: a lower bound for buffers reused between runs); for JAX also ``xla_temp_mb`` =
``compiled.memory_analysis().temp_size_in_bytes`` (XLA's peak of intermediates, inputs/outputs excluded) and
``compile_s`` (lower + compile; the capped head compiles both branches of its cond). XLA's buffer assignment is
static, so the capped head's ``xla_temp_mb`` covers its all-voxel fallback branch too (a reservation: on CPU the
pages the capped branch never touches stay out of the RSS, so ``peak_rss_mb`` is the figure to compare; on GPU the
reservation is real device memory). ``ratio`` = JAX / torch wall median; ``speedup_vs_all`` = jax_all / jax_capped.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

from _bench_camera_dfa3d import measure, torch_dfa3d  # noqa: E402 - the sibling part's helpers

WIDTH = dict(embed=128, layers=3, heads=8, points=8, feat=(48, 160), depth=112, input_size=(384, 1280))
RELEASED_VOLUME, QUICK_VOLUME = (128, 128, 16), (32, 32, 4)
PROPOSAL_FRACTION = 0.1
CASES = ("fwd", "fwdbwd")


def capacity(volume) -> int:
    """K: the proposal count rounded up to a power of two (32768 at the released volume, 512 at quick)."""
    n = int(np.ceil(PROPOSAL_FRACTION * int(np.prod(volume))))
    return 1 << (n - 1).bit_length()


def camera(batch: int = 1) -> tuple[np.ndarray, ...]:
    """A KITTI-like camera for the 384x1280 input: f = 720 px, principal point at the centre, at the LiDAR
    origin 0.1 m up, looking along +x (camera x right, y down, z forward). Official order, 4x4 intrins / bda."""
    rots = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], np.float32)  # camera -> LiDAR
    intr = np.eye(4, dtype=np.float32)
    intr[:3, :3] = [[720, 0, 640], [0, 720, 192], [0, 0, 1]]
    eye3 = np.eye(3, dtype=np.float32)
    out = (rots, np.array([0, 0, 0.1], np.float32), intr, eye3, np.zeros(3, np.float32))
    out = tuple(np.broadcast_to(a, (batch, 1, *a.shape)).copy() for a in out)
    return (*out, np.broadcast_to(np.eye(4, dtype=np.float32), (batch, 4, 4)).copy())


def build(volume, max_queries, layers):
    from flax import nnx

    from voxdet_jax.nn.voxformer import VoxFormerHeadCrossAttention

    w = WIDTH
    head = VoxFormerHeadCrossAttention(
        volume,
        w["input_size"],
        embed_dims=w["embed"],
        num_layers=layers,
        num_heads=w["heads"],
        num_points=w["points"],
        max_queries=max_queries,
        rngs=nnx.Rngs(0),
    )
    head.eval()
    return head


def inputs(head, seed: int = 0) -> dict:
    """Random features (context N(0, 1), depth a softmax, lss N(0, 1)), the proposal among visible voxels."""
    from voxdet_jax.ops.voxformer import point_sampling

    w, (X, Y, Z) = WIDTH, head.volume_shape
    rng = np.random.default_rng(seed)
    h, wf = w["feat"]
    cams = camera()
    _, visible = point_sampling(
        head.ref_3d[...], *cams, pc_range=head.pc_range, input_size=head.input_size, d_bound=head.d_bound
    )
    visible = np.flatnonzero(np.asarray(visible)[0, 0])
    n_prop = int(np.ceil(PROPOSAL_FRACTION * X * Y * Z))
    proposal = np.zeros(X * Y * Z, np.float32)
    proposal[rng.choice(visible, n_prop, replace=False)] = 1.0
    logits = rng.standard_normal((1, 1, h, wf, w["depth"]), dtype=np.float32)
    depth = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    return {
        "context": rng.standard_normal((1, 1, h, wf, w["embed"]), dtype=np.float32),
        "depth": depth.astype(np.float32),
        "lss": rng.standard_normal((1, X, Y, Z, w["embed"]), dtype=np.float32),
        "proposal": proposal.reshape(1, X, Y, Z),
        "cams": cams,
        "cot": rng.standard_normal((1, X, Y, Z, w["embed"]), dtype=np.float32),
        "n_visible_voxels": int(visible.size),
        "n_proposals": n_prop,
    }


# ---------------------------------------------------------------------------------------------------------------
# torch reference: the official per-sample formulation (proposal queries only, attention on the visible ones)


def torch_head(sd, x, points, visible, prop_idx, depth_bins, layers):
    """sd: torch-layout tensors; x: context (S, E), dist (S, D), lss (Q, E); points (Q, 3), visible (Q,) bool,
    prop_idx (n,) long -> vox_feats (Q, E)."""
    import torch
    import torch.nn.functional as F

    def lin(key, t):
        return F.linear(t, sd[key + ".weight"], sd[key + ".bias"])

    def ln(key, t):
        return F.layer_norm(t, t.shape[-1:], sd[key + ".weight"], sd[key + ".bias"], 1e-5)

    def mlp(key, t):
        return lin(key + ".3", F.leaky_relu(ln(key + ".1", lin(key + ".0", t)), 0.01))

    ct = "cross_transformer."
    e = x["lss"].shape[-1]
    m, p = WIDTH["heads"], WIDTH["points"]
    h, w = WIDTH["feat"]
    queries = mlp("mlp_lss", x["lss"])
    q = queries[prop_idx]
    vis = visible[prop_idx]
    ref = points[prop_idx][vis]  # (n_vis, 3)
    value = x["context"] + sd[ct + "cams_embeds"][0] + sd[ct + "level_embeds"][0]
    norm = torch.tensor([w, h, depth_bins], dtype=torch.float32)
    for i in range(layers):
        layer = f"{ct}encoder.layers.{i}."
        att = layer + "attentions.0."
        da = att + "deformable_attention."
        v = lin(da + "value_proj", value).view(1, -1, m, e // m)
        qv = q[vis]
        off = torch.cat(
            [
                lin(da + "sampling_offsets", qv).view(-1, m, 1, p, 2),
                lin(da + "sampling_offsets_depth", qv).view(-1, m, 1, p, 1),
            ],
            -1,
        )
        loc = ref[:, None, None, None, :] + off / norm
        a = torch.softmax(lin(da + "attention_weights", qv).view(-1, m, p), -1).view(-1, m, 1, p)
        out = torch_dfa3d(v, x["dist"][None], (WIDTH["feat"],), loc[None], a[None])[0]
        slots = q.new_zeros(q.shape).index_put((vis.nonzero()[:, 0],), out)
        q = ln(layer + "norms.0", lin(att + "output_proj", slots) + q)
        ffn = layer + "ffns.0.layers."
        q = ln(layer + "norms.1", q + lin(ffn + "1", F.relu(lin(ffn + "0.0", q))))
    out = mlp("mlp_prior", queries)  # the official head applies it to the other voxels only: same numbers there
    return out.index_put((prop_idx,), q)


def run_torch(case, head, x, repeats, layers):
    import torch

    from voxdet_jax.ops.voxformer import point_sampling
    from voxdet_jax.porting.torch_state import export_torch_state_dict

    torch.set_num_threads(os.cpu_count() or 1)
    grad = case == "fwdbwd"
    sd = {
        k: torch.from_numpy(np.array(v, np.float32)).requires_grad_(grad)
        for k, v in export_torch_state_dict(head).items()
        if k not in ("vox_coords", "image_grid", "ref_3d")
    }
    e, d = WIDTH["embed"], WIDTH["depth"]
    t = {
        "context": torch.from_numpy(x["context"].reshape(-1, e)).requires_grad_(grad),
        "dist": torch.from_numpy(x["depth"].reshape(-1, d)).requires_grad_(grad),
        "lss": torch.from_numpy(x["lss"].reshape(-1, e)).requires_grad_(grad),
    }
    points, visible = point_sampling(
        head.ref_3d[...], *x["cams"], pc_range=head.pc_range, input_size=head.input_size, d_bound=head.d_bound
    )  # the projection (not timed: a few matmuls, as in the JAX head)
    points = torch.from_numpy(np.array(points)[0, 0])
    visible = torch.from_numpy(np.array(visible)[0, 0])
    prop_idx = torch.from_numpy(np.flatnonzero(x["proposal"].reshape(-1)))
    cot = torch.from_numpy(x["cot"].reshape(-1, e))
    leaves = [*sd.values(), *t.values()]
    result = {}

    def fn():
        if not grad:
            with torch.no_grad():
                result["out"] = torch_head(sd, t, points, visible, prop_idx, d, layers)
            return
        for leaf in leaves:
            leaf.grad = None
        out = torch_head(sd, t, points, visible, prop_idx, d, layers)
        (out * cot).sum().backward()
        result["out"] = out.detach()

    res = measure(fn, repeats)
    return res, result["out"].numpy()


# ---------------------------------------------------------------------------------------------------------------
# JAX


def run_jax(case, head, x, repeats):
    import jax
    import jax.numpy as jnp
    from flax import nnx

    graphdef, params, rest = nnx.split(head, nnx.Param, ...)
    args = [jnp.asarray(x[k]) for k in ("context", "depth", "lss")]
    data = (jnp.asarray(x["proposal"]), tuple(jnp.asarray(c) for c in x["cams"]), jnp.asarray(x["cot"]))

    def forward(params, context, depth, lss, proposal, cams):
        f = nnx.merge(graphdef, params, rest).features(context, depth, lss, proposal, cams)
        return f["vox_feats"], f["capped"]

    if case == "fwd":

        def fn_(params, context, depth, lss, data):
            return forward(params, context, depth, lss, *data[:2])
    else:

        def fn_(params, context, depth, lss, data):
            proposal, cams, cot = data

            def loss(*a):
                out, capped = forward(*a, proposal, cams)
                return jnp.sum(out * cot), (out, capped)

            (_, aux), grads = jax.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True)(params, context, depth, lss)
            return aux, grads

    t0 = time.perf_counter()
    compiled = jax.jit(fn_).lower(params, *args, data).compile()  # the proposal is data, not a constant
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    result = {}

    def fn():
        result["out"] = jax.block_until_ready(compiled(params, *args, data))

    res = measure(fn, repeats)
    res["compile_s"] = round(compile_s, 1)
    if mem is not None:
        res["xla_temp_mb"] = round(mem.temp_size_in_bytes / 2**20, 1)
    out, capped = result["out"] if case == "fwd" else result["out"][0]
    res["capped_path"] = bool(capped)
    return res, np.asarray(out).reshape(-1, WIDTH["embed"])


def cases(
    quick: bool,
    volume=None,
    repeats: int = 3,
    skip_all: bool = False,
    layers: int | None = None,
    which: tuple[str, ...] = CASES,
) -> Iterator[dict]:
    """JSON-able records: per case (fwd, fwdbwd) torch, jax_all, jax_capped (with ratios)."""
    volume = tuple(volume or (QUICK_VOLUME if quick else RELEASED_VOLUME))
    layers = layers or (1 if quick else WIDTH["layers"])
    k = capacity(volume)
    heads = {"jax_all": build(volume, None, layers), "jax_capped": build(volume, k, layers)}
    x = inputs(heads["jax_all"])
    shape = {
        "volume": list(volume),
        "voxels": int(np.prod(volume)),
        "proposals": x["n_proposals"],
        "visible_voxels": x["n_visible_voxels"],
        "max_queries": k,
        **{key: (list(v) if isinstance(v, tuple) else v) for key, v in WIDTH.items()},
        "layers": layers,
    }
    yield {
        "name": "voxformer_env",
        "loadavg_1_5_15": [round(v, 2) for v in os.getloadavg()],
        "cpus": os.cpu_count(),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **shape,
    }
    for case in which:
        ref, ref_out, recs = None, None, {}
        for impl in ("torch", "jax_all", "jax_capped"):
            if impl == "jax_all" and skip_all:
                continue
            try:
                if impl == "torch":
                    res, ref_out = run_torch(case, heads["jax_all"], x, repeats, layers)
                    ref = res
                else:
                    res, out = run_jax(case, heads[impl], x, repeats)
                    res["max_abs_err_vs_torch"] = float(np.max(np.abs(out - ref_out)))
            except Exception as err:  # noqa: BLE001 - a record that says what failed, then the next one
                res = {"error": f"{type(err).__name__}: {err}"}
            rec = {"name": f"voxformer_head_{case}", "impl": impl, "shape": shape, **res}
            if impl != "torch" and ref and "ms" in ref and "ms" in res:
                rec.update(jax_ms=res["ms"], torch_ms=ref["ms"], ratio=round(res["ms"] / ref["ms"], 3))
                if ref.get("peak_rss_mb"):
                    rec.update(torch_peak_rss_mb=ref["peak_rss_mb"])
            if impl == "jax_capped" and "ms" in recs.get("jax_all", {}) and "ms" in res:
                rec["speedup_vs_all"] = round(recs["jax_all"]["ms"] / res["ms"], 2)
            recs[impl] = rec
            yield rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--volume", type=int, nargs=3, default=None, metavar=("X", "Y", "Z"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {','.join(CASES)}")
    ap.add_argument("--layers", type=int, default=None, help="encoder layers (default 3; --quick: 1)")
    ap.add_argument("--skip-all", action="store_true", help="skip the all-voxel path (slow at the released size)")
    args = ap.parse_args(argv)
    if args.repeats < 3:
        ap.error("--repeats must be >= 3")
    which = tuple(c for c in args.cases.split(",") if c)
    if not which or set(which) - set(CASES):
        ap.error(f"--cases must be a subset of {','.join(CASES)}, got {args.cases!r}")
    for rec in cases(args.quick, args.volume, args.repeats, args.skip_all, args.layers, which):
        print(json.dumps(rec), flush=True)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    raise SystemExit(main())
