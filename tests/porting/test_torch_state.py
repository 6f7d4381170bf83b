"""The generic torch <-> NNX state walker: strict accounting, all problems reported at once."""

import numpy as np
import pytest
from flax import nnx

from voxdet_jax.nn.layers import ConvModule, Sequential, relu
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.porting.torch_state import export_torch_state_dict, load_torch_state_dict, torch_key_table


class _Net(nnx.Module):
    def __init__(self):
        r = nnx.Rngs(0)
        self.stem = ConvModule(2, 4, 3, padding=1, norm="bn", rngs=r)
        self.heads = nnx.List(
            [Sequential(ConvModule(4, 4, 1, norm="gn", options=BuildOptions(num_groups=2), rngs=r), relu)]
        )


def test_keys_follow_torch_names():
    keys = sorted(torch_key_table(_Net(), "model."))
    assert keys == sorted(
        [f"model.stem.bn.{k}" for k in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")]
        + [
            "model.stem.conv.weight",
            "model.heads.0.0.conv.weight",
            "model.heads.0.0.gn.weight",
            "model.heads.0.0.gn.bias",
        ]
    )


def test_roundtrip_is_identity_and_layout_transposed():
    net = _Net()
    sd = export_torch_state_dict(net)
    assert sd["stem.conv.weight"].shape == (4, 2, 3, 3, 3)
    rng = np.random.default_rng(0)
    new = {
        k: (rng.standard_normal(v.shape).astype(v.dtype) if v.dtype != np.int64 else np.int64(7)) for k, v in sd.items()
    }
    load_torch_state_dict(net, new)
    np.testing.assert_array_equal(
        np.asarray(net.stem.conv.weight[...]), np.transpose(new["stem.conv.weight"], (2, 3, 4, 1, 0))
    )
    back = export_torch_state_dict(net)
    assert set(back) == set(new)
    for k in new:
        np.testing.assert_array_equal(back[k], new[k])


def test_all_problems_reported_and_nothing_changed():
    net = _Net()
    sd = export_torch_state_dict(net)
    before = np.asarray(net.stem.conv.weight[...]).copy()
    bad = dict(sd)
    bad.pop("heads.0.0.gn.bias")
    bad["stem.conv.weight"] = np.zeros((4, 2, 3, 3, 1), np.float32)
    bad["extra.weight"] = np.zeros(1, np.float32)
    with pytest.raises(ValueError) as info:
        load_torch_state_dict(net, bad)
    msg = str(info.value)
    assert "heads.0.0.gn.bias" in msg and "extra.weight" in msg and "stem.conv.weight" in msg
    np.testing.assert_array_equal(np.asarray(net.stem.conv.weight[...]), before)


def test_report_message_says_when_nothing_is_wrong():
    from voxdet_jax.porting.torch_state import StateDictReport

    assert StateDictReport().ok
    assert StateDictReport().message() == "state_dict matches the model"
    bad = StateDictReport(missing=("a.weight",))
    assert not bad.ok and "missing keys (1): a.weight" in bad.message()
