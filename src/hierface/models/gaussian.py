"""Gaussian building blocks shared by the mixture and hidden Markov models of :mod:`hierface.synthesis`.

* :class:`EnergyPCA` -- the "appearance energy" reduction of thesis Sec. 5.2.2:
  data projected onto the fewest principal axes holding a given fraction of
  their total variance;
* :func:`mahalanobis_sq` / :func:`mahalanobis_assign` -- squared Mahalanobis
  distances to a set of Gaussians and the strict minimum-distance assignment
  (5.3) (no priors, no log-determinant);
* :func:`floor_covs` / :func:`regularise_covs` -- covariance flooring and ridge;
* :func:`precision_cholesky`, :func:`log_gaussian_densities`, :func:`weighted_moments`,
  :func:`weighted_covariances`, :func:`logsumexp_rows` -- the E- and M-step kernels of
  full-covariance mixtures and HMMs, vectorised over all Gaussians at once (one batched
  matrix product per block of rows instead of a Python loop over the components).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from hierface.io.model_arrays import check_model_array, scalar

__all__ = ["EnergyPCA", "mahalanobis_sq", "mahalanobis_assign", "floor_covs", "regularise_covs",
           "precision_cholesky", "log_gaussian_densities", "weighted_moments", "weighted_covariances",
           "covariances_from_moments", "label_moments",
           "logsumexp_rows"]

#: elements of the (k, rows, d) temporary of the batched kernels (about 32 MB of float64)
_BLOCK_ELEMENTS = 1 << 22
#: Rows per block where a whole-corpus ``(N, k)`` array (distances, responsibilities, one-hot weights) is
#: replaced by blocks of it: 16384 rows x 120 Gaussians is 15 MB of float64
ROW_BLOCK = 16384


# ----------------------------------------------------------------------------
# PCA to an energy fraction
# ----------------------------------------------------------------------------
class EnergyPCA:
    """PCA keeping the fewest axes whose variances hold ``energy`` of the total.

    Parameters
    ----------
    energy : float
        Fraction of the total variance to keep, in (0, 1]. ``1.0`` keeps every
        axis with non-zero variance.

    Attributes
    ----------
    mean_ : ndarray (D,)
    components_ : ndarray (k, D)
        Orthonormal rows, by decreasing variance.
    eigenvalues_ : ndarray (k,)
        Variances along the kept axes (divided by N).
    energy_kept_ : float
        Fraction of the total variance actually kept.
    """

    def __init__(self, *, energy: float = 0.65) -> None:
        self.energy = energy

    def fit(self, X: np.ndarray) -> EnergyPCA:
        """Fit on ``X`` (N, D); returns self."""
        if not 0.0 < self.energy <= 1.0:
            raise ValueError(f"energy must be in (0, 1], got {self.energy}")
        X = np.asarray(X, dtype=np.float64)
        self.mean_ = X.mean(axis=0)
        Xc = X - self.mean_
        _, s, vt = np.linalg.svd(Xc, full_matrices=False)
        ev = s**2 / X.shape[0]
        total = ev.sum()
        if total <= 0:
            k = 1
        else:
            cum = np.cumsum(ev) / total
            k = int(np.searchsorted(cum, self.energy - 1e-12) + 1)
            k = min(k, int(np.sum(ev > total * 1e-12)) or 1)
        # deterministic sign: largest-magnitude loading of each axis positive
        comps = vt[:k].copy()
        idx = np.argmax(np.abs(comps), axis=1)
        comps *= np.sign(comps[np.arange(k), idx])[:, None]
        self.components_ = comps
        self.eigenvalues_ = ev[:k]
        self.energy_kept_ = float(ev[:k].sum() / total) if total > 0 else 1.0
        return self

    @property
    def n_components(self) -> int:
        """Number of kept axes."""
        return int(self.components_.shape[0])

    def transform(self, X: np.ndarray) -> np.ndarray:
        """Project ``X`` (N, D) to (N, k)."""
        return (np.asarray(X, dtype=np.float64) - self.mean_) @ self.components_.T

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """Arrays for :func:`hierface.io.files.write_npz`."""
        return {
            f"{prefix}energy": np.asarray(float(self.energy)),
            f"{prefix}mean": self.mean_,
            f"{prefix}components": self.components_,
            f"{prefix}eigenvalues": self.eigenvalues_,
            f"{prefix}energy_kept": np.asarray(self.energy_kept_),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str = "", *, source: str = "") -> EnergyPCA:
        """Rebuild from :meth:`to_arrays` output, checking shapes."""
        obj = cls(energy=float(scalar(arrays, f"{prefix}energy", source=source)))
        obj.mean_ = check_model_array(arrays, f"{prefix}mean", (None,), source=source).astype(np.float64)
        D = obj.mean_.shape[0]
        obj.components_ = check_model_array(arrays, f"{prefix}components", (None, D), source=source).astype(
            np.float64
        )
        k = obj.components_.shape[0]
        obj.eigenvalues_ = check_model_array(arrays, f"{prefix}eigenvalues", (k,), source=source).astype(np.float64)
        obj.energy_kept_ = float(scalar(arrays, f"{prefix}energy_kept", source=source))
        return obj


# ----------------------------------------------------------------------------
# Mahalanobis distances (5.3)
# ----------------------------------------------------------------------------
def mahalanobis_sq(X: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances of every row of ``X`` to every Gaussian.

    ``D[n, j] = (x_n - mu_j)^T S_j^{-1} (x_n - mu_j)`` -- the bracket of (5.3).

    Parameters
    ----------
    X : ndarray (N, d)
    means : ndarray (k, d)
    covs : ndarray (k, d, d)
        Symmetric positive-definite covariances.

    Returns
    -------
    ndarray (N, k)
    """
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    means = np.atleast_2d(np.asarray(means, dtype=np.float64))
    covs = np.asarray(covs, dtype=np.float64)
    if covs.ndim == 2:
        covs = covs[None]
    return _quadratic_forms(X, means, precision_cholesky(covs))


