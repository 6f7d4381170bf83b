"""Basic layers against live torch (conv, GN, BN incl. running stats, Linear, DropPath)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import torch_or_skip
from flax import nnx

from voxdet_jax.nn.layers import (
    BatchNorm,
    Conv2d,
    Conv3d,
    ConvModule,
    DropPath,
    GroupNorm,
    Linear,
    after,
    count_params,
    remat_call,
)
from voxdet_jax.porting.torch_state import export_torch_state_dict, load_torch_state_dict


def _to_t(torch, x):  # channel-last numpy -> NC... torch
    return torch.from_numpy(np.moveaxis(x, -1, 1).copy())


def _from_t(t):
    return np.moveaxis(t.detach().numpy(), 1, -1)


@pytest.mark.parametrize("impl", ["xla", "fold"])
@pytest.mark.parametrize("stride,padding,k", [(1, 1, 3), (2, 1, 3), ((1, 2, 2), 0, 1), (2, 0, 2)])
def test_conv3d_matches_torch(impl, stride, padding, k):
    torch = torch_or_skip()
    tc = torch.nn.Conv3d(5, 7, k, stride=stride, padding=padding)
    conv = Conv3d(5, 7, k, stride=stride, padding=padding, impl=impl, rngs=nnx.Rngs(0))
    load_torch_state_dict(conv, tc.state_dict())
    x = np.random.default_rng(0).standard_normal((2, 9, 6, 5, 5)).astype(np.float32)
    with jax.default_matmul_precision("highest"):
        y = np.asarray(conv(jnp.asarray(x)))
    np.testing.assert_allclose(y, _from_t(tc(_to_t(torch, x))), rtol=1e-5, atol=1e-5)


def _conv3d_and_torch_grads(impl, shape, k, stride, padding, seed):
    """A 5 -> 7 Conv3d with torch's weights: ``(conv, (y, dL/dx, dL/dparams), (torch y, torch x, torch conv))`` for
    ``L = sum(y * g)`` with the same random ``g`` on both sides (torch's ``.grad`` filled)."""
    torch = torch_or_skip()
    tc = torch.nn.Conv3d(5, 7, k, stride=stride, padding=padding)
    conv = Conv3d(5, 7, k, stride=stride, padding=padding, impl=impl, rngs=nnx.Rngs(0))
    load_torch_state_dict(conv, tc.state_dict())
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(shape).astype(np.float32)
    xt = _to_t(torch, x).requires_grad_(True)
    yt = tc(xt)
    gt = rng.standard_normal(yt.shape).astype(np.float32)
    (yt * torch.from_numpy(gt)).sum().backward()
    graphdef, params = nnx.split(conv)

    def loss(p, x):
        y = nnx.merge(graphdef, p)(x)
        return jnp.sum(y * jnp.asarray(np.moveaxis(gt, 1, -1))), y

    with jax.default_matmul_precision("highest"):
        (gp, gx), y = jax.jit(jax.grad(loss, argnums=(0, 1), has_aux=True))(params, jnp.asarray(x))
    return conv, (y, gx, gp), (yt, xt, tc)


@pytest.mark.parametrize("impl", ["xla", "fold"])
@pytest.mark.parametrize(
    "stride,padding,k",
    [
        (1, 1, 3),
        (1, 0, 3),
        (1, (1, 0, 2), 3),
        (1, 1, 2),
        (2, 1, 3),
        ((1, 1, 2), 1, 3),
        (1, 0, 1),
        ((2, 1, 1), (1, 0, 1), 3),
    ],
)
def test_conv3d_gradients_match_torch(impl, stride, padding, k):
    """Input and weight gradients (``fold`` has a hand-written VJP for stride 1: per-z-tap input gradient, matmul
    weight gradient; the latter also for x/y stride 1)."""
    conv, (y, gx, gp), (yt, xt, tc) = _conv3d_and_torch_grads(impl, (2, 9, 6, 5, 5), k, stride, padding, seed=4)
    np.testing.assert_allclose(np.asarray(gx), _from_t(xt.grad), rtol=1e-4, atol=1e-4)
    w_t = np.transpose(np.asarray(gp["weight"][...]), (4, 3, 0, 1, 2))  # (kx,ky,kz,I,O) -> torch (O,I,kx,ky,kz)
    np.testing.assert_allclose(w_t, tc.weight.grad.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(gp["bias"][...]), tc.bias.grad.numpy(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    "shape,k,stride,padding,applies",
    [
        ((2, 7, 6, 8, 5), 3, 1, 1, True),
        ((1, 5, 6, 4, 5), (1, 3, 3), 1, (0, 1, 1), True),
        ((1, 6, 5, 6, 5), (3, 1, 3), 1, (1, 0, 1), True),
        ((1, 6, 6, 2, 5), 3, 1, (2, 0, 1), True),  # x/y padding 0 .. k - 1
        ((2, 7, 6, 5, 5), 3, 1, 1, False),  # odd Z: folded conv
        ((1, 6, 6, 8, 5), 3, 2, 1, False),  # strided
        ((1, 6, 6, 8, 5), 3, 1, (1, 1, 0), False),  # z padding 0
    ],
)
def test_winograd_conv3d_matches_torch(shape, k, stride, padding, applies):
    """``impl="winograd"``: output, input and weight gradients against torch; the shapes it does not cover fall
    back to the folded conv."""
    from voxdet_jax.nn.layers import winograd_z_applies

    conv, (y, gx, gp), (yt, xt, tc) = _conv3d_and_torch_grads("winograd", shape, k, stride, padding, seed=7)
    assert winograd_z_applies(shape, conv.kernel_size, conv.stride, conv.padding) is applies
    np.testing.assert_allclose(np.asarray(y), _from_t(yt), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(gx), _from_t(xt.grad), rtol=1e-4, atol=1e-4)
    w_t = np.transpose(np.asarray(gp["weight"][...]), (4, 3, 0, 1, 2))
    np.testing.assert_allclose(w_t, tc.weight.grad.numpy(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("nz", [8, 6])  # F(4, 3) and F(2, 3)
def test_winograd_conv3d_float32_error(nz):
    # float32 Winograd against a float64 direct sum: the transforms' reassociation stays at a few 1e-6 relative
    from voxdet_jax.nn.layers import _conv3d_winograd_z, winograd_z_tile

    assert winograd_z_tile(nz) == (4 if nz == 8 else 2)
    rng = np.random.default_rng(10)
    x = rng.standard_normal((1, 6, 5, nz, 48))
    w = rng.standard_normal((3, 3, 3, 48, 8)) * 0.05
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (1, 1), (0, 0)))
    want = sum(
        np.einsum("bxyzi,io->bxyzo", xp[:, i : i + 6, j : j + 5, k : k + nz], w[i, j, k])
        for i in range(3)
        for j in range(3)
        for k in range(3)
    )
    got = np.asarray(_conv3d_winograd_z(jnp.asarray(x, jnp.float32), jnp.asarray(w, jnp.float32), (1, 1, 1)))
    assert np.abs(got - want).max() <= 5e-6 * np.abs(want).max()


def test_winograd_conv3d_bfloat16_and_errors():
    # bfloat16 in, bfloat16 out, close to the float32 result at bfloat16 precision; an unknown impl is refused
    rng = np.random.default_rng(8)
    x = jnp.asarray(rng.standard_normal((1, 6, 6, 8, 16)).astype(np.float32))
    conv = Conv3d(16, 8, 3, padding=1, impl="winograd", rngs=nnx.Rngs(0))
    want = np.asarray(Conv3d(16, 8, 3, padding=1, impl="xla", rngs=nnx.Rngs(0))(x))
    got = conv(x.astype(jnp.bfloat16))
    assert got.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(got.astype(jnp.float32)), want, rtol=0, atol=0.05 * np.abs(want).max())
    with pytest.raises(ValueError, match="impl must be one of"):
        Conv3d(4, 4, 3, impl="winograd_xy", rngs=nnx.Rngs(0))


@pytest.mark.parametrize("stride,padding", [((1, 1, 1), (1, 1, 1)), ((1, 1, 2), (1, 0, 1)), ((1, 1, 1), (0, 1, 0))])
@pytest.mark.parametrize("z_chunk", [1, 2, 3, 16])
def test_folded_conv_z_chunks(stride, padding, z_chunk):
    # the folded forward and the hand-written weight / input gradients, over z chunks of every size, equal the
    # one-call forward and its autodiff
    from voxdet_jax.nn import layers

    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.standard_normal((1, 6, 5, 9, 4)).astype(np.float32))
    w = jnp.asarray(rng.standard_normal((3, 3, 3, 4, 3)).astype(np.float32))
    y, vjp = jax.vjp(lambda w_: layers._conv3d_folded_forward(x, w_, stride, padding), w)
    dy = jnp.asarray(rng.standard_normal(y.shape).astype(np.float32))
    with jax.default_matmul_precision("highest"):
        (want,) = vjp(dy)
        got = layers._conv3d_folded_weight_grad(x, dy, w.shape, stride, padding, z_chunk=z_chunk)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    with jax.default_matmul_precision("highest"):
        chunked = layers._conv3d_folded_forward(x, w, stride, padding, z_chunk)
    np.testing.assert_allclose(np.asarray(chunked), np.asarray(y), rtol=1e-5, atol=1e-5)
    if stride == (1, 1, 1):  # the hand-written input gradient (flipped-kernel chunked forward of dy)
        with jax.default_matmul_precision("highest"):
            (want_dx,) = jax.vjp(lambda x_: layers._conv3d_folded_forward(x_, w, stride, padding), x)[1](dy)
            got_dx = layers._conv3d_folded_input_grad(dy, w, padding, z_chunk)
        np.testing.assert_allclose(np.asarray(got_dx), np.asarray(want_dx), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("n", [6, 4095, 5000, 5001])
def test_matmul_tn_row_halves(n):
    # a^T b as the batch of two row halves (even n >= 4096) or one GEMM, against float64
    from voxdet_jax.nn.layers import _matmul_tn

    rng = np.random.default_rng(6)
    a = rng.standard_normal((n, 12)).astype(np.float32)
    b = rng.standard_normal((n, 5)).astype(np.float32)
    with jax.default_matmul_precision("highest"):
        got = np.asarray(jax.jit(_matmul_tn)(a, b))
    np.testing.assert_allclose(got, a.astype(np.float64).T @ b, rtol=1e-4, atol=1e-3)


def test_folded_conv_weight_grad_with_row_halves():
    # a chunk of >= 4096 padded-grid rows takes the two-halves GEMM in the weight gradient
    from voxdet_jax.nn import layers

    rng = np.random.default_rng(9)
    x = jnp.asarray(rng.standard_normal((1, 40, 40, 4, 3)).astype(np.float32))
    w = jnp.asarray(rng.standard_normal((3, 3, 3, 3, 2)).astype(np.float32))
    y, vjp = jax.vjp(lambda w_: layers._conv3d_folded_forward(x, w_, (1, 1, 1), (1, 1, 1)), w)
    dy = jnp.asarray(rng.standard_normal(y.shape).astype(np.float32))
    with jax.default_matmul_precision("highest"):
        (want,) = vjp(dy)
        got = layers._conv3d_folded_weight_grad(x, dy, w.shape, (1, 1, 1), (1, 1, 1), z_chunk=4)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-3)


