"""Generate a synthetic speaker corpus: speech, talking-face video, alignments and ground truth.

:func:`generate_speaker` speaks varied sentences with espeak-ng (GRID-like
commands, ordinary sentences, hesitations, non-verbal sounds), animates the
astronaut photograph from the phoneme timings, and writes

``clips/sNNN.mp4``
    one H.264 + AAC clip per utterance (25 fps),
``clips/sNNN.align``
    GRID-style word alignment per clip: ``start end word`` lines in units of
    1/25000 s, ``sil`` for silence,
``speaker.mp4``
    all clips joined,
``truth.npz``
    the true landmark tracks and animation parameters (see :class:`GeneratedSpeaker`),
``manifest.json``
    what was made, from what, with which seed.

The same ``seed`` gives the same audio, landmarks and frames.
"""

from __future__ import annotations

import logging
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from hierface.io.encode import VideoWriter
from hierface.io.files import atomic_path, write_json, write_npz
from hierface.synthspeaker import face as _face
from hierface.synthspeaker import tts as _tts

log = logging.getLogger(__name__)

__all__ = ["GeneratedSpeaker", "ClipPlan", "generate_speaker", "plan_speech", "clip_frames", "padded_audio",
           "padded_phonemes",
           "default_sentences", "FORMAT", "VERSION"]

FORMAT = "hierface-synth-speaker"
VERSION = 1
ALIGN_RATE = 25000  # GRID .align time units per second

_GRID_COMMANDS = ["bin", "lay", "place", "set"]
_GRID_COLOURS = ["blue", "green", "red", "white"]
_GRID_PREPS = ["at", "by", "in", "with"]
_GRID_LETTERS = list("abcdefghijklmnopqrstuvxyz")  # GRID has no 'w'
_GRID_DIGITS = ["zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine"]
_GRID_ADVERBS = ["again", "now", "please", "soon"]

_ORDINARY = [
    "The quick brown fox jumps over the lazy dog.",
    "Please bring me a cup of warm milk before bed.",
    "My mother moved to a farm by the sea.",
    "We will meet at the museum on Monday morning.",
    "Five big boxes of books arrived by boat.",
    "Would you like some fresh bread with your soup?",
    "The weather was awful, so we stayed at home.",
    "Paint the fence blue and the porch white.",
    "Every evening she walks her puppy in the park.",
    "Big bubbles popped above the bath.",
    "I have never seen a more beautiful view.",
    "Open the window, the room is far too warm.",
    "Our office moves to the fourth floor in May.",
    "He fixed the broken bike with a few old parts.",
    "Peter Piper picked a peck of pickled peppers.",
    "A map of the whole valley hangs on the wall.",
    "Who owns the shiny blue van outside?",
    "Football fans filled the bar before the match.",
    "Thank you very much for all of your help.",
    "The baby woke up and began to babble.",
    "Could you move your car a little further back?",
    "Rain fell on the roof all through the night.",
    "Oh, I almost forgot about the party tonight.",
    "Many people prefer coffee to tea in the morning.",
    "Vivid violet flowers grow beside the river.",
    "The film was far better than the book.",
    "Shall we go for a walk by the harbour?",
    "My brother plays the piano beautifully.",
    "All of the apples fell from the old tree.",
    "Judge the work by what it does, not by how it looks.",
    "We saw a whale and two seals from the ferry.",
    "The path up the mountain was muddy and steep.",
    "Mix the flour, the butter and the sugar.",
    "Nobody knows where the old key went.",
    "Wash your hands before you eat your food.",
    "Mum made a marvellous meal for my birthday.",
    "A few friends from work came over for dinner.",
    "Why do you always arrive so early?",
    "Look at the moon, it is huge tonight.",
    "Buy a bag of potatoes on the way home.",
    "The blue boat bobbed up and down on the waves.",
    "How about a game of chess after lunch?",
    "Her voice was calm, but her hands were shaking.",
    "Move the box of papers off the table.",
    "I would love to visit Japan one day.",
    "The shop opens at nine and closes at five.",
    "Bob bought a big blue balloon for the baby.",
    "Father fed the five thin ponies.",
    "Each autumn the leaves turn gold and brown.",
    "We really must remember to phone your aunt.",
]

_HESITATIONS = ["Um,", "Er,", "Uh,", "Hmm,", "Well, um,"]
_NONVERBAL = ["Hmm.", "Ahh.", "Oh.", "Mm hmm.", "Ooh.", "Ah, um."]


