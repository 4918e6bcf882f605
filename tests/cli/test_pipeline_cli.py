"""The user-facing commands end to end on the synthetic speaker's corpus (small settings)."""

from __future__ import annotations

import json

import av
import numpy as np
import pytest

from hierface.cli import main


@pytest.fixture(scope="module")
def trained(synthetic_corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "m2"
    assert main(["-q", "train", str(synthetic_corpus.root), "--hierarchy", "model2", "--out", str(out),
                 "--states", "20", "--max-components", "150"]) == 0
    return out


def test_train_adds_speech_stage_and_is_idempotent(trained, synthetic_corpus, capsys):
    manifest = json.loads((trained / "manifest.json").read_text())
    assert manifest["stages"]["speech"]["methods"] == ["sam", "hmcm", "regress"]
    assert manifest["stages"]["speech"]["speech_frontend"] == "vtln"  # the default front end
    assert (trained / "speech" / "hmcm.npz").exists() and (trained / "speech" / "sam.npz").exists()
    capsys.readouterr()
    assert main(["-q", "train", str(synthetic_corpus.root), "--hierarchy", "model2", "--out", str(trained),
                 "--states", "20", "--max-components", "150"]) == 0
    out = capsys.readouterr().out
    assert "up to date" in out and "speech synthesisers up to date" in out


def test_animate_from_speech_writes_synced_mp4(trained, synthetic_speaker, tmp_path):
    wav = synthetic_speaker / "clips" / "s001.mp4"  # any file with an audio track
    mp4 = tmp_path / "a.mp4"
    params = tmp_path / "p.npz"
    assert main(["-q", "animate", str(trained), "--speech", str(wav), "--out", str(mp4), "--fps", "25",
                 "--params-out", str(params)]) == 0
    with av.open(str(mp4)) as c:
        v, a = c.streams.video[0], c.streams.audio[0]
        n = sum(1 for _ in c.decode(video=0))
        assert v.average_rate == 25 and a.codec_context.name == "aac"
    tracks = np.load(params)
    assert abs(n / 25 - len(tracks["mouth.c"]) / 50) < 0.05
    assert np.abs(tracks["mouth.c"]).max() > 0  # speech moved the mouth
    assert not np.any(tracks["face.c"])


def test_animate_methods(trained, synthetic_speaker, tmp_path):
    """The default method picks real training mouths; regress and hmcm are one flag away and differ."""
    from hierface.hierarchy.model import HierarchicalModel

    wav = synthetic_speaker / "clips" / "s002.mp4"
    tracks = {}
    for method in (None, "regress", "hmcm"):
        params = tmp_path / f"{method}.npz"
        extra = [] if method is None else ["--method", method]
        assert main(["-q", "animate", str(trained), "--speech", str(wav), "--out", str(tmp_path / f"{method}.mp4"),
                     "--fps", "25", "--params-out", str(params), *extra]) == 0
        tracks[method] = np.load(params)["mouth.c"]
    train_c = HierarchicalModel.load(trained).params("mouth")["c"]
    train_c = train_c[np.isfinite(train_c).all(axis=1)]
    d = ((tracks[None][:, None, :] - train_c[None, :, :]) ** 2).sum(-1).min(axis=1)
    assert d.max() < 1e-12  # every frame of the default is a real training mouth
    assert not np.allclose(tracks["regress"], tracks[None]) and not np.allclose(tracks["hmcm"], tracks["regress"])


def test_animate_errors_are_clear(trained, tmp_path, capsys):
    silent = tmp_path / "silent.wav"
    import soundfile as sf

    sf.write(str(silent), np.zeros(16000, np.float32), 16000)
    assert main(["animate", str(trained), "--speech", str(silent), "--out", str(tmp_path / "x.mp4")]) != 0
    assert "silent" in capsys.readouterr().err
    assert main(["animate", str(trained), "--out", str(tmp_path / "x.mp4")]) != 0
    assert "nothing to animate" in capsys.readouterr().err


def test_evaluate_and_select_k(trained, synthetic_corpus, tmp_path):
    out = tmp_path / "eval"
    assert main(["-q", "evaluate", str(synthetic_corpus.root), "--model", str(trained), "--folds", "4",
                 "--max-folds", "1", "--states", "15", "--out", str(out),
                 "--method", "hmcm,sam,hmcm_viterbi,mean_mouth,mismatched_audio,nearest_frame"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for method in ("hmcm", "sam", "mean_mouth", "mismatched_audio", "nearest_frame", "hmcm_viterbi"):
        for key in ("rms_luminance", "rms_shape_px", "rms_shape_rel", "rms_b_l", "rms_b_x", "rms_c",
                    "mouth_open_corr", "av_offset_frames"):
            assert set(m[method][key]) == {"mean", "std"}
        assert m[method]["n_observations"] >= 2
    assert m["hmcm"]["mouth_open_corr"]["mean"] > m["mismatched_audio"]["mouth_open_corr"]["mean"]
    # one fold of a 15-state HMCM on a few synthetic clips: its shape RMS sits within about 1 % of the mean
    # mouth's (either side, run to run), so only sanity is checked here; accuracy is tested in
    # tests/synthesis (held-out speech, the known-truth opening)
    assert 0 < m["hmcm"]["rms_shape_px"]["mean"] < 1.5 * m["mean_mouth"]["rms_shape_px"]["mean"]
    assert (out / "trajectories.png").exists() and (out / "per_observation.csv").exists()
    sk = tmp_path / "sk"
    assert main(["-q", "select-k", str(trained), "--ks", "4,8", "--energies", "0.65", "--trials", "2",
                 "--out", str(sk)]) == 0
    assert len(json.loads((sk / "select_k.json").read_text())["table"]) == 2


def test_train_speech_deltas_retrains_only_the_speech_stage(trained, synthetic_corpus, tmp_path, capsys):
    import shutil

    from hierface.hierarchy.model import HierarchicalModel
    from hierface.synthesis.stage import load_speech_stage

    model_dir = tmp_path / "m2"
    shutil.copytree(trained, model_dir)
    argv = ["-q", "train", str(synthetic_corpus.root), "--hierarchy", "model2", "--out", str(model_dir),
            "--states", "20", "--max-components", "150", "--speech-deltas", "1"]
    capsys.readouterr()
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "hierarchy up to date" in out and "trained SAM, HMCM" in out
    model = HierarchicalModel.load(model_dir)
    assert model.manifest["stages"]["speech"]["speech_deltas"] == 1
    synth = load_speech_stage(model)
    n_static = synth.speech_model.n_components_
    audio = synthetic_corpus.observation_audio(synthetic_corpus.observations[0].name)
    assert synth.speech_params(audio, synthetic_corpus.audio_sample_rate).shape[1] == 2 * n_static
    assert main(argv) == 0
    assert "speech synthesisers up to date" in capsys.readouterr().out


def test_train_retrains_a_missing_synthesiser_of_a_model_without_checksums(trained, synthetic_corpus, tmp_path,
                                                                          capsys):
    import shutil

    model_dir = tmp_path / "m2"
    shutil.copytree(trained, model_dir)
    manifest = json.loads((model_dir / "manifest.json").read_text())
    manifest.pop("checksums", None)  # as written by an older hierface
    (model_dir / "manifest.json").write_text(json.dumps(manifest))
    (model_dir / "speech" / "regress.npz").unlink()
    argv = ["-q", "train", str(synthetic_corpus.root), "--hierarchy", "model2", "--out", str(model_dir),
            "--states", "20", "--max-components", "150"]
    capsys.readouterr()
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "speech synthesisers up to date" not in out and "retraining them" in out
    assert (model_dir / "speech" / "regress.npz").exists()


def test_evaluate_cross_validates_the_cepstra_regressor(trained, synthetic_corpus, tmp_path, monkeypatch, capsys):
    """``evaluate --regress-input 26 --speech-frontend cmn``: each fold's regressor reads 26 cepstra (the
    default, the speech PCA); cepstra under the default (warping) front end are refused in one line."""
    from hierface.synthesis.pipeline import SpeechSynthesiser

    fitted = []
    fit = SpeechSynthesiser.fit

    def recording_fit(*args, **kw):
        synth = fit(*args, **kw)
        fitted.append(synth.synths["regress"].input_mfcc)
        return synth

    monkeypatch.setattr(SpeechSynthesiser, "fit", staticmethod(recording_fit))
    argv = ["-q", "evaluate", str(synthetic_corpus.root), "--model", str(trained), "--folds", "4",
            "--max-folds", "1", "--method", "regress,mean_mouth"]
    assert main(argv + ["--regress-input", "26", "--speech-frontend", "cmn", "--out", str(tmp_path / "e26")]) == 0
    assert main(argv + ["--out", str(tmp_path / "e0")]) == 0
    assert fitted == [26, 0]
    m = json.loads((tmp_path / "e26" / "metrics.json").read_text())
    assert m["regress"]["rms_shape_px"]["mean"] > 0 and m["regress"]["n_observations"] >= 2
    capsys.readouterr()
    assert main(argv + ["--regress-input", "27", "--out", str(tmp_path / "e27")]) == 2
    assert "--regress-input 27" in capsys.readouterr().err
    assert main(argv + ["--regress-input", "26", "--out", str(tmp_path / "e26v")]) == 2
    assert "--speech-frontend cmn" in capsys.readouterr().err and fitted == [26, 0]


def test_train_regress_input_refits_only_the_speech_stage(trained, synthetic_corpus, tmp_path, capsys):
    """The default regressor reads the speech PCA, so a stage saved before ``regress_input_mfcc`` was
    recorded is up to date; ``--regress-input 26`` (with the ``cmn`` front end: the default ``vtln`` is
    refused in one line) refits the speech stage alone (the hierarchy is kept) on the front end's 26
    cepstra, saying that the front end changed, and going back to the speech PCA refits it again."""
    import shutil

    from hierface.hierarchy.model import HierarchicalModel
    from hierface.synthesis.stage import load_speech_stage

    model_dir = tmp_path / "m2"
    shutil.copytree(trained, model_dir)
    assert HierarchicalModel.load(model_dir).manifest["stages"]["speech"]["regress_input_mfcc"] == 0
    manifest = json.loads((model_dir / "manifest.json").read_text())
    manifest["stages"]["speech"].pop("regress_input_mfcc")
    (model_dir / "manifest.json").write_text(json.dumps(manifest))
    argv = ["-q", "train", str(synthetic_corpus.root), "--hierarchy", "model2", "--out", str(model_dir),
            "--states", "20", "--max-components", "150"]
    capsys.readouterr()
    assert main(argv) == 0
    assert "speech synthesisers up to date" in capsys.readouterr().out
    assert main(argv + ["--regress-input", "26"]) == 2  # the default vtln front end has no cepstra input
    assert "--speech-frontend cmn" in capsys.readouterr().err
    cmn = argv + ["--speech-frontend", "cmn"]
    assert main(cmn + ["--regress-input", "26"]) == 0
    out = capsys.readouterr().out
    assert "hierarchy up to date" in out and "speech synthesisers up to date" not in out and "REGRESS" in out
    assert "trained with the vtln speech front end, this command fits cmn" in out
    model = HierarchicalModel.load(model_dir)
    assert model.manifest["stages"]["speech"]["regress_input_mfcc"] == 26
    synth = load_speech_stage(model)
    assert synth.speech_model.frontend == "cmn"
    assert synth.synths["regress"].input_mfcc == 26 and synth.synths["regress"].n_features_in_ == 26
    assert main(cmn + ["--regress-input", "26"]) == 0
    assert "speech synthesisers up to date" in capsys.readouterr().out
    assert main(cmn) == 0  # back to the default regressor input: the speech PCA
    assert "speech synthesisers up to date" not in capsys.readouterr().out
    synth = load_speech_stage(HierarchicalModel.load(model_dir))
    assert synth.synths["regress"].input_mfcc == 0
    assert synth.synths["regress"].n_features_in_ == synth.speech_model.n_components_
    assert main(argv + ["--regress-input", "27"]) == 2  # a HierfaceError: one line, no traceback
    assert "--regress-input 27" in capsys.readouterr().err


def test_train_refits_a_regressor_whose_defaults_changed(trained, synthetic_corpus, tmp_path, monkeypatch, capsys):
    """After an upgrade that changes a default of the regressor (here its penalty), ``train`` on an existing
    model refits the speech stage instead of calling it up to date; the hierarchy is kept."""
    import shutil

    from hierface.hierarchy.model import HierarchicalModel
    from hierface.synthesis import pipeline
    from hierface.synthesis.stage import load_speech_stage

    model_dir = tmp_path / "m2"
    shutil.copytree(trained, model_dir)
    argv = ["-q", "train", str(synthetic_corpus.root), "--hierarchy", "model2", "--out", str(model_dir),
            "--states", "20", "--max-components", "150"]
    capsys.readouterr()
    assert main(argv) == 0
    assert "speech synthesisers up to date" in capsys.readouterr().out
    monkeypatch.setitem(pipeline.REGRESS_DEFAULTS, "mlp_alpha", 3.0)
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "hierarchy up to date" in out and "fitted with other settings (mlp_alpha 0.01 -> 3.0)" in out
    assert load_speech_stage(HierarchicalModel.load(model_dir)).synths["regress"].mlp_alpha == 3.0
    assert main(argv) == 0
    assert "speech synthesisers up to date" in capsys.readouterr().out

