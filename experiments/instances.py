"""Instances from VoxDet's offset field vs connected components, on held-out synthetic scenes (issue 21).

Two phases, each resumable:

* ``train``: the ``synthetic_study`` network (16 channels) trained per VoxNT target (``released`` run lengths, or
  ``instance``-aware ones that also end between touching objects, ``train.voxnt_target``) and seed, into
  ``runs/instances_study/<target>_seed<k>`` (a normal work directory: ``voxdet-jax evaluate/predict/instances``
  read it). The grid differs from the other studies' on purpose: instances need anchors inside objects, and the
  offset grid is the label grid / 4, so the labels are 0.4 m (``label_downsample=2``) over the near half of the
  synthetic street (128x128x32 scenes of 0.2 m, 25.6 m ahead and +-12.8 m to the sides): 64x64x16 labels and
  16x16x4 offset cells of 1.6 m. At the studies' 64x64x8 labels (0.8 m) a 3.2 m offset cell is larger than a car.
  The scenes park their cars in rows, bumper to bumper (``data.synthetic_parking="rows"``): the benchmark's own
  street keeps vehicles apart, so it holds no touching same-class objects beside pedestrian groups (too small for
  an anchor), and there is nothing for the offsets to separate.
* ``evaluate``: on the held-out scenes at the model's label grid (ground-truth instances downsampled with the
  labels, :func:`voxdet_jax.data.lidar.downsample_instances`), panoptic PQ / SQ / RQ / PQ-dagger (PaSCo's rules,
  :mod:`voxdet_jax.instance_metrics`) and box AP at 3-D IoU 0.25 / 0.5 for the thing classes, for

  - ``offsets`` (:func:`voxdet_jax.ops.instances.extract_instances`) vs ``components`` (class-aware
    26-connected components of the same semantics), on the model's predicted semantics and on the ground-truth
    semantics (with the model's predicted offsets), per target and seed;
  - the oracles without a model: ground-truth semantics with ground-truth offsets of either target, and the
    grouping overlap threshold swept on them.

Results: ``experiments/results/instances.{json,md,png}``.

Usage: ``python experiments/instances.py {train,evaluate,all,report} [--seeds 0 1] [--targets released
instance] [--steps 1500]`` (``report`` rewrites the markdown and figure from the committed JSON). Runtime (2-core CPU): ~10-20 min per (target, seed) to train, ~2 min to evaluate.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import _study as study

RUNS = Path(__file__).resolve().parents[1] / "runs" / "instances_study"
TARGETS = ("released", "instance")
GRID = (128, 128, 32)  # the synthetic scenes (0.2 m voxels)
LABEL_DOWNSAMPLE = 2
STEPS = 1500


def config(target: str, seed: int, steps: int = STEPS):
    """The study network on 0.4 m labels of the near street (module doc), one VoxNT target and seed."""
    from voxdet_jax.train.data import synthetic_point_cloud_range

    cfg = study.study_config(seed=seed, steps=steps)
    label_shape = tuple(g // LABEL_DOWNSAMPLE for g in GRID)
    model = cfg.model.replace(label_shape=label_shape, point_cloud_range=synthetic_point_cloud_range(GRID))
    data = dataclasses.replace(cfg.data, label_downsample=LABEL_DOWNSAMPLE, num_train_scenes=48, num_val_scenes=12,
                               synthetic_parking="rows")  # fmt: skip
    train = dataclasses.replace(
        cfg.train, max_lr=8e-3, log_every=50, eval_every=steps // 3, checkpoint_every=steps // 3,
        **({"voxnt_target": target} if target != "released" else {}),
    )  # fmt: skip
    return dataclasses.replace(cfg, model=model, data=data, train=train, name=f"instances_study:{target}:seed{seed}")


def workdir(target: str, seed: int) -> Path:
    return RUNS / f"{target}_seed{seed}"


def train(targets, seeds, steps: int) -> None:
    from voxdet_jax.train import loop

    for target in targets:
        for seed in seeds:
            wd = workdir(target, seed)
            if (wd / "metrics.json").is_file():
                study.log(f"{wd.name}: trained already ({wd})")
                continue
            t0 = time.time()
            report = loop.train(config(target, seed, steps), wd, resume=True, progress=False, render=False)
            end = report["end"]
            study.log(
                f"{wd.name}: IoU {100 * end['completion_iou']:.2f} mIoU {100 * end['miou']:.2f} car "
                f"{100 * end.get('iou_car', 0):.1f} ({time.time() - t0:.0f} s)"
            )


OVERLAPS = (0.1, 0.2, 0.3, 0.5, 0.7)  # the grouping overlap swept on the oracle


def ground_truth(cfg, factor: int | None = None, *, solid: bool = False) -> list[dict]:
    """The held-out scenes at the model's label grid (``factor`` = ``data.label_downsample``; 1 = the scenes' own
    0.2 m grid): ``{"labels", "instances", "boxes", "box_classes"}`` each, the labels and ids downsampled as the
    training pipeline does (seeds ``data.seed + VAL_SEED_OFFSET + i``). The labels are the training targets (the
    never-observed voxels, a car's inside among them, are 255: objects are shells), or with ``solid`` the scene's
    truth (``labels_clean``: objects filled, nothing ignored)."""
    from voxdet_jax import instance_metrics as im
    from voxdet_jax.data import lidar
    from voxdet_jax.data.labels import SEMANTIC_KITTI
    from voxdet_jax.data.synthetic import frame_instances, generate_scene
    from voxdet_jax.train.data import VAL_SEED_OFFSET, file_grid

    f = cfg.data.label_downsample if factor is None else factor
    out = []
    for i in range(cfg.data.num_val_scenes):
        seed = cfg.data.seed + VAL_SEED_OFFSET + i
        scene = generate_scene(seed, grid_shape=file_grid(cfg), parking=cfg.data.synthetic_parking)
        full = scene.labels_clean if solid else scene.labels
        labels = lidar.downsample_labels(full, f)
        ids = lidar.downsample_instances(full, frame_instances(scene), f, labels)
        boxes, classes, _ = im.boxes_from_instances(labels, ids, SEMANTIC_KITTI.thing_ids())
        out.append({"labels": labels, "instances": ids, "boxes": boxes, "box_classes": classes})
    return out


class Scorer:
    """:class:`voxdet_jax.instance_metrics.InstanceScorer` of one (method, semantics) over frames, fed
    :class:`~voxdet_jax.ops.instances.Instances`, summarised to the study's columns."""

    def __init__(self):
        from voxdet_jax.data.labels import SEMANTIC_KITTI
        from voxdet_jax.instance_metrics import InstanceScorer

        self.inner = InstanceScorer(SEMANTIC_KITTI.class_names, SEMANTIC_KITTI.thing_ids())

    def add(self, found, sem, gt: dict) -> None:
        """``found``: the instances of ``sem``, the ``(X, Y, Z)`` semantics they were made from."""
        self.inner.add(sem, found.ids, found.boxes, found.classes, found.scores, gt["labels"], gt["instances"])

    def scores(self) -> dict:
        from voxdet_jax.data.labels import SEMANTIC_KITTI

        names, things = SEMANTIC_KITTI.class_names, SEMANTIC_KITTI.thing_ids()
        s = self.inner.scores()
        keep = ("pq", "sq", "rq", "pq_dagger", "pq_things", "sq_things", "rq_things", "pq_stuff", "ap25", "ap50")
        per_class = {f"pq_{names[c]}": s[f"pq_{names[c]}"] for c in things if f"pq_{names[c]}" in s}
        return {**{k: s[k] for k in keep}, "instances": self.inner.instances, "per_class_pq": per_class}


def oracle_offsets(gt: dict, target: str):
    """``(zero logits, offsets)``: the ground-truth VoxNT offsets of ``target`` at the anchors (the training targets:
    run lengths of the model-grid labels, 255 included, official normalisation); the semantics are given apart."""
    import numpy as np

    from voxdet_jax.ops import voxnt
    from voxdet_jax.train.step import regression_run_lengths

    labels = gt["labels"][None]
    rl = regression_run_lengths(labels, gt["instances"][None], target)
    offsets = np.asarray(voxnt.official_offsets(rl))[:, ::4, ::4, ::4]
    return np.zeros(labels.shape + (20,), np.float32), offsets


def evaluate_oracles(gts: list[dict]) -> dict:
    """Ground-truth semantics: components, and offsets grouping with ground-truth offsets of both targets at every
    overlap of :data:`OVERLAPS`."""
    from voxdet_jax.data.labels import SEMANTIC_KITTI
    from voxdet_jax.ops import instances

    things = SEMANTIC_KITTI.thing_ids()
    res = {}
    cc = Scorer()
    for gt in gts:
        cc.add(instances.connected_components(gt["labels"], thing_ids=things), gt["labels"], gt)
    res["components"] = cc.scores()
    for target in TARGETS:
        outs = [oracle_offsets(gt, target) for gt in gts]
        for ov in OVERLAPS:
            sc = Scorer()
            for gt, (logits, offsets) in zip(gts, outs):
                (found,) = instances.extract_instances(logits, offsets, thing_ids=things, overlap=ov,
                                                       semantics=gt["labels"][None])  # fmt: skip
                sc.add(found, gt["labels"], gt)
            res[f"offsets_{target}_overlap{ov}"] = sc.scores()
    return res


def anchor_target_changes(cfg) -> dict:
    """Over the training scenes: how many anchors (the voxels the regression loss reads, every 4th of the label
    grid) get another target from the instance-aware VoxNT than from the released one, at the model's grid and at
    the scenes' own 0.2 m grid -> ``{grid: {"anchors_changed", "thing_anchors", "car_anchors_changed"}}``."""
    import numpy as np

    from voxdet_jax.data import lidar, scene_bank
    from voxdet_jax.data.labels import SEMANTIC_KITTI
    from voxdet_jax.ops import voxnt
    from voxdet_jax.train.data import file_grid

    out = {}
    things = SEMANTIC_KITTI.thing_ids()
    for f in sorted({1, cfg.data.label_downsample}):
        changed = thing = car = 0
        for i in range(cfg.data.num_train_scenes):
            scene = scene_bank.generate_with_instances(cfg.data.seed + i, file_grid(cfg),
                                                       parking=cfg.data.synthetic_parking)  # fmt: skip
            lab = lidar.downsample_labels(scene["labels"], f)
            ids = lidar.downsample_instances(scene["labels"], scene["instances"], f, lab)
            a = np.asarray(voxnt.run_lengths(lab[None]))[0, ::4, ::4, ::4]
            b = np.asarray(voxnt.instance_run_lengths(lab[None], ids[None]))[0, ::4, ::4, ::4]
            diff = (a != b).any(-1)
            anchor = lab[::4, ::4, ::4]
            changed += int(diff.sum())
            thing += int(np.isin(anchor, things).sum())
            car += int((diff & (anchor == 1)).sum())
        grid = "x".join(str(g // f) for g in file_grid(cfg))
        out[grid] = {"anchors_changed": changed, "thing_anchors": thing, "car_anchors_changed": car}
    return out


def evaluate_run(wd: Path, gts: list[dict]) -> dict:
    """One trained run: offsets vs components on its predicted semantics and on the ground-truth semantics."""
    import numpy as np

    from voxdet_jax.data.labels import SEMANTIC_KITTI
    from voxdet_jax.ops import instances
    from voxdet_jax.train import loop

    things = SEMANTIC_KITTI.thing_ids()
    _, frames = loop.frame_outputs(wd, progress=False)
    scorers = {k: Scorer() for k in ("offsets_predicted", "components_predicted", "offsets_ground_truth")}
    for i, (out, gt) in enumerate(zip(frames, gts, strict=True)):
        assert int(out.batch["frame_id"][0]) == i, "frames out of order"
        logits, offsets = out.logits[None], out.offsets[None]
        sem, conf = (np.asarray(a) for a in instances.semantics_and_confidence(out.logits))
        (found,) = instances.extract_instances(logits, offsets, thing_ids=things)
        scorers["offsets_predicted"].add(found, sem, gt)
        scorers["components_predicted"].add(instances.connected_components(sem, thing_ids=things, scores=conf), sem, gt)
        (found,) = instances.extract_instances(logits, offsets, thing_ids=things, semantics=gt["labels"][None])
        scorers["offsets_ground_truth"].add(found, gt["labels"], gt)
    # (components of the ground-truth semantics need no model: evaluate_oracles)
    return {"workdir": str(wd), **{k: sc.scores() for k, sc in scorers.items()}}


def semantic_scores(wd: Path) -> dict:
    """The run's held-out semantic scores at the end of training (its ``metrics.json``)."""
    end = json.loads((wd / "metrics.json").read_text())["end"]
    return {k: end[k] for k in ("completion_iou", "miou", "iou_car", "iou_person", "iou_bicycle")}


def evaluate(targets, seeds, steps: int, out_dir) -> dict:
    t0 = time.time()
    gts = ground_truth(config(targets[0], seeds[0], steps))
    study.log(f"ground truth: {len(gts)} held-out scenes, {sum(len(g['boxes']) for g in gts)} thing instances")
    oracle = evaluate_oracles(gts)
    cfg0 = config(targets[0], seeds[0], steps)
    oracle_full = evaluate_oracles(ground_truth(cfg0, factor=1))
    oracle_solid = {grid: evaluate_oracles(ground_truth(cfg0, factor=f, solid=True)) for grid, f in
                    (("model", None), ("full", 1))}  # fmt: skip
    anchors = anchor_target_changes(config(targets[0], seeds[0], steps))
    study.log(f"instance-aware targets differ at {anchors}")
    runs = {}
    for target in targets:
        runs[target] = []
        for seed in seeds:
            wd = workdir(target, seed)
            if not (wd / "metrics.json").is_file():
                raise SystemExit(f"{wd}: not trained; run `python experiments/instances.py train` first")
            r = {"semantic": semantic_scores(wd), **evaluate_run(wd, gts)}
            runs[target].append({"seed": seed, **r})
            study.log(
                f"{target} seed {seed}: PQ_th offsets {100 * r['offsets_predicted']['pq_things']:.2f} components "
                f"{100 * r['components_predicted']['pq_things']:.2f}"
            )
    identical = {}  # per seed: the largest relative difference of the paired runs' logged training losses
    if set(runs) == set(TARGETS):
        for seed in seeds:
            logs = [[json.loads(x) for x in (workdir(t, seed) / "log.jsonl").read_text().splitlines()] for t in TARGETS]
            losses = [[r["loss"] for r in log if r["kind"] == "train"] for log in logs]
            identical[str(seed)] = max(abs(a - b) / abs(a) for a, b in zip(*losses, strict=True))
    cfg = config(targets[0], seeds[0], steps)
    fields = {"identical_training": identical, "config": cfg.to_dict(), "seeds": list(seeds), "targets": list(targets), "oracle": oracle,
              "oracle_full_grid": oracle_full, "oracle_solid": oracle_solid, "anchor_target_changes": anchors, "runs": runs, "scenes": len(gts), "gt_instances": int(sum(len(g["boxes"]) for g in gts))}  # fmt: skip
    return study.finish("instances", t0, fields, markdown, figure, out_dir)


HEADLINE = ("pq_things", "sq_things", "rq_things", "pq", "pq_dagger", "ap25", "ap50")


def _spread(runs: list[dict], key: str, metric: str) -> dict:
    return study.spread([r[key][metric] for r in runs])


def _paired(runs: list[dict], a: str, b: str, metric: str = "pq_things") -> dict:
    """Per-seed differences ``a - b`` of ``metric`` -> spread (+ ``values``)."""
    diffs = [r[a][metric] - r[b][metric] for r in runs]
    return {**study.spread(diffs), "values": diffs}


def verdict(d: dict, what: str) -> str:
    """A sentence from paired per-seed differences: helps / hurts only when every seed agrees and the mean is more
    than two standard errors from 0; otherwise no measurable difference."""
    import math

    mean, n = d["mean"], d["n"]
    se = d["std"] / math.sqrt(n) if n > 1 else float("inf")
    vals = ", ".join(f"{100 * v:+.2f}" for v in d["values"])
    if n > 1 and all(v > 0 for v in d["values"]) and mean > 2 * se:
        word = "helps"
    elif n > 1 and all(v < 0 for v in d["values"]) and -mean > 2 * se:
        word = "hurts"
    else:
        word = "makes no measurable difference"
    return f"{what} {word}: {100 * mean:+.2f} PQ-things points (seeds {vals}; standard error {100 * se:.2f})."


def _car(r: dict) -> float:
    return r["per_class_pq"].get("pq_car", 0.0)


def markdown(payload: dict) -> str:
    runs, oracle = payload["runs"], payload["oracle"]
    cfg = payload["config"]
    cols = (*HEADLINE, "pq_car")
    lines = [
        "# Instances from the offset field vs connected components (issue 21)",
        "",
        f"`{payload['command']}` ({payload['runtime_s'] / 60:.1f} min to evaluate; training: `python "
        "experiments/instances.py train`, ~8 min per run). Held-out synthetic scenes with cars parked in rows, bumper "
        f"to bumper (`data.synthetic_parking=rows`): {payload['scenes']} scenes, {payload['gt_instances']} thing "
        f"instances (the eight panoptic things), scored at the model's label grid {tuple(cfg['model']['label_shape'])} "
        "(0.4 m; ground-truth ids downsampled with the labels) unless a table says otherwise. The model: the "
        f"`synthetic_study` network (16 channels), {cfg['train']['steps']} steps of batch 1 at lr "
        f"{cfg['train']['max_lr']} on {cfg['data']['num_train_scenes']} scenes, seeds {payload['seeds']}. Panoptic "
        "quality with PaSCo's rules (`voxdet_jax.instance_metrics`; PQ-things is the mean over the thing classes "
        "present, so a rare class weighs as much as cars), box AP at 3-D IoU 0.25 / 0.5. Values: mean ± std over "
        "seeds, in %. Grouping overlap 0.3 (`ops.instances.DEFAULT_OVERLAP`).",
        "",
        "## Trained models",
        "",
        "| VoxNT target | semantics | grouping | " + " | ".join(cols) + " |",
        "|---|---|---|" + "---:|" * len(cols),
    ]
    for target, rs in runs.items():
        for key, sem, meth in (
            ("offsets_predicted", "predicted", "offsets"),
            ("components_predicted", "predicted", "components"),
            ("offsets_ground_truth", "ground truth", "offsets (predicted)"),
        ):
            cells = [study.pct(_spread(rs, key, m)) for m in HEADLINE]
            cells.append(study.pct(study.spread([_car(r[key]) for r in rs])))
            lines.append(f"| {target} | {sem} | {meth} | " + " | ".join(cells) + " |")
    gt_cc = oracle["components"]
    cells = [f"{100 * gt_cc[m]:.2f}" for m in HEADLINE] + [f"{100 * _car(gt_cc):.2f}"]
    lines.append("| — | ground truth | components | " + " | ".join(cells) + " |")
    lines += ["", "Semantic quality of the same models (held-out, dataset grid 128x128x32, official rule):", ""]
    lines += ["| VoxNT target | completion IoU | mIoU | car IoU | person IoU |", "|---|---:|---:|---:|---:|"]
    for target, rs in runs.items():
        sp = {
            k: study.spread([r["semantic"][k] for r in rs]) for k in ("completion_iou", "miou", "iou_car", "iou_person")
        }
        lines.append(f"| {target} | " + " | ".join(study.pct(sp[k]) for k in sp) + " |")

    lines += ["", "## Oracles: ground-truth semantics and offsets (no model)", ""]
    lines += [
        "`shells` are the training targets (a never-observed voxel is 255, a car's inside among them, so objects are "
        "hollow), `solid` the scenes' truth with filled objects. Offsets: the VoxNT targets of either kind at the "
        "anchors.",
        "",
        "| labels | grid | grouping | " + " | ".join(cols) + " |",
        "|---|---|---|" + "---:|" * len(cols),
    ]
    grids = (("shells", "model", oracle), ("shells", "full", payload["oracle_full_grid"]))
    grids += tuple(("solid", g, payload["oracle_solid"][g]) for g in ("model", "full"))
    model_grid = "x".join(map(str, cfg["model"]["label_shape"]))
    for kind, g, orc in grids:
        name = model_grid if g == "model" else "128x128x32"
        for key, label in (("components", "components"), ("offsets_released_overlap0.3", "offsets, released"),
                           ("offsets_instance_overlap0.3", "offsets, instance-aware")):  # fmt: skip
            r = orc[key]
            cells = [f"{100 * r[m]:.2f}" for m in HEADLINE] + [f"{100 * _car(r):.2f}"]
            lines.append(f"| {kind} | {name} | {label} | " + " | ".join(cells) + " |")

    lines += ["", "## What the numbers say", ""]
    for target, rs in runs.items():
        lines.append("* " + verdict(_paired(rs, "offsets_predicted", "components_predicted"),
                                    f"With the {target} target, grouping by the offsets instead of connected components "
                                    "(predicted semantics)"))  # fmt: skip
    if len(runs) == 2:
        a, b = runs["instance"], runs["released"]
        diffs = [x["offsets_predicted"]["pq_things"] - y["offsets_predicted"]["pq_things"] for x, y in zip(a, b)]
        lines.append("* " + verdict({**study.spread(diffs), "values": diffs},
                                    "Training on the instance-aware target instead of the released one (offsets "
                                    "grouping, predicted semantics; seeds paired)"))  # fmt: skip
        rel = payload.get("identical_training", {})
        if rel:
            lines.append(
                f"  The paired runs are nearly the same run: their logged training losses differ by at most "
                f"{max(rel.values()):.1e} (relative). The regression loss reads the anchors only, the instance-aware "
                "target changes few of them (below), and an L1 loss's gradient depends only on the sign of "
                "prediction - target, which those changes seldom flip."
            )
    for grid, c in payload["anchor_target_changes"].items():
        lines.append(
            f"* On the {cfg['data']['num_train_scenes']} training scenes at {grid}, the instance-aware target differs "
            f"from the released one at {c['anchors_changed']} anchors of {c['thing_anchors']} thing anchors "
            f"({c['car_anchors_changed']} on cars): the anchors (every 4th voxel) seldom fall on a contact between "
            "two objects' runs."
        )
    for kind, g, orc in grids:
        cc, rel, ins = (orc[k] for k in ("components", "offsets_released_overlap0.3", "offsets_instance_overlap0.3"))
        lines.append(
            f"* Oracle, {kind} at the {g} grid: offsets grouping PQ-things {100 * ins['pq_things']:.2f} "
            f"(instance-aware) / {100 * rel['pq_things']:.2f} (released) vs components {100 * cc['pq_things']:.2f}; "
            f"cars {100 * _car(ins):.2f} / {100 * _car(rel):.2f} vs {100 * _car(cc):.2f}."
        )
    lines += ["", "## Grouping overlap swept (oracle, shells, model grid)", ""]
    lines += ["| offsets | overlap | " + " | ".join(cols) + " |", "|---|---:|" + "---:|" * len(cols)]
    for target in TARGETS:
        for ov in OVERLAPS:
            r = oracle[f"offsets_{target}_overlap{ov}"]
            cells = [f"{100 * r[m]:.2f}" for m in HEADLINE] + [f"{100 * _car(r):.2f}"]
            lines.append(f"| {target} | {ov} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def figure(payload: dict):
    runs = payload["runs"]
    fig, axes = study.new_figure(2, (10, 3.6))
    groups = [(t, k) for t in runs for k in ("offsets_predicted", "components_predicted", "offsets_ground_truth")]
    short = {"offsets_predicted": "offsets\npred. sem.", "components_predicted": "components\npred. sem.",
             "offsets_ground_truth": "offsets\nGT sem."}  # fmt: skip
    labels = [f"{t[:4]}.\n{short[k]}" for t, k in groups]
    for ax, metric in zip(axes, ("pq_things", "ap50")):
        for i, (t, k) in enumerate(groups):
            vals = [100 * r[k][metric] for r in runs[t]]
            ax.bar(i, sum(vals) / len(vals), color="tab:blue" if k.startswith("offsets") else "tab:gray", alpha=0.8)
            ax.scatter([i] * len(vals), vals, color="k", s=12, zorder=3)
        ref = 100 * payload["oracle"]["components"][metric]
        ax.axhline(ref, color="tab:red", ls="--", lw=1, label="components on GT semantics")
        ax.set_xticks(range(len(groups)), labels, fontsize=7)
        ax.set_title(metric.replace("_", " "))
        ax.legend(fontsize=7)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle("instances on held-out synthetic scenes (bars: mean over seeds; dots: seeds)")
    fig.tight_layout()
    return fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("phase", choices=("train", "evaluate", "all", "report"),
                   help="report: rewrite the markdown and figure from the committed JSON")  # fmt: skip
    p.add_argument("--targets", nargs="+", default=list(TARGETS), choices=TARGETS)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--steps", type=int, default=STEPS)
    p.add_argument("--out", default=None, help="results directory (default: experiments/results)")
    args = p.parse_args(argv)
    if args.phase in ("train", "all"):
        train(args.targets, args.seeds, args.steps)
    if args.phase == "report":
        out = Path(args.out) if args.out else study.RESULTS
        payload = json.loads((out / "instances.json").read_text())
        study.write_results("instances", payload, markdown(payload), figure(payload), out)
        print(markdown(payload))
    if args.phase in ("evaluate", "all"):
        evaluate(args.targets, args.seeds, args.steps, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
