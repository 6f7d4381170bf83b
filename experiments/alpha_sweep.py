"""The paper's aggregation analysis: scale the regressed offsets by alpha at evaluation.

The offset-guided aggregation of the classification branch samples features at the instance boundaries the
regression branch predicts. Scaling those offsets by ``alpha`` at evaluation only (``VoxDetLiDAR(...,
offset_scale=alpha)``; the returned offsets and the training are untouched) moves the samples: ``alpha = 0``
samples at the voxel itself, ``alpha = 1`` at the regressed boundaries (what the model was trained with),
``alpha > 1`` beyond them. The paper argues that the regressed positions carry the useful instance context, so
scores should peak near ``alpha = 1``.

Trains the full model (row (f) of the ablation, ``synthetic_study`` preset) for each seed in ``--seeds``, then
evaluates every alpha on the 8 held-out scenes with one jitted evaluation (alpha is a traced scalar, no
recompilation). ``--workdir DIR`` keeps the trained runs in ``DIR/seed<k>`` and reuses finished ones.
Results: ``experiments/results/alpha_sweep.{json,md,png}``.

Usage: ``python experiments/alpha_sweep.py [--seeds 0 1] [--alphas 0 0.25 0.5 0.8 1 1.5 2]``.
Runtime: ~3 min per seed on a quiet 2-core CPU (training) plus ~10 s per alpha.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import _study as study
import numpy as np

ALPHAS = (0.0, 0.25, 0.5, 0.8, 1.0, 1.5, 2.0)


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
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--alphas", nargs="+", type=float, default=list(ALPHAS))
    p.add_argument("--steps", type=int, default=None, help="train steps per run (default: the preset's 800)")
    p.add_argument("--workdir", default=None, help="keep/reuse the trained runs here (default: a temporary dir)")
    p.add_argument("--out", default=None, help="results directory (default: experiments/results)")
    args = p.parse_args(argv)
    if any(a < 0 for a in args.alphas):
        p.error(f"--alphas must be >= 0, got {args.alphas}")

    from voxdet_jax.train import checkpoint as ckpt_lib
    from voxdet_jax.train import loop

    t0 = time.time()
    root = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="voxdet-alpha-"))
    per_seed = {}
    for seed in args.seeds:
        cfg = study.study_config(model_preset="synthetic_study_f", seed=seed, steps=args.steps)
        workdir = root / f"seed{seed}"
        done = (workdir / "checkpoints").exists() and ckpt_lib.Checkpointer(
            workdir, read_only=True
        ).latest_step() == cfg.train.steps
        if not done:
            study.log(f"training seed {seed} in {workdir}")
            loop.train(cfg, workdir, resume=True, progress=False, render=False)
        study.log(f"evaluating seed {seed} at alphas {args.alphas}")
        per_seed[seed] = scores_at_offset_scales(cfg, workdir, args.alphas)
    summary = []
    for i, alpha in enumerate(args.alphas):
        summary.append(
            {
                "alpha": alpha,
                "completion_iou": study.spread([per_seed[s][i]["completion_iou"] for s in args.seeds]),
                "miou": study.spread([per_seed[s][i]["miou"] for s in args.seeds]),
            }
        )
    fields = {
        "config": study.study_config(model_preset="synthetic_study_f", steps=args.steps).to_dict(),
        "seeds": args.seeds,
        "per_seed": {str(k): v for k, v in per_seed.items()},
        "summary": summary,
    }
    return study.finish("alpha_sweep", t0, fields, markdown, figure, args.out)


def markdown(payload: dict) -> str:
    summary = payload["summary"]
    lines = [
        "# Alpha sweep: regressed offsets scaled by alpha at evaluation",
        "",
        f"`{payload['command']}` — {payload['runtime_s'] / 60:.1f} min on {payload['environment']['cpu_count']} CPU "
        f"cores; full model (ablation row f, `synthetic_study`), {payload['config']['train']['steps']} batch-1 steps, "
        f"seed(s) {payload['seeds']}, {payload['config']['data']['num_val_scenes']} held-out scenes. "
        "Mean ± sample std over seeds, in %.",
        "",
        "| alpha | IoU | mIoU |",
        "|---:|---:|---:|",
    ]
    for r in summary:
        lines.append(f"| {r['alpha']:g} | {study.pct(r['completion_iou'])} | {study.pct(r['miou'])} |")
    lines += ["", trend_note(summary), ""]
    return "\n".join(lines)


def trend_note(summary: list[dict]) -> str:
    mious = {r["alpha"]: r["miou"]["mean"] for r in summary}
    noise = max(r["miou"]["std"] for r in summary)
    best = max(mious, key=mious.get)
    at1 = mious.get(1.0)
    text = f"Best mean mIoU at alpha = {best:g}."
    if at1 is not None and 0.0 in mious:
        d0 = at1 - mious[0.0]
        text += f" alpha = 1 vs alpha = 0 (no offset guidance at test time): {100 * d0:+.2f} points"
        text += f" (largest seed std {100 * noise:.2f})."
        if summary[0]["miou"]["n"] < 2:
            text += " One seed only: no noise estimate, so no verdict on the paper's trend."
        elif d0 > 2 * noise and abs(best - 1.0) <= 0.5:
            text += " As in the paper, sampling at the regressed positions helps and the optimum is near alpha = 1."
        elif d0 > 2 * noise:
            text += " Offset guidance helps, but the optimum is not near alpha = 1 as in the paper."
        else:
            text += (
                " Unlike the paper, the scores barely depend on alpha here: this small model does not rely on the "
                "sampled positions beyond seed noise."
            )
    return text + " The benchmark was not tuned to reproduce the paper."


def figure(payload: dict):
    fig, axes = study.new_figure(2, (10, 3.6))
    alphas = [r["alpha"] for r in payload["summary"]]
    for ax, metric, title in zip(axes, ("completion_iou", "miou"), ("completion IoU (%)", "mIoU (%)")):
        for seed, rows in payload["per_seed"].items():
            ax.plot(alphas, [100 * r[metric] for r in rows], "o-", alpha=0.5, lw=1, label=f"seed {seed}")
        ax.plot(alphas, [100 * r[metric]["mean"] for r in payload["summary"]], "k-", lw=2, label="mean")
        ax.axvline(1.0, color="grey", ls=":", lw=1)
        ax.set_xlabel("alpha (offset scale at evaluation)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle("Offset-guided aggregation: sampling at alpha x the regressed offsets")
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
