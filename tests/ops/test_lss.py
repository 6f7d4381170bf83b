"""LSS lifting and the stereo voxel proposal (:mod:`voxdet_jax.ops.lss`): the frustum, the geometry (vs the official
``mid/geom`` and a float64 NumPy recomputation), the released truncation rule of the splat (kept coordinates and
the meta counts of ``lss_view_transformer.npz``), the pooled volume and its gradients, and the voxel proposal's exact
occupancy and fallback (``voxel_proposal.npz``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close, fixtures_dir, load_fixture, to_channels_last

from voxdet_jax.ops import lss

CAM_KEYS = ("rots", "trans", "intrins", "post_rots", "post_trans", "bda")
PC_RANGE = (0.0, -25.6, -2.0, 51.2, 25.6, 4.4)


def _camera_fixture(name):
    """conftest's ``load_fixture`` for ``../shared/fixtures/torch_official_camera`` (skip, or fail under CI)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("VOXDET_FIXTURES", str(fixtures_dir().parent / "torch_official_camera"))
        return load_fixture(name)


def _cams(fx):
    return tuple(fx[f"in/cam/{k}"] for k in CAM_KEYS)


@pytest.fixture(scope="module")
def lssfx():
    return _camera_fixture("lss_view_transformer")


@pytest.fixture(scope="module")
def vpfx():
    return _camera_fixture("voxel_proposal")


@pytest.fixture(scope="module")
def geom(lssfx):
    return np.asarray(jax.jit(lss.frustum_geometry)(lssfx["sd/frustum"], *_cams(lssfx)))


def _numpy_geometry(frustum, rots, trans, intrins, post_rots, post_trans, bda):
    """The official get_geometry in float64 NumPy, one camera at a time."""
    B, N = trans.shape[:2]
    out = np.zeros((B, N) + frustum.shape, np.float64)
    f = frustum.astype(np.float64)
    for b in range(B):
        for n in range(N):
            p = (f - post_trans[b, n]) @ np.linalg.inv(post_rots[b, n].astype(np.float64)).T
            p = np.concatenate([p[..., :2] * p[..., 2:3], p[..., 2:3]], -1) - intrins[b, n, :3, 3]
            p = p @ (rots[b, n].astype(np.float64) @ np.linalg.inv(intrins[b, n, :3, :3].astype(np.float64))).T
            p = p + trans[b, n]
            out[b, n] = (np.concatenate([p, np.ones_like(p[..., :1])], -1) @ bda[b].astype(np.float64).T)[..., :3]
    return out


def test_frustum_and_image_grid_equal_torch_bit_for_bit(lssfx, vpfx):
    m = lssfx["meta"]
    fr = lss.create_frustum(m["input_size"], m["downsample"], m["grid_config"]["dbound"])
    assert fr.dtype == np.float32 and np.array_equal(fr, lssfx["sd/frustum"])
    grid = lss.create_image_grid(vpfx["meta"]["input_size"])
    assert np.array_equal(grid, to_channels_last(vpfx["sd/image_grid"])[0])
    # released size: 112 depths 2.0 .. 57.5, u = linspace(0, 1279, 160) (torch's float32 linspace), v in [0, 383]
    rel = lss.create_frustum((384, 1280), 8, (2.0, 58.0, 0.5))
    assert rel.shape == (112, 48, 160, 3)
    assert (
        rel[0, 0, 0, 2] == 2.0 and rel[-1, 0, 0, 2] == 57.5 and rel[0, 0, -1, 0] == 1279.0 and rel[0, -1, 0, 1] == 383.0
    )
    with pytest.raises(ValueError, match="dbound"):
        lss.create_frustum((88, 320), 8, (2.0, 1.0, 0.5))


def test_geometry_matches_official_and_numpy(lssfx, geom):
    # bit for bit: torch's rounding (no fused multiply-add), so the truncating splat can never move a border point
    np.testing.assert_array_equal(geom, lssfx["mid/geom"])
    ref = _numpy_geometry(lssfx["sd/frustum"], *_cams(lssfx))
    assert_close("geom vs float64", geom, ref, 0, 1e-4)


def test_splat_truncation_kept_coords(lssfx, geom):
    """The kept points, in bev_pool's order (b, d, h, w), with (x, y, z, b), exactly as torch; and the meta counts."""
    idx, kept = (
        np.asarray(a) for a in lss.splat_indices(jnp.asarray(geom), lssfx["sd/dx"], lssfx["sd/bx"], lssfx["sd/nx"])
    )
    coords = np.concatenate([idx[kept], np.nonzero(kept)[0][:, None]], axis=1)
    np.testing.assert_array_equal(coords, lssfx["mid/kept_coords"])
    meta = lssfx["meta"]
    assert kept.size == meta["n_frustum_points"] and kept.sum() == meta["n_kept"]
    t = (geom - (lssfx["sd/bx"] - lssfx["sd/dx"] / 2)) / lssfx["sd/dx"]
    floor_kept = np.all((t >= 0) & (t < lssfx["sd/nx"]), axis=-1)
    assert int(kept.sum() - floor_kept.sum()) == meta["n_kept_only_by_truncation"]


