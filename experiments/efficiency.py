"""Parameters and inference time per module of VoxDet-L at the released size (the paper's efficiency table).

Builds the released ``voxdet_l_semantickitti`` model (22,084,900 parameters with the aux head), puts it in eval
mode and times, each jitted on its own with the previous module's real output as input:

* ``lidar_tokenizer`` (LidarEncoder: per-point MLP + scatter-max, ``--points`` points -> (1,128,128,16,128)),
* ``voxel_backbone`` (ResNet3D, BatchNorm), ``voxel_neck`` (GeneralizedLSSFPN),
* ``occ_encoder.backbone`` (ResNet3D, GroupNorm), ``occ_encoder.sdfpn`` (SpatiallyDecoupledFPN with the TPV SVE),
* ``pts_bbox_head`` (VoxDetHead: regression, 4 offset-guided aggregation layers, classification, upsampling to
  (1,256,256,32,20)), ``pts_bbox_head_aux`` (OccHead, training only),
* ``model`` -- the whole eval forward in one jit (what inference costs; less than the sum of the parts when XLA
  fuses across module boundaries).

Each line: params, compile seconds, median / min / max of ``--repeats`` steady-state runs; then a JSON summary,
a markdown table and a bar chart in ``experiments/results/efficiency.{json,md,png}``. There is no torch column:
the released torch model needs spconv/mmcv builds that are not installable here (the torch *head* reference of
issue 4, ~6.6 s forward on this CPU, is quoted in the markdown for orientation only, not measured in this run).

Usage: ``python experiments/efficiency.py [--repeats 3] [--points 120000]``. Runtime: ~5-10 min on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

HUGETLB = "glibc.malloc.hugetlb=1"


def _timed(fn, *args, repeats: int):
    import jax

    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return out, compile_s, times


def _jit_module(module, method=None):
    """``jax.jit`` of a bound NNX module call with its state as an argument (no retracing per call)."""
    import jax
    from flax import nnx

    gdef, state = nnx.split(module)

    def call(state, *args):
        m = nnx.merge(gdef, state)
        return (getattr(m, method) if method else m)(*args)

    fn = jax.jit(call)
    return lambda *args: fn(state, *args)


def random_points(cfg, n: int, seed: int = 0):
    """``n`` random points in the point-cloud range: ``(points (1,n,6), grid_ind (1,n,3), mask (1,n))``."""
    import numpy as np

    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(cfg.point_cloud_range[:3]), np.asarray(cfg.point_cloud_range[3:])
    xyz = rng.uniform(lo, hi, size=(n, 3)).astype(np.float32)
    fs = np.asarray(cfg.feature_shape)
    cell = (hi - lo) / fs
    ind = np.clip(np.floor((xyz - lo) / cell), 0, fs - 1).astype(np.int32)
    centre = (ind + 0.5) * cell + lo
    feats = np.concatenate([xyz - centre, xyz[:, :2], rng.uniform(0, 1, (n, 1))], axis=1).astype(np.float32)
    return feats[None], ind[None], np.ones((1, n), bool)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--points", type=int, default=120_000)
    p.add_argument("--preset", default="voxdet_l_semantickitti")
    p.add_argument("--out", default=None, help="results directory (default: experiments/results)")
    p.add_argument("--no-hugetlb", action="store_true", help="do not re-execute with " + HUGETLB)
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    if not args.no_hugetlb and HUGETLB not in os.environ.get("GLIBC_TUNABLES", ""):
        env = dict(os.environ, GLIBC_TUNABLES=":".join(filter(None, [os.environ.get("GLIBC_TUNABLES"), HUGETLB])))
        os.execve(sys.executable, [sys.executable, *sys.argv], env)

    import _study as study

    from voxdet_jax.configs import get_model_config
    from voxdet_jax.models import build_model
    from voxdet_jax.nn.layers import count_params

    t_all = time.time()
    cfg = get_model_config(args.preset)
    model = build_model(cfg, seed=0)
    model.eval()
    total = count_params(model)
    points, grid_ind, mask = random_points(cfg, args.points)
    enc = model.occ_encoder_backbone.local_aggregator
    rows = []

    def record(name, module, fn, *inputs):
        out, compile_s, times = _timed(fn, *inputs, repeats=args.repeats)
        row = {
            "module": name,
            "params": count_params(module) if module is not None else 0,
            "compile_s": round(compile_s, 3),
            "median_s": round(statistics.median(times), 4),
            "min_s": round(min(times), 4),
            "max_s": round(max(times), 4),
            "repeats": args.repeats,
        }
        rows.append(row)
        study.log(f"{name}: {row}")
        return out

    x = record("lidar_tokenizer", model.lidar_tokenizer, _jit_module(model.lidar_tokenizer), points, grid_ind, mask)
    levels = record("voxel_backbone", model.voxel_backbone, _jit_module(model.voxel_backbone), x)
    feats = record("voxel_neck", model.voxel_neck, _jit_module(model.voxel_neck), levels)[0]
    enc_levels = record(
        "occ_encoder.backbone", enc.local_encoder_backbone, _jit_module(enc.local_encoder_backbone), feats
    )
    cls, reg = record("occ_encoder.sdfpn", enc.local_encoder_neck, _jit_module(enc.local_encoder_neck), enc_levels)
    del enc_levels, levels, x
    record("pts_bbox_head", model.pts_bbox_head, _jit_module(model.pts_bbox_head), cls[0], reg[0])
    del cls, reg
    if model.pts_bbox_head_aux is not None:
        record("pts_bbox_head_aux", model.pts_bbox_head_aux, _jit_module(model.pts_bbox_head_aux), feats)
    del feats
    record("model (eval forward)", None, _jit_module(model), points, grid_ind, mask)
    rows[-1]["params"] = total

    fields = {"preset": args.preset, "points": args.points, "total_params": total, "rows": rows}
    payload = study.finish("efficiency", t_all, fields, markdown, lambda p: figure(p["rows"]), args.out)
    return payload


def markdown(payload: dict) -> str:
    rows = payload["rows"]
    parts = [r for r in rows if not r["module"].startswith("model") and r["module"] != "pts_bbox_head_aux"]
    lines = [
        f"# Efficiency of VoxDet-L (`{payload['preset']}`) per module, eval mode, batch 1",
        "",
        f"`{payload['command']}` — {payload['runtime_s'] / 60:.1f} min; JAX {payload['environment']['jax']} on "
        f"{payload['environment']['cpu_count']} CPU cores ({payload['environment']['backend']}), "
        f"GLIBC_TUNABLES={payload['environment']['glibc_tunables'] or '(unset)'}, {payload['points']:,} random "
        f"points, median of {rows[0]['repeats']} runs after compilation. Total parameters "
        f"{payload['total_params']:,}"
        + (" (the released 22,084,900 with the aux head)." if payload["preset"] == "voxdet_l_semantickitti" else "."),
        "",
        "| module | params | compile (s) | inference median (s) | min–max (s) |",
        "|---|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['module']} | {r['params']:,} | {r['compile_s']:.1f} | {r['median_s']:.3f} | "
            f"{r['min_s']:.3f}–{r['max_s']:.3f} |"
        )
    s = sum(r["median_s"] for r in parts)
    lines += [
        "",
        f"Sum of the inference modules (aux head excluded, it only runs in training): {s:.2f} s; the whole model in "
        f"one jit: {rows[-1]['median_s']:.2f} s. For orientation only (not measured in this run): the released torch "
        "VoxDetHead forward takes ~6.6 s on this CPU (issue 4). The paper's efficiency table is measured on a GPU; "
        "these CPU numbers show where the time goes (the 3-D ResNets and the full-resolution head), not GPU "
        "latency.",
        "",
    ]
    return "\n".join(lines)


def figure(rows: list[dict]):
    import _study as study

    fig, axes = study.new_figure(2, (11, 3.8))
    names = [r["module"] for r in rows]
    axes[0].barh(names, [r["params"] / 1e6 for r in rows], color="#8172b2")
    axes[0].set_xlabel("parameters (M)")
    axes[1].barh(names, [r["median_s"] for r in rows], color="#c44e52")
    axes[1].set_xlabel("inference time, CPU (s, median)")
    for ax in axes:
        ax.invert_yaxis()
        ax.grid(axis="x", alpha=0.3)
    axes[1].set_yticks([])
    fig.suptitle("VoxDet-L at the released size: parameters and CPU inference time per module")
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