def default_sentences(*, seed: int = 20050101) -> list[str]:
    """About 100 varied English sentences: 50 GRID-like commands and 50 ordinary sentences.

    The GRID-like commands are drawn with a fixed ``seed`` so the list is the
    same on every machine.
    """
    rng = np.random.default_rng(seed)
    grid = []
    for _ in range(50):
        words = [
            rng.choice(_GRID_COMMANDS), rng.choice(_GRID_COLOURS), rng.choice(_GRID_PREPS),
            rng.choice(_GRID_LETTERS), rng.choice(_GRID_DIGITS), rng.choice(_GRID_ADVERBS),
        ]
        grid.append(" ".join(str(w) for w in words))
    return grid + list(_ORDINARY)


@dataclass
class GeneratedSpeaker:
    """What :func:`generate_speaker` wrote.

    Attributes
    ----------
    out_dir
        The output directory.
    video
        ``speaker.mp4``: every clip joined (H.264 + AAC).
    clips
        One ``.mp4`` per utterance, in order.
    alignments
        One GRID-style ``.align`` per clip.
    truth
        ``truth.npz`` with, over all ``F`` frames of ``speaker.mp4``:
        ``landmarks (F, 68, 2)`` float32, ``mouth (F, 6)`` (columns
        ``mouth_params``), ``blink (F,)``, ``brow (F,)``, ``viseme (F,)`` index
        into ``viseme_names``, ``phoneme (F,)`` index into ``phoneme_names``
        (the phoneme sounding at the frame time), ``clip (F,)`` clip index,
        ``clip_start (C,)`` / ``clip_frames (C,)``, the phoneme event table
        ``phoneme_start``/``phoneme_end`` (s, on the joined timeline),
        ``phoneme_label``, ``phoneme_clip``, blink start times ``blink_start (K,)``,
        brow-raise events ``brow_events (K, 3)`` (start s, length s, amplitude)
        and ``rest_landmarks (68, 2)`` (the photo's).
    manifest
        ``manifest.json``.
    n_frames, duration, fps
        Totals of ``speaker.mp4``.
    texts
        What each clip says.
    """

    out_dir: Path
    video: Path
    clips: list[Path]
    alignments: list[Path]
    truth: Path
    manifest: Path
    n_frames: int
    duration: float
    fps: int
    texts: list[str] = field(default_factory=list)


@dataclass
class _Clip:
    text: str
    audio: np.ndarray
    phonemes: list[tuple[str, float, float]]  # clip-relative seconds
    words: list[tuple[str, float, float]]
    n_frames: int


@dataclass(frozen=True)
class ClipPlan:
    """How one clip of a synthetic speaker is spoken: its text, espeak-ng settings and silent padding.

    ``base_rate`` / ``base_pitch`` are the speaker's (every clip's ``rate`` / ``pitch`` is jittered
    around them); ``lead`` and ``tail`` are the seconds of silence before and after the speech.
    """

    text: str
    voice: str
    rate: int
    pitch: int
    pitch_range: int
    lead: float
    tail: float
    base_rate: int
    base_pitch: int

    @property
    def job(self) -> tuple[str, str, int, int, int]:
        """The ``(text, voice, rate, pitch, pitch_range)`` tuple :func:`_speak_all` speaks."""
        return (self.text, self.voice, self.rate, self.pitch, self.pitch_range)


def plan_speech(rng: np.random.Generator, *, minutes: float, sentences: Sequence[str], voice: str) -> list[ClipPlan]:
    """Every clip's :class:`ClipPlan`, drawn from ``rng`` in the order :func:`generate_speaker` draws them.

    The speech plan is the first thing the generator draws from its seeded generator, so the same
    seed, length and sentences give the same plan: :mod:`hierface.synthspeaker.respeak` replays it to
    speak a generated speaker's sentences again (in another voice).
    """
    texts = _plan(minutes * 60.0, sentences, rng)
    base_rate = int(rng.integers(150, 171))
    base_pitch = int(rng.integers(42, 58))
    settings = [(int(base_rate + rng.integers(-12, 13)), int(np.clip(base_pitch + rng.integers(-4, 5), 0, 100)),
                 int(rng.integers(40, 65))) for _ in texts]
    pads = [(float(rng.uniform(0.25, 0.55)), float(rng.uniform(0.3, 0.7))) for _ in texts]
    return [ClipPlan(t, voice, r, p, pr, lead, tail, base_rate, base_pitch)
            for t, (r, p, pr), (lead, tail) in zip(texts, settings, pads)]


