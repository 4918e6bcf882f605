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
                                    speech_frontend="cmn", regress_options={"model": "ridge"})
        assert not np.allclose(cmn.speech_params(probe, 16000, n_frames=150)[:, 0], S[:, 0])


@pytest.mark.parametrize("frontend", ["vtln", "vtln-cmvn"])
def test_warping_front_end_trains_on_audio_read_twice_not_held(frontend):
    """A warping front end's training set is the one fitting on the signals gives (the speech model and
    every observation's speech parameters), while each observation's audio is read twice, once per
    pass, and none is kept between the passes."""
    from hierface.speech.model import SpeechModel
    from hierface.synthesis.pipeline import build_training_set

    reads = []

    def reader(audio, name):
        def read():
            reads.append(name)
            return audio
        return read

    plain = _observations()
    lazy = [Observation(o.name, o.appearance, reader(o.audio, o.name), o.audio_rate, o.fps) for o in plain]
    data, model = build_training_set(lazy, speech_options={"frontend": frontend})
    assert sorted(reads) == sorted([o.name for o in plain] * 2)
    assert reads[:len(plain)] == [o.name for o in plain]  # every first read before any second one
    lengths = [len(a) for a in data.appearance]
    want = SpeechModel(frontend=frontend).fit([o.audio for o in plain], sample_rate=16000, n_frames=lengths)
    assert_allclose(model.pca_.mean_, want.pca_.mean_, rtol=0, atol=1e-12)
    assert model.n_components_ == want.n_components_ and model.n_frames_ == want.n_frames_
    assert_allclose(model.training_warps_, want.training_warps_)
    for S, o, n in zip(data.speech, plain, lengths):
        assert_allclose(S, want.transform(o.audio, sample_rate=16000, n_frames=n), rtol=0, atol=1e-10)


@pytest.mark.parametrize("frontend", ["cmn", "cmvn", "vtln-cmvn"])
def test_regressor_reads_the_front_ends_cepstra(frontend, tmp_path):
    """Asked to (``input_mfcc=26``), the regressor reads the front end's 26 normalised cepstra (the speech
    PCA stays for SAM and HMCM);
    a warping front end has none without its fitted model, so there it reads the speech parameters; a
    regressor file from before ``input_mfcc`` reads the speech parameters as it was trained to."""
    from hierface.io.files import read_npz, write_npz
    from hierface.synthesis.pipeline import feature_model
    from hierface.synthesis.regress import TrajectoryRegressor

    obs = _observations()
    synth = SpeechSynthesiser.fit(obs, node="mouth", methods=["sam", "regress"], n_states=4, n_clusters=4,
                                  speech_frontend=frontend, regress_options={"model": "ridge", "input_mfcc": 26})
    reg = synth.synths["regress"]
    probe = vowel_speech(1.15, seed=99, f0=210.0).astype(np.float32)
    if frontend.startswith("vtln"):
        assert reg.input_mfcc == 0 and reg.n_features_in_ == synth.speech_model.n_components_
        assert_allclose(synth.regressor_input(probe, 16000, n_frames=150), synth.speech_params(probe, 16000, n_frames=150))
        return
    assert reg.input_mfcc == 26 and reg.n_features_in_ == 26
    assert synth.speech_model.n_mfcc == 13  # SAM's speech PCA is unchanged
    F = feature_model(synth.speech_model, 26).features(probe, sample_rate=16000, n_frames=150)
    assert_allclose(F[:, :13], synth.speech_model.features(probe, sample_rate=16000, n_frames=150), atol=1e-9)
    assert_allclose(synth.regressor_input(probe, 16000, n_frames=150), F)
    assert_allclose(synth.predict(probe, 16000, method="regress", n_frames=150), reg.predict(F))
    synth.save(tmp_path / "speech")
    again = SpeechSynthesiser.load(tmp_path / "speech")
    assert again.synths["regress"].input_mfcc == 26
    # an older regressor, fitted on the speech parameters, and its file without input_mfcc
    old = TrajectoryRegressor(model="ridge", deltas=1).fit([to50(o) for o in obs], [
        synth.speech_params(o.audio, 16000, n_frames=2 * len(o.appearance)) for o in obs])
    arrays = {k: v for k, v in old.to_arrays().items() if k != "hp_input_mfcc"}
    write_npz(tmp_path / "speech" / "regress.npz", arrays, compress=False)
    older = SpeechSynthesiser.load(tmp_path / "speech")
    assert older.synths["regress"].input_mfcc == 0
    S = synth.speech_params(probe, 16000, n_frames=150)
    assert_allclose(older.predict(probe, 16000, method="regress", n_frames=150), old.predict(S))
    with pytest.raises(ValueError, match="input_mfcc"):
        feature_model(synth.speech_model, 27)
    assert read_npz(tmp_path / "speech" / "regress.npz")["hp_deltas"] == 1


def to50(o):
    from hierface.synthesis.pipeline import to_param_rate

    return to_param_rate(o.appearance, fps=o.fps)


def test_the_default_regressor_reads_the_speech_parameters():
    """By default the regressor reads the speech PCA that SAM and HMCM read (it follows other voices better
    than the cepstra, docs/synthesis.md)."""
    from hierface.synthesis.pipeline import REGRESS_DEFAULTS, regressor_input_mfcc

    assert REGRESS_DEFAULTS["input_mfcc"] == 0 and regressor_input_mfcc("cmn") == 0
    synth = SpeechSynthesiser.fit(_observations(), node="mouth", methods=["regress"], n_states=4, n_clusters=4,
                                  regress_options={"model": "ridge"})
    reg = synth.synths["regress"]
    assert reg.input_mfcc == 0 and reg.n_features_in_ == synth.speech_model.n_components_
    assert synth.settings["regress_input_mfcc"] == 0
    probe = vowel_speech(1.15, seed=98, f0=190.0).astype(np.float32)
    assert_allclose(synth.regressor_input(probe, 16000, n_frames=150), synth.speech_params(probe, 16000, n_frames=150))
