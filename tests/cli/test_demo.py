"""The demo (what `make demo` runs) end to end on a tiny synthetic speaker."""

from __future__ import annotations

import json

from hierface.demo import run_demo


def test_demo_runs_every_stage(tmp_path):
    report = run_demo(tmp_path / "demo", minutes=0.5, seed=1, progress=False)
    text = report.read_text()
    for heading in ("## 1. Acquire", "## 2. Learn", "## 3. Animate", "## 4. Evaluate"):
        assert heading in text
    out = tmp_path / "demo"
    for f in ("out.mp4", "strip.png", "strip_blink.png", "landmarks.png", "evaluation/metrics.json",
              "evaluation/trajectories.png"):
        assert (out / f).exists(), f
    metrics = json.loads((out / "metrics.json").read_text())
    ev = metrics["evaluation"]
    assert ev["hmcm"]["mouth_open_corr"]["mean"] > ev["mismatched_audio"]["mouth_open_corr"]["mean"]
    assert "held_out_vs_truth_mouth_open_corr" in ev
