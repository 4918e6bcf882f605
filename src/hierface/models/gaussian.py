"""Gaussian building blocks shared by the mixture and hidden Markov models of :mod:`hierface.synthesis`.

* :class:`EnergyPCA` -- the "appearance energy" reduction of thesis Sec. 5.2.2:
  data projected onto the fewest principal axes holding a given fraction of
  their total variance;
* :func:`mahalanobis_sq` / :func:`mahalanobis_assign` -- squared Mahalanobis
  distances to a set of Gaussians and the strict minimum-distance assignment
  (5.3) (no priors, no log-determinant);
* :func:`floor_covs` / :func:`regularise_covs` -- covariance flooring and ridge.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from hierface.io.model_arrays import check_model_array, scalar

__all__ = ["EnergyPCA", "mahalanobis_sq", "mahalanobis_assign", "floor_covs", "regularise_covs"]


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
    k = means.shape[0]
    out = np.empty((X.shape[0], k))
    for j in range(k):
        L = np.linalg.cholesky(covs[j])
        # solve L y = (x - mu)^T  ->  |y|^2
        y = _solve_lower(L, (X - means[j]).T)
        out[:, j] = np.einsum("ij,ij->j", y, y)
    return out


def _solve_lower(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    from scipy.linalg import solve_triangular

    return solve_triangular(L, B, lower=True, check_finite=False)


def mahalanobis_assign(X: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Strict cluster assignment (5.3): the index of the nearest Gaussian by Mahalanobis distance.

    Ties go to the lowest index. Mixture weights and log-determinants are *not*
    used (the thesis classifies by distance only).

    Returns
    -------
    ndarray (N,) of int64
    """
    return np.argmin(mahalanobis_sq(X, means, covs), axis=1).astype(np.int64)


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
