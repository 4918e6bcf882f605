"""The main job on a built-in default: ``make demo`` / ``hierface demo``.

Without ``--video`` it generates a synthetic speaker (no data needed), holds
its last sentences out, and runs the whole pipeline:

1. **Acquire** — corpus of the training clips (dlib landmarks), checked
   against the generator's true landmarks;
2. **Learn** — hierarchical model 1, the speech model, the trajectory regressor, SAM and HMCM;
3. **Synthesise + Reconstruct** — the held-out sentences' speech drives the
   mouth, ``examples/keyframes.toml``-style keyframes drive a blink and the
   brows, rendered onto the training video → ``OUT/out.mp4``;
4. **Evaluate** — the default method, the regressor, HMCM and baselines on held-out observations
   (``OUT/evaluation/metrics.json``) and the mouth opening of the animation
   against the generator's truth;

and writes ``OUT/report.md`` with frame strips and plots. With ``--video`` it
runs the same on the user's own clips (the last clip is held out).
Finished stages are reused when the demo is run again in the same folder.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from hierface.errors import HierfaceError
from hierface.speech.frontend import DEFAULT_FRONTEND, THESIS_FRONTEND
from hierface.synthesis.pipeline import DEFAULT_METHOD

log = logging.getLogger(__name__)

DEMO_KEYFRAMES = """\
# Keyframes of the demo: a blink, a left wink, raised then lowered brows.
fps = 25

[[behaviour]]
type = "blink"
time = 0.6
intensity = {close}

[[behaviour]]
type = "brow_raise"
side = "both"
time = 1.4
intensity = 2.0

[[behaviour]]
type = "wink"
side = "left"
time = 2.6
intensity = {close}

[[behaviour]]
type = "brow_lower"
side = "both"
time = 3.4
intensity = 1.5
"""


# Speech-stage settings of the demo (docs/synthesis.md, "Synthetic speaker"): 40 states for a
# corpus of 1-2 minutes (the thesis's 120 need ~9 minutes), 90 % appearance energy for the
# clustering (65 % kept mostly texture noise of the small synthetic corpus), and delta speech
# features (option, not the thesis): +0.02-0.04 in the held-out correlation with the true opening.

DEMO_SPEECH = {"n_states": 40, "n_clusters": 40, "appearance_energy": 0.9, "speech_deltas": 1}


def _say(progress: bool, msg: str) -> None:
    log.info(msg)
    if progress:
        print(f"[demo] {msg}", flush=True)


def _synthetic_clips(out: Path, *, minutes: float, seed: int, progress: bool) -> tuple[list[Path], Path]:
    from hierface.synthspeaker.generate import generate_speaker

    spk = out / "speaker"
    if not (spk / "manifest.json").exists():
        generate_speaker(spk, minutes=minutes, seed=seed, progress=progress)
    return sorted((spk / "clips").glob("*.mp4")), spk / "clips"


def frame_strip(video: str | os.PathLike, out_png: str | os.PathLike, *, every_s: float = 0.2, n: int = 12,
                start_s: float = 0.0, height: int = 144, crop: tuple[int, int, int, int] | None = None) -> None:
    """A row of frames from ``video`` (one every ``every_s`` seconds), written as a PNG.

    ``crop`` = (x0, y0, x1, y1) cuts each frame (e.g. to the face) before scaling.
    """
    import av

    picks, t_next = [], start_s
    with av.open(str(video)) as c:
        for f in c.decode(video=0):
            if f.time is not None and f.time + 1e-6 >= t_next:
                picks.append(_strip_tile(f.to_ndarray(format="rgb24"), f"{f.time:.2f}s", crop=crop, height=height))
                t_next += every_s
                if len(picks) == n:
                    break
    _write_strip(picks, out_png, what=str(video))


def _strip_tile(img: np.ndarray, label: str, *, crop: tuple[int, int, int, int] | None, height: int) -> np.ndarray:
    """One frame of a strip: cropped, scaled to ``height`` and labelled."""
    import cv2

    if crop is not None:
        x0, y0, x1, y1 = crop
        img = np.ascontiguousarray(img[max(0, y0):y1, max(0, x0):x1])
    scale = height / img.shape[0]
    img = cv2.resize(img, (int(img.shape[1] * scale), height), interpolation=cv2.INTER_AREA)
    cv2.putText(img, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    return img


def _write_strip(picks: list[np.ndarray], out_png: str | os.PathLike, *, what: str) -> None:
    import cv2

    from hierface.io.files import atomic_path

    if not picks:
        raise HierfaceError(f"{what}: no frames to make a strip from")
    with atomic_path(out_png, suffix=".png") as tmp:
        cv2.imwrite(str(tmp), cv2.cvtColor(np.hstack(picks), cv2.COLOR_RGB2BGR))


def _face_box(corpus, *, margin: float = 0.15) -> tuple[int, int, int, int]:
    """Pixel box around the corpus's mean face (for frame strips)."""
    mean = np.nanmean(corpus.landmarks, axis=0)
    lo, hi = mean.min(axis=0), mean.max(axis=0)
    pad = margin * (hi - lo)
    return (int(lo[0] - pad[0]), int(lo[1] - 2.5 * pad[1]), int(hi[0] + pad[0]), int(hi[1] + pad[1]))


