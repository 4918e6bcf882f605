"""Anyone's voice drives the head: mouth-opening r on other speakers, on the own voice and on espeak-ng.

For a trained model (``hierface train CORPUS --hierarchy model2 --out MODEL``) it measures (issue 19):

* ``other`` -- the five ``grid_other`` GRID speakers (one clip each): each clip's own sentence drives
  the model; r of the predicted mouth opening (inner-lip height of the decoded mouth shape) against
  the opening the landmarker reads from that speaker's own video, and against the other four videos
  (``mismatched``);
* ``dev`` -- the 20 GRID s1 ``dev`` clips (own voice): the same r, plus ``hierface evaluate``'s
  held-out figures (shape RMS, r against the encoded mouth);
* ``tts`` -- espeak-ng (en-us) speech of each ``dev`` transcript, the predicted opening warped onto
  the s1 recording of the same sentence by the word boundaries (espeak-ng's word events against the
  GRID alignment) and correlated with s1's real opening over the words.

With ``--frontends`` it also refits the model's speech stage in memory with each named speech front
end (``hierface.speech.frontend``) and measures each the same way. From a fresh clone after
``make install``::

    .venv/bin/python benchmarks/bench_voices.py --model MODEL --train-corpus CORPUS
    .venv/bin/python benchmarks/bench_voices.py --model MODEL --train-corpus CORPUS --frontends cmn,cmvn,vtln

Corpora it needs (grid_other, s1 dev) are built under ``--work`` (default ``bench_work/``, reused).
Prints a table and writes ``benchmarks/results/voices.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench_visual_speech import _commit, _cpu  # noqa: E402  (a sibling script: benchmarks/ is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
HIERFACE = [sys.executable, "-m", "hierface.cli"]


def build_corpus(videos: list[str], out: Path, log: Path, *, align_dir: Path | None = None) -> Path:
    """``hierface corpus build`` (a finished corpus is reused)."""
    args = ["-q", "corpus", "build", *videos, "--out", str(out), "--jobs", "2"]
    if align_dir is not None:
        args += ["--align-dir", str(align_dir)]
    with open(log, "a", encoding="utf-8") as fh:
        proc = subprocess.run(HIERFACE + args, stdout=fh, stderr=subprocess.STDOUT)
    if proc.returncode:
        raise SystemExit(f"hierface corpus build failed (exit {proc.returncode}); see {log}")
    return out


def voice_corpora(work: Path, log: Path):
    """The five ``grid_other`` speakers' corpus and the GRID s1 ``dev`` corpus under ``work`` (built there
    once, reused): ``(other, dev)`` as :class:`~hierface.corpus.store.Corpus`."""
    from hierface.corpus.store import Corpus

    other = Corpus(build_corpus(sorted(str(p) for p in (DATA / "grid_other").glob("*.mpg")), work / "grid_other",
                                log))
    dev_dir = DATA / "grid_s1" / "dev"
    dev = Corpus(build_corpus(sorted(str(p) for p in dev_dir.glob("*.mpg")), work / "s1_dev", log,
                              align_dir=dev_dir))
    return other, dev


def dev_observations(model, dev, node: str) -> list:
    """The ``dev`` clips as speech-stage observations: ``node``'s parameters encoded from their frames,
    with their audio."""
    from hierface.evaluation.speech_eval import encode_corpus_node
    from hierface.synthesis.pipeline import Observation

    C = encode_corpus_node(model, dev, node)
    return [Observation(o.name, C[o.frame_start:o.frame_stop], dev.observation_audio(o.name), dev.audio_sample_rate,
                        dev.fps) for o in dev.observations]


def dev_figures(model, synth, dev_obs, methods: list[str]) -> dict:
    """``hierface evaluate``'s held-out figures of ``synth`` on the encoded dev observations."""
    from hierface.evaluation.speech_eval import EvaluationResult, NodeGeometry, corpus_silences, score_observations

    geom = NodeGeometry(model.node_model(synth.node), tuple(model.spec.node(synth.node).landmarks))
    res = EvaluationResult()
    score_observations(geom, synth, dev_obs["obs"], methods=methods + ["mean_mouth"], result=res,
                       silences=dev_obs["silences"])
    s = res.summary()
    base = s["mean_mouth"]["rms_shape_px"]["mean"]
    return {m: {"rms_shape_px": s[m]["rms_shape_px"]["mean"], "shape_ratio": s[m]["rms_shape_px"]["mean"] / base,
                "rms_luminance": s[m]["rms_luminance"]["mean"], "mouth_open_corr": s[m]["mouth_open_corr"]["mean"]}
            for m in methods}


