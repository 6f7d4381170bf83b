"""The paper's ablation table, rows (a)-(f), at small scale on the synthetic benchmark.

Rows (:data:`voxdet_jax.configs.ABLATION_ROWS`, our reading of the paper's table):

* (a) baseline: no regression branch, no offset-guided aggregation, one plain FPN neck (no TPV / SVE);
* (b) + REG: the regression branch (VoxNT offset targets, L1 loss);
* (c) + CLS: the offset-guided aggregation in the classification branch;
* (d) + task-shared SVE: one FPN neck with TPV modules feeding both tasks;
* (e) + decoupled neck, SVE (TPV) on the classification branch only;
* (f) full VoxDet: decoupled cls/reg necks, each with SVE.

Each row trains the ``synthetic_study`` preset's model with the row's switches (800 batch-1 steps, ~2.5 min per
run on a 2-core CPU) for every seed in ``--seeds`` (the seed sets the initialisation, drop-path and point
subsampling; the train split, its order and the held-out split are the same for every run) and is scored on the
8 held-out scenes (completion IoU, mIoU over classes 1-19, official rule). Results:
``experiments/results/ablation.{json,md,png}``.

Usage: ``python experiments/ablation.py [--seeds 0 1] [--rows a b c d e f] [--steps 800]``.
Runtime: about 2.5-3 min per (row, seed) on a quiet 2-core CPU, i.e. ~30 min for the default 6 rows x 2 seeds.
"""

from __future__ import annotations

import argparse
import time

import _study as study

ROW_NAMES = {
    "a": "baseline",
    "b": "+ REG branch",
    "c": "+ CLS aggregation",
    "d": "+ task-shared SVE",
    "e": "+ decoupled SVE (CLS only)",
    "f": "+ decoupled SVE (both) = VoxDet",
}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", nargs="+", default=list(ROW_NAMES), choices=list(ROW_NAMES))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--steps", type=int, default=None, help="train steps per run (default: the preset's 800)")
    p.add_argument("--out", default=None, help="results directory (default: experiments/results)")
    args = p.parse_args(argv)
    from voxdet_jax.configs import ABLATION_ROWS

    t0 = time.time()
    study.log(f"ablation: rows {args.rows} x seeds {args.seeds}")
    rows = {}
    for row in args.rows:
        preset = f"synthetic_study_{row}"
        res = study.train_seeds(
            lambda seed, p=preset: study.study_config(model_preset=p, seed=seed, steps=args.steps),
            args.seeds,
            f"row ({row})",
        )
        rows[row] = {"name": ROW_NAMES[row], "switches": ABLATION_ROWS[row], "params": res["runs"][0]["params"], **res}
    cfg0 = study.study_config(model_preset="synthetic_study_f", steps=args.steps)
    fields = {"config": cfg0.to_dict(), "seeds": args.seeds, "rows": rows}
    return study.finish("ablation", t0, fields, markdown, lambda payload: figure(payload["rows"]), args.out)


def markdown(payload: dict) -> str:
    rows, seeds = payload["rows"], payload["seeds"]
    lines = [
        "# Ablation (paper Tab. ablation, rows a-f) on the synthetic benchmark",
        "",
        f"`{payload['command']}` — {payload['runtime_s'] / 60:.1f} min on {payload['environment']['cpu_count']} "
        f"CPU cores; model `synthetic_study` (16 channels, 64x64x8 labels), "
        f"{payload['config']['train']['steps']} batch-1 steps, {len(seeds)} seed(s) {seeds}, "
        f"{payload['config']['data']['num_val_scenes']} held-out scenes. Mean ± sample std over seeds, in %.",
        "",
        "| row | change | params | IoU | mIoU | mIoU per seed |",
        "|---|---|---:|---:|---:|---|",
    ]
    for key, r in rows.items():
        per_seed = ", ".join(f"{100 * run['miou']:.2f}" for run in r["runs"])
        lines.append(
            f"| ({key}) | {r['name']} | {r['params']:,} | {study.pct(r['completion_iou'])} | {study.pct(r['miou'])} "
            f"| {per_seed} |"
        )
    lines += ["", "Per-class IoU (%) of the large classes, mean over seeds:", ""]
    names = study.HEADLINE_CLASSES
    lines += ["| row | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for key, r in rows.items():
        vals = [100 * sum(run["per_class_iou"].get(n, 0.0) for run in r["runs"]) / len(r["runs"]) for n in names]
        lines.append(f"| ({key}) | " + " | ".join(f"{v:.1f}" for v in vals) + " |")
    lines += ["", trend_note(rows), ""]
    return "\n".join(lines)


def trend_note(rows: dict) -> str:
    """What the numbers say about the paper's trend (each row >= the previous, (f) best), computed, not assumed."""
    keys = list(rows)
    means = {k: rows[k]["miou"]["mean"] for k in keys}
    stds = {k: rows[k]["miou"]["std"] for k in keys}
    best = max(means, key=means.get)
    ups = [f"({a})->({b}) {100 * (means[b] - means[a]):+.2f}" for a, b in zip(keys, keys[1:])]
    noise = max(stds.values()) if stds else 0.0
    monotone = best == keys[-1] and all(means[b] >= means[a] for a, b in zip(keys, keys[1:]))
    gain = means[keys[-1]] - means[keys[0]]
    if rows[keys[0]]["miou"]["n"] < 2:
        verdict = "One seed only: no noise estimate, so no verdict on the paper's trend."
    elif monotone and gain > 2 * noise:
        verdict = "The runs follow the paper's trend (every addition helps, the full model is best)."
    elif monotone:
        verdict = "The means are ordered as in the paper, but the total gain is within twice the seed noise."
    elif gain > 2 * noise:
        verdict = (
            f"The full model beats the baseline by more than twice the seed noise, but the rows are not monotone "
            f"as in the paper (best row ({best}))."
        )
    else:
        verdict = "The runs do NOT follow the paper's trend here: the full model does not clearly beat the baseline."
    return (
        f"Paper trend: each row improves on the previous one and (f) is best. Measured mIoU steps: {', '.join(ups)}; "
        f"best row ({best}); the largest seed std is {100 * noise:.2f} points, so steps smaller than that are within "
        f"seed noise. {verdict} This is a 16-channel model trained for minutes on synthetic scenes, not the paper's "
        f"setting; the benchmark was not tuned to reproduce the trend."
    )


def figure(rows: dict):
    return study.seed_bars(rows, [f"({k})" for k in rows], "Ablation rows (a)-(f), synthetic benchmark", "#4c72b0")


if __name__ == "__main__":
    main()
