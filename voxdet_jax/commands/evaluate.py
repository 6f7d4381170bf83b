"""``voxdet-jax evaluate``: SSC metrics of a checkpoint on the validation split."""

from __future__ import annotations

import argparse

from voxdet_jax.commands._common import (
    add_distributed_arguments,
    add_workdir_arguments,
    init_distributed,
    validate_workdir_args,
    warn_if_converted_paper,
)

NAME = "evaluate"
HELP = (
    "evaluate a training work directory's best (or latest) checkpoint at the dataset's label grid: completion IoU, "
    "precision, recall, per-class IoU, mIoU"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_workdir_arguments(p, "best", "work directory written by `voxdet-jax train` or `convert`")
    p.add_argument("--data", default=None, help="SemanticKITTI-layout directory (default: the run's data)")
    p.add_argument("--json", action="store_true", help="print all scores as one JSON document (nothing else on stdout)")
    add_distributed_arguments(p)


def run(args: argparse.Namespace) -> int:
    import json

    from voxdet_jax.commands._validate import check_run_data

    exp = validate_workdir_args(args)
    check_run_data(exp, args.data, {"val": exp.data.val_split}, NAME)
    init_distributed(args)
    warn_if_converted_paper(args.ckpt)
    from voxdet_jax.train.loop import evaluate

    scores = evaluate(args.ckpt, data_root=args.data, which=args.which, verbose=False)
    if args.json:
        print(json.dumps(scores, indent=2, sort_keys=True))
    else:
        print(format_scores(scores))
    return 0


def format_scores(scores: dict) -> str:
    """The human report of :func:`voxdet_jax.train.loop.evaluate`'s scores (percent, 2 decimals)."""
    grid = "x".join(map(str, scores["grid"]))
    lines = [f"{scores['which']} checkpoint (step {scores['step']}), official rule at the {grid} label grid:"]
    for key, name in (("completion_iou", "completion IoU"), ("completion_precision", "precision"),
                      ("completion_recall", "recall"), ("miou", "mIoU")):  # fmt: skip
        lines.append(f"  {name:>14s}  {100 * scores[key]:6.2f}")
    lines.append("  per-class IoU:")
    lines += [f"  {k[4:]:>14s}  {100 * v:6.2f}" for k, v in scores.items() if k.startswith("iou_")]
    return "\n".join(lines)
