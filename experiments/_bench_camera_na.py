"""Benchmark part of ``bench_camera.py``: NATTEN neighbourhood cross-attention, JAX vs a vectorised torch version.

Size: the released DepthAggregation's ``Attention(112, kernel_size=5)`` (1 head of 112 channels) on one
48 x 160 feature map (B = 1, float32, CPU unless JAX finds an accelerator). Cases, each forward (``fwd``) and
value + gradients of ``sum(out * r)`` with a fixed random cotangent ``r`` (``fwdbwd``; w.r.t. every input and,
for the block, every parameter):

* ``na_op``: the op alone, ``neighborhood_attention_2d(q, k, v, rpb)`` on (1, 48, 160, 1, 112)
  (:mod:`voxdet_jax.ops.neighborhood_attention`: tiled batched matmuls + static band gathers) vs torch;
  ``na_op`` ``fwdbwd`` also runs ``impl="autodiff"`` (``jax_autodiff_*``: JAX's scatter-add transposes of
  the static gathers instead of their hand-written VJPs);
* ``na_block``: the whole block ``y = gamma * proj(NA(q(x_q) * s, kv(x_kv))) + x_kv``
  (:class:`voxdet_jax.nn.neighborhood_attention.Attention`) vs the same block in torch.

The torch reference (``torch_na`` / ``TorchAttention``) is the natural vectorised torch form of the same maths:
NATTEN windows are shifted at the borders, so it gathers each query's k x k key / value window with one static
index ``(H*W, k*k)`` (``torch.index_select`` on the flat map, the fastest of advanced indexing, index_select and
``F.unfold`` + index_select measured on this CPU; the window start rule ``clip(i - k//2, 0, L - k)`` computed here in
NumPy, independently of the op), takes the logits as an einsum with the gathered window, adds ``rpb`` gathered by
a second static index, softmax, and contracts the weights with the gathered values; autograd backward. It is
checked against the official fixture (``natten_cross_attention.npz``, both sub-cases) before timing.

Measurement: each (case, mode, impl) runs in its own subprocess (``--one``) so that peak memory is clean.
Times: median (>= 3 runs, after warm-up / compile) of wall time, plus the median process CPU time (less sensitive
to other processes on a shared machine). Memory: ``peak_rss_mb`` = peak RSS sampled every 1 ms during the timed
runs minus the RSS just before them, for both frameworks (``bench_ops.RssSampler``); for JAX also XLA's
``compiled.memory_analysis()`` temp + output bytes (``xla_temp_out_mb``). ``ratio`` = jax / torch wall median,
``cpu_ratio`` the same for CPU time, ``mem_ratio`` = jax / torch ``peak_rss_mb``. ``quick=True`` runs the block's
forward+backward at a reduced size (1, 16, 40, 32) in-process, as a smoke test.

Usage: ``python experiments/_bench_camera_na.py [--quick] [--cases na_block_fwdbwd,...]`` prints JSON lines.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_ops import measure  # noqa: E402  (the shared timing / RSS helper)

KERNEL = 5
SIZES = {"full": (1, 48, 160, 112), "quick": (1, 16, 40, 32)}  # (B, H, W, C), one head
CASES = ("na_op", "na_block")
MODES = ("fwd", "fwdbwd")
INPUTS = ("x_q", "x_kv", "r")  # the rest of inputs() are the block's parameters
FIXTURE = os.path.join(
    os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "fixtures", "torch_official_camera"
)


def inputs(size: str, seed: int = 0) -> dict[str, np.ndarray]:
    """Random float32 inputs and block parameters (torch Linear layout ``(out, in)``), channel-last maps."""
    B, H, W, C = SIZES[size]
    rng = np.random.default_rng(seed)
    n = 2 * KERNEL - 1

    def f(*shape, scale=1.0):
        return (scale * rng.standard_normal(shape)).astype(np.float32)

    return {
        "x_q": f(B, H, W, C),
        "x_kv": f(B, H, W, C),
        "r": f(B, H, W, C),
        "q.weight": f(C, C, scale=C**-0.5),
        "q.bias": f(C, scale=0.1),
        "kv.weight": f(2 * C, C, scale=C**-0.5),
        "kv.bias": f(2 * C, scale=0.1),
        "proj.weight": f(C, C, scale=C**-0.5),
        "proj.bias": f(C, scale=0.1),
        "rpb": f(1, n, n, scale=0.5),
        "gamma": np.array([0.5], np.float32),
    }


# --------------------------------------------------------------------------------------------------------------------
# torch reference


def torch_window_index(H: int, W: int, k: int):
    """Static indices: key/value window ``(H*W, k*k)`` into the flat map, and the rpb bins (row, col) per entry."""
    r = k // 2
    si = np.clip(np.arange(H) - r, 0, H - k)
    sj = np.clip(np.arange(W) - r, 0, W - k)
    rows = si[:, None] + np.arange(k)  # (H, k)
    cols = sj[:, None] + np.arange(k)  # (W, k)
    idx = rows[:, None, :, None] * W + cols[None, :, None, :]  # (H, W, k, k)
    brow = rows - np.arange(H)[:, None] + k - 1  # (H, k)
    bcol = cols - np.arange(W)[:, None] + k - 1
    brow = np.broadcast_to(brow[:, None, :, None], idx.shape)
    bcol = np.broadcast_to(bcol[None, :, None, :], idx.shape)
    import torch

    return tuple(torch.from_numpy(np.ascontiguousarray(a.reshape(H * W, k * k))) for a in (idx, brow, bcol))


def torch_na(q, k, v, rpb, kernel: int, index):
    """NATTEN attention in torch by gathered windows. q, k, v (B, H, W, heads, d), rpb (heads, 2k-1, 2k-1)."""
    import torch

    idx, brow, bcol = index
    B, H, W, h, d = q.shape
    flat = idx.reshape(-1)

    def windows(x):  # (B, H*W, k*k, heads, d); index_select is the fastest torch gather here (its VJP index_add_)
        return torch.index_select(x.reshape(B, H * W, h, d), 1, flat).reshape(B, H * W, -1, h, d)

    logits = torch.einsum("bphd,bpnhd->bphn", q.reshape(B, H * W, h, d), windows(k))
    logits = logits + rpb[:, brow, bcol].permute(1, 0, 2)[None]  # (HW, heads, k*k)
    attn = logits.softmax(-1)
    return torch.einsum("bphn,bpnhd->bphd", attn, windows(v)).reshape(B, H, W, h, d)


def make_torch_attention(dim: int, num_heads: int, H: int, W: int, *, wrapper: bool):
    """The official block in torch, channel-last: ``[gamma *] proj(NA(q(x)*s, kv(x))) [+ kv]``."""
    import torch

    class TorchAttention(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.q = torch.nn.Linear(dim, dim)
            self.kv = torch.nn.Linear(dim, 2 * dim)
            self.rpb = torch.nn.Parameter(torch.zeros(num_heads, 2 * KERNEL - 1, 2 * KERNEL - 1))
            self.proj = torch.nn.Linear(dim, dim)
            self.gamma = torch.nn.Parameter(torch.zeros(1)) if wrapper else None
            self.index = torch_window_index(H, W, KERNEL)

        def forward(self, x_q, x_kv):
            B, H, W, C = x_q.shape
            hd = C // num_heads
            q = (self.q(x_q) * hd**-0.5).reshape(B, H, W, num_heads, hd)
            kv = self.kv(x_kv).reshape(B, H, W, 2, num_heads, hd)
            y = self.proj(
                torch_na(q, kv[..., 0, :, :], kv[..., 1, :, :], self.rpb, KERNEL, self.index).reshape(B, H, W, C)
            )
            return self.gamma * y + x_kv if self.gamma is not None else y

    return TorchAttention()


def check_torch_reference(path: str = FIXTURE) -> float | None:
    """Max abs error of the torch block vs ``natten_cross_attention.npz`` (outputs and input grads), or None."""
    import torch

    file = os.path.join(path, "natten_cross_attention.npz")
    if not os.path.exists(file):
        return None
    fx = dict(np.load(file))
    err = 0.0
    for sub, dim, heads, prefix in (("cfg", 112, 1, "neighbor_atttention."), ("h2", 16, 2, "")):
        q, kv, w = fx[f"{sub}/in/q"], fx[f"{sub}/in/kv"], fx[f"in/{sub}/loss_w"]
        if sub == "cfg":  # NCHW in the fixture
            q, kv, w = (np.moveaxis(a, 1, -1) for a in (q, kv, w))
        H, W = q.shape[1:3]
        m = make_torch_attention(dim, heads, H, W, wrapper=sub == "cfg")
        sd = {
            k[len(f"{sub}/sd/") :].removeprefix(prefix): torch.from_numpy(v)
            for k, v in fx.items()
            if k.startswith(f"{sub}/sd/")
        }
        m.load_state_dict(sd, strict=True)
        qt, kvt = (torch.from_numpy(np.ascontiguousarray(a)).requires_grad_() for a in (q, kv))
        y = m(qt, kvt)
        (y * torch.from_numpy(np.ascontiguousarray(w))).sum().backward()
        back = (lambda a: np.moveaxis(a, -1, 1)) if sub == "cfg" else (lambda a: a)
        for got, key in ((y, "out/y"), (qt.grad, "grad/q"), (kvt.grad, "grad/kv")):
            err = max(err, float(np.abs(back(got.detach().numpy()) - fx[f"{sub}/{key}"]).max()))
    return err


# --------------------------------------------------------------------------------------------------------------------
# one measurement


def _na_inputs_5d(x: dict, C: int):
    B, H, W, _ = x["x_q"].shape
    return [x[a].reshape(B, H, W, 1, C) for a in ("x_q", "x_kv", "r")]


def run_jax(case: str, mode: str, size: str, warmup: int, repeats: int, impl: str = "vjp") -> dict:
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_default_matmul_precision", "highest")
    x = inputs(size)
    B, H, W, C = SIZES[size]
    if case == "na_op":
        from voxdet_jax.ops.neighborhood_attention import neighborhood_attention_2d

        q, kv, r = (jnp.asarray(a) for a in _na_inputs_5d(x, C))
        args = (q, kv, q[..., ::-1], jnp.asarray(x["rpb"]))  # v: another array of the same size

        def fwd(q, k, v, rpb):
            return neighborhood_attention_2d(q, k, v, rpb, KERNEL, impl=impl)

        argnums = (0, 1, 2, 3)
    else:
        from flax import nnx

        from voxdet_jax.nn.neighborhood_attention import Attention
        from voxdet_jax.porting.torch_state import load_torch_state_dict

        m = Attention(C, KERNEL, rngs=nnx.Rngs(0))
        sd = {(k if k == "gamma" else f"neighbor_atttention.{k}"): v for k, v in x.items() if k not in INPUTS}
        load_torch_state_dict(m, sd)
        graphdef, params = nnx.split(m, nnx.Param)
        r = jnp.asarray(x["r"])
        args = (params, jnp.asarray(x["x_q"]), jnp.asarray(x["x_kv"]))

        def fwd(params, xq, xkv):
            return nnx.merge(graphdef, params)(xq, xkv)

        argnums = (0, 1, 2)
    if mode == "fwd":
        f = jax.jit(fwd)
    else:
        f = jax.jit(jax.value_and_grad(lambda *a: jnp.sum(fwd(*a) * r), argnums=argnums))
    t0 = time.perf_counter()
    compiled = f.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    ma = compiled.memory_analysis()
    res = measure(lambda: jax.block_until_ready(compiled(*args)), warmup, repeats)
    res.update(
        compile_s=round(compile_s, 2),
        xla_temp_out_mb=round((ma.temp_size_in_bytes + ma.output_size_in_bytes) / 2**20, 1) if ma else None,
        device=str(jax.devices()[0]),
    )
    return res


def run_torch(case: str, mode: str, size: str, warmup: int, repeats: int) -> dict:
    import torch

    x = inputs(size)
    B, H, W, C = SIZES[size]
    bwd = mode == "fwdbwd"
    if case == "na_op":
        q, kv, r = (torch.from_numpy(np.ascontiguousarray(a)) for a in _na_inputs_5d(x, C))
        leaves = [q, kv, q.flip(-1).contiguous(), torch.from_numpy(x["rpb"])]
        leaves = [t.requires_grad_(bwd) for t in leaves]
        index = torch_window_index(H, W, KERNEL)
        op = lambda: torch_na(*leaves, KERNEL, index)  # noqa: E731
    else:
        m = make_torch_attention(C, 1, H, W, wrapper=True)
        m.load_state_dict({k: torch.from_numpy(v) for k, v in x.items() if k not in INPUTS})
        r = torch.from_numpy(x["r"])
        xs = [torch.from_numpy(x[a]).requires_grad_(bwd) for a in ("x_q", "x_kv")]
        leaves = xs + list(m.parameters())
        op = lambda: m(*xs)  # noqa: E731

    def fn():
        if bwd:
            for t in leaves:
                t.grad = None
            (op() * r).sum().backward()
        else:
            with torch.no_grad():
                op()

    res = measure(fn, warmup, repeats)
    res.update(threads=torch.get_num_threads())
    if case == "na_block" and size == "full":
        res["fixture_max_abs_err"] = check_torch_reference()
    return res


def run_one(case: str, modes: str, impl: str, size: str, warmup: int, repeats: int) -> list[dict]:
    if impl == "torch":
        return [{"mode": m, **run_torch(case, m, size, warmup, repeats)} for m in modes.split(",")]
    kind = "autodiff" if impl == "jax_autodiff" else "vjp"
    return [{"mode": m, **run_jax(case, m, size, warmup, repeats, kind)} for m in modes.split(",")]


# --------------------------------------------------------------------------------------------------------------------
# driver


def _subprocess(case: str, modes: str, impl: str, size: str, warmup: int, repeats: int) -> list[dict]:
    cmd = [sys.executable, os.path.abspath(__file__), "--one", case, modes, impl, size]
    cmd += ["--warmup", str(warmup), "--repeats", str(repeats)]
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = os.pathsep.join([root, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        last = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "failed"
        return [{"mode": m, "error": last} for m in modes.split(",")]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _record(case: str, mode: str, size: str, jx: dict, tr: dict, extra_jax: dict | None = None) -> dict:
    B, H, W, C = SIZES[size]
    rec = {
        "name": f"camera_{case}_{mode}",
        "shape": {"B": B, "H": H, "W": W, "C": C, "heads": 1, "kernel": KERNEL},
        "size": size,
        "loadavg_1": round(os.getloadavg()[0], 2),
    }
    runs = [("jax", jx), ("torch", tr)] + ([("jax_autodiff", extra_jax)] if extra_jax else [])
    for tag, res in runs:
        if "error" in res:
            rec[f"{tag}_error"] = res["error"]
            continue
        rec[f"{tag}_ms"] = round(1e3 * res["median_s"], 2)
        rec[f"{tag}_min_ms"] = round(1e3 * res["min_s"], 2)
        rec[f"{tag}_cpu_ms"] = round(1e3 * res["cpu_s"], 2)
        rec[f"{tag}_peak_rss_mb"] = res["peak_rss_mb"]
        rec[f"{tag}_runs"] = res["runs"]
        for extra in ("compile_s", "xla_temp_out_mb", "device", "threads", "fixture_max_abs_err"):
            if extra in res:
                rec[f"{tag}_{extra}"] = res[extra]
    if "jax_ms" in rec and "torch_ms" in rec:
        rec["ratio"] = round(rec["jax_ms"] / rec["torch_ms"], 3)
        if "jax_autodiff_ms" in rec:
            rec["autodiff_ratio"] = round(rec["jax_autodiff_ms"] / rec["torch_ms"], 3)
        rec["cpu_ratio"] = round(rec["jax_cpu_ms"] / rec["torch_cpu_ms"], 3)
        if rec["torch_peak_rss_mb"] > 0:
            rec["mem_ratio"] = round(rec["jax_peak_rss_mb"] / rec["torch_peak_rss_mb"], 3)
    return rec


def cases(quick: bool, only: tuple[str, ...] = ()) -> Iterator[dict]:
    """JSON-able records, one per (case, mode): JAX and torch measured in this call, side by side.

    ``only``: names ``"<case>_<mode>"`` to run (default all). ``quick``: the block's forward+backward at the
    reduced size, in this process (no subprocesses, so its memory numbers are not clean), as a smoke test.
    """
    if quick:
        jx = run_jax("na_block", "fwdbwd", "quick", 1, 3)
        tr = run_torch("na_block", "fwdbwd", "quick", 1, 3)
        yield _record("na_block", "fwdbwd", "quick", jx, tr)
        return
    for case in CASES:
        for mode in MODES:
            if only and f"{case}_{mode}" not in only:
                continue
            tr = _subprocess(case, mode, "torch", "full", 2, 5)[0]
            jx = _subprocess(case, mode, "jax", "full", 2, 5)[0]
            auto = (
                _subprocess(case, mode, "jax_autodiff", "full", 2, 5)[0]
                if (case, mode) == ("na_op", "fwdbwd")
                else None
            )
            yield _record(case, mode, "full", jx, tr, auto)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--cases", default="", help="comma-separated <case>_<mode> names, e.g. na_block_fwdbwd")
    ap.add_argument("--one", nargs=4, metavar=("CASE", "MODES", "IMPL", "SIZE"), help=argparse.SUPPRESS)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(*args.one, args.warmup, args.repeats)))
        return 0
    for rec in cases(args.quick, tuple(c for c in args.cases.split(",") if c)):
        print(json.dumps(rec), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
