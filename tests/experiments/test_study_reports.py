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


@pytest.mark.parametrize(
    ("mious", "expected"),
    [
        ({"a": [0.05, 0.051], "f": [0.10, 0.101]}, "follow the paper's trend"),
        ({"a": [0.05, 0.07], "f": [0.06, 0.08]}, "within twice the seed noise"),
        ({"a": [0.05, 0.051], "b": [0.12, 0.121], "f": [0.10, 0.101]}, "not monotone"),
        ({"a": [0.10, 0.101], "f": [0.05, 0.051]}, "do NOT follow"),
        ({"a": [0.05], "f": [0.10]}, "One seed only"),
    ],
)
def test_ablation_verdict_follows_the_numbers(mious, expected):
    rows = {k: _row(v) for k, v in mious.items()}
    assert expected in ablation.trend_note(rows)


def test_ablation_markdown_lists_every_row_and_seed():
    rows = {"a": _row([0.05, 0.06]), "f": _row([0.10, 0.11])}
    payload = {
        "rows": rows,
        "seeds": [0, 1],
        "command": "python experiments/ablation.py",
        "runtime_s": 60.0,
        "environment": {"cpu_count": 2},
        "config": {"train": {"steps": 800}, "data": {"num_val_scenes": 8}},
    }
    md = ablation.markdown(payload)
    assert "| (a) |" in md and "| (f) |" in md
    assert "5.00, 6.00" in md and "10.00, 11.00" in md  # per-seed mIoU in %
    assert "5.50 ± 0.71" in md


def _alpha_summary(mious_by_alpha):
    return [
        {"alpha": a, "miou": study.spread(v), "completion_iou": study.spread([0.5] * len(v))}
        for a, v in mious_by_alpha.items()
    ]


def test_alpha_sweep_verdicts():
    peak_at_1 = _alpha_summary({0.0: [0.05, 0.051], 1.0: [0.10, 0.101], 2.0: [0.07, 0.071]})
    assert "As in the paper" in alpha_sweep.trend_note(peak_at_1)
    flat = _alpha_summary({0.0: [0.10, 0.12], 1.0: [0.105, 0.125], 2.0: [0.10, 0.12]})
    assert "barely depend on alpha" in alpha_sweep.trend_note(flat)
    one_seed = _alpha_summary({0.0: [0.05], 1.0: [0.10]})
    assert "One seed only" in alpha_sweep.trend_note(one_seed)


def test_fidelity_note_and_ablation_reuse(tmp_path, monkeypatch):
    res = {
        "official/official": {**_row([0.10, 0.101]), "sampler": "official", "loss_fidelity": "official"},
        "paper/paper": {**_row([0.05, 0.051]), "sampler": "paper", "loss_fidelity": "paper"},
    }
    note = fidelity.note(res)
    assert "paper/paper -5.00" in note and "beyond" in note

    # official/official is reused from ablation.json only when config and seeds match
    monkeypatch.setattr(study, "RESULTS", tmp_path)
    args = type("A", (), {"no_reuse": False, "out": None, "steps": None, "seeds": [0, 1]})()
    assert fidelity.reuse_ablation_row_f(args) is None  # no ablation.json yet
    cfg = study.study_config(model_preset="synthetic_study_f").to_dict()
    ablation_json = {"config": cfg, "seeds": [0, 1], "rows": {"f": _row([0.1, 0.2])}}
    (tmp_path / "ablation.json").write_text(json.dumps(ablation_json))
    reused = fidelity.reuse_ablation_row_f(args)
    assert reused is not None and reused["miou"]["mean"] == pytest.approx(0.15)
    args.seeds = [1]
    one = fidelity.reuse_ablation_row_f(args)  # a subset of the ablation's seeds
    assert [r["seed"] for r in one["runs"]] == [1] and one["miou"]["mean"] == pytest.approx(0.2)
    res1 = {"official/official": one, "paper/paper": {**_row([0.1]), "sampler": "paper", "loss_fidelity": "paper"}}
    assert "seed std of the full model (ablation row f), 7.07" in fidelity.note(res1)
    args.seeds = [0, 5]
    assert fidelity.reuse_ablation_row_f(args) is None  # a seed the ablation did not run
    args.seeds, args.steps = [0, 1], 10
    assert fidelity.reuse_ablation_row_f(args) is None  # other config
    args.steps, args.no_reuse = None, True
    assert fidelity.reuse_ablation_row_f(args) is None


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
