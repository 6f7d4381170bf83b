"""The paper's aggregation analysis: scale the regressed offsets by alpha at evaluation.

The offset-guided aggregation of the classification branch samples features at the instance boundaries the
regression branch predicts. Scaling those offsets by ``alpha`` at evaluation only (``VoxDetLiDAR(...,
offset_scale=alpha)``; the returned offsets and the training are untouched) moves the samples: ``alpha = 0``
samples at the voxel itself, ``alpha = 1`` at the regressed boundaries (what the model was trained with),
``alpha > 1`` beyond them. The paper argues that the regressed positions carry the useful instance context, so
scores should peak near ``alpha = 1``.

Trains the full model (row (f) of the ablation, ``synthetic_study`` preset) with each sampler in ``--samplers``
(``official``: the released ``generate_grid`` + ``grid_sample``; ``paper``: each direction moved along its own
axis, spec §10) for each seed in ``--seeds``, then evaluates every alpha on the held-out scenes with one jitted
evaluation (alpha is a traced scalar, no recompilation). The runs are the studies' shared runs
(``runs/studies``, :mod:`_study`): the official sampler's are ablation row (f)'s, the paper sampler's the
sampler comparison's (``fidelity.py``), so after those two studies this one only evaluates.
Results: ``experiments/results/alpha_sweep.{json,md,png}``.

Usage: ``python experiments/alpha_sweep.py [--seeds 0 1 2 3] [--samplers official paper] [--alphas 0 0.5 1 2]
[--jobs 2]``. Runtime: one training per (sampler, seed) not trained before (~4 min, see ``ablation.py``), plus
~10 s per alpha and seed.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _study as study
import numpy as np

ALPHAS = (0.0, 0.25, 0.5, 0.8, 1.0, 1.5, 2.0)
SAMPLERS = ("official", "paper")


def scores_at_offset_scales(cfg, workdir: Path, alphas) -> list[dict]:
    """Restore the latest checkpoint of ``workdir`` and score the held-out split at every ``alpha``."""
    import jax
    import jax.numpy as jnp

    from voxdet_jax import metrics
    from voxdet_jax.data import labels as label_tables
    from voxdet_jax.train import data as data_lib
    from voxdet_jax.train import loop
    from voxdet_jax.train.state import merge_model
    from voxdet_jax.train.step import put_batch, upsample_prediction

    run, meta, _ = loop.restore_from_workdir(workdir, "latest")
    state = run.state
    num_classes = cfg.model.num_classes

    @jax.jit
    def confusion(state, batch, alpha):
        model = merge_model(run.defs, state, train=False)
        out = model(batch["points"], batch["grid_ind"], batch["point_mask"], offset_scale=alpha)
        pred = jnp.argmax(out["logits"], axis=-1)
        target = batch.get("labels_full", batch["labels"])  # the dataset's grid, as train / evaluate score
        return metrics.confusion_matrix(upsample_prediction(pred, target.shape), target, num_classes)

    batches = [put_batch(b, run.mesh) for b in data_lib.val_batches(cfg)]
    names = label_tables.get_labelset(data_lib.labelset_name(cfg)).class_names
    out = []
    for alpha in alphas:
        cm = np.zeros((num_classes, num_classes), np.int64)
        for b in batches:
            cm += np.asarray(confusion(state, b, jnp.float32(alpha)), np.int64)
        s = metrics.summarize(cm, "official", names)
        out.append({"alpha": float(alpha), "completion_iou": s["completion_iou"], "miou": s["miou"]})
        study.log(
            f"  step {meta['step']} alpha {alpha:g}: IoU {100 * s['completion_iou']:.2f} mIoU {100 * s['miou']:.2f}"
        )
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", nargs="+", type=int, default=list(study.SEEDS))
    p.add_argument("--samplers", nargs="+", default=list(SAMPLERS), choices=list(SAMPLERS))
    p.add_argument("--alphas", nargs="+", type=float, default=list(ALPHAS))
    p.add_argument("--steps", type=int, default=None, help="train steps per run (default: the preset's)")
    p.add_argument("--jobs", type=int, default=1, help="trainings side by side, one core each (default 1)")
    p.add_argument("--out", default=None, help="results directory (default: experiments/results)")
    p.add_argument("--report", action="store_true", help="only rewrite the markdown and figure from the JSON")
    args = p.parse_args(argv)
    if args.report:
        return study.report("alpha_sweep", markdown, figure, args.out)
    if any(a < 0 for a in args.alphas):
        p.error(f"--alphas must be >= 0, got {args.alphas}")

    t0 = time.time()
    keys = [(sampler, seed) for sampler in args.samplers for seed in args.seeds]
    configs = [config(sampler, seed, args.steps) for sampler, seed in keys]
    study.run_all(configs, args.jobs)
    study.use_compilation_cache()
    samplers = {}
    for sampler in args.samplers:
        per_seed = {}
        for seed in args.seeds:
            cfg = config(sampler, seed, args.steps)
            study.log(f"{sampler} sampler, seed {seed}: evaluating at alphas {args.alphas}")
            per_seed[seed] = scores_at_offset_scales(cfg, study.run_dir(cfg), args.alphas)
        summary = []
        for i, alpha in enumerate(args.alphas):
            summary.append(
                {
                    "alpha": alpha,
                    "completion_iou": study.spread([per_seed[s][i]["completion_iou"] for s in args.seeds]),
                    "miou": study.spread([per_seed[s][i]["miou"] for s in args.seeds]),
                }
            )
        samplers[sampler] = {"per_seed": {str(k): v for k, v in per_seed.items()}, "summary": summary}
    fields = {
        "config": study.study_config(model_preset="synthetic_study_f", steps=args.steps).to_dict(),
        "seeds": args.seeds,
        "samplers": samplers,
    }
    return study.finish("alpha_sweep", t0, fields, markdown, figure, args.out)


def config(sampler: str, seed: int, steps: int | None):
    """The full model (ablation row f) with ``sampler``: the same config (and run) as the ablation's and
    the sampler comparison's."""
    return study.study_config(
        model_preset="synthetic_study_f", seed=seed, steps=steps, overrides=[f"model.sampler={sampler}"]
    )


