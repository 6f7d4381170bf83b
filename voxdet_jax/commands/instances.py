"""``voxdet-jax instances``: objects and 3-D boxes of a split from a trained run (issue 21), and their panoptic
scores where the split has ground-truth instance files.

Per frame, atomically, under ``OUT/sequences/SS/instances/``:

* ``NNNNNN.inst``: the instance ids at the dataset's file grid (uint16 little-endian, flat C order of
  ``(X, Y, Z)``, 0 = no instance: the ``.inst`` format of ``voxels/``), the model-grid ids upsampled by voxel
  repetition as ``predict`` upsamples its class maps;
* ``NNNNNN.json``: ``{"frame", "sequence", "grid", "voxel_size", "origin", "method", "instances": [{"id",
  "class", "class_name", "score", "voxels", "box_voxels": [x0, x1, y0, y1, z0, z1], "box_metres": [...]}]}``;
  boxes are half-open in voxel index coordinates of the file grid (voxel ``i`` covers ``[i, i + 1)``) and in
  metres of the model's ``point_cloud_range`` (``origin`` its minimum corner, ``voxel_size`` the file grid's
  voxel edge, one number for cubes, else ``[x, y, z]``); ``voxels`` counts file-grid voxels; ``id`` is the
  value in the ``.inst`` file.

``--method offsets`` groups the voxels of the thing classes with the regressed offset field
(:func:`voxdet_jax.ops.instances.extract_instances`); ``--method components`` is the baseline, class-aware
26-connected components of the predicted semantics (:func:`voxdet_jax.ops.instances.connected_components`),
each scored by the mean softmax probability of its voxels' class.
Both run at the model's label grid. When every frame of the split has a ground-truth ``voxels/NNNNNN.inst`` (or
the run reads the built-in synthetic scenes, whose generator knows every object), the prediction is also scored
at the file grid against the ``.label`` / ``.invalid`` target (255 ignored, the official rule): PQ / SQ / RQ /
PQ-dagger and box AP at 3-D IoU 0.25 / 0.5 (:mod:`voxdet_jax.instance_metrics`), written to
``OUT/instances_metrics.json`` and summarised on stdout.

Checked before JAX is imported: the work directory (not a depth-pretraining run), ``--out`` writable, the split's
frames and scans (like ``predict``: no ground truth needed), and whether every frame holds a ``.inst`` file (then
its ``.label`` / ``.invalid`` too).
"""

from __future__ import annotations

import argparse

from voxdet_jax.commands._common import (
    add_distributed_arguments,
    add_workdir_arguments,
    init_distributed,
    validate_workdir_args,
    warn_if_converted_paper,
)

NAME = "instances"
HELP = "objects and 3-D boxes of a split (offset grouping or connected components): .inst volumes + JSON boxes"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from voxdet_jax.choices import INSTANCE_METHODS

    add_workdir_arguments(
        p, "best", "work directory written by `voxdet-jax train` or `convert` (a LiDAR or camera run)"
    )
    p.add_argument(
        "--out", required=True, help="output folder (gets sequences/SS/instances/ and instances_metrics.json)"
    )
    p.add_argument("--data", default=None, help="SemanticKITTI-layout directory (default: the run's data)")
    p.add_argument("--split", default=None, help="split or sequences (default: the run's val split)")
    p.add_argument("--method", choices=INSTANCE_METHODS, default="offsets",
                   help="offsets: group thing voxels with the regressed offsets (default); components: class-aware "
                        "26-connected components of the predicted semantics (the baseline)")  # fmt: skip
    p.add_argument(
        "--optional-things",
        action="store_true",
        help="also treat trunk, pole and traffic-sign as things (default: the eight panoptic things)",
    )
    add_distributed_arguments(p)


def has_ground_truth(exp, data: str | None, split: str) -> bool:
    """Whether the split is scored: the built-in synthetic scenes always are (the generator knows every object,
    :func:`voxdet_jax.data.scene_bank.generate_with_instances`); a SemanticKITTI-layout tree when every frame
    has a ground-truth ``voxels/NNNNNN.inst``. JAX-free, by stat; a tree where only some frames have one gets a
    warning and no scores; KITTI-360 has no instance files."""
    from voxdet_jax.commands._validate import warn
    from voxdet_jax.data.semantickitti import SemanticKittiLayout

    root = data if data is not None else exp.data.root
    if exp.data.dataset != "semantickitti":
        return False
    if root is None:
        return True
    grid = tuple(s * exp.data.label_downsample for s in exp.model.label_shape)
    layout = SemanticKittiLayout(root, grid_shape=grid)
    frames = layout.frame_list([s.strip() for s in split.split(",")] if "," in split else split)
    missing = [f for f in frames if not layout.voxel_path(*f, "inst").is_file()]
    if missing and len(missing) < len(frames):
        warn(NAME, f"{len(missing)} of {len(frames)} frames have no ground-truth instances, first "
                   f"{str(layout.voxel_path(*missing[0], 'inst'))!r}: the split is not scored")  # fmt: skip
    return not missing


