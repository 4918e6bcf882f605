"""CPU of a live session's speech path per video frame, for each speech front end.

A ``hierface serve`` session turns each audio chunk into speech rows (the front end's causal form,
:class:`hierface.live.features.StreamingSpeech`) and those into mouth rows (the trajectory
regressor's window, :class:`hierface.live.window.StreamingWindow`); the renderer then draws the
frame (``benchmarks/bench_live_frame.py`` measures that part). The VTLN front ends compute every
candidate warp's cepstra, so they cost more here than ``cmn``: this says how much.

For each model given (e.g. one trained with ``--speech-frontend cmn`` and one with the default
``vtln``), in turn and ``--repeats`` times interleaved: a session's speech path is built as
:class:`hierface.live.session.LiveSession` builds it (one BLAS thread, as ``hierface serve``
holds), and ``--seconds`` of LibriVox speech (``../shared/data/speech/librivox``, looped) are pushed
through it in 20 ms chunks. The figure is the process CPU per 25 fps video frame, median over the
repeats, and its ratio to the first model's.

Usage::

    .venv/bin/python benchmarks/bench_live_speech.py --model bench_work/m2 --model bench_work/m2v \\
        [--seconds 60] [--repeats 5] --json benchmarks/results/live_speech.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from bench_visual_speech import _commit, _cpu  # noqa: E402  (a sibling script: benchmarks/ is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
SPEECH = ROOT.parent / "shared" / "data" / "speech" / "librivox"
CHUNK_S = 0.02
FPS = 25


def speech_signal(seconds: float, rate: int) -> np.ndarray:
    """``seconds`` of the LibriVox sentences at ``rate``, looped."""
    from hierface.speech.audio import load_speech

    clips = [load_speech(p, sample_rate=rate)[0] for p in sorted(SPEECH.glob("*.wav"))]
    if not clips:
        raise SystemExit(f"no LibriVox sentences in {SPEECH}")
    sig = np.concatenate(clips)
    n = int(seconds * rate)
    return np.resize(sig, n).astype(np.float32)


def run_once(live, signal: np.ndarray) -> tuple[float, int]:
    """CPU seconds to stream ``signal`` through a fresh session's speech path; mouth rows made."""
    from hierface.live.features import StreamingSpeech
    from hierface.live.window import StreamingWindow, stream_mfcc

    method = live.method(None)
    predictor = live.predictor(method)
    lookahead = live.lookahead_frames(method, None)
    rate = live.synth.speech_model.sample_rate
    step = int(round(CHUNK_S * rate))
    t0 = time.process_time()
    speech = StreamingSpeech(live.synth.speech_model, live.prior_mean, prior_var=live.prior_var,
                             n_mfcc=stream_mfcc(predictor))
    window = StreamingWindow(predictor, lookahead=lookahead)
    rows = 0
    for i in range(0, len(signal), step):
        rows += len(window.push(speech.push(signal[i:i + step])))
    rows += len(window.push(speech.flush()))
    return time.process_time() - t0, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", action="append", required=True, help="a trained model (give several)")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "live_speech.json"))
    args = ap.parse_args()

    from hierface.cluster.budget import hold_thread_budget
    from hierface.live.engine import LiveModel

    hold_thread_budget(1)
    lives = {m: LiveModel(m, idle=False) for m in args.model}
    rate = next(iter(lives.values())).synth.speech_model.sample_rate
    signal = speech_signal(args.seconds, rate)
    frames = args.seconds * FPS
    cpu: dict[str, list[float]] = {m: [] for m in lives}
    for live in lives.values():  # warm-up: imports, first allocations
        run_once(live, signal[: rate])
    for _ in range(args.repeats):
        for m, live in lives.items():
            secs, rows = run_once(live, signal)
            cpu[m].append(secs / frames * 1000.0)
    base = statistics.median(cpu[args.model[0]])
    out = {"host": {"cpu": _cpu(), "python": platform.python_version()}, "commit": _commit(),
           "date": time.strftime("%Y-%m-%d %H:%M"), "seconds": args.seconds, "repeats": args.repeats,
           "command": "benchmarks/bench_live_speech.py " + " ".join(f"--model {m}" for m in args.model)
           + f" --seconds {args.seconds:g} --repeats {args.repeats}", "models": {}}
    for m, live in lives.items():
        med = statistics.median(cpu[m])
        out["models"][m] = {"frontend": live.synth.speech_model.frontend, "method": live.method(None),
                            "cpu_ms_per_frame": round(med, 3), "runs_ms": [round(x, 3) for x in cpu[m]],
                            "ratio": round(med / base, 3)}
        print(f"{m}: {live.synth.speech_model.frontend}, {med:.2f} ms CPU per {FPS} fps frame "
              f"({med / base:.2f}x the first)")
    dest = Path(args.json)
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
