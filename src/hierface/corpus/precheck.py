"""Checks of the input videos before any long work (landmarking, training).

Everything that can be known from the inputs in a few seconds is checked
first, so a recording that cannot work is refused at once with one line
saying what is wrong and what to do, instead of after minutes of
landmarking. Per clip (:func:`check_clip`), from one pass over its packets
(:func:`hierface.io.media.scan`: video demuxed, audio decoded):

- the file opens and holds a video stream (a truncated or damaged file is
  called that, not "has no audio stream");
- it has an audio stream with sound in it;
- its frame rate is between :data:`MIN_FPS` and :data:`MAX_FPS`;
- it is at least ``min_clip_s`` long;
- every packet reads and every audio packet decodes (a damaged stream is
  refused now rather than after landmarking);
- the video stream runs as long as the container says (warning: the file
  looks truncated, the frames that decode are used);
- the audio is not clipped, absurdly loud or DC only (warnings).

Across clips (:func:`check_inputs`): frame rates, sizes and audio rates
agree; with ``min_speech_s`` there is enough speech for the speech models;
with ``face_frames`` a face detection on a few frames sampled across the
clips (:func:`face_widths`) finds a face of a size the hierarchy can model
(about :data:`MIN_FACE_PX` wide or more, and inside the frame).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Sequence

import numpy as np

from hierface.errors import CorpusError, MediaError
from hierface.io import media

__all__ = ["MIN_FPS", "MAX_FPS", "MIN_CLIP_S", "MIN_FACE_PX", "ClipCheck", "InputCheck", "check_clip",
           "check_inputs", "audio_warnings", "face_widths"]

log = logging.getLogger(__name__)

MIN_FPS, MAX_FPS = 10.0, 120.0
#: shortest clip a corpus accepts, seconds
MIN_CLIP_S = 0.2
#: narrowest face (landmark extent, pixels) the hierarchy's mouth and eye nodes can be modelled from
MIN_FACE_PX = 60.0
#: the video stream may end this much before the container's stated duration without a warning
END_TOLERANCE_S = 0.25
#: frames the detector runs on (at most) when face sizes are checked
FACE_FRAMES = 4
#: frames are shrunk to at most this height before the face check's detection (speed on HD video)
DETECT_HEIGHT = 480
#: landmark extent (jaw width) per Haar-cascade face-box width, measured on GRID s1 (median 0.74)
LANDMARKS_PER_BOX = 0.74


@dataclass(frozen=True)
class ClipCheck:
    """What the quick checks found about one clip."""

    path: Path
    fps: Fraction
    width: int
    height: int
    duration_s: float
    audio_rate: int
    speech_s: float
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class InputCheck:
    """All clips' checks plus the face widths measured on sampled frames."""

    clips: tuple[ClipCheck, ...]
    face_widths_px: tuple[float, ...] = field(default=())

    @property
    def duration_s(self) -> float:
        return float(sum(c.duration_s for c in self.clips))

    @property
    def speech_s(self) -> float:
        return float(sum(c.speech_s for c in self.clips))

    @property
    def warnings(self) -> list[str]:
        return [w for c in self.clips for w in c.warnings]


def audio_warnings(audio: np.ndarray, rate: int, *, name: str) -> list[str]:
    """Warnings about audio that decodes but is suspect: clipped, absurdly loud or DC only.

    Raises :class:`~hierface.errors.MediaError` when there is no sound at all
    (silent or constant), since no speech model can learn from that.
    """
    x = np.asarray(audio, dtype=np.float64)
    if x.size < rate * 0.1:
        raise MediaError(f"{name}: the audio track holds only {x.size / rate:.2f} s; the file looks truncated "
                         "or the track is empty; re-export the video with its sound")
    mean, ac = float(x.mean()), float(x.std())
    peak = float(np.abs(x).max())
    if peak < 1e-4:
        raise MediaError(f"{name}: the audio track is silent; record with the microphone on (a corpus needs the speech)")
    out = []
    if ac < 1e-3:
        raise MediaError(f"{name}: the audio track is a constant level (DC only, no sound); check the recording's "
                         "audio input")
    if abs(mean) > 0.05 and abs(mean) > ac:
        out.append(f"{name}: the audio has a large DC offset ({mean:+.2f} of full scale); the speech models use "
                   "it as is; remove it (high-pass filter) if the results look poor")
    clipped = float(np.mean(np.abs(x) >= 0.999 * max(peak, 1e-9))) if peak >= 0.99 else 0.0
    if clipped > 0.001:
        out.append(f"{name}: {100 * clipped:.1f} % of the audio samples are clipped at full scale; record at a "
                   "lower input level for better speech models")
    rms_db = 20 * np.log10(max(float(np.sqrt(np.mean(x ** 2))), 1e-12))
    if rms_db > -6.0:
        out.append(f"{name}: the audio is absurdly loud (RMS {rms_db:.1f} dBFS; speech is usually -30 to -15); "
                   "check the recording level")
    return out


