"""Pictures of semantic occupancy: bird's-eye view, isometric voxel view, GT / prediction / error panels,
offset-field slices. Headless (matplotlib Agg), official SemanticKITTI colours from :mod:`voxdet_jax.data.labels`.

Image orientation (both views): forward (+x) points up the image and left (+y) to the image's left, the way
the scene looks from the car. Labels are learning ids ``(X, Y, Z)``; 0 (empty) is not drawn and 255 (ignore)
is drawn only where asked.

The isometric view is a hand-written painter's / z-buffer projection of the visible voxel faces with NumPy
(each exposed face is splatted as a small grid of samples; the nearest sample wins per pixel via
``np.maximum.at`` on a depth key): it renders a full 256x256x32 scene in well under a second, where
matplotlib's ``Axes3D.voxels`` takes minutes at that size.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from voxdet_jax.data.labels import IGNORE, SEMANTIC_KITTI, LabelSet, get_labelset

EMPTY_COLOR = (255, 255, 255)
IGNORE_COLOR = (205, 205, 205)
ERROR_COLORS = {
    "correct": (170, 170, 170),
    "wrong class": (220, 30, 30),
    "false positive": (250, 170, 20),
    "missed": (40, 90, 230),
}


def _check_labels(labels, name="labels") -> np.ndarray:
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise ValueError(f"{name}: expected shape (X, Y, Z), got {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"{name}: expected an integer array of learning ids, got dtype {labels.dtype}")
    if labels.size == 0:
        raise ValueError(f"{name}: empty volume of shape {labels.shape}")
    lo, hi = int(labels.min()), int(labels.max())
    if lo < 0 or hi > 255:  # never clipped into range: such values are not labels
        raise ValueError(f"{name}: expected learning ids (255 = ignore), got values in [{lo}, {hi}]")
    return labels


def _palette(labelset: LabelSet, ignore_color=IGNORE_COLOR) -> np.ndarray:
    pal = np.tile(np.asarray(ignore_color, np.uint8), (256, 1))
    pal[: labelset.num_classes] = labelset.colors
    return pal


def _top_index(mask: np.ndarray) -> np.ndarray:
    """Index of the top-most True along z per column, -1 where none. ``mask (X, Y, Z)`` -> ``(X, Y)`` int."""
    Z = mask.shape[2]
    rev = mask[:, :, ::-1]
    idx = Z - 1 - np.argmax(rev, axis=2)
    return np.where(mask.any(axis=2), idx, -1)


def _orient(img: np.ndarray) -> np.ndarray:
    """(X, Y, ...) array -> image rows = x descending (forward up), columns = y descending (left on the left)."""
    return np.ascontiguousarray(img[::-1, ::-1])


def render_bev(
    labels,
    *,
    labelset: LabelSet | str = SEMANTIC_KITTI,
    shade: bool = True,
    show_ignore: bool = True,
    empty_color=EMPTY_COLOR,
    ignore_color=IGNORE_COLOR,
) -> np.ndarray:
    """Bird's-eye view: the class of the top-most non-empty, non-ignore voxel of each column.

    Args:
      labels: ``(X, Y, Z)`` integer learning ids (255 = ignore).
      labelset: class table for the colours.
      shade: darken lower voxels (brightness 0.8..1 over z) so heights read.
      show_ignore: columns with only empty/255 voxels and at least one 255 get ``ignore_color``.

    Returns:
      ``(X, Y, 3) uint8`` image, forward up, left on the left (``img[r, c]`` = column ``(X-1-r, Y-1-c)``).
    """
    labels = _check_labels(labels)
    ls = get_labelset(labelset)
    X, Y, Z = labels.shape
    occ = (labels != 0) & (labels != IGNORE)
    top = _top_index(occ)
    cls = np.take_along_axis(labels, np.clip(top, 0, None)[..., None], axis=2)[..., 0]
    img = _palette(ls)[np.clip(cls, 0, 255).astype(np.intp)].astype(np.float32)
    if shade:
        img *= (0.8 + 0.2 * (np.clip(top, 0, None) / max(1, Z - 1)))[..., None]
    out = np.empty((X, Y, 3), np.uint8)
    out[:] = np.asarray(empty_color, np.uint8)
    has = top >= 0
    out[has] = np.clip(img[has], 0, 255).astype(np.uint8)
    if show_ignore:
        ign = ~has & (labels == IGNORE).any(axis=2)
        out[ign] = np.asarray(ignore_color, np.uint8)
    return _orient(out)


def error_volume(gt, pred) -> np.ndarray:
    """Per-voxel error category, ``(X, Y, Z) int8``: -1 not evaluated (gt 255) or both empty, 0 correct occupied,
    1 wrong class, 2 false positive (gt empty, pred occupied), 3 missed (gt occupied, pred empty)."""
    gt = _check_labels(gt, "gt")
    pred = _check_labels(pred, "pred")
    if gt.shape != pred.shape:
        raise ValueError(f"pred: expected shape {gt.shape} (like gt), got {pred.shape}")
    valid = gt != IGNORE
    go = valid & (gt != 0)
    po = valid & (pred != 0) & (pred != IGNORE)
    err = np.full(gt.shape, -1, np.int8)
    err[go & po & (gt == pred)] = 0
    err[go & po & (gt != pred)] = 1
    err[~go & po] = 2
    err[go & ~po] = 3
    return err


def render_error_bev(gt, pred) -> np.ndarray:
    """BEV of :func:`error_volume`: the top-most voxel that is occupied in gt or pred, coloured by its error
    category (:data:`ERROR_COLORS`; white = nothing). Returns ``(X, Y, 3) uint8``, oriented like
    :func:`render_bev`."""
    err = error_volume(gt, pred)
    top = _top_index(err >= 0)
    cat = np.take_along_axis(err, np.clip(top, 0, None)[..., None], axis=2)[..., 0]
    pal = np.array([ERROR_COLORS[k] for k in ERROR_COLORS], np.uint8)
    out = np.empty(err.shape[:2] + (3,), np.uint8)
    out[:] = np.asarray(EMPTY_COLOR, np.uint8)
    has = top >= 0
    out[has] = pal[cat[has]]
    return _orient(out)


def _view_basis(azimuth_deg: float, elevation_deg: float):
    """Orthographic camera: ``c`` points from the scene to the camera; ``right``, ``up`` span the screen."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    c = np.array([-math.cos(e) * math.cos(a), -math.cos(e) * math.sin(a), math.sin(e)])
    f = -c
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    return c, right, up


