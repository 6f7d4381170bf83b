import os
import stat

import numpy as np
import pytest

from voxdet_jax.io_utils import atomic_directory, atomic_save_npy, atomic_write_text


def test_atomic_write_replaces_and_uses_normal_permissions(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
    assert [q.name for q in tmp_path.iterdir()] == ["a.txt"]
    atomic_save_npy(tmp_path / "x.npy", np.arange(3))
    np.testing.assert_array_equal(np.load(tmp_path / "x.npy"), np.arange(3))


def test_atomic_directory_leaves_nothing_on_error(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with atomic_directory(out) as d:
            (d / "half.bin").write_bytes(b"x")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with atomic_directory(out) as d:
        (d / "ok.bin").write_bytes(b"x")
    assert (out / "ok.bin").read_bytes() == b"x"
    with pytest.raises(FileExistsError):
        with atomic_directory(out):
            pass
