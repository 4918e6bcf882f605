"""Build McGurk stimuli (thesis Sec. 12.3, Fig. 12.1): real and synthetic dubbed word clips.

For every tuple (audio word A, video word V, expected McGurk word M):

* the **real** stimulus is the recorded video of V dubbed with the audio of A;
* the **synthetic** stimulus is video of V *synthesised by the model from V's own audio* (the
  mouth node driven by the speech synthesiser, pasted onto V's real frames), dubbed with A.

Both share one audio track and one timeline: the word onsets of A and V coincide (exactly: the
video is shifted by whole frames and the audio placed to the sample), each word keeps ``context_s`` of context either side, a ``lead_in_s``
still of the first frame lets the viewer settle before the word and a silent ``tail_s`` hold of
the last frame ends it. Each stimulus is written at every
requested size as a browser-playable MP4 (H.264 yuv420p + AAC, ``+faststart``), and
``manifest.json`` lists them all.
"""

from __future__ import annotations

import logging
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hierface.errors import HierfaceError, InputFileError
from hierface.io.files import sha1_of_file, write_json
from hierface.mcgurk.clips import CorpusWords, FolderWords, WordClip
from hierface.mcgurk.tuples import McGurkTuple, TupleSet

log = logging.getLogger(__name__)

MANIFEST_FORMAT = "hierface-mcgurk-stimuli"
MANIFEST_VERSION = 1
DEFAULT_SIZES: tuple[tuple[int, int], ...] = ((72, 75), (361, 289), (720, 576))  # thesis Sec. 12.3
TYPES = ("real", "synthetic")


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"72x75,361x289,720x576"`` -> ``[(72, 75), (361, 289), (720, 576)]`` (width x height)."""
    sizes = []
    for part in str(text).split(","):
        m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", part)
        if not m:
            raise HierfaceError(f"bad size {part!r}: write sizes as WIDTHxHEIGHT, comma separated, e.g. 72x75,361x289")
        w, h = int(m.group(1)), int(m.group(2))
        if not (8 <= w <= 4096 and 8 <= h <= 4096):
            raise HierfaceError(f"size {w}x{h} out of range: each side must be 8..4096 pixels")
        if (w, h) in sizes:
            raise HierfaceError(f"size {w}x{h} given twice")
        sizes.append((w, h))
    if not sizes:
        raise HierfaceError("no sizes given")
    return sizes


def size_label(size: tuple[int, int]) -> str:
    return f"{size[0]}x{size[1]}"


def resize_frame(frame: np.ndarray, size: tuple[int, int], *, fit: str = "pad") -> np.ndarray:
    """Resize an RGB frame to ``size`` = (W, H).

    ``fit="pad"`` keeps the aspect ratio and centres the picture on black (letterbox);
    ``fit="stretch"`` scales each axis independently.
    """
    import cv2

    w, h = size
    fh, fw = frame.shape[:2]
    if (fw, fh) == (w, h):
        return frame
    if fit == "stretch":
        interp = cv2.INTER_AREA if w * h < fw * fh else cv2.INTER_CUBIC
        return cv2.resize(frame, (w, h), interpolation=interp)
    if fit != "pad":
        raise ValueError(f"fit must be 'pad' or 'stretch', got {fit!r}")
    s = min(w / fw, h / fh)
    nw, nh = max(1, int(round(fw * s))), max(1, int(round(fh * s)))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC
    small = cv2.resize(frame, (nw, nh), interpolation=interp)
    out = np.zeros((h, w, 3), np.uint8)
    y0, x0 = (h - nh) // 2, (w - nw) // 2
    out[y0:y0 + nh, x0:x0 + nw] = small
    return out


@dataclass(frozen=True)
class DubPlan:
    """How a video clip and an audio clip are laid on one timeline.

    Output frame ``i`` shows video frame ``clip(i - frame_shift, 0, n_video - 1)``; the audio
    word's samples ``[window_start, window_stop)`` are placed so that its onset falls at
    ``onset_s`` of the stimulus, where the video word's onset also falls.
    """

    n_frames: int
    frame_shift: int
    onset_s: float
    duration_s: float
    n_samples: int
    window_start: int
    window_stop: int
    out_start: int


def plan_dub(video: WordClip, audio: WordClip, *, context_s: float, lead_in_s: float,
             tail_s: float = 0.0) -> DubPlan:
    """Line ``audio``'s word onset up with ``video``'s (see :class:`DubPlan`)."""
    fps = float(video.fps)
    sr = audio.audio_rate
    k = int(math.ceil((lead_in_s + context_s - video.onset_s) * fps - 1e-9))
    onset = video.onset_s + k / fps
    longest = max(video.word_duration_s, audio.word_duration_s)
    n_frames = int(math.ceil((onset + longest + context_s + tail_s) * fps - 1e-9))
    n_samples = int(round(n_frames / fps * sr))
    w0 = max(0, int(round((audio.onset_s - context_s) * sr)))
    w1 = min(len(audio.audio), int(round((audio.offset_s + context_s) * sr)))
    out0 = int(round(onset * sr)) - (int(round(audio.onset_s * sr)) - w0)
    if out0 < 0:  # cannot happen with lead_in_s >= 0, but never write before the start
        w0 -= out0
        out0 = 0
    w1 = min(w1, w0 + (n_samples - out0))
    return DubPlan(n_frames, k, onset, n_frames / fps, n_samples, w0, w1, out0)


def dubbed_audio(audio: WordClip, plan: DubPlan, *, ramp_s: float = 0.01) -> np.ndarray:
    """The stimulus audio: the audio word's window with short raised-cosine fades, silence elsewhere."""
    out = np.zeros(plan.n_samples, np.float32)
    seg = np.array(audio.audio[plan.window_start:plan.window_stop], dtype=np.float32)
    r = min(int(round(ramp_s * audio.audio_rate)), len(seg) // 2)
    if r > 0:
        ramp = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, r, dtype=np.float32))
        seg[:r] *= ramp
        seg[-r:] *= ramp[::-1]
    out[plan.out_start:plan.out_start + len(seg)] = seg
    return out