def render_iso(
    labels,
    *,
    labelset: LabelSet | str = SEMANTIC_KITTI,
    azimuth_deg: float = 30.0,
    elevation_deg: float = 38.0,
    px_per_voxel: float = 3.0,
    z_scale: float = 1.0,
    show_ignore: bool = False,
    background=EMPTY_COLOR,
    return_projection: bool = False,
):
    """Isometric-style 3-D view of the occupied voxels (visible faces shaded, top brightest).

    Args:
      labels: ``(X, Y, Z)`` integer learning ids (0 empty and 255 ignore are not drawn unless ``show_ignore``).
      labelset: class table for the colours.
      azimuth_deg: camera azimuth; 0 looks along +x from behind the sensor, positive moves the camera to the
        right (-y side). elevation_deg: camera elevation above the horizon.
      px_per_voxel: pixels per voxel edge (3 gives ~1100 px wide for the full grid).
      z_scale: vertical exaggeration.
      show_ignore: also draw 255 voxels (light grey).
      return_projection: also return ``project(points (N, 3)) -> (N, 2)``: the image ``(column, row)`` of points
        in voxel index coordinates (voxel ``(i, j, k)`` spans ``[i, i + 1) x ...``), pixel centres at integers
        as ``imshow`` draws them (how :func:`save_instances` draws wireframe boxes); ``None`` for an empty scene.

    Returns:
      ``(H, W, 3) uint8`` image (with ``return_projection``: ``(image, project)``).
    """
    labels = _check_labels(labels)
    ls = get_labelset(labelset)
    occ = labels != 0
    if not show_ignore:
        occ &= labels != IGNORE
    c, right, up = _view_basis(azimuth_deg, elevation_deg)
    pal = _palette(ls).astype(np.float32)
    if not occ.any():
        blank = np.full((64, 64, 3), background, np.uint8)
        return (blank, None) if return_projection else blank
    # exposed faces towards the camera: (axis, sign, shade)
    faces = []
    shades = {2: 1.0, 0: 0.78, 1: 0.62}
    for axis in range(3):
        for sgn in (1, -1):
            nvec = np.zeros(3)
            nvec[axis] = sgn
            if float(nvec @ c) <= 0:
                continue
            nb = np.zeros_like(occ)
            sl_dst = [slice(None)] * 3
            sl_src = [slice(None)] * 3
            if sgn > 0:
                sl_dst[axis], sl_src[axis] = slice(0, -1), slice(1, None)
            else:
                sl_dst[axis], sl_src[axis] = slice(1, None), slice(0, -1)
            nb[tuple(sl_dst)] = occ[tuple(sl_src)]
            exposed = occ & ~nb
            faces.append((axis, sgn, shades[axis], np.nonzero(exposed)))
    m = max(2, int(math.ceil(px_per_voxel)) + 1)  # samples per face edge: spacing < 1 px, so no holes
    g = (np.arange(m) + 0.5) / m
    edge = np.arange(m) == 0  # one border row/column per face -> darker voxel edges
    all_sx, all_sy, all_depth, all_col = [], [], [], []
    scale = np.array([1.0, 1.0, z_scale])
    for axis, sgn, shade, (ii, jj, kk) in faces:
        base = np.stack([ii, jj, kk], 1).astype(np.float32)
        a1, a2 = [ax for ax in range(3) if ax != axis]
        off = np.zeros((m, m, 3), np.float32)
        off[..., axis] = 1.0 if sgn > 0 else 0.0
        off[..., a1] = g[:, None]
        off[..., a2] = g[None, :]
        off = off.reshape(-1, 3)
        emask = (edge[:, None] | edge[None, :]).reshape(-1)
        pts = (base[:, None, :] + off[None, :, :]) * scale  # (F, m*m, 3)
        sx = pts @ right.astype(np.float32)
        sy = pts @ up.astype(np.float32)
        dp = pts @ c.astype(np.float32)
        col = pal[labels[ii, jj, kk].astype(np.intp)] * shade  # (F, 3)
        colf = np.broadcast_to(col[:, None, :], pts.shape).copy()
        colf[:, emask] *= 0.82
        all_sx.append(sx.ravel())
        all_sy.append(sy.ravel())
        all_depth.append(dp.ravel())
        all_col.append(colf.reshape(-1, 3))
    sx = np.concatenate(all_sx) * px_per_voxel
    sy = np.concatenate(all_sy) * px_per_voxel
    depth = np.concatenate(all_depth)
    col = np.concatenate(all_col)
    sx_min, sy_max = float(sx.min()), float(sy.max())
    px = np.floor(sx - sx_min).astype(np.int64) + 2
    py = np.floor(sy_max - sy).astype(np.int64) + 2
    W, H = int(px.max()) + 3, int(py.max()) + 3
    lin = py * W + px
    q = np.round((depth - depth.min()) * 64).astype(np.int64)  # depth key, 1/64 voxel
    zbuf = np.full(H * W, -1, np.int64)
    np.maximum.at(zbuf, lin, q)
    win = q == zbuf[lin]
    img = np.empty((H * W, 3), np.uint8)
    img[:] = np.asarray(background, np.uint8)
    img[lin[win]] = np.clip(col[win], 0, 255).astype(np.uint8)
    img = img.reshape(H, W, 3)
    if not return_projection:
        return img

    def project(points) -> np.ndarray:
        q = np.asarray(points, np.float64).reshape(-1, 3) * scale
        return np.stack([q @ right * px_per_voxel - sx_min + 1.5, sy_max - q @ up * px_per_voxel + 1.5], axis=-1)

    return img, project


