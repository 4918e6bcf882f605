"""A model whose speech stage uses the vtln front end: retrained by ``hierface train``, streamed live,
and measured by ``hierface evaluate --other-speakers``."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hierface.cli import main
from tests.live.test_serve import START, _client, _run_stream


def _speech_stage_retrained(live_model_dir, synthetic_corpus, tmp_path_factory, name: str, *options: str):
    """A copy of the live model with its speech stage retrained by ``hierface train ... OPTIONS``."""
    out = tmp_path_factory.mktemp(name) / "m2"
    shutil.copytree(live_model_dir, out)
    assert main(["-q", "train", str(synthetic_corpus.root), "--hierarchy", "model2", "--out", str(out),
                 "--states", "20", "--max-components", "150", *options]) == 0
    return out


def _assert_stream_equals_offline(live, speech_clip, *, chunk: int) -> None:
    """The mouth streamed through the WebSocket (audio in ``chunk``-sample pieces) equals the offline live
    track, and it moves."""
    from hierface.live.offline import live_mouth_track

    pcm, audio = speech_clip
    client, _ = _client(live)
    with client, client.websocket_connect("/ws") as ws:
        ready, frames, params, end = _run_stream(ws, pcm, chunk=chunk, start={**START, "params": True})
    streamed = np.concatenate([params[i] for i in range(len(frames))])
    offline = live_mouth_track(live, audio, 16000, lookahead=ready["lookahead_ms"] // 20)
    assert_allclose(streamed, offline, rtol=0, atol=1e-12)
    assert np.std(offline[:, 0]) > 0.1 * live.sds[live.node][0]  # the mouth moves


@pytest.fixture(scope="module")
def vtln_model_dir(live_model_dir, synthetic_corpus, tmp_path_factory):
    return _speech_stage_retrained(live_model_dir, synthetic_corpus, tmp_path_factory, "vtln_model",
                                   "--synth", "regress", "--speech-frontend", "vtln")


def test_train_stores_the_front_end_and_serve_streams_it(vtln_model_dir, speech_clip):
    from hierface.live.engine import LiveModel
    from hierface.synthesis.pipeline import SpeechSynthesiser

    synth = SpeechSynthesiser.load(vtln_model_dir / "speech")
    assert synth.speech_model.frontend == "vtln" and synth.settings["speech_frontend"] == "vtln"
    assert hasattr(synth.speech_model, "warp_selector_")
    manifest = json.loads((vtln_model_dir / "manifest.json").read_text())
    assert manifest["stages"]["speech"]["speech_frontend"] == "vtln"
    live = LiveModel(vtln_model_dir, idle=False)
    assert live.prior_var is not None and np.all(live.prior_var > 0)
    _assert_stream_equals_offline(live, speech_clip, chunk=333)


def test_a_retrain_with_the_same_front_end_is_up_to_date(vtln_model_dir, synthetic_corpus, capsys):
    assert main(["train", str(synthetic_corpus.root), "--hierarchy", "model2", "--out", str(vtln_model_dir),
                 "--states", "20", "--max-components", "150", "--synth", "regress",
                 "--speech-frontend", "vtln"]) == 0
    assert "speech synthesisers up to date" in capsys.readouterr().out


def test_evaluate_reports_other_speakers(vtln_model_dir, synthetic_corpus, tmp_path):
    out = tmp_path / "eval"
    assert main(["-q", "evaluate", "--model", str(vtln_model_dir), "--test-corpus", str(synthetic_corpus.root),
                 "--other-speakers", str(synthetic_corpus.root), "--method", "regress", "--out", str(out)]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    other = doc["other_speakers"]
    assert other["speech_frontend"] == "vtln"
    reg = other["regress"]
    assert len(reg["own"]) == len(synthetic_corpus.observations)
    assert reg["mean_own"] > reg["mean_mismatched"] + 0.2  # its own sentence drives it best
    assert "predicted" not in reg


@pytest.fixture(scope="module")
def cepstra_model_dir(live_model_dir, synthetic_corpus, tmp_path_factory):
    """The live model with its regressor refitted on the front end's 26 cepstra (``--regress-input 26``)."""
    return _speech_stage_retrained(live_model_dir, synthetic_corpus, tmp_path_factory, "cepstra_model",
                                   "--synth", "sam,regress", "--speech-frontend", "cmn", "--regress-input", "26")


def test_serve_streams_the_cepstra_a_regressor_reads(cepstra_model_dir, speech_clip):
    """A regressor on 26 cepstra: the session streams the front end's cepstra (not the speech PCA), and the
    streamed mouth equals the offline live track."""
    from hierface.live.engine import LiveModel
    from hierface.live.window import stream_mfcc

    live = LiveModel(cepstra_model_dir, idle=False)
    assert stream_mfcc(live.predictor("regress")) == 26 and len(live.prior_mean) >= 26
    _assert_stream_equals_offline(live, speech_clip, chunk=517)
