"""The ``voxdet-jax`` command line.

Subcommands live in :mod:`voxdet_jax.commands` (one module each) and are discovered at start-up. Errors a user
can fix (bad arguments, missing files, wrong layouts) are printed as one line ``voxdet-jax CMD: error: ...``
with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from voxdet_jax import __version__, commands

USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError, KeyError)


def _discover():
    found = {}
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        found[module.NAME] = module
    return found


def build_parser() -> tuple[argparse.ArgumentParser, dict]:
    """The top-level parser and the discovered subcommand modules, by name."""
    parser = argparse.ArgumentParser(
        prog="voxdet-jax",
        description="VoxDet in JAX: VoxNT targets, training, evaluation, prediction, porting from torch.",
    )
    parser.add_argument("--version", action="version", version=f"voxdet-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    found = _discover()
    for name, module in found.items():
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
    return parser, found


def main(argv: Sequence[str] | None = None) -> int:
    parser, found = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(found[args.command].run(args) or 0)
    except USER_ERRORS as err:
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"voxdet-jax {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"voxdet-jax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
