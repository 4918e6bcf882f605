"""Does the mouth rest in the pauses of speech the model never saw? Opening in pauses, with the rest gate and without.

For a trained model (default ``bench_work/m2``, which ``benchmarks/bench_visual_speech.py`` builds) it
drives the saved speech stage with inputs made here from the LibriVox sentences in
``../shared/data/speech/librivox`` (so anyone with the shared data gets the same inputs):

* ``pause`` -- sentence 0870, 1.2 s of near-silence (seeded noise at -70 dBFS), sentence 0890;
* ``pause_digital`` -- the same with digital silence (zeros) in the gap, as text-to-speech or a muted
  microphone give;
* ``pause_noise`` -- ``pause`` with seeded white noise 30 dB below the speech's RMS over the whole of it
  (a quiet room);
* ``librivox_49s`` -- the five sentences twice over (49.5 s), as the README's animate commands give them.

Per input and method (``regress``, ``select``, ``hmcm`` where the stage has it), the inner-lip opening
(px) of the predicted mouth (decoded shape, at the model's frame rate) is averaged over the input's
pauses (energy silences of at least 0.5 s, :func:`hierface.speech.activity.energy_silence`) and over
the rest; ``regress`` and ``select`` also without the rest gate (``rest_gate=False`` at prediction, same
fitted regressor). The reference is the training speaker's own mean opening in the training corpus's
aligned silences (landmarked), and in its speech.

Usage::

    .venv/bin/python benchmarks/bench_rest.py [--model bench_work/m2] [--train-corpus bench_work/s1_train] \\
        [--json benchmarks/results/rest.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from bench_visual_speech import _commit, _cpu  # noqa: E402  (a sibling script: benchmarks/ is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
SPEECH = ROOT.parent / "shared" / "data" / "speech" / "librivox"
RATE = 16000
PAUSE_S = 1.2
MIN_PAUSE_S = 0.5


def _sentence(stem: str) -> np.ndarray:
    from hierface.speech.audio import load_speech

    path = SPEECH / f"sense_and_sensibility_01_austen_64kb-{stem}.wav"
    if not path.exists():
        raise SystemExit(f"missing {path}: the LibriVox sentences of ../shared/data/speech/librivox")
    return load_speech(path, sample_rate=RATE)[0].astype(np.float64)


def make_inputs() -> dict[str, np.ndarray]:
    """The four inputs (16 kHz mono float), the same on every run."""
    rng = np.random.default_rng(0)
    a, b = _sentence("0870"), _sentence("0890")
    gap = 10 ** (-70 / 20) * rng.standard_normal(int(PAUSE_S * RATE))
    pause = np.concatenate([a, gap, b])
    rms = float(np.sqrt(np.mean(np.concatenate([a, b]) ** 2)))
    noisy = pause + rms * 10 ** (-30 / 20) * rng.standard_normal(len(pause))
    five = [_sentence(s) for s in ("0870", "0880", "0890", "0920", "0930")]
    digital = np.concatenate([a, np.zeros(len(gap)), b])
    return {"pause": pause, "pause_digital": digital, "pause_noise": noisy, "librivox_49s": np.concatenate(five + five)}


def training_reference(model, corpus) -> dict:
    """The training speaker's mean landmarked opening in the aligned silences and in the speech."""
    from hierface.evaluation.speech_eval import corpus_silences
    from hierface.evaluation.voices import landmark_openings

    opening, silent = landmark_openings(corpus), corpus_silences(corpus)
    sil = np.concatenate([opening[n][m] for n, m in silent.items()])
    speech = np.concatenate([opening[n][~m] for n, m in silent.items()])
    return {"silence_px": float(np.nanmean(sil)), "speech_px": float(np.nanmean(speech)),
            "n_observations": len(silent)}


def measure(model, synth, signal: np.ndarray, fps: float) -> dict:
    from hierface.evaluation.voices import predicted_opening
    from hierface.speech.activity import energy_silence

    n = int(round(len(signal) / RATE * fps))
    pauses = energy_silence(signal, sample_rate=RATE, n_frames=n, rate=fps, min_frames=int(round(MIN_PAUSE_S * fps)))
    out = {"seconds": round(len(signal) / RATE, 2), "pause_frames": int(pauses.sum()), "frames": n, "methods": {}}
    reg = synth.synths.get("regress")
    saved_gate = None if reg is None else reg.rest_gate
    for method in ("regress", "select", "hmcm"):
        base = "regress" if method == "select" else method
        if base not in synth.synths:
            continue
        gates = (True, False) if base == "regress" and reg.has_rest_gate else (None,)
        for gate in gates:
            if gate is not None:
                reg.rest_gate = gate
            op = predicted_opening(model, synth, signal.astype(np.float32), RATE, n_frames=n, fps=fps, method=method)
            key = method if gate in (None, True) else f"{method}_no_gate"
            out["methods"][key] = {"pause_px": float(np.mean(op[pauses])) if pauses.any() else None,
                                   "speech_px": float(np.mean(op[~pauses]))}
        if reg is not None:
            reg.rest_gate = saved_gate
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=str(ROOT / "bench_work" / "m2"))
    ap.add_argument("--train-corpus", help="the model's training corpus, if it has moved (the reference)")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "rest.json"))
    args = ap.parse_args()

    from hierface.hierarchy.model import HierarchicalModel
    from hierface.synthesis.stage import load_speech_stage, model_corpus

    model = HierarchicalModel.load(args.model)
    synth = load_speech_stage(model)
    corpus = model_corpus(model, args.train_corpus)
    fps = float(corpus.fps)
    result = {"host": {"cpu": _cpu(), "python": platform.python_version()}, "commit": _commit(),
              "date": time.strftime("%Y-%m-%d %H:%M"), "model": args.model,
              "speech_frontend": synth.speech_model.frontend,
              "command": "benchmarks/bench_rest.py --model " + args.model
              + (f" --train-corpus {args.train_corpus}" if args.train_corpus else ""),
              "reference": training_reference(model, corpus), "inputs": {}}
    print(f"training speaker: {result['reference']['silence_px']:.2f} px in the aligned silences, "
          f"{result['reference']['speech_px']:.2f} px in speech")
    for name, signal in make_inputs().items():
        r = result["inputs"][name] = measure(model, synth, signal, fps)
        cells = ", ".join(f"{m} {v['pause_px']:.2f}" if v["pause_px"] is not None else f"{m} -"
                          for m, v in r["methods"].items())
        print(f"{name} ({r['seconds']} s, {r['pause_frames']} pause frames): opening in pauses {cells}")
    dest = Path(args.json)
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
