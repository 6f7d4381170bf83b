"""Speed and memory of the VoxDet head and of whole VoxDet-L train steps on this CPU (JSON lines).

Each configuration runs in its own subprocess, so its peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``
of that process, reported by the child) is not polluted by the others; the parent also polls the child's RSS
(psutil) and kills it above ``--max-rss-gb`` so a too-large configuration cannot take the shared machine down.

Configurations (``--configs``, comma separated):

* ``torch_head_fwd`` / ``torch_head_train``: the live reference, the released head and its losses in torch
  (``experiments/_torch_head.py``, checked against the JAX head by ``tests/experiments/test_torch_head.py``),
  same shapes and targets, in its own process without JAX. The last line (``"summary"``) gives the JAX rows'
  time and peak-RSS ratios over these, measured in the same run and environment.
* ``head_fwd``: ``VoxDetHead`` forward at the released size (features (1,128,128,16,128), logits
  (1,256,256,32,20)), jitted.
* ``head_train`` / ``head_train_remat``: head forward + ``voxdet_loss`` (CE, sem/geo scal, regression) + backward
  w.r.t. the head parameters and both input features, labels (1,256,256,32); ``_remat`` is
  ``VoxDetHead(options=BuildOptions(remat=True))``: each aggregation layer recomputed in the backward pass.
* ``loss_train`` / ``torch_loss_train``: the three classification terms alone (CE, sem_scal, geo_scal with the LiDAR
  weights 3 / 1 / 5) forward + backward w.r.t. random logits (1,256,256,32,20) and the same labels:
  ``voxdet_jax.losses.classification_losses`` (one pass, hand-written VJP) vs the released torch losses.
* ``model_train`` / ``model_train_remat``: the whole VoxDet-L train step (forward, all 7 loss terms, backward,
  AdamW update) at the released size with P LiDAR points (``--points``); ``_remat`` = ``config.remat=True``.
* ``tiny_train_b1`` / ``tiny_train_b2`` (``tiny_synthetic``), ``tiny_train_b1_xla`` (``conv_impl="xla"``): the
  CPU preset's train step.

``--conv-impl`` (default ``winograd``, the fastest here; ``preset``: each preset's own, the released one's for the
head rows) sets the 3-D conv implementation of every JAX configuration but ``tiny_train_b1_xla``.

Each line: ``{"config", "conv_impl", "compile_s", "step_s" (median of --repeats), "steps_s", "peak_rss_gb",
"ref_*", "ratio_*"}``; ``ref_*`` are the figures issue 4 gives for the released torch head on this CPU (forward
~6.6 s, forward+loss+backward ~25 s, 6.8 GB peak RSS), kept for comparison with that issue; the live torch rows are
the reference that counts.

Usage (the issue-4 comparison; set the same ``GLIBC_TUNABLES`` for the whole run, both sides inherit it):
``python experiments/bench_model.py --configs torch_head_fwd,head_fwd,torch_head_train,head_train_remat``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

from voxdet_jax.choices import CONV_IMPLS  # imports no JAX

REF = {"head_fwd_s": 6.6, "head_train_s": 25.0, "head_peak_rss_gb": 6.8}
ALL = (
    "torch_head_fwd",
    "head_fwd",
    "torch_head_train",
    "head_train",
    "head_train_remat",
    "torch_loss_train",
    "loss_train",
    "tiny_train_b1",
    "tiny_train_b2",
    "tiny_train_b1_xla",
    "model_train_remat",
)


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # Linux: KiB


def _labels(shape, seed=0):
    """Blocky synthetic labels (ground stripes + boxes + some 255), (1, X, Y, Z) int32."""
    import numpy as np

    rng = np.random.default_rng(seed)
    x, y, z = shape
    lab = np.zeros((1, x, y, z), np.int32)
    lab[..., : max(1, z // 8)] = rng.integers(9, 12)
    for _ in range(60):
        c = rng.integers(1, 20)
        x0, y0, z0 = rng.integers(0, x - 8), rng.integers(0, y - 8), rng.integers(0, z - 4)
        lab[0, x0 : x0 + rng.integers(2, 20), y0 : y0 + rng.integers(2, 20), z0 : z0 + rng.integers(1, 6)] = c
    lab[0, : x // 10, : y // 10] = 255
    return lab


def _time(fn, repeats, sync=None):
    """``(first call s, sorted steady-state times)``; ``sync`` waits for a result (default: JAX's)."""
    if sync is None:
        import jax

        sync = jax.block_until_ready
    t0 = time.perf_counter()
    sync(fn())
    first_s = time.perf_counter() - t0
    steps = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sync(fn())
        steps.append(time.perf_counter() - t0)
    steps.sort()
    return first_s, steps


def _head_bench(name: str, repeats: int, conv_impl: str) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from voxdet_jax.data.labels import class_weights
    from voxdet_jax.losses import LossWeights, voxdet_loss
    from voxdet_jax.nn.head import VoxDetHead
    from voxdet_jax.nn.options import BuildOptions
    from voxdet_jax.ops.voxnt import official_offsets, refine_labels_official, run_lengths

    remat = name.endswith("_remat")
    if conv_impl == "preset":
        from voxdet_jax.configs import get_model_config

        conv_impl = get_model_config("voxdet_l_semantickitti").conv_impl
    options = BuildOptions(conv_impl=conv_impl, remat=remat)
    head = VoxDetHead(128, 20, out_shape=(256, 256, 32), options=options, rngs=nnx.Rngs(0))
    head.eval()
    k1, k2 = jax.random.split(jax.random.key(0))
    cls = jax.random.normal(k1, (1, 128, 128, 16, 128), jnp.float32)
    box = jax.random.normal(k2, (1, 128, 128, 16, 128), jnp.float32)
    graphdef, params = nnx.split(head)
    if name == "head_fwd":

        @jax.jit
        def fwd(params, cls, box):
            return nnx.merge(graphdef, params)(cls, box)["logits"]

        compile_s, steps = _time(lambda: fwd(params, cls, box), repeats)
        ref = REF["head_fwd_s"]
    else:
        labels = jnp.asarray(_labels((256, 256, 32)))
        rl = run_lengths(labels)
        target, gt_off = refine_labels_official(labels, rl), official_offsets(rl)
        cw = jnp.asarray(class_weights())
        weights = LossWeights(aux_ce=0.0, aux_sem_scal=0.0, aux_geo_scal=0.0)

        @jax.jit
        def train(params, cls, box, target, gt_off, cw):  # targets as arguments: no constant folding
            def loss(params, cls, box):
                out = nnx.merge(graphdef, params)(cls, box)
                return voxdet_loss(out, target, gt_off, cw, weights)[0]

            return jax.value_and_grad(loss, argnums=(0, 1, 2))(params, cls, box)

        compile_s, steps = _time(lambda: train(params, cls, box, target, gt_off, cw), repeats)
        ref = REF["head_train_s"]
    med = float(np.median(steps))
    rss = _peak_rss_gb()
    return {
        "config": name,
        "conv_impl": conv_impl,
        "compile_s": round(compile_s, 2),
        "step_s": round(med, 3),
        "steps_s": [round(s, 3) for s in steps],
        "peak_rss_gb": round(rss, 3),
        "ref_torch_s": ref,
        "ratio_time_vs_torch": round(med / ref, 3),
        "ref_torch_peak_rss_gb": REF["head_peak_rss_gb"],
        "ratio_rss_vs_torch": round(rss / REF["head_peak_rss_gb"], 3),
    }


def _loss_bench(name: str, repeats: int) -> dict:
    """CE + sem_scal + geo_scal forward + backward at the label grid, JAX (``loss_train``) or torch."""
    import numpy as np

    from voxdet_jax.data.labels import class_weights  # NumPy only

    labels = _labels((256, 256, 32))
    logits = np.random.default_rng(0).standard_normal((1, 256, 256, 32, 20)).astype(np.float32)
    cw = class_weights()
    if name == "torch_loss_train":
        import _torch_head
        import torch
        import torch.nn.functional as F

        torch.set_num_threads(os.cpu_count() or 1)
        lg = torch.from_numpy(np.ascontiguousarray(np.moveaxis(logits, -1, 1))).requires_grad_(True)
        target, w = torch.from_numpy(labels).long(), torch.from_numpy(cw)

        def run():
            lg.grad = None
            ce = F.cross_entropy(lg, target, weight=w, ignore_index=255)
            loss = 3.0 * ce + _torch_head.sem_scal_loss(lg, target) + 5.0 * _torch_head.geo_scal_loss(lg, target)
            loss.backward()
            return loss.detach()

        first_s, steps = _time(run, repeats, sync=lambda r: r)
        extra = {"framework": f"torch {torch.__version__}", "first_call_s": round(first_s, 2)}
    else:
        import jax
        import jax.numpy as jnp

        from voxdet_jax.losses import classification_losses

        lg, target, w = jnp.asarray(logits), jnp.asarray(labels), jnp.asarray(cw)

        @jax.jit
        def train(lg, target, w):
            def loss(lg):
                ce, sem, geo = classification_losses(lg, target, w)
                return 3.0 * ce + sem + 5.0 * geo

            return jax.value_and_grad(loss)(lg)

        first_s, steps = _time(lambda: train(lg, target, w), repeats)
        extra = {"compile_s": round(first_s, 2)}
    return {
        "config": name,
        **extra,
        "step_s": round(float(np.median(steps)), 3),
        "steps_s": [round(t, 3) for t in steps],
        "peak_rss_gb": round(_peak_rss_gb(), 3),
    }


def _torch_head_bench(name: str, repeats: int) -> dict:
    """The released head in torch (experiments/_torch_head.py), same inputs and targets, no JAX imported."""
    import _torch_head
    import numpy as np
    import torch
    from bench_voxnt import torch_released_loop

    from voxdet_jax.data.labels import class_weights  # NumPy only: no JAX in this process

    torch.manual_seed(0)
    head = _torch_head.VoxDetHead(128, 20, out_shape=(256, 256, 32))
    cls = torch.randn(1, 128, 128, 128, 16)
    box = torch.randn(1, 128, 128, 128, 16)
    labels = torch.from_numpy(_labels((256, 256, 32)))
    rl = torch_released_loop(torch)(labels)  # (B, 6, X, Y, Z) official run lengths
    scale = torch.stack([rl[:, 0] + rl[:, 1], rl[:, 2] + rl[:, 3], rl[:, 4] + rl[:, 5]], 1)
    target = torch.where((labels == 1) & (scale > 30).any(1), 255, labels)  # the released car filter
    gt_off = rl.float() / torch.tensor([256.0, 256, 256, 256, 32, 32]).view(1, 6, 1, 1, 1)
    cw = torch.from_numpy(class_weights())
    torch.set_num_threads(os.cpu_count() or 1)
    if name == "torch_head_fwd":

        def run():
            with torch.no_grad():
                return head(cls, box)[0]

        ref = REF["head_fwd_s"]
    else:
        cls.requires_grad_(True)
        box.requires_grad_(True)

        def run():
            head.zero_grad(set_to_none=True)
            cls.grad = box.grad = None
            logits, offsets = head(cls, box)
            loss = _torch_head.head_loss(logits, offsets, target, gt_off, cw)
            loss.backward()
            return loss.detach()

        ref = REF["head_train_s"]
    first_s, steps = _time(run, repeats, sync=lambda r: r)  # torch CPU ops return when done
    med = float(np.median(steps))
    return {
        "config": name,
        "framework": f"torch {torch.__version__}",
        "threads": torch.get_num_threads(),
        "first_call_s": round(first_s, 2),
        "step_s": round(med, 3),
        "steps_s": [round(v, 3) for v in steps],
        "peak_rss_gb": round(_peak_rss_gb(), 3),
        "issue_torch_s": ref,
    }


def _model_bench(name: str, repeats: int, conv_impl: str, points: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax
    from flax import nnx

    from voxdet_jax.configs import get_model_config
    from voxdet_jax.data.labels import class_weights
    from voxdet_jax.losses import voxdet_loss
    from voxdet_jax.models import build_model
    from voxdet_jax.ops.voxnt import official_offsets, refine_labels_official, run_lengths

    if name.startswith("tiny"):
        cfg = get_model_config("tiny_synthetic")
        batch = 2 if "_b2" in name else 1
        if name.endswith("_xla"):
            cfg = cfg.replace(conv_impl="xla")
    else:
        cfg = get_model_config("voxdet_l_semantickitti").replace(remat=name.endswith("_remat"))
        batch = 1
    if conv_impl != "preset" and not name.endswith("_xla"):
        cfg = cfg.replace(conv_impl=conv_impl)
    model = build_model(cfg)
    model.train()
    rng = np.random.default_rng(0)
    fs = cfg.feature_shape
    gi = np.stack([rng.integers(0, s, (batch, points)) for s in fs], -1).astype(np.int32)
    pts = rng.normal(size=(batch, points, cfg.point_in_channels)).astype(np.float32)
    mask = np.ones((batch, points), bool)
    labels = jnp.asarray(np.concatenate([_labels(cfg.label_shape, s) for s in range(batch)]))
    cw = jnp.asarray(class_weights())
    tx = optax.adamw(1e-4, b1=0.9, b2=0.999, weight_decay=0.01)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    opt_state = tx.init(params)

    @jax.jit
    def step(params, rest, opt_state, pts, gi, mask, labels):
        rl = run_lengths(labels)
        target, gt_off = refine_labels_official(labels, rl), official_offsets(rl)

        def loss(params):
            m = nnx.merge(graphdef, params, jax.tree.map(lambda x: x, rest))
            out = m(pts, gi, mask)
            total, _ = voxdet_loss(out, target, gt_off, cw)
            return total, nnx.state(m, nnx.Not(nnx.Param))

        (total, new_rest), grads = jax.value_and_grad(loss, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), new_rest, opt_state, total

    args = (jnp.asarray(pts), jnp.asarray(gi), jnp.asarray(mask), labels)
    t0 = time.perf_counter()
    compiled = step.lower(params, rest, opt_state, *args).compile()
    compile_s = time.perf_counter() - t0
    steps = []
    state = (params, rest, opt_state)
    for _ in range(repeats):
        t0 = time.perf_counter()
        p, r, o, total = compiled(*state, *args)
        jax.block_until_ready(total)
        steps.append(time.perf_counter() - t0)
        state = (p, r, o)
    steps.sort()
    return {
        "config": name,
        "conv_impl": cfg.conv_impl,
        "remat": cfg.remat,
        "batch": batch,
        "points": points,
        "label_shape": list(cfg.label_shape),
        "compile_s": round(compile_s, 2),
        "step_s": round(float(np.median(steps)), 3),
        "steps_s": [round(s, 3) for s in steps],
        "loss": float(total),
        "peak_rss_gb": round(_peak_rss_gb(), 3),
    }


def _child(name: str, repeats: int, conv_impl: str, points: int) -> None:
    if name.startswith("torch_head"):
        row = _torch_head_bench(name, repeats)
    elif name in ("loss_train", "torch_loss_train"):
        row = _loss_bench(name, repeats)
    elif name.startswith("head"):
        row = _head_bench(name, repeats, conv_impl)
    else:
        row = _model_bench(name, repeats, conv_impl, points)
    print("RESULT " + json.dumps(row), flush=True)


def _run_child(name: str, args) -> dict:
    import psutil

    cmd = [sys.executable, __file__, "--child", name, "--repeats", str(args.repeats), "--conv-impl", args.conv_impl]
    cmd += ["--points", str(args.points if not name.startswith("tiny") else args.tiny_points)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ps = psutil.Process(proc.pid)
    peak, killed = 0.0, False
    while proc.poll() is None:
        try:
            peak = max(peak, ps.memory_info().rss / 1024**3)
        except psutil.Error:
            pass
        if peak > args.max_rss_gb:
            proc.kill()
            killed = True
            break
        if time.perf_counter() - t0 > args.timeout:
            proc.kill()
            break
        time.sleep(0.2)
    out, err = proc.communicate()
    for line in out.splitlines():
        if line.startswith("RESULT "):
            row = json.loads(line[7:])
            row["wall_s"] = round(time.perf_counter() - t0, 1)
            row["polled_peak_rss_gb"] = round(peak, 3)
            return row
    reason = "killed: RSS above --max-rss-gb" if killed else "failed or timed out"
    errs = [ln for ln in err.splitlines() if "Error" in ln or "error:" in ln]
    tail = {"stderr_errors": errs[-3:], "stderr_tail": err[-400:], "returncode": proc.returncode}
    return {"config": name, "error": reason, "polled_peak_rss_gb": round(peak, 3), **tail}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", default=",".join(ALL[:5]), help=f"comma separated, from {ALL + ('model_train',)}")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--conv-impl",
        default="winograd",
        choices=("preset", *CONV_IMPLS),
        help="3-D conv implementation of every JAX configuration but tiny_train_b1_xla (preset: the preset's own; "
        "for the head rows, the released preset's)",
    )
    ap.add_argument("--points", type=int, default=100_000, help="LiDAR points of the released-size model step")
    ap.add_argument("--tiny-points", type=int, default=20_000, help="points per sample of the tiny preset")
    ap.add_argument("--max-rss-gb", type=float, default=18.0)
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per configuration")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(args.child, args.repeats, args.conv_impl, args.points)
        return 0
    env = {"uptime_load": os.getloadavg(), "cpus": os.cpu_count(), "GLIBC_TUNABLES": os.environ.get("GLIBC_TUNABLES")}
    print(json.dumps(env), flush=True)
    rows = {}
    for name in args.configs.split(","):
        row = _run_child(name.strip(), args)
        rows[row["config"]] = row
        print(json.dumps(row), flush=True)
    summary = same_run_ratios(rows)
    if summary:
        print(json.dumps({"summary": summary}), flush=True)
    return 0


def same_run_ratios(rows: dict) -> dict:
    """JAX rows over the live torch rows measured in the same run: ``{config: {time, rss}}`` ratios."""
    out = {}
    for jax_name, torch_name in (
        ("head_fwd", "torch_head_fwd"),
        ("head_train", "torch_head_train"),
        ("head_train_remat", "torch_head_train"),
        ("loss_train", "torch_loss_train"),
    ):
        j, t = rows.get(jax_name), rows.get(torch_name)
        if not j or not t or "step_s" not in j or "step_s" not in t:
            continue
        out[jax_name] = {
            "step_s": j["step_s"],
            "torch_step_s": t["step_s"],
            "ratio_time": round(j["step_s"] / t["step_s"], 3),
            "peak_rss_gb": j["peak_rss_gb"],
            "torch_peak_rss_gb": t["peak_rss_gb"],
            "ratio_rss": round(j["peak_rss_gb"] / t["peak_rss_gb"], 3),
        }
    return out


if __name__ == "__main__":
    raise SystemExit(main())
