"""LSSViewTransformer and VoxelProposalLayer: key accounting of their frozen state (frustum/dx/bx/nx, image_grid:
in the torch state_dict, not parameters), and module-level parity with ``lss_view_transformer.npz`` (values and
input gradients) and ``voxel_proposal.npz`` (exact occupancy)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close, fixtures_dir, load_fixture, to_channels_last
from flax import nnx

from voxdet_jax.nn.layers import Frozen, count_params
from voxdet_jax.nn.lss import LSSViewTransformer, VoxelProposalLayer
from voxdet_jax.porting.torch_state import (
    check_torch_state_dict,
    export_torch_state_dict,
    load_torch_state_dict,
    state_dict_from_fixture,
    torch_key_table,
)

CAM_KEYS = ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")
RELEASED_GRID = {
    "xbound": [0, 51.2, 0.4],
    "ybound": [-25.6, 25.6, 0.4],
    "zbound": [-2, 4.4, 0.4],
    "dbound": [2, 58, 0.5],
}


def _camera_fixture(name):
    """conftest's ``load_fixture`` for ``../shared/fixtures/torch_official_camera`` (skip, or fail under CI)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("VOXDET_FIXTURES", str(fixtures_dir().parent / "torch_official_camera"))
        return load_fixture(name)


def _cams(fx):
    return tuple(jnp.asarray(fx[f"in/cam/{k}"]) for k in CAM_KEYS)


def _accounts_for_every_key(module, fx):
    """Every ``sd/`` key maps onto exactly one Frozen variable, none is left over, and the export round-trips."""
    sd = state_dict_from_fixture(fx)
    table = torch_key_table(module)
    assert set(table) == set(sd)
    assert len({id(leaf.variable) for leaf in table.values()}) == len(table)
    assert all(isinstance(leaf.variable, Frozen) for leaf in table.values())
    load_torch_state_dict(module, sd)
    out = export_torch_state_dict(module)
    assert all(np.array_equal(out[k], v) and out[k].dtype == v.dtype for k, v in sd.items())
    assert count_params(module) == 0
    assert not jax.tree.leaves(nnx.state(module, nnx.Param))


@pytest.fixture(scope="module")
def lssfx():
    return _camera_fixture("lss_view_transformer")


@pytest.fixture(scope="module")
def vpfx():
    return _camera_fixture("voxel_proposal")


def test_lss_view_transformer_keys_and_parity(lssfx):
    m = lssfx["meta"]
    module = LSSViewTransformer(m["grid_config"], m["input_size"], m["downsample"])
    # the constructor's frozen values already equal the official ones bit for bit
    for k, v in state_dict_from_fixture(lssfx).items():
        assert np.array_equal(np.asarray(getattr(module, k)[...]), v), k
    _accounts_for_every_key(module, lssfx)
    assert module.grid == (16, 16, 4) and module.D == m["D"]

    feat = jnp.asarray(np.moveaxis(lssfx["in/feat"], 2, -1))  # (B, N, C, H, W) -> (B, N, H, W, C)
    depth = jnp.asarray(to_channels_last(lssfx["in/depth"]))  # torch (B * N, D, H, W) -> (B * N, H, W, D)
    w = to_channels_last(lssfx["in/loss_w"])
    cams = _cams(lssfx)

    @nnx.jit
    def run(mod, f, d, c):
        def loss(f, d):
            out = mod(f, d, c)
            return jnp.sum(out * w), out

        return jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(f, d)

    (_, out), (g_feat, g_depth) = run(module, feat, depth, cams)
    geom = nnx.jit(lambda mod, c: mod.get_geometry(c))(module, cams)
    assert_close("bev_feat", out, to_channels_last(lssfx["out/bev_feat"]), 1e-4, 1e-5)
    assert_close("grad/feat", g_feat, np.moveaxis(lssfx["grad/feat"], 2, -1), 1e-4, 1e-5)
    assert_close("grad/depth", g_depth, to_channels_last(lssfx["grad/depth"]), 1e-4, 1e-5)
    np.testing.assert_array_equal(np.asarray(geom), lssfx["mid/geom"])

    with pytest.raises(ValueError, match="^feat must be"):
        module(feat[:, :, :-1], depth, cams)
    with pytest.raises(ValueError, match="^depth must be"):
        module(feat, depth[..., :-1], cams)
    with pytest.raises(ValueError, match="^feat must be"):
        module(feat[:1], depth, cams)
    with pytest.raises(ValueError, match="^intrins must be"):
        module(feat, depth, cams[:2] + (cams[2][:, :, :3, :3],) + cams[3:])
    with pytest.raises(ValueError, match="^cam_params must be"):
        module(feat, depth, cams[:5])


def test_lss_view_transformer_released_frozen_state_is_not_counted():
    """At the released size the frozen state is 112*48*160*3 + 9 = 2,580,489 numbers (spec §4.8), no parameter."""
    abstract = nnx.eval_shape(lambda: LSSViewTransformer(RELEASED_GRID, (384, 1280), 8))
    assert count_params(abstract) == 0
    frozen = jax.tree.leaves(nnx.state(abstract, Frozen))
    assert sum(int(np.prod(x.shape)) for x in frozen) == 2_580_489
    assert abstract.frustum.shape == (112, 48, 160, 3) and abstract.grid == (128, 128, 16)
    # the released keys and torch shapes (spec official_state_dict_keys.txt, camera section)
    released = {
        "img_view_transformer.": (abstract, {"dx": (3,), "bx": (3,), "nx": (3,), "frustum": (112, 48, 160, 3)}),
        "proposal_layer.": (
            nnx.eval_shape(lambda: VoxelProposalLayer(input_dimensions=(128, 128, 16), input_size=(384, 1280))),
            {"image_grid": (1, 2, 384, 1280)},
        ),
    }
    for prefix, (module, shapes) in released.items():
        sd = {prefix + k: np.zeros(v, np.float32) for k, v in shapes.items()}
        report, _ = check_torch_state_dict(module, sd, prefix)
        assert report.ok, report.message()


def test_voxel_proposal_layer_keys_and_parity(vpfx):
    m = vpfx["meta"]
    layer = VoxelProposalLayer(m["point_cloud_range"], m["input_dimensions"], m["input_size"])
    assert np.array_equal(export_torch_state_dict(layer)["image_grid"], vpfx["sd/image_grid"])
    _accounts_for_every_key(layer, vpfx)
    cams = _cams(vpfx)
    depth = to_channels_last(vpfx["in/stereo_depth"])  # (B, H, W, 1)
    run = nnx.jit(lambda mod, c, d: mod(c, d))
    occ = run(layer, cams, depth)
    np.testing.assert_array_equal(np.asarray(occ), to_channels_last(vpfx["out/proposal"]))
    fallback = run(layer, cams, jnp.full_like(depth, vpfx["fallback/in/stereo_depth_value"]))
    np.testing.assert_array_equal(np.asarray(fallback[:1]), to_channels_last(vpfx["fallback/out/proposal"]))
    assert float(fallback[1].sum()) == 0.0  # the official returns one entry here; the missing one is zeros

    with pytest.raises(ValueError, match="^stereo_depth must be"):
        layer(cams, depth[:, :-8])
    with pytest.raises(ValueError, match="^intrins must be"):
        layer(cams[:2] + (cams[2][..., :3, :3],) + cams[3:], depth)