# ----------------------------------------------------------------------------------------------------------------
# Figures


def _legend_handles(labelset: LabelSet, present: np.ndarray):
    from matplotlib.patches import Patch

    return [
        Patch(facecolor=labelset.colors[c] / 255.0, edgecolor="k", linewidth=0.3, label=labelset.class_names[c])
        for c in range(1, labelset.num_classes)
        if present[c]
    ]


def _new_figure(nrows, ncols, size):
    # a bare Figure (no pyplot, no backend switch): saving works headless and leaves a notebook's inline
    # backend alone
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=100)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, path) -> Path:
    import io

    from voxdet_jax.io_utils import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())


def _present(vols, labelset) -> np.ndarray:
    present = np.zeros(labelset.num_classes, bool)
    for v in vols:
        u = np.unique(v)
        present[u[u < labelset.num_classes]] = True
    return present


def save_scene(
    path: str | os.PathLike,
    labels,
    *,
    title: str | None = None,
    view: str = "both",
    labelset: LabelSet | str = SEMANTIC_KITTI,
) -> Path:
    """PNG of one labelled scene: BEV and/or isometric view side by side, with a class legend.

    ``labels``: ``(X, Y, Z)`` learning ids. ``view``: ``"bev"``, ``"iso"`` or ``"both"``. Returns the path."""
    labels = _check_labels(labels)
    ls = get_labelset(labelset)
    views = _views(view)
    panels = []
    if "bev" in views:
        panels.append(("bird's-eye view", render_bev(labels, labelset=ls)))
    if "iso" in views:
        panels.append(("3-D view", render_iso(labels, labelset=ls)))
    widths = [p[1].shape[1] / p[1].shape[0] for p in panels]
    fig, axes = _new_figure(1, len(panels), (4.8 * sum(widths) + 2.2, 5.2))
    fig.subplots_adjust(wspace=0.03)
    for ax, (name, img) in zip(axes[0], panels, strict=True):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(name, fontsize=10)
        ax.set_axis_off()
    return _finish(fig, path, _legend_handles(ls, _present([labels], ls)), 1.0, title)


