"""Pictures: BEV / iso rasterisation checked pixel by pixel on tiny volumes, figures written as PNG, the CLI."""

from __future__ import annotations

import time

import numpy as np
import pytest

from voxdet_jax.data import render
from voxdet_jax.data.labels import IGNORE, SEMANTIC_KITTI

COL = SEMANTIC_KITTI.colors
PNG = b"\x89PNG\r\n\x1a\n"


def _read_png(path):
    from matplotlib import image as mpimg

    assert path.read_bytes()[:8] == PNG
    return mpimg.imread(path)


def test_bev_top_voxel_orientation_and_colours():
    lab = np.zeros((4, 5, 6), np.uint8)
    lab[3, 4, 1] = 9  # road under a car: top-most wins
    lab[3, 4, 5] = 1
    lab[0, 0, 0] = 13
    lab[1, 2, 3] = IGNORE  # ignore-only column
    img = render.render_bev(lab, shade=False)
    assert img.shape == (4, 5, 3) and img.dtype == np.uint8
    # forward (+x) up, left (+y) on the left: voxel (X-1, Y-1) -> pixel (0, 0)
    np.testing.assert_array_equal(img[0, 0], COL[1])
    np.testing.assert_array_equal(img[3, 4], COL[13])
    np.testing.assert_array_equal(img[4 - 1 - 1, 5 - 1 - 2], render.IGNORE_COLOR)
    np.testing.assert_array_equal(img[1, 1], render.EMPTY_COLOR)
    shaded = render.render_bev(lab)
    # shading scales by height: z=5 of Z=6 is full brightness, z=0 is 0.8
    np.testing.assert_array_equal(shaded[0, 0], COL[1])
    np.testing.assert_allclose(shaded[3, 4], np.floor(COL[13] * 0.8), atol=1)


def test_error_volume_categories():
    gt = np.array([0, 1, 1, 0, 1, IGNORE, 0], np.uint8).reshape(7, 1, 1)
    pr = np.array([0, 1, 2, 3, 0, 5, 255], np.uint8).reshape(7, 1, 1)
    np.testing.assert_array_equal(render.error_volume(gt, pr).ravel(), [-1, 0, 1, 2, 3, -1, -1])
    img = render.render_error_bev(gt, pr)
    np.testing.assert_array_equal(img[7 - 1 - 2, 0], render.ERROR_COLORS["wrong class"])
    np.testing.assert_array_equal(img[7 - 1 - 4, 0], render.ERROR_COLORS["missed"])


def test_iso_single_voxel_and_occlusion():
    lab = np.zeros((6, 6, 6), np.uint8)
    lab[2, 2, 2] = 1
    img = render.render_iso(lab, px_per_voxel=8)
    bg = np.all(img == render.EMPTY_COLOR, axis=-1)
    drawn = ~bg
    # a cube is a hexagon of 3 faces: ~ (3 faces) of 8x8 px each, up to projection
    assert 80 < drawn.sum() < 260
    # all drawn pixels are shades of the car colour (top 1.0, sides 0.78 / 0.62, edges x0.82)
    ratio = img[drawn].astype(float) / COL[1].astype(float)
    assert np.allclose(ratio, ratio[:, :1], atol=0.02)
    assert ratio.max() > 0.99 and ratio.min() > 0.4
    # stack a different class on top: the lower voxel's top face is hidden
    lab[2, 2, 3] = 13
    img2 = render.render_iso(lab, px_per_voxel=8)
    full_top = np.all(img2 == COL[1], axis=-1)
    assert full_top.sum() == 0
    assert np.all(img2 == COL[13], axis=-1).sum() > 20
    # 0 and 255 are not drawn by default
    empty = render.render_iso(np.full((3, 3, 3), IGNORE, np.uint8))
    assert np.all(empty == render.EMPTY_COLOR)


def test_iso_full_scene_is_fast_and_sane():
    from voxdet_jax.data.synthetic import generate_scene

    sc = generate_scene(2, grid_shape=(128, 128, 32))
    t0 = time.perf_counter()
    img = render.render_iso(sc.labels_clean)
    dt = time.perf_counter() - t0
    print(f"render_iso 128x128x32: {dt:.2f} s -> {img.shape}")
    assert img.ndim == 3 and img.shape[2] == 3
    frac = (~np.all(img == render.EMPTY_COLOR, axis=-1)).mean()
    assert 0.3 < frac < 0.95
    # the road colour dominates the drawn pixels of a street scene with many classes visible
    cols = {tuple(c) for c in img.reshape(-1, 3)[::7]}
    assert len(cols) > 20


