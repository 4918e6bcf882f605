"""MFCC: agreement with python_speech_features, filterbank and DCT maths, CMN."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from numpy.testing import assert_allclose, assert_array_equal

from hierface.errors import AudioError
from hierface.speech.mfcc import (
    _dct_matrix,
    cepstral_mean_normalize,
    frame_signal,
    frame_starts,
    mel_filterbank,
    mfcc,
    n_frames_for_video,
)

from tests.conftest import SHARED_DATA as DATA  # noqa: E402  (the one place that knows where the data is)
LIBRIVOX = DATA / "speech" / "librivox"


def _librivox() -> list[Path]:
    files = sorted(LIBRIVOX.glob("*.wav"))
    if not files:
        if os.environ.get("CI"):
            pytest.fail(f"real speech data missing under {LIBRIVOX}")
        pytest.skip(f"real speech data missing under {LIBRIVOX}")
    return files


def _psf_like(x: np.ndarray, sr: int, **psf_kwargs) -> tuple[np.ndarray, np.ndarray]:
    """(python_speech_features.mfcc, hierface mfcc) with the same settings."""
    psf = pytest.importorskip("python_speech_features")
    a = dict(winlen=0.025, winstep=0.01, numcep=13, nfilt=26, nfft=512, lowfreq=0, highfreq=None,
             preemph=0.97, ceplifter=22, appendEnergy=True)
    a.update(psf_kwargs)
    ref = psf.mfcc(x, samplerate=sr, winfunc=np.hamming, **a)
    mine = mfcc(
        x, sample_rate=sr, rate=1.0 / a["winstep"], win_length_s=a["winlen"], n_mfcc=a["numcep"],
        n_mels=a["nfilt"], n_fft=a["nfft"], fmin_hz=a["lowfreq"], fmax_hz=a["highfreq"],
        preemphasis=a["preemph"], lifter=a["ceplifter"], c0="log_energy" if a["appendEnergy"] else "dct",
        floor="eps", filter_edges="fft_bin", framing="psf",
    )
    return ref, mine


@pytest.mark.realdata
@pytest.mark.parametrize(
    "settings",
    [
        {},  # python_speech_features' defaults (25 ms / 10 ms)
        {"winlen": 0.02, "winstep": 0.02, "ceplifter": 0},  # the thesis framing
        {"winlen": 0.0251, "winstep": 0.0125, "nfft": 1024, "nfilt": 40, "numcep": 20,
         "lowfreq": 100, "highfreq": 7000, "preemph": 0.95},
        {"appendEnergy": False, "preemph": 0, "ceplifter": 0},
    ],
)
def test_matches_python_speech_features_on_real_speech(settings):
    for path in _librivox()[:2]:
        x, sr = sf.read(path)
        ref, mine = _psf_like(x, sr, **settings)
        assert mine.shape == ref.shape
        assert_allclose(mine, ref, rtol=0, atol=1e-6)


def test_fft_bin_filterbank_equals_python_speech_features():
    psf = pytest.importorskip("python_speech_features")
    for nfilt, nfft, sr, lo, hi in [(26, 512, 16000, 0, None), (40, 1024, 44100, 133, 6855), (20, 256, 8000, 0, 4000)]:
        ref = psf.get_filterbanks(nfilt, nfft, sr, lo, hi)
        mine = mel_filterbank(n_mels=nfilt, n_fft=nfft, sample_rate=sr, fmin_hz=lo, fmax_hz=hi, filter_edges="fft_bin")
        assert_allclose(mine, ref, atol=1e-12)


def test_exact_filterbank_triangles():
    fb = mel_filterbank(n_mels=26, n_fft=512, sample_rate=16000)
    assert fb.shape == (26, 257)
    assert np.all(fb >= 0) and np.all(fb <= 1)
    # every filter is non-empty and peaks in ascending order
    assert np.all(fb.max(axis=1) > 0.5)
    assert np.all(np.diff(fb.argmax(axis=1)) >= 0)
    # adjacent triangles cross-fade: inside the covered band they sum to 1
    freqs = np.arange(257) * 16000 / 512
    from hierface.speech.mfcc import hz_to_mel, mel_to_hz
    edges = mel_to_hz(np.linspace(0, hz_to_mel(8000), 28))
    inside = (freqs >= edges[1]) & (freqs <= edges[-2])
    assert_allclose(fb[:, inside].sum(axis=0), 1.0, atol=1e-12)
    # hz <-> mel round trip
    assert_allclose(mel_to_hz(hz_to_mel(np.array([0.0, 440.0, 8000.0]))), [0.0, 440.0, 8000.0], atol=1e-9)


def test_dct_is_orthonormal_dct_ii():
    scipy_fft = pytest.importorskip("scipy.fft")
    d = _dct_matrix(26, 26)
    assert_allclose(d.T @ d, np.eye(26), atol=1e-12)
    x = np.random.default_rng(0).normal(size=(5, 26))
    assert_allclose(x @ d, scipy_fft.dct(x, type=2, norm="ortho", axis=1), atol=1e-12)


def test_default_framing_is_50hz_non_overlapping_20ms():
    sr = 16000
    x = np.random.default_rng(1).normal(size=sr * 3)  # 3.0 s
    frames = frame_signal(x, sample_rate=sr)
    assert frames.shape == (150, 320)
    assert_array_equal(frames[7], x[7 * 320 : 8 * 320])
    feats = mfcc(x, sample_rate=sr)
    assert feats.shape == (150, 13) and feats.dtype == np.float64


def test_frame_starts_do_not_drift_with_fractional_hop():
    starts = frame_starts(1001, sample_rate=11025, rate=50)  # hop 220.5 samples
    assert starts[1000] == 220500
    assert_array_equal(np.unique(np.diff(starts)), [220, 221])


def test_n_frames_pads_and_trims_the_tail():
    sr = 16000
    x = np.random.default_rng(2).normal(size=int(2.978 * sr)) * 0.1  # GRID-like: 22 ms short of 3 s
    full = mfcc(x, sample_rate=sr, n_frames=150)
    assert full.shape == (150, 13)
    short = mfcc(x, sample_rate=sr, n_frames=100)
    assert_allclose(short, full[:100], atol=1e-12)  # trimming never changes earlier frames
    # the padded frames are mirrored signal, not digital silence (no -23 log-floor outliers)
    assert np.all(np.abs(full[-1, 0] - full[:-1, 0].mean()) < 5 * full[:-1, 0].std())


def test_n_frames_for_video():
    assert n_frames_for_video(75) == 150
    assert n_frames_for_video(74, fps=25, rate=50) == 148
    with pytest.raises(ValueError):
        n_frames_for_video(4, fps=30, rate=50)  # 6.67 speech frames


def test_gain_changes_only_log_energy_and_cmn_removes_it():
    rng = np.random.default_rng(3)
    x = rng.normal(size=16000) * 0.05
    a = mfcc(x, sample_rate=16000)
    b = mfcc(4.0 * x, sample_rate=16000)
    assert_allclose(b[:, 0] - a[:, 0], np.log(16.0), atol=1e-9)
    assert_allclose(b[:, 1:], a[:, 1:], atol=1e-9)
    assert_allclose(cepstral_mean_normalize(b), cepstral_mean_normalize(a), atol=1e-9)


def test_c0_dct_option_is_scaled_mean_log_mel():
    x = np.random.default_rng(4).normal(size=8000) * 0.1
    c = mfcc(x, sample_rate=16000, c0="dct", n_mfcc=26, preemphasis=0)
    # orthonormal DCT of all 26 log energies: the inverse gives back log-mel; c0 = sum / sqrt(26)
    logmel = c @ _dct_matrix(26, 26).T
    assert_allclose(c[:, 0], logmel.sum(axis=1) / np.sqrt(26), atol=1e-9)


def test_cmn_zero_mean_and_idempotent():
    f = np.random.default_rng(5).normal(loc=3.0, size=(40, 13))
    g = cepstral_mean_normalize(f)
    assert_allclose(g.mean(axis=0), 0.0, atol=1e-12)
    assert_allclose(cepstral_mean_normalize(g), g, atol=1e-12)
    assert_allclose(g - f, np.broadcast_to(-f.mean(axis=0), f.shape), atol=1e-12)


def test_bad_input():
    with pytest.raises(AudioError):
        mfcc(np.zeros(0), sample_rate=16000)
    with pytest.raises(AudioError):
        mfcc(np.zeros((100, 2)), sample_rate=16000)
    with pytest.raises(ValueError):
        mfcc(np.ones(1000), sample_rate=16000, n_mfcc=30, n_mels=26)
    with pytest.raises(ValueError):
        mfcc(np.ones(1000), sample_rate=16000, c0="energy")
