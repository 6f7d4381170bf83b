"""Shared CLI pieces: the work-directory flags, multi-host flags and ``jax.distributed`` initialisation."""

from __future__ import annotations

import argparse
import os


def add_workdir_arguments(p: argparse.ArgumentParser, which_default: str, what: str) -> None:
    """``--ckpt WORKDIR`` (alias ``--workdir``, the name ``train`` uses) and ``--which best|latest``."""
    from voxdet_jax.choices import CHECKPOINT_WHICH

    p.add_argument("--ckpt", "--workdir", dest="ckpt", required=True, metavar="WORKDIR", help=what)
    p.add_argument("--which", choices=CHECKPOINT_WHICH, default=which_default,
                   help=f"which checkpoint (default {which_default}; best falls back to latest when there is none)")  # fmt: skip


def validate_workdir_args(args: argparse.Namespace):
    """The ``ExperimentConfig`` of ``--ckpt``, checked without JAX (see :func:`voxdet_jax.train.workdir.validate_workdir`)."""
    from voxdet_jax.train.workdir import validate_workdir

    return validate_workdir(args.ckpt, args.which, arg="--ckpt")


def add_override_argument(p: argparse.ArgumentParser, help: str) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.overrides``: config overrides for ``apply_overrides``."""
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help)


def add_distributed_arguments(p: argparse.ArgumentParser) -> None:
    """``--coordinator``, ``--num-processes``, ``--process-id`` (or ``VOXDET_COORDINATOR`` etc.)."""
    g = p.add_argument_group("multi-host (jax.distributed)")
    g.add_argument(
        "--coordinator",
        default=os.environ.get("VOXDET_COORDINATOR"),
        help="coordinator address host:port (env VOXDET_COORDINATOR); enables jax.distributed",
    )
    g.add_argument(
        "--num-processes",
        type=int,
        default=_env_int("VOXDET_NUM_PROCESSES"),
        help="number of processes (env VOXDET_NUM_PROCESSES)",
    )
    g.add_argument(
        "--process-id",
        type=int,
        default=_env_int("VOXDET_PROCESS_ID"),
        help="this process's id (env VOXDET_PROCESS_ID)",
    )


def _env_int(name: str) -> int | None:
    v = os.environ.get(name)
    return int(v) if v not in (None, "") else None


def init_distributed(args: argparse.Namespace) -> None:
    """Call ``jax.distributed.initialize`` when a coordinator is given (a no-op otherwise)."""
    if not getattr(args, "coordinator", None):
        return
    if args.num_processes is None or args.process_id is None:
        raise ValueError("--coordinator needs --num-processes and --process-id (or VOXDET_NUM_PROCESSES/_PROCESS_ID)")
    import jax

    jax.distributed.initialize(
        coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id
    )


def warn_if_converted_paper(workdir: str) -> None:
    """Warn when ``workdir`` holds converted official weights configured with the ``paper`` fidelity."""
    from voxdet_jax.configs import ExperimentConfig
    from voxdet_jax.porting.convert import warn_if_converted_not_official
    from voxdet_jax.train.workdir import read_config

    warn_if_converted_not_official(workdir, ExperimentConfig.from_dict(read_config(workdir)))
