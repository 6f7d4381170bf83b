"""``voxdet-jax synth``: write a synthetic SemanticKITTI-layout tree (see :mod:`voxdet_jax.data.synthetic`)."""

from __future__ import annotations

import argparse
import json

NAME = "synth"
HELP = "write a synthetic street-scene benchmark in the SemanticKITTI layout (voxels, velodyne, calib, poses)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output root (gets sequences/SS/...); built atomically")
    p.add_argument("--sequences", default="00:8,08:2",
                   help="sequences and frame counts, 'SS:N,...' (default 00:8,08:2); test sequences 11-21 get no "
                        "ground truth, like the public test set (voxels/*.bin and velodyne only)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--faults", action="store_true",
                   help="inject label faults (car smears, isolated voxels); masks in voxels/NNNNNN.faults.npz")  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from voxdet_jax.data.synthetic import write_sequences

    if args.seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
    from voxdet_jax.commands._validate import check_output_dir

    check_output_dir(args.out, "--out")
    try:
        info = write_sequences(args.out, args.sequences, seed=args.seed, faults=args.faults,
                               progress=not args.no_progress, overwrite=args.overwrite)  # fmt: skip
    except ValueError as err:
        raise ValueError(f"--{err}" if str(err).startswith("sequences:") else str(err)) from None
    print(json.dumps(info))
    return 0
