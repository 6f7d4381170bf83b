"""``voxdet-jax audit-labels DIR``: instance-scale statistics and abnormal-label report (see
:mod:`voxdet_jax.audit`)."""

from __future__ import annotations

import argparse

NAME = "audit-labels"
HELP = "per-class instance-scale histograms and abnormal labels (isolated voxels, over-long cars) of a dataset"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", metavar="DIR", help="SemanticKITTI-layout root (the folder holding sequences/)")
    p.add_argument("--out", default="label_audit",
                   help="report folder: instance_scales.{png,json}, abnormal_labels.json (default ./label_audit)")  # fmt: skip
    p.add_argument("--sequences", help="comma-separated sequences (default: all with voxels/*.label)")
    p.add_argument("--max-frames", type=int, help="audit at most this many frames")
    p.add_argument("--no-invalid", action="store_true", help="do not set .invalid voxels to 255 first")
    p.add_argument("--car-max", type=int, default=30, help="over-long car threshold, strict > (default 30)")
    p.add_argument("--grid", default="256,256,32", help="voxel grid X,Y,Z of the files (default 256,256,32)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from voxdet_jax import audit

    if not Path(args.root).is_dir():
        raise FileNotFoundError(f"dataset folder {args.root!r} not found")
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames: expected >= 1, got {args.max_frames}")
    seqs = [s.strip() for s in args.sequences.split(",") if s.strip()] if args.sequences else None
    if seqs is not None and not all(s.isdigit() for s in seqs):
        raise ValueError(f"--sequences: expected numbers like 00,08, got {args.sequences!r}")
    from voxdet_jax.commands._validate import check_output_dir
    from voxdet_jax.commands.render import _grid

    check_output_dir(args.out, "--out")

    result = audit.audit_tree(args.root, sequences=seqs, max_frames=args.max_frames,
                              apply_invalid=not args.no_invalid, car_max=args.car_max,
                              grid_shape=_grid(args.grid), progress=not args.no_progress)  # fmt: skip
    paths = audit.write_report(result, args.out)
    print(audit.format_report(result))
    for k, v in paths.items():
        print(f"{k}: {v}")
    return 0