def _finish(fig, path, handles, legend_x: float, title: str | None) -> Path:
    """The legend (right of the panels, from ``legend_x`` in figure coordinates), the title, the PNG."""
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(legend_x, 0.5), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def _views(view: str) -> tuple[str, ...]:
    if view not in ("bev", "iso", "both"):
        raise ValueError(f"view: expected 'bev', 'iso' or 'both', got {view!r}")
    return ("bev", "iso") if view == "both" else (view,)


def save_comparison(
    path: str | os.PathLike,
    gt,
    pred,
    *,
    title: str | None = None,
    view: str = "both",
    labelset: LabelSet | str = SEMANTIC_KITTI,
) -> Path:
    """PNG with ground truth, prediction and their error side by side (a BEV row and/or an iso row).

    Args:
      gt: ``(X, Y, Z)`` learning ids, 255 = not evaluated. pred: same shape (255 allowed, drawn as empty).
      title: figure title (e.g. the frame id and mIoU). view: ``"bev"``, ``"iso"`` or ``"both"``.

    The error panel colours the top-most voxel occupied in gt or pred: correct / wrong class / false positive /
    missed (see :data:`ERROR_COLORS`), only where gt is not 255. Returns the path.
    """
    gt = _check_labels(gt, "gt")
    pred = _check_labels(pred, "pred")
    if gt.shape != pred.shape:
        raise ValueError(f"pred: expected shape {gt.shape} (like gt), got {pred.shape}")
    ls = get_labelset(labelset)
    views = _views(view)
    err = error_volume(gt, pred)
    rows = []
    if "bev" in views:
        rows.append([("ground truth", render_bev(gt, labelset=ls)), ("prediction", render_bev(pred, labelset=ls)),
                     ("error", render_error_bev(gt, pred))])  # fmt: skip
    if "iso" in views:
        pal = np.array([ERROR_COLORS[k] for k in ERROR_COLORS], np.uint8)
        err_lab = np.where(err >= 0, err + 1, 0).astype(np.uint8)  # 1..4 -> error colours via a tiny labelset
        rows.append([("ground truth", render_iso(gt, labelset=ls)), ("prediction", render_iso(pred, labelset=ls)),
                     ("error", _iso_with_palette(err_lab, pal))])  # fmt: skip
    aspect = max(row[0][1].shape[1] / row[0][1].shape[0] for row in rows)
    fig, axes = _new_figure(len(rows), 3, (3 * 3.4 * aspect + 0.5, 3.6 * len(rows)))
    fig.subplots_adjust(wspace=0.03, hspace=0.08, right=0.9)
    for r, row in enumerate(rows):
        for cidx, (name, img) in enumerate(row):
            ax = axes[r, cidx]
            ax.imshow(img, interpolation="nearest")
            if r == 0:
                ax.set_title(name, fontsize=10)
            ax.set_axis_off()
    from matplotlib.patches import Patch

    handles = _legend_handles(ls, _present([gt, pred], ls))
    handles += [Patch(facecolor=np.array(v) / 255.0, edgecolor="k", linewidth=0.3, label=f"error: {k}")
                for k, v in ERROR_COLORS.items()]  # fmt: skip
    return _finish(fig, path, handles, 0.9, title)


