"""Accuracy cost of a bounded lookahead: live (causal CMN, lookahead L) against real held-out mouths.

Usage (from a fresh clone after ``make install``)::

    .venv/bin/python benchmarks/bench_lookahead.py --model MODEL --corpus DEV_CORPUS \\
        [--lookahead-ms 0,40,80,120,200,480] [--method regress] [--json benchmarks/results/live_lookahead.json]

The dev corpus's mouths are encoded with the model (the truth, 25 fps, interpolated to 50 Hz);
every clip's audio is run through the live computation (:func:`hierface.live.offline.live_mouth_track`:
causal CMN from the training mean, the window predictor with each lookahead) and, as the reference,
through the offline path (per-recording CMN, full context: ``SpeechSynthesiser.predict``). Printed per
lookahead: RMSE of the mouth's appearance vector ``c`` relative to the mean-mouth baseline (predicting
0; lower is better, 1 = no better than a still mouth) and the correlation of mode 0 (mostly the opening).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from bench_live import emit  # this folder's benchmark helpers


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--corpus", required=True, help="held-out corpus (e.g. the GRID dev clips)")
    ap.add_argument("--method", default=None)
    ap.add_argument("--lookahead-ms", default="0,40,80,120,200,480")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()

    from hierface.corpus.store import Corpus
    from hierface.evaluation.speech_eval import encode_corpus_node
    from hierface.live.engine import LiveModel
    from hierface.live.offline import live_mouth_track
    from hierface.synthesis.pipeline import to_param_rate

    live = LiveModel(args.model, idle=False)
    method = live.method(args.method)
    corpus = Corpus(args.corpus)
    t0 = time.perf_counter()
    truth_all = encode_corpus_node(live.model, corpus, live.node)
    clips = []
    for o in corpus.observations:
        c = np.asarray(truth_all[o.frame_start:o.frame_stop], np.float64)
        if not np.isfinite(c).all():
            continue
        clips.append((o.name, to_param_rate(c, fps=corpus.fps), corpus.observation_audio(o.name)))
    print(f"{len(clips)} clips encoded in {time.perf_counter() - t0:.0f} s")
    sr = corpus.audio_sample_rate

    def score(preds) -> dict:
        err, base, r0 = [], [], []
        for (_, truth, _), p in zip(clips, preds):
            n = min(len(truth), len(p))
            err.append(((p[:n] - truth[:n]) ** 2).sum(axis=1))
            base.append((truth[:n] ** 2).sum(axis=1))
            r0.append(np.corrcoef(p[:n, 0], truth[:n, 0])[0, 1])
        e, b = np.concatenate(err), np.concatenate(base)
        return {"rmse_vs_mean_mouth": round(float(np.sqrt(e.mean() / b.mean())), 4),
                "mode0_r": round(float(np.nanmean(r0)), 4)}

    rows = {}
    offline = [live.synth.predict(a, sr, method=method, n_frames=len(t), output="regress")
               if method == "regress" else live.synth.predict(a, sr, method=method, n_frames=len(t))
               for _, t, a in clips]
    rows["offline_full_context"] = score(offline)
    pred = live.predictor(method)
    for ms in [float(x) for x in args.lookahead_ms.split(",")]:
        L = live.lookahead_frames(method, ms)
        preds = [live_mouth_track(live, a, sr, method=method, lookahead=L) for _, _, a in clips]
        rows[f"live_{int(20 * L)}ms"] = score(preds)
    out = {"model": args.model, "corpus": args.corpus, "method": method, "context": [pred.past, pred.future],
           "n_clips": len(clips), "date": time.strftime("%Y-%m-%d"), "results": rows}
    emit(out, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