def check_clip(path: str | os.PathLike, *, min_clip_s: float = MIN_CLIP_S) -> ClipCheck:
    """Check one clip from a quick pass over its packets (raises :class:`MediaError` on what cannot work)."""
    from hierface.corpus.split import speech_seconds

    path = Path(path)
    s = media.scan(path)
    fps = float(s.fps)
    if s.n_video_packets == 0:
        raise MediaError(f"{path}: no video frame can be read; the file is truncated or damaged")
    if s.audio_rate is None:
        if s.error is not None or s.video_end_s < 1.0:
            raise MediaError(f"{path}: only {s.video_end_s:.2f} s of video can be read and no audio stream was "
                             "found: the file looks truncated or damaged; copy or export it again")
        raise MediaError(f"{path}: has no audio stream; a corpus needs the speech that goes with the video "
                         "(record or export the video with its sound)")
    if not MIN_FPS <= fps <= MAX_FPS:
        raise MediaError(f"{path}: frame rate {fps:g} fps is outside {MIN_FPS:g}-{MAX_FPS:g} fps; convert the video "
                         "to a usual rate (e.g. 25 or 30 fps)")
    warnings = []
    stated = s.container_duration_s
    if s.error is not None:  # decoding would fail the same way after landmarking: say so now
        raise MediaError(f"{path}: cannot be read past {s.video_end_s:.2f} s of video / {s.audio_s:.2f} s of audio "
                         f"({s.error}): the file is damaged; copy or export it again")
    if stated is not None and s.video_end_s < stated - max(END_TOLERANCE_S, 2.0 / fps):
        warnings.append(f"{path}: the video stream ends at {s.video_end_s:.2f} s but the file says it lasts "
                        f"{stated:.2f} s: it looks truncated; only the {s.n_video_packets} frames that decode are used")
    duration = s.video_end_s
    if duration < min_clip_s:
        raise MediaError(f"{path}: is only {duration:.2f} s long; clips must be at least {min_clip_s:g} s")
    warnings += audio_warnings(s.audio, s.audio_rate, name=str(path))
    if s.audio_s < duration - 0.5:
        warnings.append(f"{path}: the audio ends at {s.audio_s:.2f} s, {duration - s.audio_s:.2f} s before the video; "
                        "the rest of the video has no speech")
    for w in warnings:
        log.warning("%s", w)
    return ClipCheck(path, s.fps, s.width, s.height, duration, s.audio_rate,
                     speech_seconds(s.audio, s.audio_rate), tuple(warnings))


def face_widths(videos: Sequence[Path], durations: Sequence[float], *,
                n: int = FACE_FRAMES) -> list[tuple[Path, float, float | None, bool]]:
    """Detect the face on ``n`` frames spread over ``videos``.

    Uses OpenCV's frontal-face Haar cascade (shipped with ``opencv-python``; it loads in a
    fraction of a second, where dlib's detector and predictor take seconds on a busy machine):
    this is a size check, not the landmarking.

    Returns ``(video, time_s, width_px, inside)`` per sampled frame: the face's width in source
    pixels, estimated as :data:`LANDMARKS_PER_BOX` times the largest detection box's width (``None``
    when no face was found), and whether the box lies inside the frame.
    """
    import cv2

    total = float(sum(durations))
    picks = []
    for k in range(n):
        t = total * (k + 0.5) / n
        for v, d in zip(videos, durations):
            if t < d:
                picks.append((v, t))
                break
            t -= d
    cascade = cv2.CascadeClassifier(str(Path(cv2.data.haarcascades) / "haarcascade_frontalface_default.xml"))
    if cascade.empty():  # pragma: no cover - a broken OpenCV install
        raise CorpusError("OpenCV's face cascade file is missing; reinstall opencv-python (make install)")
    out = []
    for v, t in picks:
        frame = media.frame_near(v, t)
        h, w = frame.shape[:2]
        scale = min(1.0, DETECT_HEIGHT / h)
        grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        if scale < 1:
            grey = cv2.resize(grey, (int(round(w * scale)), int(round(h * scale))), interpolation=cv2.INTER_AREA)
        boxes = cascade.detectMultiScale(grey, scaleFactor=1.1, minNeighbors=5, minSize=(20, 20))
        if len(boxes) == 0:
            out.append((v, t, None, False))
            continue
        x, y, bw, bh = (float(c) / scale for c in max(boxes, key=lambda b: b[2] * b[3]))
        inside = x >= 0 and y >= 0 and x + bw < w and y + bh < h
        out.append((v, t, LANDMARKS_PER_BOX * bw, bool(inside)))
    return out


