"""Speech -> mouth on the synthetic speaker, with a landmark-shape proxy for appearance."""

from __future__ import annotations

import numpy as np

from hierface.models.pdm import PointDistributionModel
from hierface.synthesis.pipeline import Observation, SpeechSynthesiser, fill_gaps, to_param_rate


def _mouth_shape_observations(c):
    """The corpus's mouth landmarks as PDM parameters (the appearance proxy), one Observation per clip."""
    mouth = c.landmarks[:, 48:68]
    pdm = PointDistributionModel(energy=0.98).fit(mouth)
    B = pdm.encode_many(mouth)[0]
    obs = [Observation(o.name, B[o.frame_start:o.frame_stop], c.observation_audio(o.name), c.audio_sample_rate, c.fps)
           for o in c.observations]
    return pdm, B, obs


def test_fill_gaps_and_rate():
    x = np.array([[0.0], [np.nan], [2.0], [np.nan]])
    filled, frac = fill_gaps(x)
    np.testing.assert_allclose(filled[:, 0], [0, 1, 2, 2])
    assert frac == 0.5
    assert to_param_rate(np.zeros((75, 3)), fps=25).shape == (150, 3)


def test_hmcm_follows_held_out_speech(synthetic_corpus, tmp_path):
    """Held-out speech drives the mouth: 4 folds by clip (every clip held out once), the mouth opening
    synthesised from a clip's own speech vs from another held-out clip's speech."""
    pdm, B, obs = _mouth_shape_observations(synthetic_corpus)

    def opening(b):
        pts = np.stack([pdm.decode(x) for x in b])
        return np.linalg.norm(pts[:, 18] - pts[:, 14], axis=1)  # inner lips 66 vs 62

    own = {"hmcm": [], "sam": []}
    other = {"hmcm": [], "sam": []}
    for fold in range(4):
        test, train = obs[fold::4], [o for i, o in enumerate(obs) if i % 4 != fold]
        synth = SpeechSynthesiser.fit(train, node="mouth", n_states=20, n_clusters=20, seed=0)
        if fold == 0:  # the saved synthesiser predicts the same as the fitted one
            synth.save(tmp_path / "speech")
            synth = SpeechSynthesiser.load(tmp_path / "speech")
        for method in ("hmcm", "sam"):
            for i, o in enumerate(test):
                true = opening(to_param_rate(o.appearance, fps=o.fps))
                pred = synth.predict(o.audio, o.audio_rate, method=method, n_frames=len(true))
                own[method].append(np.corrcoef(opening(pred), true)[0, 1])
                wrong = test[(i + 1) % len(test)]
                pred_w = synth.predict(wrong.audio, wrong.audio_rate, method=method, n_frames=len(true))
                other[method].append(np.corrcoef(opening(pred_w), true)[0, 1])
    for method in ("hmcm", "sam"):
        print(f"{method}: own speech {np.mean(own[method]):.3f}, other clip's speech {np.mean(other[method]):.3f} "
              f"({len(own[method])} held-out clips)")
        assert len(own[method]) == len(obs)
        assert np.mean(own[method]) > 0.6, (method, own[method])
        assert np.mean(own[method]) > np.mean(other[method]) + 0.3, (method, own[method], other[method])


def test_speech_deltas_option_round_trip(synthetic_corpus, tmp_path):
    from hierface.evaluation.speech_eval import NearestFrame
    from hierface.speech.audio import SPEECH_RATE
    from hierface.speech.context import append_deltas
    from hierface.synthesis.pipeline import speech_signal

    pdm, B, obs = _mouth_shape_observations(synthetic_corpus)
    synth = SpeechSynthesiser.fit(obs[1:], node="mouth", n_states=10, n_clusters=10, speech_deltas=1, seed=0)
    k = synth.speech_model.n_components_
    assert synth.settings["speech_deltas"] == 1
    for m in ("hmcm", "sam"):
        d_s = synth.synths[m].speech_means_.shape[1]
        assert d_s == 2 * k, (m, d_s, k)
    o = obs[0]
    S = synth.speech_params(o.audio, o.audio_rate, n_frames=2 * len(o.appearance))
    plain = synth.speech_model.transform(speech_signal(o.audio, o.audio_rate), sample_rate=SPEECH_RATE,
                                         n_frames=2 * len(o.appearance))
    np.testing.assert_allclose(S, append_deltas(plain, order=1, window=2))
    synth.save(tmp_path / "speech")
    back = SpeechSynthesiser.load(tmp_path / "speech")
    assert back.speech_deltas == 1 and back.delta_window == 2
    for m in ("hmcm", "sam"):
        np.testing.assert_array_equal(back.predict(o.audio, o.audio_rate, method=m, n_frames=len(S)),
                                      synth.predict(o.audio, o.audio_rate, method=m, n_frames=len(S)))
    assert NearestFrame(synth, obs[1:]).predict(o.audio, o.audio_rate, n_frames=len(S)).shape == (len(S), B.shape[1])
