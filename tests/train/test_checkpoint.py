"""Checkpointer: relative work directories, latest-N + best-by-mIoU, partial saves never restored, corrupted
files refused."""

import os
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from voxdet_jax.train.checkpoint import Checkpointer, CorruptCheckpointError, abstract_like, read_config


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


def _flip(path, offset: int, n: int = 4096) -> None:
    data = bytearray(path.read_bytes())
    for i in range(offset, min(offset + n, len(data))):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def test_corrupted_checkpoints_are_refused_with_a_named_error(tmp_path):
    rng = np.random.default_rng(0)
    state = {"w": jnp.asarray(rng.normal(size=(256, 256)), jnp.float32), "b": jnp.arange(8.0), "key": jax.random.key(1)}
    ck = Checkpointer(tmp_path / "run")
    ck.save(3, state, {"pos": 3}, {"step": 3})
    ck.close()
    largest = lambda root: max((p for p in root.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)

    def restore(workdir):
        ck = Checkpointer(workdir, read_only=True)
        try:
            return ck.restore(abstract_like(state))
        finally:
            ck.close()

    # 4 KiB flipped inside the data file: orbax alone restores different values (NaN among them) without an error
    mid = tmp_path / "mid"
    shutil.copytree(tmp_path / "run", mid)
    data_file = largest(mid / "checkpoints" / "latest" / "3" / "state")
    _flip(data_file, data_file.stat().st_size // 2)
    named = re.escape(f"checkpoint step 3 in '{mid / 'checkpoints' / 'latest' / '3'}' is corrupt: 1 of 3 state arrays")
    with pytest.raises(CorruptCheckpointError, match=named + r" \(\['w'\]\)"):
        restore(mid)
    # flipped at the start: the chunk no longer decodes; the same named error, not orbax's bare Exception
    head = tmp_path / "head"
    shutil.copytree(tmp_path / "run", head)
    _flip(largest(head / "checkpoints" / "latest" / "3" / "state"), 0)
    with pytest.raises(CorruptCheckpointError, match="is corrupt"):
        restore(head)
    # a changed digit in the (valid) JSON of the input pipeline state or of the meta
    for item, what in (("data", "input pipeline state"), ("meta", "meta")):
        bad = tmp_path / item
        shutil.copytree(tmp_path / "run", bad)
        f = bad / "checkpoints" / "latest" / "3" / item / "metadata"
        f.write_text(f.read_text().replace("3", "7", 1))
        with pytest.raises(CorruptCheckpointError, match=f"is corrupt: .*{what}"):
            restore(bad)
    # the intact checkpoint restores exactly, its meta without the recorded checksums
    restored, data, meta = restore(tmp_path / "run")
    np.testing.assert_array_equal(np.asarray(restored["w"]), np.asarray(state["w"]))
    np.testing.assert_array_equal(jax.random.key_data(restored["key"]), jax.random.key_data(state["key"]))
    assert data == {"pos": 3} and meta == {"step": 3}
