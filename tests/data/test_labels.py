"""Class tables: maps, the 359-entry LUT and its 255 rule, inverse map, colours, CE weights
(spec §1.6/§1.7/§3, official_voxdet.md §5)."""

from __future__ import annotations

import numpy as np
import pytest

from voxdet_jax.data import labels as L

# official_voxdet.md §5, printed with 6 decimals.
SK_WEIGHTS = [
    0.044617,
    0.060334,
    0.085200,
    0.085578,
    0.074740,
    0.073424,
    0.080129,
    0.079645,
    0.081769,
    0.055749,
    0.065273,
    0.056755,
    0.068328,
    0.056004,
    0.060348,
    0.052964,
    0.068781,
    0.057387,
    0.071649,
    0.078620,
]
K360_WEIGHTS = [
    0.046424,
    0.059467,
    0.086494,
    0.087145,
    0.071660,
    0.065727,
    0.085201,
    0.054128,
    0.060218,
    0.056725,
    0.060656,
    0.053997,
    0.063583,
    0.051268,
    0.056407,
    0.070122,
    0.077430,
    0.058026,
    0.069045,
]

# semantic-kitti.yaml learning_map, written out independently of the module's row table.
YAML_LEARNING_MAP = {
    0: 0,
    1: 0,
    10: 1,
    11: 2,
    13: 5,
    15: 3,
    16: 5,
    18: 4,
    20: 5,
    30: 6,
    31: 7,
    32: 8,
    40: 9,
    44: 10,
    48: 11,
    49: 12,
    50: 13,
    51: 14,
    52: 0,
    60: 9,
    70: 15,
    71: 16,
    72: 17,
    80: 18,
    81: 19,
    99: 0,
    252: 1,
    253: 7,
    254: 6,
    255: 8,
    256: 5,
    257: 5,
    258: 4,
    259: 5,
}


def reference_lut(learning_map):
    """The official construction, step by step: max key + 100, fill, 0 -> 255, entry 0 -> 0."""
    lut = np.zeros(max(learning_map) + 100, np.int32)
    lut[list(learning_map)] = list(learning_map.values())
    lut[lut == 0] = 255
    lut[0] = 0
    return lut


def test_semantic_kitti_names_and_sizes():
    sk = L.SEMANTIC_KITTI
    assert sk.num_classes == 20
    assert sk.class_names[0] == "empty" and sk.class_names[19] == "traffic-sign"
    assert sk.class_names[9] == "road" and sk.class_names[16] == "trunk"
    assert L.SEMANTIC_KITTI_CLASSES == sk.class_names
    assert sk.remap_lut.shape == (359,)
    assert sk.colors.shape == (20, 3) and sk.colors.dtype == np.uint8
    assert dict(sk.learning_map) == YAML_LEARNING_MAP


def test_lut_matches_official_construction():
    ref = reference_lut(YAML_LEARNING_MAP)
    np.testing.assert_array_equal(L.SEMANTIC_KITTI.remap_lut, ref.astype(np.uint8))
    # The 255 rule on specific ids.
    raw = np.array([0, 1, 52, 99, 10, 252, 60, 2, 100, 358], np.uint16)
    out = L.remap_raw_to_learning(raw)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, [0, 255, 255, 255, 1, 1, 9, 255, 255, 255])


def test_out_of_range_raw_ids():
    with pytest.raises(ValueError, match="359"):
        L.remap_raw_to_learning(np.array([10, 359], np.uint16))
    out = L.remap_raw_to_learning(np.array([10, 359, 65535], np.uint16), out_of_range="ignore")
    np.testing.assert_array_equal(out, [1, 255, 255])
    with pytest.raises(ValueError, match="integer"):
        L.remap_raw_to_learning(np.array([1.0]))