def measure(model, synth, *, other, dev, dev_obs, methods: list[str]) -> dict:
    """Every figure of the issue for one speech stage and each method."""
    from hierface.evaluation.voices import cross_speaker, tts_against_speaker

    sm = synth.speech_model
    out: dict = {"speech_frontend": f"{sm.frontend}:{sm.n_mfcc}", "methods": {}}
    from hierface.synthesis.pipeline import SYNTHESIS_METHODS

    methods = [m for m in methods if SYNTHESIS_METHODS[m][0] in synth.synths]  # a refitted stage: regressor only
    held = dev_figures(model, synth, dev_obs, methods)
    for m in methods:
        t0 = time.perf_counter()
        o = cross_speaker(model, synth, other, method=m)
        d = cross_speaker(model, synth, dev, method=m)
        t = tts_against_speaker(model, synth, dev, method=m)
        row = {"other_r": o["own"], "other_mean_r": o["mean_own"], "other_min_r": o["min_own"],
               "other_mismatched_r": o["mean_mismatched"], "other_margin": o["margin"],
               "dev_r": d["mean_own"], "dev_mismatched_r": d["mean_mismatched"],
               "tts_r": t["mean"], "tts_skipped": t["skipped"], **{f"dev_{k}": v for k, v in held[m].items()},
               "seconds": round(time.perf_counter() - t0, 1)}
        row["gap_to_dev"] = row["dev_r"] - row["other_mean_r"]
        out["methods"][m] = row
    return out


def validate_render(model, model_dir: str, synth, other, work: Path, log: Path, *, method: str = "select") -> dict:
    """Check the cheap measure once: render each other speaker's sentence, landmark the render.

    Returns, per clip, r of the render's landmarked opening against the speaker's own video
    (the issue's original measure) and against the decoded-shape opening (the cheap measure)."""
    from hierface.corpus.store import Corpus
    from hierface.evaluation.voices import correlate_openings, cross_speaker, landmark_openings

    out = work / "renders"
    out.mkdir(exist_ok=True)
    videos = []
    for o in other.observations:
        mp4 = out / f"{o.name}.mp4"
        if not mp4.exists():
            with open(log, "a", encoding="utf-8") as fh:
                speech = str(DATA / "grid_other" / f"{o.name}.mpg")
                subprocess.run(HIERFACE + ["-q", "animate", model_dir, "--speech", speech,
                                           "--method", method, "--fps", "25", "--out", str(mp4)],
                               stdout=fh, stderr=subprocess.STDOUT, check=True)
        videos.append(str(mp4))
    rendered = landmark_openings(Corpus(build_corpus(videos, work / "renders_corpus", log)))
    truth = landmark_openings(other)
    cheap = cross_speaker(model, synth, other, method=method)
    per = {n: {"render_vs_own_video": correlate_openings(rendered[n], truth[n]),
               "cheap_vs_own_video": cheap["own"][n],
               "render_vs_cheap": correlate_openings(rendered[n], cheap["predicted"][n])} for n in truth}
    mis = [correlate_openings(rendered[n], truth[m]) for n in truth for m in truth if m != n]
    mean = {k: float(np.mean([v[k] for v in per.values()])) for k in ("render_vs_own_video", "render_vs_cheap")}
    return {"per_clip": per, "mean_render_vs_own_video": mean["render_vs_own_video"],
            "mean_cheap_vs_own_video": cheap["mean_own"],
            "mean_render_vs_cheap": mean["render_vs_cheap"],
            "mean_render_vs_mismatched_video": float(np.mean(mis))}


