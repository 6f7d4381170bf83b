"""Benchmark of instance extraction (``voxdet_jax.ops.instances``) beside the connected-components baseline.

At the released size (one frame of 256x256x32 logits with 20 classes, 64x64x8 offsets), on a synthetic street
scene (:func:`voxdet_jax.data.synthetic.generate_scene`) with model-like outputs: logits ``4 * one_hot(truth) +
N(0, 0.5^2)`` (argmax = truth) and the scene's own VoxNT offsets (``official_offsets`` of its run lengths, taken at the anchors) with
``N(0, 0.005)`` noise. Prints one JSON line per method, measured in the same run, interleaved round-robin so
that CPU contention hits both alike:

* ``offsets``: :func:`~voxdet_jax.ops.instances.extract_instances` (argmax + confidence + proposals in one jitted
  program, then the NumPy grouping and assignment), from logits and offsets as a model returns them;
* ``components``: the baseline, the jitted argmax + confidence (``semantics_and_confidence``), then
  :func:`~voxdet_jax.ops.instances.connected_components` (26-connected, class-aware, scipy.ndimage).

Fields: ``compile_s`` (first call), ``median_ms`` / ``min_ms`` / ``max_ms`` over ``--repeats`` steady-state calls
(wall), ``cpu_median_ms`` (process CPU time), ``instances`` (found), ``vs_components`` (baseline median / this
median). The target (issue 21) is <= 0.5 s per frame for ``offsets`` on this 2-core CPU. Re-executes itself with
``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` unless ``--no-hugetlb`` (both sides run in the same environment).

Usage: ``python experiments/bench_instances.py [--repeats 9] [--seed 0] [--no-hugetlb]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

HUGETLB = "glibc.malloc.hugetlb=1"


def model_like_outputs(seed: int):
    """``(logits (1, 256, 256, 32, 20) float32, offsets (1, 64, 64, 8, 6) float32, scene)``: see the module doc."""
    import jax

    from voxdet_jax.data.synthetic import generate_scene
    from voxdet_jax.ops import voxnt

    scene = generate_scene(seed)
    labels = scene.labels_clean[None]
    rng = np.random.default_rng(seed)
    logits = 4.0 * np.eye(20, dtype=np.float32)[labels] + 0.5 * rng.standard_normal(labels.shape + (20,), np.float32)
    off = np.asarray(jax.device_get(voxnt.official_offsets(voxnt.run_lengths(labels))))[:, ::4, ::4, ::4]
    off = np.clip(off + rng.normal(0, 0.005, off.shape).astype(np.float32), 0.0, 1.0)
    return logits, off, scene


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-hugetlb", action="store_true")
    args = ap.parse_args(argv)
    if args.repeats < 3:
        ap.error("--repeats: expected >= 3")
    if not args.no_hugetlb and os.environ.get("GLIBC_TUNABLES") != HUGETLB:
        os.environ["GLIBC_TUNABLES"] = HUGETLB
        os.execv(sys.executable, [sys.executable, *sys.argv])

    import jax
    import jax.numpy as jnp

    from voxdet_jax.data.labels import SEMANTIC_KITTI
    from voxdet_jax.ops import instances

    logits_np, offsets_np, _ = model_like_outputs(args.seed)
    logits, offsets = jnp.asarray(logits_np), jnp.asarray(offsets_np)
    things = SEMANTIC_KITTI.thing_ids()

    def offsets_method():
        return instances.extract_instances(logits, offsets, thing_ids=things)[0]

    def components_method():
        sem, conf = jax.device_get(instances.semantics_and_confidence(logits))
        return instances.connected_components(sem[0], thing_ids=things, scores=conf[0])

    methods = {"offsets": offsets_method, "components": components_method}
    compile_s, found = {}, {}
    for name, fn in methods.items():
        t0 = time.perf_counter()
        found[name] = len(fn())
        compile_s[name] = time.perf_counter() - t0
    wall = {k: [] for k in methods}
    cpu = {k: [] for k in methods}
    for _ in range(args.repeats):
        for name, fn in methods.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    base = statistics.median(wall["components"])
    env = {"jax": jax.__version__, "hugetlb": os.environ.get("GLIBC_TUNABLES") == HUGETLB, "cpus": os.cpu_count()}
    for name in methods:
        med = statistics.median(wall[name])
        row = {
            "bench": "instances", "method": name, "logits": list(logits.shape), "offsets": list(offsets.shape),
            "compile_s": round(compile_s[name], 3), "median_ms": round(1e3 * med, 1),
            "min_ms": round(1e3 * min(wall[name]), 1), "max_ms": round(1e3 * max(wall[name]), 1),
            "cpu_median_ms": round(1e3 * statistics.median(cpu[name]), 1), "instances": found[name],
            "vs_components": round(base / med, 3), "repeats": args.repeats, **env,
        }  # fmt: skip
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
