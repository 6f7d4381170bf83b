"""Host-side data costs at the full SemanticKITTI grid (256x256x32), each next to its reference.

Prints one JSON line per measurement: median seconds over ``--repeats`` runs (the slow references run once)
and the ratio reference / ours.

* target decode from the official files (``.label`` + ``.invalid`` -> remap + 255) vs a row of the label cache;
* ``downsample_labels`` (vectorised) vs the LMSCNet per-block loop (the official ``_1_2`` generator);
* ``preprocess_points`` on a 120k-point scan (the official code has no fixed-P step; reported alone).

Run: ``python experiments/bench_data.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data.cache import build_label_cache
from voxdet_jax.data.lidar import downsample_labels, preprocess_points


def timeit(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def emit(**kw):
    print(json.dumps(kw), flush=True)


def scene(seed=0):
    """A street-like label volume: ground layer, boxes of objects, 255 holes, empty air."""
    rng = np.random.default_rng(seed)
    lab = np.zeros(sk.GRID_SHAPE, np.uint8)
    lab[:, :, :8] = 9
    for _ in range(200):
        x, y = rng.integers(0, 240, 2)
        c = rng.integers(1, 20)
        lab[x : x + rng.integers(3, 20), y : y + rng.integers(3, 12), 8 : 8 + rng.integers(2, 15)] = c
    lab[rng.random(sk.GRID_SHAPE) < 0.1] = 255
    return lab


def lmscnet_loop(label, ds):
    sx, sy, sz = (s // ds for s in label.shape)
    out = np.zeros((sx, sy, sz), np.uint8)
    t = 0.95 * ds**3
    for x in range(sx):
        for y in range(sy):
            for z in range(sz):
                b = label[x * ds : (x + 1) * ds, y * ds : (y + 1) * ds, z * ds : (z + 1) * ds].ravel()
                c0, c255 = int((b == 0).sum()), int((b == 255).sum())
                if c0 + c255 > t:
                    out[x, y, z] = 0 if c0 > c255 else 255
                else:
                    out[x, y, z] = np.argmax(np.bincount(b[(b > 0) & (b < 255)]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    r = args.repeats
    lab = scene()

    with tempfile.TemporaryDirectory() as tmp:
        layout = sk.SemanticKittiLayout(Path(tmp) / "ds")
        raw = np.asarray(sk._labels.SEMANTIC_KITTI.learning_map_inv, np.uint16)[np.where(lab == 255, 0, lab)]
        layout.write_frame("08", 0, raw_label=raw, invalid=lab == 255, occupancy=lab > 0)
        t_files = timeit(lambda: layout.load_target("08", 0), r)
        cache = build_label_cache(layout, Path(tmp) / "cache", [("08", "000000")])
        t_cache = timeit(lambda: cache[0], r)
        np.testing.assert_array_equal(cache[0], layout.load_target("08", 0))
        emit(bench="target_decode", grid=list(sk.GRID_SHAPE), files_s=t_files, cache_s=t_cache,
             ratio_files_over_cache=t_files / t_cache)  # fmt: skip

    t_vec = timeit(lambda: downsample_labels(lab, 2), r)
    t0 = time.perf_counter()
    ref = lmscnet_loop(lab, 2)
    t_loop = time.perf_counter() - t0
    assert np.array_equal(ref, downsample_labels(lab, 2))
    emit(bench="downsample_labels_x2", ours_s=t_vec, lmscnet_loop_s=t_loop, ratio=t_loop / t_vec, equal=True)

    rng = np.random.default_rng(0)
    pts = np.concatenate(
        [rng.uniform([-80, -80, -3], [80, 80, 3], (120_000, 3)), rng.random((120_000, 1))], axis=1
    ).astype(np.float32)
    gen = np.random.default_rng(1)
    t_pp = timeit(lambda: preprocess_points(pts, max_points=65536, rng=gen), r)
    n_in = int(preprocess_points(pts, max_points=None)["point_mask"].sum())
    emit(bench="preprocess_points", n_points=120_000, n_in_range=n_in, max_points=65536, ours_s=t_pp)


if __name__ == "__main__":
    main()
