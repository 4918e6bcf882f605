"""A small trained model (synthetic speaker, model2, SAM) loaded for live sessions."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.cli import main


@pytest.fixture(scope="session")
def live_model_dir(synthetic_corpus, tmp_path_factory):
    """model2 with the SAM and the context-window regressor (both run live)."""
    out = tmp_path_factory.mktemp("live_model") / "m2"
    assert main(["-q", "train", str(synthetic_corpus.root), "--hierarchy", "model2", "--out", str(out),
                 "--states", "20", "--max-components", "150", "--synth", "sam,regress"]) == 0
    return out


@pytest.fixture(scope="session")
def live_model(live_model_dir):
    from hierface.live.engine import LiveModel

    return LiveModel(live_model_dir)


@pytest.fixture(scope="session")
def speech_clip(synthetic_speaker):
    """(int16 samples at 16 kHz, float samples) of one synthetic-speaker sentence."""
    from hierface.speech.audio import load_speech

    audio, rate = load_speech(sorted((synthetic_speaker / "clips").glob("*.mp4"))[-1])
    assert rate == 16000
    pcm = np.clip(np.round(audio * 32768), -32768, 32767).astype("<i2")
    return pcm, pcm.astype(np.float32) / 32768.0
