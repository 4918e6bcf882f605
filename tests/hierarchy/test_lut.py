"""Colour look-up tables: compact keys in luminance-PCA space must pick the rows raw-space matching picks."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.hierarchy.lut import ColourLUT, dequantise, quantisation_range, quantise
from hierface.hierarchy.model import HierarchicalModel
from hierface.models.pca import PCAModel

from .test_build import corpus_dir, model1_dir  # noqa: F401  (session fixtures)


def test_quantisation_round_trip_within_half_a_step():
    rng = np.random.default_rng(0)
    v = rng.normal(0.05, 0.02, (300, 2))
    lo, scale = quantisation_range(v)
    back = dequantise(quantise(v, lo, scale), lo, scale)
    assert np.abs(back - v).max() <= scale.max() / 2 + 1e-6
    assert quantise(np.array([[10.0, -10.0]]), lo, scale).tolist() == [[255, 0]]


def _raw_nearest(rows: np.ndarray, queries: np.ndarray) -> np.ndarray:
    d2 = (queries**2).sum(1)[:, None] - 2 * queries @ rows.T + (rows**2).sum(1)[None, :]
    return np.argmin(d2, axis=1)


def _lut_from_rows(L: np.ndarray, energy: float) -> tuple[ColourLUT, PCAModel]:
    pca = PCAModel.fit(L, energy=energy)
    b = pca.project(L)
    D = L - pca.mean_
    res2 = np.maximum((D * D).sum(1) - (b * b).sum(1), 0)
    vals = np.zeros((L.shape[0], L.shape[1], 2), np.uint8)
    return ColourLUT(b, res2, np.arange(L.shape[0]), vals, np.zeros(2), np.ones(2), luminance=pca), pca


def test_residual_term_makes_subspace_queries_exact():
    rng = np.random.default_rng(1)
    L = rng.standard_normal((400, 8)) @ rng.standard_normal((8, 60)) + 0.3 * rng.standard_normal((400, 60))
    lut, pca = _lut_from_rows(L, 0.8)
    q = pca.reconstruct(rng.standard_normal((200, pca.n_components)) * pca.std_)  # synthesised: in the subspace
    want = _raw_nearest(L, q)
    assert np.array_equal(lut.nearest(pca.project(q)), want)
    # without the residual term the match is often different
    assert np.mean(lut.nearest(pca.project(q), use_residual=False) == want) < 1.0
    # training rows (not in the subspace) are matched on b_l alone and find themselves
    assert np.array_equal(lut.match(L), np.arange(400))
    assert np.array_equal(lut.match(q), want)


def test_lookup_returns_dequantised_row(tmp_path):
    L = np.random.default_rng(2).standard_normal((20, 6))
    lut, pca = _lut_from_rows(L, 1.0)
    lut.values = np.arange(20 * 6 * 2, dtype=np.int64).reshape(20, 6, 2).astype(np.uint8)
    h, s, row = lut.lookup(L[7])
    assert row == 7
    np.testing.assert_array_equal(h, lut.values[7, :, 0].astype(np.float32))
    with pytest.raises(ValueError, match="exactly one"):
        lut.lookup()


def lut_agreement(model: HierarchicalModel, corpus, name: str, *, seed: int = 0) -> dict[str, float]:
    """Agreement % of b_l-key matching with raw-luminance matching for training rows, perturbed rows and
    synthesised (appearance-model) luminance."""
    node, lut = model.node_model(name), model.lut(name)
    used = model.used
    L = np.array([node.sample(f, corpus.landmarks[i])[:, 0]
                  for i, f in enumerate(corpus.iter_frames()) if used[i]], dtype=np.float64)
    rng = np.random.default_rng(seed)
    out = {"training": float(np.mean(lut.match(L) == np.arange(L.shape[0]))) * 100}
    pick = rng.choice(L.shape[0], 100, replace=False)
    noisy = L[pick] + rng.normal(0, 4 / 255, (100, L.shape[1]))  # 4 grey levels of pixel noise
    out["perturbed"] = float(np.mean(lut.match(noisy) == _raw_nearest(L, noisy))) * 100
    c = rng.standard_normal((100, node.appearance.n_components)) * node.appearance.std_
    synth = np.array([node.decode(ci)[1] for ci in c])
    out["synthesised"] = float(np.mean(lut.match(synth) == _raw_nearest(L, synth))) * 100
    in_sub = node.luminance.reconstruct(node.luminance.project(synth))
    out["synthesised_in_subspace"] = float(np.mean(lut.match(in_sub) == _raw_nearest(L, in_sub))) * 100
    return out


def test_lut_matching_agrees_with_raw_matching_on_real_data(model1_dir, corpus_dir):  # noqa: F811
    from hierface.corpus.store import Corpus

    m, corpus = HierarchicalModel.load(model1_dir), Corpus(corpus_dir)
    for name in ("mouth", "right_eye"):
        agree = lut_agreement(m, corpus, name)
        assert agree["training"] == 100.0, (name, agree)
        assert agree["synthesised_in_subspace"] == 100.0, (name, agree)
        assert agree["perturbed"] >= 90.0, (name, agree)
        assert agree["synthesised"] >= 80.0, (name, agree)


def test_lut_values_hold_the_training_colours(model1_dir, corpus_dir):  # noqa: F811
    from hierface.corpus.store import Corpus

    m, corpus = HierarchicalModel.load(model1_dir), Corpus(corpus_dir)
    lut, node = m.lut("mouth"), m.node_model("mouth")
    row = 11
    i = int(lut.frames[row])
    tex = node.sample(corpus.frame(i), corpus.landmarks[i])
    h, s = lut.row(row)
    assert np.abs(h - tex[:, 1]).max() <= lut.scale[0] / 2 + 1e-5
    assert np.abs(s - tex[:, 2]).max() <= lut.scale[1] / 2 + 1e-5
    assert isinstance(lut.values, np.memmap)
    with pytest.raises(Exception, match="no colour look-up table"):
        m.lut("face")
