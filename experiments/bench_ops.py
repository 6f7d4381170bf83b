"""Benchmark of the core ops against torch, side by side in one run; prints JSON lines.

Cases (issue 3), float32, CPU unless JAX finds an accelerator:

* ``deform_fwd`` / ``deform_fwdbwd``: ``deform_conv2d`` at x (1, 128, 128, 128) [B, H, W, C], 3x3, 128 -> 128,
  padding 1, 18 offset channels (offsets N(0, 2^2)). References:
  - ``torchvision`` live, only if torchvision is importable (it is not in this venv);
  - ``torchvision_stated``: the figures the issue gives for torchvision on this CPU (0.34 s forward, 2.7 s
    forward+backward), NOT measured here;
  - ``torch_im2col``: a live torch implementation of DCNv1 by bilinear gather (im2col style, channel-last rows,
    autograd backward), checked against the official fixture before timing.
  JAX variants: ``impl="vjp"`` (blocked, hand-written backward; the default) and ``impl="autodiff"``.
* ``grid_sample``: trilinear ``grid_sample`` forward+backward (grads w.r.t. input and grids) of x (1, 64, 64, 8,
  128) [B, X, Y, Z, C] at 6 grids of (1, 64, 64, 8, 3) (the head's aggregation size), zeros padding,
  align_corners=False, vs ``torch.nn.functional.grid_sample`` (6 calls each). Uses ``voxdet_jax.ops.sampling``;
  skipped with a JSON line saying so if that module is not there yet.
* ``official_sampler``: the head's key/value sampling, ``sample_directions(f, offsets, sampler="official")`` at
  f (1, 64, 64, 8, 128) and sigmoid offsets (1, 64, 64, 8, 6), forward+backward (grads w.r.t. f and the
  offsets): ``jax_separable`` (the default impl: fixed axes as matmuls, 2-4 tap gather) and ``jax_grid_sample``
  (the literal 8-tap grid_sample on the released grids) vs torch (``generate_grid`` + 6 ``F.grid_sample`` calls,
  ``experiments/_torch_head.py``).
* ``tpv``: ``tpv_project`` forward+backward at (1, 128, 128, 16, 128) vs a torch port of the official
  ``DensePooling`` (channel-first, as released).

Forward+backward means: value and gradients of ``sum(out * r)`` with a fixed random cotangent ``r`` (so no
framework can exploit an all-ones cotangent), w.r.t. every differentiable input (and the weight).

Each (case, implementation) runs in its own subprocess so that peak memory is clean: ``peak_rss_mb`` is the
peak resident set size sampled every 1 ms during the timed runs minus the RSS just before them (inputs allocated,
warm-up/compile done); ``maxrss_mb`` is the process's lifetime peak RSS. Times: median (and min) wall-clock of
``--repeats`` (>= 5) runs after ``--warmup`` runs; ``cpu_s`` is the median process CPU time (all threads) of a run,
which is far less sensitive than wall time to other processes sharing the CPUs. ``ratio_vs_live_ref`` = wall
median / the live reference's wall median in the same run, ``cpu_ratio_vs_live_ref`` the same for CPU time.

Usage: ``python experiments/bench_ops.py [--cases deform_fwd,deform_fwdbwd,grid_sample,official_sampler,tpv]
[--repeats 7]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import threading
import time

import numpy as np

STATED_TORCHVISION = {"deform_fwd": 0.34, "deform_fwdbwd": 2.7}
CASES = ("deform_fwd", "deform_fwdbwd", "grid_sample", "official_sampler", "tpv")


# --------------------------------------------------------------------------------------------------------------------
# measurement helpers


class RssSampler:
    """Samples this process's RSS every ``interval`` seconds in a thread; ``peak`` in bytes."""

    def __init__(self, interval: float = 0.001):
        import psutil

        self._proc = psutil.Process()
        self.interval = interval
        self.base = self._proc.memory_info().rss
        self.peak = self.base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self._proc.memory_info().rss)
            time.sleep(self.interval)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._proc.memory_info().rss)


