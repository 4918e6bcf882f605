"""Other voices against a known truth: the synthetic speaker's sentences re-spoken by other espeak-ng voices.

Issue 19 ("anyone's voice drives the head") is otherwise measured on five ``grid_other`` sentences,
where the truth is another person's mouth. Here the truth is the same face: the synthetic speaker of
``bench_regress_variants.py --truth`` (``--minutes`` of espeak-ng speech, seed ``--seed``; its dlib
corpus and a model2 on it, built once under ``WORK/truth_speaker_s{seed}_{minutes}min`` and reused)
has each clip's sentence spoken again by other voices (:mod:`hierface.synthspeaker.respeak`: same
text, same silent lead and tail, only the voice differs), and the generator's face, driven by the new
phoneme timings, gives the true inner-lip opening for each rendition -- no video is rendered.

For each speech front end of ``--frontends`` (``hierface train --speech-frontend``) and each of
``--folds`` folds over the clips (the folds of ``--truth``), the speech stage's trajectory regressor
(``REGRESS_DEFAULTS``; no HMCM) is fitted on the fold's training clips (their corpus audio, as
``hierface train`` fits; once per seed of ``--seeds``, each clip's r then averaged over the seeds) and
driven by each held-out clip's sentence in

* ``training-corpus`` -- the clip's own audio as the corpus stores it (what ``--truth`` measures),
* ``training`` -- the speaker's own voice and settings re-spoken (the same speech),
* each other voice of ``--voices`` (:func:`hierface.synthspeaker.respeak.parse_voice`).

Re-spoken audio goes through the same AAC encoding and decoding as the corpus's clips (``--channel
aac``, the default), so only the voice differs: the stage is fitted on AAC-decoded speech, and raw
espeak-ng audio (``--channel none``) costs the ``cmn`` front end about 0.015 in r on the training
voice itself (0.808 against 0.822), a channel effect the other front ends do not show.

Per front end, voice and method (``regress``, ``select``): mean and median r of the synthesised
inner-lip height (the decoded mouth shape, at 25 fps) against that rendition's true opening, and the
``mismatched`` baseline (the same prediction against every other held-out clip's truth in that
voice). Each front end is also compared with ``cmn`` clip by clip (mean paired difference of r and
its standard error). From a fresh clone after ``make install``::

    .venv/bin/python benchmarks/bench_truth_voices.py --seeds 0,1,2 \
        --voices "en-us+f3,en+f2,en-gb-scotland,en-us+m3,-@1.25@25,-@0.8@-20" --json benchmarks/results/truth_voices.json

(about 15 minutes on 2 busy cores; the defaults are these voices and seeds).

Prints a table and writes ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from bench_visual_speech import _commit, _cpu  # noqa: E402  (a sibling script: benchmarks/ is on sys.path)
from bench_regress_variants import truth_world  # noqa: E402
from bench_voices import _jsonable  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: Other voices: a US woman's timbre, a British woman's, a Scottish accent, a US man's timbre, and the
#: speaker's own voice 25 % faster and higher, 20 % slower and lower.
DEFAULT_VOICES = "en-us+f3,en+f2,en-gb-scotland,en-us+m3,-@1.25@25,-@0.8@-20"


def corpus_renditions(corpus, true: dict) -> dict:
    """The clips as the corpus stores them (decoded AAC): ``{name: (audio, rate, n_frames, true opening)}``."""
    return {o.name: (corpus.observation_audio(o.name), corpus.audio_sample_rate, o.n_frames,
                     np.asarray(true[o.name], np.float64)[:o.n_frames]) for o in corpus.observations if o.name in true}


def through_aac(audio: np.ndarray, rate: int, *, n_frames: int, fps: float, scratch: Path) -> np.ndarray:
    """``audio`` as a corpus of generated clips hears it: written to an MP4's AAC track the way
    ``generate_speaker`` writes each clip (:class:`~hierface.io.encode.VideoWriter`, its default bit
    rate) and decoded as ``corpus build`` decodes it (:func:`~hierface.io.media.read_audio`)."""
    from hierface.io.encode import VideoWriter
    from hierface.io.media import read_audio

    path = scratch / "clip.mp4"
    blank = np.zeros((16, 16, 3), np.uint8)
    with VideoWriter(path, fps=fps, size=(16, 16), audio=audio, audio_rate=rate, threads=1) as vw:
        for _ in range(n_frames):
            vw.write(blank)
    decoded, decoded_rate = read_audio(path)
    if decoded_rate != rate:
        raise SystemExit(f"error: the AAC round trip changed the sample rate ({rate} -> {decoded_rate} Hz)")
    return decoded


def spoken_renditions(speaker_dir: Path, voice, *, channel: str, fps: float) -> dict:
    """Every clip re-spoken in ``voice``: ``{name: (audio, rate, n_frames, true opening)}``; with
    ``channel="aac"`` the audio goes through the clips' AAC encoding first (:func:`through_aac`)."""
    import tempfile

    from hierface.synthspeaker.respeak import respeak

    clips = respeak(speaker_dir, voice)
    with tempfile.TemporaryDirectory() as tmp:
        return {n: (through_aac(c.audio, c.audio_rate, n_frames=c.n_frames, fps=fps, scratch=Path(tmp))
                    if channel == "aac" else c.audio, c.audio_rate, c.n_frames, c.opening) for n, c in clips.items()}


