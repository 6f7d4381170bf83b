"""The whole camera VoxDet: compile time, eval forward, train step (losses + gradients of every parameter), peak RSS.

Part ``model`` of ``experiments/bench_camera.py``. There is no torch side: the official model cannot run on a CPU
without the fixtures' CUDA stand-ins (its DFA3D op is CUDA-only, its NATTEN build is old), so the records are the
JAX figures alone (the op-level parts compare with torch).

Measured per case, in this process (``bench_camera.py`` runs each part in its own subprocess):

* ``compile_s``: ``jit(...).lower(...).compile()`` wall time (nothing cached: the persistent compilation cache is
  switched off here);
* ``step_ms``: median of ``repeats`` calls after one warm-up (``block_until_ready``);
* ``temp_mib`` / ``args_mib``: XLA's ``compiled.memory_analysis()`` (temporary buffers, arguments);
* ``peak_rss_mib``: the process's peak resident set (``resource.getrusage(...).ru_maxrss``) after the case: an
  upper bound of what the case needed (it includes the earlier cases of the same process and the parameters).

Cases: ``quick=True``: ``tiny_camera_synthetic`` (96x320 images, 6.5M parameters) eval forward at batch 1 (a
smoke test; its compile alone is ~30 s on the 2-core CPU). ``quick=False`` adds the tiny train step at batch 2 (the
depth net's BatchNorm1d on the camera vector needs two samples in training, as in torch), the
``voxdet_c_semantickitti`` eval forward at batch 1 (384x1280, 52.8M parameters), and its train step at batch 2
only when ``VOXDET_BENCH_FULL_TRAIN=1``. A case whose XLA buffers (``memory_analysis``) exceed 90 % of the
available memory is compiled but not run; its record says ``not_run`` with the figures.

Measured 2026-12-18 on the shared 2-core CPU (load ~4, so upper bounds), issue 19's 7.6M-parameter tiny preset: tiny eval compile 30.5 s, step 1.0 s,
XLA temp 29 MiB, peak RSS 1.3 GiB; tiny train (batch 2) compile 122 s, step 12.8 s, XLA temp 475 MiB, peak RSS
3.0 GiB. The released size was not run here (other jobs shared the machine).

Inputs: a random normalised image, a smooth random stereo depth in metres, and KITTI sequence 00's calibration
(the camera fixture's sample 0) with the released resize (``post_rot = diag(W_in / 1241)``, crop 0 rows).
"""

from __future__ import annotations

import os
import resource
import statistics
import time
from collections.abc import Iterator

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

# the seq 00 camera of the official camera fixture (voxdet_camera_e2e.npz sample 0): P2 and inverse(Tr)
_P2 = np.array(
    [[718.856, 0.0, 607.1928, 45.38225], [0.0, 718.856, 185.2157, -0.1130887], [0.0, 0.0, 1.0, 0.003779761],
     [0.0, 0.0, 0.0, 1.0]], np.float32)  # fmt: skip
_CAM2LIDAR_ROT = np.array(
    [[4.2767945e-04, -7.2106258e-03, 9.9997395e-01], [-9.9996722e-01, 8.0811977e-03, 4.8594939e-04],
     [-8.0844918e-03, -9.9994135e-01, -7.2069340e-03]], np.float32)  # fmt: skip
_CAM2LIDAR_TRAN = np.array([0.29180473, -0.011405506, -0.05623941], np.float32)


