"""The vectorised EM kernels against the libraries they replace: scikit-learn's GaussianMixture and
hmmlearn's GaussianHMM (same start, same updates; results equal to round-off)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hierface.models.gaussian import (log_gaussian_densities, logsumexp_rows, mahalanobis_sq, precision_cholesky,
                                      weighted_covariances, weighted_moments)
from hierface.synthesis.gaussian_hmm import BatchedGaussianHMM
from hierface.synthesis.gmm import GMM


def _gaussians(seed=0, k=4, d=3):
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(k, d)) * 3
    A = rng.normal(size=(k, d, d))
    covs = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(d)
    return rng, means, covs


def test_log_densities_match_scipy():
    from scipy.stats import multivariate_normal

    rng, means, covs = _gaussians()
    X = rng.normal(size=(50, 3)) * 2
    got = log_gaussian_densities(X, means, precision_cholesky(covs))
    want = np.column_stack([multivariate_normal(m, c).logpdf(X) for m, c in zip(means, covs)])
    assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    # the squared distances by hand for one Gaussian
    d = X - means[1]
    assert_allclose(mahalanobis_sq(X, means, covs)[:, 1], np.einsum("ni,ij,nj->n", d, np.linalg.inv(covs[1]), d),
                    rtol=1e-10)


def test_weighted_moments_and_covariances_by_hand():
    X = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, -1.0]])
    R = np.array([[1.0, 0.0], [1.0, 0.5], [0.0, 0.5]])
    mass, sx, sxx = weighted_moments(X, R)
    assert_allclose(mass, [2.0, 1.0])
    assert_allclose(sx, [[2.0, 4.0], [3.0, 1.0]])
    assert_allclose(sxx[0], np.outer(X[0], X[0]) + np.outer(X[1], X[1]))
    m, mu, covs = weighted_covariances(X, R)
    assert_allclose(mu[1], [3.0, 1.0])
    assert_allclose(covs[1], np.cov(X[1:].T, bias=True), atol=1e-12)
    assert_allclose(logsumexp_rows(np.log(R + 1e-300)), np.log(R.sum(axis=1)))


def test_gmm_equals_scikit_learn_from_the_same_start():
    from sklearn.cluster import KMeans
    from sklearn.mixture import GaussianMixture

    rng = np.random.default_rng(2)
    X = np.concatenate([rng.normal(size=(200, 3)) * s + c for s, c in ((0.5, 0), (1.0, 4), (0.3, -3))])
    X = X @ rng.normal(size=(3, 3))
    g = GMM(5, random_state=1).fit(X)
    # the same start as GMM.fit, handed to scikit-learn
    labels = KMeans(n_clusters=5, init="k-means++", n_init=1, max_iter=10, random_state=1).fit_predict(X)
    km = KMeans(n_clusters=5, init="k-means++", n_init=1, max_iter=10, random_state=1).fit(X)
    reg = 1e-4 * X.var(axis=0).mean()
    covs = np.array([np.cov(X[labels == j].T, bias=True) for j in range(5)]) + reg * np.eye(3)
    w = np.bincount(labels, minlength=5) / len(X)
    gm = GaussianMixture(5, covariance_type="full", tol=1e-3, reg_covar=reg, max_iter=100, weights_init=w,
                         means_init=km.cluster_centers_, precisions_init=np.linalg.inv(covs)).fit(X)
    assert g.n_iter_ == gm.n_iter_
    assert_allclose(g.means_, gm.means_, atol=1e-8)
    assert_allclose(g.covariances_, gm.covariances_, atol=1e-8)
    assert_allclose(g.weights_, gm.weights_, atol=1e-10)
    assert_allclose(g.nll_, -gm.score(X) * len(X), rtol=1e-10)


@pytest.mark.parametrize("lengths", [[30, 7, 1, 19, 30, 2], [86]])
def test_batched_hmm_equals_hmmlearn(lengths):
    from hmmlearn.hmm import GaussianHMM

    rng = np.random.default_rng(0)
    X = rng.normal(size=(sum(lengths), 3))
    X[:40] += 3
    kw = dict(n_components=4, covariance_type="full", implementation="scaling", random_state=0, n_iter=3,
              covars_prior=1e-3 * np.eye(3), covars_weight=4, tol=0.0)
    a = GaussianHMM(**kw).fit(X, lengths)
    b = BatchedGaussianHMM(**kw).fit(X, lengths)
    for attr in ("startprob_", "transmat_", "means_", "covars_"):
        assert_allclose(getattr(b, attr), getattr(a, attr), atol=1e-10)
    sa, la = a._do_estep(X, lengths)
    sb, lb = b._do_estep(X, lengths)
    assert_allclose(lb, la, rtol=1e-12)
    for key in ("start", "trans", "post", "obs", "obs*obs.T"):
        assert_allclose(sb[key], sa[key], atol=1e-9)
    assert_allclose(b.predict_proba(X, lengths), a.predict_proba(X, lengths), atol=1e-12)
    assert_allclose(b.score(X, lengths), a.score(X, lengths), rtol=1e-12)


def test_batched_hmm_rejects_other_covariance_types():
    h = BatchedGaussianHMM(n_components=2, covariance_type="diag", n_iter=1)
    with pytest.raises(ValueError, match="full"):
        h.fit(np.random.default_rng(0).normal(size=(20, 2)))