def test_conv2d_groups_dilation_matches_torch():
    torch = torch_or_skip()
    tc = torch.nn.Conv2d(8, 4, 3, stride=2, padding=2, dilation=2, groups=4)
    conv = Conv2d(8, 4, 3, stride=2, padding=2, dilation=2, groups=4, rngs=nnx.Rngs(0))
    load_torch_state_dict(conv, tc.state_dict())
    x = np.random.default_rng(1).standard_normal((2, 11, 9, 8)).astype(np.float32)
    with jax.default_matmul_precision("highest"):
        y = np.asarray(conv(jnp.asarray(x)))
    np.testing.assert_allclose(y, _from_t(tc(_to_t(torch, x))), rtol=1e-5, atol=1e-5)


def test_linear_and_roundtrip():
    torch = torch_or_skip()
    tl = torch.nn.Linear(6, 3)
    lin = Linear(6, 3, rngs=nnx.Rngs(0))
    sd = {k: v.detach().numpy() for k, v in tl.state_dict().items()}
    load_torch_state_dict(lin, sd)
    x = np.random.default_rng(2).standard_normal((4, 6)).astype(np.float32)
    with jax.default_matmul_precision("highest"):
        np.testing.assert_allclose(
            np.asarray(lin(jnp.asarray(x))), tl(torch.from_numpy(x)).detach().numpy(), 1e-5, 1e-6
        )
    back = export_torch_state_dict(lin)
    assert set(back) == set(sd) and all(np.array_equal(back[k], sd[k]) for k in sd)


