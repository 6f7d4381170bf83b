"""Cost of converting a full-size VoxDet-L state dict (22.08M params): abstract fill vs init-then-load, export, files.

Side by side in one run (medians of ``--repeats``; wall and process CPU seconds, the shared CPU makes wall noisy):

* ``from_torch`` (abstract ``nnx.eval_shape`` model filled from the state dict; what ``voxdet-jax convert`` does)
  vs the reference ``build_model`` (random init) + ``load_torch_state_dict`` (the obvious way);
* ``to_torch`` (export back to the official layout);
* reading the state dict from ``.npz`` / ``.safetensors`` / a Lightning ``.ckpt`` (torch.load weights_only).

Prints JSON lines. Usage: ``python experiments/bench_convert.py [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import jax
from flax import nnx

from voxdet_jax.configs import get_model_config
from voxdet_jax.models import build_model
from voxdet_jax.porting.checkpoints import read_state_dict, write_state_dict
from voxdet_jax.porting.convert import from_torch, to_torch
from voxdet_jax.porting.torch_state import load_torch_state_dict


def _time(fn, repeats):
    walls, cpus = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        if isinstance(out, nnx.Module):
            jax.block_until_ready(nnx.state(out))
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cfg = get_model_config("voxdet_l_semantickitti")
    sd = to_torch(from_torch(to_torch(build_model(cfg), prefix=""), cfg), prefix="")
    mb = sum(v.nbytes for v in sd.values()) / 2**20

    def reference():
        m = build_model(cfg)
        load_torch_state_dict(m, sd)
        return m

    rows = []
    ours = _time(lambda: from_torch(sd, cfg), args.repeats)
    ref = _time(reference, args.repeats)
    rows.append(dict(bench="from_torch_full_size", impl="abstract_fill", wall_s=ours[0], cpu_s=ours[1], mb=mb))
    rows.append(dict(bench="from_torch_full_size", impl="reference_init_then_load", wall_s=ref[0], cpu_s=ref[1], mb=mb))
    rows.append(
        dict(bench="from_torch_full_size", impl="ratio_ref_over_ours", wall=ref[0] / ours[0], cpu=ref[1] / ours[1])
    )
    model = from_torch(sd, cfg)
    exp = _time(lambda: to_torch(model), args.repeats)
    rows.append(dict(bench="to_torch_full_size", impl="export", wall_s=exp[0], cpu_s=exp[1], mb=mb))
    with tempfile.TemporaryDirectory() as tmp:
        for suffix in (".npz", ".safetensors", ".ckpt"):
            path = write_state_dict(sd, Path(tmp) / f"sd{suffix}")
            t = _time(lambda p=path: read_state_dict(p), args.repeats)
            rows.append(
                dict(bench="read_state_dict", impl=suffix, wall_s=t[0], cpu_s=t[1], mb=path.stat().st_size / 2**20)
            )
    for r in rows:
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}))


if __name__ == "__main__":
    main()
