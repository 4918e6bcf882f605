"""Gaussian mixture model of appearance parameters (thesis Sec. 5.2).

:class:`GMM` -- a full-covariance Gaussian mixture (5.1)/(5.2) fitted by EM,
initialised by 10 iterations of k-means, seeded. It is shared by the SAM
(:mod:`.sam`) and the HMCM (:mod:`.hmcm`); the energy PCA and Mahalanobis
pieces they also share live in :mod:`hierface.models.gaussian`, the track
checks in :mod:`hierface.models.tracks`, and the trial search for the number of
clusters (Sec. 5.2.2) in :mod:`.selectk`.

Input tracks are lists of ``(T_i, d)`` float64 arrays (one per observation, at
50 Hz); they are concatenated for every frame-level statistic.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np

from hierface.io.model_arrays import check_model_array, scalar
from hierface.models.gaussian import (ROW_BLOCK, covariances_from_moments, label_moments, log_gaussian_densities,
                                      logsumexp_rows, mahalanobis_assign, mahalanobis_sq, precision_cholesky,
                                      regularise_covs, weighted_moments)
from hierface.models.tracks import TrackError

log = logging.getLogger(__name__)

__all__ = ["GMM"]


def _e_step(Xc: np.ndarray, means: np.ndarray, prec_chol: np.ndarray, weights: np.ndarray, *,
            moments: bool = True, rows: int | None = None):
    """One E-step a block of rows at a time: the summed log-likelihood ``sum_n log p(x_n)`` and (with
    ``moments``) the responsibilities' moments ``(sum_n r_nj, sum_n r_nj x_n, sum_n r_nj x_n x_n^T)``.

    Each block's ``(rows, k)`` log-densities and responsibilities are let go before the next, so an hour
    of 50 Hz frames never holds an ``(N, k)`` array (120 clusters: 0.9 KB per frame each)."""
    N, d = Xc.shape
    k = means.shape[0]
    step = ROW_BLOCK if rows is None else max(1, int(rows))
    log_w = np.log(weights)
    total = 0.0
    r, sx, sxx = np.zeros(k), np.zeros((k, d)), np.zeros((k, d, d))
    for s in range(0, N, step):
        Xb = Xc[s:s + step]
        wlp = log_gaussian_densities(Xb, means, prec_chol) + log_w
        norm = logsumexp_rows(wlp)
        total += float(norm.sum())
        if moments:
            rb, sxb, sxxb = weighted_moments(Xb, np.exp(wlp - norm[:, None]))
            r += rb
            sx += sxb
            sxx += sxxb
    return total, ((r, sx, sxx) if moments else None)


# ----------------------------------------------------------------------------
# GMM (5.1), (5.2)
# ----------------------------------------------------------------------------
class GMM:
    """Full-covariance Gaussian mixture fitted by EM with a short k-means start (Sec. 5.2.1).

    Parameters
    ----------
    n_components : int
        Number of Gaussians ``k`` (thesis: 120).
    kmeans_iter : int
        Iterations of k-means (k-means++ seeding, one run) used to place the
        initial centres (thesis: 10). Initial weights and covariances are the
        k-means cluster proportions and covariances.
    max_iter, tol : int, float
        EM stopping rule (scikit-learn ``GaussianMixture`` semantics: change of
        the mean per-sample log-likelihood below ``tol``).
    reg_covar : float
        Ridge added to every covariance diagonal, *relative* to the mean
        per-dimension variance of the data (so it is unit-free). Keeps
        clusters with very few members invertible.
    random_state : int
        Seed of the k-means start; the same seed gives the same model.

    Attributes
    ----------
    weights_ : ndarray (k,)
    means_ : ndarray (k, d)
    covariances_ : ndarray (k, d, d)
    nll_ : float
        Negative total log-likelihood of the training data under the model.
    converged_ : bool
    n_iter_ : int
    """

    def __init__(
        self,
        n_components: int = 120,
        *,
        kmeans_iter: int = 10,
        max_iter: int = 100,
        tol: float = 1e-3,
        reg_covar: float = 1e-4,
        random_state: int = 0,
    ) -> None:
        self.n_components = n_components
        self.kmeans_iter = kmeans_iter
        self.max_iter = max_iter
        self.tol = tol
        self.reg_covar = reg_covar
        self.random_state = random_state

    def fit(self, X: np.ndarray) -> GMM:
        """Fit the mixture on ``X`` (N, d); returns self.

        EM as scikit-learn's ``GaussianMixture`` runs it (same start, updates, ridge and stopping
        rule), with the E- and M-steps vectorised over the components
        (:func:`~hierface.models.gaussian.log_gaussian_densities`,
        :func:`~hierface.models.gaussian.weighted_covariances`).
        """
        from sklearn.cluster import KMeans

        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2:
            raise TrackError(f"GMM.fit expects (N, d) data, got shape {X.shape}")
        N, d = X.shape
        k = int(self.n_components)
        if k < 1 or N < k:
            raise TrackError(
                f"cannot fit {k} Gaussians to {N} frames; use fewer clusters or more training data"
            )
        reg = float(self.reg_covar) * max(float(X.var(axis=0).mean()), 1e-300)
        km = KMeans(
            n_clusters=k, init="k-means++", n_init=1, max_iter=int(self.kmeans_iter), random_state=self.random_state
        )
        labels = km.fit_predict(X)
        shift = X.mean(axis=0)  # EM runs on centred data (no large squared means cancel); means shifted back
        Xc = X - shift
        counts, means, covs = covariances_from_moments(*label_moments(Xc, labels, k))
        covs[counts <= 1] = 0.0  # a singleton or empty k-means cluster starts from the ridge alone
        covs = regularise_covs(covs, reg)
        weights = np.maximum(counts, 1e-3)
        weights /= weights.sum()
        means = np.asarray(km.cluster_centers_, dtype=np.float64) - shift
        precisions = np.linalg.inv(covs)
        precisions = 0.5 * (precisions + np.swapaxes(precisions, 1, 2))
        prec_chol = np.linalg.cholesky(precisions)
        lower, converged, n_iter = -np.inf, False, 0
        eye = np.eye(d)
        for n_iter in range(1, int(self.max_iter) + 1):
            prev = lower
            total, moments = _e_step(Xc, means, prec_chol, weights)
            lower = total / N
            nk, means, covs = covariances_from_moments(*moments, mass_eps=10 * np.finfo(np.float64).eps)
            covs += reg * eye
            weights = nk / nk.sum()
            try:
                prec_chol = precision_cholesky(covs)
            except np.linalg.LinAlgError:
                raise TrackError(f"GMM(k={k}): a component's covariance became singular; use fewer clusters "
                                 "or more training data") from None
            if abs(lower - prev) < self.tol:
                converged = True
                break
        self.weights_ = weights
        self.means_ = means + shift
        self.covariances_ = covs
        self.converged_ = converged
        self.n_iter_ = n_iter
        self.nll_ = -_e_step(Xc, means, prec_chol, weights, moments=False)[0]
        if not self.converged_:
            log.info("GMM(k=%d) did not converge in %d EM iterations", k, self.max_iter)
        return self

    def score_samples(self, X: np.ndarray) -> np.ndarray:
        """Log density log p(c) of (5.1) for each row of ``X``."""
        from scipy.special import logsumexp

        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        d = X.shape[1]
        m2 = mahalanobis_sq(X, self.means_, self.covariances_)
        logdet = np.array([np.linalg.slogdet(c)[1] for c in self.covariances_])
        logn = -0.5 * (m2 + logdet + d * np.log(2 * np.pi))
        return logsumexp(logn + np.log(self.weights_), axis=1)

    def nll(self, X: np.ndarray) -> float:
        """Negative total log-likelihood of ``X``."""
        return float(-self.score_samples(X).sum())

    def assign(self, X: np.ndarray) -> np.ndarray:
        """Strict minimum-Mahalanobis assignment (5.3) of the rows of ``X``."""
        return mahalanobis_assign(X, self.means_, self.covariances_)

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """Arrays for :func:`hierface.io.files.write_npz`."""
        return {
            f"{prefix}weights": self.weights_,
            f"{prefix}means": self.means_,
            f"{prefix}covariances": self.covariances_,
            f"{prefix}nll": np.asarray(self.nll_),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str = "", *, source: str = "") -> GMM:
        """Rebuild a fitted mixture from :meth:`to_arrays` output (shapes checked)."""
        w = check_model_array(arrays, f"{prefix}weights", (None,), source=source)
        k = w.shape[0]
        m = check_model_array(arrays, f"{prefix}means", (k, None), source=source)
        d = m.shape[1]
        c = check_model_array(arrays, f"{prefix}covariances", (k, d, d), source=source)
        obj = cls(n_components=k)
        obj.weights_ = w.astype(np.float64)
        obj.means_ = m.astype(np.float64)
        obj.covariances_ = c.astype(np.float64)
        obj.nll_ = float(scalar(arrays, f"{prefix}nll", source=source))
        obj.converged_ = True
        obj.n_iter_ = 0
        return obj
