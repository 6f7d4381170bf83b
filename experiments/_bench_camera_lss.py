"""Camera benchmark part ``lss``: LSS lift + splat (geometry, outer product, truncation splat, sum pooling) in JAX
vs a vectorised torch implementation of the same maths, forward and forward+backward.

Released size: one camera, D = 112 depth bins, a 48x160 feature map (input 384x1280, downsample 8), C = 128
context channels, grid 128x128x16 (0.4 m), B = 1; KITTI seq 00 calibration with the released resize/crop
(``post_rot = diag(1280/1241, 1280/1241, 1)``, ``post_tran = (0, -3, 0)``). ``quick``: D = 28, 24x80 (input
192x640), C = 32, grid 32x32x4 (1.6 m), for a smoke test.

* JAX: ``LSSViewTransformer`` (:mod:`voxdet_jax.nn.lss`): :func:`~voxdet_jax.ops.lss.frustum_geometry`,
  :func:`~voxdet_jax.ops.lss.lift`, :func:`~voxdet_jax.ops.lss.splat_indices` and the segment-sum
  :func:`~voxdet_jax.ops.lss.bev_pool`, jitted; forward+backward = value and gradients of ``sum(out * r)`` (a fixed
  random cotangent ``r``) w.r.t. the context and the depth.
* torch: the official ``get_geometry`` / lift / ``voxel_pooling`` maths, vectorised: the outer product channel-last,
  one ``index_add_`` over flat cell ids into a ``(B*X*Y*Z + 1, C)`` buffer whose spare last row takes the points
  outside the grid (faster in torch than the official ``x[kept]`` boolean gather; the CPU counterpart of mmdet3d's
  CUDA ``bev_pool``), autograd backward; ``torch.set_num_threads`` left at its default (all cores).

The two are checked against each other on their warm-up runs' results (max |diff| of the output, or of both input
gradients, reported as ``max_abs_diff_vs_torch``).
Times: median (and min) of >= 3 runs after a warm-up (JAX: after compilation; ``compile_s`` separately).
Memory: ``peak_rss_mb`` = peak resident set size sampled every 1 ms during the timed runs minus the RSS just before
them (inputs allocated, warm-up done, freed heap handed back with ``malloc_trim``), for both sides, measured the same
way (a lower bound when a run reuses heap memory freed by the previous one: at the quick size it reads ~0); for JAX also ``xla_temp_mb`` (the
compiled program's temporary buffers, ``compiled.memory_analysis().temp_size_in_bytes``) and ``xla_total_mb``
(arguments + outputs + temporaries). ``ratio`` = JAX / torch wall median.
"""

from __future__ import annotations

import ctypes
import functools
import resource
import time
from collections.abc import Iterator

import numpy as np
from bench_ops import RssSampler  # noqa: E402  (experiments/ is on sys.path: the shared RSS sampler)

# KITTI odometry sequence 00: P2 and Tr (velodyne -> cam0), as calib.txt gives them
P2_SEQ00 = [[718.856, 0.0, 607.1928, 45.38225], [0.0, 718.856, 185.2157, -0.1130887], [0.0, 0.0, 1.0, 0.003779761]]
TR_SEQ00 = [
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
]
IMAGE_WH = (1241, 376)

RELEASED = {"D_step": 0.5, "input_size": (384, 1280), "C": 128, "voxel": 0.4}
QUICK = {"D_step": 2.0, "input_size": (192, 640), "C": 32, "voxel": 1.6}


def _malloc_trim() -> None:
    """Give freed heap memory back to the OS (glibc), so that the RSS sampled next sees what a run allocates."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def _measure(fn, repeats: int) -> tuple[dict, object]:
    """Timing and RSS statistics of ``repeats`` runs of ``fn`` after one warm-up, and the warm-up's result."""
    first = fn()  # warm-up
    _malloc_trim()
    times = []
    with RssSampler() as rss:
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return {
        "median_ms": round(1e3 * float(np.median(times)), 2),
        "min_ms": round(1e3 * float(np.min(times)), 2),
        "runs": repeats,
        "peak_rss_mb": round((rss.peak - rss.base) / 2**20, 1),
    }, first


def _setting(quick: bool) -> dict:
    s = QUICK if quick else RELEASED
    v = s["voxel"]
    grid_config = {
        "xbound": [0.0, 51.2, v],
        "ybound": [-25.6, 25.6, v],
        "zbound": [-2.0, 4.4, v],
        "dbound": [2.0, 58.0, s["D_step"]],
    }
    return {**s, "grid_config": grid_config}


