"""Synthesis time: speech -> mouth track in a fresh process (model load + speech features + synthesis).

Usage (from the repository root after ``make install``)::

    .venv/bin/python benchmarks/bench_synthesis_time.py --model bench_work/m2 \
        --speech ../shared/data/speech/librivox/*.wav ../shared/data/speech/librivox/*.wav \
        --methods regress,hmcm,select --repeats 3 --json benchmarks/results/synthesis_time.json

For each method and repeat, a child process loads the model's speech stage
(``SpeechSynthesiser.load``), reads the speech files and joins them into one recording, and
predicts the mouth's appearance track with ``SpeechSynthesiser.predict`` (what ``hierface animate``
does before it renders). The child's wall time (interpreter start-up and imports included) and its
CPU time are recorded; methods are interleaved so a change of load hits them alike. Printed and
written as JSON: per method the median wall and CPU seconds and times real time (the floor: the
speech's own duration), with the medians of the child's load, feature-and-synthesis phases.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_visual_speech import _commit, _cpu  # noqa: E402

#: What each child runs: argv = model, method, speech files; prints one JSON line.
CHILD = r"""
import json, resource, sys, time
t0 = time.perf_counter()
import numpy as np
from hierface.io.media import read_audio
from hierface.synthesis.stage import SPEECH_DIR
from hierface.synthesis.pipeline import SpeechSynthesiser
from pathlib import Path
t1 = time.perf_counter()
synth = SpeechSynthesiser.load(Path(sys.argv[1]) / SPEECH_DIR)
t2 = time.perf_counter()
parts, rate = [], None
for f in sys.argv[3:]:
    a, r = read_audio(f)
    if rate is not None and r != rate:
        raise SystemExit(f"{f}: {r} Hz, the first file has {rate} Hz")
    rate = r
    parts.append(a if a.ndim == 1 else a.mean(axis=1))
audio = np.concatenate(parts)
t3 = time.perf_counter()
track = synth.predict(audio, rate, method=sys.argv[2])
t4 = time.perf_counter()
ru = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"imports_s": t1 - t0, "load_s": t2 - t1, "read_s": t3 - t2, "synthesis_s": t4 - t3,
                  "audio_s": audio.size / rate, "frames": int(track.shape[0]), "cpu_s": ru.ru_utime + ru.ru_stime}))
"""


def run_once(model: str, method: str, speech: list[str]) -> dict:
    """One child process; returns its phases, its CPU seconds and the wall time seen from here."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", CHILD, model, method, *speech], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise SystemExit(f"synthesis with method {method} failed (exit {proc.returncode}): {tail}")
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    row["wall_s"] = wall
    return row


def summarise(runs: dict[str, list[dict]]) -> dict:
    """Per method: medians of every measure, and times real time by the median wall and CPU seconds."""
    out = {}
    for method, rows in runs.items():
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0] if k != "frames"}
        med["frames"] = rows[0]["frames"]
        med["x_real_time"] = med["audio_s"] / med["wall_s"]
        med["x_real_time_cpu"] = med["audio_s"] / med["cpu_s"]
        out[method] = {k: round(v, 4) if isinstance(v, float) else v for k, v in med.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="a model directory with a speech stage")
    ap.add_argument("--speech", nargs="+", required=True, help="speech files, joined into one recording")
    ap.add_argument("--methods", default="regress,hmcm,select", help="comma-separated `animate --method` names")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods or args.repeats < 1:
        raise SystemExit("give at least one method and --repeats >= 1")
    if not (Path(args.model) / "speech").is_dir():
        raise SystemExit(f"{args.model}: no speech stage (a model from `hierface train` with --synth)")
    missing = [s for s in args.speech if not Path(s).is_file()]
    if missing:
        raise SystemExit(f"speech file not found: {missing[0]}")
    load = os.getloadavg()[0]
    runs: dict[str, list[dict]] = {m: [] for m in methods}
    for _ in range(args.repeats):
        for m in methods:
            runs[m].append(run_once(args.model, m, args.speech))
    res = {"date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "commit": _commit(),
           "cpu": _cpu(), "load_avg": [round(load, 2), round(os.getloadavg()[0], 2)], "model": args.model,
           "speech": args.speech, "repeats": args.repeats, "methods": summarise(runs), "runs": runs}
    print(f"{'method':<8} {'wall s':>7} {'CPU s':>6} {'x real time':>11}  (load + features + synthesis, "
          f"{next(iter(res['methods'].values()))['audio_s']:.1f} s of speech, median of {args.repeats})")
    for m, r in res["methods"].items():
        print(f"{m:<8} {r['wall_s']:7.2f} {r['cpu_s']:6.2f} {r['x_real_time']:10.1f}x")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
