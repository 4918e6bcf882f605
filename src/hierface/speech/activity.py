"""Where a recording is silent: from a word alignment, or from its own energy.

The trajectory regressor learns how the speaker's mouth rests in silence
(:mod:`hierface.synthesis.regress`, "rest gate"). Its training labels come from the
word alignment where the corpus has one (``sil`` words, the same frames that
``hierface evaluate`` scores as silence) and otherwise from the recording's energy:

* frame level: ``10 log10`` of the mean square of each 20 ms frame (the MFCC framing,
  50 Hz, frame ``j`` starts at sample ``round(j * rate / 50)``);
* threshold: halfway (in dB) between the recording's quiet and loud levels, its 10th and
  90th percentiles, so it follows the recording's gain and noise floor rather than a fixed
  dBFS value;
* only runs of at least ``min_frames`` quiet frames count (100 ms by default), so the
  closures of stop consonants inside words are not taken for silence.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

#: Alignment words that mark silence (the ones ``hierface evaluate`` scores as silence).
SILENCE_WORDS: tuple[str, ...] = ("sil",)


def silent_frames(words, n_frames: int, *, fps: float, silence_words: Sequence[str] = SILENCE_WORDS) -> np.ndarray:
    """``(n_frames,)`` bool: frames (at ``fps``) whose centre lies in a silence of the alignment ``words``.

    ``words``: items with ``word``, ``start_s`` and ``end_s`` (:class:`hierface.corpus.store.AlignedWord`)."""
    centres = (np.arange(int(n_frames)) + 0.5) / float(fps)
    out = np.zeros(int(n_frames), bool)
    for w in words:
        if w.word.lower() in silence_words:
            out |= (centres >= w.start_s) & (centres < w.end_s)
    return out


def frame_levels_db(signal: np.ndarray, *, sample_rate: int, n_frames: int, rate: float = 50.0,
                    win_length_s: float = 0.02) -> np.ndarray:
    """``(n_frames,)`` level in dB (re full scale 1.0) of each frame of ``signal`` at ``rate`` Hz."""
    x = np.asarray(signal, np.float64).ravel()
    win = max(1, int(round(win_length_s * sample_rate)))
    starts = np.round(np.arange(int(n_frames)) * sample_rate / rate).astype(np.int64)
    c = np.concatenate([[0.0], np.cumsum(x * x)])
    lo = np.clip(starts, 0, len(x))
    hi = np.clip(starts + win, 0, len(x))
    power = (c[hi] - c[lo]) / win  # frames past the end are zero-padded, as the MFCC pads them
    return 10.0 * np.log10(power + 1e-12)


def quiet_runs(quiet: np.ndarray, *, min_frames: int) -> np.ndarray:
    """``quiet`` with the runs of True shorter than ``min_frames`` set to False."""
    q = np.asarray(quiet, bool)
    out = np.zeros_like(q)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], q.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a >= min_frames:
            out[a:b] = True
    return out


def energy_silence(signal: np.ndarray, *, sample_rate: int, n_frames: int, rate: float = 50.0,
                   min_frames: int = 5) -> np.ndarray:
    """``(n_frames,)`` bool: frames of ``signal`` (at ``rate`` Hz) in a silence, judged by its own energy.

    See the module notes. A recording whose levels hardly vary (under 10 dB between its quiet and
    loud frames: all speech, or all silence) is taken to have no silence."""
    level = frame_levels_db(signal, sample_rate=sample_rate, n_frames=n_frames, rate=rate)
    if not len(level):
        return np.zeros(0, bool)
    quiet_db, loud_db = np.percentile(level, [10.0, 90.0])
    if loud_db - quiet_db < 10.0:
        return np.zeros(len(level), bool)
    return quiet_runs(level < 0.5 * (quiet_db + loud_db), min_frames=min_frames)
