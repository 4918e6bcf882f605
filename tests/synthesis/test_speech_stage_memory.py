"""The speech stage holds one observation's audio at a time: audio read per observation, the speech model
fitted on per-observation features, and the same training set as from audio held in memory."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.speech.audio import SPEECH_RATE
from hierface.speech.model import SpeechModel
from hierface.synthesis.pipeline import Observation, build_training_set
from tests.speech.test_frontend import vowel_speech


def _observations(n=4, *, lazy=False, calls=None):
    """Hand-made observations of 1-1.9 s of vowels at 16 kHz, appearance slow sines."""
    out = []
    for i in range(n):
        audio = vowel_speech(0.8 + 0.1 * i, seed=i, seconds=1.0 + 0.3 * i).astype(np.float32)
        n_video = len(audio) * 25 // 16000
        t = np.arange(n_video)
        app = np.stack([np.sin(t / (3.0 + i)), np.cos(t / 5.0)], axis=1)

        def read(audio=audio, i=i):
            calls[i] = calls.get(i, 0) + 1
            return audio.copy()

        out.append(Observation(f"o{i}", app, read if lazy else audio, 16000, 25.0))
    return out


def test_fit_features_equals_fit_on_signals():
    """Fitting the speech model on precomputed per-recording features is the fit on the signals, to the
    last bit, and projecting the features is :meth:`SpeechModel.transform`."""
    signals = [vowel_speech(0.7 + 0.2 * i, seed=10 + i) for i in range(3)]
    lengths = [int(len(s) * 50 // 16000) for s in signals]
    a = SpeechModel(energy=0.98).fit(signals, sample_rate=16000, n_frames=lengths)
    front = SpeechModel(energy=0.98)
    feats = [front.features(s, sample_rate=16000, n_frames=n) for s, n in zip(signals, lengths)]
    b = front.fit_features(feats)
    for key, value in a.to_arrays().items():
        np.testing.assert_array_equal(b.to_arrays()[key], value, err_msg=key)
    np.testing.assert_array_equal(b.project_features(feats[1]),
                                  a.transform(signals[1], sample_rate=16000, n_frames=lengths[1]))


def test_fit_features_refuses_a_warping_front_end():
    with pytest.raises(ValueError, match="warps the filterbank"):
        SpeechModel(frontend="vtln").fit_features([np.zeros((10, 13))])


@pytest.mark.parametrize("feature_mfcc", [0, 26])
def test_training_set_from_audio_readers_equals_from_arrays(feature_mfcc):
    """Observations that carry a reader of their audio give the same training set (speech model,
    speech tracks, regressor features, silences) as observations holding their audio, and each reader
    is called once: the audio of one observation is in memory at a time."""
    calls: dict[int, int] = {}
    eager, model_a = build_training_set(_observations(), feature_mfcc=feature_mfcc)
    lazy, model_b = build_training_set(_observations(lazy=True, calls=calls), feature_mfcc=feature_mfcc)
    assert calls == {0: 1, 1: 1, 2: 1, 3: 1}
    for key, value in model_a.to_arrays().items():
        np.testing.assert_array_equal(model_b.to_arrays()[key], value, err_msg=key)
    for field in ("speech", "appearance", "frames", "silent", "features"):
        got, want = getattr(lazy, field), getattr(eager, field)
        assert len(got) == len(want) == (4 if field != "features" or feature_mfcc else 0)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w, err_msg=field)


def test_training_set_equals_the_signal_fit_and_transform():
    """The per-observation path gives the speech tracks of fitting the model on the 16 kHz signals and
    transforming each (what the speech stage computed when it held all the audio)."""
    obs = _observations()
    data, model = build_training_set(obs)
    from hierface.synthesis.pipeline import speech_signal

    signals = [speech_signal(o.signal(), o.audio_rate) for o in obs]
    lengths = [len(a) for a in data.appearance]
    ref = SpeechModel(energy=0.98, frontend="cmn", n_mfcc=13).fit(signals, sample_rate=SPEECH_RATE, n_frames=lengths)
    for s, n, got in zip(signals, lengths, data.speech):
        np.testing.assert_array_equal(got, ref.transform(s, sample_rate=SPEECH_RATE, n_frames=n))


def test_corpus_reads_one_observation_of_audio(synthetic_corpus):
    """A corpus observation's audio, read by seeking in audio.flac, is the slice of the whole decoded
    audio (same samples, float32), and reading it does not load the whole file."""
    from hierface.corpus.store import Corpus

    c = Corpus(synthetic_corpus.root)
    parts = {o.name: c.observation_audio(o.name) for o in c.observations}
    assert "audio" not in c.__dict__  # the whole audio was never decoded
    whole = Corpus(synthetic_corpus.root).audio
    for o in c.observations:
        assert parts[o.name].dtype == np.float32
        np.testing.assert_array_equal(parts[o.name], whole[o.sample_start:o.sample_stop])


def test_speech_stage_observations_read_audio_on_demand(synthetic_corpus):
    """The speech stage's observations carry readers of their audio, not the audio."""
    from hierface.synthesis.stage import node_observations

    class FakeModel:
        def params(self, node):
            return {"c": np.zeros((synthetic_corpus.n_frames, 2), np.float32)}

    obs = node_observations(FakeModel(), synthetic_corpus, "mouth")
    assert obs and all(callable(o.audio) for o in obs)
    first = synthetic_corpus.observations[0]
    np.testing.assert_array_equal(obs[0].signal(), synthetic_corpus.observation_audio(first.name))
