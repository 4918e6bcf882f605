"""benchmarks/run_all.py's headline rows: the training-length row names the phase that holds the peak."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import run_all  # noqa: E402


def _length(hier_mib: float, speech_mib: float) -> dict:
    short = {"peak_rss_gib": 1.315, "wall_s": 580.8, "cpu_s": 352.4, "minutes": 9.0}
    long_ = {"peak_rss_gib": 1.552, "peak_rss_ratio_to_s1_9min": 1.18, "peak_rss_hierarchy_mib": hier_mib,
             "peak_rss_hierarchy_ratio_to_s1_9min": hier_mib / 1304.4, "peak_rss_speech_stage_mib": speech_mib,
             "wall_s": 3991.0, "cpu_s": 2403.5, "minutes": 63.0}
    return {"summary": {"s1_9min": short, "s60_63min": long_}}


def test_training_length_row_names_where_the_peak_is():
    fig, floor = run_all.row_train_length(_length(1486.0, 1473.2))
    assert "**1.55 GiB** peak, **1.18x**" in fig and "the peak in the hierarchy, 1486 MiB (1.14x" in fig
    assert "the speech stage 1473 MiB" in fig and "7.0x the frames" in floor
    fig, _ = run_all.row_train_length(_length(1424.0, 1782.0))
    assert "the peak in the speech stage, 1782 MiB; the hierarchy 1424 MiB (1.09x)" in fig
