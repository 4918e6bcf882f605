"""Incremental speech features equal the batch ones; the causal CMN follows its recurrence."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf
from numpy.testing import assert_allclose

from hierface.errors import HierfaceError
from hierface.live.features import CausalCMN, StreamingMFCC, StreamingSpeech, causal_speech_params, \
    training_mfcc_mean
from hierface.speech.mfcc import mfcc
from hierface.speech.model import SpeechModel


def _stream(obj, x, rng, *, max_chunk=700):
    rows, i = [], 0
    while i < len(x):
        k = int(rng.integers(1, max_chunk))
        rows.append(obj.push(x[i:i + k]))
        i += k
    rows.append(obj.flush())
    return np.concatenate(rows, axis=-2)  # (k, d) rows, or (warps, k, d) from a warped stream


@pytest.mark.parametrize("n", [320, 333, 5000, 16000, 16017, 16170, 16300])
def test_streaming_mfcc_equals_batch_for_any_chunking(n):
    rng = np.random.default_rng(n)
    x = 0.1 * rng.standard_normal(n)
    want = mfcc(x, sample_rate=16000)
    got = _stream(StreamingMFCC(SpeechModel()), x, rng)
    assert got.shape == want.shape
    assert_allclose(got, want, rtol=0, atol=1e-10)


def test_streaming_mfcc_on_real_speech(shared_data):
    wav = sorted((shared_data / "speech" / "librivox").glob("*.wav"))[0]
    x, sr = sf.read(wav, dtype="float32")
    assert sr == 16000
    want = mfcc(x, sample_rate=sr)
    got = _stream(StreamingMFCC(SpeechModel()), x, np.random.default_rng(0), max_chunk=2000)
    assert got.shape == want.shape and len(got) > 200
    assert_allclose(got, want, rtol=0, atol=1e-9)


def test_streaming_mfcc_refuses_a_fractional_hop():
    with pytest.raises(HierfaceError, match="whole samples"):
        StreamingMFCC(SpeechModel(sample_rate=11025))


def test_causal_cmn_recurrence_by_hand():
    prior = np.array([1.0, -2.0])
    X = np.array([[3.0, 0.0], [5.0, 2.0], [1.0, 1.0]])
    cmn = CausalCMN(prior, prior_frames=2, horizon_frames=3)
    out = np.concatenate([cmn(X[:1]), cmn(X[1:])])
    mu1 = prior + (X[0] - prior) / 3  # n = min(2 + 1, 3)
    mu2 = mu1 + (X[1] - mu1) / 3  # n = min(2 + 2, 3): the horizon caps it
    mu3 = mu2 + (X[2] - mu2) / 3
    assert_allclose(out, X - np.array([mu1, mu2, mu3]))
    # without a prior it starts at the first frame: a cumulative mean
    c2 = CausalCMN(None, horizon_frames=100)
    assert_allclose(c2(X), X - np.cumsum(X, axis=0) / np.arange(1, 4)[:, None])


@pytest.mark.parametrize("variance", [False, True])
@pytest.mark.parametrize("prior", [True, False])
def test_causal_normalisers_of_several_warps_at_once_equal_one_per_warp(variance, prior):
    """``(W, k, d)`` rows (one stream under W warps, what a VTLN stream normalises) give exactly what W
    separate normalisers give, each fed its own warp's rows, in any chunking."""
    from hierface.live.features import CausalCMVN

    rng = np.random.default_rng(3)
    X = rng.standard_normal((3, 40, 4)) + np.array([[[1.0]], [[-2.0]], [[0.5]]])
    mean, var = (rng.standard_normal(4), 1.0 + rng.random(4)) if prior else (None, None)

    def make():
        return CausalCMVN(mean, var, prior_frames=5, horizon_frames=12) if variance else \
            CausalCMN(mean, prior_frames=5, horizon_frames=12)

    together = make()
    got = np.concatenate([together(X[:, :1]), together(X[:, 1:17]), together(X[:, 17:])], axis=1)
    want = np.stack([make()(x) for x in X])
    assert_allclose(got, want, rtol=0, atol=0)
    assert together.mean.shape == (3, 4)


def test_causal_cmn_removes_a_constant_channel_offset_over_time():
    rng = np.random.default_rng(1)
    X = rng.standard_normal((6000, 4))
    offset = np.array([5.0, -3.0, 2.0, 0.5])
    a = CausalCMN(np.zeros(4))(X)
    b = CausalCMN(np.zeros(4))(X + offset)
    assert np.abs(b[:10] - a[:10]).max() > 1.0  # at first the offset shows
    # the prior's weight (50 frames) fades as 50 / (50 + t), then geometrically over the 1500-frame horizon
    assert np.abs(b[-500:] - a[-500:]).max() < 0.01 * np.abs(offset).max()


def test_streaming_speech_equals_the_offline_causal_track():
    rng = np.random.default_rng(3)
    sigs = [0.1 * rng.standard_normal(16000) * np.sin(np.linspace(0, 20, 16000)) for _ in range(3)]
    sm = SpeechModel().fit(sigs, sample_rate=16000)
    prior = training_mfcc_mean(sm, sigs, sample_rate=16000)
    x = 0.1 * rng.standard_normal(12345)
    want = causal_speech_params(sm, x, prior)
    got = _stream(StreamingSpeech(sm, prior), x, rng)
    assert_allclose(got, want, rtol=0, atol=1e-12)
    assert want.shape == (round(12345 / 320), sm.n_components_)
    # the prior is the raw (un-normalised) mean MFCC vector of the recordings
    raw = np.concatenate([mfcc(s, sample_rate=16000) for s in sigs])
    assert_allclose(prior, raw.mean(axis=0), rtol=1e-6)  # features() reads the audio as float32


def test_streaming_cepstra_for_the_regressor():
    """``n_mfcc=26``: the front end's 26 normalised cepstra, no PCA; any chunking gives the offline track,
    the first 13 columns are the speech model's own normalised features (and a 26-long prior is cut
    to 13 for the speech parameters, which stay as they were)."""
    from hierface.synthesis.pipeline import feature_model

    rng = np.random.default_rng(5)
    sigs = [0.1 * rng.standard_normal(16000) * np.sin(np.linspace(0, 20, 16000)) for _ in range(3)]
    sm = SpeechModel().fit(sigs, sample_rate=16000)
    wide = feature_model(sm, 26)
    prior26 = training_mfcc_mean(wide, sigs, sample_rate=16000)
    prior13 = training_mfcc_mean(sm, sigs, sample_rate=16000)
    assert_allclose(prior26[:13], prior13, rtol=1e-12)
    x = 0.1 * rng.standard_normal(12345)
    want = causal_speech_params(sm, x, prior26, n_mfcc=26)
    assert want.shape == (round(12345 / 320), 26)
    assert_allclose(_stream(StreamingSpeech(sm, prior26, n_mfcc=26), x, rng), want, rtol=0, atol=1e-12)
    thirteen = causal_speech_params(sm, x, prior13, n_mfcc=13)
    assert_allclose(want[:, :13], thirteen, rtol=0, atol=1e-9)
    assert_allclose(causal_speech_params(sm, x, prior26), sm.pca_.project(thirteen), rtol=0, atol=1e-9)
    # the stream's cepstra are not the speech parameters
    assert not np.allclose(want[:, :sm.n_components_], causal_speech_params(sm, x, prior26))