def _model_table(model) -> list[str]:
    rows = model.summary()
    keys = [k for k in rows[0] if k not in ("parent",)]
    out = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    out += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    return out


def _concat_audio(corpus, names: Sequence[str]) -> np.ndarray:
    return np.concatenate([corpus.observation_audio(n) for n in names])


def speech_stage_current(manifest: dict) -> bool:
    """Whether a demo model's saved speech stage is what the demo trains now: there is one, and its front
    end is today's default (a demo folder from before ``vtln`` became the default has a ``cmn`` stage,
    or one without the setting, which is ``cmn`` too)."""
    done = manifest.get("stages", {}).get("speech")
    return done is not None and done.get("speech_frontend", THESIS_FRONTEND) == DEFAULT_FRONTEND


def run_demo(out_dir: str | os.PathLike, *, videos: Sequence[str | os.PathLike] = (), minutes: float = 1.5,
             seed: int = 0, jobs: int = 2, progress: bool = True, hierarchy: str = "model1") -> Path:
    """Run the whole pipeline and write ``OUT/report.md``; return its path.

    With ``videos`` (the user's own clips; one long recording is enough) the inputs are checked first
    (:func:`hierface.corpus.precheck.check_inputs`: a recording that cannot work is refused in seconds),
    long clips are cut into utterance observations and the last observations are held out.
    The report ends with what went wrong (errors and warnings), if anything did.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    lines = ["# hierface demo", ""]

    # 1. input ---------------------------------------------------------------------
    problems = _WarningLog()
    logging.getLogger("hierface").addHandler(problems)
    try:
        return _run(out, lines, timings, t0, problems, videos=videos, minutes=minutes, seed=seed, jobs=jobs,
                    progress=progress, hierarchy=hierarchy)
    except HierfaceError as exc:
        problems.errors.append(str(exc))
        _write_report(out, lines + ["(stopped here)", ""], problems)
        raise
    finally:
        logging.getLogger("hierface").removeHandler(problems)


class _WarningLog(logging.Handler):
    """Collects the warnings logged while the demo runs, for the report's "what went wrong"."""

    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)
        self.warnings: list[str] = []
        self.errors: list[str] = []
        self.held_out: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if msg.startswith(f"left out {len(self.held_out)} observation(s)") and self.held_out and \
                all(name in msg for name in self.held_out):
            return  # the held-out observations are left out of training on purpose
        if msg not in self.warnings:
            self.warnings.append(msg)


def _write_report(out: Path, lines: list[str], problems: _WarningLog) -> Path:
    said = ["## What went wrong", ""]
    said += [f"- **error**: {e}" for e in problems.errors] + [f"- warning: {w}" for w in problems.warnings]
    if len(said) == 2:
        said.append("Nothing: every stage ran without an error or a warning.")
    report_path = out / "report.md"
    report_path.write_text("\n".join(lines + said) + "\n", encoding="utf-8")
    return report_path


def _held_out_names(corpus, n_test: int) -> tuple[list[str], list[str]]:
    names = [o.name for o in corpus.observations]
    return names[:-n_test], names[-n_test:]