def test_group_norm_two_pass_matches_torch():
    torch = torch_or_skip()
    tg = torch.nn.GroupNorm(4, 8)
    with torch.no_grad():
        tg.weight.normal_()
        tg.bias.normal_()
    gn = GroupNorm(4, 8)
    load_torch_state_dict(gn, tg.state_dict())
    # large offset: a one-pass E[x^2]-E[x]^2 variance would lose precision here
    x = (np.random.default_rng(3).standard_normal((2, 5, 4, 3, 8)) * 0.1 + 300).astype(np.float32)
    np.testing.assert_allclose(np.asarray(gn(jnp.asarray(x))), _from_t(tg(_to_t(torch, x))), rtol=1e-4, atol=2e-3)


@pytest.mark.parametrize("shape,groups", [((2, 5, 4, 3, 8), 4), ((3, 7, 16), 16), ((1, 6, 5, 4, 32), 1)])
def test_group_norm_gradients_match_torch(shape, groups):
    """The hand-written VJP (per-channel sums) against torch autograd: input, weight and bias gradients."""
    torch = torch_or_skip()
    c = shape[-1]
    tg = torch.nn.GroupNorm(groups, c)
    with torch.no_grad():
        tg.weight.normal_()
        tg.bias.normal_()
    gn = GroupNorm(groups, c)
    load_torch_state_dict(gn, tg.state_dict())
    rng = np.random.default_rng(5)
    x = (rng.standard_normal(shape) * 2 + 3).astype(np.float32)
    g = rng.standard_normal(shape).astype(np.float32)
    xt = _to_t(torch, x).requires_grad_(True)
    (tg(xt) * _to_t(torch, g)).sum().backward()
    graphdef, params = nnx.split(gn)
    gp, gx = jax.jit(jax.grad(lambda p, x: jnp.sum(nnx.merge(graphdef, p)(x) * jnp.asarray(g)), argnums=(0, 1)))(
        params, jnp.asarray(x)
    )
    np.testing.assert_allclose(np.asarray(gx), _from_t(xt.grad), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(gp["weight"][...]), tg.weight.grad.numpy(), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(np.asarray(gp["bias"][...]), tg.bias.grad.numpy(), rtol=1e-4, atol=1e-3)


def test_remat_call_same_values_and_gradients():
    conv = ConvModule(4, 6, 3, padding=1, norm="gn", num_groups=2, ndim=3, conv_impl="fold", rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(0), (2, 5, 4, 3, 4))
    graphdef, params = nnx.split(conv)

    def loss(p, x, remat):
        m = nnx.merge(graphdef, p)
        y = remat_call(m, x) if remat else m(x)
        return jnp.sum(jnp.sin(y))

    plain = jax.jit(jax.value_and_grad(lambda p, x: loss(p, x, False), argnums=(0, 1)))(params, x)
    remat = jax.jit(jax.value_and_grad(lambda p, x: loss(p, x, True), argnums=(0, 1)))(params, x)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(remat), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


def test_remat_call_updates_batch_statistics_like_the_plain_call():
    """A BatchNorm block in training: same output, same gradients, same running-statistics update."""
    block = ConvModule(3, 4, 3, padding=1, norm="bn", ndim=3, conv_impl="fold", rngs=nnx.Rngs(0))
    block.train()
    x = jax.random.normal(jax.random.key(1), (2, 4, 5, 3, 3)) * 2 + 1
    graphdef, params, stats = nnx.split(block, nnx.Param, ...)

    def loss(p, st, x, remat):
        m = nnx.merge(graphdef, p, jax.tree.map(lambda v: v, st))  # fresh Variables at this trace level
        y = remat_call(m, x) if remat else m(x)
        return jnp.sum(jnp.sin(y)), nnx.split(m, nnx.Param, ...)[2]

    def run(remat):
        f = jax.value_and_grad(lambda p, st, x: loss(p, st, x, remat), has_aux=True)
        return jax.jit(f)(params, stats, x)

    (lp, sp), gp = run(False)
    (lr, sr), gr = run(True)
    np.testing.assert_allclose(float(lp), float(lr), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(gp) + jax.tree.leaves(sp), jax.tree.leaves(gr) + jax.tree.leaves(sr), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    moved = [np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in zip(jax.tree.leaves(stats), jax.tree.leaves(sr))]
    assert max(moved) > 0  # the running statistics were updated, through the remat path too


def test_after_is_exact_and_keeps_dtypes():
    tree = {"a": jnp.arange(5.0), "i": jnp.arange(3), "b": jnp.full((2,), -1.5, jnp.bfloat16)}
    for cot in (jnp.ones(3), jnp.array([jnp.nan, 1.0]), jnp.array([jnp.inf])):
        out = after(tree, cot)
        assert all(out[k].dtype == tree[k].dtype for k in tree)
        for k in tree:
            np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(tree[k]))
    assert after(tree, jnp.arange(3)) is tree  # integer cotangent: nothing to depend on


def test_materialized_is_exact_and_differentiable():
    from voxdet_jax.ops.schedule import materialized

    tree = {
        "a": jnp.array([1.0, jnp.nan, jnp.inf, -jnp.inf]),
        "i": jnp.arange(3),
        "b": jnp.full((2,), -1.5, jnp.bfloat16),
    }
    for t in (tree, {**tree, "a": jnp.arange(4.0)}):  # a non-finite first element takes the other branch
        out = jax.jit(materialized)(t)
        for k in t:
            assert out[k].dtype == t[k].dtype
            np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(t[k]))
    g = jax.grad(lambda v: jnp.sum(materialized(v * v)))(jnp.arange(3.0))
    np.testing.assert_array_equal(np.asarray(g), [0.0, 2.0, 4.0])
    assert materialized({"i": jnp.arange(3)})["i"] is not None  # no floating leaf: returned as is


