"""Learning curve of the speech -> mouth methods: 3, 9 and 21 minutes of GRID s1, scored on the dev clips.

The hierarchy (the representation both sides are measured in) is the 9-minute model2 that
``bench_visual_speech.py`` trains under ``--work``; this script encodes the `extra` clips through
its mouth node, trains every speech -> mouth method on the first 60 `train` sentences (3 minutes),
on `train` (9 minutes) and on `train` + `extra` (21 minutes), and scores each on the 20 `dev` clips
with the same metrics as ``hierface evaluate``::

    .venv/bin/python benchmarks/bench_learning_curve.py            # after bench_visual_speech.py
    .venv/bin/python benchmarks/bench_learning_curve.py --sizes 3,9

Prints a table (method x minutes) and writes ``benchmarks/results/learning_curve.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_visual_speech import _commit, _cpu, ensure_corpus  # noqa: E402

METHODS = ["select", "regress", "hmcm", "sam", "nearest_frame", "mean_mouth", "mismatched_audio"]
COLUMNS = ("rms_shape_px", "rms_luminance", "mouth_open_corr", "opening_amplitude_ratio", "silence_opening_px")


def main() -> None:
    from threadpoolctl import threadpool_limits

    from hierface.corpus.store import Corpus
    from hierface.evaluation.speech_eval import (EvaluationResult, NearestFrame, NodeGeometry, corpus_silences,
                                                 encode_corpus_node, score_observations)
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.speech.activity import silent_frames
    from hierface.synthesis.pipeline import Observation, SpeechSynthesiser
    from hierface.synthesis.stage import node_observations, speech_node

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", default=str(ROOT / "bench_work"))
    ap.add_argument("--sizes", default="3,9,21", help="minutes: any of 3, 9, 21")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "learning_curve.json"),
                    help="results file (rewritten after every size, so a crash keeps the finished sizes)")
    args = ap.parse_args()
    work = Path(args.work)
    log = work / "bench_learning_curve.log"
    model_dir = work / "m2"
    if not (model_dir / "manifest.json").exists():
        raise SystemExit(f"{model_dir} is missing: run benchmarks/bench_visual_speech.py first")
    threadpool_limits(1)
    model = HierarchicalModel.load(model_dir)
    node = speech_node(model)
    train = node_observations(model, Corpus(work / "s1_train"), node)
    dev_corpus = Corpus(ensure_corpus(work, "dev", log))
    sizes = [int(s) for s in args.sizes.split(",")]
    extra: list = []
    if 21 in sizes:
        ec = Corpus(ensure_corpus(work, "extra", log))
        C = encode_corpus_node(model, ec, node, progress=True)
        extra = [Observation(o.name, C[o.frame_start:o.frame_stop], ec.observation_audio(o.name), ec.audio_sample_rate,
                             ec.fps, silent_frames(o.words, o.n_frames, fps=ec.fps) if o.words else None)
                 for o in ec.observations]
    Cd = encode_corpus_node(model, dev_corpus, node, progress=True)
    dev = [Observation(o.name, Cd[o.frame_start:o.frame_stop], dev_corpus.observation_audio(o.name),
                       dev_corpus.audio_sample_rate, dev_corpus.fps) for o in dev_corpus.observations]
    geom = NodeGeometry(model.node_model(node), tuple(model.spec.node(node).landmarks))
    sets = {3: train[:60], 9: train, 21: train + extra}
    out = {"host": _cpu(), "commit": _commit(), "date": time.strftime("%Y-%m-%d"), "sizes": {}}
    for minutes in sizes:
        obs = sets[minutes]
        t0 = time.perf_counter()
        synth = SpeechSynthesiser.fit(obs, node=node, methods=["sam", "hmcm", "regress"], seed=0)
        fit_s = time.perf_counter() - t0
        result = EvaluationResult()
        score_observations(geom, synth, dev, methods=METHODS, result=result, nearest=NearestFrame(synth, obs),
                           silences=corpus_silences(dev_corpus), mismatch_method="select")
        summary = result.summary()
        out["sizes"][minutes] = {"n_observations": len(obs), "fit_s": round(fit_s, 1),
                                 "regress_window": list(synth.synths["regress"].context_),
                                 "methods": {m: {c: summary[m][c]["mean"] for c in COLUMNS} for m in summary}}
        base = summary.get("mean_mouth")
        if base:
            for m, row in out["sizes"][minutes]["methods"].items():
                row["shape_ratio"] = row["rms_shape_px"] / base["rms_shape_px"]["mean"]
                row["luminance_ratio"] = row["rms_luminance"] / base["rms_luminance"]["mean"]
        dest = Path(args.json)
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
        print(f"{minutes} min ({len(obs)} sentences): fitted in {fit_s:.0f} s", flush=True)
    lines = ["| method | " + " | ".join(f"{m} min: shape px / lum / open r / amplitude / silence px" for m in sizes) + " |",
             "|---|" + "---|" * len(sizes)]
    for method in METHODS:
        cells = []
        for m in sizes:
            v = out["sizes"][m]["methods"].get(method)
            cells.append("-" if v is None else " / ".join("-" if not np.isfinite(v[c]) else f"{v[c]:.3g}"
                                                          for c in COLUMNS))
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    print("\n".join(lines))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