def test_splat_indices_edge_cases():
    dx, bx, nx = np.float32([1, 1, 1]), np.float32([0.5, 0.5, 0.5]), np.float32([4, 4, 2])
    pts = np.float32(
        [[-0.5, 0, 0], [-1.0, 0, 0], [3.999, 0, 0], [4.0, 0, 0], [0, 0, 1.5], [np.nan, 0, 0], [1e30, 0, 0]]
    )
    idx, kept = jax.jit(lss.splat_indices)(pts, dx, bx, nx)
    np.testing.assert_array_equal(np.asarray(kept), [True, False, True, False, True, False, False])
    np.testing.assert_array_equal(np.asarray(idx)[[0, 2, 4]], [[0, 0, 0], [3, 0, 0], [0, 0, 1]])


def test_splat_and_quantisation_divide_like_torch_at_cell_borders():
    """Points an ulp or two around every cell border: the cell is trunc of the correctly rounded float32 quotient
    (NumPy's, torch's), not of XLA:CPU's division, which is off by an ulp often enough to move such points."""
    dx, bx, nx = np.float32([0.4, 0.4, 0.4]), np.float32([0.2, -25.4, -1.8]), np.float32([128, 128, 16])
    lo = bx - dx / np.float32(2)
    k = np.arange(-3, 131, dtype=np.float32)[:, None]
    border = (lo + (k.astype(np.float64) * dx).astype(np.float32)).astype(np.float32)
    pts = np.concatenate([border] + [np.nextafter(border, np.float32(d * np.inf)) for d in (1, -1)])
    pts = np.concatenate([pts, np.nextafter(pts[-len(border) :], np.float32(-np.inf))])
    t = (pts - lo) / dx
    want_kept = np.all((np.trunc(t) >= 0) & (np.trunc(t) < nx), axis=-1)
    idx, kept = jax.jit(lss.splat_indices)(pts, dx, bx, nx)
    np.testing.assert_array_equal(np.asarray(kept), want_kept)
    np.testing.assert_array_equal(np.asarray(idx)[want_kept], np.trunc(t)[want_kept].astype(np.int32))
    # the proposal's quantisation: S * (p - lo) / (hi - lo), multiply first
    span = (np.float64(PC_RANGE[3:]) - np.float64(PC_RANGE[:3])).astype(np.float32)
    q = jax.jit(lss._quantize, static_argnums=(1, 2))(pts[None], PC_RANGE, (128, 128, 16))
    want = np.trunc((np.float32([128, 128, 16]) * (pts - np.float32(PC_RANGE[:3]))) / span).astype(np.int32)
    np.testing.assert_array_equal(np.asarray(q)[0], want)


def test_lift_splat_output_and_grads(lssfx, geom):
    feat = np.moveaxis(lssfx["in/feat"], 2, -1)  # (B, N, C, H, W) -> (B, N, H, W, C)
    depth = to_channels_last(lssfx["in/depth"])[:, None]  # torch (B*N, D, H, W) -> (B, N, H, W, D), N = 1
    w = to_channels_last(lssfx["in/loss_w"])
    sd = {k: lssfx[f"sd/{k}"] for k in ("dx", "bx", "nx")}
    grid = tuple(int(n) for n in sd["nx"])

    def loss(f, d):
        out = lss.lift_splat(d, f, jnp.asarray(geom), sd["dx"], sd["bx"], sd["nx"], grid)
        return jnp.sum(out * w), out

    @jax.jit
    def run(f, d):
        (_, out), grads = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(f, d)
        # the same sums by pooling the materialised outer product, and per sample under vmap
        idx, kept = lss.splat_indices(jnp.asarray(geom), sd["dx"], sd["bx"], sd["nx"])
        pooled = lss.bev_pool(lss.lift(d, f), idx, kept, grid)
        per_sample = jax.vmap(
            lambda d1, f1, g1: lss.lift_splat(d1[None], f1[None], g1[None], sd["dx"], sd["bx"], sd["nx"], grid)[0]
        )(d, f, jnp.asarray(geom))
        return out, grads, pooled, per_sample

    out, (g_feat, g_depth), pooled, per_sample = run(feat, depth)
    assert_close("bev_feat", out, to_channels_last(lssfx["out/bev_feat"]), 1e-4, 1e-5)
    assert_close("grad/feat", g_feat, np.moveaxis(lssfx["grad/feat"], 2, -1), 1e-4, 1e-5)
    assert_close("grad/depth", g_depth[:, 0], to_channels_last(lssfx["grad/depth"]), 1e-4, 1e-5)
    assert_close("bev_pool(lift)", pooled, out, 1e-5, 1e-6)
    assert_close("vmap", per_sample, out, 1e-5, 1e-6)