def _inputs(setting: dict, seed: int = 0) -> dict:
    """Camera parameters (B = N = 1) and random depth softmax (torch layout ``(B, N, D, H, W)``) / context
    (channel-last) / cotangent, NumPy float32."""
    H_img, W_img = setting["input_size"]
    r = W_img / IMAGE_WH[0]
    crop_h = int(IMAGE_WH[1] * r) - H_img
    tr = np.eye(4)
    tr[:3] = np.asarray(TR_SEQ00)
    cam2lidar = np.linalg.inv(tr).astype(np.float32)
    intrin = np.eye(4, dtype=np.float32)
    intrin[:3] = np.asarray(P2_SEQ00, np.float32)
    cams = {
        "rots": cam2lidar[None, None, :3, :3],
        "trans": cam2lidar[None, None, :3, 3],
        "intrins": intrin[None, None],
        "post_rots": np.diag([r, r, 1.0]).astype(np.float32)[None, None],
        "post_trans": np.float32([[[0.0, -crop_h, 0.0]]]),
        "bda": np.eye(4, dtype=np.float32)[None],
    }
    D = len(np.arange(*setting["grid_config"]["dbound"]))
    fH, fW = H_img // 8, W_img // 8
    g = setting["grid_config"]
    grid = tuple(int(round((b[1] - b[0]) / b[2])) for b in (g["xbound"], g["ybound"], g["zbound"]))
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(1, 1, D, fH, fW)).astype(np.float32)
    depth = np.exp(logits - logits.max(2, keepdims=True))
    depth = (depth / depth.sum(2, keepdims=True)).astype(np.float32)
    feat = rng.normal(size=(1, 1, fH, fW, setting["C"])).astype(np.float32)
    cot = rng.normal(size=(1,) + grid + (setting["C"],)).astype(np.float32)
    return {"cams": cams, "depth": depth, "feat": feat, "cot": cot, "D": D, "fHW": (fH, fW), "grid": grid}


# ---------------------------------------------------------------------------------------------------------------
# torch reference (the official maths, vectorised)