def _iso_with_palette(lab: np.ndarray, pal: np.ndarray) -> np.ndarray:
    """render_iso with an ad-hoc palette (ids 1..len(pal))."""
    names = ("none",) + tuple(f"c{i}" for i in range(len(pal)))
    colors = np.concatenate([np.zeros((1, 3), np.uint8), pal])
    fake = LabelSet(
        name="errors",
        class_names=names,
        learning_map={},
        learning_map_inv=tuple(range(len(names))),
        colors=colors,
        class_frequencies=np.ones(len(names)),
        remap_lut=np.zeros(1, np.uint8),
        inverse_lut=np.zeros(256, np.uint16),
    )
    return render_iso(lab, labelset=fake)


OFFSET_CHANNELS = ("x+", "x-", "y+", "y-", "z+", "z-")


def save_offsets(
    path: str | os.PathLike,
    offsets,
    *,
    z: int | None = None,
    labels=None,
    title: str | None = None,
    log: bool = True,
) -> Path:
    """PNG of a VoxNT offset / run-length field: one BEV panel per channel ``(x+, x-, y+, y-, z+, z-)`` with a
    colourbar.

    Args:
      offsets: ``(X, Y, Z, 6)`` or ``(1, X, Y, Z, 6)`` numeric (targets from ``ops.voxnt.run_lengths`` or
        regressed distances).
      z: the z slice to show; ``None`` shows, per column, the value at the top-most occupied voxel of
        ``labels`` (or the max over z when ``labels`` is None).
      labels: optional ``(X, Y, Z)`` learning ids; voxels that are empty/255 are masked out (grey).
      log: logarithmic colour scale (run lengths span 1..256).

    Panels are oriented like :func:`render_bev` (forward up, left on the left). Returns the path.
    """
    off = np.asarray(offsets)
    if off.ndim == 5 and off.shape[0] == 1:
        off = off[0]
    if off.ndim != 4 or off.shape[-1] != 6:
        raise ValueError(f"offsets: expected shape (X, Y, Z, 6) or (1, X, Y, Z, 6), got {np.shape(offsets)}")
    off = off.astype(np.float32)
    X, Y, Z, _ = off.shape
    mask2d = np.ones((X, Y), bool)
    if labels is not None:
        labels = _check_labels(labels)
        if labels.shape != off.shape[:3]:
            raise ValueError(f"labels: expected shape {off.shape[:3]} (like offsets), got {labels.shape}")
    if z is not None:
        if not 0 <= z < Z:
            raise ValueError(f"z: expected a slice index in 0..{Z - 1}, got {z}")
        sl = off[:, :, z, :]
        if labels is not None:
            mask2d = (labels[:, :, z] != 0) & (labels[:, :, z] != IGNORE)
        where = f"z = {z}"
    elif labels is not None:
        occ = (labels != 0) & (labels != IGNORE)
        top = _top_index(occ)
        sl = np.take_along_axis(off, np.clip(top, 0, None)[:, :, None, None], axis=2)[:, :, 0, :]
        mask2d = top >= 0
        where = "top-most occupied voxel"
    else:
        sl = off.max(axis=2)
        where = "max over z"
    from matplotlib.colors import LogNorm, Normalize

    fig, axes = _new_figure(2, 3, (3 * 3.6 * Y / X + 1.5, 7.4))
    vals = sl[mask2d]
    vmax = float(vals.max()) if vals.size else 1.0
    positive = vals[vals > 0]
    use_log = log and positive.size > 0
    if use_log:
        vmin = max(1e-3, float(positive.min()))
        norm = LogNorm(vmin=vmin, vmax=max(vmax, vmin * 1.01))
    else:
        lo = float(vals.min()) if vals.size else 0.0
        norm = Normalize(vmin=lo, vmax=max(vmax, lo + 1e-6))
    import matplotlib

    cmap = matplotlib.colormaps["viridis"].with_extremes(bad=(0.85, 0.85, 0.85))
    im = None
    for ch in range(6):
        ax = axes[ch // 3, ch % 3]
        data = np.where(mask2d, sl[..., ch], np.nan)
        if use_log:
            data = np.where(data > 0, data, np.nan)
        im = ax.imshow(_orient(data), cmap=cmap, norm=norm, interpolation="nearest")
        ax.set_title(OFFSET_CHANNELS[ch], fontsize=10)
        ax.set_axis_off()
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label="voxels" + (" (log)" if use_log else ""))
    fig.suptitle(title or f"offset field, {where}", fontsize=11)
    return _save(fig, path)


