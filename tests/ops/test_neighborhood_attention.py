"""Neighbourhood attention ops (NATTEN 0.14.6 ``natten2dqkrpb`` / ``natten2dav``, dilation 1): values vs an
independent NumPy brute-force loop, gradients vs autodiff of a dense masked attention built from the same loop,
the official fixture's intermediates (``natten_cross_attention.npz`` mid/*), and bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_fixture

from voxdet_jax.ops.neighborhood_attention import (
    na2d_av,
    na2d_qk_rpb,
    neighborhood_attention_2d,
    window_starts,
)


def camera_fixture(name: str) -> dict[str, np.ndarray]:
    """A file of the camera fixtures ``torch_official_camera/``, the sibling of the LiDAR fixture folder
    (``conftest.fixtures_dir()``); skips, or fails under CI, like :func:`conftest.load_fixture`."""
    return load_fixture(f"../torch_official_camera/{name}")


def brute_force(q, k, rpb, kernel):
    """Plain loops over queries and neighbours (float64). q, k (B, H, W, heads, d) -> logits (B, H, W, heads, k*k)
    and the window as a list of (row, col) per query."""
    B, H, W, nh, _ = q.shape
    r = kernel // 2
    logits = np.zeros((B, H, W, nh, kernel * kernel))
    windows = {}
    for i in range(H):
        si = min(max(i - r, 0), H - kernel)
        for j in range(W):
            sj = min(max(j - r, 0), W - kernel)
            windows[i, j] = [(si + a, sj + c) for a in range(kernel) for c in range(kernel)]
            for n, (y, x) in enumerate(windows[i, j]):
                for h in range(nh):
                    bias = 0.0 if rpb is None else rpb[h, y - i + kernel - 1, x - j + kernel - 1]
                    logits[:, i, j, h, n] = np.einsum("bd,bd->b", q[:, i, j, h], k[:, y, x, h]) + bias
    return logits, windows


def brute_force_av(attn, v, windows):
    out = np.zeros(v.shape)
    for (i, j), win in windows.items():
        for n, (y, x) in enumerate(win):
            out[:, i, j] += attn[:, i, j, :, n, None] * v[:, y, x]
    return out


def dense_reference(windows, H, W, kernel):
    """A differentiable dense formulation from the loop's windows: attention over all H*W keys with a mask and
    the bias picked by a one-hot (no tiles, no band gathers). Returns f(q, k, v, rpb) -> (B, H, W, heads, d)."""
    n2 = 2 * kernel - 1
    mask = np.zeros((H * W, H * W), bool)
    onehot = np.zeros((H * W, H * W, n2 * n2), np.float32)
    for (i, j), win in windows.items():
        for y, x in win:
            mask[i * W + j, y * W + x] = True
            onehot[i * W + j, y * W + x, (y - i + kernel - 1) * n2 + (x - j + kernel - 1)] = 1.0

    def f(q, k, v, rpb):
        B, _, _, nh, d = q.shape
        qf, kf, vf = (a.reshape(B, H * W, nh, d) for a in (q, k, v))
        bias = jnp.einsum("pqn,hn->hpq", onehot, rpb.reshape(nh, -1))
        s = jnp.einsum("bphd,bqhd->bhpq", qf, kf) + bias
        s = jnp.where(mask, s, -jnp.inf)
        return jnp.einsum("bhpq,bqhd->bphd", jax.nn.softmax(s, -1), vf).reshape(B, H, W, nh, d)

    return f


# (B, H, W, heads, head_dim, kernel, tile): H == k (every query sees all rows), a map with an interior, a
# tile that does not divide the map, k = 3 and 7, batch 2
CASES = [
    (2, 5, 7, 2, 3, 5, (4, 8)),
    (1, 11, 9, 1, 4, 3, (4, 4)),
    (1, 9, 13, 3, 2, 5, (3, 5)),
    (1, 7, 8, 2, 3, 7, (2, 3)),
]


def test_window_starts():
    np.testing.assert_array_equal(window_starts(7, 5), [0, 0, 0, 1, 2, 2, 2])
    np.testing.assert_array_equal(window_starts(5, 5), [0, 0, 0, 0, 0])


@pytest.mark.parametrize("case", CASES, ids=lambda c: "x".join(map(str, c[:6])) + f"_tile{c[6][0]}x{c[6][1]}")
def test_values_vs_brute_force(case):
    B, H, W, nh, d, kernel, tile = case
    rng = np.random.default_rng(sum(case[:6]))
    q, k, v = (rng.standard_normal((B, H, W, nh, d)).astype(np.float32) for _ in range(3))
    rpb = rng.standard_normal((nh, 2 * kernel - 1, 2 * kernel - 1)).astype(np.float32)
    attn = rng.random((B, H, W, nh, kernel * kernel)).astype(np.float32)
    want_logits, windows = brute_force(q.astype(np.float64), k.astype(np.float64), rpb.astype(np.float64), kernel)

    @jax.jit
    def run(q, k, v, rpb, attn):
        return (
            na2d_qk_rpb(q, k, rpb, kernel, tile=tile),
            na2d_qk_rpb(q, k, None, kernel, tile=tile),
            na2d_av(attn, v, kernel, tile=tile),
        )

    with jax.default_matmul_precision("highest"):
        logits, no_bias, av = run(q, k, v, rpb, attn)
    np.testing.assert_allclose(logits, want_logits, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(no_bias, brute_force(q, k, None, kernel)[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(av, brute_force_av(attn.astype(np.float64), v.astype(np.float64), windows), atol=1e-5)


@pytest.mark.parametrize("case", [CASES[0], CASES[2]], ids=["H_eq_k", "border_tile3x5"])
def test_gradients_vs_dense_masked_attention(case):
    B, H, W, nh, d, kernel, tile = case
    rng = np.random.default_rng(7)
    args = [rng.standard_normal((B, H, W, nh, d)).astype(np.float32) for _ in range(3)]
    args.append(rng.standard_normal((nh, 2 * kernel - 1, 2 * kernel - 1)).astype(np.float32))
    cot = rng.standard_normal((B, H, W, nh, d)).astype(np.float32)
    windows = brute_force(args[0][:, :, :, :1, :1], args[0][:, :, :, :1, :1], None, kernel)[1]
    ref = dense_reference(windows, H, W, kernel)

    def loss(fn):
        return lambda *a: jnp.sum(fn(*a) * cot)

    with jax.default_matmul_precision("highest"):
        got = jax.jit(
            jax.value_and_grad(loss(lambda *a: neighborhood_attention_2d(*a, kernel, tile=tile)), (0, 1, 2, 3))
        )(*args)
        want = jax.jit(jax.value_and_grad(loss(ref), (0, 1, 2, 3)))(*args)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-5)
    for name, g, w in zip(("q", "k", "v", "rpb"), got[1], want[1], strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5, err_msg=f"d loss / d {name}")
    if case is CASES[2]:  # the hand-written VJPs of the static gathers == JAX's transposes of them
        fn = loss(lambda *a: neighborhood_attention_2d(*a, kernel, tile=tile, impl="autodiff"))
        with jax.default_matmul_precision("highest"):
            auto = jax.jit(jax.grad(fn, (0, 1, 2, 3)))(*args)
        for name, g, w in zip(("q", "k", "v", "rpb"), got[1], auto, strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6, err_msg=f"vjp vs autodiff d loss / d {name}")


@pytest.mark.parametrize("sub", ["cfg", "h2"])
def test_fixture_intermediates(sub):
    """mid/q_scaled, mid/k, sd rpb -> mid/attn_logits; softmax -> mid/attn_softmax; with mid/v -> mid/av."""
    fx = camera_fixture("natten_cross_attention")
    prefix = "neighbor_atttention." if sub == "cfg" else ""
    kernel = 5

    def cl(a):  # fixture (B, heads, H, W, x) -> ours (B, H, W, heads, x)
        return np.moveaxis(fx[f"{sub}/mid/{a}"], 1, 3)

    @jax.jit
    def run(q, k, v, rpb, attn_ref):
        logits = na2d_qk_rpb(q, k, rpb, kernel)
        av = na2d_av(attn_ref, v, kernel)
        return logits, jax.nn.softmax(logits, axis=-1), av, neighborhood_attention_2d(q, k, v, rpb, kernel)

    with jax.default_matmul_precision("highest"):
        logits, attn, av, fused = run(cl("q_scaled"), cl("k"), cl("v"), fx[f"{sub}/sd/{prefix}rpb"], cl("attn_softmax"))
    np.testing.assert_allclose(logits, cl("attn_logits"), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(attn, cl("attn_softmax"), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(av, cl("av"), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fused, cl("av"), rtol=1e-4, atol=1e-5)


def test_bad_input():
    x = jnp.zeros((1, 5, 7, 1, 4))
    rpb = jnp.zeros((1, 9, 9))
    with pytest.raises(ValueError, match="H and W must be >= kernel_size"):
        na2d_qk_rpb(x[:, :4], x[:, :4], rpb, 5)
    with pytest.raises(ValueError, match="kernel_size must be odd"):
        na2d_qk_rpb(x, x, rpb, 4)
    with pytest.raises(ValueError, match="rpb must be"):
        na2d_qk_rpb(x, x, rpb[:, :7, :7], 5)
    with pytest.raises(ValueError, match="k must have q's shape"):
        na2d_qk_rpb(x, x[..., :3], rpb, 5)
    with pytest.raises(ValueError, match="attn must be"):
        na2d_av(jnp.zeros((1, 5, 7, 1, 9)), x, 5)
    with pytest.raises(ValueError, match=r"q must be \(B, H, W, heads, head_dim\)"):
        na2d_qk_rpb(x[0], x[0], rpb, 5)
    with pytest.raises(ValueError, match="impl must be"):
        na2d_qk_rpb(x, x, rpb, 5, impl="scatter")
    with pytest.raises(ValueError, match="tile must be"):
        na2d_av(jnp.zeros((1, 5, 7, 1, 25)), x, 5, tile=(0, 4))
