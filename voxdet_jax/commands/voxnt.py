"""``voxdet-jax voxnt``: VoxNT offsets of a label volume and its per-class instance-scale summary.

With ``--labels FILE.npy`` (an ``(X, Y, Z)`` or ``(B, X, Y, Z)`` integer array, values 0..255, 255 = ignore),
``--labels NNNNNN.label`` (a SemanticKITTI voxel label file: raw uint16 ids of a ``--grid`` volume, mapped to
learning ids, the sibling ``.invalid`` applied) or, without it, a generated demo street scene
(:func:`voxdet_jax.data.synthetic.generate_scene`, the full SemanticKITTI grid by default): with ``--out`` writes
the 6-channel official-normalised offsets (:func:`voxdet_jax.ops.voxnt.official_offsets`, float32
``(..., X, Y, Z, 6)`` matching the input's rank, 50 MB at the full grid) atomically (nothing is written without
``--out``), and prints per class the voxel count and the 5 / 50 / 95 % quantiles of the instance scale
``l = R+ + R-`` per axis (official convention: run length + 1, in voxels).
"""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "voxnt"
HELP = "VoxNT offsets of a label volume (or a demo scene) and per-class instance-scale statistics"

QUANTILES = (5.0, 50.0, 95.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--labels", metavar="FILE",
                        help="(X, Y, Z) or (B, X, Y, Z) integer learning ids (.npy), or a SemanticKITTI voxel .label")  # fmt: skip
    parser.add_argument("--out", metavar="FILE.npy", default=None,
                        help="write the offsets here (float32 (..., X, Y, Z, 6)); default: not written")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the statistics as JSON instead of a table")
    parser.add_argument("--seed", type=int, default=0, help="demo scene seed (without --labels)")
    parser.add_argument(
        "--grid",
        default="256,256,32",
        metavar="X,Y,Z",
        help="demo scene grid (without --labels; Z >= 16), or the grid of a --labels .label file",
    )


def _load_labels(path: str, grid: str):

    from voxdet_jax.commands._validate import check_input_file

    p = check_input_file(path, "--labels")
    if p.suffix == ".label":
        from voxdet_jax.commands.render import _grid, load_volume

        try:
            return load_volume(str(p), _grid(grid))
        except ValueError as err:
            raise ValueError(f"--labels: {err}") from None
    if p.suffix != ".npy":
        raise ValueError(f"--labels: expected a .npy label array or a SemanticKITTI voxel .label, got {str(p)!r}")
    from voxdet_jax.data.npfile import load_npy

    arr = load_npy(p, "--labels")
    if arr.ndim not in (3, 4):
        raise ValueError(f"--labels: expected an (X, Y, Z) or (B, X, Y, Z) label array, got shape {arr.shape}")
    return arr


def _demo_labels(seed: int, grid: str):
    from voxdet_jax.data.synthetic import generate_scene

    try:
        shape = tuple(int(s) for s in grid.split(","))
    except ValueError:
        raise ValueError(f"--grid: expected X,Y,Z integers, got {grid!r}") from None
    return generate_scene(seed, grid_shape=shape).labels


def class_name(c: int) -> str:
    from voxdet_jax.data.labels import IGNORE, SEMANTIC_KITTI_CLASSES

    if c == IGNORE:
        return "ignore"
    return SEMANTIC_KITTI_CLASSES[c] if 0 <= c < len(SEMANTIC_KITTI_CLASSES) else f"class {c}"


def scale_statistics(labels, scales) -> list[dict]:
    """Per label value: voxel count and the 5/50/95 % quantiles of each axis's scale.

    ``labels`` ``(..., X, Y, Z)`` int, ``scales`` ``(..., X, Y, Z, 3)`` int (from ``instance_scales``).
    """
    import numpy as np

    flat = labels.reshape(-1)
    sc = scales.reshape(-1, 3)
    order = np.argsort(flat, kind="stable")
    values, starts, counts = np.unique(flat[order], return_index=True, return_counts=True)
    rows = []
    for v, s, n in zip(values.tolist(), starts.tolist(), counts.tolist(), strict=True):
        sel = sc[order[s : s + n]]
        q = np.percentile(sel, QUANTILES, axis=0)  # (3 quantiles, 3 axes)
        rows.append(
            {
                "id": int(v),
                "name": class_name(int(v)),
                "voxels": int(n),
                "scale": {
                    ax: {"p5": float(q[0, i]), "median": float(q[1, i]), "p95": float(q[2, i])}
                    for i, ax in enumerate("xyz")
                },
            }
        )
    return rows


def format_table(rows: list[dict]) -> str:
    head = f"{'id':>3}  {'class':<14}{'voxels':>10}   " + "   ".join(f"{'l_' + a + ' p5/med/p95':>18}" for a in "xyz")
    lines = [head, "-" * len(head)]
    for r in rows:
        cells = "   ".join(
            f"{'{:g}/{:g}/{:g}'.format(r['scale'][a]['p5'], r['scale'][a]['median'], r['scale'][a]['p95']):>18}"
            for a in "xyz"
        )
        lines.append(f"{r['id']:>3}  {r['name']:<14}{r['voxels']:>10}   {cells}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    if args.out is not None:
        from voxdet_jax.commands._validate import check_output_dir

        if Path(args.out).is_dir():
            raise IsADirectoryError(f"--out {args.out!r}: expected a .npy file name, got a directory")
        check_output_dir(str(Path(args.out).parent), "--out")
    if args.labels:
        labels = _load_labels(args.labels, args.grid)
        source = args.labels
    else:
        labels = _demo_labels(args.seed, args.grid)
        source = f"demo scene (voxdet_jax.data.synthetic.generate_scene seed {args.seed})"
    from voxdet_jax.io_utils import atomic_save_npy
    from voxdet_jax.ops import voxnt

    batched = labels.ndim == 4
    vol = labels if batched else labels[None]
    try:
        rl = voxnt.run_lengths(vol)
    except ValueError as err:
        raise ValueError(f"--labels: {err}") from None
    offsets = np.asarray(voxnt.official_offsets(rl))
    scales = np.asarray(voxnt.instance_scales(rl))
    out = atomic_save_npy(args.out, offsets if batched else offsets[0]) if args.out is not None else None
    rows = scale_statistics(np.asarray(vol), scales)
    if args.json:
        print(
            json.dumps(
                {
                    "source": source,
                    "labels_shape": list(labels.shape),
                    "offsets": None if out is None else str(out),
                    "offsets_shape": list(offsets.shape if batched else offsets.shape[1:]),
                    "scale_convention": "l = R+ + R- (run length + 1), voxels",
                    "classes": rows,
                }
            )
        )
    else:
        print(f"labels: {source}, shape {tuple(labels.shape)}")
        shape = tuple(offsets.shape if batched else offsets.shape[1:])
        where = f"{out}" if out is not None else "not written (give --out FILE.npy to save them)"
        print(f"offsets: {where} (float32 {shape}, x+ x- y+ y- z+ z-)")
        print("instance scale l = R+ + R- per axis (official convention: run length + 1), in voxels:")
        print(format_table(rows))
    return 0
