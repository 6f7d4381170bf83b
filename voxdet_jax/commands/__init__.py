"""Subcommands of ``voxdet-jax``.

Each module here is one subcommand and defines:

* ``NAME``: the subcommand name (e.g. ``"voxnt"``; may contain ``-``),
* ``HELP``: a one-line description,
* ``add_arguments(parser: argparse.ArgumentParser) -> None``,
* ``run(args: argparse.Namespace) -> int``: the exit status.

and optionally ``EPILOG``: text shown at the end of its ``--help`` (e.g. ``train`` lists presets and ``--set`` keys).

``voxdet_jax.cli`` discovers them automatically. Keep module-level imports light (argparse, pathlib, the JAX-free
``voxdet_jax.configs`` / ``choices`` / ``train.workdir``) so ``voxdet-jax --help`` stays fast, and inside ``run``
check every argument, config, path and file layout first (:mod:`voxdet_jax.commands._validate`,
:func:`voxdet_jax.train.workdir.validate_workdir`), importing JAX and friends only after: a mistake is then a
one-line error within a second. Flags mean the same in every command: ``--preset`` a preset name, ``--ckpt``
(alias ``--workdir``) the work directory read, ``--which best|latest``, ``--set KEY=VALUE``, ``--out`` the output.
"""
