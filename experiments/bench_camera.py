"""Benchmarks of the camera model's ops and of the whole camera model; prints JSON lines.

Each part lives in ``experiments/_bench_camera_<part>.py`` and exposes ``cases(quick: bool)``, a generator of
JSON-able records measured side by side with a torch implementation of the same maths in the same run (medians of
several runs, ratios, peak memory; each module's docstring says how it measures). Parts:

* ``na``: the neighbourhood cross-attention of the DepthAggregation (48x160, 112 channels, kernel 5) vs torch;
* ``dfa3d``: DFA3D depth-weighted deformable attention at the released size (262,144 queries, 8 heads, 8 points,
  value map 48x160, 112 depth bins) vs a vectorised torch gather implementation;
* ``lss``: LSS lift + splat at the released size (D=112, 48x160, C=128, grid 128x128x16) vs torch scatter-add;
* ``model``: the whole camera model at the released size (compile time, forward, peak RSS).

Every part runs in its own subprocess, so that one part's memory does not inflate the next one's peak.

Usage: ``python experiments/bench_camera.py [--parts na,dfa3d,lss,model] [--quick]`` (``--quick``: reduced sizes,
a smoke test in well under a minute per part; the figures worth reporting come from the full sizes on a quiet
machine). Set ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` before starting, if at all, for both sides alike: it
applies to the whole process tree.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

PARTS = ("na", "dfa3d", "lss", "voxformer", "model")
HERE = Path(__file__).resolve().parent


def _available(part: str) -> bool:
    return (HERE / f"_bench_camera_{part}.py").exists()


def run_part(part: str, quick: bool) -> None:
    """Print the JSON lines of one part (in this process)."""
    sys.path.insert(0, str(HERE))
    module = importlib.import_module(f"_bench_camera_{part}")
    for record in module.cases(quick):
        print(json.dumps({"part": part, **record}), flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {','.join(PARTS)}")
    parser.add_argument("--quick", action="store_true", help="reduced sizes (smoke test)")
    parser.add_argument("--_run", dest="run", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.run:
        run_part(args.run, args.quick)
        return 0
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        parser.error(f"--parts must be a subset of {','.join(PARTS)}, got {','.join(unknown)}")
    rc = 0
    for part in parts:
        if not _available(part):
            print(json.dumps({"part": part, "skipped": f"experiments/_bench_camera_{part}.py is not there"}))
            continue
        cmd = [sys.executable, str(Path(__file__).resolve()), "--_run", part] + (["--quick"] if args.quick else [])
        proc = subprocess.run(cmd, env=os.environ.copy())
        if proc.returncode:
            print(json.dumps({"part": part, "error": f"exited {proc.returncode}"}), flush=True)
            rc = 1
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
