"""VoxFormerHeadCrossAttention (the camera model's VoxFormer_head) against the official voxformer_head fixture:
strict key accounting (parameters + buffers), outputs and intermediates, gradients w.r.t. inputs and parameters,
the proposal.sum() < 2 fallback (p0/), and the batched formulation: a batch of 2 with different proposal counts
equals two batch-1 calls (the official head runs per sample).

The head under test has a static query capacity (max_queries = CAP): the fixture batch (528 proposals + the p0/
sample with all 1,024 voxels as queries) exceeds it and takes the all-voxel path (the code of max_queries=None),
a batch within it the capped path; both run through ONE jitted forward + gradient (one compile for the file)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from conftest import REPO_ROOT, assert_close, in_ci, load_fixture
from flax import nnx
from ops.test_voxformer import CAM_KEYS, CAMERA_FIXTURE

from voxdet_jax.nn.layers import Frozen, count_params
from voxdet_jax.nn.voxformer import VoxFormerHeadCrossAttention
from voxdet_jax.ops.lss import create_image_grid
from voxdet_jax.ops.voxformer import gather_query_slots, voxel_indices
from voxdet_jax.porting.convert import official_key_shapes
from voxdet_jax.porting.torch_state import (
    check_torch_state_dict,
    export_torch_state_dict,
    grads_from_fixture,
    grads_to_torch,
    load_torch_state_dict,
    state_dict_from_fixture,
    torch_key_table,
)

BUFFERS = ("image_grid", "vox_coords", "ref_3d")
CAP = 600  # query capacity of the head under test: the fixture's 528 proposals fit, the p0/ sample's 1,024 do not


def _build(fx, rngs_seed=0, max_queries=None):
    cfg = fx["meta"]["head_cfg"]
    enc = cfg["cross_transformer"]["encoder"]
    attn = enc["transformerlayers"]["attn_cfgs"][0]["deformable_attention"]
    return VoxFormerHeadCrossAttention(
        (cfg["volume_h"], cfg["volume_w"], cfg["volume_z"]),
        tuple(cfg["data_config"]["input_size"]),
        tuple(cfg["point_cloud_range"]),
        cfg["embed_dims"],
        num_layers=enc["num_layers"],
        num_points=attn["num_points"],
        num_levels=attn["num_levels"],
        num_cams=cfg["cross_transformer"]["num_cams"],
        max_queries=max_queries,
        rngs=nnx.Rngs(params=rngs_seed, dropout=rngs_seed + 1),
    )


def _inputs(fx, prefix=""):
    """Channel-last inputs of the fixture: context (B, N, H, W, C), depth (B, N, H, W, D), lss (B, X, Y, Z, C),
    proposal (B, X, Y, Z), cams."""
    context = jnp.asarray(np.transpose(fx["in/context"], (0, 1, 3, 4, 2)))
    depth = jnp.asarray(np.moveaxis(fx["in/depth"], 1, -1)[:, None])
    lss = jnp.asarray(np.moveaxis(fx["in/lss_volume"], 1, -1))
    proposal = jnp.asarray(fx["in/proposal"][:, 0])
    cams = tuple(jnp.asarray(fx[f"in/cam/{k}"]) for k in CAM_KEYS)
    return context, depth, lss, proposal, cams


@pytest.fixture(scope="module")
def fx():
    return load_fixture(CAMERA_FIXTURE)


def _concrete_rng(s: jax.ShapeDtypeStruct):
    return jax.random.key(0) if jax.dtypes.issubdtype(s.dtype, jax.dtypes.prng_key) else jnp.zeros(s.shape, s.dtype)


@pytest.fixture(scope="module")
def head(fx):
    """The fixture's head in eval mode, built abstractly and filled by a strict load (no initialiser runs: ~3x
    faster than building it); the only other state, the dropout RNG streams (unused in eval), made concrete."""
    model = nnx.eval_shape(lambda: _build(fx, max_queries=CAP))
    load_torch_state_dict(model, state_dict_from_fixture(fx))
    nnx.update(model, jax.tree.map(_concrete_rng, nnx.state(model, nnx.RngState)))
    model.eval()
    return model


@pytest.fixture(scope="module")
def run(head):
    """One jitted forward + gradient (w.r.t. parameters and the three feature inputs) of sum(vox_feats * w)."""
    graphdef, params, rest = nnx.split(head, nnx.Param, ...)

    @jax.jit
    def fn(params, rest, context, depth, lss, proposal, cams, loss_w):
        def loss(params, context, depth, lss):
            model = nnx.merge(graphdef, params, rest)
            f = model.features(context, depth, lss, proposal, cams, return_intermediate=True)
            return jnp.sum(f["vox_feats"] * loss_w), f

        (_, feats), grads = jax.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True)(params, context, depth, lss)
        return feats, grads

    def call(*args):
        return fn(params, rest, *args)

    call.jitted = fn
    return call


def _batch(*samples):
    """Concatenate per-sample (context, depth, lss, proposal, cams) tuples along the batch axis."""
    cat = [jnp.concatenate(parts) for parts in zip(*(s[:4] for s in samples))]
    return (*cat, tuple(jnp.concatenate(parts) for parts in zip(*(s[4] for s in samples))))


@pytest.fixture(scope="module")
def result(fx, run):
    """A batch of 2 in ONE call (one compile for the whole file): sample 0 = the fixture (528 proposal voxels),
    sample 1 = the p0/ case (the same inputs with an all-zero proposal -> every voxel a query), the loss on
    sample 0 only. Each sample is compared with its own per-sample torch run."""
    context, depth, lss, proposal, cams = _inputs(fx)
    loss_w = jnp.asarray(np.moveaxis(fx["in/loss_w"], 1, -1))
    batch = _batch((context, depth, lss, proposal, cams), (context, depth, lss, jnp.zeros_like(proposal), cams))
    return jax.tree.map(np.asarray, run(*batch, jnp.concatenate([loss_w, jnp.zeros_like(loss_w)])))


def test_key_accounting(fx, head):
    """Every sd/ key (71: 68 parameters + 3 buffers) maps onto exactly one variable; buffers are not parameters."""
    sd = state_dict_from_fixture(fx)
    report, _ = check_torch_state_dict(nnx.eval_shape(lambda: _build(fx, 1)), sd)
    assert report.ok, report.message()
    table = torch_key_table(head)
    assert sorted(table) == sorted(sd) and len(sd) == 71
    assert {k for k in table if isinstance(table[k].variable, Frozen)} == set(BUFFERS)
    assert count_params(head) == sum(v.size for k, v in sd.items() if k not in BUFFERS)
    out = export_torch_state_dict(head)
    for k, v in sd.items():
        np.testing.assert_array_equal(out[k], v, err_msg=k)
        assert out[k].dtype == v.dtype, k  # vox_coords int64 as in torch
    # the buffers a fresh module holds are the official ones (the fixture's are rounded to the bf16 grid like every
    # parameter; image_grid's pixel indices above 256 are not bf16-exact)
    cfg = fx["meta"]["head_cfg"]
    vox_coords, ref_3d = voxel_indices((cfg["volume_h"], cfg["volume_w"], cfg["volume_z"]))
    np.testing.assert_array_equal(vox_coords, sd["vox_coords"])
    np.testing.assert_array_equal(ref_3d, sd["ref_3d"])
    grid = np.moveaxis(create_image_grid(tuple(cfg["data_config"]["input_size"]))[None], -1, 1)
    np.testing.assert_array_equal(grid.astype(ml_dtypes.bfloat16).astype(np.float32), sd["image_grid"])
    # the parameters the fixture differentiates are exactly the module's parameters
    assert set(grads_from_fixture(fx)) == {k for k in table if k not in BUFFERS}


def test_released_size_keys_and_count():
    """The released head (abstract: nothing allocated) has the official key set and shapes of
    spec/official_state_dict_keys.txt and 448,064 trainable parameters (fixture README / spec section 4.8)."""
    keys_file = REPO_ROOT.parent / "shared" / "spec" / "official_state_dict_keys.txt"
    if not keys_file.exists():
        (pytest.fail if in_ci() else pytest.skip)(f"{keys_file} not found")
    model = nnx.eval_shape(lambda: VoxFormerHeadCrossAttention(rngs=nnx.Rngs(0)))
    assert count_params(model) == 448_064
    prefix = "model.VoxFormer_head."
    official = {k: v for k, v in official_key_shapes(keys_file, "VoxDet camera").items() if k.startswith(prefix)}
    table = torch_key_table(model, prefix)
    assert sorted(table) == sorted(official) and len(official) == 71
    for key, leaf in table.items():
        shape = leaf.to_torch(np.zeros(leaf.variable.get_value().shape, np.float32)).shape
        assert tuple(shape) == official[key][0], key
        assert (official[key][1] == "buffer") == isinstance(leaf.variable, Frozen), key


def test_outputs_and_intermediates(fx, result):
    feats, _ = result
    idx = fx["mid/unmasked_idx"]
    masked = np.setdiff1d(np.arange(16 * 16 * 4), idx)
    np.testing.assert_array_equal(np.flatnonzero(feats["is_query"][0]), idx)
    assert_close("mlp_lss", feats["queries"][0], fx["mid/mlp_lss:out"], 1e-5, 1e-5)
    assert_close("mlp_prior", feats["prior"][0, masked], fx["mid/mlp_prior:out"], 1e-5, 1e-5)
    np.testing.assert_array_equal(feats["visible"][0, 0, idx], fx["mid/bev_mask"][0, 0, :, 0])
    seed = feats["seed"]
    assert_close("layers.0", seed[0, 0, idx], fx["mid/cross_transformer.encoder.layers.0:out"][0], 1e-4, 1e-4)
    assert_close("encoder", seed[-1, 0, idx], fx["mid/cross_transformer.encoder:out"][0], 1e-4, 1e-4)
    want = np.moveaxis(fx["out/vox_feats"], 1, -1)[0]
    assert_close("vox_feats", feats["vox_feats"][0], want, 1e-4, 1e-4)


def test_gradients(fx, head, result):
    _, (g_params, g_context, g_depth, g_lss) = result
    assert_close("grad/context", g_context[:1], np.transpose(fx["grad/context"], (0, 1, 3, 4, 2)), 1e-4, 1e-4)
    assert_close("grad/depth", g_depth[:1], np.moveaxis(fx["grad/depth"], 1, -1)[:, None], 1e-4, 1e-4)
    assert_close("grad/lss_volume", g_lss[:1], np.moveaxis(fx["grad/lss_volume"], 1, -1), 1e-4, 1e-4)
    got = grads_to_torch(head, g_params)
    want = grads_from_fixture(fx)
    assert set(got) == set(want)
    for k, w in want.items():
        scale = float(np.max(np.abs(w))) or 1.0
        assert_close(k, got[k], w, 1e-4, 1e-4 * max(1.0, scale))
    # nothing flows between the samples of a batch: sample 0's loss has exactly zero gradient w.r.t. sample 1
    for name, g in (("context", g_context), ("depth", g_depth), ("lss_volume", g_lss)):
        assert not np.any(g[1]), name


def test_fallback_every_voxel_a_query(fx, result):
    """p0/: an all-zero proposal (sum < 2) makes every voxel a query; mlp_prior is not used."""
    feats, _ = result
    assert feats["is_query"][1].all()
    assert not feats["capped"]  # 1,024 queries > CAP: the whole batch took the all-voxel path
    assert_close("p0/vox_feats", feats["vox_feats"][1], np.moveaxis(fx["p0/out/vox_feats"], 1, -1)[0], 1e-4, 1e-4)


def test_varying_proposals_do_not_recompile(fx, head, run, result):
    """Other proposal counts per sample (here 1 -> fallback, and 2) reuse the compiled batch-of-2 program; the
    fallback is decided per sample."""
    context, depth, lss, proposal, cams = _inputs(fx)
    n_compiled = run.jitted._cache_size()
    one = np.zeros(proposal.shape, np.float32)
    one[0, 3, 4, 1] = 1.0
    two = one.copy()
    two[0, 0, 0, 0] = 1.0
    batch = _batch((context, depth, lss, jnp.asarray(one), cams), (context, depth, lss, jnp.asarray(two), cams))
    feats, _ = jax.tree.map(np.asarray, run(*batch, jnp.zeros((2, *lss.shape[1:]))))
    assert run.jitted._cache_size() == n_compiled
    assert feats["is_query"][0].all()  # 1 voxel < 2: every voxel a query, as p0/
    q = feats["is_query"][1]
    assert np.flatnonzero(q).tolist() == [0, 3 * 64 + 4 * 4 + 1]
    assert_close("fallback == p0", feats["vox_feats"][0], result[0]["vox_feats"][1], 1e-6, 1e-6)
    # the two query voxels carry the encoder output of the all-queries run (slots are independent), the rest prior
    flat = feats["vox_feats"][1].reshape(-1, lss.shape[-1])
    assert_close("queries", flat[q], result[0]["seed"][-1, 1][q], 1e-5, 1e-5)
    assert_close("prior", flat[~q], feats["prior"][1][~q], 0, 0)


def test_capped_equals_uncapped(fx, run, result):
    """A batch within the capacity (the fixture + a sample with 300 of its proposals) runs the encoder on CAP slots:
    sample 0's outputs and gradients equal the all-voxel run's (and torch's); sample 1 holds the per-slot encoder
    output at its query voxels and mlp_prior elsewhere; other counts reuse the compiled program."""
    context, depth, lss, proposal, cams = _inputs(fx)
    n_compiled = run.jitted._cache_size()
    idx = fx["mid/unmasked_idx"]
    fewer = np.zeros(proposal.size, np.float32)
    fewer[idx[:300]] = 1.0
    fewer = jnp.asarray(fewer.reshape(proposal.shape))
    loss_w = jnp.asarray(np.moveaxis(fx["in/loss_w"], 1, -1))
    batch = _batch((context, depth, lss, proposal, cams), (context, depth, lss, fewer, cams))
    feats, grads = jax.tree.map(np.asarray, run(*batch, jnp.concatenate([loss_w, jnp.zeros_like(loss_w)])))
    assert run.jitted._cache_size() == n_compiled
    assert feats["capped"]
    ref_feats, ref_grads = result
    assert_close("capped vox_feats", feats["vox_feats"][0], ref_feats["vox_feats"][0], 1e-5, 1e-5)
    for layer in range(feats["seed"].shape[0]):
        got, want = feats["seed"][layer, 0, idx], ref_feats["seed"][layer, 0, idx]
        assert_close(f"capped layers.{layer}", got, want, 1e-5, 1e-5)
    assert_close("capped vs torch", feats["vox_feats"][0], np.moveaxis(fx["out/vox_feats"], 1, -1)[0], 1e-4, 1e-4)
    g_params, *g_inputs = grads
    ref_params, *ref_inputs = ref_grads
    for name, got, want in zip(("context", "depth", "lss_volume"), g_inputs, ref_inputs):
        assert_close(f"capped grad/{name}", got[0], want[0], 1e-5, 1e-5)
        assert not np.any(got[1]), name
    for (path, got), (_, want) in zip(jax.tree.leaves_with_path(g_params), jax.tree.leaves_with_path(ref_params)):
        scale = max(1.0, float(np.max(np.abs(want))))
        assert_close(f"capped grad{jax.tree_util.keystr(path)}", got, want, 1e-5, 1e-5 * scale)
    q = feats["is_query"][1]
    assert int(q.sum()) == 300
    flat = feats["vox_feats"][1].reshape(-1, lss.shape[-1])
    assert_close("capped queries", flat[q], ref_feats["seed"][-1, 1][q], 1e-5, 1e-5)  # p0/: every slot a query
    assert_close("capped prior", flat[~q], feats["prior"][1][~q], 0, 0)
    assert not np.any(feats["seed"][:, 1][:, ~q])  # the capped path leaves 0 at non-query voxels


def test_gather_query_slots():
    is_query = jnp.asarray([[False, True, False, True, True], [True, False, False, False, False]])
    index, valid = (np.asarray(a) for a in jax.jit(gather_query_slots, static_argnums=1)(is_query, 3))
    np.testing.assert_array_equal(index, [[1, 3, 4], [0, 5, 5]])
    np.testing.assert_array_equal(valid, [[True, True, True], [True, False, False]])
    with pytest.raises(ValueError, match="is_query"):
        gather_query_slots(is_query.astype(jnp.float32), 3)
    with pytest.raises(ValueError, match="capacity"):
        gather_query_slots(is_query, 0)
    with pytest.raises(ValueError, match="max_queries"):
        VoxFormerHeadCrossAttention(max_queries=0, rngs=nnx.Rngs(0))


def test_bad_inputs(fx, head):
    context, depth, lss, proposal, cams = _inputs(fx)
    with pytest.raises(ValueError, match="lss_volume"):
        head(context, depth, lss[..., :8], proposal, cams)
    with pytest.raises(ValueError, match="proposal"):
        head(context, depth, lss, proposal[:, :8], cams)
    with pytest.raises(ValueError, match="context"):
        head(context[:, 0], depth, lss, proposal, cams)
    with pytest.raises(ValueError, match="depth"):
        head(context, depth[:, :, :5], lss, proposal, cams)
    with pytest.raises(ValueError, match="cam_params"):
        head(context, depth, lss, proposal, cams[:5])
    with pytest.raises(ValueError, match="intrins"):
        head(context, depth, lss, proposal, (*cams[:2], cams[2][..., :3], *cams[3:]))