def markdown(payload: dict) -> str:
    cfg = payload["config"]
    lines = [
        "# Alpha sweep: regressed offsets scaled by alpha at evaluation",
        "",
        f"`{payload['command']}` — {payload['runtime_s'] / 60:.1f} min on {payload['environment']['cpu_count']} CPU "
        f"cores (training runs shared with `ablation.py` and `fidelity.py`); full model (ablation row f, "
        f"`synthetic_study`), {cfg['train']['steps']} batch-1 steps at max lr {cfg['train']['max_lr']:g}, seed(s) "
        f"{payload['seeds']}, {cfg['data']['num_val_scenes']} held-out scenes, scored at the dataset's grid. In %: "
        "mean ± standard error over seeds; the differences to alpha = 1 are paired (each seed's model evaluated at "
        "both alphas).",
        "",
    ]
    names = list(payload["samplers"])
    lines += ["| alpha | " + " | ".join(f"{n} sampler: IoU | mIoU | mIoU - mIoU(alpha=1)" for n in names) + " |"]
    lines += ["|---:|" + "---:|---:|---:|" * len(names)]
    alphas = [r["alpha"] for r in payload["samplers"][names[0]]["summary"]]
    for i, alpha in enumerate(alphas):
        cells = []
        for n in names:
            r = payload["samplers"][n]["summary"][i]
            d = paired_to_one(payload["samplers"][n], alpha)
            cells += [study.pct(r["completion_iou"], "se"), study.pct(r["miou"], "se"), study.pts(d) if d else "-"]
        lines.append(f"| {alpha:g} | " + " | ".join(cells) + " |")
    lines.append("")
    for n in names:
        lines += [f"**{n} sampler.** " + trend_note(payload["samplers"][n]), ""]
    return "\n".join(lines)


def paired_to_one(res: dict, alpha: float) -> dict | None:
    """``mIoU(alpha) - mIoU(1)`` paired over seeds (``None`` at alpha = 1 or when 1 was not evaluated)."""
    alphas = [r["alpha"] for r in res["summary"]]
    if alpha == 1.0 or 1.0 not in alphas:
        return None
    i, j = alphas.index(1.0), alphas.index(alpha)
    seeds = list(res["per_seed"])
    return study.paired_difference(
        [res["per_seed"][s][i]["miou"] for s in seeds], [res["per_seed"][s][j]["miou"] for s in seeds]
    )


def trend_note(res: dict) -> str:
    """The paper's claim -- sampling at the regressed positions (alpha = 1) beats the voxel itself (alpha = 0)
    and the optimum is near 1 -- judged from paired differences (holds beyond twice their standard error)."""
    summary = res["summary"]
    mious = {r["alpha"]: r["miou"]["mean"] for r in summary}
    best = max(mious, key=mious.get)
    text = f"Best mean mIoU at alpha = {best:g}."
    if summary[0]["miou"]["n"] < 2:
        return text + " One seed only: no noise estimate, so no verdict on the paper's claim."
    if 1.0 not in mious:
        return text
    if 0.0 in mious:
        d0 = paired_to_one(res, 0.0)
        d0 = {**d0, "diff": -d0["diff"], "verdict": study.verdict(-d0["diff"], d0["se"], 2)}
        text += f" alpha = 1 vs alpha = 0 (no offset guidance at test time): {study.pts(d0)} points, paired"
        text += {
            "holds": ": sampling at the regressed positions helps, as the paper claims.",
            "contradicted": ": sampling at the voxel itself is better, against the paper's claim.",
            "not resolved": ": within twice its standard error, the claim is not resolved at this scale.",
        }[d0["verdict"]]
    beaten = [a for a in mious if a != 1.0 and paired_to_one(res, a)["verdict"] == "holds"]
    if beaten:
        text += f" alpha = {', '.join(f'{a:g}' for a in beaten)} beat(s) alpha = 1 beyond twice the standard error:"
        text += " the optimum is not at the trained scale."
    else:
        text += " No alpha beats alpha = 1 beyond twice the standard error (consistent with an optimum near 1)."
    return text + " The benchmark was not tuned to reproduce the paper."


def figure(payload: dict):
    names = list(payload["samplers"])
    fig, axes = study.new_figure(2, (10, 3.6))
    for ax, metric, title in zip(axes, ("completion_iou", "miou"), ("completion IoU (%)", "mIoU (%)")):
        for n, color in zip(names, ("#4c72b0", "#dd8452")):
            res = payload["samplers"][n]
            alphas = [r["alpha"] for r in res["summary"]]
            for rows in res["per_seed"].values():
                ax.plot(alphas, [100 * r[metric] for r in rows], "-", color=color, alpha=0.25, lw=1)
            ax.errorbar(
                alphas,
                [100 * r[metric]["mean"] for r in res["summary"]],
                yerr=[100 * r[metric].get("se", 0.0) for r in res["summary"]],
                fmt="o-",
                color=color,
                lw=2,
                capsize=3,
                label=f"{n} sampler (mean ± SE)",
            )
        ax.axvline(1.0, color="grey", ls=":", lw=1)
        ax.set_xlabel("alpha (offset scale at evaluation)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle("Offset-guided aggregation: sampling at alpha x the regressed offsets (thin: seeds)")
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
