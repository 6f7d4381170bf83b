"""``voxdet-jax synth``: write a synthetic SemanticKITTI-layout tree (see :mod:`voxdet_jax.data.synthetic`)."""

from __future__ import annotations

import argparse
import json

from voxdet_jax.choices import PARKING

NAME = "synth"
HELP = (
    "write a synthetic street-scene benchmark in the SemanticKITTI layout (voxels, velodyne, calib, poses; "
    "with --camera also images, stereo depth and per-point labels)"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output root (gets sequences/SS/...); built atomically")
    p.add_argument("--sequences", default="00:8,08:2",
                   help="sequences and frame counts, 'SS:N,...' (default 00:8,08:2); test sequences 11-21 get no "
                        "ground truth, like the public test set (voxels/*.bin and velodyne only)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--faults", action="store_true",
                   help="inject label faults (car smears, isolated voxels); masks in voxels/NNNNNN.faults.npz")  # fmt: skip
    p.add_argument("--camera", action="store_true",
                   help="also render the left colour camera: sequences/SS/image_2/NNNNNN.png, the stereo-like depth "
                        "depth/sequences/SS/NNNNNN.npy and per-point labels sequences/SS/labels/NNNNNN.label")  # fmt: skip
    p.add_argument("--image-size", default=None, metavar="WxH",
                   help="camera image size with --camera (default 1241x376, KITTI 00-02; 1226x370 as 04 onwards)")  # fmt: skip
    p.add_argument("--parking", choices=PARKING, default="spaced",
                   help="how parked vehicles stand: spaced (default, the benchmark's) or rows (cars bumper to bumper, "
                        "touching same-class objects for instance studies)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def parse_image_size(text: str) -> tuple[int, int]:
    """``"1241x376"`` -> ``(1241, 376)`` (``(W, H)``); ``ValueError`` naming ``--image-size`` otherwise."""
    w, sep, h = str(text).lower().partition("x")
    if not sep or not w.strip().isdigit() or not h.strip().isdigit() or int(w) < 8 or int(h) < 8:
        raise ValueError(f"--image-size: expected WxH with W, H >= 8, like 1241x376, got {text!r}")
    return int(w), int(h)


def run(args: argparse.Namespace) -> int:
    from voxdet_jax.data.synthetic import write_sequences

    if args.seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
    if args.image_size is not None and not args.camera:
        raise ValueError("--image-size: only with --camera")
    image_size = parse_image_size(args.image_size) if args.image_size is not None else (1241, 376)
    from voxdet_jax.commands._validate import check_output_dir

    check_output_dir(args.out, "--out")
    try:
        info = write_sequences(args.out, args.sequences, seed=args.seed, faults=args.faults,
                               progress=not args.no_progress, overwrite=args.overwrite, camera=args.camera,
                               image_size=image_size, parking=args.parking)  # fmt: skip
    except ValueError as err:
        raise ValueError(f"--{err}" if str(err).startswith("sequences:") else str(err)) from None
    print(json.dumps(info))
    return 0