def dubbed_frames(frames: list[np.ndarray], plan: DubPlan) -> list[np.ndarray]:
    """The stimulus frames (the first frame is held through the lead-in, the last one at the end)."""
    n = len(frames)
    return [frames[min(max(i - plan.frame_shift, 0), n - 1)] for i in range(plan.n_frames)]


def write_mp4(path: Path, frames: list[np.ndarray], audio: np.ndarray, *, fps: float, audio_rate: int,
              size: tuple[int, int], fit: str) -> dict:
    """Write one stimulus at ``size``; returns its file facts."""
    from hierface.io.encode import VideoWriter

    with VideoWriter(path, fps=fps, size=size, audio=audio, audio_rate=audio_rate, crf=18) as vw:
        for f in frames:
            vw.write(resize_frame(f, size, fit=fit))
        encoded = vw.encoded_size
    return {"encoded_size": list(encoded), "bytes": path.stat().st_size}


class _Synthesiser:
    """The model's speech-driven mouth, rendered onto a video word's own frames."""

    def __init__(self, model_path: str | os.PathLike, *, method: str | None) -> None:
        from hierface.hierarchy.model import HierarchicalModel
        from hierface.synthesis.stage import load_speech_stage

        self.model = HierarchicalModel.load(model_path)
        self.synth = load_speech_stage(self.model)
        self.method = self.synth.resolve_method(method)
        self.path = str(model_path)

    def render(self, clip: WordClip) -> list[np.ndarray]:
        from hierface.render.background import BackgroundSequence
        from hierface.render.renderer import render_frames

        fps = float(clip.fps)
        ctx = clip.context_audio if clip.context_audio is not None else clip.audio
        sr = clip.audio_rate
        n50 = max(1, int(round(len(ctx) / sr * 50)))
        track = self.synth.predict(ctx, sr, method=self.method, n_frames=n50)
        start = int(round(clip.context_offset_s * 50))
        need = int(round(len(clip.frames) / fps * 50))
        sl = track[start:start + need]
        if len(sl) < need:
            sl = np.concatenate([sl, np.repeat(sl[-1:] if len(sl) else track[-1:], need - len(sl), axis=0)])
        if clip.landmarks is not None:
            bg = BackgroundSequence(list(zip(clip.frames, clip.landmarks)), mode="pingpong")
            kw = {"background": bg, "background_fps": fps}
        else:
            log.warning("%s has no landmarks (a folder clip): the synthetic face is rendered on the model's corpus "
                        "background instead of the clip's own frames", clip.word)
            kw = {"background": "corpus", "background_mode": "pingpong"}
        frames = list(render_frames(self.model, {self.synth.node: sl}, rate=50, fps=fps, n_frames=len(clip.frames),
                                    **kw))
        return frames


def _source_for(corpus, clips):
    sources = []
    if clips is not None:
        sources.append(FolderWords(clips))
    if corpus is not None:
        sources.append(CorpusWords(corpus))
    if not sources:
        raise HierfaceError("give a corpus with word alignments (--corpus) and/or a folder of word clips (--clips)")
    return sources


