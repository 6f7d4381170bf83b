import subprocess
import sys

from voxdet_jax import __version__
from voxdet_jax.cli import build_parser, main


def test_version_flag():
    out = subprocess.run(
        [sys.executable, "-m", "voxdet_jax.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"voxdet-jax {__version__}"


def test_help_lists_subcommands(capsys):
    assert main([]) == 2  # no command: the usage and a one-line error naming every command, exit 2
    text = capsys.readouterr().err
    _, found = build_parser()
    assert found, "no subcommands discovered"
    for name in found:
        assert name in text