def _torch_lss(torch, frustum, dx, bx, nx, grid):
    def geometry(rots, trans, intrins, post_rots, post_trans, bda):
        B, N, _ = trans.shape
        points = frustum - post_trans.view(B, N, 1, 1, 1, 3)
        points = torch.inverse(post_rots).view(B, N, 1, 1, 1, 3, 3).matmul(points.unsqueeze(-1))
        points = torch.cat((points[..., :2, :] * points[..., 2:3, :], points[..., 2:3, :]), 5)
        points = points - intrins[:, :, :3, 3].view(B, N, 1, 1, 1, 3, 1)
        combine = rots.matmul(torch.inverse(intrins[:, :, :3, :3]))
        points = combine.view(B, N, 1, 1, 1, 3, 3).matmul(points).squeeze(-1)
        points = points + trans.view(B, N, 1, 1, 1, 3)
        points = torch.cat((points, torch.ones_like(points[..., :1])), dim=-1)
        return bda.view(B, 1, 1, 1, 1, 4, 4).matmul(points.unsqueeze(-1)).squeeze(-1)[..., :3]

    X, Y, Z = grid

    def forward(feat, depth, cams):
        """feat (B, N, C, H, W), depth (B, N, D, H, W) -> (B, X, Y, Z, C) (channel-last, like the JAX output).

        The official maths with the filtering done as in the JAX port (points outside the grid go to a spare row
        that is cut off), which is faster in torch than the official ``x[kept]`` (nonzero + gather, and an
        index_put in the backward pass).
        """
        B, N, C, H, W = feat.shape
        volume = (depth.unsqueeze(-1) * feat.permute(0, 1, 3, 4, 2).unsqueeze(2)).reshape(-1, C)
        geom = geometry(*cams)
        idx = ((geom - (bx - dx / 2.0)) / dx).long().view(-1, 3)
        b = torch.arange(B).view(B, 1).expand(B, idx.shape[0] // B).reshape(-1)
        kept = (idx >= 0).all(1) & (idx[:, 0] < nx[0]) & (idx[:, 1] < nx[1]) & (idx[:, 2] < nx[2])
        flat = ((b * X + idx[:, 0]) * Y + idx[:, 1]) * Z + idx[:, 2]
        flat = torch.where(kept, flat, B * X * Y * Z)
        out = torch.zeros(B * X * Y * Z + 1, C, dtype=volume.dtype).index_add_(0, flat, volume)
        return out[:-1].view(B, X, Y, Z, C)

    return forward


# ---------------------------------------------------------------------------------------------------------------


def cases(quick: bool) -> Iterator[dict]:
    """JSON-able records: ``lss_fwd`` and ``lss_fwdbwd`` at the released size (reduced when ``quick``)."""
    yield from run(_setting(quick), repeats=3 if quick else 5, quick=quick)


def run(setting: dict, repeats: int, quick: bool = False) -> Iterator[dict]:
    """The records of :func:`cases` for any setting (``RELEASED`` / ``QUICK`` through :func:`_setting`, or one with
    other channels: ``{**_setting(False), "C": 32}``)."""
    import jax
    import jax.numpy as jnp
    import torch
    from flax import nnx

    from voxdet_jax.nn.lss import LSSViewTransformer

    jax.config.update("jax_default_matmul_precision", "highest")
    inp = _inputs(setting)
    module = LSSViewTransformer(setting["grid_config"], setting["input_size"], 8)
    graphdef, state = nnx.split(module)
    cams_j = tuple(jnp.asarray(inp["cams"][k]) for k in ("rots", "trans", "intrins", "post_rots", "post_trans", "bda"))
    feat_j, cot_j = jnp.asarray(inp["feat"]), jnp.asarray(inp["cot"])
    depth_j = jnp.asarray(np.moveaxis(inp["depth"], 2, -1))  # torch (B, N, D, H, W) -> (B, N, H, W, D)

    def fwd(state, feat, depth, cams):
        return nnx.merge(graphdef, state)(feat, depth, cams)

    def fwdbwd(state, feat, depth, cams, cot):
        def loss(f, d):
            return jnp.sum(fwd(state, f, d, cams) * cot)

        return jax.value_and_grad(loss, argnums=(0, 1))(feat, depth)

    frustum = torch.tensor(np.asarray(module.frustum[...]))
    dx, bx, nx = (torch.tensor(np.asarray(getattr(module, k)[...])) for k in ("dx", "bx", "nx"))
    torch_fwd = _torch_lss(torch, frustum, dx, bx, nx, module.grid)
    cams_t = tuple(
        torch.from_numpy(inp["cams"][k]) for k in ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")
    )
    feat_t = torch.from_numpy(np.ascontiguousarray(np.moveaxis(inp["feat"], -1, 2)))  # torch (B, N, C, H, W)
    depth_t = torch.from_numpy(inp["depth"])
    cot_t = torch.from_numpy(inp["cot"])

    def torch_fwdbwd():
        f = feat_t.clone().requires_grad_(True)
        d = depth_t.clone().requires_grad_(True)
        loss = (torch_fwd(f, d, cams_t) * cot_t).sum()
        loss.backward()
        return loss, f.grad, d.grad

    shape = {
        "B": 1,
        "N": 1,
        "D": inp["D"],
        "fHW": list(inp["fHW"]),
        "C": setting["C"],
        "grid": list(module.grid),
        "points": int(inp["D"] * np.prod(inp["fHW"])),
    }

    def torch_fwd_run():
        with torch.no_grad():
            return torch_fwd(feat_t, depth_t, cams_t)

    def fwd_diff(out, ref):
        return float(np.max(np.abs(np.asarray(out) - ref.numpy())))

    def fwdbwd_diff(out, ref):
        (_, (gf, gd)), (_, tgf, tgd) = out, ref
        return max(
            float(np.max(np.abs(np.asarray(gf) - np.moveaxis(tgf.numpy(), 2, -1)))),
            float(np.max(np.abs(np.asarray(gd) - np.moveaxis(tgd.numpy(), 2, -1)))),
        )

    for name, jfn, args, torch_run, diff_fn in (
        ("lss_fwd", fwd, (state, feat_j, depth_j, cams_j), torch_fwd_run, fwd_diff),
        ("lss_fwdbwd", fwdbwd, (state, feat_j, depth_j, cams_j, cot_j), torch_fwdbwd, fwdbwd_diff),
    ):
        t0 = time.perf_counter()
        compiled = jax.jit(jfn).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        mem = compiled.memory_analysis()
        j, out = _measure(functools.partial(_block, jax, compiled, args), repeats)
        t, ref = _measure(torch_run, repeats)
        diff = diff_fn(out, ref)
        yield {
            "name": name,
            "shape": shape,
            "quick": quick,
            "jax_ms": j["median_ms"],
            "jax_min_ms": j["min_ms"],
            "torch_ms": t["median_ms"],
            "torch_min_ms": t["min_ms"],
            "ratio": round(j["median_ms"] / t["median_ms"], 3),
            "jax_peak_rss_mb": j["peak_rss_mb"],
            "torch_peak_rss_mb": t["peak_rss_mb"],
            "xla_temp_mb": round(mem.temp_size_in_bytes / 2**20, 1),
            "xla_total_mb": round(
                (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes) / 2**20, 1
            ),
            "compile_s": round(compile_s, 2),
            "max_abs_diff_vs_torch": diff,
            "runs": repeats,
            "maxrss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "torch_threads": torch.get_num_threads(),
        }


def _block(jax, compiled, args):
    return jax.block_until_ready(compiled(*args))
