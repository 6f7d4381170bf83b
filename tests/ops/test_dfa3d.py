"""DFA3D depth-weighted deformable attention vs a NumPy loop port of the CUDA kernels and the official fixture."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import assert_close, load_fixture
from voxdet_jax.ops.dfa3d import dfa3d_attention, dfa3d_depth_score

CORNERS = ((0, 0), (0, 1), (1, 1), (1, 0))  # the kernel's slot order (dh, dw)


def load_camera_fixture(name: str) -> dict[str, np.ndarray]:
    """conftest's ``load_fixture`` (skip / CI-fail rule) for ``torch_official_camera/`` next to the LiDAR fixtures."""
    return load_fixture(f"../torch_official_camera/{name}")


def brute_force(value, dist, shapes, loc, attn):
    """Loop port of ``ms_depth_score_sample`` + ``wms_deform_attn`` (float64): out ``(B, Q, M*d)``, score."""
    value, dist, loc, attn = (np.asarray(a, np.float64) for a in (value, dist, loc, attn))
    b_n, _, m_n, c_n = value.shape
    depth = dist.shape[-1]
    q_n, _, l_n, p_n = attn.shape[1:]
    out = np.zeros((b_n, q_n, m_n, c_n))
    score = np.zeros((b_n, q_n, m_n, l_n, p_n, 4))
    starts = np.cumsum([0] + [h * w for h, w in shapes])
    for b in range(b_n):
        for q in range(q_n):
            for m in range(m_n):
                for li, (hs, ws) in enumerate(shapes):
                    for p in range(p_n):
                        x, y, z = loc[b, q, m, li, p]
                        h, w, d = y * hs - 0.5, x * ws - 0.5, z * depth - 0.5
                        if not (-1 < h < hs and -1 < w < ws and -1 < d < depth):
                            continue
                        h0, w0, d0 = int(np.floor(h)), int(np.floor(w)), int(np.floor(d))
                        lh, lw, ld = h - h0, w - w0, d - d0
                        for k, (dh, dw) in enumerate(CORNERS):
                            hc, wc = h0 + dh, w0 + dw
                            if not (0 <= hc < hs and 0 <= wc < ws):
                                continue
                            row = dist[b, starts[li] + hc * ws + wc]
                            lo = row[d0] if 0 <= d0 < depth else 0.0
                            hi = row[d0 + 1] if 0 <= d0 + 1 < depth else 0.0
                            sc = (1 - ld) * lo + ld * hi
                            score[b, q, m, li, p, k] = sc
                            bil = (lh if dh else 1 - lh) * (lw if dw else 1 - lw)
                            out[b, q, m] += attn[b, q, m, li, p] * bil * sc * value[b, starts[li] + hc * ws + wc, m]
    return out.reshape(b_n, q_n, m_n * c_n), score


def _random_case(seed, b=2, q=5, m=2, c=3, shapes=((3, 4), (2, 3)), depth=5, p=3):
    rng = np.random.default_rng(seed)
    s = sum(h * w for h, w in shapes)
    value = rng.normal(size=(b, s, m, c)).astype(np.float32)
    dist = rng.uniform(size=(b, s, depth)).astype(np.float32)
    # locations over [-0.3, 1.3]: many points skipped, corners off the map, depth taps outside [0, D - 1]
    loc = rng.uniform(-0.3, 1.3, size=(b, q, m, len(shapes), p, 3)).astype(np.float32)
    attn = rng.uniform(size=(b, q, m, len(shapes), p)).astype(np.float32)
    return value, dist, shapes, loc, attn


@pytest.fixture(scope="module")
def small_case():
    return _random_case(0)


def test_forward_matches_loop(small_case):
    value, dist, shapes, loc, attn = small_case
    want, want_score = brute_force(value, dist, shapes, loc, attn)
    assert 0.1 < np.mean(np.all(want_score == 0, axis=-1)) < 0.9  # both skipped and sampled points exercised

    @jax.jit
    def run(v, d, lo, a):
        return {
            "vjp": dfa3d_attention(v, d, shapes, lo, a, impl="vjp"),
            "autodiff": dfa3d_attention(v, d, shapes, lo, a, impl="autodiff"),
            "blocked": dfa3d_attention(v, d, shapes, lo, a, block_queries=2),  # 3 blocks, the last one padded
            "score": dfa3d_depth_score(d, shapes, lo),
            # unbatched inputs, mapped over the batch (jit/vmap-safe)
            "vmap": jax.vmap(lambda *x: dfa3d_attention(x[0], x[1], shapes, x[2], x[3]))(v, d, lo, a),
            "score_vmap": jax.vmap(lambda x, y: dfa3d_depth_score(x, shapes, y))(d, lo),
        }

    got = run(value, dist, loc, attn)
    for name in ("vjp", "autodiff", "blocked", "vmap"):
        assert_close(f"out[{name}]", got[name], want, rtol=1e-5, atol=1e-5)
    assert_close("score", got["score"], want_score, rtol=1e-5, atol=1e-6)
    assert_close("score (vmap)", got["score_vmap"], want_score, rtol=1e-5, atol=1e-6)


