"""VoxNT run lengths, offsets, scales and GT refinement vs. NumPy ports of the released loop and the official
fixture (``voxnt.npz``: integer outputs must match exactly)."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from voxdet_jax.ops import voxnt

# ---------------------------------------------------------------------------------------------------------------
# references (the sequential port lives in experiments/ so the benchmark shares it; the brute-force walker
# below checks it independently)

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "experiments"))
from _voxnt_reference import sequential_run_lengths  # noqa: E402  (the released loop, ported to NumPy)


def walk_run_lengths(labels: np.ndarray) -> np.ndarray:
    """Brute force, voxel by voxel: step in each direction while the label stays the same (tiny shapes only)."""
    labels = np.asarray(labels)
    out = np.zeros(labels.shape + (6,), np.int32)
    steps = [(1, +1), (1, -1), (2, +1), (2, -1), (3, +1), (3, -1)]
    for idx in itertools.product(*(range(s) for s in labels.shape)):
        for c, (axis, step) in enumerate(steps):
            pos, n = list(idx), 0
            while 0 <= pos[axis] < labels.shape[axis] and labels[tuple(pos)] == labels[idx]:
                n += 1
                pos[axis] += step
            out[idx + (c,)] = n
    return out


def blocky(shape, seed=0, classes=(0, 1, 9, 11, 255), boxes=12):
    """Random blocky volume: a background class plus random boxes (some of them 255)."""
    rng = np.random.default_rng(seed)
    lab = np.full(shape, classes[0], np.uint8)
    b, x, y, z = shape
    for i in range(b):
        for _ in range(boxes):
            x0, y0, z0 = rng.integers(0, x), rng.integers(0, y), rng.integers(0, z)
            dx, dy, dz = (int(rng.integers(1, max(2, s // 2 + 2))) for s in (x, y, z))
            lab[i, x0 : x0 + dx, y0 : y0 + dy, z0 : z0 + dz] = rng.choice(classes)
    return lab


# ---------------------------------------------------------------------------------------------------------------
# run lengths


def test_references_agree_on_tiny_volumes():
    for seed in range(3):
        lab = blocky((1, 5, 4, 3), seed)
        np.testing.assert_array_equal(sequential_run_lengths(lab), walk_run_lengths(lab))


def test_hand_example_1d():
    # along x: labels 3 3 3 255 255 0 -> x+ = 3 2 1 2 1 1, x- = 1 2 3 1 2 1; other axes have length 1 -> 1
    lab = np.array([3, 3, 3, 255, 255, 0], np.uint8).reshape(1, 6, 1, 1)
    rl = np.asarray(voxnt.run_lengths(lab))[0, :, 0, 0]
    np.testing.assert_array_equal(rl[:, 0], [3, 2, 1, 2, 1, 1])
    np.testing.assert_array_equal(rl[:, 1], [1, 2, 3, 1, 2, 1])
    np.testing.assert_array_equal(rl[:, 2:], np.ones((6, 4), np.int32))


@pytest.mark.parametrize(
    "shape,seed",
    [
        ((1, 16, 12, 8), 0),
        ((3, 9, 7, 5), 1),  # batch > 1, odd sizes
        ((2, 33, 5, 17), 2),  # non-cubic
        ((1, 130, 129, 6), 3),  # axes >= 128: int16 packing
    ],
)
def test_matches_sequential_reference(shape, seed):
    lab = blocky(shape, seed)
    got = voxnt.run_lengths(lab)
    assert got.dtype == jnp.int32 and got.shape == shape + (6,)
    np.testing.assert_array_equal(np.asarray(got), sequential_run_lengths(lab))


def test_long_single_runs_fill_the_axis():
    # one class everywhere: x+ = X - x, x- = x + 1 (tests counts up to the axis length, int16 packing at 200)
    shape = (1, 200, 3, 130)
    got = np.asarray(voxnt.run_lengths(np.full(shape, 7, np.uint8)))
    x = np.arange(200)[:, None, None]
    z = np.arange(130)[None, None, :]
    np.testing.assert_array_equal(got[0, ..., 0], np.broadcast_to(200 - x, shape[1:]))
    np.testing.assert_array_equal(got[0, ..., 1], np.broadcast_to(x + 1, shape[1:]))
    np.testing.assert_array_equal(got[0, ..., 2], np.broadcast_to(3 - np.arange(3)[None, :, None], shape[1:]))
    np.testing.assert_array_equal(got[0, ..., 4], np.broadcast_to(130 - z, shape[1:]))
    np.testing.assert_array_equal(got[0, ..., 5], np.broadcast_to(z + 1, shape[1:]))


@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (1, 1, 6, 1), (2, 7, 1, 3), (1, 4, 5, 1), (1, 1, 1, 9), (5, 2, 2, 2)])
def test_edge_shapes(shape):
    rng = np.random.default_rng(sum(shape))
    lab = rng.choice(np.array([0, 1, 255], np.uint8), size=shape)
    np.testing.assert_array_equal(np.asarray(voxnt.run_lengths(lab)), walk_run_lengths(lab))


@pytest.mark.parametrize("value", [0, 1, 255])
def test_single_class_and_all_ignore(value):
    lab = np.full((2, 6, 5, 4), value, np.uint8)
    np.testing.assert_array_equal(np.asarray(voxnt.run_lengths(lab)), sequential_run_lengths(lab))


def test_255_and_0_are_classes():
    lab = np.array([255, 255, 0, 0, 0, 255], np.uint8).reshape(1, 1, 1, 6)
    rl = np.asarray(voxnt.run_lengths(lab))[0, 0, 0]
    np.testing.assert_array_equal(rl[:, 4], [2, 1, 3, 2, 1, 1])
    np.testing.assert_array_equal(rl[:, 5], [1, 2, 1, 2, 3, 1])


@pytest.mark.parametrize("method", ["start_max", "count_monoid"])
@pytest.mark.parametrize("layout", ["transposed", "y_in_place", "native"])
def test_internal_variants_agree(method, layout):
    # the bench's alternative scans / layouts, in one program and as the eager two-program path (tiny shape:
    # they only need to be right)
    lab = blocky((2, 5, 4, 3), 5)
    ref = sequential_run_lengths(lab)
    one = voxnt._run_lengths_jit(jnp.asarray(lab), layout=layout, method=method)
    two = voxnt._run_lengths_two_programs(jnp.asarray(lab), layout=layout, method=method)
    np.testing.assert_array_equal(np.asarray(one), ref)
    np.testing.assert_array_equal(np.asarray(two), ref)
    assert two.dtype == jnp.int32


@pytest.mark.parametrize("shape", [(1, 256, 3, 2), (1, 257, 2, 3), (1, 2, 300, 2)])
def test_index_dtype_boundaries(shape):
    # runs of the full axis length: 256 voxels is the largest count whose "R - 1" fits uint8; 257 / 300 switch
    # the position dtype to int16
    lab = blocky(shape, 7)
    lab[0, :, 0, 0] = 4  # one run along the whole x axis
    ref = sequential_run_lengths(lab)
    for method in ("start_max", "count_monoid"):
        got = voxnt._run_lengths_jit(jnp.asarray(lab), method=method)
        np.testing.assert_array_equal(np.asarray(got), ref, err_msg=method)
    np.testing.assert_array_equal(np.asarray(voxnt.run_lengths(lab)), ref)  # the eager two-program path
    # (the unpacked pair-monoid variant is checked by the benchmark itself: it is slow to compile)


@pytest.mark.parametrize("dtype", [np.uint8, np.int32, np.int64, np.int16, np.uint16])
def test_dtypes_numpy_and_jax(dtype):
    lab = blocky((1, 10, 9, 6), 6)
    ref = sequential_run_lengths(lab)
    np.testing.assert_array_equal(np.asarray(voxnt.run_lengths(lab.astype(dtype))), ref)
    if np.dtype(dtype).itemsize <= 4:
        np.testing.assert_array_equal(np.asarray(voxnt.run_lengths(jnp.asarray(lab.astype(dtype)))), ref)


def test_jit_matches_eager_and_vmap():
    lab = blocky((3, 12, 10, 6), 7)
    ref = sequential_run_lengths(lab)
    eager = np.asarray(voxnt.run_lengths(lab))
    jitted = np.asarray(jax.jit(voxnt.run_lengths)(jnp.asarray(lab, jnp.int32)))
    np.testing.assert_array_equal(eager, ref)
    np.testing.assert_array_equal(jitted, ref)
    # vmap over an extra leading axis of (B, X, Y, Z) volumes
    stacked = np.stack([lab, blocky((3, 12, 10, 6), 8)])
    got = np.asarray(jax.vmap(voxnt.run_lengths)(jnp.asarray(stacked)))
    np.testing.assert_array_equal(got, np.stack([sequential_run_lengths(s) for s in stacked]))


def test_out_of_range_under_jit_is_not_wrapped():
    # under jit the value check is skipped; values are still compared exactly (300 != 44 even though 300 % 256 == 44)
    lab = np.array([300, 44, 44, -1], np.int32).reshape(1, 4, 1, 1)
    got = np.asarray(jax.jit(voxnt.run_lengths)(jnp.asarray(lab)))[0, :, 0, 0]
    np.testing.assert_array_equal(got[:, 0], [1, 2, 1, 1])


@pytest.mark.parametrize(
    "bad,match",
    [
        (np.zeros((4, 4, 4), np.uint8), "4-D"),
        (np.zeros((1, 2, 4, 4, 4), np.uint8), "4-D"),
        (np.zeros((1, 4, 4, 4), np.float32), "dtype float32"),
        (np.zeros((1, 4, 4, 4), bool), "dtype bool"),
        (np.full((1, 4, 4, 4), -1, np.int32), "min -1"),
        (np.full((1, 4, 4, 4), 256, np.int64), "max 256"),
        (np.zeros((1, 0, 4, 4), np.uint8), "non-empty"),
    ],
)
def test_errors(bad, match):
    with pytest.raises(ValueError, match=match):
        voxnt.run_lengths(bad)


def test_errors_on_concrete_jax_arrays():
    with pytest.raises(ValueError, match="max 300"):
        voxnt.run_lengths(jnp.full((1, 2, 2, 2), 300, jnp.int32))
    with pytest.raises(ValueError, match="dtype float32"):
        voxnt.run_lengths(jnp.zeros((1, 2, 2, 2), jnp.float32))


# ---------------------------------------------------------------------------------------------------------------
# official fixture


def test_official_fixture_run_lengths(official):
    fx = official("voxnt")
    for case in ("a", "b"):
        lab = fx[f"in/{case}_label"]
        want = fx[f"out/{case}_dist"].transpose(0, 2, 3, 4, 1)  # torch (B, 6, X, Y, Z) -> channel-last
        for dtype in (np.int32, np.uint8, np.int64):
            got = voxnt.run_lengths(lab.astype(dtype))
            np.testing.assert_array_equal(np.asarray(got), want)
        np.testing.assert_array_equal(sequential_run_lengths(lab), want)


def test_official_fixture_refined_labels(official):
    fx = official("voxnt")
    lab = fx["in/b_label"]
    want = fx["out/b_refined_label"]
    assert (lab != want).sum() > 0  # the fixture really exercises the filter
    got = voxnt.refine_labels_official(lab)
    assert got.dtype == lab.dtype
    np.testing.assert_array_equal(np.asarray(got), want)
    rl = voxnt.run_lengths(lab)
    np.testing.assert_array_equal(np.asarray(voxnt.refine_labels_official(lab, rl)), want)
    np.testing.assert_array_equal(np.asarray(voxnt.CAR_FILTER.apply(lab, rl)), want)
    # under jit too (the training step calls it traced)
    np.testing.assert_array_equal(np.asarray(jax.jit(voxnt.refine_labels_official)(lab)), want)


# ---------------------------------------------------------------------------------------------------------------
# derived fields


def test_official_offsets_normalisation():
    lab = blocky((2, 12, 10, 6), 9)
    rl = voxnt.run_lengths(lab)
    off = voxnt.official_offsets(rl)
    assert off.dtype == jnp.float32 and off.shape == rl.shape
    want = np.asarray(rl).astype(np.float32) / np.array([12, 12, 10, 10, 6, 6], np.float32)
    np.testing.assert_array_equal(np.asarray(off), want)
    off2 = voxnt.official_offsets(rl, grid_shape=(256, 256, 32))
    want2 = np.asarray(rl).astype(np.float32) / np.array([256, 256, 256, 256, 32, 32], np.float32)
    np.testing.assert_array_equal(np.asarray(off2), want2)


def test_official_offsets_match_torch_division(official):
    torch = pytest.importorskip("torch")
    fx = official("voxnt")
    dist = torch.from_numpy(fx["out/b_dist"])  # (B, 6, X, Y, Z) int32
    X, Y, Z = dist.shape[2:]
    want = torch.cat([dist[:, 0:2] / X, dist[:, 2:4] / Y, dist[:, 4:6] / Z], 1).numpy().transpose(0, 2, 3, 4, 1)
    got = voxnt.official_offsets(voxnt.run_lengths(fx["in/b_label"]))
    np.testing.assert_array_equal(np.asarray(got), want)


def test_boundary_distance_and_scales():
    lab = blocky((1, 9, 8, 7), 10)
    rl = voxnt.run_lengths(lab)
    ref = sequential_run_lengths(lab)
    d = np.asarray(voxnt.boundary_distance(rl))
    np.testing.assert_array_equal(d, ref - 1)
    assert d.min() == 0
    s = np.asarray(voxnt.instance_scales(rl))
    assert s.shape == (1, 9, 8, 7, 3)
    np.testing.assert_array_equal(s, ref[..., 0::2] + ref[..., 1::2])
    # scale = run length + 1: a run of length n along x gives n + 1 on each of its voxels
    one = np.array([5, 5, 5, 2], np.uint8).reshape(1, 4, 1, 1)
    np.testing.assert_array_equal(
        np.asarray(voxnt.instance_scales(voxnt.run_lengths(one)))[0, :, 0, 0, 0], [4, 4, 4, 2]
    )


def test_derived_field_errors():
    with pytest.raises(ValueError, match=r"\(B, X, Y, Z, 6\)"):
        voxnt.official_offsets(jnp.zeros((1, 6, 4, 4, 4), jnp.int32))
    with pytest.raises(ValueError, match="integer"):
        voxnt.instance_scales(jnp.zeros((1, 4, 4, 4, 6), jnp.float32))
    with pytest.raises(ValueError, match="grid_shape"):
        voxnt.official_offsets(jnp.ones((1, 4, 4, 4, 6), jnp.int32), grid_shape=(4, 4))


# ---------------------------------------------------------------------------------------------------------------
# GT refinement


def _np_masks(lab, k_min, k_max, classes):
    rl = sequential_run_lengths(lab)
    sc = rl[..., 0::2] + rl[..., 1::2]
    small = (sc < np.asarray(k_min)).all(-1) if k_min is not None else np.zeros(lab.shape, bool)
    large = (sc > np.asarray(k_max)).any(-1) if k_max is not None else np.zeros(lab.shape, bool)
    if classes is not None:
        sel = np.isin(lab, classes)
        small, large = small & sel, large & sel
    return small, large


@pytest.mark.parametrize(
    "k_min,k_max,classes",
    [(3, None, None), (None, 5, None), (3, 6, (1, 9)), ((2, 3, 4), (6, 5, 4), (1,)), (None, 12, (0, 1))],
)
def test_scale_outlier_masks(k_min, k_max, classes):
    lab = blocky((2, 14, 12, 8), 11, classes=(0, 1, 9, 255))
    rng = np.random.default_rng(12)  # sprinkle single voxels (scale 2 on every axis) for the small mask
    idx = tuple(rng.integers(0, s, 40) for s in lab.shape)
    lab[idx] = rng.choice(np.array([1, 9], np.uint8), 40)
    small, large = voxnt.scale_outlier_masks(lab, k_min=k_min, k_max=k_max, classes=classes)
    want_small, want_large = _np_masks(lab, k_min, k_max, classes)
    assert small.dtype == jnp.bool_ and small.shape == lab.shape
    np.testing.assert_array_equal(np.asarray(small), want_small)
    np.testing.assert_array_equal(np.asarray(large), want_large)
    assert want_small.any() or want_large.any()
    refined = np.asarray(voxnt.refine_labels(lab, small | large))
    np.testing.assert_array_equal(refined, np.where(want_small | want_large, 255, lab))
    filt = voxnt.ScaleFilter(classes=classes, k_min=k_min, k_max=k_max)
    np.testing.assert_array_equal(np.asarray(filt.apply(lab)), refined)


def test_large_is_strict_greater():
    # a car run of exactly 29 voxels along x has scale 30: NOT filtered; 30 voxels -> scale 31: filtered
    for n, flagged in ((29, False), (30, True)):
        lab = np.zeros((1, 40, 3, 3), np.uint8)
        lab[0, 2 : 2 + n, 1, 1] = 1
        refined = np.asarray(voxnt.refine_labels_official(lab))
        assert bool((refined[0, 2 : 2 + n, 1, 1] == 255).all()) is flagged
        assert (refined[lab != 1] == 0).all()


def test_refinement_errors():
    lab = np.zeros((1, 4, 4, 4), np.uint8)
    with pytest.raises(ValueError, match="k_min and/or k_max"):
        voxnt.scale_outlier_masks(lab)
    with pytest.raises(ValueError, match="k_max"):
        voxnt.scale_outlier_masks(lab, k_max=(1, 2))
    with pytest.raises(ValueError, match="run_lengths"):
        voxnt.scale_outlier_masks(lab, jnp.ones((1, 4, 4, 5, 6), jnp.int32), k_max=3)
    with pytest.raises(ValueError, match="mask"):
        voxnt.refine_labels(lab, np.zeros((1, 4, 4, 4), np.int32))
    with pytest.raises(ValueError, match="mask"):
        voxnt.refine_labels(lab, np.zeros((1, 4, 4), bool))


# ---------------------------------------------------------------------------------------------------------------
# instance-aware run lengths (issue 21)


def _pair_reference(labels, instances) -> np.ndarray:
    """The released loop on the (label, instance) pair: one int64 key per voxel, equal iff both are equal."""
    key = np.asarray(labels).astype(np.int64) * (1 << 32) + np.asarray(instances).astype(np.int64)
    return sequential_run_lengths(key)


def _blocky_instances(labels: np.ndarray, seed: int) -> np.ndarray:
    """Random instance ids on random boxes, kept only on voxels of class 1 or 9 (ids shared across classes too)."""
    rng = np.random.default_rng(seed)
    inst = np.zeros(labels.shape, np.int32)
    _, x, y, z = labels.shape
    for i in range(labels.shape[0]):
        for k in range(1, 8):
            x0, y0, z0 = rng.integers(0, x), rng.integers(0, y), rng.integers(0, z)
            inst[
                i, x0 : x0 + rng.integers(1, x + 1), y0 : y0 + rng.integers(1, y + 1), z0 : z0 + rng.integers(1, z + 1)
            ] = k
    return np.where(np.isin(labels, (1, 9)), inst, 0)


@pytest.mark.parametrize(("shape", "seed"), [((2, 9, 7, 5), 0), ((1, 12, 3, 8), 1), ((1, 1, 6, 1), 2)])
def test_instance_run_lengths_match_the_pair_reference(shape, seed):
    lab = blocky(shape, seed)
    inst = _blocky_instances(lab, seed)
    got = np.asarray(voxnt.instance_run_lengths(lab, inst))
    assert got.dtype == np.int32 and got.shape == shape + (6,)
    np.testing.assert_array_equal(got, _pair_reference(lab, inst))
    np.testing.assert_array_equal(np.asarray(jax.jit(voxnt.instance_run_lengths)(lab, inst)), got)


def test_instance_run_lengths_equal_run_lengths_without_instances():
    lab = blocky((2, 8, 6, 5), 3)
    want = np.asarray(voxnt.run_lengths(lab))
    np.testing.assert_array_equal(np.asarray(voxnt.instance_run_lengths(lab, np.zeros(lab.shape, np.int32))), want)
    # an id constant along every class run (here: a function of the class) changes nothing either
    np.testing.assert_array_equal(np.asarray(voxnt.instance_run_lengths(lab, lab.astype(np.int32) * 3 + 1)), want)


def test_touching_same_class_boxes_are_two_runs():
    # two cars side by side along x (voxels 2..5 and 6..9): one run of 8 for the released targets, two of 4 here
    lab = np.zeros((1, 12, 3, 3), np.uint8)
    lab[0, 2:10, 1, 1] = 1
    inst = np.zeros(lab.shape, np.int32)
    inst[0, 2:6, 1, 1], inst[0, 6:10, 1, 1] = 1, 2
    released = np.asarray(voxnt.run_lengths(lab))[0, 2:10, 1, 1]
    split = np.asarray(voxnt.instance_run_lengths(lab, inst))[0, 2:10, 1, 1]
    np.testing.assert_array_equal(released[:, 0], np.arange(8, 0, -1))  # x+
    np.testing.assert_array_equal(split[:, 0], [4, 3, 2, 1, 4, 3, 2, 1])
    np.testing.assert_array_equal(split[:, 1], [1, 2, 3, 4, 1, 2, 3, 4])  # x-
    np.testing.assert_array_equal(split[:, 2:], released[:, 2:])  # y and z unchanged


def test_instance_run_lengths_errors():
    lab = np.zeros((1, 4, 4, 4), np.uint8)
    with pytest.raises(ValueError, match="instances: expected the labels' shape"):
        voxnt.instance_run_lengths(lab, np.zeros((1, 4, 4, 3), np.int32))
    with pytest.raises(ValueError, match="instances: expected integer"):
        voxnt.instance_run_lengths(lab, np.zeros((1, 4, 4, 4), np.float32))
    with pytest.raises(ValueError, match="labels"):
        voxnt.instance_run_lengths(lab[0], np.zeros((4, 4, 4), np.int32))
