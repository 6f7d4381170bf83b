"""``voxdet-jax render``: PNG pictures of semantic occupancy (see :mod:`voxdet_jax.data.render`); with
``--instances`` / ``--boxes`` the objects of ``voxdet-jax instances`` over the labels."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "render"
HELP = "render labels (and a prediction) as bird's-eye / isometric PNGs with the official colours"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--labels", required=True,
                   help="ground truth: .npy (X, Y, Z) learning ids, or a SemanticKITTI voxel .label (raw ids)")  # fmt: skip
    p.add_argument("--pred", help="optional prediction (.npy learning ids or .label raw ids), same grid")
    p.add_argument("--invalid", help="optional .invalid for --labels (default: the sibling NNNNNN.invalid of a .label)")
    p.add_argument("--no-invalid", action="store_true", help="do not apply a sibling .invalid")
    p.add_argument("--offsets", help="optional .npy (X, Y, Z, 6) offset / run-length field: draw its 6 channels "
                   "(BEV at the top-most labelled voxel) instead of the class views")  # fmt: skip
    p.add_argument("--instances", help="optional .inst instance ids (uint16, the grid of --labels): voxels coloured "
                   "by instance and the instances' boxes drawn over the labels (tight extents, or --boxes)")  # fmt: skip
    p.add_argument("--boxes", help="optional JSON of `voxdet-jax instances` (NNNNNN.json): draw its box_voxels "
                   "(its grid must be the grid of --labels)")  # fmt: skip
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--view", choices=("bev", "iso", "both"), default="both", help="which views (default both)")
    p.add_argument("--title", help="figure title (default: the labels file name)")
    p.add_argument("--grid", default="256,256,32", help="grid X,Y,Z of .label files (default 256,256,32)")


def _grid(text: str) -> tuple[int, int, int]:
    try:
        g = tuple(int(v) for v in text.split(","))
    except ValueError:
        g = ()
    if len(g) != 3 or min(g) <= 0:
        raise ValueError(f"--grid: expected X,Y,Z like 256,256,32, got {text!r}")
    return g


def load_volume(path: str, grid, invalid: str | None = None, use_sibling_invalid: bool = True):
    """Learning-id volume from a ``.npy`` (an (X, Y, Z) or (1, X, Y, Z) array of SemanticKITTI learning ids
    ``0..19`` or 255, integers or integral floats like VoxDet's ``_1_1.npy``) or a ``.label`` (raw ids through the
    completion LUT, then ``.invalid`` -> 255 when given or found next to it). Any other value, an empty array or
    an unreadable file raises ``ValueError`` naming the file (values are never clipped)."""
    import numpy as np

    from voxdet_jax.data import semantickitti as sk
    from voxdet_jax.data.labels import IGNORE, SEMANTIC_KITTI
    from voxdet_jax.data.npfile import load_npy

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"labels file {str(p)!r} not found")
    if p.suffix == ".npy":
        arr = load_npy(p, "labels")
        if arr.ndim == 4 and arr.shape[0] == 1:
            arr = arr[0]
        if arr.ndim != 3 or arr.size == 0:
            raise ValueError(f"{str(p)!r}: expected a non-empty (X, Y, Z) array, got shape {arr.shape}")
        if np.issubdtype(arr.dtype, np.floating):  # VoxDet's _1_1.npy targets are float32
            if not np.isfinite(arr).all() or not np.array_equal(arr, np.round(arr)):
                raise ValueError(f"{str(p)!r}: expected integral learning ids, found non-integer or NaN values")
            arr = arr.astype(np.int64)
        if not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{str(p)!r}: expected integer learning ids, got dtype {arr.dtype}")
        c = SEMANTIC_KITTI.num_classes
        bad = (arr < 0) | ((arr >= c) & (arr != IGNORE))
        if bad.any():
            vals = np.unique(arr[bad])[:10].tolist()
            raise ValueError(
                f"{str(p)!r}: {int(bad.sum())} voxels hold {vals}, not learning ids 0..{c - 1} or {IGNORE} "
                "(raw ids? give the .label file instead)"
            )
        return arr.astype(np.uint8)
    if p.suffix == ".label":
        raw = sk.read_label(p, grid)
        inv_path = Path(invalid) if invalid else (p.with_suffix(".invalid") if use_sibling_invalid else None)
        if invalid and not inv_path.is_file():
            raise FileNotFoundError(f"invalid file {str(inv_path)!r} not found")
        inv = sk.read_bitfile(inv_path, grid) if inv_path is not None and inv_path.is_file() else None
        return sk.make_target(raw, inv, source=p)
    raise ValueError(f"{str(p)!r}: expected a .npy or .label file")


def load_instances(path: str, grid):
    """``--instances``: a ``.inst`` file (:func:`voxdet_jax.data.semantickitti.read_instances`) at the grid of
    ``--labels``; a file of another size is a one-line error naming both."""
    from voxdet_jax.data import semantickitti as sk

    if Path(path).suffix != ".inst":
        raise ValueError(f"--instances {path!r}: expected a .inst file (uint16 instance ids)")
    try:
        return sk.read_instances(path, tuple(grid))
    except ValueError as err:
        raise ValueError(f"--instances: {err} (the grid of --labels is {tuple(grid)})") from None


def load_boxes(path: str, grid):
    """``--boxes``: ``(ids (N,), boxes (N, 6))`` from the JSON ``voxdet-jax instances`` writes (its ``grid`` must
    be the grid of ``--labels``; each instance's ``id`` and ``box_voxels``)."""
    import json

    import numpy as np

    try:
        doc = json.loads(Path(path).read_text())
        rows = doc["instances"]
        ids = np.array([int(r["id"]) for r in rows], np.int64)
        boxes = np.array([[float(v) for v in r["box_voxels"]] for r in rows], np.float64).reshape(-1, 6)
        file_grid = tuple(int(g) for g in doc["grid"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as err:
        raise ValueError(f"--boxes {path!r}: expected the JSON of `voxdet-jax instances` (grid, instances with "
                         f"id and box_voxels [x0, x1, y0, y1, z0, z1]): {type(err).__name__}: {err}") from None  # fmt: skip
    if file_grid != tuple(grid):
        raise ValueError(f"--boxes {path!r}: its boxes are on a {file_grid} grid, --labels is {tuple(grid)}")
    return ids, boxes


def run(args: argparse.Namespace) -> int:
    import time

    from voxdet_jax.commands._validate import check_input_file

    grid = _grid(args.grid)
    for flag in ("labels", "pred", "invalid", "offsets", "instances", "boxes"):
        if getattr(args, flag) is not None:
            check_input_file(getattr(args, flag), f"--{flag}")
    if Path(args.out).is_dir():
        raise IsADirectoryError(f"--out {args.out!r}: expected a .png file name, got a directory")
    from voxdet_jax.commands._validate import check_output_dir

    check_output_dir(str(Path(args.out).parent), "--out")
    from voxdet_jax.data import render

    t0 = time.perf_counter()
    gt = load_volume(args.labels, grid, args.invalid, not args.no_invalid)
    title = args.title or Path(args.labels).name
    if (args.instances or args.boxes) and (args.offsets or args.pred):
        raise ValueError("--instances/--boxes: draw them without --pred and --offsets (one kind of picture at a time)")
    if args.instances or args.boxes:
        ids = load_instances(args.instances, gt.shape) if args.instances else None
        box_ids, boxes = load_boxes(args.boxes, gt.shape) if args.boxes else (None, None)
        try:
            out = render.save_instances(args.out, gt, ids, boxes, box_ids=box_ids, title=title, view=args.view)
        except ValueError as err:
            if args.boxes and str(err).startswith("box"):
                raise ValueError(f"--boxes {args.boxes!r}: {err}") from None
            raise
    elif args.offsets:
        from voxdet_jax.data.npfile import load_npy

        off = load_npy(args.offsets, "--offsets")
        if off.size == 0:
            raise ValueError(f"--offsets {args.offsets!r}: empty array of shape {off.shape}")
        try:
            out = render.save_offsets(args.out, off, labels=gt, title=args.title)
        except ValueError as err:
            raise ValueError(f"--offsets {args.offsets!r}: {err}") from None
    elif args.pred:
        try:
            pred = load_volume(args.pred, grid, None, False)
        except ValueError as err:
            raise ValueError(f"--pred: {err}") from None
        if pred.shape != gt.shape:
            raise ValueError(f"--pred: expected shape {gt.shape} (like --labels), got {pred.shape}")
        out = render.save_comparison(args.out, gt, pred, title=title, view=args.view)
    else:
        out = render.save_scene(args.out, gt, title=title, view=args.view)
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)")
    return 0