def _finite_difference_grads(value, dist, shapes, loc, attn, gout, eps=1e-6):
    """Central differences of ``sum(brute_force * gout)`` w.r.t. every input (float64)."""
    args = [np.asarray(a, np.float64) for a in (value, dist, loc, attn)]

    def f(vals):
        out, _ = brute_force(vals[0], vals[1], shapes, vals[2], vals[3])
        return float(np.sum(out * gout))

    grads = []
    for i, a in enumerate(args):
        g = np.zeros_like(a)
        for j in np.ndindex(a.shape):
            plus = [x.copy() for x in args]
            minus = [x.copy() for x in args]
            plus[i][j] += eps
            minus[i][j] -= eps
            g[j] = (f(plus) - f(minus)) / (2 * eps)
        grads.append(g)
    return grads


def test_gradients_vjp_autodiff_and_finite_differences():
    value, dist, shapes, loc, attn = _random_case(1, b=1, q=2, m=2, c=2, shapes=((3, 4),), depth=4, p=2)
    gout = np.random.default_rng(5).normal(size=(1, 2, 4))

    def loss(impl, block=None):
        return lambda *a: jnp.sum(
            dfa3d_attention(a[0], a[1], shapes, a[2], a[3], impl=impl, block_queries=block) * gout
        )

    with jax.enable_x64(True):
        args = tuple(jnp.asarray(a, jnp.float64) for a in (value, dist, loc, attn))
        g_vjp, g_ad, g_blocked = jax.jit(
            lambda *a: [
                jax.grad(loss(impl, block), argnums=(0, 1, 2, 3))(*a)
                for impl, block in (("vjp", None), ("autodiff", None), ("vjp", 1))
            ]
        )(*args)
    want = _finite_difference_grads(value, dist, shapes, loc, attn, gout)
    for name, gv, ga, gb, gw in zip(("value", "dist", "loc", "attn"), g_vjp, g_ad, g_blocked, want, strict=True):
        assert_close(f"d{name} vjp vs autodiff", gv, ga, rtol=1e-10, atol=1e-12)
        assert_close(f"d{name} blocked vjp", gb, gv, rtol=1e-10, atol=1e-12)
        assert_close(f"d{name} vs finite differences", gv, gw, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("case", ["cfg", "l2"])
def test_official_fixture_mids(case):
    """The fixture's stored sampling locations and value heads give its depth scores and (unprojected) output."""
    fx = load_camera_fixture("dfa3d_attention")
    shapes = tuple(map(tuple, fx[f"{case}/in/spatial_shapes"].tolist()))
    loc = fx[f"{case}/mid/sampling_locations"]
    dist = fx[f"{case}/in/value_dpt_dist"]
    run = jax.jit(lambda v, d, lo, a: (dfa3d_depth_score(d, shapes, lo), dfa3d_attention(v, d, shapes, lo, a)))
    with jax.default_matmul_precision("highest"):
        score, out = run(fx[f"{case}/mid/value_heads"], dist, loc, fx[f"{case}/mid/attention_weights"])
    assert_close(f"{case} depth_score", score, fx[f"{case}/mid/depth_score"], rtol=1e-5, atol=1e-6)
    assert_close(f"{case} output", out, fx[f"{case}/out/output"], rtol=1e-4, atol=1e-5)
    assert np.asarray(fx[f"{case}/mid/spatial_shapes_3D"])[:, 2].tolist() == [dist.shape[-1]] * len(shapes)


def test_bad_inputs(small_case):
    value, dist, shapes, loc, attn = small_case
    with pytest.raises(ValueError, match="value must be"):
        dfa3d_attention(value[0, 0], dist, shapes, loc, attn)
    with pytest.raises(ValueError, match="spatial_shapes"):
        dfa3d_attention(value, dist, ((3, 4),), loc, attn)
    with pytest.raises(ValueError, match="depth_dist"):
        dfa3d_attention(value, dist[:, :-1], shapes, loc, attn)
    with pytest.raises(ValueError, match="sampling_locations"):
        dfa3d_attention(value, dist, shapes, loc[..., :2], attn)
    with pytest.raises(ValueError, match="attention_weights"):
        dfa3d_attention(value, dist, shapes, loc, attn[..., :1])
    with pytest.raises(ValueError, match="block_queries"):
        dfa3d_attention(value, dist, shapes, loc, attn, block_queries=0)
    with pytest.raises(ValueError, match="impl"):
        dfa3d_attention(value, dist, shapes, loc, attn, impl="cuda")
    with pytest.raises(ValueError, match="spatial_shapes"):
        dfa3d_depth_score(dist, [(0, 4)], loc)
