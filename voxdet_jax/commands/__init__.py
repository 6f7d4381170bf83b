"""Subcommands of ``voxdet-jax``.

Each module here is one subcommand and defines:

* ``NAME``: the subcommand name (e.g. ``"voxnt"``; may contain ``-``),
* ``HELP``: a one-line description,
* ``add_arguments(parser: argparse.ArgumentParser) -> None``,
* ``run(args: argparse.Namespace) -> int``: the exit status.

``voxdet_jax.cli`` discovers them automatically. Keep module-level imports light (argparse, pathlib):
import JAX and friends inside ``run`` so ``voxdet-jax --help`` stays fast.
"""