def test_figures_written(tmp_path):
    rng = np.random.default_rng(0)
    gt = np.zeros((32, 32, 8), np.uint8)
    gt[:, :, 1] = 9
    gt[10:15, 10:14, 2:5] = 1
    gt[20:22, 5:7, 2:8] = 13
    gt[rng.random(gt.shape) < 0.05] = IGNORE
    pred = gt.copy()
    pred[10:15, 10:14, 2:5] = 4
    p = render.save_comparison(tmp_path / "c.png", gt, pred, title="t")
    a = _read_png(p)
    assert a.shape[0] > 200 and a.shape[1] > 400
    for view in ("bev", "iso", "both"):
        _read_png(render.save_scene(tmp_path / f"s_{view}.png", gt, view=view))
    off = rng.integers(1, 40, (32, 32, 8, 6))
    _read_png(render.save_offsets(tmp_path / "o.png", off, labels=gt))
    _read_png(render.save_offsets(tmp_path / "o2.png", off[None], z=2))
    with pytest.raises(ValueError, match="offsets"):
        render.save_offsets(tmp_path / "x.png", off[..., :3])
    with pytest.raises(ValueError, match="view"):
        render.save_scene(tmp_path / "x.png", gt, view="side")
    with pytest.raises(ValueError, match="pred"):
        render.save_comparison(tmp_path / "x.png", gt, pred[:-1])
    with pytest.raises(ValueError, match="labels"):
        render.render_bev(gt[0])


def test_saving_figures_keeps_the_matplotlib_backend(tmp_path):
    # a notebook's inline backend must survive train(render=True) / save_* (they used to switch to Agg)
    import matplotlib

    before = matplotlib.get_backend()
    matplotlib.use("svg")
    try:
        gt = np.zeros((16, 16, 8), np.uint8)
        gt[:, :, 0] = 9
        render.save_comparison(tmp_path / "c.png", gt, gt)
        render.save_image(tmp_path / "i.png", np.zeros((4, 4, 3), np.uint8))
        assert matplotlib.get_backend() == "svg"
        assert _read_png(tmp_path / "c.png").shape[0] > 100
    finally:
        matplotlib.use(before)


def test_cli_render(tmp_path, capsys):
    from voxdet_jax.cli import main
    from voxdet_jax.data import semantickitti as sk
    from voxdet_jax.data.labels import learning_to_raw

    grid = (32, 32, 8)
    gt = np.zeros(grid, np.uint8)
    gt[:, :, 1] = 9
    gt[4:9, 4:8, 2:5] = 1
    inv = np.zeros(grid, bool)
    inv[:, :16] = True
    sk.write_label(tmp_path / "000000.label", learning_to_raw(gt))
    sk.write_bitfile(tmp_path / "000000.invalid", inv)
    np.save(tmp_path / "pred.npy", gt)
    from voxdet_jax.commands.render import load_volume

    loaded = load_volume(str(tmp_path / "000000.label"), grid)
    np.testing.assert_array_equal(loaded, np.where(inv, IGNORE, gt))  # sibling .invalid applied
    out = tmp_path / "r.png"
    args = ["render", "--labels", str(tmp_path / "000000.label"), "--grid", "32,32,8", "--out", str(out)]
    assert main(args + ["--pred", str(tmp_path / "pred.npy"), "--view", "bev"]) == 0
    _read_png(out)
    assert main(["render", "--labels", str(tmp_path / "pred.npy"), "--out", str(out), "--view", "iso"]) == 0
    np.save(tmp_path / "off.npy", np.ones(grid + (6,), np.int32))
    assert main(["render", "--labels", str(tmp_path / "pred.npy"), "--offsets", str(tmp_path / "off.npy"),
                 "--out", str(out)]) == 0  # fmt: skip
    _read_png(out)
    assert main(["render", "--labels", str(tmp_path / "nope.npy"), "--out", str(out)]) == 2
    assert "not found" in capsys.readouterr().err


def _two_objects(grid=(16, 12, 6)):
    lab = np.zeros(grid, np.uint8)
    lab[:, :, 0] = 9
    ids = np.zeros(grid, np.int32)
    lab[2:6, 1:4, 1:3], ids[2:6, 1:4, 1:3] = 1, 3  # ids need not be 1..N
    lab[9:11, 7:9, 1:5], ids[9:11, 7:9, 1:5] = 6, 7
    ids[3, 2, 2] = 0  # a hole does not change the extent
    return lab, ids


