"""Acquire on the built-in synthetic speaker, checked against its known landmarks."""

from __future__ import annotations

import numpy as np


def test_corpus_from_synthetic_speaker_recovers_true_landmarks(synthetic_speaker, synthetic_corpus):
    corpus = synthetic_corpus
    truth = np.load(synthetic_speaker / "truth.npz")
    assert corpus.n_frames == len(truth["landmarks"])
    assert corpus.info()["n_frames_without_face"] == 0
    assert all(o.transcript for o in corpus.observations)
    err = np.linalg.norm(corpus.landmarks - truth["landmarks"], axis=2)
    print(f"landmarks vs truth on {corpus.n_frames} frames: mean {err.mean():.2f} px, mouth {err[:, 48:].mean():.2f}, "
          f"jaw {err[:, :17].mean():.2f}, 95th percentile of the per-frame mean "
          f"{np.percentile(err.mean(axis=1), 95):.2f} px")
    assert err.mean() < 1.5, f"mean landmark error {err.mean():.2f} px"
    assert np.percentile(err.mean(axis=1), 95) < 2.5