def save_image(path: str | os.PathLike, img: np.ndarray) -> Path:
    """Write an ``(H, W, 3) uint8`` image as PNG (atomic), without axes."""
    import io

    from matplotlib import image as mpimg

    from voxdet_jax.io_utils import atomic_write_bytes

    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"img: expected (H, W, 3) uint8, got {img.shape} {img.dtype}")
    buf = io.BytesIO()
    mpimg.imsave(buf, img, format="png")
    return atomic_write_bytes(path, buf.getvalue())


# ----------------------------------------------------------------------------------------------------------------
# Instances and boxes (issue 21)

OTHER_COLOR = (175, 175, 175)  # occupied voxels of no instance, in the instance panels


def instance_colors(ids) -> np.ndarray:
    """Stable, distinct colours of instance ids: ``(N,) int`` -> ``(N, 3) uint8``. Id ``k`` always gets the same
    colour, whatever else the frame holds: matplotlib's ``tab20``, its ten dark colours first, then the ten light
    ones (neighbouring ids differ in hue), cycled (ids 20 apart share one)."""
    import matplotlib

    tab = np.asarray(matplotlib.colormaps["tab20"].colors)
    pal = (np.concatenate([tab[0::2], tab[1::2]]) * 255).round().astype(np.uint8)
    return pal[(np.asarray(ids, np.int64) - 1) % len(pal)]


def instance_boxes(ids) -> tuple[np.ndarray, np.ndarray]:
    """The tight extent of every instance of an id volume: ``ids (X, Y, Z)`` integer, 0 = none -> ``(box ids
    (N,) int64, boxes (N, 6) float32)`` with boxes ``(x0, x1, y0, y1, z0, z1)`` half-open in voxel index
    coordinates (voxel ``i`` covers ``[i, i + 1)``), ascending ids (``scipy.ndimage.find_objects``)."""
    from scipy import ndimage

    ids = np.asarray(ids)
    if ids.ndim != 3 or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"ids: expected an (X, Y, Z) integer volume, got shape {ids.shape} dtype {ids.dtype}")
    if ids.size and ids.min() < 0:
        raise ValueError(f"ids: expected instance ids >= 0 (0 = none), got {int(ids.min())}")
    found = [(k + 1, sl) for k, sl in enumerate(ndimage.find_objects(ids.astype(np.int64))) if sl is not None]
    boxes = np.array([[v for a in sl for v in (a.start, a.stop)] for _, sl in found], np.float32).reshape(-1, 6)
    return np.array([k for k, _ in found], np.int64), boxes


