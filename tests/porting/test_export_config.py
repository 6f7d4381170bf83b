"""An export carries its config (safetensors metadata / npz sidecar / .ckpt entry); fixtures read as their sd/*."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import fixtures_dir, load_fixture

from voxdet_jax.porting.checkpoints import read_export_config, read_state_dict, write_state_dict


def _sd():
    return {"a.weight": np.arange(6, dtype=np.float32).reshape(2, 3), "bn.num_batches_tracked": np.array(3)}


@pytest.mark.parametrize("suffix", [".safetensors", ".npz", ".ckpt"])
def test_config_round_trip_and_state_dict_unchanged(tmp_path, suffix):
    if suffix == ".ckpt":
        pytest.importorskip("torch")
    cfg = {"name": "x", "model": {"kind": "voxdet_l"}}
    plain = write_state_dict(_sd(), tmp_path / f"plain{suffix}")
    carried = write_state_dict(_sd(), tmp_path / f"carried{suffix}", config_json=json.dumps(cfg))
    assert read_export_config(plain) is None
    assert read_export_config(carried) == cfg
    a, b = read_state_dict(plain), read_state_dict(carried)
    assert set(a) == set(b) == set(_sd())
    for k in a:
        assert a[k].tobytes() == b[k].tobytes() and a[k].dtype == b[k].dtype
    if suffix == ".npz":  # the npz stays a pure state dict; the config sits next to it
        assert set(np.load(carried).files) == {"model." + k for k in _sd()}
        assert (tmp_path / "carried.npz.config.json").is_file()


def test_reference_fixture_reads_as_its_sd_entries():
    load_fixture("voxdet_lidar_e2e")
    path = fixtures_dir() / "voxdet_lidar_e2e.npz"
    sd = read_state_dict(path)
    with np.load(path) as z:
        want = {k[3:]: z[k] for k in z.files if k.startswith("sd/")}
    assert set(sd) == set(want) and all(sd[k].tobytes() == want[k].tobytes() for k in want)
    assert read_export_config(path) is None