def score_fold(model, synth, renditions: dict, names: list[str], *, method: str, fps: float) -> dict:
    """r of the predicted opening against each held-out clip's own truth and, on average, the others'."""
    from hierface.evaluation.voices import correlate_openings, predicted_opening

    pred = {n: predicted_opening(model, synth, renditions[n][0], renditions[n][1], n_frames=renditions[n][2],
                                 fps=fps, method=method) for n in names}
    own = {n: correlate_openings(p, renditions[n][3]) for n, p in pred.items()}
    mis = {n: float(np.nanmean([correlate_openings(p, renditions[m][3]) for m in names if m != n]))
           for n, p in pred.items()}
    return {"own": own, "mismatched": mis}


def seed_mean(per_seed: list[dict]) -> dict:
    """Each clip's r averaged over the regressor's seeds."""
    return {n: float(np.mean([x[n] for x in per_seed])) for n in per_seed[0]}


def summary(own: dict, mismatched: dict) -> dict:
    r = np.array(list(own.values()), float)
    return {"mean_r": float(np.nanmean(r)), "median_r": float(np.nanmedian(r)), "min_r": float(np.nanmin(r)),
            "n": int(np.isfinite(r).sum()), "mismatched_r": float(np.nanmean(list(mismatched.values()))),
            "per_clip": own}


def paired(a: dict, b: dict) -> dict:
    """Mean and standard error of ``a - b`` over the clips both have (per-clip r)."""
    keys = [k for k in a if k in b and np.isfinite(a[k]) and np.isfinite(b[k])]
    d = np.array([a[k] - b[k] for k in keys])
    return {"mean_diff": float(d.mean()), "se": float(d.std(ddof=1) / np.sqrt(len(d))), "n": len(d),
            "better_clips": int((d > 0).sum())}