def measure(fn, warmup: int, repeats: int) -> dict:
    """Run ``fn`` (which must block until its result is ready) ``warmup`` then ``repeats`` times."""
    for _ in range(warmup):
        fn()
    times, cpu = [], []
    with RssSampler() as rss:
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return {
        "median_s": float(np.median(times)),
        "min_s": float(np.min(times)),
        "cpu_s": float(np.median(cpu)),
        "runs": repeats,
        "peak_rss_mb": round((rss.peak - rss.base) / 2**20, 1),
        "maxrss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def _jax_setup():
    import jax

    jax.config.update("jax_default_matmul_precision", "highest")
    return jax


# --------------------------------------------------------------------------------------------------------------------
# deformable convolution


def deform_inputs(seed: int = 0):
    rng = np.random.default_rng(seed)
    B, H, W, C, Co, k = 1, 128, 128, 128, 128, 3
    x = rng.standard_normal((B, H, W, C), np.float32)
    off = (2.0 * rng.standard_normal((B, H, W, 2 * k * k))).astype(np.float32)
    w = (rng.standard_normal((k, k, C, Co)) / np.sqrt(k * k * C)).astype(np.float32)  # HWIO
    r = rng.standard_normal((B, H, W, Co)).astype(np.float32)
    return x, off, w, r


def torch_deform_conv2d_im2col(x, offset, weight, bias=None, mask=None, stride=1, padding=0, dilation=1):
    """DCNv1/v2 in plain torch by bilinear gather (torchvision semantics, one offset group, groups=1).

    x (N, C, H, W), offset (N, 2K, Ho, Wo) [dy, dx per tap], weight (Cout, C, kh, kw), mask (N, K, Ho, Wo).
    Corner rows are gathered from the image as channel-last rows, combined into an im2col tensor and contracted
    with one matmul; torch autograd does the backward (index -> index_put/scatter-add).
    """
    import torch

    st = (stride, stride) if isinstance(stride, int) else tuple(stride)
    pd = (padding, padding) if isinstance(padding, int) else tuple(padding)
    dl = (dilation, dilation) if isinstance(dilation, int) else tuple(dilation)
    N, C, H, W = x.shape
    Cout, _, kh, kw = weight.shape
    K = kh * kw
    Ho, Wo = offset.shape[2], offset.shape[3]
    dev, dt = x.device, x.dtype
    ki = torch.arange(kh, device=dev).repeat_interleave(kw)
    kj = torch.arange(kw, device=dev).repeat(kh)
    by = (torch.arange(Ho, device=dev)[:, None] * st[0] - pd[0] + ki[None] * dl[0]).to(dt)  # (Ho, K)
    bx = (torch.arange(Wo, device=dev)[:, None] * st[1] - pd[1] + kj[None] * dl[1]).to(dt)  # (Wo, K)
    off = offset.permute(0, 2, 3, 1).reshape(N, Ho, Wo, K, 2)
    py = by[None, :, None, :] + off[..., 0]
    px = bx[None, None, :, :] + off[..., 1]
    y0 = torch.floor(py)
    x0 = torch.floor(px)
    ly, lx = py - y0, px - x0
    y0 = y0.clamp(-2, H).long()
    x0 = x0.clamp(-2, W).long()
    xf = x.permute(0, 2, 3, 1).reshape(N * H * W, C)
    bidx = torch.arange(N, device=dev)[:, None, None, None]
    m = None if mask is None else mask.permute(0, 2, 3, 1)
    cols = 0
    for cy, cx in ((0, 0), (0, 1), (1, 0), (1, 1)):
        yy, xx = y0 + cy, x0 + cx
        ok = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
        rows = (bidx * H + yy.clamp(0, H - 1)) * W + xx.clamp(0, W - 1)
        wgt = (ly if cy else 1 - ly) * (lx if cx else 1 - lx) * ok.to(dt)
        if m is not None:
            wgt = wgt * m
        cols = cols + wgt[..., None] * torch.index_select(xf, 0, rows.reshape(-1)).reshape(N, Ho, Wo, K, C)
    wmat = weight.permute(2, 3, 1, 0).reshape(K * C, Cout)
    out = cols.reshape(N * Ho * Wo, K * C) @ wmat
    out = out.reshape(N, Ho, Wo, Cout).permute(0, 3, 1, 2)
    if bias is not None:
        out = out + bias[None, :, None, None]
    return out


def check_torch_im2col() -> float:
    """Max |torch_im2col - torchvision| over the official fixture (cases a, b, c), or nan if it is missing."""
    import torch

    path = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "fixtures", "torch_official")
    path = os.environ.get("VOXDET_FIXTURES", path)
    f = os.path.join(path, "deform_conv2d.npz")
    if not os.path.exists(f):
        return float("nan")
    z = np.load(f)
    meta = json.loads(str(z["meta_json"]))
    err = 0.0
    for case in "abc":
        m = meta[case]
        t = lambda k, c=case: torch.from_numpy(z[f"{c}/{k}"]) if f"{c}/{k}" in z.files else None  # noqa: E731
        y = torch_deform_conv2d_im2col(
            t("in/input"),
            t("in/offset"),
            t("in/weight"),
            t("in/bias"),
            t("in/mask"),
            m["stride"],
            m["padding"],
            m["dilation"],
        )
        err = max(err, float((y - t("out/y")).abs().max()))
    return err


