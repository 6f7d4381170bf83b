"""DFA3D depth-weighted deformable attention: JAX (``impl="vjp"`` / ``"autodiff"``) vs a vectorised torch gather.

Part ``dfa3d`` of ``experiments/bench_camera.py`` (``cases(quick)``); runnable alone:
``python experiments/_bench_camera_dfa3d.py [--quick] [--queries N]``.

Released size (spec §2.6): 262,144 queries (the 128x128x16 voxels), 8 heads of 16 channels (embed 128), 1 level,
8 points, value map 48x160 (S = 7680), 112 depth bins. ``quick``: 1,024 queries, everything else as released.
The op alone is timed (``voxdet_jax.ops.dfa3d.dfa3d_attention``): ``fwd`` = the output; ``fwdbwd`` = value and
gradients of ``sum(out * r)`` (fixed random cotangent ``r``) w.r.t. value, depth distribution, sampling locations
and attention weights. Inputs: value N(0, 1), depth distribution a softmax over the 112 bins, locations
``x, y ~ U(-0.05, 1.05)`` and ``z ~ U(0, 1)`` (a few points off the map, as with real offsets), attention weights a
softmax over the 8 points.

torch reference (``torch_dfa3d`` below, float32, autograd backward): the same maths written with gathers,
vectorised over all queries / heads / points, one pass per bilinear corner: per corner the pixel index, the two
depth taps gathered from the flattened distribution, the combined weight ``A * bilinear * score``, the value rows
gathered (``index_select``; the scalars with ``torch.take``) as ``(B, Q, heads, P, d)`` and reduced over the points. It is checked against the JAX op before timing.

Measurement: medians of ``repeats`` (>= 3) wall-clock runs after one warm-up (compile) run; ``cpu_s`` = median
process CPU time. Memory: ``peak_rss_mb`` = peak RSS (sampled every 1 ms) during the timed runs minus the RSS just
before them; for JAX also ``xla_temp_mb`` = ``compiled.memory_analysis().temp_size_in_bytes`` (XLA's peak of
intermediate buffers, inputs and outputs excluded). In full mode every (case, impl) runs in its own subprocess
so that peaks are clean; ``cpu_ratio`` = JAX / torch CPU-time median (on a shared machine far steadier than
the wall-clock ``ratio``). ``quick`` runs torch and ``jax_vjp`` in-process (a smoke test; its RSS deltas are
allocator noise at that size). ``ratio`` = JAX / torch wall median,
``mem_ratio`` = JAX / torch peak RSS delta.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from bench_ops import measure as _measure  # experiments/ is on sys.path: run as a script or by bench_camera.py

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

RELEASED = dict(queries=262_144, heads=8, dims=16, points=8, shapes=((48, 160),), depth=112)
QUICK_QUERIES = 1_024
IMPLS = ("torch", "jax_vjp", "jax_autodiff")
CASES = ("fwd", "fwdbwd")


def measure(fn, repeats: int) -> dict:
    """``bench_ops.measure`` (one warm-up / compile run, then ``repeats``), times in ms."""
    res = _measure(fn, warmup=1, repeats=repeats)
    return {
        "ms": round(1e3 * res.pop("median_s"), 1),
        "min_ms": round(1e3 * res.pop("min_s"), 1),
        **{k: round(v, 3) if isinstance(v, float) else v for k, v in res.items()},
    }


def inputs(queries: int, seed: int = 0) -> dict[str, np.ndarray]:
    r = RELEASED
    rng = np.random.default_rng(seed)
    s = sum(h * w for h, w in r["shapes"])
    levels = len(r["shapes"])
    value = rng.standard_normal((1, s, r["heads"], r["dims"]), dtype=np.float32)
    logits = rng.standard_normal((1, s, r["depth"]), dtype=np.float32)
    dist = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    shape = (1, queries, r["heads"], levels, r["points"])
    loc = np.stack(
        [rng.uniform(-0.05, 1.05, shape), rng.uniform(-0.05, 1.05, shape), rng.uniform(0.0, 1.0, shape)], -1
    ).astype(np.float32)
    a = rng.standard_normal(shape, dtype=np.float32)
    attn = (np.exp(a) / np.exp(a).sum(-1, keepdims=True)).astype(np.float32)
    cot = rng.standard_normal((1, queries, r["heads"] * r["dims"]), dtype=np.float32)
    return {"value": value, "dist": dist.astype(np.float32), "loc": loc, "attn": attn, "cot": cot}


# ---------------------------------------------------------------------------------------------------------------
# torch reference


def torch_dfa3d(value, dist, shapes, loc, attn):
    """The DFA3D kernels' maths in vectorised torch (gathers, one pass per bilinear corner); autograd backward.

    value (B, S, M, d), dist (B, S, D), loc (B, Q, M, L, P, 3), attn (B, Q, M, L, P) -> (B, Q, M * d).
    """
    import torch

    b, s, m, c = value.shape
    depth = dist.shape[-1]
    q = loc.shape[1]
    vflat = value.reshape(b * s * m, c)
    dflat = dist.reshape(-1)
    bidx = (torch.arange(b) * s).view(b, 1, 1, 1)
    heads = torch.arange(m).view(1, 1, m, 1)
    out = value.new_zeros(b, q, m, c)
    start = 0
    for li, (hs, ws) in enumerate(shapes):
        x, y, z = loc[:, :, :, li, :, 0], loc[:, :, :, li, :, 1], loc[:, :, :, li, :, 2]
        h, w, d = y * hs - 0.5, x * ws - 0.5, z * depth - 0.5
        valid = (h > -1) & (h < hs) & (w > -1) & (w < ws) & (d > -1) & (d < depth)
        h0, w0, d0 = h.detach().floor(), w.detach().floor(), d.detach().floor()
        lh, lw, ld = h - h0, w - w0, d - d0
        a = attn[:, :, :, li]
        for dh, dw in ((0, 0), (0, 1), (1, 1), (1, 0)):
            hc, wc = h0 + dh, w0 + dw
            ok = valid & (hc >= 0) & (hc <= hs - 1) & (wc >= 0) & (wc <= ws - 1)
            pix = (hc.clamp(0, hs - 1) * ws + wc.clamp(0, ws - 1)).long() + start + bidx  # (B, Q, M, P)
            lo = torch.take(dflat, pix * depth + d0.clamp(0, depth - 1).long())
            hi = torch.take(dflat, pix * depth + (d0 + 1).clamp(0, depth - 1).long())
            lo = torch.where(ok & (d0 >= 0), lo, 0.0)
            hi = torch.where(ok & (d0 + 1 <= depth - 1), hi, 0.0)
            score = (1 - ld) * lo + ld * hi
            bil = (lh if dh else 1 - lh) * (lw if dw else 1 - lw)
            wgt = torch.where(ok, a * bil * score, 0.0)
            idx = pix * m + heads
            rows = vflat.index_select(0, idx.reshape(-1)).view(*idx.shape, c)  # (B, Q, M, P, d)
            out = out + torch.einsum("bqmp,bqmpc->bqmc", wgt, rows)
        start += hs * ws
    return out.reshape(b, q, m * c)


def run_torch(case: str, x: dict, repeats: int) -> tuple[dict, np.ndarray]:
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    shapes = RELEASED["shapes"]
    t = {k: torch.from_numpy(v) for k, v in x.items()}
    leaves = [t[k].clone().requires_grad_(case == "fwdbwd") for k in ("value", "dist", "loc", "attn")]
    result = {}

    def fn():
        if case == "fwd":
            with torch.no_grad():
                result["out"] = torch_dfa3d(leaves[0], leaves[1], shapes, leaves[2], leaves[3])
        else:
            for leaf in leaves:
                leaf.grad = None
            out = torch_dfa3d(leaves[0], leaves[1], shapes, leaves[2], leaves[3])
            (out * t["cot"]).sum().backward()
            result["out"] = out.detach()

    res = measure(fn, repeats)
    return res, result["out"].numpy()


# ---------------------------------------------------------------------------------------------------------------
# JAX


def run_jax(case: str, impl: str, x: dict, repeats: int) -> tuple[dict, np.ndarray]:
    import jax
    import jax.numpy as jnp

    from voxdet_jax.ops.dfa3d import dfa3d_attention

    shapes = RELEASED["shapes"]
    args = [jnp.asarray(x[k]) for k in ("value", "dist", "loc", "attn")]
    cot = jnp.asarray(x["cot"])

    def op(v, d, lo, a):
        return dfa3d_attention(v, d, shapes, lo, a, impl=impl)

    if case == "fwd":
        f = jax.jit(op)
    else:

        def f_(v, d, lo, a):
            out, pull = jax.vjp(op, v, d, lo, a)
            return out, pull(cot)

        f = jax.jit(f_)
    compiled = f.lower(*args).compile()
    mem = compiled.memory_analysis()
    result = {}

    def fn():
        result["out"] = jax.block_until_ready(compiled(*args))

    res = measure(fn, repeats)
    if mem is not None:
        res["xla_temp_mb"] = round(mem.temp_size_in_bytes / 2**20, 1)
    out = result["out"] if case == "fwd" else result["out"][0]
    return res, np.asarray(out)


def run_one(case: str, impl: str, queries: int, repeats: int, check: bool, ref_out=None) -> tuple[dict, np.ndarray]:
    x = inputs(queries)
    if impl == "torch":
        res, out = run_torch(case, x, repeats)
    else:
        res, out = run_jax(case, impl[len("jax_") :], x, repeats)
    if ref_out is not None:
        res["max_abs_err_vs_torch"] = float(np.max(np.abs(out - ref_out)))
    elif check:  # the implementations agree (on the first 1024 queries, against the JAX op)
        import jax

        from voxdet_jax.ops.dfa3d import dfa3d_attention

        n = min(1024, queries)
        with jax.default_matmul_precision("highest"):
            want = np.asarray(
                dfa3d_attention(x["value"], x["dist"], RELEASED["shapes"], x["loc"][:, :n], x["attn"][:, :n])
            )
        res["max_abs_err_vs_jax"] = float(np.max(np.abs(out[:, :n] - want)))
    return res, out


def _record(case, impl, queries, res, ref):
    r = RELEASED
    rec = {
        "name": f"dfa3d_{case}",
        "impl": impl,
        "shape": {
            "queries": queries,
            "heads": r["heads"],
            "head_dims": r["dims"],
            "points": r["points"],
            "levels": len(r["shapes"]),
            "value_map": list(r["shapes"][0]),
            "depth_bins": r["depth"],
        },
        **res,
    }
    if impl != "torch" and ref and "ms" in res and "ms" in ref:
        rec["jax_ms"] = res["ms"]
        rec["torch_ms"] = ref["ms"]
        rec["ratio"] = round(res["ms"] / ref["ms"], 3)
        if ref.get("cpu_s"):
            rec["cpu_ratio"] = round(res["cpu_s"] / ref["cpu_s"], 3)
        if ref.get("peak_rss_mb"):
            rec["torch_peak_rss_mb"] = ref["peak_rss_mb"]
            rec["mem_ratio"] = round(res["peak_rss_mb"] / ref["peak_rss_mb"], 3)
    return rec


def cases(quick: bool, queries: int | None = None, repeats: int = 3) -> Iterator[dict]:
    """JSON-able records: per case (fwd, fwdbwd) torch first, then the JAX implementations with their ratios."""
    queries = queries or (QUICK_QUERIES if quick else RELEASED["queries"])
    yield {
        "name": "dfa3d_env",
        "loadavg_1_5_15": [round(v, 2) for v in os.getloadavg()],
        "cpus": os.cpu_count(),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "queries": queries,
        "isolated_subprocesses": not quick,
    }
    for case in CASES:
        ref, ref_out = None, None
        for impl in IMPLS[:2] if quick else IMPLS:  # quick (smoke test): torch and the default JAX impl
            if quick:  # in-process; the JAX outputs are checked against torch's
                try:
                    res, out = run_one(case, impl, queries, repeats, check=False, ref_out=ref_out)
                    ref_out = out if impl == "torch" else ref_out
                except Exception as err:  # noqa: BLE001 - a record that says what failed, then the next case
                    res = {"error": f"{type(err).__name__}: {err}"}
            else:
                cmd = [sys.executable, str(Path(__file__).resolve()), "--one", case, impl]
                cmd += ["--queries", str(queries), "--repeats", str(repeats)]
                env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
                proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
                if proc.returncode:
                    tail = proc.stderr.strip().splitlines()[-1:] or [f"exit {proc.returncode}"]
                    res = {"error": tail[0]}
                else:
                    res = json.loads(proc.stdout.strip().splitlines()[-1])
            if impl == "torch":
                ref = res
            yield _record(case, impl, queries, res, ref)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--queries", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--one", nargs=2, metavar=("CASE", "IMPL"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.repeats < 3:
        ap.error("--repeats must be >= 3")
    if args.one:
        q = args.queries or RELEASED["queries"]
        res, _ = run_one(args.one[0], args.one[1], q, args.repeats, check=args.one[1] == "torch")
        print(json.dumps(res))
        return 0
    for rec in cases(args.quick, args.queries, args.repeats):
        print(json.dumps(rec), flush=True)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    raise SystemExit(main())
