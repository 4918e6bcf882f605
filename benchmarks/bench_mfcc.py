"""MFCC speed on 9 minutes of speech, as a multiple of real time.

Concatenates the GRID s1 training clips (180 x ~3 s = 9 min; falls back to
looping the LibriVox sentences), then times

* loading: decoding the MPEG-1 audio tracks and resampling 44.1 -> 16 kHz;
* ``hierface.speech.mfcc.mfcc`` with the defaults (20 ms / 50 Hz, 26 filters, 13 coefficients);
* the same with python_speech_features' settings, and python_speech_features itself.

Usage::

    .venv/bin/python benchmarks/bench_mfcc.py [--data ../shared/data] [--json out.json]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from hierface.speech.audio import SPEECH_RATE, load_speech

from bench_visual_speech import _commit, _cpu  # noqa: E402  (a sibling script: benchmarks/ is on sys.path)
from hierface.speech.mfcc import mfcc

TARGET_S = 9 * 60.0


def _best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    here = Path(__file__).resolve().parent
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=here.parent.parent / "shared" / "data")
    ap.add_argument("--json", type=Path, default=Path("bench_mfcc.json"), help="where to write the results")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    clips = sorted((args.data / "grid_s1" / "train").glob("*.mpg"))
    t = time.perf_counter()
    if clips:
        source = f"GRID s1 train, {len(clips)} clips"
        parts = [load_speech(p)[0] for p in clips]
    else:
        wavs = sorted((args.data / "speech" / "librivox").glob("*.wav"))
        if not wavs:
            raise SystemExit(f"no GRID or LibriVox audio under {args.data}")
        source = f"LibriVox, {len(wavs)} sentences looped"
        base = [load_speech(p)[0] for p in wavs]
        parts, total = [], 0
        while total < TARGET_S * SPEECH_RATE:
            for b in base:
                parts.append(b)
                total += b.size
    load_s = time.perf_counter() - t
    n_loaded = sum(p.size for p in parts)
    load_rate = n_loaded / SPEECH_RATE / load_s
    reps = int(np.ceil(TARGET_S * SPEECH_RATE / n_loaded))  # GRID's 180 clips are 536 s: loop to 540 s
    x = np.concatenate(parts * reps).astype(np.float64)
    x = x[: int(TARGET_S * SPEECH_RATE)]
    dur = x.size / SPEECH_RATE

    rows = []

    def add(name: str, seconds: float, frames: int) -> None:
        rows.append({"task": name, "seconds": round(seconds, 4), "x_real_time": round(dur / seconds, 1),
                     "frames": frames, "audio_seconds": round(dur, 2)})

    rows.append({"task": "load + resample (decode MP2/WAV -> 16 kHz)", "seconds": round(load_s, 4),
                 "x_real_time": round(load_rate, 1), "frames": 0, "audio_seconds": round(n_loaded / SPEECH_RATE, 2)})
    out = mfcc(x, sample_rate=SPEECH_RATE)
    add("hierface mfcc, defaults (20 ms / 50 Hz)", _best_of(lambda: mfcc(x, sample_rate=SPEECH_RATE), args.repeats),
        out.shape[0])
    psf_kw = dict(rate=100.0, win_length_s=0.025, lifter=22, floor="eps", filter_edges="fft_bin", framing="psf")
    out = mfcc(x, sample_rate=SPEECH_RATE, **psf_kw)
    add("hierface mfcc, psf settings (25 ms / 100 Hz)",
        _best_of(lambda: mfcc(x, sample_rate=SPEECH_RATE, **psf_kw), args.repeats), out.shape[0])
    try:
        import python_speech_features as psf

        ref = psf.mfcc(x, samplerate=SPEECH_RATE, winfunc=np.hamming)
        add("python_speech_features.mfcc (25 ms / 100 Hz)",
            _best_of(lambda: psf.mfcc(x, samplerate=SPEECH_RATE, winfunc=np.hamming), args.repeats), ref.shape[0])
    except ImportError:
        pass

    result = {
        "benchmark": "bench_mfcc",
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "cpu": _cpu(), "commit": _commit(),
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                    "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")},
        "audio": {"source": source, "seconds": round(dur, 2), "sample_rate": SPEECH_RATE},
        "results": rows,
    }
    width = max(len(r["task"]) for r in rows)
    print(f"audio: {source}, {dur:.1f} s at {SPEECH_RATE} Hz")
    print(f"{'task':<{width}}  {'seconds':>8}  {'x real time':>11}  {'frames':>7}")
    for r in rows:
        print(f"{r['task']:<{width}}  {r['seconds']:>8.3f}  {r['x_real_time']:>11.1f}  {r['frames']:>7}")
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
