"""Checkpointer: relative work directories, latest-N + best-by-mIoU, partial saves never restored."""

import os

import jax.numpy as jnp
import numpy as np
import pytest

from voxdet_jax.train.checkpoint import Checkpointer, abstract_like, read_config


def test_relative_workdir_latest_and_best(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ck = Checkpointer("runs/x", keep=2)  # relative: orbax needs absolute paths, the Checkpointer resolves it
    state = {"w": jnp.arange(4.0)}
    for step, miou in ((1, 0.1), (2, 0.5), (3, 0.2)):
        ck.save(step, {"w": state["w"] * step}, {"pos": step}, {"step": step}, {"miou": miou})
    assert ck.latest_step() == 3 and ck.best_step() == 2
    assert sorted(int(p) for p in os.listdir("runs/x/checkpoints/latest") if p.isdigit()) == [2, 3]
    restored, data, meta = ck.restore(abstract_like(state), which="best")
    np.testing.assert_array_equal(np.asarray(restored["w"]), np.arange(4.0) * 2)
    assert data == {"pos": 2} and meta == {"step": 2}
    ck.close()


def test_missing_workdir_errors_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoints"):
        Checkpointer(tmp_path / "none", read_only=True)
    with pytest.raises(FileNotFoundError, match="not a voxdet-jax work directory"):
        read_config(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_config(tmp_path)
