"""The alignment convention: speech frames 2i and 2i+1 lie inside 25 fps video frame i.

A short burst placed at a known time inside video frame ``i`` must give its
energy peak at exactly speech frame ``2 i`` (burst in the first 20 ms of the
video frame) or ``2 i + 1`` (second 20 ms), both for 16 kHz input and for
44.1 kHz input that goes through loading and resampling; and an ``N``-frame
GRID clip gives exactly ``2 N`` speech frames.
"""

from __future__ import annotations

import os
from pathlib import Path

import av
import numpy as np
import pytest
import soundfile as sf
from numpy.testing import assert_array_equal

from hierface.speech.audio import load_speech
from hierface.speech.mfcc import frame_signal, mfcc, n_frames_for_video
from hierface.models.interpolate import frame_centres, upsample_tracks

FPS = 25
RATE = 50
from tests.conftest import SHARED_DATA as DATA  # noqa: E402  (the one place that knows where the data is)
GRID = DATA / "grid_s1" / "train"


def _grid(n: int) -> list[Path]:
    files = sorted(GRID.glob("*.mpg"))[:n]
    if not files:
        if os.environ.get("CI"):
            pytest.fail(f"GRID data missing under {GRID}")
        pytest.skip(f"GRID data missing under {GRID}")
    return files


def _clip_with_bursts(sr: int, n_video: int, bursts: list[float], *, seed: int) -> np.ndarray:
    """Quiet noise (-50 dBFS) with 6 ms loud noise bursts starting at the given times (s)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(scale=10 ** (-50 / 20), size=round(n_video / FPS * sr))
    for t0 in bursts:
        a = round(t0 * sr)
        x[a : a + round(0.006 * sr)] += rng.normal(scale=0.3, size=round(0.006 * sr))
    return x


@pytest.mark.parametrize("video_frame", [0, 1, 17, 38, 74])
@pytest.mark.parametrize("half", [0, 1])
@pytest.mark.parametrize("offset", [0.002, 0.013])
def test_burst_peaks_in_the_right_speech_frame_16k(video_frame, half, offset):
    # bursts early (2-8 ms) and late (13-19 ms) in the 20 ms speech frame: a convention
    # shifted by half a frame either way puts one of them in a neighbouring frame
    sr = 16000
    t0 = video_frame / FPS + half * 0.020 + offset
    x = _clip_with_bursts(sr, 75, [t0], seed=video_frame)
    feats = mfcc(x, sample_rate=sr, n_frames=n_frames_for_video(75))
    assert feats.shape[0] == 150
    assert int(np.argmax(feats[:, 0])) == 2 * video_frame + half


@pytest.mark.parametrize("sr_in", [44100, 22050, 48000])
def test_burst_survives_loading_and_resampling(tmp_path, sr_in):
    # video frame -> which half; one burst per (stereo, 16-bit) file so each peak is unambiguous
    for i, half in {3: 0, 20: 1, 51: 0}.items():
        x = _clip_with_bursts(sr_in, 75, [i / FPS + half * 0.020 + 0.013], seed=i)
        path = tmp_path / f"burst_{i}.wav"
        sf.write(path, np.stack([x, 0.5 * x], axis=1), sr_in, subtype="PCM_16")
        y, sr = load_speech(path)
        assert sr == 16000
        feats = mfcc(y, sample_rate=sr, n_frames=150)
        assert int(np.argmax(feats[:, 0])) == 2 * i + half


def test_speech_frames_sit_inside_their_video_frame():
    # speech frame j covers [j/50, (j+1)/50); video frame i covers [i/25, (i+1)/25)
    sr = 16000
    x = np.arange(sr * 3, dtype=np.float64)  # sample index as value
    frames = frame_signal(x, sample_rate=sr, n_frames=150)
    first_t = frames[:, 0] / sr
    last_t = frames[:, -1] / sr
    j = np.arange(150)
    assert_array_equal(np.floor(first_t * FPS + 1e-9).astype(int), j // 2)
    assert_array_equal(np.floor(last_t * FPS + 1e-9).astype(int), j // 2)
    # interpolation uses the same clock: speech centres fall inside their video frame
    assert_array_equal(np.floor(frame_centres(150, rate=RATE) * FPS).astype(int), j // 2)


def test_upsampled_appearance_lines_up_with_speech_frames():
    # a step in appearance between video frames 9 and 10 (at 400 ms) is ramped symmetrically
    # about the start of speech frame 20 (also 400 ms): 0, 0.25 | 0.75, 1 at speech frames 18..21
    c = np.zeros((75, 1))
    c[10:] = 1.0
    up = upsample_tracks(c)
    assert up.shape == (150, 1)
    assert_array_equal(up[16:24, 0], [0, 0, 0, 0.25, 0.75, 1, 1, 1])


@pytest.mark.realdata
def test_grid_clip_gives_exactly_two_speech_frames_per_video_frame():
    for path in _grid(3):
        with av.open(str(path)) as c:
            n_video = sum(1 for _ in c.decode(video=0))
        y, sr = load_speech(path)
        # the GRID MP2 track is ~22 ms shorter than the 75 video frames: the tail is padded
        assert abs(y.size / sr - n_video / FPS) < 0.05
        feats = mfcc(y, sample_rate=sr, n_frames=n_frames_for_video(n_video, fps=FPS, rate=RATE))
        assert feats.shape == (2 * n_video, 13)
        assert np.all(np.isfinite(feats))