def test_inverse_map_round_trip_and_errors():
    for ls in (L.SEMANTIC_KITTI, L.KITTI360):
        ids = np.arange(ls.num_classes, dtype=np.uint8)
        raw = L.learning_to_raw(ids, ls)
        assert raw.dtype == np.uint16
        np.testing.assert_array_equal(L.remap_raw_to_learning(raw, ls), ids)
    np.testing.assert_array_equal(L.learning_to_raw(np.array([0, 1, 19])), [0, 10, 81])
    with pytest.raises(ValueError, match="255"):
        L.learning_to_raw(np.array([1, 255], np.uint8))
    with pytest.raises(ValueError, match="20"):
        L.learning_to_raw(np.array([20], np.uint8))
    np.testing.assert_array_equal(L.learning_to_raw(np.array([1, 255], np.uint8), ignore_to=0), [10, 0])


def test_class_weights_match_spec():
    w = L.class_weights(L.SEMANTIC_KITTI)
    assert w.dtype == np.float32 and w.shape == (20,)
    np.testing.assert_allclose(w, SK_WEIGHTS, atol=5e-7)
    w360 = L.class_weights("kitti360")
    assert w360.shape == (19,)
    np.testing.assert_allclose(w360, K360_WEIGHTS, atol=5e-7)
    # float64 then cast (not float32 arithmetic).
    f = L.SEMANTIC_KITTI.class_frequencies
    np.testing.assert_array_equal(w, (1.0 / np.log(f.astype(np.float64) + 0.001)).astype(np.float32))


def test_colors_are_rgb_of_official_bgr():
    sk = L.SEMANTIC_KITTI
    # car: raw 10 BGR (245,150,100) -> RGB (100,150,245); road: raw 40 BGR (255,0,255); vegetation (0,175,0).
    np.testing.assert_array_equal(sk.colors[1], [100, 150, 245])
    np.testing.assert_array_equal(sk.colors[9], [255, 0, 255])
    np.testing.assert_array_equal(sk.colors[15], [0, 175, 0])
    np.testing.assert_array_equal(sk.colors[19], [255, 0, 0])  # traffic-sign raw 81 BGR (0,0,255)
    np.testing.assert_array_equal(sk.colors[0], [0, 0, 0])
    rgb = L.colorize(np.array([[1, 255]], np.uint8))
    assert rgb.shape == (1, 2, 3)
    np.testing.assert_array_equal(rgb[0, 1], [255, 255, 255])


def test_kitti360_maps():
    k = L.KITTI360
    assert k.num_classes == 19
    assert k.class_names[17] == "other-structure" and k.class_names[18] == "other-object"
    assert k.learning_map_inv[1:] == (10, 11, 15, 18, 20, 30, 40, 44, 48, 49, 50, 51, 70, 72, 80, 81, 52, 99)
    raw = np.array([0, 1, 31, 32, 71, 253, 255, 52, 99, 60, 252, 13, 72, 81], np.uint16)
    np.testing.assert_array_equal(
        L.remap_raw_to_learning(raw, "kitti360"), [0, 255, 255, 255, 255, 255, 255, 17, 18, 7, 1, 5, 14, 16]
    )
    ref_map = {r: lid for lid, _, raws, _ in L._KITTI360_ROWS for r in raws}
    np.testing.assert_array_equal(k.remap_lut, reference_lut(ref_map).astype(np.uint8))


def test_tables_are_read_only():
    with pytest.raises(ValueError):
        L.SEMANTIC_KITTI.remap_lut[3] = 1
    with pytest.raises(ValueError, match="unknown dataset"):
        L.get_labelset("nuscenes")


def test_thing_and_stuff_ids_partition_the_classes():
    from voxdet_jax.data.labels import KITTI360, SEMANTIC_KITTI

    names = SEMANTIC_KITTI.class_names
    assert [names[i] for i in SEMANTIC_KITTI.thing_ids()] == [
        "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist", "motorcyclist",
    ]  # fmt: skip
    assert [names[i] for i in SEMANTIC_KITTI.thing_ids(optional=True)][8:] == ["trunk", "pole", "traffic-sign"]
    for ls in (SEMANTIC_KITTI, KITTI360):
        for opt in (False, True):
            both = sorted(ls.thing_ids(opt) + ls.stuff_ids(opt))
            assert both == list(range(1, ls.num_classes))
    assert [KITTI360.class_names[i] for i in KITTI360.thing_ids(True)][-2:] == ["pole", "traffic-sign"]