def _instance_volume(labels: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, LabelSet]:
    """A label volume and a palette that colour voxels by instance: 1 = occupied without an instance (grey),
    ``2 + j`` = the ``j``-th colour of :func:`instance_colors` (the id's)."""
    pal = instance_colors(np.arange(1, 21))
    lab = np.where((labels != 0) & (labels != IGNORE), 1, 0).astype(np.uint8)
    lab = np.where(ids > 0, 2 + (ids.astype(np.int64) - 1) % len(pal), lab).astype(np.uint8)
    colors = np.concatenate([np.zeros((1, 3), np.uint8), np.asarray([OTHER_COLOR], np.uint8), pal])
    names = ("empty", "other") + tuple(f"i{j}" for j in range(len(pal)))
    fake = LabelSet(name="instances", class_names=names, learning_map={}, learning_map_inv=tuple(range(len(names))),
                    colors=colors, class_frequencies=np.ones(len(names)), remap_lut=np.zeros(1, np.uint8),
                    inverse_lut=np.zeros(256, np.uint16))  # fmt: skip
    return lab, fake


def _check_boxes(boxes, box_ids, grid) -> tuple[np.ndarray, np.ndarray]:
    boxes = np.asarray(boxes, np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 6 or not np.isfinite(boxes).all():
        raise ValueError(f"boxes: expected finite (N, 6) boxes (x0, x1, y0, y1, z0, z1), got shape {boxes.shape}")
    if (boxes[:, 1::2] < boxes[:, 0::2]).any():
        raise ValueError("boxes: expected x0 <= x1, y0 <= y1, z0 <= z1 (x0, x1, y0, y1, z0, z1)")
    hi = np.repeat(np.asarray(grid, np.float64), 2)
    if (boxes < 0).any() or (boxes > hi).any():
        raise ValueError(f"boxes: expected boxes inside the {tuple(grid)} grid (voxel coordinates), got some outside")
    box_ids = np.arange(1, len(boxes) + 1) if box_ids is None else np.asarray(box_ids, np.int64).reshape(-1)
    if box_ids.shape != (len(boxes),):
        raise ValueError(f"box_ids: expected {len(boxes)} ids (one per box), got {box_ids.shape[0]}")
    return boxes, box_ids


def _bev_rectangles(ax, boxes, colors, X: int, Y: int) -> None:
    """Boxes as rectangles over a :func:`render_bev` image (forward up: rows ``X - x1 .. X - x0``)."""
    from matplotlib.patches import Rectangle

    for (x0, x1, y0, y1, _, _), c in zip(boxes, colors, strict=True):
        ax.add_patch(Rectangle((Y - y1 - 0.5, X - x1 - 0.5), y1 - y0, x1 - x0, fill=False, linewidth=1.0,
                               edgecolor=np.asarray(c) / 255.0))  # fmt: skip
        ax.add_patch(Rectangle((Y - y1 - 0.5, X - x1 - 0.5), y1 - y0, x1 - x0, fill=False, linewidth=2.2,
                               edgecolor="k", alpha=0.35, zorder=1))  # fmt: skip


_BOX_EDGES = ((0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7))


def _iso_wireframes(ax, project, boxes, colors, shape) -> None:
    """The 12 edges of every box, projected like the :func:`render_iso` image (``project``) of ``shape``; the
    axes span the image and every box (a box may reach beyond the voxels drawn)."""
    from matplotlib.collections import LineCollection

    lo, hi = np.array([-0.5, -0.5]), np.array([shape[1] - 0.5, shape[0] - 0.5])
    if project is None or not len(boxes):
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(hi[1], lo[1])
        return
    corner = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # corner bits (x, y, z)
    segs, cols = [], []
    for b, c in zip(boxes, colors, strict=True):
        pts = project(np.where(corner == 1, b[1::2], b[0::2]))  # (8, 2): corner (i, j, k) -> image
        for a, e in _BOX_EDGES:
            segs.append(pts[[a, e]])
            cols.append(np.asarray(c) / 255.0)
    ax.add_collection(LineCollection(segs, colors=cols, linewidths=1.2))
    pts = np.concatenate(segs)
    lo, hi = np.minimum(lo, pts.min(0) - 1), np.maximum(hi, pts.max(0) + 1)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])


