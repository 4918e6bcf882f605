"""Silence labels from an alignment and from a recording's own energy."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from hierface.speech.activity import energy_silence, frame_levels_db, quiet_runs, silent_frames

RATE = 16000


def _bursts(gain: float, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """1 s of tone bursts and pauses (50 Hz truth mask of the pauses) at any gain over a noise floor."""
    rng = np.random.default_rng(seed)
    t = np.arange(RATE) / RATE
    on = ((t > 0.2) & (t < 0.45)) | ((t > 0.6) & (t < 0.9))
    x = gain * np.sin(2 * np.pi * 220 * t) * on + noise * rng.normal(size=len(t))
    frames = (np.arange(50) + 0.5) / 50
    pause = ~(((frames > 0.2) & (frames < 0.45)) | ((frames > 0.6) & (frames < 0.9)))
    return x.astype(np.float32), pause


def test_frame_levels_follow_the_mfcc_framing():
    x = np.r_[np.zeros(320), np.full(320, 0.5)]
    lv = frame_levels_db(x, sample_rate=RATE, n_frames=3)
    assert lv[0] < -100 and abs(lv[1] - 20 * np.log10(0.5)) < 1e-6 and lv[2] < -100  # 3rd frame is padding


def test_energy_silence_finds_the_pauses_at_any_gain_and_noise_floor():
    for gain, noise in [(0.5, 1e-3), (0.02, 1e-3), (0.5, 0.05)]:
        x, pause = _bursts(gain, noise)
        found = energy_silence(x, sample_rate=RATE, n_frames=50)
        edges = np.convolve(pause.astype(int), [1, -1], "same") != 0
        agree = (found == pause)[~edges].mean()
        assert agree > 0.95, (gain, noise, agree)


def test_energy_silence_ignores_short_gaps_and_flat_recordings():
    q = np.zeros(20, bool)
    q[2:4] = True  # a stop closure: 40 ms
    q[8:15] = True
    np.testing.assert_array_equal(np.flatnonzero(quiet_runs(q, min_frames=5)), np.arange(8, 15))
    rng = np.random.default_rng(1)
    assert not energy_silence(0.1 * rng.normal(size=RATE), sample_rate=RATE, n_frames=50).any()


def test_silent_frames_from_words():
    words = [SimpleNamespace(word="sil", start_s=0.0, end_s=0.2), SimpleNamespace(word="bin", start_s=0.2, end_s=0.5),
             SimpleNamespace(word="SIL", start_s=0.5, end_s=0.6)]
    mask = silent_frames(words, 15, fps=25.0)
    np.testing.assert_array_equal(np.flatnonzero(mask), [0, 1, 2, 3, 4, 12, 13, 14])
