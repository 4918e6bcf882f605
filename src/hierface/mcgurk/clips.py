"""Single-word clips: cut from a corpus with word alignments, or read from a folder of recordings.

A :class:`WordClip` holds the frames (and landmarks, from a corpus) and the audio of one spoken
word with some context either side, and where the word starts and ends inside the clip. The
stimulus builder (:mod:`hierface.mcgurk.stimuli`) lines clips up on their word onsets.

Two sources give clips by word:

* :class:`CorpusWords` - any corpus with word alignments (``sil``/``sp`` are never words).
  A word said several times is taken, by default, from the occurrence whose aligned duration is
  closest to the median of that word's durations (robust to a bad alignment); a tuple can name an
  observation and/or an occurrence index instead.
* :class:`FolderWords` - a folder of user recordings ``WORD.mp4`` (video and audio; used as a video
  word or an audio word) or ``WORD.wav``/``.flac`` (audio only). The word's onset and end are found
  from the audio energy. Folder clips have no landmarks.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hierface.errors import CorpusError, InputFileError
from hierface.mcgurk.tuples import WordChoice, normalise_response

log = logging.getLogger(__name__)

SILENCE_WORDS = frozenset({"sil", "sp", "sil.", "<sil>", "silence"})


@dataclass
class WordClip:
    """One spoken word with context.

    Attributes
    ----------
    word : str
    frames : list of (H, W, 3) uint8 RGB or None
        Video frames at ``fps`` (None for an audio-only recording).
    landmarks : (F, P, 2) float64 or None
        Face landmarks of the frames (from a corpus), gaps filled from the nearest landmarked frame.
    fps : float or None
    audio : (N,) float32
        Mono audio starting at the time of the first frame.
    audio_rate : int
    onset_s, offset_s : float
        Start and end of the word, seconds from the start of the clip.
    context_audio : (M,) float32 or None
        Longer audio around the clip (the whole sentence) for speech-driven synthesis.
    context_offset_s : float
        Where the clip starts inside ``context_audio``.
    source : dict
        Where the clip came from (corpus path, observation, word times, or file path).
    """

    word: str
    frames: list[np.ndarray] | None
    landmarks: np.ndarray | None
    fps: float | None
    audio: np.ndarray
    audio_rate: int
    onset_s: float
    offset_s: float
    context_audio: np.ndarray | None = None
    context_offset_s: float = 0.0
    source: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        """Length of the clip: its frames when it has video, else its audio."""
        if self.frames is not None and self.fps:
            return len(self.frames) / self.fps
        return len(self.audio) / self.audio_rate

    @property
    def word_duration_s(self) -> float:
        return self.offset_s - self.onset_s


@dataclass(frozen=True)
class Occurrence:
    """A word in a corpus observation (times in seconds from the observation start)."""

    observation: str
    index: int  # occurrence number among this word's occurrences, in corpus order
    start_s: float
    end_s: float


def _fill_landmarks(lm: np.ndarray) -> np.ndarray | None:
    """Replace frames without landmarks (NaN) by the nearest landmarked frame; None if there is none."""
    lm = np.array(lm, dtype=np.float64)
    good = np.all(np.isfinite(lm.reshape(len(lm), -1)), axis=1)
    if not good.any():
        return None
    idx = np.flatnonzero(good)
    for i in np.flatnonzero(~good):
        lm[i] = lm[idx[np.argmin(np.abs(idx - i))]]
    return lm


class CorpusWords:
    """Word clips cut from a corpus with word alignments.

    Parameters
    ----------
    corpus : Corpus or path
    """

    def __init__(self, corpus) -> None:
        from hierface.corpus.store import Corpus

        self.corpus = corpus if isinstance(corpus, Corpus) else Corpus(corpus)
        self._index: dict[str, list[Occurrence]] | None = None

    @property
    def index(self) -> dict[str, list[Occurrence]]:
        """Normalised word -> its occurrences in corpus order."""
        if self._index is None:
            idx: dict[str, list[Occurrence]] = {}
            for obs in self.corpus.observations:
                for w in obs.words:
                    key = normalise_response(w.word)
                    if not key or key in SILENCE_WORDS:
                        continue
                    lst = idx.setdefault(key, [])
                    lst.append(Occurrence(obs.name, len(lst), float(w.start_s), float(w.end_s)))
            if not idx:
                raise CorpusError(f"{self.corpus.root}: the corpus has no word alignments; build it with "
                                  "--align-dir, or give a folder of word clips (--clips)")
            self._index = idx
        return self._index

    def has(self, word: str) -> bool:
        return normalise_response(word) in self.index

    def occurrences(self, word: str) -> list[Occurrence]:
        key = normalise_response(word)
        if key not in self.index:
            known = ", ".join(sorted(self.index)[:40])
            raise CorpusError(f"the word {word!r} is never said in {self.corpus.root}; choose tuples from words "
                              f"the corpus has (e.g. {known})")
        return self.index[key]

    def choose(self, word: str, choice: WordChoice | None = None) -> Occurrence:
        """The occurrence of ``word`` to use (see the module docstring)."""
        occs = self.occurrences(word)
        if choice is not None and choice.observation is not None:
            occs = [o for o in occs if o.observation == choice.observation]
            if not occs:
                raise CorpusError(f"observation {choice.observation!r} does not contain the word {word!r}")
        if choice is not None and choice.occurrence is not None:
            if choice.occurrence >= len(occs):
                raise CorpusError(f"the word {word!r} has only {len(occs)} occurrence(s) there; occurrence "
                                  f"{choice.occurrence} does not exist (0-based)")
            return occs[choice.occurrence]
        durs = np.array([o.end_s - o.start_s for o in occs])
        return occs[int(np.argmin(np.abs(durs - np.median(durs))))]

    def clip(self, word: str, choice: WordChoice | None = None, *, before_s: float = 0.1, after_s: float = 0.1,
             video: bool = True) -> WordClip:
        """Cut ``word`` with ``before_s`` / ``after_s`` seconds of context (clamped to its observation)."""
        occ = self.choose(word, choice)
        c = self.corpus
        obs = c.observation(occ.observation)
        fps = c.fps
        sr = c.audio_sample_rate
        f0 = max(0, int(math.floor((occ.start_s - before_s) * fps)))
        f1 = min(obs.n_frames, int(math.ceil((occ.end_s + after_s) * fps)))
        if f1 <= f0:
            raise CorpusError(f"the word {word!r} in {obs.name} falls outside its observation's frames")
        t0 = f0 / fps
        obs_audio = np.asarray(c.audio[obs.sample_start:obs.sample_stop], dtype=np.float32)
        s0 = int(round(t0 * sr))
        s1 = min(len(obs_audio), int(round(f1 / fps * sr)))
        audio = obs_audio[s0:s1]
        frames = lms = None
        if video:
            frames = list(c.iter_frames(obs.frame_start + f0, obs.frame_start + f1))
            lms = _fill_landmarks(c.landmarks[obs.frame_start + f0: obs.frame_start + f1])
            if len(frames) != f1 - f0:
                raise CorpusError(f"{c.root}: decoded {len(frames)} frames of {obs.name}, expected {f1 - f0}")
        return WordClip(
            word=word, frames=frames, landmarks=lms, fps=fps if video else None, audio=audio, audio_rate=sr,
            onset_s=occ.start_s - t0, offset_s=occ.end_s - t0, context_audio=obs_audio, context_offset_s=t0,
            source={"kind": "corpus", "corpus": str(c.root), "observation": obs.name, "occurrence": occ.index,
                    "word_start_s": occ.start_s, "word_end_s": occ.end_s, "clip_start_s": t0,
                    "clip_frames": [obs.frame_start + f0, obs.frame_start + f1]},
        )


def detect_word_bounds(audio: np.ndarray, rate: int, *, threshold_db: float = -30.0,
                       frame_s: float = 0.01) -> tuple[float, float]:
    """Onset and end (s) of the speech in a single-word recording, from short-time energy.

    The word spans the first to the last 10 ms frame whose RMS is within ``threshold_db`` of the
    loudest frame.
    """
    x = np.asarray(audio, dtype=np.float64)
    n = max(1, int(round(frame_s * rate)))
    m = len(x) // n
    if m == 0:
        raise InputFileError("the recording is shorter than 10 ms")
    rms = np.sqrt(np.mean(x[: m * n].reshape(m, n) ** 2, axis=1) + 1e-20)
    db = 20 * np.log10(rms / rms.max())
    loud = np.flatnonzero(db > threshold_db)
    if rms.max() < 1e-4 or len(loud) == 0:
        raise InputFileError("the recording is silent; record the word again")
    return loud[0] * frame_s, (loud[-1] + 1) * frame_s


class FolderWords:
    """Word clips from a folder of recordings named by word (``bat.mp4``, ``vet.mp4``, ``mat.wav``)."""

    VIDEO_EXT = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".mpg")
    AUDIO_EXT = (".wav", ".flac")

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputFileError(f"{self.folder}: no such folder of word clips")

    def _find(self, word: str, exts: tuple[str, ...]) -> Path | None:
        key = normalise_response(word)
        for p in sorted(self.folder.iterdir()):
            if p.suffix.lower() in exts and normalise_response(p.stem) == key:
                return p
        return None

    def has(self, word: str, *, video: bool = False) -> bool:
        return self._find(word, self.VIDEO_EXT if video else self.VIDEO_EXT + self.AUDIO_EXT) is not None

    def clip(self, word: str, choice: WordChoice | None = None, *, before_s: float = 0.1, after_s: float = 0.1,
             video: bool = True) -> WordClip:
        """Read ``word``'s recording (the whole file; ``before_s``/``after_s`` are ignored)."""
        from hierface.io import media

        path = self._find(word, self.VIDEO_EXT if video else self.VIDEO_EXT + self.AUDIO_EXT)
        if path is None:
            want = "WORD.mp4 (video with sound)" if video else "WORD.mp4 or WORD.wav"
            raise InputFileError(f"{self.folder}: no recording of {word!r}; add {want} named {word}")
        if path.suffix.lower() in self.AUDIO_EXT:
            import soundfile as sf

            try:
                audio, rate = sf.read(str(path), dtype="float32", always_2d=True)
            except (OSError, RuntimeError, sf.LibsndfileError) as exc:
                raise InputFileError(f"{path}: cannot read the audio ({exc})") from None
            audio = audio.mean(axis=1)
        else:
            audio, rate = media.read_audio(path)
        try:
            on, off = detect_word_bounds(audio, rate)
        except InputFileError as exc:
            raise InputFileError(f"{path}: {exc}") from None
        frames = None
        fps = None
        if video:
            fps = float(media.quick_info(path).fps)
            frames = list(media.iter_frames(path))
            if not frames:
                raise InputFileError(f"{path}: has no video frames")
        return WordClip(word=word, frames=frames, landmarks=None, fps=fps, audio=np.asarray(audio, np.float32),
                        audio_rate=int(rate), onset_s=on, offset_s=off, context_audio=np.asarray(audio, np.float32),
                        context_offset_s=0.0,
                        source={"kind": "folder", "path": str(path), "word_start_s": on, "word_end_s": off})
