"""The ``voxdet-jax`` command line.

Subcommands live in :mod:`voxdet_jax.commands` (one module each) and are discovered at start-up. Errors a user
can fix (bad arguments, missing files, wrong layouts) are printed as one line ``voxdet-jax CMD: error: ...``
with exit status 2, never as a traceback. Every subcommand checks its arguments, configs, paths and file layouts
before it imports JAX (a mistake is reported in well under a second); ``voxdet-jax`` alone prints the usage and
exits 2. Library log lines a user cannot act on (absl/orbax notes such as ``CheckpointManagerOptions.read_only=True,
setting save_interval_steps=0.``) and other libraries' Python warnings are hidden unless ``--verbose`` is given;
voxdet-jax's own warnings always show.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import warnings
from collections.abc import Sequence

from voxdet_jax import __version__, commands

USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError, KeyError,
               PermissionError)  # fmt: skip
# libraries whose Python warnings are hidden without --verbose (voxdet_jax's own are never filtered)
QUIET_LIBRARIES = ("absl", "chex", "etils", "flax", "grain", "jax", "jaxlib", "optax", "orbax", "tensorstore")


def quiet_libraries() -> None:
    """Hide the absl log lines (orbax logs through absl) and the Python warnings of :data:`QUIET_LIBRARIES`.

    Imports only ``absl.logging`` (pure Python, no JAX), so it can run before any validation.
    """
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.ERROR)
    pattern = "|".join(QUIET_LIBRARIES)
    warnings.filterwarnings("ignore", module=rf"^({pattern})(\.|$)")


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
        p = sub.add_parser(
            name,
            help=module.HELP,
            description=module.HELP,
            epilog=getattr(module, "EPILOG", None),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(p)
        p.add_argument("-v", "--verbose", action="store_true",
                       help="also show the libraries' log lines and warnings (absl, orbax, jax, ...)")  # fmt: skip
    return parser, found


def main(argv: Sequence[str] | None = None) -> int:
    parser, found = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_usage(sys.stderr)
        print(f"voxdet-jax: error: a command is required: {', '.join(found)} (voxdet-jax --help)", file=sys.stderr)
        return 2
    if not args.verbose:
        quiet_libraries()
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
