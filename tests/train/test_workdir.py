"""``train.workdir``: the JAX-free view of a work directory matches what orbax wrote."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from voxdet_jax.train import workdir as wd

ASSET = Path(__file__).resolve().parents[1] / "assets" / "previous_release" / "workdir"


def test_committed_steps_of_an_orbax_workdir(tmp_path):
    d = shutil.copytree(ASSET, tmp_path / "w")
    assert wd.committed_steps(d, "latest") == [0] and wd.committed_steps(d, "best") == []
    assert wd.resolve_which(d, "best") == "latest" and wd.resolve_which(d, "latest") == "latest"
    (d / "checkpoints" / "latest" / "7.orbax-checkpoint-tmp-3").mkdir()  # an interrupted save: not committed
    (d / "checkpoints" / "latest" / "9").mkdir()  # an empty folder: not a checkpoint
    assert wd.committed_steps(d, "latest") == [0]
    assert wd.validate_workdir(d, "best").name == wd.read_config(d)["name"]
    with pytest.raises(ValueError, match="which must be one of"):
        wd.committed_steps(d, "last")


def test_validate_workdir_errors_name_the_argument(tmp_path):
    with pytest.raises(FileNotFoundError, match="^--ckpt .*: no such directory, not a voxdet-jax work directory$"):
        wd.validate_workdir(tmp_path / "missing")
    (tmp_path / "f").write_text("")
    with pytest.raises(NotADirectoryError, match="^--to-torch .*got a file$"):
        wd.validate_workdir(tmp_path / "f", arg="--to-torch")
    d = tmp_path / "w"
    d.mkdir()
    (d / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="is not valid JSON"):
        wd.validate_workdir(d)
    (d / "config.json").write_text((ASSET / "config.json").read_text())
    with pytest.raises(FileNotFoundError, match="no committed checkpoint"):
        wd.validate_workdir(d)
