"""HMCM additions: the Baum-Welch covariance prior, the ``average`` (top-k) option, delta speech features."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from hierface.io.files import read_npz, write_npz
from hierface.synthesis.hmcm import HMCM, fit_gaussian_hmm, trellis_search

from .test_models import make_data, scores


def _starving_data(seed):
    """Three tight blobs of 100 frames and a 3-frame outlier blob, for 8 states: some states starve."""
    rng = np.random.default_rng(seed)
    X = np.concatenate([rng.normal(size=(100, 3)) * 0.05 + c for c in ([0, 0, 0], [3, 0, 0], [0, 3, 0])])
    return np.concatenate([X, rng.normal(size=(3, 3)) * 0.05 + [0, 0, 3]])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_baum_welch_survives_starving_states(seed, caplog):
    # With hmmlearn's scalar covars_prior (added to every matrix entry, no ridge) this data made a
    # starved state's covariance non-positive-definite after 4-9 iterations, and training stopped.
    X = _starving_data(seed)
    with caplog.at_level(logging.WARNING, logger="hierface.synthesis.hmcm"):
        h = fit_gaussian_hmm(X, [len(X)], n_states=8, n_iter=20, tol=-np.inf, random_state=seed)
    assert h.n_iter_ == 20
    assert "degenerated" not in caplog.text
    assert np.all(np.linalg.eigvalsh(h.covars_) > 0)
    assert np.all(np.isfinite(h.means_))


def test_trellis_top_k_hand_example():
    # one column (T = 1): errors are the speech costs m_M(b^j - b_in) with identity covariance
    members = [np.array([0, 1, 2, 3]), np.array([4, 5])]
    train_speech = np.array([[0.1], [0.3], [-0.2], [0.5], [1.0], [0.0]])
    train_app = np.zeros((6, 1))
    seq_end = np.full(6, 5)
    I = np.ones((2, 1, 1))
    args = (members, train_app, train_speech, seq_end, I, I)
    assert_array_equal(trellis_search(np.array([0]), np.zeros((1, 1)), *args, top_k=3), [[0, 2, 1]])
    assert_array_equal(trellis_search(np.array([0]), np.zeros((1, 1)), *args), [0])
    # a column smaller than k repeats its best candidate
    assert_array_equal(trellis_search(np.array([1]), np.zeros((1, 1)), *args, top_k=3), [[5, 4, 5]])
    with pytest.raises(ValueError):
        trellis_search(np.array([0]), np.zeros((1, 1)), *args, top_k=2, method="viterbi")


@pytest.fixture(scope="module")
def world():
    A, S, _ = make_data(8, seed=1)
    At, St, _ = make_data(3, seed=99)
    return A, S, At, St, HMCM(n_states=12, random_state=0).fit(A, S)


def test_average_is_mean_of_best_candidates(world):
    A, S, At, St, h = world
    h.average = 4
    try:
        raw = h.predict(St[0], postprocess=False)
        _, src = h.trellis_path(St[0], top_k=4)
        assert src.shape == (len(St[0]), 4)
        assert_allclose(raw, h.train_app_[src].mean(axis=1))
        # the best of the k is the thesis choice
        h.average = 1
        _, best = h.trellis_path(St[0])
        assert_array_equal(src[:, 0], best)
    finally:
        h.average = 1


def test_average_beats_baseline_and_round_trips(world, tmp_path):
    A, S, At, St, h = world
    h2 = HMCM.from_arrays(h.to_arrays())
    h2.average = 5
    preds = [h2.predict(s) for s in St]
    rmse, base, corr = scores(preds, At, A)
    assert rmse < 0.85 * base and corr > 0.55
    write_npz(tmp_path / "h.npz", h2.to_arrays())
    h3 = HMCM.from_arrays(read_npz(tmp_path / "h.npz"))
    assert h3.average == 5
    assert_array_equal(h3.predict(St[0]), h2.predict(St[0]))
    # model files written before the option existed load with the thesis default
    arrays = h.to_arrays()
    del arrays["hp_average"]
    assert HMCM.from_arrays(arrays).average == 1


def test_gaussian_smooth_hand_values():
    from hierface.synthesis.smoothing import gaussian_smooth

    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0])
    w1 = np.exp(-0.5 / 0.25)  # sigma = 0.5: k = +-1 -> exp(-1/(2*0.25)); h = ceil(1.5) = 2
    w2 = np.exp(-4 / 0.5)
    y = gaussian_smooth(x, sigma=0.5)
    assert y[2] == pytest.approx(1 / (1 + 2 * w1 + 2 * w2))
    assert y[1] == pytest.approx(w1 / (1 + 2 * w1 + w2))  # k = -2 falls off the start
    # frame 0: taps k = 0, 1, 2 only (truncated, renormalised)
    assert y[0] == pytest.approx(w2 / (1 + w1 + w2))
    assert_array_equal(gaussian_smooth(x, sigma=0.0), x)
    # a constant or a straight line (away from the ends) is unchanged
    t = np.stack([np.full(40, 3.0), np.arange(40.0)], axis=1)
    z = gaussian_smooth(t, sigma=2.0)
    assert_allclose(z[:, 0], 3.0)
    assert_allclose(z[6:-6, 1], t[6:-6, 1])
    with pytest.raises(ValueError):
        gaussian_smooth(x, sigma=-1.0)


def test_gaussian_postprocess_option(world):
    from hierface.synthesis.smoothing import gaussian_smooth

    A, S, At, St, h = world
    h2 = HMCM.from_arrays(h.to_arrays())
    h2.postprocess, h2.smooth_sigma = "gaussian", 1.5
    assert_allclose(h2.predict(St[0]), gaussian_smooth(h.predict(St[0], postprocess=False), sigma=1.5))
    h3 = HMCM.from_arrays(h2.to_arrays())
    assert (h3.postprocess, h3.smooth_sigma) == ("gaussian", 1.5)
    rmse, base, corr = scores([h2.predict(s) for s in St], At, A)
    assert rmse < 0.85 * base and corr > 0.55