def table(rows: dict, voices: list[str], method: str) -> str:
    lines = [f"| front end ({method}) | " + " | ".join(voices) + " | other voices | mismatched |",
             "|---|" + "---|" * (len(voices) + 2)]
    for fe, row in rows.items():
        v = row["voices"]
        cells = [f"{v[x][method]['mean_r']:.3f} / {v[x][method]['median_r']:.3f}" for x in voices]
        lines.append(f"| {fe} | " + " | ".join(cells) + f" | {row['other_voices'][method]['mean_r']:.3f} | "
                     f"{np.mean([v[x][method]['mismatched_r'] for x in voices]):.3f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", default=str(ROOT / "bench_work"), help="where the synthetic speaker is (built, reused)")
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--hierarchy", default="model2")
    ap.add_argument("--folds", type=int, default=4)
    ap.add_argument("--frontends", default="cmn,vtln,vtln-cmvn,cmvn")
    ap.add_argument("--voices", default=DEFAULT_VOICES,
                    help="other voices: VOICE or VOICE@RATE_FACTOR@PITCH_SHIFT ('-' keeps the speaker's voice)")
    ap.add_argument("--methods", default="regress,select")
    ap.add_argument("--channel", default="aac", choices=("aac", "none"),
                    help="re-spoken audio through the clips' AAC encoding (as the corpus hears its own), or raw")
    ap.add_argument("--seeds", default="0,1,2", help="regressor seeds (comma-separated): each clip's r is their mean")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "truth_voices.json"))
    args = ap.parse_args()

    from hierface.errors import HierfaceError
    from hierface.evaluation.speech_eval import make_folds
    from hierface.synthesis.pipeline import REGRESS_DEFAULTS, SpeechSynthesiser
    from hierface.synthesis.stage import speech_node
    from hierface.synthspeaker.respeak import TRAINING_VOICE, parse_voice

    work = Path(args.work)
    try:
        others = [parse_voice(v) for v in args.voices.split(",") if v.strip()]
    except HierfaceError as exc:
        raise SystemExit(f"error: {exc}")
    methods = [m for m in args.methods.split(",") if m]
    frontends = [f for f in args.frontends.split(",") if f]
    seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    model, corpus, obs, true = truth_world(work, minutes=args.minutes, seed=args.seed, hierarchy=args.hierarchy)
    speaker = work / f"truth_speaker_s{args.seed}_{args.minutes:g}min" / "speaker"
    node = speech_node(model)
    t0 = time.perf_counter()
    renditions = {"training-corpus": corpus_renditions(corpus, true)}
    for v in [TRAINING_VOICE] + others:
        try:
            renditions[v.name] = spoken_renditions(speaker, v, channel=args.channel, fps=corpus.fps)
        except HierfaceError as exc:
            raise SystemExit(f"error: {exc}")
    voices = list(renditions)
    durations = {v: float(np.mean([x[2] for x in r.values()]) / corpus.fps) for v, r in renditions.items()}
    print(f"spoke {len(voices) - 1} voices in {time.perf_counter() - t0:.1f} s; mean clip length "
          + ", ".join(f"{v} {d:.2f} s" for v, d in durations.items()), flush=True)
    names = [o.name for o in obs]
    folds = make_folds(names, args.folds, seed=0)
    results = {"host": {"cpu": _cpu(), "python": platform.python_version(), "load": os.getloadavg()},
               "commit": _commit(), "date": time.strftime("%Y-%m-%d %H:%M"),
               "command": "benchmarks/bench_truth_voices.py " + " ".join(sys.argv[1:]),
               "speaker": {"minutes": args.minutes, "seed": args.seed, "hierarchy": args.hierarchy,
                           "clips": len(names), "folds": args.folds, "seeds": seeds,
                           "channel": args.channel},
               "voices": {v.name: {"voice": v.voice, "rate_factor": v.rate_factor, "pitch_shift": v.pitch_shift}
                          for v in [TRAINING_VOICE] + others},
               "mean_clip_s": durations, "frontends": {}}
    dest = Path(args.json)
    dest.parent.mkdir(parents=True, exist_ok=True)
    for fe in frontends:
        c0 = time.process_time()
        # per voice, method and seed: {clip: r}
        own = {v: {m: [{} for _ in seeds] for m in methods} for v in voices}
        mis = {v: {m: [{} for _ in seeds] for m in methods} for v in voices}
        for k, fold in enumerate(folds):
            held = set(fold)
            train = [o for o in obs if o.name not in held]
            for i, seed in enumerate(seeds):
                synth = SpeechSynthesiser.fit(train, node=node, methods=["regress"], speech_frontend=fe, seed=seed,
                                              regress_options=dict(REGRESS_DEFAULTS))
                for v in voices:
                    for m in methods:
                        s = score_fold(model, synth, renditions[v], fold, method=m, fps=corpus.fps)
                        own[v][m][i].update(s["own"])
                        mis[v][m][i].update(s["mismatched"])
            print(f"[{fe}] fold {k + 1}/{len(folds)} done ({time.process_time() - c0:.0f} CPU s)", flush=True)
        row = {"voices": {v: {m: {**summary(seed_mean(own[v][m]), seed_mean(mis[v][m])),
                                  "seed_mean_r": [float(np.nanmean(list(x.values()))) for x in own[v][m]]}
                              for m in methods} for v in voices},
               "cpu_s": round(time.process_time() - c0, 1)}
        other_names = [v.name for v in others]
        row["other_voices"] = {m: {"mean_r": float(np.mean([row["voices"][v][m]["mean_r"] for v in other_names])),
                                   "gap_to_training": row["voices"]["training"][m]["mean_r"]
                                   - float(np.mean([row["voices"][v][m]["mean_r"] for v in other_names]))}
                               for m in methods}
        results["frontends"][fe] = row
        print(table({fe: row}, voices, methods[0]), flush=True)
        results["host"]["load_end"] = os.getloadavg()
        dest.write_text(json.dumps(results, indent=2, default=_jsonable) + "\n", encoding="utf-8")
    if "cmn" in results["frontends"]:
        base = results["frontends"]["cmn"]["voices"]
        for fe, row in results["frontends"].items():
            if fe != "cmn":
                row["vs_cmn"] = {v: {m: paired(row["voices"][v][m]["per_clip"], base[v][m]["per_clip"])
                                     for m in methods} for v in voices}
        dest.write_text(json.dumps(results, indent=2, default=_jsonable) + "\n", encoding="utf-8")
    for m in methods:
        print("\n" + table(results["frontends"], voices, m))
    print(f"\nwrote {dest}")


if __name__ == "__main__":
    main()