def _real_strip(corpus, names: Sequence[str], out_png: Path, *, every_s: float, n: int,
                crop: tuple[int, int, int, int], height: int) -> None:
    """The real frames of observations ``names`` (one every ``every_s`` s), as :func:`frame_strip` draws the animation."""
    frames = [i for name in names for i in range(corpus.observation(name).frame_start,
                                                    corpus.observation(name).frame_stop)]
    picks = []
    for k in range(n):
        j = int(round(k * every_s * corpus.fps))
        if j >= len(frames):
            break
        picks.append(_strip_tile(corpus.frame(frames[j]), f"{k * every_s:.2f}s", crop=crop, height=height))
    _write_strip(picks, out_png, what="the held-out observations")


#: speech (voice-activity seconds) the demo needs in the user's own video: a model, its speech stage and a held-out part
DEMO_MIN_SPEECH_S = 20.0


def _run(out: Path, lines: list[str], timings: dict, t0: float, problems: _WarningLog, *, videos, minutes: float,
         seed: int, jobs: int, progress: bool, hierarchy: str) -> Path:
    from hierface.corpus.build import build_corpus
    from hierface.corpus.precheck import check_inputs
    from hierface.corpus.show import show_frame
    from hierface.evaluation.report import markdown_table, write_evaluation
    from hierface.evaluation.speech_eval import (NodeGeometry, cross_validate, synthetic_true_opening,
                                                 truth_opening_correlation)
    from hierface.hierarchy.build import TrainSettings, train_hierarchy
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.hierarchy.semantics import describe_modes, ensure_semantics
    from hierface.hierarchy.spec import load_spec
    from hierface.render.renderer import render_video
    from hierface.synthesis.animate import animation_tracks
    from hierface.synthesis.stage import load_speech_stage, speech_node, train_speech_stage

    if videos:
        clips, align_dir = [Path(v) for v in videos], None
        _say(progress, "checking your video(s)")
        check = check_inputs(clips, min_speech_s=DEMO_MIN_SPEECH_S,
                             purpose="the demo (a model, its speech synthesis and a held-out test)")
        source = (f"your video(s) ({check.duration_s:.1f} s, {check.speech_s:.1f} s of speech, face "
                  f"{np.median(check.face_widths_px):.0f} px wide)")
    else:
        _say(progress, f"generating a {minutes:g}-minute synthetic speaker")
        clips, align_dir = _synthetic_clips(out, minutes=minutes, seed=seed, progress=progress)
        source = f"the built-in synthetic speaker ({minutes:g} min, seed {seed}; espeak-ng speech, astronaut photo)"
    timings["input"] = time.perf_counter() - t0

    # 2. acquire -------------------------------------------------------------------
    t = time.perf_counter()
    _say(progress, "Acquire: building the corpus (landmarks on every frame)")
    train_settings = None
    if videos:
        # the user's clips become one corpus; long clips are cut into utterances, and the last are held out
        corpus = build_corpus(clips, out / "corpus", jobs=jobs, progress=progress, face_check=False).corpus
        n_obs = len(corpus.observations)
        n_test = max(1, min(3, n_obs // 8)) if n_obs > 1 else 0
        train_names, test_names = _held_out_names(corpus, n_test) if n_test else ([o.name for o in corpus.observations],) * 2
        test_corpus = corpus
        problems.held_out = list(test_names) if n_test else []
        if n_test:
            train_settings = TrainSettings(observations=len(train_names))
    else:
        n_test = max(1, min(3, len(clips) // 8))
        corpus = build_corpus(clips[:-n_test], out / "corpus", align_dir=align_dir, jobs=jobs, progress=progress).corpus
        test_corpus = build_corpus(clips[-n_test:], out / "test_corpus", align_dir=align_dir, jobs=jobs,
                                   progress=progress).corpus
        train_names = [o.name for o in corpus.observations]
        test_names = [o.name for o in test_corpus.observations]
    timings["acquire"] = time.perf_counter() - t
    held = (f"{len(test_names)} held out ({', '.join(test_names)})" if n_test else
            "none held out (one observation only: the animation re-uses its own speech, and the evaluation is skipped)")
    lines += [f"Input: {source}: {len(train_names)} training observation(s), {held}.", ""]
    info = corpus.info()
    split = info.get("split") or {}
    lines += ["## 1. Acquire", "",
              f"- corpus: {info['n_observations']} observations, {info['n_frames']} frames at {info['fps']:g} fps "
              f"({info['duration_s']:.1f} s), {info['frame_size'][0]}x{info['frame_size'][1]}, audio "
              f"{info['audio_sample_rate']} Hz; frames without a face: {info['n_frames_without_face']}"]
    if videos and split:
        lines.append(f"- observations: {split['mode']} split, {' + '.join(map(str, split['observations_per_source']))} "
                     f"from {len(clips)} clip(s)")
    truth_path = out / "speaker" / "truth.npz"
    if not videos and truth_path.exists():
        truth = np.load(truth_path)
        n = corpus.n_frames
        err = np.linalg.norm(corpus.landmarks - truth["landmarks"][:n], axis=2)
        lines.append(f"- landmarks vs the generator's truth: mean {err.mean():.2f} px, mouth "
                     f"{err[:, 48:].mean():.2f} px (goal < 1.5 px)")
    show_frame(corpus, corpus.n_frames // 2, out / "landmarks.png", scale=2)
    lines += ["", "![landmarks](landmarks.png)", ""]

    # 3. learn ---------------------------------------------------------------------
    t = time.perf_counter()
    model_dir = out / "model"
    if not (model_dir / "manifest.json").exists():
        _say(progress, f"Learn: training hierarchical {hierarchy} (every node's shape, appearance and colour models)")
        train_hierarchy(corpus, load_spec(hierarchy), model_dir, settings=train_settings, jobs=jobs, progress=progress)
    model = HierarchicalModel.load(model_dir)
    if not speech_stage_current(model.manifest):
        _say(progress, "Learn: speech model, trajectory regressor, SAM and HMCM")
        train_speech_stage(model, **DEMO_SPEECH, seed=seed)
        model = HierarchicalModel.load(model_dir)
    ensure_semantics(model)
    timings["learn"] = time.perf_counter() - t
    speech = model.manifest["stages"]["speech"]
    lines += ["## 2. Learn", "", f"Hierarchical {hierarchy}, modes kept per model of each node:", "",
              *_model_table(model), "",
              f"- speech stage: {', '.join(speech.get('methods', []))} on the `{speech.get('node')}` node, "
              f"{speech.get('speech_components')} speech PCA components"
              f"{' + deltas' if speech.get('speech_deltas') else ''}, {speech.get('n_states')} HMM states",
              "", "Modes found from landmark geometry (used by the keyframes):", "",
              "```", describe_modes(model), "```", ""]

    # 4. animate ------------------------------------------------------------------
    t = time.perf_counter()
    _say(progress, "Synthesise + Reconstruct: animating the held-out speech with keyframes")
    speech_wav = out / "held_out_speech.wav"
    import soundfile as sf

    sf.write(str(speech_wav), _concat_audio(test_corpus, test_names), test_corpus.audio_sample_rate)
    kf = out / "keyframes.toml"
    from hierface.synthesis.animate import data_limits, load_mode_map

    mode_map = load_mode_map(model)
    limits = {(lim.node, lim.mode): lim for lim in data_limits(model, mode_map)}
    extents = [(limits[(r.node, r.mode)].hi if r.sign > 0 else -limits[(r.node, r.mode)].lo)
               for r in mode_map.eye_close.values() if (r.node, r.mode) in limits]
    close = round(min(extents), 2) if extents else 3.0  # fully closed, as far as the corpus shows
    kf.write_text(DEMO_KEYFRAMES.format(close=close), encoding="utf-8")
    anim = animation_tracks(model, speech=speech_wav, method=DEFAULT_METHOD, keyframes=kf)
    out_fps = corpus.fps if videos else 50  # your own video: its own frame rate (and, from the corpus, its size)
    render_video(model, anim.tracks, out / "out.mp4", rate=anim.rate, fps=out_fps, audio=anim.audio,
                 audio_rate=anim.audio_rate, background="corpus", background_mode="pingpong", progress=progress)
    timings["animate"] = time.perf_counter() - t
    face_box = _face_box(corpus)
    frame_strip(out / "out.mp4", out / "strip.png", every_s=0.12, n=12, crop=face_box, height=160)
    frame_strip(out / "out.mp4", out / "strip_blink.png", every_s=0.04, n=12, start_s=0.48, crop=face_box,
                height=160)
    _real_strip(test_corpus, test_names, out / "strip_real.png", every_s=0.12, n=12, crop=face_box, height=160)
    w, h = corpus.frame_size
    lines += ["## 3. Animate", "", f"- `out.mp4`: {anim.duration_s:.1f} s at {out_fps:g} fps, {w}x{h}, {DEFAULT_METHOD} mouth from "
              "the held-out speech, a blink, a wink and brow movements from keyframes, pasted on the training video, "
              f"rendered in {timings['animate']:.1f} s", "", "Animation (every 0.12 s):", "", "![frames](strip.png)", "",
              "The real held-out frames at the same times (the recording the speech came from):", "",
              "![real frames](strip_real.png)", "",
              "Frames around the keyframed blink (every 40 ms):", "", "![blink](strip_blink.png)", ""]

    # 5. evaluate -----------------------------------------------------------------
    eval_corpus = corpus.subset(train_names) if videos else corpus
    if len(eval_corpus.observations) < 4:
        problems.errors.append(f"evaluation skipped: cross-validation needs at least 4 training observations, the "
                               f"corpus has {len(eval_corpus.observations)}; record more speech (or use --split)")
        lines += ["## 4. Evaluate", "", "Skipped: cross-validation needs at least 4 observations.", ""]
        return _write_report(out, lines, problems)
    t = time.perf_counter()
    _say(progress, f"Evaluate: {DEFAULT_METHOD}, regress, HMCM and baselines on held-out observations")
    node = speech_node(model)
    result = cross_validate(model, eval_corpus, node=node, methods=[DEFAULT_METHOD, "regress", "hmcm", "nearest_frame",
                                                               "mean_mouth", "mismatched_audio"],
                            mismatch_method=DEFAULT_METHOD,
                            folds=4, max_folds=1, n_states=DEMO_SPEECH["n_states"],
                            n_clusters=DEMO_SPEECH["n_clusters"], appearance_energy=DEMO_SPEECH["appearance_energy"],
                            seed=seed, fit_options={"speech_deltas": DEMO_SPEECH["speech_deltas"]})
    geom = NodeGeometry(model.node_model(node), tuple(model.spec.node(node).landmarks))
    doc = write_evaluation(result, out / "evaluation", geom=geom)
    if not videos and truth_path.exists():
        truth_r = truth_opening_correlation(model, load_speech_stage(model), test_corpus,
                                            synthetic_true_opening(out / "speaker"), method=DEFAULT_METHOD)
        doc["held_out_vs_truth_mouth_open_corr"] = truth_r["mean"]
        doc["held_out_vs_truth_mouth_open_corr_pooled"] = truth_r["pooled"]
        doc["held_out_vs_truth_mouth_open_corr_per_clip"] = truth_r["per_observation"]
        per = ", ".join(f"{k} {v:.2f}" for k, v in truth_r["per_observation"].items())
        lines.append(f"- {DEFAULT_METHOD} on the held-out sentences vs the generator's true mouth opening: r = {truth_r['mean']:.3f} "
                     f"(goal > 0.8; per sentence: {per}; all frames pooled: {truth_r['pooled']:.3f})")
    timings["evaluate"] = time.perf_counter() - t
    lines += ["## 4. Evaluate", "", markdown_table(result.summary()), "",
              "![trajectories](evaluation/trajectories.png)", ""]

    timings["total"] = time.perf_counter() - t0
    lines += ["## Timings", "", "| stage | seconds |", "|---|---|"] + [f"| {k} | {v:.1f} |" for k, v in timings.items()]
    (out / "metrics.json").write_text(json.dumps({"evaluation": doc, "timings_s": timings,
                                                  "problems": problems.errors + problems.warnings},
                                                 indent=2, default=float))
    return _write_report(out, lines, problems)