def _plan(total_s: float, sentences: Sequence[str], rng: np.random.Generator) -> list[str]:
    order = list(rng.permutation(len(sentences)))
    texts: list[str] = []
    est = 0.0
    k = 0
    while est < total_s:
        r = rng.random()
        if r < 0.08:
            texts.append(str(rng.choice(_NONVERBAL)))
            est += 1.5
            continue
        s = sentences[order[k % len(order)]]
        k += 1
        if k % len(order) == 0:
            order = list(rng.permutation(len(sentences)))
        if r < 0.22:
            s = f"{rng.choice(_HESITATIONS)} {s[0].lower() + s[1:] if s[:2] != 'I ' else s}"
        texts.append(s)
        est += 0.7 + 0.075 * len(s)
    return texts


def _tts_batch(jobs: list[tuple[str, str, int, int, int]]) -> list[tuple[np.ndarray, int, list, list]]:
    """Speak every job in order (run in a fresh worker process; see :func:`_speak_all`)."""
    out = []
    for text, voice, rate, pitch, prange in jobs:
        utt = _tts.synthesize(text, voice=voice, rate=rate, pitch=pitch, pitch_range=prange)
        out.append((utt.audio, utt.rate, [(p.phoneme, p.start, p.end) for p in utt.phonemes],
                    [(w.word, w.start, w.end) for w in utt.words]))
    return out


