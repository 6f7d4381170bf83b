"""``voxdet-jax train``: train a preset (on the built-in synthetic benchmark unless --data is given).

Everything a user can get wrong is checked before JAX is imported: the preset, each ``--set`` (key, type,
value), ``--workdir`` (a folder or nothing yet, never a file) and, with ``--data``, the dataset layout by stat
only (see :func:`voxdet_jax.commands._validate.check_dataset`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from voxdet_jax.commands._common import add_distributed_arguments, add_override_argument, init_distributed

NAME = "train"
HELP = "train a VoxDet preset (synthetic benchmark by default), validate, checkpoint, report"
DEFAULT_PRESET = "tiny_synthetic"


def _epilog() -> str:
    import textwrap

    from voxdet_jax.configs import get_experiment, override_keys, preset_names

    keys = override_keys(get_experiment(DEFAULT_PRESET))
    lines = ["presets (--preset):", textwrap.fill(", ".join(preset_names()), 100, initial_indent="  ",
                                                  subsequent_indent="  "), "", "--set keys (KEY=VALUE):"]  # fmt: skip
    for section, names in keys.items():
        lines.append(textwrap.fill(", ".join(f"{section}.{n}" for n in names), 100, initial_indent="  ",
                                   subsequent_indent="    "))  # fmt: skip
    return "\n".join(lines)


EPILOG = _epilog()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", "--config", dest="preset", default=DEFAULT_PRESET, metavar="PRESET",
                   help=f"experiment preset (default {DEFAULT_PRESET}; --config is the old spelling)")  # fmt: skip
    p.add_argument("--data", default=None, help="SemanticKITTI-layout directory (default: synthetic, generated)")
    p.add_argument("--workdir", default=None, help="output directory (default: runs/<preset>)")
    add_override_argument(
        p, "override a config value, e.g. --set train.steps=100 --set model.num_inst_layer=2 (keys below)"
    )
    p.add_argument("--no-resume", action="store_true", help="ignore existing checkpoints in --workdir")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_distributed_arguments(p)


def validate(args: argparse.Namespace):
    """The experiment config and the work directory, checked without JAX (one-line errors naming the flag)."""
    import dataclasses

    from voxdet_jax.commands._validate import check_output_dir, check_run_data
    from voxdet_jax.configs import apply_overrides, get_experiment

    try:
        cfg = get_experiment(args.preset)
    except ValueError as err:
        raise ValueError(f"--preset: {err}") from None
    cfg = apply_overrides(cfg, args.overrides)
    if args.data is not None:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=args.data))
    workdir = args.workdir if args.workdir is not None else f"runs/{args.preset}"
    check_output_dir(workdir, "--workdir")
    check_run_data(cfg, args.data, {"train": cfg.data.train_split, "val": cfg.data.val_split}, NAME)
    if cfg.train.init_from is not None and not Path(cfg.train.init_from).exists():
        raise FileNotFoundError(
            f"--set train.init_from={cfg.train.init_from!r}: no such work directory or checkpoint file"
        )
    return cfg, workdir


def run(args: argparse.Namespace) -> int:
    import json

    cfg, workdir = validate(args)
    init_distributed(args)
    from voxdet_jax.train.loop import train

    init_state = None
    if cfg.train.init_from is not None:
        import functools

        from voxdet_jax.porting.init_from import init_train_state

        init_state = functools.partial(init_train_state, source=cfg.train.init_from, config=cfg.model)
    report = train(cfg, workdir, resume=not args.no_resume, progress=not args.no_progress, init_state=init_state)
    summary = {
        k: report[k] for k in ("start", "baseline_lidar_majority", "baseline_stereo_majority", "end") if k in report
    }

    def brief(v):  # the depth pretraining's scores are 2-D (grid (H, W)): its segmentation mIoU only
        keys = ("miou",) if len(v["grid"]) == 2 else ("completion_iou", "miou")
        return {**{m: round(v[m], 4) for m in keys}, "grid": v["grid"]}

    print(json.dumps({k: brief(v) for k, v in summary.items()}))
    return 0
