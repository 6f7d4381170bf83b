"""``voxdet-jax train``: train a preset (on the built-in synthetic benchmark unless --data is given)."""

from __future__ import annotations

import argparse

from voxdet_jax.commands._common import add_distributed_arguments, init_distributed

NAME = "train"
HELP = "train a VoxDet preset (synthetic benchmark by default), validate, checkpoint, report"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="tiny_synthetic", help="experiment preset (default: tiny_synthetic)")
    p.add_argument("--data", default=None, help="SemanticKITTI-layout directory (default: synthetic, generated)")
    p.add_argument("--workdir", default="runs/tiny_synthetic", help="output directory (default: runs/tiny_synthetic)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set train.steps=100 --set model.num_inst_layer=2",
    )
    p.add_argument("--no-resume", action="store_true", help="ignore existing checkpoints in --workdir")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_distributed_arguments(p)


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import json

    init_distributed(args)
    from voxdet_jax.configs import apply_overrides, get_experiment
    from voxdet_jax.train.loop import train

    cfg = apply_overrides(get_experiment(args.config), args.overrides)
    if args.data is not None:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=args.data))
    report = train(cfg, args.workdir, resume=not args.no_resume, progress=not args.no_progress)
    summary = {k: report[k] for k in ("start", "baseline_lidar_majority", "end") if k in report}
    print(json.dumps({k: {m: round(v[m], 4) for m in ("completion_iou", "miou")} for k, v in summary.items()}))
    return 0
