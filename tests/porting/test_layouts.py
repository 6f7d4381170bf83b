"""The torch <-> channel-last layout transforms of :mod:`voxdet_jax.porting.layouts`."""

import numpy as np
import pytest

from voxdet_jax.porting.layouts import LAYOUTS, conv_weight_from_torch, layout_transforms


@pytest.mark.parametrize("shape", [(7, 5, 3), (7, 5, 3, 2), (7, 5, 3, 2, 4)])  # Conv1d / 2d / 3d (O, I, k...)
def test_conv_layout_is_the_channel_last_transpose_and_round_trips(shape):
    w = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    nd = len(shape) - 2
    got = conv_weight_from_torch(w)
    assert got.shape == (*shape[2:], shape[1], shape[0])
    idx = (1, 2) + (0,) * nd  # (o, i, k...) -> (k..., i, o)
    assert got[idx[2:] + (idx[1], idx[0])] == w[idx]
    from_t, to_t = layout_transforms("conv")
    np.testing.assert_array_equal(to_t(from_t(w)), w)


def test_conv_transpose_and_channels_last_layouts_round_trip():
    w = np.arange(2 * 3 * 4 * 5, dtype=np.float32).reshape(2, 3, 4, 5)  # torch ConvTranspose2d (I, O, kh, kw)
    from_t, to_t = layout_transforms("conv_transpose")
    got = from_t(w)
    assert got.shape == (4, 5, 2, 3) and got[1, 2, 1, 0] == w[1, 0, 1, 2]
    np.testing.assert_array_equal(to_t(got), w)
    from_t, to_t = layout_transforms("channels_last")  # an (N, C, H, W) buffer
    assert from_t(w).shape == (2, 4, 5, 3) and from_t(w)[0, 1, 2, 1] == w[0, 1, 1, 2]
    np.testing.assert_array_equal(to_t(from_t(w)), w)


def test_linear_and_identity_layouts_and_unknown_name():
    w = np.arange(6.0).reshape(2, 3)
    from_t, to_t = layout_transforms("linear")
    np.testing.assert_array_equal(from_t(w), w.T)
    np.testing.assert_array_equal(to_t(from_t(w)), w)
    assert set(LAYOUTS) == {"identity", "conv", "linear", "conv_transpose", "channels_last"}
    assert layout_transforms("identity")[0](w) is w
    with pytest.raises(ValueError, match="layout must be one of"):
        layout_transforms("oihw")