def run(args: argparse.Namespace) -> int:
    from voxdet_jax.commands._validate import check_output_dir, check_run_data

    exp = validate_workdir_args(args)
    kind = getattr(type(exp.model), "kind", None)
    if kind == "cgformer_seg_depth":
        raise ValueError(
            f"--ckpt {args.ckpt!r}: a depth-pretraining run (model.kind 'cgformer_seg_depth') predicts no occupancy "
            "and no offsets; start a camera run from it (voxdet-jax train --preset tiny_camera_synthetic --set "
            f"train.init_from={args.ckpt}) and extract instances with that"
        )
    if args.method == "offsets" and not getattr(exp.model, "use_reg_branch", True):
        raise ValueError(
            f"--method offsets: the run {args.ckpt!r} has no regression branch (model.use_reg_branch false), so no "
            "offsets; use --method components"
        )
    check_output_dir(args.out, "--out")
    split = args.split if args.split is not None else exp.data.val_split
    check_run_data(exp, args.data, {"--split": split}, NAME, labels=False)
    scored = has_ground_truth(exp, args.data, split)
    if scored:  # scoring reads the .label / .invalid targets too
        check_run_data(exp, args.data, {"--split": split}, NAME, labels=True)
    init_distributed(args)
    warn_if_converted_paper(args.ckpt)
    write_instances(args.ckpt, args.out, data_root=args.data, split=args.split, which=args.which,
                    method=args.method, optional_things=args.optional_things,
                    evaluate=scored)  # fmt: skip
    return 0


def frame_record(inst, *, sequence: str, frame: int, f: int, grid, voxel_size, origin, class_names,
                 method: str) -> dict:  # fmt: skip
    """The JSON document of one frame (see the module docstring) from model-grid ``Instances`` ``inst``: boxes
    and voxel counts scaled by the upsampling factor ``f`` to the file grid ``grid``."""
    import numpy as np

    from voxdet_jax.ops.instances import boxes_to_metres

    boxes = np.asarray(inst.boxes, np.float64).reshape(-1, 6) * f
    metres = boxes_to_metres(boxes, voxel_size, origin)
    rows = []
    for k in range(len(inst.classes)):
        c = int(inst.classes[k])
        rows.append({"id": k + 1, "class": c, "class_name": class_names[c], "score": float(inst.scores[k]),
                     "voxels": int(inst.sizes[k]) * f**3, "box_voxels": [float(v) for v in boxes[k]],
                     "box_metres": [round(float(v), 6) for v in metres[k]]})  # fmt: skip
    return {"frame": f"{frame:06d}", "sequence": sequence, "grid": [int(g) for g in grid],
            "voxel_size": _one_or_three(voxel_size), "origin": [float(o) for o in origin], "method": method,
            "instances": rows}  # fmt: skip


def _one_or_three(sizes):
    """The JSON ``voxel_size``: one number for cubic voxels (SemanticKITTI's 0.2 m), else ``[x, y, z]``."""
    sizes = [float(v) for v in sizes]
    return sizes[0] if max(sizes) - min(sizes) <= 1e-6 * max(sizes) else sizes


def _voxel_geometry(cfg, grid) -> tuple[list[float], list[float]]:
    """``(voxel edges (3,) in metres, origin (3,))`` of the file grid ``grid`` over the model's
    ``point_cloud_range`` (SemanticKITTI: 0.2 m cubes from ``(0, -25.6, -2)``)."""
    import numpy as np

    pcr = np.asarray(cfg.model.point_cloud_range, np.float64)
    sizes = (pcr[3:] - pcr[:3]) / np.asarray(grid, np.float64)
    return sizes.tolist(), pcr[:3].tolist()


