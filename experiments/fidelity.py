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

The ``official/official`` combination is ablation row (f): when ``experiments/results/ablation.json`` holds that
row with the same config and seeds, its runs are reused (marked in the table; ``--no-reuse`` retrains them).

Usage: ``python experiments/fidelity.py [--seeds 0 1] [--steps 800] [--no-reuse]``.
Runtime: ~3 min per (combination, seed) on a quiet 2-core CPU: ~20-25 min for the default 4 x 2; ``--seeds 0``
with row (f) reused is 3 runs, its differences judged against row (f)'s seed spread.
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
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--combos", nargs="+", default=list(COMBOS), choices=list(COMBOS))
    p.add_argument("--steps", type=int, default=None, help="train steps per run (default: the preset's 800)")
    p.add_argument("--out", default=None, help="results directory (default: experiments/results)")
    p.add_argument(
        "--no-reuse", action="store_true", help="train official/official even if ablation.json holds row (f)"
    )
    args = p.parse_args(argv)

    t0 = time.time()
    results = {}
    reused = reuse_ablation_row_f(args)
    for name in args.combos:
        sampler, loss = COMBOS[name]
        if name == "official/official" and reused is not None:
            results[name] = reused
            study.log(f"{name}: taken from {reused['source']} (same config and seeds)")
            continue
        overrides = [f"model.sampler={sampler}", f"train.loss_fidelity={loss}"]
        res = study.train_seeds(
            lambda seed, o=overrides: study.study_config(
                model_preset="synthetic_study_f", seed=seed, steps=args.steps, overrides=o
            ),
            args.seeds,
            f"{name} (sampler {sampler}, loss {loss})",
        )
        results[name] = {"sampler": sampler, "loss_fidelity": loss, **res}
    fields = {
        "config": study.study_config(model_preset="synthetic_study_f", steps=args.steps).to_dict(),
        "seeds": args.seeds,
        "results": results,
    }
    return study.finish("fidelity", t0, fields, markdown, lambda payload: figure(payload["results"]), args.out)


def reuse_ablation_row_f(args) -> dict | None:
    """The released-fidelity runs from ``ablation.json`` when they are the same config and seeds, else ``None``.

    Row (f) of the ablation IS the ``official/official`` combination (``synthetic_study_f``, default sampler and
    loss), trained by the same code; training on CPU is deterministic, so rerunning it would only cost time.
    """
    if args.no_reuse:
        return None
    path = study.RESULTS / "ablation.json" if args.out is None else None
    if path is None or not path.exists():
        return None
    import json

    ab = json.loads(path.read_text())
    row = ab.get("rows", {}).get("f")
    # compared as configs (files of earlier releases spell some keys differently, see ExperimentConfig.from_dict)
    from voxdet_jax.configs import ExperimentConfig

    want = study.study_config(model_preset="synthetic_study_f", steps=args.steps)
    try:
        got = ExperimentConfig.from_dict(ab.get("config", {}))
    except ValueError:
        got = None
    if row is None or got != want or not set(args.seeds) <= set(ab.get("seeds", [])):
        return None
    runs = [r for r in row["runs"] if r["seed"] in args.seeds]
    return {
        "sampler": "official",
        "loss_fidelity": "official",
        "completion_iou": study.spread([r["completion_iou"] for r in runs]),
        "miou": study.spread([r["miou"] for r in runs]),
        "runs": runs,
        "source": "experiments/results/ablation.json row (f)",
        # the seed spread of row (f) over all its seeds: a noise reference when this study runs one seed
        "ablation_miou_spread": row["miou"],
    }


def markdown(payload: dict) -> str:
    res = payload["results"]
    lines = [
        "# Fidelity: the released (`official`) vs the paper's sampler and regression loss",
        "",
        f"`{payload['command']}` — {payload['runtime_s'] / 60:.1f} min on {payload['environment']['cpu_count']} CPU "
        f"cores; full model (`synthetic_study`, row f), {payload['config']['train']['steps']} batch-1 steps, "
        f"seed(s) {payload['seeds']}, {payload['config']['data']['num_val_scenes']} held-out scenes. "
        "Mean ± sample std over seeds, in %.",
        "",
        "| variant | sampler | regression loss | IoU | mIoU | mIoU per seed |",
        "|---|---|---|---:|---:|---|",
    ]
    for name, r in res.items():
        per_seed = ", ".join(f"{100 * run['miou']:.2f}" for run in r["runs"])
        src = " (ablation row f)" if "source" in r else ""
        lines.append(
            f"| {name}{src} | {r['sampler']} | {r['loss_fidelity']} | {study.pct(r['completion_iou'])} | "
            f"{study.pct(r['miou'])} | {per_seed} |"
        )
    lines += ["", note(res), ""]
    return "\n".join(lines)


def note(res: dict) -> str:
    if "official/official" not in res:
        return ""
    ref = res["official/official"]
    base = ref["miou"]["mean"]
    noise = max(r["miou"]["std"] for r in res.values())
    spread = ref.get("ablation_miou_spread")
    if len(ref["runs"]) < 2 and spread is not None and spread["n"] > 1:
        noise = spread["std"]  # one seed here: the full model's seed spread measured by the ablation
    parts = []
    for name, r in res.items():
        if name == "official/official":
            continue
        d = r["miou"]["mean"] - base
        if len(r["runs"]) < 2 and not (spread is not None and spread["n"] > 1):
            parts.append(f"{name} {100 * d:+.2f} (one seed: no noise estimate)")
            continue
        tag = "beyond" if abs(d) > 2 * noise else "within"
        what = "the seed std of the full model (ablation row f)" if len(r["runs"]) < 2 else "the largest seed std"
        parts.append(f"{name} {100 * d:+.2f} ({tag} twice {what}, {100 * noise:.2f})")
    return (
        "mIoU relative to the released behaviour: "
        + "; ".join(parts)
        + ". The paper reports its numbers with the released code, i.e. the official variant; nothing here was "
        "tuned to favour either."
    )


def figure(res: dict):
    return study.seed_bars(res, list(res), "official vs paper fidelity", "#55a868")


if __name__ == "__main__":
    main()