def _mouth_crop(frame: np.ndarray, mouth: np.ndarray, *, size: int = 96) -> np.ndarray:
    """A square crop around the lip landmarks (20, 2), scaled to ``size`` px."""
    import cv2

    cx, cy = mouth.mean(axis=0)
    half = max(np.ptp(mouth[:, 0]) * 0.9, 20.0)
    x0, y0 = int(max(cx - half, 0)), int(max(cy - half, 0))
    crop = frame[y0:int(cy + half), x0:int(cx + half)]
    return cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=cv2.INTER_AREA)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = np.vstack([img, np.full((16, img.shape[1], 3), 255, np.uint8)])
    cv2.putText(out, text, (2, out.shape[0] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def frame_strip(model_dir: str, other, train_corpus, work: Path, log: Path, *, clip: str = "lbbc2a",
                text: str = "bin blue at f two now", step: int = 2, n: int = 30) -> list[Path]:
    """PNG strips: the s1 head's mouth driven by ``clip``'s voice under her own mouth, and driven by
    espeak-ng saying ``text`` with its words under the frames."""
    import av
    import cv2
    import soundfile as sf

    from hierface.synthspeaker.tts import synthesize

    mouth_s1 = np.nanmean(np.asarray(train_corpus.landmarks[:500], np.float64)[:, 48:68], axis=0)
    utt = synthesize(text)
    wav = work / "strip_tts.wav"
    sf.write(wav, utt.audio, utt.rate)
    outs = []
    for name, speech in (("other", DATA / "grid_other" / f"{clip}.mpg"), ("tts", wav)):
        mp4 = work / f"strip_{name}.mp4"
        with open(log, "a", encoding="utf-8") as fh:
            subprocess.run(HIERFACE + ["-q", "animate", model_dir, "--speech", str(speech), "--fps", "25",
                                       "--out", str(mp4)], stdout=fh, stderr=subprocess.STDOUT, check=True)
        with av.open(str(mp4)) as c:
            frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
        first = 10 if name == "other" else 0
        idx = list(range(first, min(len(frames), first + n * step), step))
        rendered = [_mouth_crop(frames[i], mouth_s1) for i in idx]
        if name == "other":
            o = next(ob for ob in other.observations if ob.name == clip)
            lm = np.asarray(other.landmarks, np.float64)
            real = [_mouth_crop(other.frame(o.frame_start + i), lm[o.frame_start + i, 48:68]) for i in idx]
            rows = [np.hstack([_label(r, f"{clip} {i}") for r, i in zip(real, idx)]),
                    np.hstack([_label(r, f"s1 head {i}") for r, i in zip(rendered, idx)])]
        else:
            def word_at(i):
                t = (i + 0.5) / 25.0
                return next((w.word for w in utt.words if w.start <= t < w.end), "")
            rows = [np.hstack([_label(r, f"{i} {word_at(i)}") for r, i in zip(rendered, idx)])]
        png = work / f"strip_{name}.png"
        cv2.imwrite(str(png), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
        outs.append(png)
    return outs


def table(rows: dict[str, dict]) -> str:
    cols = ["other_mean_r", "other_min_r", "other_mismatched_r", "other_margin", "dev_r", "gap_to_dev",
            "dev_mouth_open_corr", "dev_rms_shape_px", "dev_shape_ratio", "tts_r"]
    lines = ["| front end / method | " + " | ".join(cols) + " | per speaker |", "|---|" + "---|" * (len(cols) + 1)]
    for name, row in rows.items():
        per = " ".join(f"{v:.2f}" for v in row["other_r"].values())
        lines.append(f"| {name} | " + " | ".join(f"{row[c]:.3f}" for c in cols) + f" | {per} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="a trained model (model2 on GRID s1 train) with a speech stage")
    ap.add_argument("--train-corpus", help="its training corpus, if it has moved (needed for --frontends)")
    ap.add_argument("--work", default=str(ROOT / "bench_work"), help="where the corpora go (reused)")
    ap.add_argument("--methods", default="select,regress", help="synthesis methods to measure")
    ap.add_argument("--frontends", default="",
                    help="also refit the speech stage with these front ends (NAME or NAME:N_MFCC), in memory")
    ap.add_argument("--skip-saved", action="store_true", help="measure only the refitted stages")
    ap.add_argument("--validate-render", action="store_true",
                    help="also render the other speakers' sentences with the saved stage and landmark the renders "
                         "(checks the decoded-shape measure against the rendered one)")
    ap.add_argument("--regress-model", default="mlp", choices=("mlp", "ridge"),
                    help="regressor of the refitted stages (ridge: quick; mlp: what hierface train fits)")
    ap.add_argument("--strip", action="store_true",
                    help="also write frame strips (PNG, under --work) of the saved model driven by a female GRID "
                         "speaker and by espeak-ng")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "voices.json"))
    args = ap.parse_args()

    from hierface.evaluation.speech_eval import corpus_silences
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.synthesis.stage import load_speech_stage

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    log = work / "bench_voices.log"
    other, dev = voice_corpora(work, log)
    model = HierarchicalModel.load(args.model)
    saved = load_speech_stage(model)
    node = saved.node
    dev_obs = {"obs": dev_observations(model, dev, node), "silences": corpus_silences(dev)}
    methods = [m for m in args.methods.split(",") if m]
    results = {"host": {"cpu": _cpu(), "python": platform.python_version()}, "commit": _commit(),
               "date": time.strftime("%Y-%m-%d"), "model": str(args.model),
               "command": "benchmarks/bench_voices.py " + " ".join(sys.argv[1:]), "stages": {}}
    rows = {}
    if args.validate_render:
        v = validate_render(model, args.model, saved, other, work, log)
        results["render_validation"] = v
        print(json.dumps({k: x for k, x in v.items() if k != "per_clip"}, indent=1), flush=True)
    if args.strip:
        from hierface.synthesis.stage import model_corpus

        for png in frame_strip(args.model, other, model_corpus(model, args.train_corpus), work, log):
            print(f"wrote {png}")
    stages = [] if args.skip_saved else [("saved", saved)]
    for fe in [f for f in args.frontends.split(",") if f]:
        stages.append((fe, _refit(model, node, fe, args.train_corpus, args.regress_model)))
    for name, synth in stages:
        res = measure(model, synth, other=other, dev=dev, dev_obs=dev_obs, methods=methods)
        results["stages"][name] = res
        for m, row in res["methods"].items():
            rows[f"{name} ({res['speech_frontend']}) / {m}"] = row
        print(table({k: v for k, v in rows.items() if k.startswith(name + " ")}), flush=True)
    print("\n" + table(rows))
    dest = Path(args.out)
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(results, indent=2, default=_jsonable) + "\n", encoding="utf-8")
    print(f"\nwrote {dest}")


def _refit(model, node: str, frontend: str, corpus, regress_model: str):
    """The speech stage refitted with ``frontend`` (``NAME`` or ``NAME:N_MFCC``; regressor only), in memory."""
    from hierface.synthesis.pipeline import REGRESS_DEFAULTS, SpeechSynthesiser
    from hierface.synthesis.stage import model_corpus, node_observations

    obs = node_observations(model, model_corpus(model, corpus), node)
    opts = dict(REGRESS_DEFAULTS) if regress_model == "mlp" else {"model": "ridge"}
    t0 = time.perf_counter()
    name, _, n_mfcc = frontend.partition(":")
    synth = SpeechSynthesiser.fit(obs, node=node, methods=["regress"], speech_frontend=name,
                                  speech_n_mfcc=int(n_mfcc or 13), regress_options=opts)
    print(f"refitted the speech stage with front end {frontend} ({regress_model}) in "
          f"{time.perf_counter() - t0:.0f} s", flush=True)
    return synth


def _jsonable(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(f"not JSON: {type(x)}")


if __name__ == "__main__":
    main()