def run_deform(case: str, impl: str, warmup: int, repeats: int) -> dict:
    x, off, w, r = deform_inputs()
    bwd = case == "deform_fwdbwd"
    info: dict = {}
    if impl.startswith("jax"):
        jax = _jax_setup()
        import jax.numpy as jnp

        from voxdet_jax.ops.deform import deform_conv2d

        kind = "vjp" if impl == "jax_vjp" else "autodiff"
        xj, oj, wj, rj = (jnp.asarray(a) for a in (x, off, w, r))

        def loss(x, o, w):
            return jnp.sum(deform_conv2d(x, o, w, padding=1, impl=kind) * rj)

        f = (
            jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
            if bwd
            else jax.jit(lambda x, o, w: deform_conv2d(x, o, w, padding=1, impl=kind))
        )
        fn = lambda: jax.block_until_ready(f(xj, oj, wj))  # noqa: E731
        info["device"] = str(jax.devices()[0])
    else:
        import torch

        torch.manual_seed(0)
        xt = torch.from_numpy(x.transpose(0, 3, 1, 2).copy()).requires_grad_(bwd)
        ot = torch.from_numpy(off.transpose(0, 3, 1, 2).copy()).requires_grad_(bwd)
        wt = torch.from_numpy(w.transpose(3, 2, 0, 1).copy()).requires_grad_(bwd)
        rt = torch.from_numpy(r.transpose(0, 3, 1, 2).copy())
        if impl == "torchvision":
            from torchvision.ops import deform_conv2d as tv

            op = lambda: tv(xt, ot, wt, padding=(1, 1))  # noqa: E731
        else:
            info["fixture_max_abs_err_vs_torchvision"] = check_torch_im2col()
            op = lambda: torch_deform_conv2d_im2col(xt, ot, wt, padding=1)  # noqa: E731

        def fn():
            if bwd:
                for t in (xt, ot, wt):
                    t.grad = None
                (op() * rt).sum().backward()
            else:
                with torch.no_grad():
                    op()

        info["torch_threads"] = torch.get_num_threads()
    res = measure(fn, warmup, repeats)
    res.update(info)
    return res


# --------------------------------------------------------------------------------------------------------------------
# grid_sample


