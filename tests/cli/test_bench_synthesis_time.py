"""benchmarks/bench_synthesis_time.py on the tiny trained model: it runs, and its figures add up."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_synthesis_time.py"


def test_synthesis_time_per_method_in_fresh_processes(tiny_model, synthetic_speaker, tmp_path):
    clips = sorted((synthetic_speaker / "clips").glob("*.mp4"))[:2]
    out = tmp_path / "synthesis_time.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--model", str(tiny_model), "--speech", *map(str, clips),
                           "--methods", "sam,hmcm", "--repeats", "2", "--json", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(out.read_text())
    assert set(res["methods"]) == {"sam", "hmcm"}
    assert all(len(rows) == 2 for rows in res["runs"].values())
    for m, r in res["methods"].items():
        assert r["frames"] == round(r["audio_s"] * 50) or abs(r["frames"] - r["audio_s"] * 50) <= 1
        # the child's phases fit inside the wall time the parent saw, and the ratio is the speech over it
        assert r["load_s"] + r["synthesis_s"] < r["wall_s"]
        assert abs(r["x_real_time"] - r["audio_s"] / r["wall_s"]) < 1e-3 * r["x_real_time"] + 1e-3
    assert res["methods"]["sam"]["audio_s"] > 3  # two sentences joined


def test_synthesis_time_refuses_a_method_the_model_lacks(tiny_model, synthetic_speaker, tmp_path):
    clip = sorted((synthetic_speaker / "clips").glob("*.mp4"))[0]
    proc = subprocess.run([sys.executable, str(SCRIPT), "--model", str(tiny_model), "--speech", str(clip),
                           "--methods", "regress", "--repeats", "1"], capture_output=True, text=True)
    assert proc.returncode != 0
    assert "regress" in proc.stderr.lower()
