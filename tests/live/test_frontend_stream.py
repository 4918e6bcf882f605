"""Streaming forms of the cmvn and vtln speech front ends: recurrences by hand, stream equals offline."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hierface.live.features import (
    CausalCMVN,
    CausalWarp,
    StreamingMFCC,
    StreamingSpeech,
    causal_speech_params,
    training_mfcc_stats,
)
from hierface.speech.mfcc import mfcc, mfcc_warped
from hierface.speech.model import SpeechModel
from tests.live.test_features import _stream
from tests.speech.test_frontend import vowel_speech

SR = 16000


def test_causal_cmvn_recurrence_by_hand():
    mean, var = np.array([1.0, 0.0]), np.array([4.0, 1.0])
    X = np.array([[3.0, 1.0], [5.0, -1.0], [1.0, 2.0]])
    c = CausalCMVN(mean, var, prior_frames=2, horizon_frames=3)
    got = np.concatenate([c(X[:2]), c(X[2:])])
    mu, v, want = mean.copy(), var.copy(), []
    for x in X:
        prev = mu.copy()
        mu = mu + (x - prev) / 3  # n = min(2 + t + 1, 3) = 3 throughout
        v = v + ((x - prev) * (x - mu) - v) / 3
        want.append((x - mu) / np.sqrt(v))
    assert_allclose(got, want)


def test_causal_cmvn_removes_gain_and_offset_over_time():
    rng = np.random.default_rng(2)
    X = rng.standard_normal((6000, 3))
    a = CausalCMVN(np.zeros(3), np.ones(3))(X)
    b = CausalCMVN(np.zeros(3), np.ones(3))(4.0 * X + 2.0)
    assert np.abs(b[:5] - a[:5]).max() > 1.0
    assert np.abs(b[-500:] - a[-500:]).max() < 0.02


def test_streaming_warped_mfcc_equals_batch():
    rng = np.random.default_rng(5)
    x = vowel_speech(1.1, seed=3, seconds=1.3)
    warps = (0.9, 1.0, 1.12)
    got = _stream(StreamingMFCC(SpeechModel(), warps=warps), x, rng)
    want = mfcc_warped(x, warps=warps, sample_rate=SR)
    assert got.shape == want.shape == (3, round(len(x) / 320), 13)
    assert_allclose(got, want, rtol=0, atol=1e-10)


def test_causal_warp_starts_at_one_then_follows_the_likelihood():
    class Sel:  # a selector whose log-likelihood is the first column
        warps = (0.9, 1.0, 1.1)

        @staticmethod
        def frame_log_likelihood(c):
            return c[:, 0]

    k = 80
    cands = np.zeros((3, k, 2))
    cands[0, :, 0], cands[2, :, 0] = -1.0, 1.0  # warp 1.1 always the most likely
    cands[:, :, 1] = np.arange(3)[:, None]
    w = CausalWarp(Sel(), min_frames=50)
    out = np.concatenate([w(cands[:, :30]), w(cands[:, 30:])])
    assert_allclose(out[:49, 1], 1.0)  # the 1.0 warp's rows until 50 frames are in
    assert_allclose(out[49:, 1], 2.0)
    assert w.warp == 1.1


@pytest.mark.parametrize("frontend", ["cmvn", "vtln", "vtln-cmvn"])
def test_streaming_speech_equals_the_offline_causal_track(frontend):
    rng = np.random.default_rng(7)
    sigs = [vowel_speech(1.0, seed=s) for s in range(4)]
    sm = SpeechModel(frontend=frontend).fit(sigs, sample_rate=SR)
    mean, var = training_mfcc_stats(sm, sigs, sample_rate=SR)
    raw = np.concatenate([mfcc(s.astype(np.float32), sample_rate=SR) for s in sigs])
    assert_allclose(mean, raw.mean(axis=0), rtol=1e-9)
    assert_allclose(var, raw.var(axis=0), rtol=1e-6)
    x = vowel_speech(1.15, seed=40, f0=200.0, seconds=4.0)
    want = causal_speech_params(sm, x, mean, prior_var=var)
    stream = StreamingSpeech(sm, mean, prior_var=var)
    got = _stream(stream, x, rng)
    assert_allclose(got, want, rtol=0, atol=1e-9)
    assert want.shape == (round(len(x) / 320), sm.n_components_)
    # after its first seconds the causal form is close to the whole-recording front end
    batch = sm.transform(x, sample_rate=SR)
    tail = slice(len(x) // 320 // 2, None)
    assert np.corrcoef(want[tail, 0], batch[tail, 0])[0, 1] > 0.9
    if frontend.startswith("vtln"):
        assert stream.warp.warp < 0.95  # the higher-formant voice is warped down, as offline
        assert sm.last_warp_ < 0.95


def test_streaming_floors_digital_silence_like_the_batch_form_once_speech_has_come():
    sigs = [vowel_speech(1.0, seed=s) for s in range(3)]
    sm = SpeechModel(frontend="cmvn").fit(sigs, sample_rate=SR)
    x = np.concatenate([vowel_speech(1.0, seed=9, seconds=1.0), np.zeros(16000), vowel_speech(1.0, seed=8)])
    s = StreamingSpeech(sm, None)
    first = s.push(x[:16000])
    top_speech = mfcc(x[:16000], sample_rate=SR)[:, 0].max()
    assert s.top == pytest.approx(top_speech)  # the running maximum so far
    during = s.push(x[16000:32000])  # digital silence: floored 50 dB below it, not at log(1e-10)
    s.flush()
    assert s.top == pytest.approx(mfcc(x, sample_rate=SR)[:, 0].max())
    floored = s._floor(np.array([[-30.0] + [0.0] * 12]))
    assert floored[0, 0] == pytest.approx(s.top - np.log(1e5))
    assert np.all(np.isfinite(during)) and np.abs(during).max() < 10 * max(np.abs(first).max(), 1.0)