def grid_inputs(seed: int = 1):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((1, 64, 64, 8, 128), np.float32)  # (B, X, Y, Z, C)
    grids = rng.uniform(-1.05, 1.05, (6, 1, 64, 64, 8, 3)).astype(np.float32)
    r = rng.standard_normal((6, 1, 64, 64, 8, 128)).astype(np.float32)
    return x, grids, r


def run_grid_sample(impl: str, warmup: int, repeats: int) -> dict:
    x, grids, r = grid_inputs()
    info: dict = {}
    if impl == "jax":
        jax = _jax_setup()
        import jax.numpy as jnp

        from voxdet_jax.ops.sampling import grid_sample

        xj, gj, rj = jnp.asarray(x), jnp.asarray(grids), jnp.asarray(r)

        def loss(x, g):
            tot = 0.0
            for d in range(6):
                s = grid_sample(x, g[d], mode="bilinear", padding_mode="zeros", align_corners=False)
                tot = tot + jnp.sum(s * rj[d])
            return tot

        f = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
        fn = lambda: jax.block_until_ready(f(xj, gj))  # noqa: E731
        info["device"] = str(jax.devices()[0])
    else:
        import torch
        import torch.nn.functional as F

        xt = torch.from_numpy(x.transpose(0, 4, 1, 2, 3).copy()).requires_grad_(True)  # (N, C, X, Y, Z)
        gt = torch.from_numpy(grids).requires_grad_(True)
        rt = torch.from_numpy(r.transpose(0, 1, 5, 2, 3, 4).copy())

        def fn():
            xt.grad = None
            gt.grad = None
            tot = 0.0
            for d in range(6):
                s = F.grid_sample(xt, gt[d], mode="bilinear", padding_mode="zeros", align_corners=False)
                tot = tot + (s * rt[d]).sum()
            tot.backward()

        info["torch_threads"] = torch.get_num_threads()
    res = measure(fn, warmup, repeats)
    res.update(info)
    return res


# --------------------------------------------------------------------------------------------------------------------
# official sampler (the head's direction sampling)


def sampler_inputs(seed: int = 3):
    rng = np.random.default_rng(seed)
    f = rng.standard_normal((1, 64, 64, 8, 128), np.float32)  # (B, X, Y, Z, C)
    off = (1.0 / (1.0 + np.exp(-rng.standard_normal((1, 64, 64, 8, 6))))).astype(np.float32)
    r = rng.standard_normal((1, 6, 64, 64, 8, 128)).astype(np.float32)
    return f, off, r


def run_official_sampler(impl: str, warmup: int, repeats: int) -> dict:
    f, off, r = sampler_inputs()
    info: dict = {}
    if impl.startswith("jax"):
        jax = _jax_setup()
        import jax.numpy as jnp

        from voxdet_jax.ops.aggregation import sample_directions

        fj, oj, rj = jnp.asarray(f), jnp.asarray(off), jnp.asarray(r)
        which = impl.split("_", 1)[1]

        def loss(f, o):
            return jnp.sum(sample_directions(f, o, sampler="official", impl=which) * rj)

        g = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
        fn = lambda: jax.block_until_ready(g(fj, oj))  # noqa: E731
        info["device"] = str(jax.devices()[0])
    else:
        import torch
        import torch.nn.functional as F

        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from _torch_head import generate_grid

        ft = torch.from_numpy(f.transpose(0, 4, 1, 2, 3).copy()).requires_grad_(True)  # (N, C, X, Y, Z)
        ot = torch.from_numpy(off.transpose(0, 4, 1, 2, 3).copy()).requires_grad_(True)  # (N, 6, X, Y, Z)
        rt = torch.from_numpy(r.transpose(0, 1, 5, 2, 3, 4).copy())  # (N, 6, C, X, Y, Z)

        def fn():
            ft.grad = None
            ot.grad = None
            grids = generate_grid(ot)
            tot = 0.0
            for d in range(6):
                s = F.grid_sample(ft, grids[d], mode="bilinear", padding_mode="zeros", align_corners=False)
                tot = tot + (s * rt[:, d]).sum()
            tot.backward()

        info["torch_threads"] = torch.get_num_threads()
    res = measure(fn, warmup, repeats)
    res.update(info)
    return res


