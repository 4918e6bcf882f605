"""The other-voice measures on hand-made models and corpora: own vs mismatched r, word time warps."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hierface.corpus.alignment import AlignedWord
from hierface.evaluation.voices import cross_speaker, landmark_openings, tts_against_speaker, word_time_map

FPS = 25.0
RATE = 16000


class _Appearance:
    """c[0] is the inner-lip opening: the decoded 20 lip points have inner bottom at y = c[0]."""

    def decode_shape(self, C):
        C = np.atleast_2d(C)
        s = np.zeros((len(C), 20, 2))
        s[:, [17, 18, 19], 1] = C[:, :1]
        return s.reshape(len(C), -1)


@dataclass
class _NodeModel:
    appearance: _Appearance = field(default_factory=_Appearance)
    mean_shape: np.ndarray = field(default_factory=lambda: np.eye(20, 2) * 40)


class _Model:
    class spec:
        @staticmethod
        def node(name):
            return type("N", (), {"landmarks": tuple(range(48, 68))})

    @staticmethod
    def node_model(name):
        return _NodeModel()


class _Synth:
    """Predicts the mouth opening as the audio's 50 Hz envelope (a voice-independent toy)."""

    node = "mouth"

    def predict(self, audio, rate, *, method, n_frames):
        hop = rate // 50
        a = np.abs(np.asarray(audio, np.float64))
        env = np.array([a[i * hop:(i + 1) * hop].mean() if i * hop < len(a) else 0.0 for i in range(n_frames)])
        return np.stack([env, np.zeros(n_frames)], axis=1)


@dataclass
class _Obs:
    name: str
    frame_start: int
    frame_stop: int
    words: tuple = ()

    @property
    def n_frames(self):
        return self.frame_stop - self.frame_start


def _syllables(n_frames: int, rng, *, period: float) -> tuple[np.ndarray, np.ndarray]:
    """(audio at 16 kHz, true opening per video frame): bursts of noise where the mouth opens."""
    t = (np.arange(n_frames) + 0.5) / FPS
    opening = np.clip(np.sin(2 * np.pi * t / period + rng.uniform(0, 6)), 0, None) * 10
    gain = np.repeat(opening, RATE // int(FPS))
    return gain * rng.standard_normal(len(gain)) * 0.01, opening


class _Corpus:
    def __init__(self, periods, *, rng, words=None):
        self.fps, self.audio_sample_rate = FPS, RATE
        self.observations, self.audio, lms = [], {}, []
        start = 0
        for i, p in enumerate(periods):
            audio, opening = _syllables(75, rng, period=p)
            name = f"c{i}"
            self.observations.append(_Obs(name, start, start + 75, words[i] if words else ()))
            self.audio[name] = audio
            lm = np.zeros((75, 68, 2))
            lm[:, [65, 66, 67], 1] = opening[:, None] * 2.5  # another scale: the image, not the model frame
            lms.append(lm)
            start += 75
        self.landmarks = np.concatenate(lms)

    def observation_audio(self, name):
        return self.audio[name]


def test_own_sentence_beats_mismatched_ones():
    corpus = _Corpus([0.31, 0.43, 0.57, 0.71], rng=np.random.default_rng(0))
    res = cross_speaker(_Model(), _Synth(), corpus)
    assert set(res["own"]) == {"c0", "c1", "c2", "c3"}
    assert res["min_own"] > 0.9  # the envelope is the opening, up to scale
    assert abs(res["mean_mismatched"]) < 0.4
    assert res["margin"] == pytest.approx(res["mean_own"] - res["mean_mismatched"])
    truth = landmark_openings(corpus)
    assert_allclose(truth["c1"] / 2.5, corpus.landmarks[75:150, 67, 1] / 2.5)


def test_word_time_map_anchors_and_errors():
    dst, src = word_time_map([(0.2, 0.5), (0.6, 1.0)], [(0.4, 1.0), (1.0, 1.8)], src_end=1.2, dst_end=2.0)
    assert_allclose(dst, [0, 0.4, 1.0, 1.0, 1.8, 2.0])
    assert_allclose(src, [0, 0.2, 0.5, 0.6, 1.0, 1.2])
    assert np.interp(0.7, dst, src) == pytest.approx(0.35)  # halfway through the first word
    with pytest.raises(ValueError, match="same"):
        word_time_map([(0, 1)], [], src_end=1, dst_end=1)


def test_tts_measure_warps_espeak_words_onto_the_recording():
    """A corpus whose 'speaker' opens the mouth in each word: espeak-ng's speech of the same words,
    warped by the word times, follows it; wrong word times do worse."""
    from hierface.synthspeaker.tts import synthesize

    text = ["bin", "blue", "at", "four", "now"]
    starts = np.array([0.3, 0.75, 1.2, 1.6, 2.2])
    ends = starts + np.array([0.35, 0.35, 0.3, 0.5, 0.5])
    words = tuple(AlignedWord(w, s, e) for w, s, e in zip(text, starts, ends))
    c = _Corpus([0.5], rng=np.random.default_rng(1), words=[words])
    t = (np.arange(75) + 0.5) / FPS
    opening = np.zeros(75)
    for s, e in zip(starts, ends):
        opening += np.clip(np.sin(np.pi * (t - s) / (e - s)), 0, None) * ((t >= s) & (t < e))
    c.landmarks[:, [65, 66, 67], 1] = opening[:, None]
    res = tts_against_speaker(_Model(), _Synth(), c)
    assert not res["skipped"]
    assert res["per_observation"]["c0"] > 0.5
    utt = synthesize(" ".join(text))
    assert len(utt.words) == len(text)  # espeak-ng reports one word event per word
    crammed = tuple(AlignedWord(w, 0.3 + 0.12 * i, 0.3 + 0.12 * (i + 1)) for i, w in enumerate(text))
    c.observations[0].words = crammed
    assert tts_against_speaker(_Model(), _Synth(), c)["per_observation"]["c0"] < res["per_observation"]["c0"]
