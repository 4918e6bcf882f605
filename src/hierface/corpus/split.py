"""Observations from long recordings: cutting a clip into utterances at pauses.

GRID-style corpora come as one ~3-s sentence per clip, and one clip is one
observation. A user's own footage is usually one long take; the speech
models, cross-validation and the demo's held-out part need many
observations, so :func:`plan_split` cuts a long clip at the pauses of its
speech:

1. **Voice activity** (:func:`voice_activity`): the short-time energy of the
   audio (25 ms windows, 10 ms hop) in dB; the threshold sits between the
   recording's noise floor (10th percentile) and its speech level (95th
   percentile), ``floor + 0.35 (speech - floor)``, and never less than
   12 dB above the floor. Runs of speech shorter than 60 ms are dropped and
   gaps shorter than 80 ms are bridged.
2. **Cuts** at the middle of every pause of at least ``min_pause_s``; pieces
   shorter than ``min_s`` are merged into a neighbour; pieces longer than
   ``max_s`` are cut again at their quietest moment.
3. **Context**: each observation keeps ``context_s`` of audio and video
   either side of its speech (never past the neighbouring cut); long silent
   stretches between utterances are left out of every observation (their
   frames still train the face model).

``split="none"`` keeps one observation per clip; ``split=SECONDS`` cuts at
the quietest moment near every multiple of SECONDS instead.
Clips no longer than ``auto_above_s`` (default 20 s) are never split by
default, so GRID corpora keep one observation per clip.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hierface.corpus.alignment import AlignedWord
from hierface.errors import CorpusError

__all__ = ["SplitOptions", "Segment", "parse_split", "voice_activity", "speech_seconds", "plan_split",
           "words_in"]

#: analysis window and hop of the voice-activity measure, seconds
WINDOW_S = 0.025
HOP_S = 0.010


@dataclass(frozen=True)
class SplitOptions:
    """How long clips become observations.

    Attributes
    ----------
    mode : ``"auto"`` (split clips longer than ``auto_above_s`` at pauses), ``"none"``
        (one observation per clip) or ``"fixed"`` (cut every ``seconds``).
    seconds : target length for ``mode="fixed"``.
    auto_above_s : clips up to this length stay whole in ``auto`` mode.
    min_s, max_s : bounds on an observation's length (``auto``).
    min_pause_s : the shortest pause that separates two utterances.
    context_s : audio and video kept either side of the speech.
    """

    mode: str = "auto"
    seconds: float | None = None
    auto_above_s: float = 20.0
    min_s: float = 0.8
    max_s: float = 8.0
    min_pause_s: float = 0.25
    context_s: float = 0.3

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Segment:
    """One observation cut from a clip: ``[start_s, stop_s)`` seconds from the clip's start."""

    start_s: float
    stop_s: float

    @property
    def duration_s(self) -> float:
        return self.stop_s - self.start_s


def parse_split(value: str | float | None) -> SplitOptions:
    """``--split`` text (``auto``, ``none`` or a length in seconds) -> :class:`SplitOptions`."""
    if value is None or str(value).strip().lower() == "auto":
        return SplitOptions()
    text = str(value).strip().lower()
    if text == "none":
        return SplitOptions(mode="none")
    try:
        seconds = float(text)
    except ValueError:
        raise CorpusError(f"--split {value!r}: use auto, none or a length in seconds such as 4") from None
    if not np.isfinite(seconds) or not 0.5 <= seconds <= 600:
        raise CorpusError(f"--split {value!r}: the length must be between 0.5 and 600 seconds")
    return SplitOptions(mode="fixed", seconds=seconds)