def save_instances(
    path: str | os.PathLike,
    labels,
    ids=None,
    boxes=None,
    *,
    box_ids=None,
    title: str | None = None,
    view: str = "both",
    labelset: LabelSet | str = SEMANTIC_KITTI,
) -> Path:
    """PNG of a frame's instances: the labels (class colours) with the boxes drawn over them, beside the voxels
    coloured by instance id, as a bird's-eye row (boxes as rectangles) and/or an isometric row (wireframe boxes).

    Args:
      labels: ``(X, Y, Z)`` learning ids (255 = ignore).
      ids: optional ``(X, Y, Z)`` integer instance ids (0 = none), e.g. a ``.inst`` file; without it the
        instance panels colour the voxels inside each box instead.
      boxes: optional ``(N, 6)`` boxes ``(x0, x1, y0, y1, z0, z1)`` half-open in voxel index coordinates of this
        grid (the ``box_voxels`` of ``voxdet-jax instances``' JSON); default: the tight extents of ``ids``
        (:func:`instance_boxes`). At least one of ``ids`` and ``boxes``.
      box_ids: ``(N,)`` the id of each box (its colour, :func:`instance_colors`); default ``1..N``.
      view: ``"bev"``, ``"iso"`` or ``"both"``.

    Orientation as :func:`render_bev` / :func:`render_iso`. Hand-drawn with matplotlib patches over the
    rendered images (no counterpart in the released code). Returns the path.
    """
    labels = _check_labels(labels)
    ls = get_labelset(labelset)
    views = _views(view)
    if ids is None and boxes is None:
        raise ValueError("ids, boxes: expected an instance volume, boxes or both, got neither")
    if ids is not None:
        ids = np.asarray(ids)
        if ids.shape != labels.shape:
            raise ValueError(f"ids: expected shape {labels.shape} (like labels), got {ids.shape}")
        if boxes is None:
            box_ids, boxes = instance_boxes(ids)
    boxes, box_ids = _check_boxes(boxes, box_ids, labels.shape)
    if ids is None:  # colour the voxels inside each box
        ids = np.zeros(labels.shape, np.int64)
        occ = (labels != 0) & (labels != IGNORE)
        for (x0, x1, y0, y1, z0, z1), k in zip(np.floor(boxes + 0.5).astype(np.int64), box_ids, strict=True):
            sub = ids[x0:x1, y0:y1, z0:z1]
            sub[occ[x0:x1, y0:y1, z0:z1]] = k
    colors = instance_colors(box_ids) if len(box_ids) else np.zeros((0, 3), np.uint8)
    inst_lab, inst_ls = _instance_volume(labels, ids)
    X, Y, _ = labels.shape
    rows = []
    if "bev" in views:
        rows.append(("bev", render_bev(labels, labelset=ls), render_bev(inst_lab, labelset=inst_ls), None))
    if "iso" in views:
        img, project = render_iso(labels, labelset=ls, return_projection=True)
        inst_img, inst_project = render_iso(inst_lab, labelset=inst_ls, return_projection=True)
        rows.append(("iso", img, inst_img, (project, inst_project)))
    aspect = max(r[1].shape[1] / r[1].shape[0] for r in rows)
    fig, axes = _new_figure(len(rows), 2, (2 * 4.2 * aspect + 1.2, 4.4 * len(rows)))
    fig.subplots_adjust(wspace=0.03, hspace=0.08, right=0.86)
    for r, (kind, img, inst_img, proj) in enumerate(rows):
        for cidx, (name, im) in enumerate(((f"labels, {len(boxes)} boxes", img), ("instances", inst_img))):
            ax = axes[r, cidx]
            ax.imshow(im, interpolation="nearest")
            if kind == "bev":
                _bev_rectangles(ax, boxes, colors, X, Y)
                ax.set_xlim(-0.5, im.shape[1] - 0.5)
                ax.set_ylim(im.shape[0] - 0.5, -0.5)
            else:
                _iso_wireframes(ax, proj[cidx], boxes, colors, im.shape)
            if r == 0:
                ax.set_title(name, fontsize=10)
            ax.set_axis_off()
    return _finish(fig, path, _legend_handles(ls, _present([labels], ls)), 0.86, title)
