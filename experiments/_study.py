"""Shared plumbing of the paper-analysis studies (``ablation.py``, ``alpha_sweep.py``, ``fidelity.py``).

Every study trains the ``synthetic_study`` experiment preset (:mod:`voxdet_jax.configs.presets`: 16 channels,
64x64x8 labels, 1000 batch-1 steps at max lr 8e-3) with the library's own :func:`voxdet_jax.train.loop.train`,
on the same synthetic train split (``data.seed`` fixed) and evaluates on the same held-out split; a run's seed
(``train.seed``) sets the initialisation, drop-path and the point subsampling only. Results go to
``experiments/results/<study>.{json,md,png}``; each JSON records the command, the runtime and the environment.

Every trained run is kept in ``runs/studies/<name>-<config hash>/`` (its checkpoints and a ``result.json``): a run
of the same config is never trained twice, whichever study asks for it (ablation row (f) is the alpha sweep's and
the sampler comparison's official model), an interrupted run resumes, and ``--jobs 2`` runs two trainings side by
side, one core each (on this 2-core CPU ~1.25x the throughput of one two-thread run; small convs do not keep two
cores busy). XLA's persistent compilation cache (``runs/studies/xla_cache``) spares the recompilation of a config
trained before with another seed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
RUNS = Path(__file__).resolve().parent.parent / "runs" / "studies"
HEADLINE_CLASSES = ("road", "sidewalk", "terrain", "building", "car", "vegetation")
SEEDS = (0, 1, 2, 3)  # every study's default seeds


def study_config(*, model_preset: str = "synthetic_study", seed: int = 0, steps: int | None = None, overrides=()):
    """The ``synthetic_study`` experiment with another model preset, seed, step count and ``--set`` overrides."""
    from voxdet_jax.configs import apply_overrides, get_experiment

    cfg = get_experiment(model_preset)
    train = dataclasses.replace(cfg.train, seed=seed, **({"steps": steps} if steps else {}))
    if steps:
        train = dataclasses.replace(train, eval_every=max(1, steps // 4), checkpoint_every=steps)
    cfg = dataclasses.replace(cfg, train=train, name=f"synthetic_study:{model_preset}:seed{seed}")
    return apply_overrides(cfg, list(overrides))


def run_dir(cfg, runs: Path | None = None) -> Path:
    """Where ``cfg``'s run lives: ``runs/studies/<name>-<hash of the whole config>``."""
    digest = hashlib.sha1(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()[:10]
    return Path(runs or RUNS) / f"{cfg.name.replace(':', '_')}-{digest}"


def use_compilation_cache(runs: Path | None = None) -> None:
    """Point XLA's persistent compilation cache at ``runs/studies/xla_cache`` (before the first compile)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", str(Path(runs or RUNS) / "xla_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def train_and_score(cfg, runs: Path | None = None) -> dict:
    """Train ``cfg`` in :func:`run_dir` (resuming; nothing to do when its ``result.json`` exists) -> scores."""
    from voxdet_jax.io_utils import atomic_write_text

    workdir = run_dir(cfg, runs)
    done = workdir / "result.json"
    if done.exists():
        return json.loads(done.read_text())
    from voxdet_jax.models import build_model
    from voxdet_jax.nn.layers import count_params
    from voxdet_jax.train import loop

    use_compilation_cache(runs)
    t0 = time.time()
    report = loop.train(cfg, workdir, resume=True, progress=False, render=False)
    end = report["end"]
    result = {
        "params": count_params(build_model(cfg.model, seed=0)),
        "completion_iou": end["completion_iou"],
        "miou": end["miou"],
        "per_class_iou": {k[4:]: v for k, v in end.items() if k.startswith("iou_")},
        "baseline_lidar_majority": {k: report["baseline_lidar_majority"][k] for k in ("completion_iou", "miou")},
        "grid": end["grid"],  # the label grid the scores were taken on (the dataset's)
        "curve": validation_curve(workdir),
        "train_seconds": time.time() - t0,
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1,
        "workdir": str(workdir),
    }
    atomic_write_text(done, json.dumps(result, indent=1, sort_keys=True) + "\n")
    return result


def validation_curve(workdir: Path) -> list[dict]:
    """``[{"step", "completion_iou", "miou"}, ...]``: the validations of ``workdir/log.jsonl``."""
    curve = []
    log_file = Path(workdir) / "log.jsonl"
    for line in log_file.read_text().splitlines() if log_file.exists() else []:
        rec = json.loads(line)
        if rec.get("kind") == "val":
            curve.append({"step": rec["step"], "completion_iou": rec["completion_iou"], "miou": rec["miou"]})
    return curve


def run_all(configs: list, jobs: int = 1, runs: Path | None = None) -> list[dict]:
    """:func:`train_and_score` every config; ``jobs=2`` trains two at a time in subprocesses, one core each."""
    if jobs <= 1:
        return [train_and_score(c, runs) for c in configs]
    import subprocess

    todo = [c for c in configs if not (run_dir(c, runs) / "result.json").exists()]
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    cores = sorted(cores)
    running: list = []
    free = list(range(jobs))
    while todo or running:
        while todo and free:
            cfg, slot = todo.pop(0), free.pop(0)
            workdir = run_dir(cfg, runs)
            workdir.mkdir(parents=True, exist_ok=True)
            (workdir / "study_config.json").write_text(json.dumps(cfg.to_dict()))
            cmd = [sys.executable, __file__, "--train-one", str(workdir / "study_config.json"), str(runs or RUNS)]
            if hasattr(os, "sched_setaffinity"):
                core = cores[slot % len(cores)]
                preexec = lambda core=core: os.sched_setaffinity(0, {core})  # noqa: E731
            else:
                preexec = None
            log(f"start {cfg.name} in {workdir.name} (slot {slot})")
            with open(workdir / "study.log", "a") as out:
                proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, preexec_fn=preexec)
            running.append((proc, slot, cfg))
        time.sleep(2)
        for item in list(running):
            proc, slot, cfg = item
            if proc.poll() is not None:
                running.remove(item)
                free.append(slot)
                if proc.returncode != 0:
                    raise RuntimeError(
                        f"training {cfg.name} failed (exit {proc.returncode}): see {run_dir(cfg, runs)}/study.log"
                    )
    return [train_and_score(c, runs) for c in configs]


def cpu_hours(runs: list[dict], jobs: int) -> float:
    """CPU-hours of training: each run's seconds times the cores it held (its ``cores``; runs recorded without
    it held one core each when trained side by side, ``jobs > 1``, else all of them)."""
    default = 1 if jobs > 1 else os.cpu_count() or 1
    return sum(r["train_seconds"] * r.get("cores", default) for r in runs) / 3600


def summarize_runs(runs: list[dict]) -> dict:
    """Seed runs -> ``{"completion_iou": spread, "miou": spread, "runs": runs}``."""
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


def report(name: str, markdown, figure, out_dir=None) -> dict:
    """Rewrite ``<out>/<name>.md`` and ``.png`` from its committed ``.json`` (``--report``: no training)."""
    out = Path(out_dir or RESULTS)
    payload = json.loads((out / f"{name}.json").read_text())
    write_results(name, payload, markdown(payload), figure(payload), out)
    log(f"rewrote {out}/{name}.{{md,png}} from {name}.json")
    return payload


def spread(values) -> dict:
    """``{"mean", "std" (sample; 0 for one value), "se" (standard error of the mean), "min", "max", "n"}``."""
    values = [float(v) for v in values]
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return {
        "mean": statistics.fmean(values),
        "std": std,
        "se": std / math.sqrt(len(values)),
        "min": min(values),
        "max": max(values),
        "n": len(values),
    }


def difference(x: dict, y: dict) -> dict:
    """``mean(y) - mean(x)`` of two independent seed spreads, its standard error and the verdict on ``y > x``.

    ``verdict``: ``"holds"`` when the difference exceeds twice its standard error, ``"contradicted"`` when it is
    below minus twice it, ``"not resolved"`` in between, ``"one seed"`` when either side has no spread.
    """
    d = y["mean"] - x["mean"]
    se = math.hypot(x.get("se", 0.0), y.get("se", 0.0))
    return {"diff": d, "se": se, "verdict": verdict(d, se, min(x["n"], y["n"]))}


def paired_difference(x: list[float], y: list[float]) -> dict:
    """``y - x`` over paired seeds (the same trained model, two evaluations): mean, standard error, verdict."""
    s = spread([b - a for a, b in zip(x, y)])
    return {"diff": s["mean"], "se": s["se"], "verdict": verdict(s["mean"], s["se"], s["n"])}


def verdict(diff: float, se: float, n: int) -> str:
    if n < 2:
        return "one seed"
    if diff > 2 * se:
        return "holds"
    if diff < -2 * se:
        return "contradicted"
    return "not resolved"


def pts(d: dict) -> str:
    """A difference in points: ``+1.23 ± 0.45``."""
    return f"{100 * d['diff']:+.2f} ± {100 * d['se']:.2f}"


def pct(s: dict, err: str = "std") -> str:
    """``mean ± std`` (or ``± se`` with ``err="se"``) in percent (``mean`` alone for one run)."""
    if s["n"] > 1:
        e = s.get(err, s["std"] / math.sqrt(s["n"]) if err == "se" else s["std"])
        return f"{100 * s['mean']:.2f} ± {100 * e:.2f}"
    return f"{100 * s['mean']:.2f}"


def se_target(rows: dict, base: str, full: str) -> dict:
    """Issue 18's resolution target: every row's standard error <= 1/3 of the full model's gain over the base.

    ``rows``: name -> ``{"miou": spread, ...}``. Returns ``{"gain", "limit", "largest_se", "row", "met"}``.
    """
    gain = rows[full]["miou"]["mean"] - rows[base]["miou"]["mean"]
    worst = max(rows, key=lambda k: rows[k]["miou"].get("se", 0.0))
    largest = rows[worst]["miou"].get("se", 0.0)
    n = min(r["miou"]["n"] for r in rows.values())
    return {"gain": gain, "limit": gain / 3, "largest_se": largest, "row": worst, "met": n > 1 and largest <= gain / 3}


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


def seed_bars(groups: dict, labels, title: str, color: str, curves: bool = False):
    """Two panels (completion IoU, mIoU): bars = mean ± standard error over seeds, dots = the seeds; with
    ``curves``, a third: each group's mean validation mIoU against the training step (the runs' ``curve``).

    ``groups``: name -> ``{"completion_iou": spread, "miou": spread, "runs": [{metric: value}, ...]}``.
    """
    fig, axes = new_figure(3 if curves else 2, (15 if curves else 10, 3.6))
    names = list(groups)
    for ax, metric, panel in zip(axes, ("completion_iou", "miou"), ("completion IoU (%)", "mIoU (%)")):
        means = [100 * groups[n][metric]["mean"] for n in names]
        errs = [100 * groups[n][metric].get("se", 0.0) for n in names]
        ax.bar(range(len(names)), means, yerr=errs, color=color, alpha=0.8, capsize=4)
        for i, n in enumerate(names):
            runs = groups[n]["runs"]
            ax.scatter([i] * len(runs), [100 * r[metric] for r in runs], color="k", s=12, zorder=3)
        ax.set_xticks(range(len(names)), list(labels), rotation=15 if max(map(len, labels)) > 4 else 0)
        ax.set_title(panel)
        lo = min(100 * r[metric] for n in names for r in groups[n]["runs"])
        ax.set_ylim(max(0.0, lo - 5), None)
        ax.grid(axis="y", alpha=0.3)
    if curves:
        ax = axes[2]
        for n, label in zip(names, labels):
            runs = [r["curve"] for r in groups[n]["runs"] if r.get("curve")]
            if not runs:
                continue
            steps = [c["step"] for c in runs[0]]
            mean = [100 * statistics.fmean(run[i]["miou"] for run in runs) for i in range(len(steps))]
            ax.plot(steps, mean, "o-", lw=1.5, ms=3, label=label)
        ax.set_xlabel("train step")
        ax.set_title("validation mIoU (%), mean over seeds")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{title} (bars: mean ± standard error over seeds; dots: seeds)")
    fig.tight_layout()
    return fig


def command_line() -> str:
    return "python " + " ".join([os.path.relpath(sys.argv[0])] + sys.argv[1:])


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _train_one(config_file: str, runs: str) -> None:
    """``run_all``'s subprocess: train one config (read from JSON) into its run directory."""
    from voxdet_jax.configs import ExperimentConfig

    cfg = ExperimentConfig.from_dict(json.loads(Path(config_file).read_text()))
    r = train_and_score(cfg, Path(runs))
    log(f"{cfg.name}: IoU {100 * r['completion_iou']:.2f} mIoU {100 * r['miou']:.2f} ({r['train_seconds']:.0f} s)")


if __name__ == "__main__" and sys.argv[1:2] == ["--train-one"]:
    _train_one(sys.argv[2], sys.argv[3])