def _energy_db(audio: np.ndarray, rate: int) -> np.ndarray:
    """Short-time energy in dB, one value per :data:`HOP_S` (window :data:`WINDOW_S`)."""
    x = np.asarray(audio, dtype=np.float64)
    hop = max(1, int(round(HOP_S * rate)))
    win = max(hop, int(round(WINDOW_S * rate)))
    n = max(0, 1 + (len(x) - win) // hop)
    if n == 0:
        return np.zeros(0)
    csum = np.concatenate([[0.0], np.cumsum((x - x.mean()) ** 2)])
    starts = np.arange(n) * hop
    power = (csum[starts + win] - csum[starts]) / win
    return 10.0 * np.log10(power + 1e-12)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` index runs where ``mask`` is true."""
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def voice_activity(audio: np.ndarray, rate: int) -> np.ndarray:
    """Boolean speech mask, one entry per 10 ms hop (see the module docstring for the rule)."""
    db = _energy_db(audio, rate)
    if db.size == 0:
        return np.zeros(0, bool)
    floor, loud = np.percentile(db, 10), np.percentile(db, 95)
    threshold = max(floor + 0.35 * (loud - floor), floor + 12.0)
    speech = db > threshold
    min_run, min_gap = int(round(0.06 / HOP_S)), int(round(0.08 / HOP_S))
    for a, b in _runs(~speech):
        if b - a < min_gap and a > 0 and b < speech.size:
            speech[a:b] = True
    for a, b in _runs(speech):
        if b - a < min_run:
            speech[a:b] = False
    return speech


def speech_seconds(audio: np.ndarray, rate: int) -> float:
    """Seconds of ``audio`` that :func:`voice_activity` marks as speech."""
    return float(voice_activity(audio, rate).sum() * HOP_S)


def _quietest(db: np.ndarray, lo: int, hi: int) -> int:
    lo, hi = max(0, lo), min(db.size, hi)
    if hi <= lo:
        return lo
    smooth = np.convolve(db, np.ones(5) / 5, mode="same")
    return lo + int(np.argmin(smooth[lo:hi]))


def _fixed_cuts(db: np.ndarray, duration_s: float, seconds: float) -> list[float]:
    cuts, t = [], seconds
    while t < duration_s - 0.5 * seconds:
        slack = int(round(0.25 * seconds / HOP_S))
        centre = int(round(t / HOP_S))
        cuts.append(_quietest(db, centre - slack, centre + slack + 1) * HOP_S + WINDOW_S / 2)
        t = cuts[-1] + seconds
    return cuts


def plan_split(audio: np.ndarray, rate: int, *, duration_s: float,
               options: SplitOptions = SplitOptions()) -> list[Segment]:
    """Cut one clip into observation segments.

    Parameters
    ----------
    audio : (n,) mono float audio of the clip.
    rate : its sample rate.
    duration_s : the clip's (video) length; segments never run past it.
    options : :class:`SplitOptions`.

    Returns
    -------
    list of Segment
        In time order, non-overlapping; one segment spanning the clip when it is not split.
    """
    whole = [Segment(0.0, float(duration_s))]
    if options.mode == "none" or (options.mode == "auto" and duration_s <= options.auto_above_s):
        return whole
    db = _energy_db(audio, rate)
    if options.mode == "fixed":
        bounds = [0.0, *_fixed_cuts(db, duration_s, float(options.seconds)), float(duration_s)]
        return [Segment(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    speech = voice_activity(audio, rate)
    runs = [(a * HOP_S, b * HOP_S + WINDOW_S) for a, b in _runs(speech)]
    if not runs:
        return whole
    # utterances: speech runs joined across pauses shorter than min_pause_s
    utts = [list(runs[0])]
    for a, b in runs[1:]:
        if a - utts[-1][1] < options.min_pause_s:
            utts[-1][1] = b
        else:
            utts.append([a, b])
    # merge short utterances into the nearer neighbour (by pause length)
    changed = True
    while changed and len(utts) > 1:
        changed = False
        for i, (a, b) in enumerate(utts):
            if b - a >= options.min_s:
                continue
            gap_prev = a - utts[i - 1][1] if i > 0 else np.inf
            gap_next = utts[i + 1][0] - b if i + 1 < len(utts) else np.inf
            j = i - 1 if gap_prev <= gap_next else i + 1
            lo, hi = sorted((i, j))
            utts[lo:hi + 1] = [[utts[lo][0], utts[hi][1]]]
            changed = True
            break
    # cut over-long utterances at their quietest moments
    pieces: list[list[float]] = []
    for a, b in utts:
        while b - a > options.max_s:
            lo = int(round((a + options.min_s) / HOP_S))
            hi = int(round(min(a + options.max_s, b - options.min_s) / HOP_S))
            cut = _quietest(db, lo, hi + 1) * HOP_S + WINDOW_S / 2 if hi > lo else a + options.max_s
            pieces.append([a, cut])
            a = cut
        pieces.append([a, b])
    # context either side, never past the middle of the neighbouring pause
    segments = []
    for i, (a, b) in enumerate(pieces):
        left = 0.0 if i == 0 else (pieces[i - 1][1] + a) / 2
        right = float(duration_s) if i + 1 == len(pieces) else (b + pieces[i + 1][0]) / 2
        segments.append(Segment(max(left, a - options.context_s), min(right, b + options.context_s)))
    return [s for s in segments if s.duration_s > 0]


def words_in(words: list[AlignedWord] | None, start_s: float, stop_s: float) -> list[AlignedWord] | None:
    """The words whose middle lies in ``[start_s, stop_s)``, re-timed from ``start_s`` and clipped to the segment."""
    if words is None:
        return None
    out = []
    for w in words:
        mid = (w.start_s + w.end_s) / 2
        if start_s <= mid < stop_s:
            out.append(AlignedWord(w.word, max(0.0, w.start_s - start_s), min(stop_s, w.end_s) - start_s))
    return out
