"""``voxdet-jax predict``: write SemanticKITTI prediction files (and a CodaLab submission zip)."""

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
    p.add_argument("--submission", action="store_true", help="also write OUT/submission.zip (CodaLab format)")
    add_distributed_arguments(p)


def run(args: argparse.Namespace) -> int:
    from voxdet_jax.commands._validate import check_output_dir, check_run_data

    exp = validate_workdir_args(args)
    check_output_dir(args.out, "--out")
    split = args.split if args.split is not None else exp.data.val_split
    check_run_data(exp, args.data, {"--split": split}, NAME)
    init_distributed(args)
    warn_if_converted_paper(args.ckpt)
    from voxdet_jax.train.loop import predict

    predict(args.ckpt, args.out, data_root=args.data, split=args.split, which=args.which, submission=args.submission)
    return 0