def precision_cholesky(covs: np.ndarray) -> np.ndarray:
    """(k, d, d) lower factors ``P_j`` with ``S_j^{-1} = P_j P_j^T`` (scikit-learn's ``precisions_cholesky_``).

    ``(x - mu_j)^T P_j`` has squared norm ``(x - mu_j)^T S_j^{-1} (x - mu_j)``.

    Raises
    ------
    numpy.linalg.LinAlgError
        If a covariance is not positive definite.
    """
    L = np.linalg.cholesky(np.asarray(covs, dtype=np.float64))
    return np.swapaxes(np.linalg.inv(L), -1, -2)


def _quadratic_forms(X: np.ndarray, means: np.ndarray, prec_chol: np.ndarray) -> np.ndarray:
    """(N, k) ``(x_n - mu_j)^T Q_j (x_n - mu_j)`` with ``Q_j = P_j P_j^T``, for all rows and Gaussians.

    Expanded as ``x^T Q x - 2 (Q mu)^T x + mu^T Q mu``: one matrix product of the rows' features
    ``[x_a x_b (a <= b), x, 1]`` with the Gaussians' coefficients. For the centred, standardised
    parameters this is used on, the cancellation is far below the distances' own round-off.
    """
    N, d = X.shape
    Q = np.matmul(prec_chol, np.swapaxes(prec_chol, 1, 2))
    ia, ib = np.triu_indices(d)
    Qmu = np.einsum("kab,kb->ka", Q, means)
    coef = np.concatenate([(Q[:, ia, ib] * np.where(ia == ib, 1.0, 2.0)).T, -2.0 * Qmu.T,
                           np.einsum("ka,ka->k", means, Qmu)[None, :]], axis=0)  # (n_features, k)
    out = np.empty((N, means.shape[0]))
    step = max(1, _BLOCK_ELEMENTS // max(coef.shape[0], 1))
    for s in range(0, N, step):
        Xb = X[s:s + step]
        feats = np.concatenate([Xb[:, ia] * Xb[:, ib], Xb, np.ones((Xb.shape[0], 1))], axis=1)
        np.matmul(feats, coef, out=out[s:s + step])
    return np.maximum(out, 0.0, out=out)


def log_gaussian_densities(X: np.ndarray, means: np.ndarray, prec_chol: np.ndarray) -> np.ndarray:
    """(N, k) ``log N(x_n; mu_j, S_j)`` given the precision factors of :func:`precision_cholesky`."""
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    d = X.shape[1]
    half_logdet = np.log(np.diagonal(prec_chol, axis1=-2, axis2=-1)).sum(axis=1)
    return -0.5 * (d * np.log(2.0 * np.pi) + _quadratic_forms(X, means, prec_chol)) + half_logdet


def logsumexp_rows(A: np.ndarray) -> np.ndarray:
    """``log sum_j exp(A[n, j])`` per row, stable (rows of only ``-inf`` give ``-inf``)."""
    m = np.max(A, axis=1)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return m + np.log(np.exp(A - m[:, None]).sum(axis=1))


def weighted_moments(X: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zeroth, first and second moments of the rows of ``X`` (N, d) under weights ``R`` (N, k).

    Returns ``sum_n R[n, j]`` (k,), ``sum_n R[n, j] x_n`` (k, d) and ``sum_n R[n, j] x_n x_n^T``
    (k, d, d), the last as one matrix product of ``R^T`` with the rows' outer products (in blocks).
    """
    X = np.asarray(X, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    N, d = X.shape
    k = R.shape[1]
    sxx = np.zeros((k, d * d))
    step = max(1, _BLOCK_ELEMENTS // max(d * d, 1))
    for s in range(0, N, step):
        Xb = X[s:s + step]
        sxx += R[s:s + step].T @ (Xb[:, :, None] * Xb[:, None, :]).reshape(Xb.shape[0], d * d)
    return R.sum(axis=0), R.T @ X, sxx.reshape(k, d, d)


def weighted_covariances(X: np.ndarray, R: np.ndarray, *, mass_eps: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-column weighted means and (biased) covariances of the rows of ``X`` under weights ``R``.

    ``mass = sum_n R[n, j] + mass_eps``; ``mu_j = sum_n R[n, j] x_n / mass_j``;
    ``S_j = sum_n R[n, j] (x_n - mu_j)(x_n - mu_j)^T / mass_j``, expanded into the moments of
    :func:`weighted_moments` (exact algebra; ``X`` should be roughly centred, as appearance and
    speech parameters are, so that no large squared means cancel). Columns of zero mass need
    ``mass_eps > 0`` (their mean and covariance are then 0).

    Returns
    -------
    mass (k,), means (k, d), covs (k, d, d)
    """
    return covariances_from_moments(*weighted_moments(X, R), mass_eps=mass_eps)


def covariances_from_moments(r: np.ndarray, sx: np.ndarray, sxx: np.ndarray, *,
                             mass_eps: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`weighted_covariances` from moments already summed (:func:`weighted_moments` of the whole data,
    or the sum of its blocks' moments, as :func:`label_moments` and the blocked E-steps give them)."""
    mass = r + mass_eps
    safe = np.where(mass > 0, mass, 1.0)
    mu = sx / safe[:, None]
    outer = mu[:, :, None] * sx[:, None, :]
    covs = sxx - outer - np.swapaxes(outer, 1, 2) + r[:, None, None] * (mu[:, :, None] * mu[:, None, :])
    covs /= safe[:, None, None]
    return mass, mu, 0.5 * (covs + np.swapaxes(covs, 1, 2))


def label_moments(X: np.ndarray, labels: np.ndarray, k: int, *, rows: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`weighted_moments` of ``X`` under the one-hot weights of ``labels`` (N,) in ``0 .. k-1``, the
    one-hot matrix built a block of ``rows`` rows at a time (default :data:`ROW_BLOCK`), never ``(N, k)``."""
    X = np.asarray(X, dtype=np.float64)
    labels = np.asarray(labels)
    step = ROW_BLOCK if rows is None else max(1, int(rows))
    d = X.shape[1]
    r, sx, sxx = np.zeros(k), np.zeros((k, d)), np.zeros((k, d, d))
    for s in range(0, X.shape[0], step):
        lab = labels[s:s + step]
        onehot = np.zeros((lab.size, k))
        onehot[np.arange(lab.size), lab] = 1.0
        rb, sxb, sxxb = weighted_moments(X[s:s + step], onehot)
        r += rb
        sx += sxb
        sxx += sxxb
    return r, sx, sxx


def mahalanobis_assign(X: np.ndarray, means: np.ndarray, covs: np.ndarray, *, rows: int | None = None) -> np.ndarray:
    """Strict cluster assignment (5.3): the index of the nearest Gaussian by Mahalanobis distance.

    Ties go to the lowest index. Mixture weights and log-determinants are *not*
    used (the thesis classifies by distance only). The distances are computed a block of ``rows`` rows
    at a time (default :data:`ROW_BLOCK`; the same result as all at once), so an hour of 50 Hz frames
    never holds its ``(N, k)`` distance matrix.

    Returns
    -------
    ndarray (N,) of int64
    """
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    means = np.atleast_2d(np.asarray(means, dtype=np.float64))
    covs = np.asarray(covs, dtype=np.float64)
    prec = precision_cholesky(covs if covs.ndim == 3 else covs[None])
    step = ROW_BLOCK if rows is None else max(1, int(rows))
    out = np.empty(X.shape[0], np.int64)
    for s in range(0, X.shape[0], step):
        out[s:s + step] = np.argmin(_quadratic_forms(X[s:s + step], means, prec), axis=1)
    return out


def floor_covs(covs: np.ndarray, floor: float) -> np.ndarray:
    """Symmetrise (k, d, d) covariances and raise every eigenvalue to at least ``floor``."""
    covs = 0.5 * (covs + np.swapaxes(covs, -1, -2))
    w, v = np.linalg.eigh(covs)
    w = np.maximum(w, floor)
    out = np.einsum("...ij,...j,...kj->...ik", v, w, v)
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def regularise_covs(covs: np.ndarray, reg: float) -> np.ndarray:
    """Add ``reg`` to the diagonal of every (d, d) covariance and symmetrise."""
    covs = 0.5 * (covs + np.swapaxes(covs, -1, -2))
    d = covs.shape[-1]
    return covs + reg * np.eye(d)