def _inputs(cfg, batch: int, seed: int = 0):
    h, w = cfg.input_size
    rng = np.random.default_rng(seed)
    img = rng.standard_normal((batch, 1, h, w, 3), np.float32)
    coarse = rng.uniform(2.0, 60.0, (batch, h // 16 + 1, w // 16 + 1)).astype(np.float32)
    depth = np.repeat(np.repeat(coarse, 16, axis=1), 16, axis=2)[:, :h, :w]
    r = w / 1241.0
    rots = np.broadcast_to(_CAM2LIDAR_ROT, (batch, 1, 3, 3))
    trans = np.broadcast_to(_CAM2LIDAR_TRAN, (batch, 1, 3))
    intrins = np.broadcast_to(_P2, (batch, 1, 4, 4))
    post_rots = np.broadcast_to(np.diag([r, r, 1.0]).astype(np.float32), (batch, 1, 3, 3))
    post_trans = np.zeros((batch, 1, 3), np.float32)
    bda = np.broadcast_to(np.eye(4, dtype=np.float32), (batch, 4, 4))
    cams = tuple(jnp.asarray(a) for a in (rots, trans, intrins, post_rots, post_trans, bda))
    labels = rng.integers(0, cfg.num_classes, (batch, *cfg.label_shape)).astype(np.int32)
    return jnp.asarray(img), cams, jnp.asarray(depth), jnp.asarray(labels)


def _mib(n: float) -> float:
    return round(n / 2**20, 1)


def _time(fn, args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def _case(name: str, cfg, mode: str, batch: int, repeats: int) -> dict:
    from voxdet_jax import losses
    from voxdet_jax.models import build_model
    from voxdet_jax.nn.layers import count_params
    from voxdet_jax.ops import voxnt

    model = build_model(cfg)
    img, cams, depth, labels = _inputs(cfg, batch)
    if mode == "eval":
        model.eval()
        graphdef, state = nnx.split(model)

        def fn(state, img, cams, depth):
            return nnx.merge(graphdef, state)(img, cams, depth)["logits"]

        args = (state, img, cams, depth)
    else:
        model.train()
        graphdef, params, rest = nnx.split(model, nnx.Param, ...)
        rl = voxnt.run_lengths(labels)
        target, offsets = voxnt.refine_labels_official(labels, rl), voxnt.official_offsets(rl)
        cw = jnp.ones((cfg.num_classes,), jnp.float32)
        weights = losses.LossWeights.preset("camera_semantickitti")

        def loss_fn(params, rest, img, cams, depth):
            # fresh copies of the mutable state at this trace level (BatchNorm / RNG updates), as train_step does
            m = nnx.merge(graphdef, params, jax.tree.map(lambda x: x, rest))
            total, _ = losses.voxdet_loss(m(img, cams, depth), target, offsets, cw, weights, "official")
            return total, nnx.state(m, ...)

        def fn(params, rest, img, cams, depth):
            (total, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, rest, img, cams, depth)
            return total, grads

        args = (params, rest, img, cams, depth)
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    record = {"name": name, "mode": mode, "batch": batch, "compile_s": round(compile_s, 2)}
    if mem is not None:
        import psutil

        need = mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes
        available = psutil.virtual_memory().available
        if need > 0.9 * available:  # running it would swap or be killed: say so instead of guessing
            record.update(
                not_run=f"needs {_mib(need)} MiB of XLA buffers, {_mib(available)} MiB available",
                temp_mib=_mib(mem.temp_size_in_bytes),
                params=int(count_params(model)),
            )
            return record
    step_ms = _time(compiled, args, repeats)
    return {
        "name": name,
        "mode": mode,
        "batch": batch,
        "shape": {"image": list(cfg.input_size), "labels": list(cfg.label_shape)},
        "params": int(count_params(model)),
        "compile_s": round(compile_s, 2),
        "step_ms": round(step_ms, 1),
        "repeats": repeats,
        "temp_mib": _mib(mem.temp_size_in_bytes) if mem is not None else None,
        "args_mib": _mib(mem.argument_size_in_bytes) if mem is not None else None,
        "peak_rss_mib": _mib(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024),
        "device": jax.devices()[0].platform,
    }


def cases(quick: bool) -> Iterator[dict]:
    """JSON-able records: the tiny model (always), the released model (``quick=False``)."""
    from voxdet_jax.configs import get_model_config

    jax.config.update("jax_compilation_cache_dir", None)  # measure compiles, not cache hits
    with jax.default_matmul_precision("float32"):
        tiny = get_model_config("tiny_camera_synthetic")
        yield _case("tiny_camera_synthetic", tiny, "eval", 1, 3)
        if quick:
            return
        yield _case("tiny_camera_synthetic", tiny, "train", 2, 3)
        full = get_model_config("voxdet_c_semantickitti")
        yield _case("voxdet_c_semantickitti", full, "eval", 1, 3)
        if os.environ.get("VOXDET_BENCH_FULL_TRAIN") == "1":
            yield _case("voxdet_c_semantickitti", full, "train", 2, 3)
