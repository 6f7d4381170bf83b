"""ResNet3D / BasicBlock3D: structure, parameter counts, drop-path schedule and parity with the official
``CustomResNet3D`` fixture (``resnet3d.npz``: eval outputs, input gradient, train-mode outputs, running stats)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from voxdet_jax.nn.layers import count_params
from voxdet_jax.nn.options import BuildOptions
from voxdet_jax.nn.resnet3d import BasicBlock3D, ResNet3D, drop_path_rates
from voxdet_jax.porting.torch_state import export_torch_state_dict, load_torch_state_dict, state_dict_from_fixture

T2C = (0, 2, 3, 4, 1)  # torch (N, C, X, Y, Z) -> channel-last


def _c2t(a):
    return np.transpose(np.asarray(a), (0, 4, 1, 2, 3))


def test_drop_path_schedule():
    np.testing.assert_allclose(sum(drop_path_rates([2, 2, 2], 0.3), []), [0, 0.05, 0.1, 0.15, 0.2, 0.25])
    r9 = sum(drop_path_rates([3, 3, 3], 0.3), [])
    np.testing.assert_allclose(r9, [0.3 * b / 9 for b in range(9)])
    m = ResNet3D(8, num_layers=(3, 3, 3), num_channels=(8,) * 3, drop_path_rate=0.3, rngs=nnx.Rngs(0))
    got = [m.layers[s][b].drop_path.rate for s in range(3) for b in range(3)]
    np.testing.assert_allclose(got, r9)


def test_released_param_counts():
    """Spec §4.8: [2,2,2] = 6,639,360, [3,3,3] = 9,295,104 trainable params at 128 channels."""
    bn = nnx.eval_shape(lambda: ResNet3D(128, num_layers=(2, 2, 2), norm="bn", rngs=nnx.Rngs(0)))
    gn = nnx.eval_shape(lambda: ResNet3D(128, num_layers=(3, 3, 3), norm="gn", rngs=nnx.Rngs(0)))
    assert count_params(bn) == 6_639_360
    assert count_params(gn) == 9_295_104
    assert count_params(BasicBlock3D(16, 16, rngs=nnx.Rngs(0))) == 2 * (16 * 16 * 27 + 32)


def test_errors():
    with pytest.raises(ValueError, match="downsample"):
        BasicBlock3D(8, 16, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="same length"):
        ResNet3D(8, num_layers=(2, 2), num_channels=(8,) * 3, rngs=nnx.Rngs(0))
    m = ResNet3D(8, num_layers=(1, 1, 1), num_channels=(8,) * 3, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="ResNet3D input x"):
        m(jnp.zeros((1, 8, 8, 4, 3)))


@pytest.mark.parametrize("case", ["bn", "gn"])
def test_parity_official(official, case):
    fx = official("resnet3d")
    cfg = fx["meta"][case]
    c = cfg["numC_input"]
    norm = "gn" if "norm_cfg" in cfg else "bn"
    groups = cfg.get("norm_cfg", {}).get("num_groups", 32)
    m = ResNet3D(
        c,
        num_layers=cfg["num_layer"],
        num_channels=cfg["num_channels"],
        strides=cfg["stride"],
        drop_path_rate=cfg["drop_path_rate"],
        norm=norm,
        options=BuildOptions(num_groups=groups),
        rngs=nnx.Rngs(0),
    )
    sd = state_dict_from_fixture(fx, f"{case}/sd/")
    load_torch_state_dict(m, sd)
    x = jnp.asarray(np.transpose(fx["in/x"], T2C))
    with jax.default_matmul_precision("highest"):
        m.eval()

        def total(model, x):
            return sum(jnp.sum(o) for o in model(x))

        outs = m(x)
        for i, o in enumerate(outs):
            np.testing.assert_allclose(_c2t(o), fx[f"{case}/out_eval/l{i}"], rtol=1e-4, atol=1e-4)
        gx = jax.grad(total, argnums=1)(m, x)
        np.testing.assert_allclose(_c2t(gx), fx[f"{case}/grad_eval/x"], rtol=1e-4, atol=1e-4)

        m.train()
        m.set_attributes(deterministic=True)  # the fixture's train pass has DropPath disabled
        outs = m(x)
        for i, o in enumerate(outs):
            np.testing.assert_allclose(_c2t(o), fx[f"{case}/out_train/l{i}"], rtol=1e-4, atol=1e-4)
    after = export_torch_state_dict(m)
    pref = f"{case}/sd_after_train/"
    keys = [k for k in fx if k.startswith(pref)]
    assert keys
    for k in keys:
        np.testing.assert_allclose(after[k[len(pref) :]], fx[k], rtol=1e-4, atol=1e-5, err_msg=k)


def test_remat_and_fold_match_plain():
    kw = dict(num_layers=(1, 1, 1), num_channels=(8, 8, 8), norm="gn")
    a = ResNet3D(8, **kw, options=BuildOptions(num_groups=4), rngs=nnx.Rngs(1))
    b = ResNet3D(
        8,
        **kw,
        options=BuildOptions(num_groups=4, conv_impl="fold", remat=True),
        rngs=nnx.Rngs(1),
    )
    a.eval()
    b.eval()
    x = jax.random.normal(jax.random.key(0), (2, 8, 8, 4, 8))
    with jax.default_matmul_precision("highest"):
        grad = nnx.jit(nnx.grad(lambda m, x: sum(jnp.sum(o**2) for o in m(x))))
        ga, gb = grad(a, x), grad(b, x)
    for u, v in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-4, atol=1e-4)
    assert [o.shape for o in a(x)] == [(2, 8, 8, 4, 8), (2, 4, 4, 2, 8), (2, 2, 2, 1, 8)]