def check_inputs(videos: Sequence[str | os.PathLike], *, min_clip_s: float = MIN_CLIP_S,
                 min_speech_s: float = 0.0, face_frames: int = FACE_FRAMES,
                 min_face_px: float = MIN_FACE_PX, purpose: str = "a corpus") -> InputCheck:
    """Check every input clip and their agreement; raise a one-line error on the first problem.

    Parameters
    ----------
    videos : the input clips.
    min_clip_s : shortest acceptable clip.
    min_speech_s : speech (voice-activity seconds, all clips together) needed; 0 skips the check.
    face_frames : frames sampled for the face-size check; 0 skips it.
    min_face_px : narrowest acceptable face (landmark extent, source pixels).
    purpose : what the inputs are for, used in the error messages.
    """
    paths = [Path(v) for v in videos]
    if not paths:
        raise CorpusError("no input videos given")
    stems = [p.stem for p in paths]
    dupes = sorted({s for s in stems if stems.count(s) > 1})
    if dupes:
        raise CorpusError(f"several input videos share a file stem ({', '.join(dupes)}); observations are named by stem")
    clips = [check_clip(p, min_clip_s=min_clip_s) for p in paths]
    first = clips[0]
    for c in clips[1:]:
        if c.fps != first.fps:
            raise CorpusError(f"{c.path}: frame rate {float(c.fps):g} differs from {first.path}'s {float(first.fps):g}; "
                              "convert the clips to one rate")
        if (c.width, c.height) != (first.width, first.height):
            raise CorpusError(f"{c.path}: frame size {c.width}x{c.height} differs from {first.path}'s "
                              f"{first.width}x{first.height}; convert the clips to one size")
        if c.audio_rate != first.audio_rate:
            raise CorpusError(f"{c.path}: audio rate {c.audio_rate} Hz differs from {first.path}'s "
                              f"{first.audio_rate} Hz; convert the clips to one rate")
    result = InputCheck(tuple(clips))
    if min_speech_s > 0 and result.speech_s < min_speech_s:
        raise CorpusError(f"the input holds only {result.speech_s:.1f} s of speech ({result.duration_s:.1f} s of "
                          f"video); {purpose} needs at least {min_speech_s:g} s: record more speech")
    if face_frames > 0:
        found = face_widths(paths, [c.duration_s for c in clips], n=face_frames)
        widths = [w for _, _, w, _ in found if w is not None]
        if not widths:
            raise CorpusError(f"no face found on {len(found)} frames sampled from the input (at "
                              f"{', '.join(f'{t:.1f} s' for _, t, _, _ in found)}): the face is missing or smaller "
                              f"than about {min_face_px:g} px; record closer, front-on")
        median = float(np.median(widths))
        if median < min_face_px:
            raise CorpusError(f"the face is only {median:.0f} px wide (median of {len(widths)} sampled frames); the "
                              f"hierarchy needs at least {min_face_px:g} px: record closer or at a higher resolution")
        outside = [f"{t:.1f} s" for _, t, w, inside in found if w is not None and not inside]
        if len(outside) > len(widths) / 2:
            raise CorpusError(f"the face runs out of the frame on most sampled frames ({', '.join(outside)}): "
                              "the hierarchy needs the whole face; record from further away")
        result = InputCheck(tuple(clips), tuple(widths))
    return result


def check_corpus_for_speech(corpus, *, min_observations: int = 2, max_missing: float = 0.2) -> int:
    """Refuse, before any training, a corpus with too few observations for the speech models.

    An observation counts when at most ``max_missing`` of its frames lack a face (the speech stage's
    own rule). Returns the number that count.
    """
    no_face = np.asarray(corpus.no_face, dtype=bool)
    usable = sum(1 for o in corpus.observations
                 if o.n_frames >= 3 and no_face[o.frame_start:o.frame_stop].mean() <= max_missing)
    if usable < min_observations:
        raise CorpusError(
            f"{corpus.root}: only {usable} usable observation(s) for the speech models, which need at least "
            f"{min_observations}; rebuild the corpus with --split auto (or --split SECONDS) to cut a long recording "
            "into utterances, or train with --synth none")
    return usable