# --------------------------------------------------------------------------------------------------------------------
# TPV projection


def tpv_inputs(seed: int = 2):
    rng = np.random.default_rng(seed)
    B, X, Y, Z, C = 1, 128, 128, 16, 128
    x = rng.standard_normal((B, X, Y, Z, C), np.float32)
    w = rng.standard_normal((B, X, Y, Z, 3), np.float32)
    rxy = rng.standard_normal((B, X, Y, C), np.float32)
    ryz = rng.standard_normal((B, Y, Z, C), np.float32)
    rzx = rng.standard_normal((B, X, Z, C), np.float32)
    return x, w, (rxy, ryz, rzx)


def torch_dense_pooling(x, weights):
    """Port of the official ``DensePooling.forward``: x (N, C, X, Y, Z), weights (N, 3, X, Y, Z)."""
    import torch.nn.functional as F

    feat_xy = (F.softmax(weights[:, 0:1], dim=4) * x).sum(dim=4)
    feat_yz = (F.softmax(weights[:, 1:2], dim=2) * x).sum(dim=2)
    feat_zx = (F.softmax(weights[:, 2:3], dim=3) * x).sum(dim=3)
    return feat_xy, feat_yz, feat_zx


def run_tpv(impl: str, warmup: int, repeats: int) -> dict:
    x, w, rs = tpv_inputs()
    info: dict = {}
    if impl == "jax":
        jax = _jax_setup()
        import jax.numpy as jnp

        from voxdet_jax.ops.tpv import tpv_project

        xj, wj = jnp.asarray(x), jnp.asarray(w)
        rj = [jnp.asarray(a) for a in rs]

        def loss(x, w):
            xy, yz, zx = tpv_project(x, w)
            return jnp.sum(xy * rj[0]) + jnp.sum(yz * rj[1]) + jnp.sum(zx * rj[2])

        f = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
        fn = lambda: jax.block_until_ready(f(xj, wj))  # noqa: E731
        info["device"] = str(jax.devices()[0])
    else:
        import torch

        xt = torch.from_numpy(x.transpose(0, 4, 1, 2, 3).copy()).requires_grad_(True)
        wt = torch.from_numpy(w.transpose(0, 4, 1, 2, 3).copy()).requires_grad_(True)
        rt = [torch.from_numpy(a.transpose(0, 3, 1, 2).copy()) for a in rs]

        def fn():
            xt.grad = None
            wt.grad = None
            xy, yz, zx = torch_dense_pooling(xt, wt)
            ((xy * rt[0]).sum() + (yz * rt[1]).sum() + (zx * rt[2]).sum()).backward()

        info["torch_threads"] = torch.get_num_threads()
    res = measure(fn, warmup, repeats)
    res.update(info)
    return res


# --------------------------------------------------------------------------------------------------------------------
# driver


