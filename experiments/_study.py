"""Shared plumbing of the paper-analysis studies (``ablation.py``, ``alpha_sweep.py``, ``fidelity.py``).

Every study trains the ``synthetic_study`` experiment preset (:mod:`voxdet_jax.configs.presets`: 16 channels,
64x64x8 labels, 800 batch-1 steps) with the library's own :func:`voxdet_jax.train.loop.train`, on the same
synthetic train split (``data.seed`` fixed) and evaluates on the same held-out split; a run's seed
(``train.seed``) sets the initialisation, drop-path and the point subsampling only. Results go to
``experiments/results/<study>.{json,md,png}``; each JSON records the command, the runtime and the environment.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
HEADLINE_CLASSES = ("road", "sidewalk", "terrain", "building", "car", "vegetation")


def study_config(*, model_preset: str = "synthetic_study", seed: int = 0, steps: int | None = None, overrides=()):
    """The ``synthetic_study`` experiment with another model preset, seed, step count and ``--set`` overrides."""
    from voxdet_jax.configs import apply_overrides, get_experiment

    cfg = get_experiment(model_preset)
    train = dataclasses.replace(cfg.train, seed=seed, **({"steps": steps} if steps else {}))
    if steps:
        train = dataclasses.replace(train, eval_every=max(1, steps // 4), checkpoint_every=steps)
    cfg = dataclasses.replace(cfg, train=train, name=f"synthetic_study:{model_preset}:seed{seed}")
    return apply_overrides(cfg, list(overrides))


def train_and_score(cfg, workdir: str | None = None) -> dict:
    """Train ``cfg`` from scratch (in ``workdir`` or a temporary directory) -> scores and bookkeeping."""
    from voxdet_jax.models import build_model
    from voxdet_jax.nn.layers import count_params
    from voxdet_jax.train import loop

    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="voxdet-study-") as tmp:
        report = loop.train(cfg, workdir or tmp, resume=False, progress=False, render=False)
    end = report["end"]
    return {
        "params": count_params(build_model(cfg.model, seed=0)),
        "completion_iou": end["completion_iou"],
        "miou": end["miou"],
        "per_class_iou": {k[4:]: v for k, v in end.items() if k.startswith("iou_")},
        "baseline_lidar_majority": {k: report["baseline_lidar_majority"][k] for k in ("completion_iou", "miou")},
        "grid": end["grid"],  # the label grid the scores were taken on (the dataset's)
        "train_seconds": time.time() - t0,
    }


def train_seeds(make_config, seeds, label: str) -> dict:
    """Train ``make_config(seed)`` for every seed -> ``{"completion_iou": spread, "miou": spread, "runs": [...]}``."""
    runs = []
    for seed in seeds:
        r = train_and_score(make_config(seed))
        log(
            f"{label} seed {seed}: IoU {100 * r['completion_iou']:.2f} mIoU {100 * r['miou']:.2f} "
            f"({r['train_seconds']:.0f} s, {r['params']:,} params)"
        )
        runs.append({"seed": seed, **r})
    return {
        "completion_iou": spread([r["completion_iou"] for r in runs]),
        "miou": spread([r["miou"] for r in runs]),
        "runs": runs,
    }


def finish(name: str, t0: float, fields: dict, markdown, figure, out_dir=None) -> dict:
    """Complete a study: the payload (``study``, ``command``, ``runtime_s``, ``environment`` + ``fields``), its
    markdown and figure written by :func:`write_results`, the markdown printed; returns the payload."""
    runtime = time.time() - t0
    payload = {"study": name, "command": command_line(), "runtime_s": runtime, "environment": environment()}
    payload.update(fields)
    md = markdown(payload)
    out = write_results(name, payload, md, figure(payload), out_dir)
    print(md)
    log(f"wrote {out}/{name}.{{json,md,png}} in {runtime / 60:.1f} min")
    return payload


def spread(values) -> dict:
    """``{"mean", "std" (sample; 0 for one value), "min", "max", "n"}`` of a list of floats."""
    values = [float(v) for v in values]
    return {
        "mean": statistics.fmean(values),
        "std": statistics.stdev(values) if len(values) > 1 else 0.0,
        "min": min(values),
        "max": max(values),
        "n": len(values),
    }


def pct(s: dict) -> str:
    """``mean ± std`` in percent (``mean`` alone for one run)."""
    if s["n"] > 1:
        return f"{100 * s['mean']:.2f} ± {100 * s['std']:.2f}"
    return f"{100 * s['mean']:.2f}"


def environment() -> dict:
    import jax

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "cpu_count": os.cpu_count(),
        "load_avg_1min_at_end": round(load, 2),
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
    }


def write_results(name: str, payload: dict, markdown: str, figure=None, out_dir: Path | None = None) -> Path:
    """Atomically write ``<out>/<name>.json``, ``.md`` and (given a matplotlib figure) ``.png``."""
    from voxdet_jax.io_utils import atomic_write_bytes, atomic_write_text

    out = Path(out_dir or RESULTS)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"{name}.json", json.dumps(payload, indent=2, sort_keys=True) + "\n")
    atomic_write_text(out / f"{name}.md", markdown)
    if figure is not None:
        import io

        buf = io.BytesIO()
        figure.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        atomic_write_bytes(out / f"{name}.png", buf.getvalue())
    return out


def new_figure(ncols: int, figsize: tuple[float, float]):
    """A bare matplotlib ``Figure`` with ``ncols`` axes (no pyplot: no backend switch, works headless)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(1, ncols)


def seed_bars(groups: dict, labels, title: str, color: str):
    """Two panels (completion IoU, mIoU): bars = mean ± std over seeds, dots = the seeds.

    ``groups``: name -> ``{"completion_iou": spread, "miou": spread, "runs": [{metric: value}, ...]}``.
    """
    fig, axes = new_figure(2, (10, 3.6))
    names = list(groups)
    for ax, metric, panel in zip(axes, ("completion_iou", "miou"), ("completion IoU (%)", "mIoU (%)")):
        means = [100 * groups[n][metric]["mean"] for n in names]
        stds = [100 * groups[n][metric]["std"] for n in names]
        ax.bar(range(len(names)), means, yerr=stds, color=color, alpha=0.8, capsize=4)
        for i, n in enumerate(names):
            runs = groups[n]["runs"]
            ax.scatter([i] * len(runs), [100 * r[metric] for r in runs], color="k", s=12, zorder=3)
        ax.set_xticks(range(len(names)), list(labels), rotation=15 if max(map(len, labels)) > 4 else 0)
        ax.set_title(panel)
        lo = min(100 * r[metric] for n in names for r in groups[n]["runs"])
        ax.set_ylim(max(0.0, lo - 5), None)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"{title} (bars: mean ± std over seeds; dots: seeds)")
    fig.tight_layout()
    return fig


def command_line() -> str:
    return "python " + " ".join([os.path.relpath(sys.argv[0])] + sys.argv[1:])


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)
