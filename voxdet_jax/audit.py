"""Label audit: the analyses of VoxDet's appendix as a tool over a SemanticKITTI-layout tree (real or synthetic).

* **Instance-scale distributions.** For every voxel of class ``c`` in 1..C-1 and every axis, the VoxNT
  instance scale ``l = r+ + r-`` computed by :func:`voxdet_jax.ops.voxnt.run_lengths` exactly as the official
  ``compute_all_direction_distances`` does (``official_voxdet.md`` §6.1; ``l`` = run length + 1, so a lone voxel
  has ``l = 2``). Accumulated as exact integer histograms per class and axis, summarised (count, mean, median,
  p5, p95, max) in JSON and drawn as log-scale histograms (PNG).
* **Abnormal labels.** ``isolated``: voxels of class 1..C-1 with no same-class voxel among their 26 neighbours
  (255 and other classes count as different); every such voxel also has the VoxNT scale 2 on all three axes
  (``isolated_axis``, the weaker 6-neighbour criterion, reported too). ``overlong_car``: car voxels whose scale
  exceeds ``car_max`` (30) on any axis, the released ``use_gt_refine`` / ``car_scale_filter_max`` rule (§6.2:
  strict ``>`` on ``n + 1``). Voxel counts per frame.
* **Against injected faults.** Where a frame has the synthetic side file ``voxels/NNNNNN.faults.npz``
  (:func:`voxdet_jax.data.synthetic.write_sequences` with ``faults=True``), precision / recall of ``isolated``
  against the ``isolated`` mask and of ``overlong_car`` against the ``smear`` mask, per frame and in total.

Targets are what training sees: ``remap_lut[.label]`` with ``.invalid`` voxels set to 255 (``apply_invalid``),
the official preprocessing rule (``semantickitti.make_target``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from voxdet_jax.data.labels import IGNORE, SEMANTIC_KITTI, LabelSet, get_labelset
from voxdet_jax.ops import voxnt

AXES = ("x", "y", "z")
CAR_SCALE_MAX = 30
"""``car_scale_filter_max`` of both SemanticKITTI configs."""


def instance_scales(labels: np.ndarray) -> np.ndarray:
    """VoxNT instance scale per axis: ``(X, Y, Z)`` labels -> ``(X, Y, Z, 3) int32`` ``(l_x, l_y, l_z)`` with
    ``l_a = r_a+ + r_a-`` from :func:`voxdet_jax.ops.voxnt.run_lengths` (official
    ``compute_all_direction_distances``; every label value, 0 and 255 included, is its own class)."""
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise ValueError(f"labels: expected shape (X, Y, Z), got {labels.shape}")
    if labels.size and (int(labels.min()) < 0 or int(labels.max()) > 255):
        raise ValueError(f"labels: expected values in 0..255, got [{labels.min()}, {labels.max()}]")
    r = voxnt.run_lengths(labels[None].astype(np.uint8))  # (1, X, Y, Z, 6): x+, x-, y+, y-, z+, z-
    return np.asarray(voxnt.instance_scales(r))[0].astype(np.int32)


def isolated_mask(labels: np.ndarray, scales: np.ndarray | None = None, num_classes: int = 20) -> np.ndarray:
    """Voxels of class ``1..num_classes-1`` with no same-class voxel among their 26 neighbours.

    Args:
      labels: ``(X, Y, Z)`` integer learning ids (255 = ignore, counts as a different class).
      scales: optional ``(X, Y, Z, 3)`` from :func:`instance_scales`; only voxels with scale 2 on every axis
        (a necessary condition) are checked, which makes this fast.
    Returns:
      ``(X, Y, Z) bool``.
    """
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise ValueError(f"labels: expected shape (X, Y, Z), got {labels.shape}")
    sem = (labels > 0) & (labels < num_classes)
    if scales is not None:
        cand = sem & (scales == 2).all(axis=-1)
    else:
        cand = sem
    out = np.zeros(labels.shape, bool)
    ii, jj, kk = np.nonzero(cand)
    if ii.size == 0:
        return out
    X, Y, Z = labels.shape
    pad = np.pad(labels.astype(np.int32), 1, constant_values=-1)
    c = labels[ii, jj, kk].astype(np.int32)
    same = np.zeros(ii.size, np.int32)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                if di == dj == dk == 0:
                    continue
                same += pad[ii + 1 + di, jj + 1 + dj, kk + 1 + dk] == c
    out[ii[same == 0], jj[same == 0], kk[same == 0]] = True
    return out


def abnormal_masks(
    labels: np.ndarray, scales: np.ndarray | None = None, *, car_max: int = CAR_SCALE_MAX, car_id: int = 1
) -> dict[str, np.ndarray]:
    """The abnormal-label flags of one frame: ``{"isolated", "isolated_axis", "overlong_car"}`` -> bool
    ``(X, Y, Z)`` (definitions in the module docstring)."""
    labels = np.asarray(labels)
    if scales is None:
        scales = instance_scales(labels)
    sem = (labels > 0) & (labels != IGNORE)
    return {
        "isolated": isolated_mask(labels, scales),
        "isolated_axis": sem & (scales == 2).all(axis=-1),
        "overlong_car": (labels == car_id) & (scales > car_max).any(axis=-1),
    }


class ScaleHistogram:
    """Exact per-class, per-axis histograms of instance scales (``counts[c, axis, l]``)."""

    def __init__(self, num_classes: int = 20, max_scale: int = 258):
        self.num_classes = num_classes
        self.max_scale = max_scale
        self.counts = np.zeros((num_classes, 3, max_scale + 1), np.int64)

    def add(self, labels: np.ndarray, scales: np.ndarray) -> None:
        """Accumulate one frame (``labels (X, Y, Z)``, ``scales (X, Y, Z, 3)``)."""
        lab = np.asarray(labels).ravel()
        sc = np.minimum(np.asarray(scales).reshape(-1, 3), self.max_scale)
        keep = (lab > 0) & (lab < self.num_classes)
        lab, sc = lab[keep].astype(np.int64), sc[keep].astype(np.int64)
        for a in range(3):
            flat = lab * (self.max_scale + 1) + sc[:, a]
            self.counts[:, a] += np.bincount(flat, minlength=self.num_classes * (self.max_scale + 1)).reshape(
                self.num_classes, self.max_scale + 1
            )

    def summary(self, class_names: Iterable[str]) -> dict:
        """``{class: {axis: {count, mean, median, p5, p95, max}}}`` for classes with voxels."""
        names = list(class_names)
        out = {}
        vals = np.arange(self.max_scale + 1)
        for c in range(1, self.num_classes):
            per = {}
            for a, ax in enumerate(AXES):
                h = self.counts[c, a]
                n = int(h.sum())
                if n == 0:
                    continue
                cdf = np.cumsum(h) / n

                def q(p, cdf=cdf):
                    return int(vals[np.searchsorted(cdf, p)])

                per[ax] = {
                    "count": n,
                    "mean": float((h * vals).sum() / n),
                    "median": q(0.5),
                    "p5": q(0.05),
                    "p95": q(0.95),
                    "max": int(vals[h > 0].max()),
                }
            if per:
                out[names[c]] = per
        return out


def _pr(tp: int, fp: int, fn: int) -> dict:
    return {
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "precision": tp / (tp + fp) if tp + fp else None,
        "recall": tp / (tp + fn) if tp + fn else None,
    }


FLAG_VS_FAULT = {"isolated": "isolated", "isolated_axis": "isolated", "overlong_car": "smear"}
"""Which injected fault mask each flag is scored against."""


def audit_frame(
    labels: np.ndarray, fault_masks: dict[str, np.ndarray] | None = None, *, car_max: int = CAR_SCALE_MAX
) -> tuple[dict, np.ndarray]:
    """Audit one target volume. Returns ``(row, scales)``: ``row`` holds voxel counts per flag (and, with
    ``fault_masks``, tp/fp/fn per flag against :data:`FLAG_VS_FAULT`); ``scales`` is ``(X, Y, Z, 3)``."""
    scales = instance_scales(labels)
    flags = abnormal_masks(labels, scales, car_max=car_max)
    row: dict = {k: int(v.sum()) for k, v in flags.items()}
    row["car_voxels"] = int((labels == 1).sum())
    if fault_masks is not None:
        for flag, fault in FLAG_VS_FAULT.items():
            f = fault_masks[fault]
            if f.shape != labels.shape:
                raise ValueError(f"fault mask {fault!r}: expected shape {labels.shape}, got {f.shape}")
            # a fault voxel that training ignores (255) cannot be flagged; score only evaluated voxels
            f = f & (labels != IGNORE)
            g = flags[flag]
            row[f"{flag}_vs_{fault}"] = _pr(int((g & f).sum()), int((g & ~f).sum()), int((~g & f).sum()))
        row["faults"] = {k: int(v.sum()) for k, v in fault_masks.items()}
    return row, scales


def audit_tree(
    root: str | os.PathLike,
    *,
    sequences: Iterable[str] | None = None,
    max_frames: int | None = None,
    apply_invalid: bool = True,
    car_max: int = CAR_SCALE_MAX,
    labelset: LabelSet | str = SEMANTIC_KITTI,
    grid_shape=(256, 256, 32),
    progress: bool = False,
) -> dict:
    """Audit every labelled frame (``voxels/*.label``) of a SemanticKITTI-layout tree.

    Args:
      root: folder holding ``sequences/``. sequences: subset (default all with labels). max_frames: stop after
        this many frames in total. apply_invalid: set ``.invalid`` voxels to 255 first (the training target).
      car_max: the over-long car threshold (strict ``>``).

    Returns:
      ``{"frames": [row per frame with "sequence", "frame"], "totals": {...}, "scale_summary": {...},
      "histogram": ScaleHistogram, "fault_scores": {flag: {tp, fp, fn, precision, recall}} or None}``.
    """
    from tqdm.auto import tqdm

    from voxdet_jax.data.semantickitti import SemanticKittiLayout, make_target
    from voxdet_jax.data.synthetic import load_fault_masks

    ls = get_labelset(labelset)
    layout = SemanticKittiLayout(root, grid_shape=grid_shape, labelset=ls)
    seqs = [f"{int(s):02d}" for s in sequences] if sequences is not None else layout.sequences()
    todo = []
    for s in seqs:
        for f in layout.frames(s):
            if layout.voxel_path(s, f, "label").exists():
                todo.append((s, f))
    if max_frames is not None:
        todo = todo[: max(0, int(max_frames))]
    if not todo:
        raise FileNotFoundError(f"no labelled frames (voxels/*.label) under {str(Path(root) / 'sequences')!r}")
    hist = ScaleHistogram(ls.num_classes)
    rows = []
    for s, f in tqdm(todo, desc="audit", unit="frame", disable=not progress):
        raw = layout.load_raw_label(s, f)
        inv = layout.load_invalid(s, f) if apply_invalid and layout.voxel_path(s, f, "invalid").exists() else None
        labels = make_target(raw, inv, ls, source=layout.voxel_path(s, f, "label"))
        fpath = layout.voxel_path(s, f, "faults.npz")
        faults = load_fault_masks(fpath) if fpath.exists() else None
        row, scales = audit_frame(labels, faults, car_max=car_max)
        hist.add(labels, scales)
        rows.append({"sequence": s, "frame": f, **row})
    totals = {k: int(sum(r[k] for r in rows)) for k in ("isolated", "isolated_axis", "overlong_car", "car_voxels")}
    fault_scores = None
    scored = [r for r in rows if "faults" in r]
    if scored:
        fault_scores = {}
        for flag, fault in FLAG_VS_FAULT.items():
            key = f"{flag}_vs_{fault}"
            tp, fp, fn = (sum(r[key][k] for r in scored) for k in ("tp", "fp", "fn"))
            fault_scores[key] = _pr(tp, fp, fn)
    return {
        "root": str(root),
        "frames": rows,
        "totals": totals,
        "scale_summary": hist.summary(ls.class_names),
        "histogram": hist,
        "fault_scores": fault_scores,
        "class_names": list(ls.class_names),
        "car_max": car_max,
        "apply_invalid": apply_invalid,
    }


def plot_scale_histograms(path: str | os.PathLike, hist: ScaleHistogram, class_names: Iterable[str]) -> Path:
    """PNG: one panel per class with voxels, the x / y / z instance-scale histograms on log-log axes."""
    import io

    from matplotlib.figure import Figure  # no backend switch: a notebook's inline plots keep working
    from matplotlib.ticker import FixedFormatter, FixedLocator, LogLocator, NullLocator

    from voxdet_jax.io_utils import atomic_write_bytes

    names = list(class_names)
    classes = [c for c in range(1, hist.num_classes) if hist.counts[c].sum() > 0]
    ncols = 5
    nrows = max(1, -(-len(classes) // ncols))
    fig = Figure(figsize=(3.2 * ncols, 2.5 * nrows), dpi=100)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    edges = np.unique(np.round(np.logspace(0, np.log10(hist.max_scale + 1), 30)).astype(int))
    colors = {"x": "tab:red", "y": "tab:green", "z": "tab:blue"}
    for n, c in enumerate(classes):
        ax = axes[n // ncols, n % ncols]
        for a, axn in enumerate(AXES):
            h = hist.counts[c, a]
            vals = np.arange(h.size)
            binned, _ = np.histogram(vals, bins=edges, weights=h)
            ax.stairs(binned, edges, label=axn, color=colors[axn])
        ax.set_xscale("log")
        ax.set_yscale("log")
        # explicit ticks: matplotlib's automatic log minor ticks dominate the drawing time otherwise
        ax.xaxis.set_major_locator(FixedLocator([1, 10, 100]))
        ax.xaxis.set_major_formatter(FixedFormatter(["1", "10", "100"]))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.yaxis.set_major_locator(LogLocator(numticks=4))
        ax.yaxis.set_minor_locator(NullLocator())
        ax.set_title(names[c], fontsize=9)
        ax.tick_params(labelsize=7)
        if n == 0:
            ax.legend(fontsize=7)
    for n in range(len(classes), nrows * ncols):
        axes[n // ncols, n % ncols].set_axis_off()
    fig.supxlabel("instance scale l = r+ + r- (voxels, log)", fontsize=9)
    fig.supylabel("voxels (log)", fontsize=9)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.08, top=0.95, wspace=0.3, hspace=0.45)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue())


def write_report(result: dict, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write ``instance_scales.json`` (summary + raw histograms), ``instance_scales.png`` and
    ``abnormal_labels.json`` (per-frame counts, totals, fault scores) into ``out_dir``."""
    from voxdet_jax.io_utils import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    hist: ScaleHistogram = result["histogram"]
    names = result["class_names"]
    scales_json = {
        "definition": "VoxNT instance scale l = r+ + r- per axis (official compute_all_direction_distances)",
        "summary": result["scale_summary"],
        "histograms": {
            names[c]: {ax: hist.counts[c, a].tolist() for a, ax in enumerate(AXES)}
            for c in range(1, hist.num_classes)
            if hist.counts[c].sum()
        },
    }
    abn = {k: result[k] for k in ("root", "car_max", "apply_invalid", "totals", "fault_scores", "frames")}
    paths = {
        "instance_scales_json": atomic_write_text(out / "instance_scales.json", json.dumps(scales_json)),
        "abnormal_labels_json": atomic_write_text(out / "abnormal_labels.json", json.dumps(abn, indent=1)),
        "instance_scales_png": plot_scale_histograms(out / "instance_scales.png", hist, names),
    }
    return paths


def format_report(result: dict) -> str:
    """A short human-readable summary (per-frame counts, totals, precision / recall against faults)."""
    lines = [f"audited {len(result['frames'])} frames under {result['root']}"]
    lines.append(f"{'seq':>4} {'frame':>7} {'isolated':>9} {'iso-axis':>9} {'long-car':>9} {'car':>8}")
    for r in result["frames"]:
        lines.append(
            f"{r['sequence']:>4} {r['frame']:>7} {r['isolated']:>9} {r['isolated_axis']:>9} {r['overlong_car']:>9} "
            f"{r['car_voxels']:>8}"
        )
    t = result["totals"]
    lines.append(
        f"total: isolated {t['isolated']}, isolated (6-neighbour) {t['isolated_axis']}, "
        f"over-long car (scale > {result['car_max']}) {t['overlong_car']} of {t['car_voxels']} car voxels"
    )
    if result["fault_scores"]:
        for k, v in result["fault_scores"].items():
            p = "n/a" if v["precision"] is None else f"{v['precision']:.3f}"
            rc = "n/a" if v["recall"] is None else f"{v['recall']:.3f}"
            lines.append(f"{k}: precision {p}, recall {rc} (tp {v['tp']}, fp {v['fp']}, fn {v['fn']})")
    return "\n".join(lines)
