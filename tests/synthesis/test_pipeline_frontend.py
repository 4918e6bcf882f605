"""The speech front end chosen at fit time feeds every synthesiser and survives save/load."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hierface.synthesis.pipeline import Observation, SpeechSynthesiser
from tests.speech.test_frontend import vowel_speech


def _observations(n=5):
    out = []
    for i in range(n):
        audio = vowel_speech(1.0, seed=i).astype(np.float32)
        n_video = len(audio) * 25 // 16000
        t = np.arange(n_video)
        app = np.stack([np.sin(t / (3.0 + i)), np.cos(t / 5.0), 0.1 * np.sin(t / 2.0)], axis=1)
        out.append(Observation(f"o{i}", app, audio, 16000, 25.0))
    return out


@pytest.mark.parametrize("frontend", ["cmn", "vtln-cmvn"])
def test_frontend_feeds_hmcm_sam_and_regressor(frontend, tmp_path):
    obs = _observations()
    synth = SpeechSynthesiser.fit(obs, node="mouth", methods=["hmcm", "sam", "regress"], n_states=4, n_clusters=4,
                                  speech_frontend=frontend, regress_options={"model": "ridge"})
    assert synth.speech_model.frontend == frontend and synth.settings["speech_frontend"] == frontend
    probe = vowel_speech(1.15, seed=99, f0=210.0).astype(np.float32)
    S = synth.speech_params(probe, 16000, n_frames=150)
    assert_allclose(S, synth.speech_model.transform(probe, sample_rate=16000, n_frames=150))
    synth.save(tmp_path / "speech")
    again = SpeechSynthesiser.load(tmp_path / "speech")
    assert again.speech_model.frontend == frontend
    for m in ("hmcm", "sam", "regress"):
        want = synth.predict(probe, 16000, method=m, n_frames=150)
        assert want.shape == (150, 3) and np.all(np.isfinite(want))
        assert_allclose(again.predict(probe, 16000, method=m, n_frames=150), want, atol=1e-9)
    if frontend != "cmn":  # a different front end gives the synthesisers different speech
        cmn = SpeechSynthesiser.fit(obs, node="mouth", methods=["sam"], n_states=4, n_clusters=4,
                                    regress_options={"model": "ridge"})
        assert not np.allclose(cmn.speech_params(probe, 16000, n_frames=150)[:, 0], S[:, 0])
