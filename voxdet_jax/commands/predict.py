"""``voxdet-jax predict``: write SemanticKITTI prediction files (and a CodaLab submission zip).

Checked before JAX is imported: the work directory, that ``--out`` is writable, the split's frame list and
velodyne scans (no ground truth is needed: a test split has none) and, with ``--submission``, whether the zip
can pass the official validator (:func:`check_submission`).
"""

from __future__ import annotations

import argparse

from voxdet_jax.commands._common import (
    add_distributed_arguments,
    add_workdir_arguments,
    init_distributed,
    validate_workdir_args,
    warn_if_converted_paper,
)

NAME = "predict"
HELP = "predict a split with a trained checkpoint: sequences/SS/predictions/*.label (raw ids) [+ submission zip]"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_workdir_arguments(p, "best", "work directory written by `voxdet-jax train` or `convert`")
    p.add_argument("--out", required=True, help="output folder (gets sequences/SS/predictions/)")
    p.add_argument("--data", default=None, help="SemanticKITTI-layout directory (default: the run's data)")
    p.add_argument("--split", default=None, help="split or sequences to predict (default: the run's val split)")
    p.add_argument("--submission", action="store_true",
                   help="also write OUT/submission.zip (CodaLab format; the official validator accepts only a "
                        "prediction of all the test sequences 11-21, a warning says so otherwise)")  # fmt: skip
    add_distributed_arguments(p)


def check_submission(exp, data: str | None, split: str) -> None:
    """What ``--submission`` can be told before the forward pass, JAX-free: a warning when the predicted
    sequences are not exactly the test sequences 11..21 (the official validator then rejects the zip), and a
    one-line error when the voxel folder of a predicted test sequence holds files besides ``*.bin``
    (:func:`voxdet_jax.data.submission.check_submission_dataset`: the validator would reject any zip)."""
    from voxdet_jax.commands._validate import warn
    from voxdet_jax.data.semantickitti import SemanticKittiLayout
    from voxdet_jax.data.submission import TEST_SEQUENCES, check_submission_dataset

    root = data if data is not None else exp.data.root
    if root is None:
        seqs = ["08"]
        what = "the run's built-in synthetic validation scenes, written as sequence 08"
    else:
        grid = tuple(s * exp.data.label_downsample for s in exp.model.label_shape)
        spec = [s.strip() for s in split.split(",")] if "," in split else split
        seqs = sorted({s for s, _ in SemanticKittiLayout(root, grid_shape=grid).frame_list(spec)})
        what = f"--split {split!r} (sequences {', '.join(seqs)})"
    test = [s for s in seqs if s in TEST_SEQUENCES]
    if root is not None and test:
        try:
            check_submission_dataset(root, test)
        except ValueError as err:
            raise ValueError(f"--submission: {err}") from None
    if set(seqs) == set(TEST_SEQUENCES):
        return
    missing = [s for s in TEST_SEQUENCES if s not in seqs]
    others = [s for s in seqs if s not in TEST_SEQUENCES]
    parts = [f"missing {', '.join(missing)}"] if missing else []
    parts += [f"not test: {', '.join(others)}"] if others else []
    warn(NAME, f"--submission: {what} are not the test sequences 11-21 ({'; '.join(parts)}): the official "
               "validator (semantic-kitti-api validate_submission.py) will reject submission.zip; it is for local "
               "checks only")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from voxdet_jax.commands._validate import check_output_dir, check_run_data

    exp = validate_workdir_args(args)
    if getattr(type(exp.model), "kind", None) == "cgformer_seg_depth":
        raise ValueError(
            f"--ckpt {args.ckpt!r}: a depth-pretraining run (model.kind 'cgformer_seg_depth') predicts no occupancy; "
            "start a camera run from it (voxdet-jax train --preset tiny_camera_synthetic --set "
            f"train.init_from={args.ckpt}) and predict with that"
        )
    check_output_dir(args.out, "--out")
    split = args.split if args.split is not None else exp.data.val_split
    check_run_data(exp, args.data, {"--split": split}, NAME, labels=False)
    if args.submission:
        check_submission(exp, args.data, split)
    init_distributed(args)
    warn_if_converted_paper(args.ckpt)
    from voxdet_jax.train.loop import predict

    predict(args.ckpt, args.out, data_root=args.data, split=args.split, which=args.which, submission=args.submission)
    return 0
