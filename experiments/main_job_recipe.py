"""The README main job's recipe (issue 18): what each lever buys on the 2-core CPU, measured.

Three subcommands:

* ``oracle``: the best any model on a downsampled label grid can score at the dataset's 256x256x32 grid -- the
  held-out scenes' own labels downsampled by 2 or 4 (the LMSCNet rule the training targets use) and upsampled
  back as ``predict`` writes predictions. NumPy only, seconds.
* ``steptime NAME=OVERRIDES ...``: compile time and median train-step time of ``tiny_synthetic`` variants
  (``OVERRIDES`` = ``;``-separated ``--set`` items, on one real synthetic training batch), in this process.
* ``run LABEL [--set KEY=VALUE ...]``: one ``voxdet-jax train`` of ``tiny_synthetic`` (``--no-resume``, a fresh
  process, no persistent compilation cache) in ``runs/main_job/LABEL`` under ``/usr/bin/time``: wall time and
  peak RSS of the whole command (scene generation, compilation, training, validation, report), into
  ``runs/main_job/LABEL/run.json``.
* ``report LABEL ...``: ``experiments/results/main_job_recipe.json`` (every run's settings, wall time, peak RSS,
  full-grid scores and validation curve) and ``main_job_recipe.png`` (the learning curves).

Run one at a time: the wall times are only comparable on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
RUNS = ROOT / "runs" / "main_job"
CLASSES = ("road", "sidewalk", "building", "car", "vegetation")  # the five classes (>= 40 IoU)


def _threshold_downsample(labels, f: int, fraction: float):
    """A block is its most frequent occupied class when at least ``fraction`` of its known (non-255) voxels are
    occupied, else empty (255 when none is known): the alternative to the LMSCNet rule the oracle compares."""
    import numpy as np

    X, Y, Z = labels.shape
    b = labels.reshape(X // f, f, Y // f, f, Z // f, f).transpose(0, 2, 4, 1, 3, 5).reshape(X // f, Y // f, Z // f, -1)
    known = (b != 255).sum(-1)
    counts = np.stack([(b == c).sum(-1) for c in range(20)], -1)
    occupied = counts[..., 1:].sum(-1)
    out = np.where(occupied >= np.maximum(fraction * known, 1), counts[..., 1:].argmax(-1) + 1, 0)
    return np.where(known == 0, 255, out).astype(np.uint8)


def oracle(num_scenes: int, seed: int) -> dict:
    """Full-grid scores of the held-out labels downsampled by f and upsampled back, f = 1, 2, 4: with the LMSCNet
    rule (the training targets') and with occupancy-fraction rules."""
    import numpy as np

    from voxdet_jax import metrics
    from voxdet_jax.data.labels import SEMANTIC_KITTI
    from voxdet_jax.data.lidar import downsample_labels
    from voxdet_jax.data.scene_bank import synthetic_scenes
    from voxdet_jax.train.data import VAL_SEED_OFFSET

    scenes = synthetic_scenes(seed + VAL_SEED_OFFSET, num_scenes, (256, 256, 32), desc="val")
    rules = {"lmscnet": downsample_labels, **{f"occupied>={q}": (lambda lab, f, q=q: _threshold_downsample(lab, f, q))
                                              for q in (0.25, 0.34, 0.5)}}  # fmt: skip
    out = {}
    for f in (1, 2, 4):
        for name, rule in rules.items():
            if f == 1 and name != "lmscnet":
                continue
            cm = None
            for labels, _ in scenes:
                small = rule(labels, f)
                up = small.repeat(f, 0).repeat(f, 1).repeat(f, 2)
                up = np.where(up == 255, 0, up)  # a model never predicts "unknown"
                cm = metrics.update(cm, up, labels, num_classes=20)
            s = metrics.summarize(cm, "official", SEMANTIC_KITTI.class_names)
            out[f"downsample_{f}_{name}"] = s
            cls = " ".join(f"{c} {100 * s['iou_' + c]:.1f}" for c in CLASSES)
            print(f"f={f} {name}: completion IoU {100 * s['completion_iou']:.2f} (P {100 * s['completion_precision']:.1f}"
                  f" R {100 * s['completion_recall']:.1f}) mIoU {100 * s['miou']:.2f} | {cls}")  # fmt: skip
    (RESULTS / "main_job_oracle.json").write_text(json.dumps({"num_scenes": num_scenes, "seed": seed, **out}, indent=1))
    return out


def steptime(variants: list[str], repeats: int) -> list[dict]:
    import statistics

    import jax

    from voxdet_jax.configs import apply_overrides, get_experiment
    from voxdet_jax.train import data as data_lib
    from voxdet_jax.train.loop import build_run
    from voxdet_jax.train.step import put_batch

    out = []
    for item in variants:
        name, _, spec = item.partition("=")
        overrides = [o for o in spec.split(";") if o] + ["data.num_train_scenes=2", "data.num_val_scenes=1"]
        cfg = apply_overrides(get_experiment("tiny_synthetic"), overrides)
        run = build_run(cfg)
        batch = put_batch(next(data_lib.train_iterator(cfg)), run.mesh)
        t0 = time.perf_counter()
        fn = run.train_step.lower(run.state, batch).compile()
        compile_s = time.perf_counter() - t0
        state, times = run.state, []
        for _ in range(repeats):
            t0 = time.perf_counter()
            state, m = fn(state, batch)
            jax.block_until_ready(m)
            times.append(time.perf_counter() - t0)
        rec = {"variant": name, "overrides": overrides[:-2], "compile_s": compile_s,
               "step_s": statistics.median(times[1:] or times)}  # fmt: skip
        print(json.dumps(rec), flush=True)
        out.append(rec)
    return out


def run(label: str, overrides: list[str]) -> dict:
    workdir = RUNS / label
    workdir.mkdir(parents=True, exist_ok=True)
    cmd = ["voxdet-jax", "train", "--workdir", str(workdir), "--no-resume"]
    for o in overrides:
        cmd += ["--set", o]
    timing = workdir / "time.txt"
    env = dict(os.environ)
    t0 = time.time()
    with open(workdir / "stdout.txt", "w") as out, open(workdir / "stderr.txt", "w") as err:
        rc = subprocess.call(["/usr/bin/time", "-v", "-o", str(timing), *cmd], stdout=out, stderr=err, env=env)
    wall = time.time() - t0
    text = timing.read_text()
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", text).group(1))
    rec = {"label": label, "overrides": overrides, "rc": rc, "wall_s": wall, "peak_rss_gb": rss_kb / 1e6,
           "command": " ".join(cmd), "glibc_tunables": env.get("GLIBC_TUNABLES", "")}  # fmt: skip
    stdout = (workdir / "stdout.txt").read_text()
    for name in ("eval step", "train step"):
        m = re.search(rf"compiling {name} \.\.\. done in ([\d.]+) s", stdout)
        rec[f"compile_{name.replace(' ', '_')}_s"] = float(m.group(1)) if m else None
    (workdir / "run.json").write_text(json.dumps(rec, indent=2))
    print(summary(label))
    return rec


def _val_curve(workdir: Path) -> list[dict]:
    recs = [json.loads(line) for line in (workdir / "log.jsonl").read_text().splitlines()]
    keep = ("completion_iou", "miou", *(f"iou_{c}" for c in CLASSES))
    return [{"step": r["step"], **{k: r[k] for k in keep}} for r in recs if r["kind"] == "val"]


def _train_curve(workdir: Path) -> list[dict]:
    recs = [json.loads(line) for line in (workdir / "log.jsonl").read_text().splitlines()]
    return [{"step": r["step"], "loss": r["loss"], "steps_per_s": r.get("steps_per_s")}
            for r in recs if r["kind"] == "train"]  # fmt: skip


def collect(label: str) -> dict:
    workdir = RUNS / label
    rec = json.loads((workdir / "run.json").read_text())
    m = json.loads((workdir / "metrics.json").read_text())
    end, base = m["end"], m["baseline_lidar_majority"]
    train = _train_curve(workdir)
    rates = [r["steps_per_s"] for r in train if r["steps_per_s"]]
    rec.update(
        config=json.loads((workdir / "config.json").read_text()),  # the whole experiment, whatever the preset was
        end={k: v for k, v in end.items() if k != "grid"},
        grid=end["grid"],
        baseline={k: base[k] for k in ("completion_iou", "miou")},
        steps=m["steps"],
        s_per_step=1 / (sum(rates) / len(rates)) if rates else None,
        val_curve=_val_curve(workdir),
        train_curve=train,
    )
    return rec


def summary(label: str) -> str:
    r = collect(label)
    e = r["end"]
    cls = " ".join(f"{c} {100 * e['iou_' + c]:.1f}" for c in CLASSES)
    return (f"{label}: {r['wall_s'] / 60:.1f} min, {r['peak_rss_gb']:.2f} GB, {r['s_per_step']:.2f} s/step | "
            f"IoU {100 * e['completion_iou']:.2f} mIoU {100 * e['miou']:.2f} | {cls} | baseline "
            f"{100 * r['baseline']['completion_iou']:.2f}/{100 * r['baseline']['miou']:.2f}")  # fmt: skip


def report(labels: list[str], final: str | None) -> None:
    runs = [collect(label) for label in labels]
    payload = {"runs": runs, "final": final, "python": sys.version.split()[0]}
    (RESULTS / "main_job_recipe.json").write_text(json.dumps(payload, indent=1) + "\n")
    for label in labels:
        print(summary(label))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for r in runs:
        steps = [v["step"] for v in r["val_curve"]]
        lw = 2.5 if r["label"] == final else 1.0
        axes[0].plot(steps, [100 * v["miou"] for v in r["val_curve"]], marker="o", lw=lw, label=r["label"])
        axes[1].plot(steps, [100 * v["completion_iou"] for v in r["val_curve"]], marker="o", lw=lw)
    axes[0].set(xlabel="step", ylabel="held-out mIoU (%) at 256x256x32", title="mIoU")
    axes[1].set(xlabel="step", ylabel="held-out completion IoU (%)", title="completion IoU")
    axes[0].axhline(25, color="gray", ls=":")
    axes[1].axhline(70, color="gray", ls=":")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / "main_job_recipe.png", dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    o = sub.add_parser("oracle")
    o.add_argument("--scenes", type=int, default=4)
    o.add_argument("--seed", type=int, default=0)
    t = sub.add_parser("steptime")
    t.add_argument("variants", nargs="+")
    t.add_argument("--repeats", type=int, default=6)
    r = sub.add_parser("run")
    r.add_argument("label")
    r.add_argument("--set", dest="overrides", action="append", default=[])
    s = sub.add_parser("report")
    s.add_argument("labels", nargs="+")
    s.add_argument("--final", default=None)
    args = p.parse_args()
    if args.cmd == "oracle":
        oracle(args.scenes, args.seed)
    elif args.cmd == "steptime":
        steptime(args.variants, args.repeats)
    elif args.cmd == "run":
        run(args.label, args.overrides)
    else:
        report(args.labels, args.final)


if __name__ == "__main__":
    main()
