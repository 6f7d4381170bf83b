"""The paper-analysis scripts' reports: spreads, verdicts and tables computed from the numbers they are given.

Training itself is exercised by tests/train; here the scripts' report logic runs on hand-made results, so a
verdict ("follows the paper's trend" or not) can never be printed that the numbers do not support.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

import _study as study  # noqa: E402
import ablation  # noqa: E402
import alpha_sweep  # noqa: E402
import fidelity  # noqa: E402
import instances  # noqa: E402


def _row(mious, ious=None):
    ious = ious or [0.5] * len(mious)
    runs = [
        {"seed": i, "miou": m, "completion_iou": c, "per_class_iou": {"road": 0.6, "car": 0.1}, "params": 10}
        for i, (m, c) in enumerate(zip(mious, ious))
    ]
    return {
        "name": "x",
        "switches": {},
        "params": 10,
        "miou": study.spread(mious),
        "completion_iou": study.spread(ious),
        "runs": runs,
    }


def test_spread_sample_std_and_single_value():
    s = study.spread([0.1, 0.2, 0.3])
    assert s["mean"] == pytest.approx(0.2) and s["std"] == pytest.approx(0.1) and s["n"] == 3
    assert study.spread([0.4])["std"] == 0.0
    assert study.pct(study.spread([0.1, 0.2, 0.3])) == "20.00 ± 10.00"
    assert study.pct(study.spread([0.1234])) == "12.34"


def test_differences_and_verdicts():
    a, b = study.spread([0.05, 0.051]), study.spread([0.10, 0.101])
    d = study.difference(a, b)
    assert d["diff"] == pytest.approx(0.05) and d["se"] == pytest.approx((2 * 0.0005**2) ** 0.5)
    assert d["verdict"] == "holds" and study.difference(b, a)["verdict"] == "contradicted"
    assert study.difference(study.spread([0.05, 0.07]), study.spread([0.06, 0.08]))["verdict"] == "not resolved"
    assert study.difference(study.spread([0.05]), study.spread([0.10]))["verdict"] == "one seed"
    paired = study.paired_difference([0.10, 0.20, 0.30], [0.11, 0.21, 0.32])  # every seed +1 to +2 points
    assert paired["diff"] == pytest.approx(0.04 / 3) and paired["verdict"] == "holds"
    assert study.pts(d) == "+5.00 ± 0.07"
    assert study.pct(study.spread([0.05, 0.06]), "se") == "5.50 ± 0.50"


@pytest.mark.parametrize(
    ("mious", "expected"),
    [
        (
            {"a": [0.05, 0.051], "f": [0.10, 0.101]},
            "the full model (f) beats the baseline (a): +5.00 ± 0.07 -> **holds**",
        ),
        ({"a": [0.05, 0.07], "f": [0.06, 0.08]}, "beats the baseline (a): +1.00 ± 1.41 -> **not resolved**"),
        (
            {"a": [0.05, 0.051], "b": [0.12, 0.121], "f": [0.10, 0.101]},
            "(f) beats (b): -2.00 ± 0.07 -> **contradicted**",
        ),
        ({"a": [0.10, 0.101], "f": [0.05, 0.051]}, "(a): -5.00 ± 0.07 -> **contradicted**"),
        ({"a": [0.05], "f": [0.10]}, "One seed only"),
    ],
)
def test_ablation_verdict_follows_the_numbers(mious, expected):
    rows = {k: _row(v) for k, v in mious.items()}
    assert expected in ablation.trend_note(rows)


def test_ablation_resolution_target():
    resolved = {"a": _row([0.05, 0.051, 0.052]), "f": _row([0.10, 0.101, 0.102])}
    assert "target **met**" in ablation.trend_note(resolved)
    noisy = {"a": _row([0.05, 0.09]), "f": _row([0.10, 0.11])}  # SE of (a) 2.0 > gain 3.5 / 3
    note = ablation.trend_note(noisy)
    assert "target **not met**" in note and "Largest standard error: 2.00 (row (a))" in note
    assert "about 6 seeds per row would meet it (2 were run)" in note  # 2 x (2.00 / (3.5 / 3))^2 = 5.9
    worse = {"a": _row([0.10, 0.11]), "f": _row([0.05, 0.06])}
    note = ablation.trend_note(worse)
    assert "the measured gain is not positive" in note
    # pooled std 0.71 points: a 1-point difference needs 8 x 0.71^2 = 4 seeds per row
    assert "pooled seed std (0.71 points)" in note and "needs about 4 seeds per row" in note


def test_ablation_markdown_lists_every_row_and_seed():
    rows = {"a": _row([0.05, 0.06]), "f": _row([0.10, 0.11])}
    payload = {
        "rows": rows,
        "seeds": [0, 1],
        "command": "python experiments/ablation.py",
        "runtime_s": 60.0,
        "cpu_hours": 0.5,
        "environment": {"cpu_count": 2},
        "config": {
            "train": {"steps": 800, "max_lr": 0.008},
            "data": {"num_val_scenes": 8, "num_train_scenes": 32},
        },
    }
    md = ablation.markdown(payload)
    assert "| (a) |" in md and "| (f) |" in md
    assert "5.00, 6.00" in md and "10.00, 11.00" in md  # per-seed mIoU in %
    assert "5.50 ± 0.50 | 0.71 |" in md  # mean ± standard error, then the seeds' std


def _alpha_result(mious_by_alpha):
    seeds = range(len(next(iter(mious_by_alpha.values()))))
    return {
        "summary": [
            {"alpha": a, "miou": study.spread(v), "completion_iou": study.spread([0.5] * len(v))}
            for a, v in mious_by_alpha.items()
        ],
        "per_seed": {
            str(s): [{"alpha": a, "miou": v[s], "completion_iou": 0.5} for a, v in mious_by_alpha.items()]
            for s in seeds
        },
    }


def test_alpha_sweep_verdicts_are_paired_over_seeds():
    # the seeds differ by 5 points, but every seed gains ~5 at alpha = 1: the paired difference resolves it
    peak_at_1 = _alpha_result({0.0: [0.05, 0.10, 0.15], 1.0: [0.10, 0.151, 0.199], 2.0: [0.07, 0.12, 0.17]})
    note = alpha_sweep.trend_note(peak_at_1)
    assert "sampling at the regressed positions helps" in note and "No alpha beats alpha = 1" in note
    flat = _alpha_result({0.0: [0.10, 0.12], 1.0: [0.11, 0.11], 2.0: [0.10, 0.12]})
    assert "not resolved" in alpha_sweep.trend_note(flat)
    worse = _alpha_result({0.0: [0.10, 0.15, 0.20], 1.0: [0.05, 0.101, 0.149]})
    assert "sampling at the voxel itself is better" in alpha_sweep.trend_note(worse)
    assert "One seed only" in alpha_sweep.trend_note(_alpha_result({0.0: [0.05], 1.0: [0.10]}))


def test_fidelity_note():
    res = {
        "official/official": {**_row([0.10, 0.101]), "sampler": "official", "loss_fidelity": "official"},
        "paper/paper": {**_row([0.05, 0.051]), "sampler": "paper", "loss_fidelity": "paper"},
        "paper sampler": {**_row([0.09, 0.13]), "sampler": "paper", "loss_fidelity": "official"},
    }
    note = fidelity.note(res)
    assert "paper/paper -5.00 ± 0.07 (worse than the released behaviour)" in note
    assert "paper sampler +0.95 ± 2.00 (no difference resolved)" in note


def test_studies_share_their_runs(tmp_path):
    # ablation row (f), the released combination and the official alpha sweep are one config, hence one run;
    # the sampler comparison's paper sampler is the paper alpha sweep's
    row_f = study.study_config(model_preset="synthetic_study_f", seed=3)
    assert study.run_dir(row_f) == study.run_dir(fidelity.config("official/official", 3, None))
    assert study.run_dir(row_f) == study.run_dir(alpha_sweep.config("official", 3, None))
    assert study.run_dir(fidelity.config("paper sampler", 3, None)) == study.run_dir(
        alpha_sweep.config("paper", 3, None)
    )
    assert study.run_dir(row_f) != study.run_dir(alpha_sweep.config("paper", 3, None))
    assert study.run_dir(row_f) != study.run_dir(study.study_config(model_preset="synthetic_study_f", seed=2))
    # a finished run (its result.json) is returned, not trained again
    done = study.run_dir(row_f, tmp_path)
    done.mkdir(parents=True)
    (done / "result.json").write_text(json.dumps({"miou": 0.123, "completion_iou": 0.5}))
    assert study.run_all([row_f], jobs=2, runs=tmp_path) == [{"miou": 0.123, "completion_iou": 0.5}]


def test_write_results_is_complete_and_atomic(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    out = study.write_results("demo", {"x": 1}, "# demo\n", fig, tmp_path)
    plt.close(fig)
    assert json.loads((out / "demo.json").read_text()) == {"x": 1}
    assert (out / "demo.md").read_text() == "# demo\n"
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo.json", "demo.md", "demo.png"]  # no temp files left


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ([0.05, 0.06, 0.055], "helps"),
        ([-0.05, -0.06, -0.055], "hurts"),
        ([0.05, -0.01, 0.02], "no measurable difference"),
        ([0.001, 0.2], "no measurable difference"),  # every seed agrees, but the mean is within 2 standard errors
        ([0.05], "no measurable difference"),  # one seed: no spread, no verdict
    ],
)
def test_instances_verdict_follows_the_paired_seeds(values, expected):
    d = {**study.spread(values), "values": values}
    assert expected in instances.verdict(d, "grouping")
