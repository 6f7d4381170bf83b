"""``voxdet-jax parity``: a work directory's model against an official torch reference ``.npz``.

Either model: a LiDAR reference (``voxdet_lidar_e2e.npz``: ``in/points``) or a camera one
(``voxdet_camera_e2e.npz``: ``in/img``, ``in/cam/*``, ``in/stereo_depth``) for a converted camera checkpoint.
"""

from __future__ import annotations

import argparse

from voxdet_jax.commands._common import add_workdir_arguments, validate_workdir_args

NAME = "parity"
HELP = "run a checkpoint on a torch reference's inputs; per output/intermediate max abs/rel error and verdict"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_workdir_arguments(p, "latest", "voxdet-jax work directory (e.g. from `voxdet-jax convert`)")
    p.add_argument("--reference", required=True, help="official reference .npz (in/*, out/eval/*, optional mid/*)")
    p.add_argument("--atol", type=float, default=None,
                   help="absolute tolerance (default 1e-5 LiDAR, 1e-4 camera: the fixtures' READMEs)")  # fmt: skip
    p.add_argument("--rtol", type=float, default=None, help="relative tolerance (default 1e-4, README)")
    p.add_argument("--train", action="store_true",
                   help="also the training forward: every out/train/loss_* term and out/train/pred (needs in/gt_occ)")  # fmt: skip
    p.add_argument("--grads", action="store_true",
                   help="with --train: also every gsd/* parameter gradient of the training loss")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the rows as JSON lines")


def run(args: argparse.Namespace) -> int:
    """Exit 0 when every compared array is within tolerance, 1 otherwise."""
    import json
    import math

    from voxdet_jax.commands._validate import check_input_file

    if (args.atol is not None and args.atol < 0) or (args.rtol is not None and args.rtol < 0):
        raise ValueError(f"--atol/--rtol must be >= 0, got {args.atol}/{args.rtol}")
    check_input_file(args.reference, "--reference")
    validate_workdir_args(args)
    from voxdet_jax.porting import parity
    from voxdet_jax.porting.convert import load_workdir_model

    if args.grads and not args.train:
        raise ValueError("--grads compares the training loss's gradients: give --train too")
    rtol = parity.DEFAULT_RTOL if args.rtol is None else args.rtol
    ref = parity.load_reference(args.reference)  # fail on a bad reference before restoring the model
    parity.reference_kind(ref)
    model, _, _ = load_workdir_model(args.ckpt, which=args.which)
    rows = parity.run_parity(model, ref, atol=args.atol, rtol=rtol)
    if args.train:
        rows += parity.run_train_parity(model, ref, grads=args.grads)  # README loss tolerances (rtol 1e-5)
    if args.json:
        for r in rows:
            d = r.as_dict()
            d = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
            print(json.dumps(d))
    else:
        print(parity.format_rows(rows))
    failed = [r.name for r in rows if r.ok is False]
    print(
        f"parity: {len(rows) - len(failed)}/{len(rows)} within tolerance"
        + (f"; FAIL: {', '.join(failed)}" if failed else "")
    )
    return 1 if failed else 0
