"""SECONDFPN (mmdet3d image neck): released parameter count and layer kinds, bad input, and parity with the
official fixture ``torch_official_camera/img_neck.npz`` (eval output, input and parameter gradients, train-mode
output with batch statistics, running statistics after that pass with momentum 0.01)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close, to_channels_first, to_channels_last
from flax import nnx

from voxdet_jax.nn.layers import Conv2d, ConvTranspose2d, count_params
from voxdet_jax.nn.second_fpn import SECONDFPN
from voxdet_jax.porting.torch_state import (
    export_torch_state_dict,
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
    torch_key_table,
)

CAMERA = "../torch_official_camera/"  # next to the LiDAR fixtures; conftest's loader resolves it the same way
RELEASED = dict(in_channels=(256, 512, 1024, 2048), out_channels=(128,) * 4, upsample_strides=(0.5, 1, 2, 4))


def test_released_param_count_and_layers():
    """Spec §4.8 / §2.2: img_neck 4,916,224 parameters; stride 0.5 -> Conv2d k2 s2, 1 -> ConvTranspose k1."""
    m = nnx.eval_shape(lambda: SECONDFPN(**RELEASED, rngs=nnx.Rngs(0)))
    assert count_params(m) == 4_916_224
    kinds = [type(m.deblocks[i][0]) for i in range(4)]
    assert kinds == [Conv2d, ConvTranspose2d, ConvTranspose2d, ConvTranspose2d]
    assert [m.deblocks[i][0].kernel_size for i in range(4)] == [(2, 2), (1, 1), (2, 2), (4, 4)]
    assert m.deblocks[0][1].eps == 1e-3 and m.deblocks[0][1].momentum == 0.01
    c = nnx.eval_shape(lambda: SECONDFPN(**RELEASED, use_conv_for_no_stride=True, rngs=nnx.Rngs(0)))
    assert type(c.deblocks[1][0]) is Conv2d


def test_errors():
    with pytest.raises(ValueError, match="same length"):
        SECONDFPN((8, 8), (8,), (1, 2), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="integers"):
        SECONDFPN((8,), (8,), (1.5,), rngs=nnx.Rngs(0))
    m = nnx.eval_shape(lambda: SECONDFPN((4, 8), (4, 4), (1, 2), rngs=nnx.Rngs(0)))

    def call(*shapes):  # shapes only: the checks need no numbers
        return nnx.eval_shape(lambda mm, xs: mm(xs), m, [jax.ShapeDtypeStruct(s, jnp.float32) for s in shapes])

    assert call((1, 4, 4, 4), (1, 2, 2, 8)).shape == (1, 4, 4, 8)
    with pytest.raises(ValueError, match="sequence of 2"):
        call((1, 4, 4, 4))
    with pytest.raises(ValueError, match=r"xs\[1\]"):
        call((1, 4, 4, 4), (1, 8, 2, 2))  # channels-first by mistake
    with pytest.raises(ValueError, match="resample to one"):
        call((1, 4, 4, 4), (1, 4, 4, 8))


def test_parity_official(official):
    fx = official(CAMERA + "img_neck")
    kw = fx["meta"]["kwargs"]
    m = nnx.eval_shape(
        lambda: SECONDFPN(kw["in_channels"], kw["out_channels"], kw["upsample_strides"], rngs=nnx.Rngs(0))
    )
    sd = state_dict_from_fixture(fx)
    assert set(torch_key_table(m)) == set(sd)  # every key maps onto exactly one variable, none missing
    load_torch_state_dict(m, sd)
    xs = [jnp.asarray(to_channels_last(fx[f"in/x{i}"])) for i in range(4)]
    w = jnp.asarray(to_channels_last(fx["in/loss_w"]))

    def run(model, xs, training):
        graphdef, params, stats = nnx.split(model, nnx.Param, ...)

        def loss(p, s, xs):
            mm = nnx.merge(graphdef, p, s)
            y = mm(xs)
            return jnp.sum(y * w), (y, nnx.state(mm, nnx.BatchStat))

        if training:
            return jax.jit(lambda p, s, xs: loss(p, s, xs)[1])(params, stats, xs)
        return jax.jit(jax.value_and_grad(loss, argnums=(0, 2), has_aux=True))(params, stats, xs)

    with jax.default_matmul_precision("highest"):
        m.eval()
        (_, (y, _)), (gp, gxs) = run(m, xs, False)
        assert_close("y", to_channels_first(y), fx["out_eval/y"], 1e-4, 1e-5)
        for i, g in enumerate(gxs):
            assert_close(f"grad x{i}", to_channels_first(g), fx[f"grad_eval/x{i}"], 1e-4, 1e-5)
        gsd = grads_to_torch(m, gp)
        assert set(gsd) == {k.removeprefix("gsd_eval/") for k in fx if k.startswith("gsd_eval/")}
        for k, g in gsd.items():
            assert_close(k, g, fx["gsd_eval/" + k], 1e-4, 1e-5 * max(float(np.max(np.abs(fx["gsd_eval/" + k]))), 1.0))
        m.train()
        y, stats = run(m, xs, True)
    assert_close("train y", to_channels_first(y), fx["out_train/y"], 1e-4, 1e-5)
    nnx.update(m, stats)
    after = export_torch_state_dict(m)
    keys = [k for k in fx if k.startswith("sd_after_train/")]
    assert len(keys) == 8
    for k in keys:
        assert_close(k, after[k.removeprefix("sd_after_train/")], fx[k], 1e-4, 1e-5)
