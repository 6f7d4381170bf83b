"""The paper's ablation table, rows (a)-(f), at small scale on the synthetic benchmark.

Rows (:data:`voxdet_jax.configs.ABLATION_ROWS`, our reading of the paper's table):

* (a) baseline: no regression branch, no offset-guided aggregation, one plain FPN neck (no TPV / SVE);
* (b) + REG: the regression branch (VoxNT offset targets, L1 loss);
* (c) + CLS: the offset-guided aggregation in the classification branch;
* (d) + task-shared SVE: one FPN neck with TPV modules feeding both tasks;
* (e) + decoupled neck, SVE (TPV) on the classification branch only;
* (f) full VoxDet: decoupled cls/reg necks, each with SVE.

Each row trains the ``synthetic_study`` preset's model with the row's switches (1000 batch-1 steps at max lr
8e-3) for every seed in ``--seeds`` (the seed sets the initialisation, drop-path and point subsampling; the train
split, its order and the held-out split are the same for every run) and is scored on the 8 held-out scenes
(completion IoU, mIoU over classes 1-19, official rule, at the dataset's 256x256x32 grid). A claim of the paper
("(f) beats (a)", "each addition helps") holds when its mIoU difference exceeds twice its standard error over
seeds; the markdown says which hold, which are contradicted and which this scale cannot resolve. Runs are kept in
``runs/studies`` and shared with ``alpha_sweep.py`` and ``fidelity.py`` (:mod:`_study`). Results:
``experiments/results/ablation.{json,md,png}``.

Usage: ``python experiments/ablation.py [--seeds 0 1 2 3] [--rows a b c d e f] [--steps N] [--jobs 2]``.
Runtime: ~5 min per (row, seed) on one core; ``--jobs 2`` trains two side by side on the 2-core CPU, so the
default 6 rows x 4 seeds take ~1 h wall (~2 CPU-hours).
"""

from __future__ import annotations

import argparse
import math
import statistics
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
    from voxdet_jax.commands._common import add_override_argument

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", nargs="+", default=list(ROW_NAMES), choices=list(ROW_NAMES))
    p.add_argument("--seeds", nargs="+", type=int, default=list(study.SEEDS))
    p.add_argument("--steps", type=int, default=None, help="train steps per run (default: the preset's)")
    add_override_argument(p, "a config override for every run, as `voxdet-jax train --set` (repeatable)")
    p.add_argument("--name", default="ablation", help="results file name (default: ablation)")
    p.add_argument("--out", default=None, help="results directory (default: experiments/results)")
    p.add_argument("--report", action="store_true", help="only rewrite the markdown and figure from the JSON")
    p.add_argument("--jobs", type=int, default=1, help="trainings side by side, one core each (default 1)")
    args = p.parse_args(argv)
    if args.report:
        return study.report(args.name, markdown, lambda payload: figure(payload["rows"]), args.out)
    from voxdet_jax.configs import ABLATION_ROWS

    t0 = time.time()
    study.log(f"ablation: rows {args.rows} x seeds {args.seeds}")
    keys = [(row, seed) for row in args.rows for seed in args.seeds]
    configs = [
        study.study_config(model_preset=f"synthetic_study_{r}", seed=s, steps=args.steps, overrides=args.overrides)
        for r, s in keys
    ]
    results = dict(zip(keys, study.run_all(configs, args.jobs)))
    rows = {}
    for row in args.rows:
        runs = [{"seed": seed, **results[row, seed]} for seed in args.seeds]
        for r in runs:
            study.log(f"row ({row}) seed {r['seed']}: IoU {100 * r['completion_iou']:.2f} mIoU {100 * r['miou']:.2f}")
        res = study.summarize_runs(runs)
        rows[row] = {"name": ROW_NAMES[row], "switches": ABLATION_ROWS[row], "params": runs[0]["params"], **res}
    cfg0 = study.study_config(model_preset="synthetic_study_f", steps=args.steps, overrides=args.overrides)
    cpu_hours = study.cpu_hours([run for r in rows.values() for run in r["runs"]], args.jobs)
    fields = {
        "config": cfg0.to_dict(),
        "overrides": args.overrides,
        "seeds": args.seeds,
        "rows": rows,
        "cpu_hours": cpu_hours,
        "jobs": args.jobs,
    }
    return study.finish(args.name, t0, fields, markdown, lambda payload: figure(payload["rows"]), args.out)


STEPS = {
    "b": "the regression branch helps ((a) -> (b))",
    "c": "the offset-guided aggregation helps ((b) -> (c))",
    "d": "a task-shared SVE helps ((c) -> (d))",
    "e": "decoupling the SVE (on the CLS branch) helps ((d) -> (e))",
    "f": "SVE on both decoupled branches helps ((e) -> (f))",
}


