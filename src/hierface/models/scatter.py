"""Exact PCA of a stream of chunks by summing their scatter matrices (for low-dimensional data).

For data of dimension ``D`` up to a few thousand, the ``D x D`` scatter matrix is small (2048
pixels: 32 MB), so a stream of chunks can be reduced *exactly*: each chunk gives its count, mean
and centred scatter ``S = G^T G``, and two partial sums combine by the pairwise update of Chan,
Golub & LeVeque (1979), the same algebra as the merged scatter of eigenspace addition (thesis
App. A.1.2, eq. for ``S_z``) without any truncation::

    N_z = N_x + N_y,   mu_z = mu_x + (N_y / N_z) (mu_y - mu_x),
    S_z = S_x + S_y + (N_x N_y / N_z) (mu_y - mu_x)(mu_y - mu_x)^T

One eigendecomposition of the final ``S`` gives the PCA (:meth:`ScatterSum.to_pca`). Per chunk
of ``n`` rows this costs ``n D^2`` (one product) instead of a chunk PCA and an eigenspace merge,
and the result is the batch PCA of all rows (the eigenspace merges lose each truncated model's
remaining variance, Hall et al. 2000). It is used by training for the nodes whose textures have
at most :data:`EXACT_MAX_DIM` pixels (the eyes, the mouth and the eyebrows of model1).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from hierface.errors import ModelFileError
from hierface.models.pca import (ABS_RTOL, PCAModel, _fix_signs, _keep_nonnegligible, n_components_for_energy,
                                 require_array)

__all__ = ["ScatterSum", "EXACT_MAX_DIM"]

#: dimensions up to which training sums scatter matrices instead of merging eigenspaces: the final
#: ``D x D`` eigendecomposition (~2 s of one core at 2048) stays cheaper than ``chunks - 1`` merges of
#: two 800-component models, and the matrix (32 MB) is small next to the textures of a chunk.
EXACT_MAX_DIM = 2048


class ScatterSum:
    """Count, mean and centred scatter ``sum (x - mean)(x - mean)^T`` of the rows seen so far.

    Parameters
    ----------
    n : int
        Number of rows.
    mean : (D,) array
    scatter : (D, D) symmetric array
    """

    def __init__(self, n: int, mean: np.ndarray, scatter: np.ndarray) -> None:
        self.n = int(n)
        self.mean = np.asarray(mean, dtype=np.float64)
        self.scatter = np.asarray(scatter, dtype=np.float64)
        d = self.mean.size
        if self.scatter.shape != (d, d):
            raise ValueError(f"scatter has shape {self.scatter.shape}, expected ({d}, {d})")

    def __sizeof__(self) -> int:
        """Bytes held, arrays included (what ``sys.getsizeof`` and Dask's memory accounting see)."""
        return object.__sizeof__(self) + self.mean.nbytes + self.scatter.nbytes

    @classmethod
    def from_rows(cls, X: np.ndarray) -> "ScatterSum":
        """The partial sum of one chunk of rows ``(n, D)`` (converted to float64)."""
        G = np.array(X, dtype=np.float64)  # our own copy, centred in place
        if G.ndim != 2 or G.shape[0] == 0:
            raise ValueError(f"expected a non-empty (n, D) chunk, got shape {G.shape}")
        mean = G.mean(axis=0)
        G -= mean
        return cls(G.shape[0], mean, G.T @ G)

    @property
    def dim(self) -> int:
        """Dimension ``D`` of the rows."""
        return int(self.mean.size)

    def merge(self, other: "ScatterSum") -> "ScatterSum":
        """The partial sum of both sets of rows (exact; ``self`` and ``other`` are not changed)."""
        if other.dim != self.dim:
            raise ValueError(f"cannot merge scatter sums of dimension {self.dim} and {other.dim}")
        n = self.n + other.n
        delta = other.mean - self.mean
        S = self.scatter + other.scatter
        S += (self.n * other.n / n) * np.outer(delta, delta)
        return ScatterSum(n, self.mean + (other.n / n) * delta, S)

    def to_pca(self, *, energy: float | None = None, n_components: int | None = None) -> PCAModel:
        """The PCA of the rows: eigenvectors of the scatter, truncated like :meth:`PCAModel.merge` truncates.

        Components below the round-off floor (:data:`~hierface.models.pca.ABS_RTOL` of the rows' raw
        energy, :data:`~hierface.models.pca.NEGLIGIBLE_RTOL` of the largest) are dropped; ``energy`` and
        ``n_components`` then truncate against the full variance, which ``total_variance_`` keeps.
        """
        if self.n < 2:
            return PCAModel(self.mean.copy(), np.zeros((0, self.dim)), np.zeros(0), self.n, total_variance=0.0)
        S = 0.5 * (self.scatter + self.scatter.T)
        total_scatter = float(np.trace(S))
        w, E = np.linalg.eigh(S)
        w, E = w[::-1], E[:, ::-1]
        k = _keep_nonnegligible(w, ABS_RTOL * (total_scatter + self.n * float(self.mean @ self.mean)))
        if energy is not None and k:
            k = min(k, n_components_for_energy(w[:k], energy, total_scatter))
        if n_components is not None:
            k = min(k, max(0, int(n_components)))
        comps = _fix_signs(np.ascontiguousarray(E[:, :k].T))
        return PCAModel(self.mean.copy(), comps, w[:k] / (self.n - 1), self.n,
                        total_variance=total_scatter / (self.n - 1))

    # ------------------------------------------------------------------ files

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Named arrays (``n_samples``, ``mean``, ``scatter``) for :func:`hierface.io.files.write_npz`."""
        return {"n_samples": np.asarray(self.n, dtype=np.int64), "mean": self.mean, "scatter": self.scatter}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], *, source: str = "") -> "ScatterSum":
        """Rebuild a partial sum from :meth:`to_arrays` output, checking every shape.

        Raises
        ------
        ModelFileError
            If an array is missing, of the wrong shape, or not finite.
        """
        mean = require_array(arrays, "mean", (None,), source=source)
        d = mean.shape[0]
        scatter = require_array(arrays, "scatter", (d, d), source=source)
        n = require_array(arrays, "n_samples", (), source=source, dtype_kind="iu")
        if int(n) < 1:
            raise ModelFileError(f"{source or 'scatter arrays'}: array 'n_samples' is {int(n)}; the file is corrupt")
        return cls(int(n), mean, scatter)

    def __repr__(self) -> str:
        return f"ScatterSum(D={self.dim}, n={self.n})"