def test_bev_pool_matches_numpy_scatter():
    rng = np.random.default_rng(0)
    B, P, C, grid = 2, 50, 3, (3, 2, 4)
    vol = rng.normal(size=(B, P, C)).astype(np.float32)
    idx = rng.integers(0, 3, size=(B, P, 3)).astype(np.int32) % np.array(grid)
    kept = rng.random((B, P)) > 0.3
    ref = np.zeros((B,) + grid + (C,), np.float32)
    for b, p in zip(*np.nonzero(kept), strict=True):
        ref[(b, *idx[b, p])] += vol[b, p]
    assert_close("bev_pool", lss.bev_pool(jnp.asarray(vol), idx, kept, grid), ref, 1e-6, 1e-6)


def test_bad_camera_parameters_name_the_argument(lssfx):
    cams = dict(zip(CAM_KEYS, _cams(lssfx), strict=True))
    fr = lssfx["sd/frustum"]
    for name, bad in (
        ("intrins", cams["intrins"][:, :, :3, :3]),
        ("rots", cams["rots"][:, 0]),
        ("post_trans", cams["post_trans"][:1]),
        ("bda", cams["bda"][:, :3, :3]),
    ):
        with pytest.raises(ValueError, match=rf"^{name} must be"):
            lss.frustum_geometry(fr, **{**cams, name: bad})
    with pytest.raises(ValueError, match="context must be"):
        lss.lift(jnp.zeros((1, 1, 3, 4, 2)), jnp.zeros((1, 1, 3, 5, 8)))


# ---------------------------------------------------------------------------------------------------------------
# voxel proposal
# ---------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def proposal_fn(vpfx):
    m = vpfx["meta"]

    def fn(depth, grid, *cams, per_sample_fallback=False):
        points = lss.unproject_depth(depth, grid, *cams)
        occ = lss.voxel_proposal(
            depth,
            grid,
            *cams,
            pc_range=m["point_cloud_range"],
            spatial_shape=m["input_dimensions"],
            key=jax.random.key(3),
            per_sample_fallback=per_sample_fallback,
        )
        return points, occ

    return jax.jit(fn, static_argnames="per_sample_fallback")


def test_voxel_proposal_exact_occupancy(vpfx, proposal_fn):
    grid = lss.create_image_grid(vpfx["meta"]["input_size"])
    points, occ = proposal_fn(vpfx["in/stereo_depth"][:, 0], grid, *_cams(vpfx))
    np.testing.assert_array_equal(np.asarray(points)[:, vpfx["mid/points_subset_index"]], vpfx["mid/points_subset"])
    want = vpfx["out/proposal"][:, 0]
    np.testing.assert_array_equal(np.asarray(occ), want)
    assert list(np.asarray(occ).sum((1, 2, 3))) == vpfx["meta"]["occupied"]


def test_voxel_proposal_fallback(vpfx, proposal_fn):
    """No point in range: the official puts 10 random points (batch index 0) in voxel (0, 8, 1) at this grid and
    returns ONE batch entry; here sample 0 equals it and sample 1 is the zero padding (or, per sample, both get
    their own points)."""
    grid = lss.create_image_grid(vpfx["meta"]["input_size"])
    depth = np.full(vpfx["in/stereo_depth"][:, 0].shape, vpfx["fallback/in/stereo_depth_value"], np.float32)
    want = vpfx["fallback/out/proposal"][:, 0]
    assert want.shape[0] == 1 and want.sum() == vpfx["meta"]["fallback_occupied"]
    _, occ = proposal_fn(depth, grid, *_cams(vpfx))
    occ = np.asarray(occ)
    np.testing.assert_array_equal(occ[:1], want)
    assert occ[1].sum() == 0
    _, occ = proposal_fn(depth, grid, *_cams(vpfx), per_sample_fallback=True)
    np.testing.assert_array_equal(np.asarray(occ), np.concatenate([want, want]))


def test_voxel_proposal_quantisation_rule():
    """The strict shrunk range (1e-4 inside each face) and the float32 multiply-first quantisation, on points at the
    faces (10 copies each, so that the "< 10 points" fallback stays off)."""
    S = (128, 128, 16)
    inside = [[2e-4, 0.0, 0.0], [51.2 - 2e-4, 25.6 - 2e-4, 4.4 - 2e-4], [0.2, -25.6 + 2e-4, -2 + 2e-4]]
    outside = [[5e-5, 0.0, 0.0], [51.2, 0.0, 0.0], [1.0, 25.6, 0.0], [1.0, 0.0, -2.0]]
    pts = np.float32([inside * 10 + outside])
    occ = np.asarray(jax.jit(lss.proposal_occupancy, static_argnums=(1, 2))(pts, PC_RANGE, S))
    lo, span = np.float32(PC_RANGE[:3]), (np.float64(PC_RANGE[3:]) - np.float64(PC_RANGE[:3])).astype(np.float32)
    cells = {tuple(np.int32((np.float32(S) * (p - lo)) / span)) for p in np.float32(inside)}
    assert occ.sum() == len(cells) == 3 and all(occ[(0, *c)] == 1 for c in cells)