def _get_clip(sources, word: str, choice, *, video: bool, before_s: float, after_s: float) -> WordClip:
    for s in sources:
        ok = s.has(word, video=video) if isinstance(s, FolderWords) else s.has(word)
        if ok:
            return s.clip(word, choice, before_s=before_s, after_s=after_s, video=video)
    where = " or ".join(str(getattr(s, "folder", None) or s.corpus.root) for s in sources)
    raise InputFileError(f"no recording of the word {word!r} ({'video' if video else 'audio'}) in {where}; "
                         "pick tuples from words the speaker says, or record the word")


def build_stimuli(tuples: TupleSet, out: str | os.PathLike, *, model: str | os.PathLike | None = None,
                  corpus: str | os.PathLike | None = None, clips: str | os.PathLike | None = None,
                  sizes: list[tuple[int, int]] | tuple[tuple[int, int], ...] = DEFAULT_SIZES,
                  context_s: float = 0.1, lead_in_s: float = 0.3, tail_s: float = 0.3, method: str | None = None, fit: str = "pad",
                  real_only: bool = False, progress: bool = False) -> dict:
    """Write every stimulus and ``manifest.json`` into ``out``; return the manifest.

    Parameters
    ----------
    tuples : TupleSet
    out : directory (created)
    model : trained model directory with a speech stage (needed unless ``real_only``)
    corpus : corpus with word alignments to cut words from (default: the model's corpus)
    clips : folder of ``WORD.mp4`` / ``WORD.wav`` recordings, searched before the corpus
    sizes : (W, H) sizes of every stimulus (default the thesis's 72x75, 361x289, 720x576)
    context_s : seconds kept either side of each word
    lead_in_s : seconds the first frame is held before the word's context starts
    tail_s : seconds the last frame is held (silent) after the word's context ends
    method : speech -> mouth method ("select", "regress", "hmcm" or "sam"; None = the default)
    fit : "pad" (keep aspect, letterbox) or "stretch"
    real_only : build only the real stimuli (pilot-testing tuples, as in Sec. 12.3)
    """
    out = Path(out)
    if context_s < 0 or lead_in_s < 0 or tail_s < 0:
        raise HierfaceError("--context, --lead-in and --tail must be >= 0 seconds")
    if fit not in ("pad", "stretch"):
        raise HierfaceError(f"fit must be pad or stretch, got {fit!r}")
    synth = None
    if not real_only:
        if model is None:
            raise HierfaceError("synthetic stimuli need a trained model (--model); use --real-only for real ones only")
        synth = _Synthesiser(model, method=method)
        if corpus is None and clips is None:
            corpus = synth.model.manifest.get("corpus", {}).get("path")
    sources = _source_for(corpus, clips)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    entries: list[dict] = []
    examples: list[dict] = []
    native: tuple[int, int] | None = None
    mid = sorted(sizes, key=lambda s: s[0] * s[1])[len(sizes) // 2]

    def one(t: McGurkTuple, types: tuple[str, ...], sizes_: list[tuple[int, int]], sub: str) -> list[dict]:
        nonlocal native
        a = _get_clip(sources, t.audio, t.audio_choice, video=False, before_s=context_s, after_s=context_s)
        # cut the video word long enough for the longer of the two words
        extra = max(0.0, a.word_duration_s - _word_duration(sources, t.video, t.video_choice))
        v = _get_clip(sources, t.video, t.video_choice, video=True, before_s=context_s + lead_in_s,
                      after_s=context_s + extra)
        plan = plan_dub(v, a, context_s=context_s, lead_in_s=lead_in_s, tail_s=tail_s)
        audio = dubbed_audio(a, plan)
        rows = []
        for typ in types:
            if typ == "real":
                src_frames = v.frames
            else:
                assert synth is not None
                src_frames = synth.render(v)
            frames = dubbed_frames(src_frames, plan)
            h, w = frames[0].shape[:2]
            native = native or (w, h)
            for size in sizes_:
                rel = Path(sub) / typ / f"{t.id}_{size_label(size)}.mp4"
                facts = write_mp4(out / rel, frames, audio, fps=float(v.fps), audio_rate=a.audio_rate, size=size,
                                  fit=fit)
                rows.append({
                    "id": f"{t.id}.{typ}.{size_label(size)}", "tuple_id": t.id,
                    "tuple": {"audio": t.audio, "video": t.video, "mcgurk": t.mcgurk}, "type": typ,
                    "size": size_label(size), "width": size[0], "height": size[1], "file": rel.as_posix(),
                    "duration_s": round(plan.duration_s, 4), "n_frames": plan.n_frames, "fps": float(v.fps),
                    "audio_rate": a.audio_rate, "word_onset_s": round(plan.onset_s, 4),
                    "audio_word": {"word": t.audio, **a.source}, "video_word": {"word": t.video, **v.source},
                    "sha1": sha1_of_file(out / rel), **facts,
                })
            log.info("%s %s: %d sizes", t.id, typ, len(sizes_))
        return rows

    items = list(tuples.tuples)
    it = items
    if progress:
        from hierface.progress import progress_bar

        it = progress_bar(items, desc="stimuli", unit="tuple", leave=False)
    for t in it:
        entries += one(t, ("real",) if real_only else TYPES, list(sizes), "stimuli")
    for e in tuples.examples:
        examples += one(e, ("real",), [mid], "examples")
    manifest = {
        "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "tuples_file": tuples.path, "tuples": [t.to_dict() for t in tuples.tuples],
        "examples_tuples": [t.to_dict() for t in tuples.examples],
        "model": str(model) if model is not None else None, "method": None if synth is None else synth.method,
        "corpus": str(corpus) if corpus is not None else None, "clips": str(clips) if clips is not None else None,
        "sizes": [size_label(s) for s in sizes], "native_size": list(native) if native else None, "fit": fit,
        "context_s": context_s, "lead_in_s": lead_in_s, "tail_s": tail_s, "types": ["real"] if real_only else list(TYPES),
        "stimuli": entries, "examples": examples, "build_seconds": round(time.time() - t_start, 1),
    }
    write_json(out / "manifest.json", manifest)
    log.info("wrote %d stimuli and %d examples to %s", len(entries), len(examples), out)
    return manifest


def _word_duration(sources, word: str, choice) -> float:
    """Aligned duration of a corpus word without decoding it (0 for a folder clip: cut it whole)."""
    for s in sources:
        if isinstance(s, FolderWords):
            if s.has(word, video=True):
                return float("inf")  # folder clips are used whole; the last frame is held if short
        elif s.has(word):
            o = s.choose(word, choice)
            return o.end_s - o.start_s
    return 0.0


#: the fields of a stimulus entry the experiment reads, with their types
ENTRY_FIELDS: dict[str, type | tuple[type, ...]] = {"id": str, "tuple_id": str, "type": str, "size": str,
                                                      "width": int, "height": int, "file": str, "tuple": dict}


def check_entry(entry: object, where: str) -> None:
    """Check one stimulus manifest entry's fields and types (:class:`InputFileError` naming ``where``)."""
    fix = "rebuild the folder with `hierface mcgurk build`"
    if not isinstance(entry, dict):
        raise InputFileError(f"{where}: must be an object; {fix}")
    for key, kind in ENTRY_FIELDS.items():
        if key not in entry:
            raise InputFileError(f"{where}: has no {key!r}; {fix}")
        v = entry[key]
        if not isinstance(v, kind) or isinstance(v, bool) or (kind is int and v <= 0) or (kind is str and not v):
            want = {int: "a whole number > 0", str: "a non-empty string", dict: "an object"}[kind]
            raise InputFileError(f"{where}: {key!r} must be {want}, found {v!r}; {fix}")
    for key in ("audio", "video", "mcgurk"):
        if not isinstance(entry["tuple"].get(key), str):
            raise InputFileError(f"{where}: 'tuple' has no {key!r} word; {fix}")
    duration = entry.get("duration_s", 0)
    if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not math.isfinite(duration):
        raise InputFileError(f"{where}: 'duration_s' must be a number of seconds, found {duration!r}; {fix}")


def load_manifest(stimdir: str | os.PathLike) -> dict:
    """Read and check a stimulus directory's ``manifest.json``."""
    from hierface.io.files import read_json

    d = Path(stimdir)
    m = read_json(d / "manifest.json")
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT or m.get("version") != MANIFEST_VERSION:
        raise InputFileError(f"{d}/manifest.json is not a hierface McGurk stimulus manifest (version "
                             f"{MANIFEST_VERSION}); build one with `hierface mcgurk build`")
    for key in ("stimuli", "examples"):
        if not isinstance(m.get(key, []), list):
            raise InputFileError(f"{d}/manifest.json: {key!r} must be a list of entries; rebuild with "
                                 "`hierface mcgurk build`")
        for i, e in enumerate(m.get(key, [])):
            check_entry(e, f"{d}/manifest.json, {key} entry {i + 1}")
    for e in m.get("stimuli", []) + m.get("examples", []):
        f = (d / e["file"]).resolve()
        if d.resolve() not in f.parents:
            raise InputFileError(f"{d}/manifest.json names a file outside the stimulus folder: {e['file']}")
        if not f.is_file():
            raise InputFileError(f"{d}: stimulus file {e['file']} is missing; rebuild with `hierface mcgurk build`")
    if not m.get("stimuli"):
        raise InputFileError(f"{d}/manifest.json lists no stimuli")
    return m