def write_instances(workdir, out, *, data_root=None, split=None, which="best", method="offsets",
                    optional_things=False, evaluate=False, progress=True) -> dict | None:  # fmt: skip
    """Run the model over a split and write every frame's ``.inst`` and ``.json`` (module docstring); with
    ``evaluate`` also score them against the split's ``.label`` / ``.invalid`` / ``.inst`` ground truth and
    write ``OUT/instances_metrics.json``. Returns the scores (``None`` without ``evaluate``)."""
    import json

    import numpy as np

    from voxdet_jax.data import labels as label_tables
    from voxdet_jax.data import semantickitti as sk
    from voxdet_jax.data.lidar import upsample_labels
    from voxdet_jax.instance_metrics import InstanceScorer
    from voxdet_jax.io_utils import atomic_write_text, check_writable_dir
    from voxdet_jax.ops import instances as inst_ops
    from voxdet_jax.train import data as data_lib
    from voxdet_jax.train.loop import frame_outputs

    out = check_writable_dir(out, "out")
    cfg, frames = frame_outputs(workdir, data_root=data_root, split=split, which=which, progress=progress,
                                desc=f"instances ({method})")  # fmt: skip
    labelset = label_tables.get_labelset(data_lib.labelset_name(cfg))
    things = labelset.thing_ids(optional=optional_things)
    grid = data_lib.file_grid(cfg)
    f = cfg.data.label_downsample
    voxel_size, origin = _voxel_geometry(cfg, grid)
    scorer = InstanceScorer(labelset.class_names, things) if evaluate else None
    count, objects = 0, 0
    for fo in frames:
        if method == "offsets":
            if fo.offsets is None:
                raise ValueError(f"--method offsets: the model of {str(workdir)!r} returns no offsets")
            inst = inst_ops.extract_instances(fo.logits[None], fo.offsets[None], thing_ids=things)[0]
        else:
            # scored by the mean softmax probability of the voxels' class (AP ranks by score)
            sem, conf = (np.asarray(a) for a in inst_ops.semantics_and_confidence(fo.logits))
            inst = inst_ops.connected_components(sem, thing_ids=things, scores=conf)
        ids = upsample_labels(np.asarray(inst.ids), f)
        folder = out / "sequences" / fo.sequence / "instances"
        sk.write_instances(folder / f"{fo.frame:06d}.inst", ids)  # uint16, atomic; ValueError past 65535 ids
        record = frame_record(inst, sequence=fo.sequence, frame=fo.frame, f=f, grid=grid, voxel_size=voxel_size,
                              origin=origin, class_names=labelset.class_names, method=method)  # fmt: skip
        atomic_write_text(folder / f"{fo.frame:06d}.json", json.dumps(record, indent=1))
        if scorer is not None:
            sem = upsample_labels(np.argmax(fo.logits, axis=-1), f)
            rows = record["instances"]
            boxes = np.asarray([r["box_voxels"] for r in rows], np.float64).reshape(-1, 6)
            scorer.add(sem, ids, boxes, np.asarray([r["class"] for r in rows], np.int64),
                       np.asarray([r["score"] for r in rows]), *_ground_truth(cfg, fo, grid, labelset))  # fmt: skip
        count += 1
        objects += len(record["instances"])
    print(f"wrote {objects} instances of {count} frames ({method}) under {out / 'sequences'}")
    if scorer is None:
        return None
    scores = {**scorer.scores(), "method": method, "frames": count, "grid": list(grid),
              "thing_ids": list(things)}  # fmt: skip
    atomic_write_text(out / "instances_metrics.json", json.dumps(scores, indent=2, sort_keys=True))
    print(f"{method}: PQ {100 * scores['pq']:.2f}  SQ {100 * scores['sq']:.2f}  RQ {100 * scores['rq']:.2f}  "
          f"PQ-dagger {100 * scores['pq_dagger']:.2f}  PQ things {100 * scores['pq_things']:.2f}  "
          f"AP25 {100 * scores['ap25']:.2f}  AP50 {100 * scores['ap50']:.2f}  (at {'x'.join(map(str, grid))}) "
          f"-> {out / 'instances_metrics.json'}")  # fmt: skip
    return scores


def _ground_truth(cfg, fo, grid, labelset):
    """``(target (X, Y, Z) uint8 with 255 = ignored, instance ids (X, Y, Z) int32)`` of a frame at the file grid:
    the tree's ``.label`` / ``.invalid`` (the official target) and ``.inst``, or for the built-in synthetic
    scenes the scene itself (seed ``data.seed + VAL_SEED_OFFSET + index``, as the validation scenes)."""
    from voxdet_jax.data import semantickitti as sk

    if cfg.data.root is None:
        from voxdet_jax.data.scene_bank import generate_with_instances
        from voxdet_jax.train.data import VAL_SEED_OFFSET

        seed = cfg.data.seed + VAL_SEED_OFFSET + int(fo.batch["frame_id"][0])
        scene = generate_with_instances(seed, grid, parking=cfg.data.synthetic_parking)
        return scene["labels"], scene["instances"]
    layout = sk.SemanticKittiLayout(cfg.data.root, grid_shape=grid, labelset=labelset)
    return layout.load_target(fo.sequence, fo.frame), sk.read_instances(
        layout.voxel_path(fo.sequence, fo.frame, "inst"), grid
    )
