"""Loading speech: formats, channels, rates, and clear errors."""

from __future__ import annotations

import os
from pathlib import Path

import av
import numpy as np
import pytest
import soundfile as sf
from numpy.testing import assert_allclose

from hierface.errors import AudioError, HierfaceError
from hierface.speech.audio import (
    _frame_to_float,
    check_speech,
    fit_length,
    load_speech,
    resample,
    rms_dbfs,
    to_mono,
)

from tests.conftest import SHARED_DATA as DATA  # noqa: E402  (the one place that knows where the data is)


def _need(path: Path) -> Path:
    if not path.exists():
        if os.environ.get("CI"):
            pytest.fail(f"test data missing: {path}")
        pytest.skip(f"test data missing: {path}")
    return path


def _tone(freq: float, sr: int, seconds: float, amp: float = 0.5) -> np.ndarray:
    t = np.arange(round(seconds * sr)) / sr
    return amp * np.sin(2 * np.pi * freq * t)


def test_stereo_44k1_wav_becomes_mono_16k(tmp_path):
    sr = 44100
    left, right = _tone(440, sr, 1.0, 0.6), _tone(440, sr, 1.0, 0.2)
    path = tmp_path / "tone.wav"
    sf.write(path, np.stack([left, right], axis=1), sr, subtype="PCM_16")
    y, rate = load_speech(path)
    assert rate == 16000 and y.dtype == np.float32 and y.ndim == 1
    assert y.size == int(np.ceil(44100 * 160 / 441))  # 16000
    expected = _tone(440, 16000, 1.0, 0.4)  # mean of the channels, same phase at t = 0
    assert_allclose(y[200:-200], expected[200:-200], atol=2e-3)  # away from the filter's edge effects


def test_resample_keeps_frequency_amplitude_and_time_zero():
    x = _tone(1000, 48000, 0.5)
    y = resample(x, orig_rate=48000, target_rate=16000)
    assert y.size == 8000
    assert_allclose(y[100:-100], _tone(1000, 16000, 0.5)[100:-100], atol=1e-3)
    assert_allclose(resample(x.astype(np.float32), orig_rate=16000, target_rate=16000), x, atol=1e-7)


def test_to_mono_and_fit_length():
    a = np.array([[1.0, 3.0], [2.0, 4.0]])
    assert_allclose(to_mono(a), [2.0, 3.0])
    assert_allclose(to_mono(a.T, channel_axis=0), [2.0, 3.0])
    x = np.arange(5.0)
    assert_allclose(fit_length(x, 3), [0, 1, 2])
    assert_allclose(fit_length(x, 8), [0, 1, 2, 3, 4, 3, 2, 1])  # mirrored tail


def test_packed_and_planar_av_frames_decode_alike():
    pcm = (np.arange(-8, 8, dtype=np.int16) * 1000).reshape(8, 2)  # (samples, channels)
    packed = av.AudioFrame.from_ndarray(pcm.reshape(1, -1), format="s16", layout="stereo")
    planar = av.AudioFrame.from_ndarray(np.ascontiguousarray(pcm.T), format="s16p", layout="stereo")
    assert_allclose(_frame_to_float(packed), pcm.T / 32768.0)
    assert_allclose(_frame_to_float(planar), pcm.T / 32768.0)


@pytest.mark.realdata
def test_grid_video_audio_track_through_av():
    path = _need(DATA / "grid_s1" / "train" / "bbaf2n.mpg")
    y, rate = load_speech(path)
    assert rate == 16000
    # 131328 samples at 44.1 kHz (114 MP2 frames of 1152) -> 160/441 of that
    assert y.size == int(np.ceil(131328 * 160 / 441))
    assert -30 < rms_dbfs(y) < -10


@pytest.mark.realdata
def test_librivox_wav_is_unchanged_at_16k():
    path = _need(DATA / "speech" / "librivox" / "sense_and_sensibility_01_austen_64kb-0880.wav")
    y, rate = load_speech(path)
    ref, sr = sf.read(path, dtype="float32")
    assert sr == 16000 and rate == 16000
    assert_allclose(y, ref)


def test_errors_are_audio_errors_with_advice(tmp_path):
    with pytest.raises(AudioError, match="no such file"):
        load_speech(tmp_path / "missing.wav")
    junk = tmp_path / "junk.wav"
    junk.write_bytes(os.urandom(2000))
    with pytest.raises(AudioError, match="cannot be read"):
        load_speech(junk)
    empty = tmp_path / "empty.wav"
    sf.write(empty, np.zeros(0), 16000)
    with pytest.raises(AudioError, match="empty"):
        load_speech(empty)
    silent = tmp_path / "silent.wav"
    sf.write(silent, np.random.default_rng(0).normal(scale=10 ** (-70 / 20), size=16000), 16000)
    with pytest.raises(AudioError, match="silent"):
        load_speech(silent)
    short = tmp_path / "short.wav"
    sf.write(short, _tone(300, 16000, 0.05), 16000)  # 50 ms < 3 x 20 ms
    with pytest.raises(AudioError, match="at least 60 ms"):
        load_speech(short)
    assert issubclass(AudioError, HierfaceError)


def test_check_speech_limits():
    ok = _tone(300, 16000, 0.06, amp=0.01)  # exactly 3 frames, -43 dBFS
    assert check_speech(ok, sample_rate=16000).dtype == np.float32
    with pytest.raises(AudioError, match="NaN"):
        check_speech(np.full(2000, np.nan), sample_rate=16000)
    with pytest.raises(AudioError, match="silent"):
        check_speech(np.zeros(16000), sample_rate=16000)
    with pytest.raises(AudioError, match="mono"):
        check_speech(np.zeros((10, 2)), sample_rate=16000)
    assert rms_dbfs(np.ones(10)) == 0.0
    assert_allclose(rms_dbfs(np.full(10, 0.001)), -60.0)
