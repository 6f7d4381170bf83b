"""Benchmark of VoxNT run lengths (``voxdet_jax.ops.voxnt.run_lengths``) side by side with the references.

Prints JSON lines, one per (shape, implementation), all measured in the same run on the same labels:

* ``jax_assoc_scan``: the shipped ``run_lengths`` as a user calls it: the segmented scan in position form
  (``associative_scan(jnp.maximum)`` over the uint8 positions of run starts / ends), every axis scanned on a 3-D
  view with a long contiguous inner extent (x in place, y and z on transposed labels), run as two XLA programs
  (the scans, then the channel-last int32 output);
* ``jax_assoc_scan_one_program``: the same as ONE jitted program -- what ``run_lengths`` costs inside an enclosing
  ``jit`` (XLA:CPU fuses the scans' tail into the output loop);
* ``jax_assoc_scan_count_monoid``: the packed segmented-count monoid (int16 ``f * F + c``, both directions of an
  axis in one scan), two programs, same layout;
* ``jax_assoc_scan_y_in_place``: the shipped scan with y scanned in place on ``(B*X, Y, Z)`` (two programs);
* ``jax_assoc_scan_native``: every axis scanned in place, Z along the minor axis (two programs);
* ``jax_assoc_scan_pairs``: the unpacked ``(int32 count, bool flag)`` monoid, one scan per direction;
* ``numpy_sequential``: ``_voxnt_reference.sequential_run_lengths`` (this folder; the tests' reference), a NumPy
  port of the released loop (sliced steps, vectorised over the other axes);
* ``torch_released_loop`` (when torch is installed): a torch port of ``compute_all_direction_distances``, channel
  first ``(B, 6, X, Y, Z)`` as released: ``L - 1`` sliced steps per axis (255 + 255 + 31 at 256x256x32) for the
  ``+`` direction, and the same on ``flip``-ped labels for ``-``.

Fields: ``compile_s`` (first call, JAX only), ``median_ms`` / ``min_ms`` / ``max_ms`` over ``--repeats`` (>= 7)
steady-state runs (``block_until_ready``), ``cpu_median_ms`` (process CPU time, all threads: less sensitive to
other processes competing for the cores than wall time), ``gbps`` = effective bandwidth of the median (bytes = uint8 labels read
once + six int32 outputs written), ``vs_torch`` = torch median / this median, and ``matches`` (output equal to
the NumPy reference, checked once before timing). The JAX runs are interleaved round-robin so that CPU contention
from other processes hits them alike; the last line (``"summary"``) lists the best medians.

Memory allocation matters on CPU (fresh 50 MB output buffers fault in pages on every call), so by default the
script re-executes itself with ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` (transparent huge pages for malloc);
``--no-hugetlb`` keeps the environment as it is. Both are reported in each line (``hugetlb``).

Usage: ``python experiments/bench_voxnt.py [--shapes 1,256,256,32 4,256,256,32] [--repeats 9] [--no-torch]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HUGETLB = "glibc.malloc.hugetlb=1"


def blocky_labels(shape: tuple[int, int, int, int], seed: int = 0) -> np.ndarray:
    """Street-like blocky uint8 labels: ground layers, random boxes of classes 1..19, some 255 boxes."""
    rng = np.random.default_rng(seed)
    b, x, y, z = shape
    lab = np.zeros(shape, np.uint8)
    lab[..., : max(1, z // 4)] = 9  # road
    lab[:, :, : y // 4, : max(1, z // 4) + 1] = 11  # sidewalk
    for i in range(b):
        for _ in range(80):
            x0, y0, z0 = rng.integers(0, x), rng.integers(0, y), rng.integers(0, z)
            dx, dy, dz = rng.integers(1, 40), rng.integers(1, 40), rng.integers(1, 12)
            lab[i, x0 : x0 + dx, y0 : y0 + dy, z0 : z0 + dz] = rng.choice([1, 255, 13, 15, 18])
    return lab


def torch_released_loop(torch):
    """A torch port of ``compute_all_direction_distances``: ``(B, X, Y, Z)`` -> int32 ``(B, 6, X, Y, Z)``."""

    def positive(label, dim):
        run = torch.ones_like(label, dtype=torch.int32)
        for i in range(label.shape[dim] - 2, -1, -1):
            same = label.select(dim, i) == label.select(dim, i + 1)
            run.select(dim, i).copy_(torch.where(same, run.select(dim, i + 1) + 1, 1))
        return run

    def fn(label):
        out = []
        for dim in (1, 2, 3):
            out.append(positive(label, dim))
            out.append(positive(label.flip(dim), dim).flip(dim))
        return torch.stack(out, 1)

    return fn


def _time(fn, repeats: int) -> tuple[list[float], list[float]]:
    """Wall and process-CPU seconds of ``repeats`` calls."""
    ts, cs = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return ts, cs


def _stats(timed: tuple[list[float], list[float]], nbytes: int) -> dict:
    ts, cs = timed
    med = float(np.median(ts))
    return {
        "median_ms": round(med * 1e3, 3),
        "min_ms": round(min(ts) * 1e3, 3),
        "max_ms": round(max(ts) * 1e3, 3),
        "cpu_median_ms": round(float(np.median(cs)) * 1e3, 3),
        "runs": len(ts),
        "gbps": round(nbytes / med / 1e9, 2),
    }


def bench_shape(shape, repeats: int, use_torch: bool, hugetlb: bool) -> list[dict]:
    import jax
    from _voxnt_reference import sequential_run_lengths as numpy_sequential

    from voxdet_jax.ops import voxnt

    labels = blocky_labels(shape)
    nbytes = labels.size * (1 + 6 * 4)
    ref = numpy_sequential(labels)
    common = {"shape": list(shape), "hugetlb": hugetlb, "backend": jax.default_backend()}
    rows = []

    jax_impls = {
        "jax_assoc_scan": voxnt.run_lengths,
        "jax_assoc_scan_one_program": jax.jit(voxnt._run_lengths_impl),
        "jax_assoc_scan_count_monoid": lambda lab: voxnt._run_lengths_two_programs(lab, method="count_monoid"),
        "jax_assoc_scan_y_in_place": lambda lab: voxnt._run_lengths_two_programs(lab, layout="y_in_place"),
        "jax_assoc_scan_native": lambda lab: voxnt._run_lengths_two_programs(lab, layout="native"),
        "jax_assoc_scan_pairs": jax.jit(voxnt._run_lengths_pair_monoid),
    }
    dev_labels = jax.device_put(labels)
    compiled, times = {}, {}
    for name, fn in jax_impls.items():
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(dev_labels))
        compiled[name] = (time.perf_counter() - t0, bool(np.array_equal(np.asarray(out), ref)))
        times[name] = ([], [])
    for _ in range(repeats):  # round-robin: contention from other processes hits every variant alike
        for name, fn in jax_impls.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn(dev_labels))
            times[name][0].append(time.perf_counter() - t0)
            times[name][1].append(time.process_time() - c0)
    for name in jax_impls:
        comp, ok = compiled[name]
        rows.append({"impl": name, **common, "compile_s": round(comp, 3), **_stats(times[name], nbytes), "matches": ok})

    seq_repeats = max(7, min(repeats, 7))
    rows.append(
        {
            "impl": "numpy_sequential",
            **common,
            **_stats(_time(lambda: numpy_sequential(labels), seq_repeats), nbytes),
            "matches": True,
        }
    )
    if use_torch:
        try:
            import torch
        except ImportError:
            rows.append({"impl": "torch_released_loop", **common, "skipped": "torch not installed"})
        else:
            fn = torch_released_loop(torch)
            lab_t = torch.from_numpy(labels)
            with torch.no_grad():
                out = fn(lab_t)
                ok = bool(np.array_equal(out.numpy().transpose(0, 2, 3, 4, 1), ref))
                ts = _time(lambda: fn(lab_t), seq_repeats)
            rows.append(
                {
                    "impl": "torch_released_loop",
                    **common,
                    "torch": torch.__version__,
                    "torch_threads": torch.get_num_threads(),
                    **_stats(ts, nbytes),
                    "matches": ok,
                }
            )
    torch_med = next((r["median_ms"] for r in rows if r["impl"] == "torch_released_loop" and "median_ms" in r), None)
    for r in rows:
        if torch_med and "median_ms" in r:
            r["vs_torch"] = round(torch_med / r["median_ms"], 2)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--shapes", nargs="+", default=["1,256,256,32", "4,256,256,32"], help="B,X,Y,Z ...")
    parser.add_argument("--repeats", type=int, default=9, help="timed runs per implementation (>= 7)")
    parser.add_argument("--no-torch", action="store_true", help="skip the torch port of the released loop")
    parser.add_argument("--no-hugetlb", action="store_true", help=f"do not re-exec with GLIBC_TUNABLES={HUGETLB}")
    args = parser.parse_args(argv)
    if args.repeats < 7:
        parser.error("--repeats must be >= 7")
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    if not args.no_hugetlb and HUGETLB not in tunables:
        env = dict(os.environ, GLIBC_TUNABLES=":".join(t for t in (tunables, HUGETLB) if t))
        os.execve(sys.executable, [sys.executable, *sys.argv], env)
    hugetlb = HUGETLB in os.environ.get("GLIBC_TUNABLES", "")
    shapes = [tuple(int(s) for s in spec.split(",")) for spec in args.shapes]
    best = {}
    for shape in shapes:
        if len(shape) != 4:
            parser.error(f"--shapes: expected B,X,Y,Z, got {shape}")
        for row in bench_shape(shape, args.repeats, not args.no_torch, hugetlb):
            print(json.dumps(row), flush=True)
            if "median_ms" in row:
                best[f"{row['impl']}@{'x'.join(map(str, shape))}"] = row["median_ms"]
    print(json.dumps({"summary": "median_ms", **best, "load_avg_1m": round(os.getloadavg()[0], 2)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
