"""Acquire on the built-in synthetic speaker, checked against its known landmarks."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.corpus.build import build_corpus


@pytest.fixture(scope="module")
def speaker(tmp_path_factory):
    from hierface.synthspeaker.generate import generate_speaker

    out = tmp_path_factory.mktemp("speaker")
    generate_speaker(out, minutes=0.15, seed=3, progress=False)
    return out


def test_corpus_from_synthetic_speaker_recovers_true_landmarks(speaker, tmp_path):
    clips = sorted((speaker / "clips").glob("*.mp4"))
    corpus = build_corpus(clips, tmp_path / "c", align_dir=speaker / "clips", jobs=2, progress=False).corpus
    truth = np.load(speaker / "truth.npz")
    assert corpus.n_frames == len(truth["landmarks"])
    assert corpus.info()["n_frames_without_face"] == 0
    assert all(o.transcript for o in corpus.observations)
    err = np.linalg.norm(corpus.landmarks - truth["landmarks"], axis=2)
    assert err.mean() < 1.5, f"mean landmark error {err.mean():.2f} px"
    assert np.percentile(err.mean(axis=1), 95) < 2.5