def test_batch_norm_train_eval_and_running_stats():
    torch = torch_or_skip()
    tb = torch.nn.BatchNorm3d(6)
    bn = BatchNorm(6)
    rng = np.random.default_rng(4)
    for _ in range(3):
        x = (rng.standard_normal((2, 4, 3, 5, 6)) * 2 + 1).astype(np.float32)
        np.testing.assert_allclose(np.asarray(bn(jnp.asarray(x))), _from_t(tb(_to_t(torch, x))), 1e-5, 1e-5)
    np.testing.assert_allclose(np.asarray(bn.running_mean[...]), tb.running_mean.numpy(), 1e-6, 1e-6)
    np.testing.assert_allclose(np.asarray(bn.running_var[...]), tb.running_var.numpy(), 1e-5, 1e-6)
    assert int(bn.num_batches_tracked[...]) == int(tb.num_batches_tracked)
    tb.eval()
    bn.use_running_average = True
    np.testing.assert_allclose(np.asarray(bn(jnp.asarray(x))), _from_t(tb(_to_t(torch, x))), 1e-5, 1e-5)


def test_batch_norm_mask_ignores_padding():
    x = np.random.default_rng(5).standard_normal((1, 10, 3)).astype(np.float32)
    padded = np.concatenate([x, np.full((1, 6, 3), 1e3, np.float32)], axis=1)
    mask = np.arange(16)[None] < 10
    a, b = BatchNorm(3), BatchNorm(3)
    np.testing.assert_allclose(
        np.asarray(a(jnp.asarray(padded), jnp.asarray(mask)))[:, :10],
        np.asarray(b(jnp.asarray(x))),
        1e-5,
        1e-5,
    )
    np.testing.assert_allclose(np.asarray(a.running_var[...]), np.asarray(b.running_var[...]), 1e-6)


def test_drop_path_statistics_and_eval_identity():
    dp = DropPath(0.25, rngs=nnx.Rngs(dropout=0))
    x = jnp.ones((4000, 3))
    y = np.asarray(dp(x))
    kept = (y[:, 0] > 0).mean()
    assert abs(kept - 0.75) < 0.03
    np.testing.assert_allclose(y[y[:, 0] > 0], 1 / 0.75, rtol=1e-6)
    assert (y == y[:, :1]).all(), "drop path must drop whole samples"
    dp.deterministic = True
    assert np.array_equal(np.asarray(dp(x)), np.asarray(x))


def test_conv_module_keys_and_count():
    m = ConvModule(4, 8, 3, padding=1, norm="gn", num_groups=2, rngs=nnx.Rngs(0))
    assert sorted(export_torch_state_dict(m)) == ["conv.weight", "gn.bias", "gn.weight"]
    assert count_params(m) == 8 * 4 * 27 + 16


def test_bad_input_raises():
    conv = Conv3d(4, 4, 3, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="expects x of shape"):
        conv(jnp.zeros((1, 4, 4, 4, 5)))
    with pytest.raises(ValueError, match="divisible"):
        GroupNorm(3, 8)