def _available(mod: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(mod) is not None
    except ModuleNotFoundError:
        return False


def plan(cases):
    """(case, impl) pairs; the reference (ratio denominator) first."""
    out = []
    for case in cases:
        if case in ("deform_fwd", "deform_fwdbwd"):
            impls = ["torch_im2col", "jax_vjp", "jax_autodiff"]
            if _available("torchvision"):
                impls.insert(0, "torchvision")
        elif case == "grid_sample":
            impls = ["torch", "jax"]
        elif case == "official_sampler":
            impls = ["torch", "jax_separable", "jax_grid_sample"]
        elif case == "tpv":
            impls = ["torch", "jax"]
        else:
            raise ValueError(f"unknown case {case!r}; choose from {CASES}")
        out += [(case, i) for i in impls]
    return out


def run_one(case: str, impl: str, warmup: int, repeats: int) -> dict:
    if case.startswith("deform"):
        res = run_deform(case, impl, warmup, repeats)
    elif case == "grid_sample":
        if impl == "jax" and not _available("voxdet_jax.ops.sampling"):
            return {"skipped": "voxdet_jax.ops.sampling is not available yet"}
        res = run_grid_sample(impl, warmup, repeats)
    elif case == "official_sampler":
        res = run_official_sampler(impl, warmup, repeats)
    else:
        res = run_tpv(impl, warmup, repeats)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--plot", default="runs/bench_ops.png", help="bar chart of the wall medians ('' = none)")
    ap.add_argument("--one", nargs=2, metavar=("CASE", "IMPL"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.repeats < 5:
        raise ValueError(f"--repeats must be >= 5, got {args.repeats}")
    if args.one:
        print(json.dumps(run_one(args.one[0], args.one[1], args.warmup, args.repeats)))
        return 0
    load = os.getloadavg()
    print(
        json.dumps(
            {
                "bench": "ops",
                "loadavg_1_5_15": [round(v, 2) for v in load],
                "cpus": os.cpu_count(),
                "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            }
        ),
        flush=True,
    )
    ref: dict = {}
    lines: list[dict] = []
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    for case in cases:
        if case in STATED_TORCHVISION:
            ref[case] = STATED_TORCHVISION[case]
            print(
                json.dumps(
                    {
                        "case": case,
                        "impl": "torchvision_stated",
                        "median_s": ref[case],
                        "note": "figure stated in issue 3 for torchvision on this CPU; not measured here",
                    }
                ),
                flush=True,
            )
    for case, impl in plan(cases):
        cmd = [
            sys.executable,
            __file__,
            "--one",
            case,
            impl,
            "--repeats",
            str(args.repeats),
            "--warmup",
            str(args.warmup),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            res = {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "failed"}
        else:
            res = json.loads(proc.stdout.strip().splitlines()[-1])
        line = {"case": case, "impl": impl, **res}
        if "median_s" in res:
            live_ref = ref.setdefault(case + "/live", res["median_s"])
            line["ratio_vs_live_ref"] = round(res["median_s"] / live_ref, 3)
            live_cpu = ref.setdefault(case + "/live_cpu", res["cpu_s"])
            line["cpu_ratio_vs_live_ref"] = round(res["cpu_s"] / live_cpu, 3)
            if case in STATED_TORCHVISION:
                line["ratio_vs_torchvision_stated"] = round(res["median_s"] / STATED_TORCHVISION[case], 3)
        print(json.dumps(line), flush=True)
        lines.append(line)
    if args.plot:
        write_plot(args.plot, lines, ref)
    return 0


def write_plot(path: str, lines: list[dict], ref: dict) -> None:
    """Grouped bars (log scale) of the wall-clock medians per case; written atomically."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from voxdet_jax.io_utils import atomic_write_bytes

    cases = list(dict.fromkeys(ln["case"] for ln in lines))
    fig, axes = plt.subplots(1, len(cases), figsize=(3.2 * len(cases), 3.6), squeeze=False)
    for ax, case in zip(axes[0], cases):
        rows = [(ln["impl"], ln["median_s"]) for ln in lines if ln["case"] == case and "median_s" in ln]
        if case in STATED_TORCHVISION:
            rows.insert(0, ("torchvision\n(stated)", STATED_TORCHVISION[case]))
        ax.bar(range(len(rows)), [r[1] for r in rows], color=["0.6" if "torch" in r[0] else "C0" for r in rows])
        ax.set_xticks(range(len(rows)), [r[0].replace("_", "\n") for r in rows], fontsize=7)
        ax.set_yscale("log")
        if rows:
            ax.set_ylim(min(r[1] for r in rows) / 4, max(r[1] for r in rows) * 1.5)
        ax.set_title(case, fontsize=9)
        ax.set_ylabel("wall median [s]")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


if __name__ == "__main__":
    sys.exit(main())