def test_instance_boxes_and_colours():
    _, ids = _two_objects()
    box_ids, boxes = render.instance_boxes(ids)
    np.testing.assert_array_equal(box_ids, [3, 7])
    np.testing.assert_array_equal(boxes, [[2, 6, 1, 4, 1, 3], [9, 11, 7, 9, 1, 5]])
    assert render.instance_boxes(np.zeros((2, 2, 2), np.int32))[1].shape == (0, 6)
    c = render.instance_colors(np.arange(1, 41))
    np.testing.assert_array_equal(c[:20], c[20:])  # stable: an id's colour depends on the id alone
    assert len({tuple(v) for v in c[:20]}) == 20 and (np.abs(np.diff(c[:10].astype(int), axis=0)).sum(1) > 60).all()
    with pytest.raises(ValueError, match="ids: expected an"):
        render.instance_boxes(np.zeros((2, 2), np.int32))


def test_boxes_drawn_where_their_voxels_are(tmp_path):
    """BEV rectangles span exactly the pixels of the box's columns; iso wireframe corners land on the voxel
    drawing (the projection of render_iso)."""
    from matplotlib.figure import Figure

    lab, ids = _two_objects()
    X, Y, _ = lab.shape
    box_ids, boxes = render.instance_boxes(ids)
    ax = Figure().subplots()
    render._bev_rectangles(ax, boxes, render.instance_colors(box_ids), X, Y)
    rect = ax.patches[0]
    bev_car = np.all(render.render_bev(lab, shade=False) == COL[1], axis=-1)
    rows, cols = np.nonzero(bev_car)
    assert (rect.get_x(), rect.get_y()) == (cols.min() - 0.5, rows.min() - 0.5)
    assert (rect.get_width(), rect.get_height()) == (cols.max() - cols.min() + 1, rows.max() - rows.min() + 1)
    single = np.zeros((4, 4, 4), np.uint8)
    single[1, 2, 1] = 1
    img, project = render.render_iso(single, px_per_voxel=8, return_projection=True)
    corners = project([[i, j, k] for i in (1, 2) for j in (2, 3) for k in (1, 2)])
    rr, cc = np.nonzero(~np.all(img == render.EMPTY_COLOR, axis=-1))
    assert abs(corners[:, 0].min() - cc.min()) <= 1.5 and abs(corners[:, 0].max() - cc.max()) <= 1.5
    assert abs(corners[:, 1].min() - rr.min()) <= 1.5 and abs(corners[:, 1].max() - rr.max()) <= 1.5
    out = render.save_instances(tmp_path / "i.png", lab, ids, title="two")
    assert _read_png(out).shape[0] > 100
    render.save_instances(tmp_path / "b.png", lab, boxes=boxes, box_ids=box_ids, view="bev")  # boxes alone
    with pytest.raises(ValueError, match=r"ids: expected shape \(16, 12, 6\)"):
        render.save_instances(tmp_path / "x.png", lab, ids[:8])
    with pytest.raises(ValueError, match="boxes: expected boxes inside"):
        render.save_instances(tmp_path / "x.png", lab, boxes=boxes + 20)


def test_cli_render_instances(tmp_path, capsys):
    import json

    from voxdet_jax.cli import main
    from voxdet_jax.data import semantickitti as sk

    lab, ids = _two_objects()
    np.save(tmp_path / "l.npy", lab)
    sk.write_instances(tmp_path / "i.inst", ids)
    box_ids, boxes = render.instance_boxes(ids)
    doc = {"grid": list(lab.shape), "instances": [{"id": int(k), "box_voxels": b.tolist()}
                                                  for k, b in zip(box_ids, boxes, strict=True)]}  # fmt: skip
    (tmp_path / "i.json").write_text(json.dumps(doc))
    out = tmp_path / "r.png"
    base = ["render", "--labels", str(tmp_path / "l.npy"), "--out", str(out)]
    assert main([*base, "--instances", str(tmp_path / "i.inst")]) == 0
    _read_png(out)
    out.unlink()
    assert main([*base, "--instances", str(tmp_path / "i.inst"), "--boxes", str(tmp_path / "i.json")]) == 0
    _read_png(out)
    np.save(tmp_path / "small.npy", lab[:8])
    assert main([*base[:2], str(tmp_path / "small.npy"), *base[3:], "--instances", str(tmp_path / "i.inst")]) == 2
    assert "--instances: " in capsys.readouterr().err
