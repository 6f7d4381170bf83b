"""``official`` vs ``paper`` fidelity of the aggregation sampler and of the regression loss, trained the same way.

The released code departs from the paper in two places that change what is learned (spec
``official_voxdet.md`` §10):

* the **sampler** of the offset-guided aggregation: ``official`` reproduces the released ``generate_grid`` +
  ``grid_sample(align_corners=False)`` (grid axes swapped, (N-1) rescale: the samples do not move along the
  direction each offset channel names), ``paper`` moves each direction along its own axis by its offset;
* the **regression loss**: ``official`` is the released L1 whose mask is never applied (ignored voxels count,
  divided by ``2 N_valid``), ``paper`` the mean over valid voxels and channels.

Trains the full model (``synthetic_study`` preset, ablation row f) for the four combinations and every seed in
``--seeds``, on the same train split, scored on the same 8 held-out scenes. Results:
``experiments/results/fidelity.{json,md,png}``.

The ``official/official`` combination is ablation row (f), and the ``paper sampler`` runs are the paper-sampler
alpha sweep's: the studies share their runs (``runs/studies``, :mod:`_study`), so a run trained by one is reused
by the others.

Usage: ``python experiments/fidelity.py [--seeds 0 1 2 3] [--combos ...] [--steps N] [--jobs 2]``.
Runtime: ~4 min per (combination, seed) not trained before on the 2-core CPU (two side by side with
``--jobs 2``).
"""

from __future__ import annotations

import argparse
import time

import _study as study

COMBOS = {
    "official/official": ("official", "official"),
    "paper sampler": ("paper", "official"),
    "paper loss": ("official", "paper"),
    "paper/paper": ("paper", "paper"),
}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", nargs="+", type=int, default=list(study.SEEDS))
    p.add_argument("--combos", nargs="+", default=list(COMBOS), choices=list(COMBOS))
    p.add_argument("--steps", type=int, default=None, help="train steps per run (default: the preset's)")
    p.add_argument("--jobs", type=int, default=1, help="trainings side by side, one core each (default 1)")
    p.add_argument("--out", default=None, help="results directory (default: experiments/results)")
    p.add_argument("--report", action="store_true", help="only rewrite the markdown and figure from the JSON")
    args = p.parse_args(argv)
    if args.report:
        return study.report("fidelity", markdown, lambda payload: figure(payload["results"]), args.out)
    if "official/official" not in args.combos:
        p.error("--combos must include official/official, the reference every variant is compared with")

    t0 = time.time()
    keys = [(name, seed) for name in args.combos for seed in args.seeds]
    results = dict(zip(keys, study.run_all([config(name, seed, args.steps) for name, seed in keys], args.jobs)))
    combos = {}
    for name in args.combos:
        sampler, loss = COMBOS[name]
        runs = [{"seed": seed, **results[name, seed]} for seed in args.seeds]
        for r in runs:
            study.log(f"{name} seed {r['seed']}: IoU {100 * r['completion_iou']:.2f} mIoU {100 * r['miou']:.2f}")
        combos[name] = {"sampler": sampler, "loss_fidelity": loss, **study.summarize_runs(runs)}
    fields = {
        "config": study.study_config(model_preset="synthetic_study_f", steps=args.steps).to_dict(),
        "seeds": args.seeds,
        "results": combos,
    }
    return study.finish("fidelity", t0, fields, markdown, lambda payload: figure(payload["results"]), args.out)


def config(name: str, seed: int, steps: int | None):
    """The full model (ablation row f) with combination ``name``'s sampler and regression loss."""
    sampler, loss = COMBOS[name]
    return study.study_config(
        model_preset="synthetic_study_f",
        seed=seed,
        steps=steps,
        overrides=[f"model.sampler={sampler}", f"train.loss_fidelity={loss}"],
    )


def markdown(payload: dict) -> str:
    res = payload["results"]
    cfg = payload["config"]
    lines = [
        "# Fidelity: the released (`official`) vs the paper's sampler and regression loss",
        "",
        f"`{payload['command']}` — {payload['runtime_s'] / 60:.1f} min on {payload['environment']['cpu_count']} CPU "
        f"cores (runs shared with `ablation.py` and `alpha_sweep.py`); full model (`synthetic_study`, row f), "
        f"{cfg['train']['steps']} batch-1 steps at max lr {cfg['train']['max_lr']:g}, seed(s) {payload['seeds']}, "
        f"{cfg['data']['num_val_scenes']} held-out scenes, scored at the dataset's grid. In %: mean ± standard error "
        "over seeds (std: the seeds' sample standard deviation).",
        "",
        "| variant | sampler | regression loss | IoU | mIoU | std | mIoU per seed |",
        "|---|---|---|---:|---:|---:|---|",
    ]
    for name, r in res.items():
        per_seed = ", ".join(f"{100 * run['miou']:.2f}" for run in r["runs"])
        src = " (= ablation row f)" if name == "official/official" else ""
        lines.append(
            f"| {name}{src} | {r['sampler']} | {r['loss_fidelity']} | {study.pct(r['completion_iou'], 'se')} | "
            f"{study.pct(r['miou'], 'se')} | {100 * r['miou']['std']:.2f} | {per_seed} |"
        )
    lines += ["", note(res), ""]
    return "\n".join(lines)


def note(res: dict) -> str:
    """Each variant against the released behaviour: mIoU difference ± standard error and its verdict."""
    if "official/official" not in res:
        return ""
    ref = res["official/official"]["miou"]
    parts = []
    for name, r in res.items():
        if name == "official/official":
            continue
        d = study.difference(ref, r["miou"])
        word = {
            "holds": "better than the released behaviour",
            "contradicted": "worse than the released behaviour",
            "not resolved": "no difference resolved",
            "one seed": "one seed: no noise estimate, no verdict",
        }[d["verdict"]]
        parts.append(f"{name} {study.pts(d)} ({word})")
    return (
        "mIoU relative to the released behaviour (a difference counts beyond twice its standard error): "
        + "; ".join(parts)
        + ". The paper reports its numbers with the released code, i.e. the official variant; nothing here was "
        "tuned to favour either."
    )


def figure(res: dict):
    return study.seed_bars(res, list(res), "official vs paper fidelity", "#55a868", curves=True)


if __name__ == "__main__":
    main()