def markdown(payload: dict) -> str:
    rows, seeds = payload["rows"], payload["seeds"]
    cfg = payload["config"]
    lines = [
        "# Ablation (paper Tab. ablation, rows a-f) on the synthetic benchmark",
        "",
        f"`{payload['command']}` — {payload['runtime_s'] / 60:.1f} min wall on "
        f"{payload['environment']['cpu_count']} CPU cores ({payload.get('cpu_hours', float('nan')):.2f} CPU-h of "
        f"training); model `synthetic_study` (16 channels, 64x64x8 labels), {cfg['train']['steps']} batch-1 steps "
        f"at max lr {cfg['train']['max_lr']:g}, {len(seeds)} seed(s) {seeds}, {cfg['data']['num_train_scenes']} "
        f"training and {cfg['data']['num_val_scenes']} held-out scenes, scored at the dataset's grid with the "
        "official rule. In %: mean ± standard error over seeds (std: the seeds' sample standard deviation).",
        "",
        "| row | change | params | IoU | mIoU | std | mIoU per seed | car IoU per seed |",
        "|---|---|---:|---:|---:|---:|---|---|",
    ]
    for key, r in rows.items():
        per_seed = ", ".join(f"{100 * run['miou']:.2f}" for run in r["runs"])
        car = ", ".join(f"{100 * run['per_class_iou'].get('car', 0.0):.1f}" for run in r["runs"])
        lines.append(
            f"| ({key}) | {r['name']} | {r['params']:,} | {study.pct(r['completion_iou'], 'se')} | "
            f"{study.pct(r['miou'], 'se')} | {100 * r['miou']['std']:.2f} | {per_seed} | {car} |"
        )
    lines += ["", "Per-class IoU (%) of the large classes, mean over seeds:", ""]
    names = study.HEADLINE_CLASSES
    lines += ["| row | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for key, r in rows.items():
        vals = [100 * sum(run["per_class_iou"].get(n, 0.0) for run in r["runs"]) / len(r["runs"]) for n in names]
        lines.append(f"| ({key}) | " + " | ".join(f"{v:.1f}" for v in vals) + " |")
    lines += ["", trend_note(rows), ""]
    return "\n".join(lines)


def claims(rows: dict) -> list[tuple[str, dict]]:
    """The paper's claims this table tests, each with its measured difference (``_study.difference``)."""
    keys = list(rows)
    out = []
    if keys[0] == "a" and keys[-1] == "f":
        out.append(
            ("the full model (f) beats the baseline (a)", study.difference(rows["a"]["miou"], rows["f"]["miou"]))
        )
    for a, b in zip(keys, keys[1:]):
        if b in STEPS and a == chr(ord(b) - 1):
            out.append((STEPS[b], study.difference(rows[a]["miou"], rows[b]["miou"])))
    if "f" in rows:
        for k in keys:
            if k not in ("f", "a", "e"):  # (e) -> (f) and (a) -> (f) are claims above
                out.append((f"(f) beats ({k})", study.difference(rows[k]["miou"], rows["f"]["miou"])))
    return out


def target_gap(t: dict, rows: dict) -> str:
    """Why the resolution target is missed, and the seeds a 1-point mIoU difference would need at this spread."""
    n = min(r["miou"]["n"] for r in rows.values())
    pooled = statistics.fmean(r["miou"]["std"] ** 2 for r in rows.values())  # the rows' pooled seed variance
    need_1pt = math.ceil(8 * pooled / 0.01**2)  # 2 * sqrt(2 * var / n) <= 1 point
    seconds = [run.get("train_seconds", 0.0) for r in rows.values() for run in r["runs"]]
    cost = need_1pt * len(rows) * statistics.fmean(seconds) / 3600
    tail = (
        f" At the rows' pooled seed std ({100 * pooled**0.5:.2f} points), telling two rows 1 mIoU point apart "
        f"(the difference beyond twice its standard error) needs about {need_1pt} seeds per row, ~{cost:.0f} "
        f"CPU-hours for these {len(rows)} rows."
    )
    if t["gain"] <= 0:
        return "the measured gain is not positive, so there is no gain for the target to resolve." + tail
    need = math.ceil(n * (t["largest_se"] / t["limit"]) ** 2)
    return f"at this seed spread, about {need} seeds per row would meet it ({n} were run)." + tail


def trend_note(rows: dict) -> str:
    """Which of the paper's claims hold at this scale, from the numbers (a claim holds when its mIoU difference
    exceeds twice its standard error, is contradicted below minus twice it, else is not resolved)."""
    keys = list(rows)
    if rows[keys[0]]["miou"]["n"] < 2:
        return "One seed only: no noise estimate, so no verdict on the paper's claims."
    lines = [
        "The paper's claims, mIoU difference ± its standard error (points); a claim **holds** when the difference "
        "exceeds twice its standard error, is **contradicted** below minus twice it, else is **not resolved**:",
        "",
    ]
    tally = {}
    for text, d in claims(rows):
        lines.append(f"- {text}: {study.pts(d)} -> **{d['verdict']}**")
        tally.setdefault(d["verdict"], []).append(text)
    if "a" in rows and "f" in rows:
        d = study.difference(rows["a"]["completion_iou"], rows["f"]["completion_iou"])
        lines.append(
            f"- (geometry) the full model's completion IoU beats the baseline's: {study.pts(d)} -> **{d['verdict']}**"
        )
    if "a" in rows and "f" in rows:
        t = study.se_target(rows, "a", "f")
        lines += [
            "",
            f"Resolution target (issue 18): every row's standard error <= 1/3 of the full model's gain over (a) "
            f"({100 * t['gain']:.2f} / 3 = {100 * t['limit']:.2f} points). Largest standard error: "
            f"{100 * t['largest_se']:.2f} (row ({t['row']})) -> target **{'met' if t['met'] else 'not met'}**"
            + ("." if t["met"] else f": {target_gap(t, rows)}"),
        ]
    best = max(keys, key=lambda k: rows[k]["miou"]["mean"])
    lines += [
        "",
        f"Best mean row: ({best}). Of {sum(map(len, tally.values()))} claims, "
        + ", ".join(f"{len(v)} {k}" for k, v in sorted(tally.items()))
        + ". This is a 16-channel model trained for minutes on synthetic street scenes, not the paper's setting; "
        "nothing here was tuned to reproduce the paper's trend.",
    ]
    return "\n".join(lines)


def figure(rows: dict):
    return study.seed_bars(
        rows, [f"({k})" for k in rows], "Ablation rows (a)-(f), synthetic benchmark", "#4c72b0", curves=True
    )


if __name__ == "__main__":
    main()
