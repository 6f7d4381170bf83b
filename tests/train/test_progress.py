"""The progress line's arithmetic: steps/s and ETA from completed steps only (pauses excluded), its text."""

from __future__ import annotations

import pytest

from voxdet_jax.train.loop import StepMeter, progress_postfix


def test_rate_and_eta_exclude_compile_and_pauses():
    meter = StepMeter(total=10, done=0, window=3)
    assert meter.rate is None and meter.eta_s is None
    meter.mark(now=100.0)  # after a 100 s compilation: not counted
    for t in (102.0, 104.0, 106.0):  # 2 s per step
        meter.complete(now=t)
    assert meter.done == 3 and meter.rate == pytest.approx(0.5) and meter.eta_s == pytest.approx(14.0)
    meter.mark(now=176.0)  # 70 s of validation + checkpoint: not counted either
    meter.complete(now=177.0)  # a 1 s step; the window keeps the last 3: 2, 2, 1
    assert meter.rate == pytest.approx(3 / 5) and meter.eta_s == pytest.approx(6 / 0.6)


def test_resumed_meter_counts_from_the_resumed_step():
    meter = StepMeter(total=8, done=6)
    meter.mark(now=0.0)
    meter.complete(now=4.0)
    assert meter.done == 7 and meter.eta_s == pytest.approx(4.0)


def test_postfix_text():
    meter = StepMeter(total=4000, done=0)
    assert progress_postfix(meter) == "sps ? | eta ?"
    meter.mark(now=0.0)
    meter.complete(now=0.5)
    text = progress_postfix(meter, 0.12345, {"completion_iou": 0.5371, "miou": 0.0121})
    assert text == "sps 2.00 | eta 33:20 | loss 0.123 | val IoU 53.71 mIoU 1.21"
    text = progress_postfix(meter, 0.12345, {"completion_iou": 0.5371, "miou": 0.0121}, val_step=400)
    assert text.endswith("loss 0.123 | val@400 IoU 53.71 mIoU 1.21")
    meter.durations[0] = 5.0
    assert progress_postfix(meter).startswith("sps 0.20 | eta 5:33:15")