def _speak_all(jobs: list[tuple[str, str, int, int, int]]) -> list[tuple[np.ndarray, int, list, list]]:
    """Run :func:`_tts_batch` in a fresh process.

    espeak-ng's wave generator keeps state from one utterance to the next, so
    the same text comes out a few samples different on a second call in one
    process. A fresh process per corpus makes a seed reproduce its audio
    bit for bit.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    try:
        with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as ex:
            return ex.submit(_tts_batch, jobs).result()
    except (OSError, RuntimeError) as exc:  # no subprocesses allowed: fall back, reproducible only per process
        log.warning("could not start a speech worker process (%s); audio may differ between runs", exc)
        return _tts_batch(jobs)


def clip_frames(n_samples: int, rate: int, *, lead: float, tail: float, fps: float) -> int:
    """Video frames of a clip whose ``n_samples`` of speech at ``rate`` Hz sit between ``lead`` and ``tail``
    seconds of silence (the clip's length rounded up to a whole frame)."""
    return int(np.ceil((lead + n_samples / rate + tail) * fps))


def padded_audio(audio: np.ndarray, rate: int, *, lead: float, n_frames: int, fps: float) -> np.ndarray:
    """int16 ``audio`` placed ``lead`` seconds into ``n_frames / fps`` seconds of silence (cut at the end)."""
    out = np.zeros(int(round(n_frames / fps * rate)), np.int16)
    i0 = int(round(lead * rate))
    seg = audio[: max(0, len(out) - i0)]
    out[i0 : i0 + len(seg)] = seg
    return out


def padded_phonemes(phonemes: Sequence[tuple[str, float, float]], *, lead: float,
                    clip_end: float) -> list[tuple[str, float, float]]:
    """Speech-relative ``(phoneme, start, end)`` moved ``lead`` seconds on, with pauses (``"_"``) filling the
    clip's silent lead and tail up to ``clip_end`` -- the added silences are pauses too, so the mouth rests."""
    out = [(p, s + lead, e + lead) for p, s, e in phonemes]
    first = out[0][1] if out else clip_end
    last = out[-1][2] if out else 0.0
    return ([("_", 0.0, first)] if first > 0 else []) + out + ([("_", last, clip_end)] if last < clip_end else [])


def _make_clip(plan: ClipPlan, spoken: tuple, *, fps: int) -> _Clip:
    text, lead, tail = plan.text, plan.lead, plan.tail
    audio, sr, phon, words = spoken
    n_frames = clip_frames(len(audio), sr, lead=lead, tail=tail, fps=fps)
    out = padded_audio(audio, sr, lead=lead, n_frames=n_frames, fps=fps)
    phonemes = padded_phonemes(phon, lead=lead, clip_end=n_frames / fps)
    words_ = [(w, s + lead, e + lead) for w, s, e in words]
    return _Clip(text=text, audio=out, phonemes=phonemes, words=words_, n_frames=n_frames)


def _align_text(words: list[tuple[str, float, float]], duration: float) -> str:
    lines = []
    t = 0
    end_all = int(round(duration * ALIGN_RATE))
    for word, s, e in words:
        a = int(round(s * ALIGN_RATE))
        b = int(round(e * ALIGN_RATE))
        token = "".join(ch for ch in word.lower() if ch.isalnum() or ch == "'") or "sil"
        if a > t:
            lines.append(f"{t} {a} sil")
        a = max(a, t)
        if b <= a:
            continue
        lines.append(f"{a} {b} {token}")
        t = b
    if end_all > t:
        lines.append(f"{t} {end_all} sil")
    return "\n".join(lines) + "\n"


def _frame_labels(segments: list[tuple[str, float, float]], names: list[str], times: np.ndarray,
                  default: int) -> np.ndarray:
    out = np.full(len(times), default, np.int16)
    for lab, s, e in segments:
        out[(times >= s) & (times < e)] = names.index(lab)
    return out


def generate_speaker(
    out_dir: str | os.PathLike,
    *,
    minutes: float = 3.0,
    seed: int = 0,
    sentences: Sequence[str] | None = None,
    fps: int = 25,
    voice: str = "en-us",
    noise: float = 1.0,
    crf: int = 18,
    progress: bool | None = None,
) -> GeneratedSpeaker:
    """Make a synthetic talking-face corpus of about ``minutes`` of speech.

    Parameters
    ----------
    out_dir
        Directory to write into (created; existing generated files are replaced).
    minutes
        Approximate total length; clips are added until it is reached.
    seed
        Seed of every random choice (sentence order, hesitations, pauses,
        speaking rate/pitch jitter, blinks, brow raises, camera noise).
    sentences
        Sentences to speak; default :func:`default_sentences`.
    fps
        Video frame rate.
    voice
        espeak-ng voice, e.g. ``"en-us"`` or ``"en"``.
    noise
        Camera noise standard deviation in grey levels (0 for none).
    crf
        x264 quality (lower is better; 18 is near-lossless).
    progress
        Show a progress bar; default: only when stderr is a terminal.

    Returns
    -------
    GeneratedSpeaker
        Paths and totals of what was written.
    """
    from hierface.progress import progress_bar

    if minutes <= 0:
        raise ValueError("minutes must be positive")
    out = Path(out_dir)
    (out / "clips").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    sents = list(sentences) if sentences is not None else default_sentences()
    if not sents:
        raise ValueError("sentences is empty")
    plan = plan_speech(rng, minutes=minutes, sentences=sents, voice=voice)
    texts = [c.text for c in plan]
    _tts.synthesize("check", voice=voice)  # fail early, in this process, on a bad voice or missing library
    spoken = _speak_all([c.job for c in plan])
    clips = [_make_clip(c, sp, fps=fps) for c, sp in zip(plan, spoken)]
    base_rate, base_pitch = plan[0].base_rate, plan[0].base_pitch
    total_frames = sum(c.n_frames for c in clips)
    sr = _tts.sample_rate()
    log.info("synthesised %d utterances, %.1f s of speech", len(clips), total_frames / fps)

    photo = _face.load_face()
    rig = _face.FaceRig(photo.landmarks)
    renderer = _face.FaceRenderer(photo, rig=rig, noise=noise, seed=seed)
    duration = total_frames / fps
    blink_starts = _face.sample_blinks(duration, seed=rng)
    brow_events = _face.sample_brow_raises(duration, seed=rng)
    blink_all = _face.blink_track(blink_starts, n_frames=total_frames, fps=fps)
    brow_all = _face.brow_track(brow_events, n_frames=total_frames, fps=fps)

    viseme_names = list(_face.VISEMES)
    phoneme_names = sorted({p for c in clips for p, _, _ in c.phonemes} | {"_"})
    landmarks = np.zeros((total_frames, 68, 2), np.float32)
    mouth = np.zeros((total_frames, 6), np.float32)
    viseme = np.zeros(total_frames, np.int16)
    phon = np.zeros(total_frames, np.int16)
    clip_idx = np.zeros(total_frames, np.int32)
    clip_start = np.zeros(len(clips), np.int64)
    clip_frames = np.array([c.n_frames for c in clips], np.int64)
    ev_start, ev_end, ev_label, ev_clip = [], [], [], []
    clip_paths, align_paths, clip_meta = [], [], []

    full_audio = np.concatenate([c.audio for c in clips])
    w, h = photo.size
    show = sys.stderr.isatty() if progress is None else bool(progress)
    bar = progress_bar(total=total_frames, unit="frame", desc="synth-speaker", enabled=show)
    f0 = 0
    # one x264 thread: multi-threaded x264 output varied from run to run on a busy machine (it costs
    # nothing here, the face rendering dominates). Not yet bit for bit: now and then one frame still
    # differs in its rightmost 8 pixel columns between runs (not traced; RGB->YUV conversion suspected)
    with VideoWriter(out / "speaker.mp4", fps=fps, size=(w, h), audio=full_audio, audio_rate=sr, crf=crf,
                     threads=1) as joined:
        for ci, clip in enumerate(clips):
            n = clip.n_frames
            sl = slice(f0, f0 + n)
            clip_start[ci] = f0
            clip_idx[sl] = ci
            t_clip = f0 / fps
            segs = _face.viseme_segments(clip.phonemes)
            m = _face.mouth_track(segs, n_frames=n, fps=fps)
            lm = rig.shapes(m, blink_all[sl], brow_all[sl])
            mouth[sl] = m
            landmarks[sl] = lm
            times = np.arange(n) / fps
            viseme[sl] = _frame_labels(segs, viseme_names, times, viseme_names.index("rest"))
            phon[sl] = _frame_labels(clip.phonemes, phoneme_names, times, phoneme_names.index("_"))
            for p, s, e in clip.phonemes:
                ev_start.append(s + t_clip)
                ev_end.append(e + t_clip)
                ev_label.append(p)
                ev_clip.append(ci)
            name = f"s{ci:03d}"
            vpath = out / "clips" / f"{name}.mp4"
            apath = out / "clips" / f"{name}.align"
            with VideoWriter(vpath, fps=fps, size=(w, h), audio=clip.audio, audio_rate=sr, crf=crf,
                             threads=1) as vw:
                for k in range(n):
                    frame = renderer.render(lm[k])
                    vw.write(frame)
                    joined.write(frame)
                    bar.update(1)
            apath.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(apath) as tmp:
                tmp.write_text(_align_text(clip.words, n / fps), encoding="utf-8")
            clip_paths.append(vpath)
            align_paths.append(apath)
            clip_meta.append({
                "name": name, "video": f"clips/{name}.mp4", "align": f"clips/{name}.align", "text": clip.text,
                "start_frame": int(f0), "n_frames": int(n), "duration": n / fps,
                "words": [[wd, round(s, 4), round(e, 4)] for wd, s, e in clip.words],
            })
            f0 += n
    bar.close()

    label_len = max(len(p) for p in phoneme_names)
    truth = {
        "landmarks": landmarks,
        "rest_landmarks": np.asarray(photo.landmarks, np.float32),
        "neutral_landmarks": rig.neutral.astype(np.float32),
        "mouth": mouth,
        "mouth_params": np.array(_face.MOUTH_PARAMS),
        "blink": blink_all,
        "brow": brow_all,
        "viseme": viseme,
        "viseme_names": np.array(viseme_names),
        "phoneme": phon,
        "phoneme_names": np.array(phoneme_names, dtype=f"<U{label_len}"),
        "phoneme_start": np.array(ev_start, np.float64),
        "phoneme_end": np.array(ev_end, np.float64),
        "phoneme_label": np.array(ev_label, dtype=f"<U{label_len}"),
        "phoneme_clip": np.array(ev_clip, np.int32),
        "clip": clip_idx,
        "clip_start": clip_start,
        "clip_frames": clip_frames,
        "blink_start": blink_starts,
        "brow_events": brow_events,
        "fps": np.array(fps),
    }
    write_npz(out / "truth.npz", truth)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "seed": int(seed),
        "minutes_requested": float(minutes),
        "fps": int(fps),
        "size": [int(w), int(h)],
        "audio_rate": int(sr),
        "n_frames": int(total_frames),
        "duration": total_frames / fps,
        "video": "speaker.mp4",
        "truth": "truth.npz",
        "voice": voice,
        "align_rate": ALIGN_RATE,
        "clips": clip_meta,
        "n_blinks": int(len(blink_starts)),
        "n_brow_raises": int(len(brow_events)),
        "provenance": {
            "face": "skimage.data.astronaut() (NASA portrait of Eileen Collins, public domain), "
                    "landmarks by dlib shape_predictor_68_face_landmarks",
            "speech": f"espeak-ng via espeakng-loader, voice {voice!r}, rate {base_rate} wpm, pitch {base_pitch}",
            "generator": "hierface.synthspeaker.generate_speaker",
            "noise": float(noise),
            "crf": int(crf),
        },
    }
    write_json(out / "manifest.json", manifest)
    log.info("wrote %s: %d clips, %d frames (%.1f s)", out, len(clips), total_frames, total_frames / fps)
    return GeneratedSpeaker(
        out_dir=out, video=out / "speaker.mp4", clips=clip_paths, alignments=align_paths,
        truth=out / "truth.npz", manifest=out / "manifest.json", n_frames=total_frames,
        duration=total_frames / fps, fps=fps, texts=[c.text for c in clips],
    )
