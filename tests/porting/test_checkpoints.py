"""State-dict files: Lightning .ckpt (torch), .safetensors and .npz read back exactly; broken files are named."""

import numpy as np
import pytest
from conftest import torch_or_skip

from voxdet_jax.porting.checkpoints import normalize_state_dict, read_state_dict, write_state_dict


def _sd():
    rng = np.random.default_rng(0)
    return {
        "lidar_tokenizer.point_mlp.1.weight": rng.standard_normal((4, 3)).astype(np.float32),
        "voxel_backbone.layers.0.0.conv1.conv.weight": rng.standard_normal((2, 2, 3, 3, 3)).astype(np.float32),
        "voxel_backbone.layers.0.0.conv1.bn.num_batches_tracked": np.array(7, np.int64),
    }


def _assert_same(got, want):
    assert set(got) == set(want)
    for k in want:
        assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape, k
        np.testing.assert_array_equal(got[k], want[k])


@pytest.mark.parametrize("suffix", [".npz", ".safetensors", ".ckpt"])
def test_write_read_roundtrip_exact(tmp_path, suffix):
    if suffix == ".ckpt":
        torch_or_skip()
    sd = _sd()
    path = write_state_dict(sd, tmp_path / f"w{suffix}")
    _assert_same(read_state_dict(path), sd)  # the "model." prefix written and stripped again


def test_ckpt_is_the_lightning_layout(tmp_path):
    torch = torch_or_skip()
    path = write_state_dict(_sd(), tmp_path / "w.ckpt")
    obj = torch.load(path, weights_only=True)
    assert set(obj) == {"state_dict"}
    nbt = obj["state_dict"]["model.voxel_backbone.layers.0.0.conv1.bn.num_batches_tracked"]
    assert nbt.dtype == torch.int64 and nbt.shape == () and int(nbt) == 7


def test_lightning_nesting_and_bfloat16_tensors():
    torch = torch_or_skip()
    t = torch.tensor([1.5, -2.0], dtype=torch.bfloat16)
    got = normalize_state_dict({"epoch": 3, "state_dict": {"model.a.weight": t, "model.a.bias": torch.zeros(2)}})
    assert set(got) == {"a.weight", "a.bias"}
    assert got["a.weight"].dtype == np.float32
    np.testing.assert_array_equal(got["a.weight"], [1.5, -2.0])


def test_mixed_prefix_is_named():
    with pytest.raises(ValueError, match="1 do not: other.weight"):
        normalize_state_dict({"model.a.weight": np.zeros(1), "other.weight": np.zeros(1)})


@pytest.mark.parametrize("suffix", [".npz", ".safetensors", ".ckpt"])
def test_truncated_file_is_an_error_naming_it(tmp_path, suffix):
    if suffix == ".ckpt":
        torch_or_skip()
    path = write_state_dict(_sd(), tmp_path / f"w{suffix}")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"truncated or corrupt") as info:
        read_state_dict(path)
    assert str(path) in str(info.value)


class _NotATensor:  # an arbitrary class: not an allowed global under weights_only=True
    pass


def test_pickled_objects_are_refused(tmp_path):
    torch = torch_or_skip()
    path = tmp_path / "evil.ckpt"

    torch.save({"state_dict": {"a": _NotATensor()}}, path)
    with pytest.raises(ValueError, match="refuses for safety") as info:  # not reported as "truncated or corrupt"
        read_state_dict(path)
    assert str(path) in str(info.value) and "corrupt" not in str(info.value)


def test_missing_and_unknown_suffix(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        read_state_dict(tmp_path / "nope.ckpt")
    (tmp_path / "w.h5").write_bytes(b"x")
    with pytest.raises(ValueError, match="unknown format '.h5'"):
        read_state_dict(tmp_path / "w.h5")
    with pytest.raises(ValueError, match="unknown format"):
        write_state_dict(_sd(), tmp_path / "out.txt")
