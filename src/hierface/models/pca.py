"""Principal component analysis with memory-efficient construction.

This is the PCA of thesis Sec. 4.1 (eqs 4.1-4.5) and Appendix A:

* ``method="svd"``: thin SVD of the centred data matrix (small problems).
* ``method="snapshot"``: Turk & Pentland's method (App. A.1.1, eqs A.1-A.3):
  eigenvectors ``V`` of the ``N x N`` Gram matrix ``L = G G^T`` of the centred
  data ``G`` give the eigenvectors ``G^T V`` of the ``D x D`` covariance.
  Used when ``D >= N``.
* eigenspace addition (App. A.1.2; Hall, Marshall & Martin, "Merging and
  splitting eigenspace models", PAMI 22(9), 2000): two models, each given by
  mean, eigenvectors, eigenvalues and sample count, are merged into the model
  of the union of their data without touching the data again. The merged
  subspace is spanned by both eigenbases *and* the direction between the two
  means; the merged scatter is
  ``S_z = S_x + S_y + (N_x N_y / N_z) (mu_x - mu_y)(mu_x - mu_y)^T`` (with
  ``S`` the scatter, i.e. ``(N - 1)`` times the covariance), which is exact
  when neither model has been truncated.
* App. A.1.3's strategy: build a model from chunks of at most 1000 vectors and
  fold each chunk's model into the running model (:meth:`PCAModel.fit_chunks`,
  ``PCAModel.fit(..., chunk_size=1000)``).

Conventions
-----------
``eigenvalues_`` are *variances* with the unbiased divisor ``N - 1``, as in
the thesis's covariance (4.2): ``eigenvalues_[i] = |G @ components_[i]|^2 / (N - 1)``.
``components_`` rows are orthonormal, ordered by descending eigenvalue, and the
sign of each is fixed so that its largest-magnitude entry is positive (so the
same data always gives the same model). Components whose eigenvalue is below
``NEGLIGIBLE_RTOL`` times the largest, or whose singular value is below
``1e-12`` of the raw data's Frobenius norm (``ABS_RTOL``), are dropped: they
are round-off, e.g. the ``N``-th direction of ``N`` centred samples.

Memory: a merge holds the running model, the chunk's model and the merged
basis, i.e. ``O((k + n_chunk) D)``; with ``merge_energy=None`` ``k`` grows to
the data's rank, with ``merge_energy`` it stays near the retained size. ``total_variance_`` is the trace
of the full covariance of the training data, kept even when components are
truncated, so that retained energy is always measured against the data's true
total (eq. 4.5).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Mapping

import numpy as np

from hierface.errors import ModelFileError

__all__ = ["PCAModel", "NEGLIGIBLE_RTOL", "n_components_for_energy"]

log = logging.getLogger(__name__)

#: eigenvalues at most this fraction of the largest are treated as zero.
NEGLIGIBLE_RTOL = 1e-10

_METHODS = ("auto", "svd", "snapshot")


# --------------------------------------------------------------------------------------
# array-file helpers shared by the models package
# --------------------------------------------------------------------------------------


def _fmt_shape(shape: tuple[int | None, ...]) -> str:
    inner = ", ".join("*" if s is None else str(s) for s in shape)
    if len(shape) == 1:
        inner += ","
    return f"({inner})"


def require_array(
    arrays: Mapping[str, np.ndarray],
    name: str,
    shape: tuple[int | None, ...],
    *,
    source: str,
    dtype_kind: str | None = "fiub",
) -> np.ndarray:
    """Fetch ``arrays[name]`` and check its shape, raising :class:`ModelFileError`.

    The message names the source, the array, the shape found and the shape
    expected (``*`` matches any length), e.g.
    ``"model.npz: array 'mouth.pca.components' has shape (3, 5), expected (4, 5)"``.
    """
    src = source or "model arrays"
    if name not in arrays:
        raise ModelFileError(
            f"{src}: array {name!r} is missing; the model file is incomplete or of another kind - rebuild it"
        )
    arr = np.asarray(arrays[name])
    if dtype_kind is not None and arr.dtype.kind not in dtype_kind:
        raise ModelFileError(f"{src}: array {name!r} has dtype {arr.dtype}, expected a numeric array")
    if arr.ndim != len(shape) or any(w is not None and g != w for g, w in zip(arr.shape, shape)):
        raise ModelFileError(f"{src}: array {name!r} has shape {tuple(arr.shape)}, expected {_fmt_shape(shape)}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ModelFileError(f"{src}: array {name!r} contains NaN or infinite values; the model file is corrupt")
    return arr


# --------------------------------------------------------------------------------------
# energy rule
# --------------------------------------------------------------------------------------


def n_components_for_energy(eigenvalues: np.ndarray, energy: float, total: float | None = None) -> int:
    """Smallest ``t`` with ``sum(eigenvalues[:t]) >= energy * total`` (thesis eq. 4.5).

    Parameters
    ----------
    eigenvalues : (k,) array, descending.
    energy : float in (0, 1], the fraction ``p`` of variation to retain.
    total : total variance to measure against; defaults to ``eigenvalues.sum()``.
        If the retained eigenvalues cannot reach ``energy * total`` all ``k``
        are kept.
    """
    if not (0.0 < energy <= 1.0):
        raise ValueError(f"energy must be in (0, 1], got {energy}")
    lam = np.asarray(eigenvalues, dtype=np.float64)
    if lam.size == 0:
        return 0
    tot = float(lam.sum()) if total is None else float(total)
    if tot <= 0:
        return 0
    cum = np.cumsum(lam)
    # tiny slack so energy=1.0 is not defeated by round-off in the sums
    target = energy * tot * (1.0 - 1e-12)
    t = int(np.searchsorted(cum, target, side="left")) + 1
    return min(t, lam.size)


def _fix_signs(components: np.ndarray) -> np.ndarray:
    """Flip rows so that each row's largest-magnitude entry is positive."""
    if components.size == 0:
        return components
    idx = np.argmax(np.abs(components), axis=1)
    signs = np.sign(components[np.arange(components.shape[0]), idx])
    signs[signs == 0] = 1.0
    components *= signs[:, None]  # in place: no second copy of a large basis
    return components


def _keep_nonnegligible(scatter: np.ndarray, floor: float = 0.0) -> int:
    """Count of scatter eigenvalues above ``NEGLIGIBLE_RTOL * max`` and above ``floor``."""
    if scatter.size == 0 or scatter[0] <= floor:
        return 0
    return int(np.count_nonzero((scatter > NEGLIGIBLE_RTOL * scatter[0]) & (scatter > floor)))


#: a merge solves the ``D x D`` scatter instead of the ``(k_x + k_y + 1)``-square Gram matrix when ``D`` is below
#: this fraction of the Gram's size (forming the scatter costs ``(k_x + k_y) D^2``, so only a clearly smaller
#: eigenproblem pays)
_SCATTER_BELOW = 0.8

#: absolute floor: scatter below ``ABS_RTOL * sum(x**2)`` of the raw data is round-off
#: (a singular value below 1e-12 of the data's Frobenius norm).
ABS_RTOL = 1e-24


# --------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------


class PCAModel:
    """A linear model ``x = mean_ + components_.T @ b`` (thesis eqs 4.3/4.4).

    Build one with :meth:`fit` or :meth:`fit_chunks`, or from stored arrays
    with :meth:`from_arrays`.

    Attributes
    ----------
    mean_ : (D,) float64
    components_ : (k, D) float64, orthonormal rows ordered by eigenvalue.
    eigenvalues_ : (k,) float64, descending; variances with divisor ``N - 1``.
    n_samples_ : int, number of training vectors ``N``.
    total_variance_ : float, trace of the full training covariance (divisor
        ``N - 1``), including any truncated components.
    """

    mean_: np.ndarray
    components_: np.ndarray
    eigenvalues_: np.ndarray
    n_samples_: int
    total_variance_: float

    def __init__(
        self,
        mean: np.ndarray,
        components: np.ndarray,
        eigenvalues: np.ndarray,
        n_samples: int,
        *,
        total_variance: float | None = None,
    ) -> None:
        mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        components = np.asarray(components, dtype=np.float64).reshape(-1, mean.size)
        eigenvalues = np.asarray(eigenvalues, dtype=np.float64).reshape(-1)
        if components.shape[0] != eigenvalues.size:
            raise ValueError(
                f"{components.shape[0]} components but {eigenvalues.size} eigenvalues"
            )
        self.mean_ = mean
        self.components_ = components
        self.eigenvalues_ = eigenvalues
        self.n_samples_ = int(n_samples)
        self.total_variance_ = float(eigenvalues.sum() if total_variance is None else total_variance)

    def __sizeof__(self) -> int:
        """Bytes held, arrays included (what ``sys.getsizeof`` and Dask's memory accounting see)."""
        return object.__sizeof__(self) + self.mean_.nbytes + self.components_.nbytes + self.eigenvalues_.nbytes

    # ------------------------------------------------------------------ construction

    @classmethod
    def fit(
        cls,
        X: np.ndarray,
        *,
        energy: float | None = None,
        n_components: int | None = None,
        chunk_size: int | None = None,
        method: str = "auto",
    ) -> "PCAModel":
        """Fit a PCA model to the rows of ``X``.

        Parameters
        ----------
        X : (N, D) array
            Training vectors, one per row.
        energy : float in (0, 1], optional
            Keep the fewest components whose eigenvalues sum to at least
            ``energy`` of the total variance (eq. 4.5).
        n_components : int, optional
            Keep at most this many components (applied together with
            ``energy``: the smaller count wins).
        chunk_size : int, optional
            If given and smaller than ``N``, build one model per chunk of
            ``chunk_size`` rows and merge them by eigenspace addition
            (App. A.1.3, which uses 1000). Nothing is truncated before the
            final model, so the result equals batch PCA up to round-off.
        method : {"auto", "svd", "snapshot"}
            ``"snapshot"`` is Turk & Pentland's ``N x N`` Gram method;
            ``"auto"`` uses it when ``D >= N`` and SVD otherwise.

        Returns
        -------
        PCAModel
        """
        if method not in _METHODS:
            raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
        X = _as_data(X)
        if chunk_size is not None:
            if chunk_size < 1:
                raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
            if chunk_size < X.shape[0]:
                chunks = (X[i : i + chunk_size] for i in range(0, X.shape[0], chunk_size))
                return cls.fit_chunks(chunks, energy=energy, n_components=n_components, method=method)
        model = cls._fit_batch(X, method=method)
        return model.truncate(energy=energy, n_components=n_components)

    @classmethod
    def fit_chunks(
        cls,
        chunks: Iterable[np.ndarray],
        *,
        energy: float | None = None,
        n_components: int | None = None,
        method: str = "auto",
        merge_energy: float | None = None,
    ) -> "PCAModel":
        """Build a model from an iterable of ``(n_i, D)`` chunks with bounded memory.

        Each chunk is modelled on its own (SVD or snapshot, see ``method``) and
        folded into the running model by :meth:`merge` (App. A.1.3). Only one
        chunk and the running model are in memory at a time.

        Parameters
        ----------
        chunks : iterable of (n_i, D) arrays
        energy, n_components : optional
            Truncation applied once, to the final model (see :meth:`fit`).
        method : {"auto", "svd", "snapshot"}
            Per-chunk method.
        merge_energy : float in (0, 1], optional
            If given, the running model is truncated to this energy after every
            merge (e.g. 0.999), bounding its size at the cost of exactness: the
            discarded variance is lost. ``None`` (default) keeps every
            non-negligible component, so the result equals batch PCA.
        """
        if method not in _METHODS:
            raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
        model: PCAModel | None = None
        n_chunks = 0
        for chunk in chunks:
            part = cls._fit_batch(_as_data(chunk), method=method)
            if model is None:
                model = part
            else:
                if part.mean_.size != model.mean_.size:
                    raise ValueError(
                        f"chunk {n_chunks} has dimension {part.mean_.size}, expected {model.mean_.size}"
                    )
                model = model.merge(part)
            if merge_energy is not None:
                model = model.truncate(energy=merge_energy)
            n_chunks += 1
            log.debug("merged chunk %d: %d samples, %d components", n_chunks, model.n_samples_, model.n_components)
        if model is None:
            raise ValueError("fit_chunks needs at least one chunk of data")
        return model.truncate(energy=energy, n_components=n_components)

    @classmethod
    def _fit_batch(cls, X: np.ndarray, *, method: str) -> "PCAModel":
        n, d = X.shape
        mean = X.mean(axis=0)
        if n < 2:
            return cls(mean, np.zeros((0, d)), np.zeros(0), n, total_variance=0.0)
        G = X - mean
        total_scatter = float(np.einsum("ij,ij->", G, G))
        floor = ABS_RTOL * (total_scatter + n * float(mean @ mean))
        use_snapshot = method == "snapshot" or (method == "auto" and d >= n)
        if use_snapshot:
            # Turk & Pentland: eigenvectors of the N x N Gram matrix (A.1-A.3)
            L = G @ G.T
            w, V = np.linalg.eigh(L)
            order = np.argsort(w)[::-1]
            w, V = w[order], V[:, order]
            k = _keep_nonnegligible(w, floor)
            w, V = w[:k], V[:, :k]
            comps = (V.T @ G) / np.sqrt(w)[:, None]
            scatter = w
            # one re-orthonormalisation pass removes the Gram matrix's round-off
            comps, scatter = _polish(G, comps, floor)
        else:
            _, s, Vt = np.linalg.svd(G, full_matrices=False)
            scatter = s**2
            k = _keep_nonnegligible(scatter, floor)
            comps, scatter = Vt[:k], scatter[:k]
        comps = _fix_signs(np.ascontiguousarray(comps))
        return cls(mean, comps, scatter / (n - 1), n, total_variance=total_scatter / (n - 1))

    # ------------------------------------------------------------------ properties

    @property
    def n_components(self) -> int:
        """Number of retained components ``k``."""
        return int(self.eigenvalues_.size)

    @property
    def n_features(self) -> int:
        """Dimension ``D`` of the modelled vectors."""
        return int(self.mean_.size)

    @property
    def std_(self) -> np.ndarray:
        """Standard deviation of each parameter, ``sqrt(eigenvalues_)``."""
        return np.sqrt(np.maximum(self.eigenvalues_, 0.0))

    @property
    def explained_energy(self) -> float:
        """Fraction of the training data's total variance the retained components hold."""
        if self.total_variance_ <= 0:
            return 1.0
        return float(self.eigenvalues_.sum() / self.total_variance_)

    def n_components_for_energy(self, energy: float) -> int:
        """Components needed to hold ``energy`` of the total variance (eq. 4.5)."""
        return n_components_for_energy(self.eigenvalues_, energy, self.total_variance_)

    # ------------------------------------------------------------------ use

    def project(self, X: np.ndarray) -> np.ndarray:
        """Parameters ``b = P^T (x - mean)`` (eq. 4.4): (N, D) -> (N, k), (D,) -> (k,)."""
        X = np.asarray(X, dtype=np.float64)
        if X.shape[-1] != self.mean_.size or X.ndim not in (1, 2):
            raise ValueError(f"expected vectors of dimension {self.mean_.size} as (D,) or (N, D), got shape {X.shape}")
        return (X - self.mean_) @ self.components_.T

    def reconstruct(self, b: np.ndarray) -> np.ndarray:
        """Vectors ``x = mean + P b`` (eq. 4.3): (N, k) -> (N, D), (k,) -> (D,).

        ``b`` may have fewer than ``k`` entries; the missing ones are zero.
        """
        b = np.asarray(b, dtype=np.float64)
        if b.ndim not in (1, 2) or b.shape[-1] > self.n_components:
            raise ValueError(f"expected at most {self.n_components} parameters as (k,) or (N, k), got shape {b.shape}")
        m = b.shape[-1]
        return self.mean_ + b @ self.components_[:m]

    def clamp(self, b: np.ndarray, k_sd: float = 3.0) -> np.ndarray:
        """Clip each parameter to ``+-k_sd * sqrt(lambda_i)`` (the thesis uses 2 s.d.)."""
        b = np.asarray(b, dtype=np.float64)
        lim = k_sd * self.std_[: b.shape[-1]]
        return np.clip(b, -lim, lim)

    def truncate(self, *, energy: float | None = None, n_components: int | None = None) -> "PCAModel":
        """A copy keeping the leading components (energy rule and/or a count)."""
        k = self.n_components
        if energy is not None:
            k = min(k, self.n_components_for_energy(energy))
            if self.explained_energy < energy:
                log.debug("model holds %.4f of the variance, less than the requested %.4f", self.explained_energy, energy)
        if n_components is not None:
            if n_components < 0:
                raise ValueError(f"n_components must be >= 0, got {n_components}")
            k = min(k, int(n_components))
        return PCAModel(
            self.mean_.copy(),
            self.components_[:k].copy(),
            self.eigenvalues_[:k].copy(),
            self.n_samples_,
            total_variance=self.total_variance_,
        )

    # ------------------------------------------------------------------ eigenspace addition

    def merge(self, other: "PCAModel", *, energy: float | None = None,
              n_components: int | None = None) -> "PCAModel":
        """Eigenspace addition ``self (+) other`` (Hall, Marshall & Martin 2000).

        The merged model is computed from the two models only: ``N_z = N_x +
        N_y``, ``mu_z = (N_x mu_x + N_y mu_y) / N_z`` (A.8, A.9), and the merged
        scatter ``S_z = A^T A`` with the ``m = k_x + k_y + 1`` rows
        ``A = [sqrt(s_x) U_x; sqrt(s_y) U_y; sqrt(N_x N_y / N_z) (mu_x - mu_y)]``
        (``s`` = scatter eigenvalues). Its eigenvalues are those of the small
        ``m x m`` Gram matrix ``K = A A^T``, which needs only the cross products
        ``U_x U_y^T``, ``U_x d``, ``U_y d`` (the bases are orthonormal), and its
        eigenvectors are ``W^(-1/2) V^T A`` - the merge works in the
        low-dimensional span of the two bases and never orthogonalises a
        ``D``-dimensional basis (cost ``O(k_x k_y D + k m D + m^3)``). When ``D`` is well below ``m``
        (small textures, e.g. the mouth's 748 pixels against two 700-component models) the ``D x D``
        scatter ``A^T A`` itself is decomposed instead (cost ``O(m D^2 + D^3)``; the same eigenvalues).

        Exact if neither model was truncated; otherwise the truncated variance
        of each model is missing from the result, as Hall et al. note.
        Negligible components are dropped. ``energy`` / ``n_components``
        truncate the result (as :meth:`truncate`, against the merged total
        variance) *before* its components are formed, which is where the time
        goes.
        """
        if other.mean_.size != self.mean_.size:
            raise ValueError(f"cannot merge models of dimension {self.mean_.size} and {other.mean_.size}")
        nx, ny = self.n_samples_, other.n_samples_
        nz = nx + ny
        if nx == 0 or ny == 0:
            return (other if nx == 0 else self).truncate(energy=energy, n_components=n_components)
        mu_z = (nx * self.mean_ + ny * other.mean_) / nz
        d = self.mean_ - other.mean_
        c = nx * ny / nz
        rx = np.sqrt(self.eigenvalues_ * max(nx - 1, 0))
        ry = np.sqrt(other.eigenvalues_ * max(ny - 1, 0))
        total_scatter = (
            self.total_variance_ * max(nx - 1, 0) + other.total_variance_ * max(ny - 1, 0) + c * float(d @ d)
        )
        Ux, Uy = self.components_, other.components_
        kx, ky = Ux.shape[0], Uy.shape[0]
        dz = d * np.sqrt(c)
        floor = ABS_RTOL * (total_scatter + nz * float(mu_z @ mu_z))

        def keep(w: np.ndarray) -> int:
            k = _keep_nonnegligible(w, floor)
            if energy is not None and k:
                k = min(k, n_components_for_energy(w[:k], energy, total_scatter))
            if n_components is not None:
                k = min(k, max(0, int(n_components)))
            return k

        if Ux.shape[1] < _SCATTER_BELOW * (kx + ky + 1):
            # fewer dimensions than rows of A: the D x D scatter A^T A is the smaller eigenproblem
            A = np.concatenate([Ux * rx[:, None], Uy * ry[:, None], dz[None, :]])
            w, E = np.linalg.eigh(A.T @ A)
            del A
            w, E = w[::-1], E[:, ::-1]
            k = keep(w)
            w, comps = w[:k], np.ascontiguousarray(E[:, :k].T)
        else:
            K = np.empty((kx + ky + 1, kx + ky + 1))
            K[:kx, :kx] = np.diag(rx**2)
            K[kx:-1, kx:-1] = np.diag(ry**2)
            K[:kx, kx:-1] = (Ux @ Uy.T) * rx[:, None] * ry[None, :]
            K[kx:-1, :kx] = K[:kx, kx:-1].T
            K[:kx, -1] = rx * (Ux @ dz)
            K[kx:-1, -1] = ry * (Uy @ dz)
            K[-1, :-1] = K[:-1, -1]
            K[-1, -1] = float(dz @ dz)
            w, V = np.linalg.eigh(K)
            w, V = w[::-1], V[:, ::-1]
            k = keep(w)
            w, V = w[:k], V[:, :k] / np.sqrt(w[:k])
            # rows of W^(-1/2) V^T A, formed only for the kept eigenvalues
            comps = (V[:kx].T * rx) @ Ux
            comps += (V[kx:-1].T * ry) @ Uy
            comps += np.outer(V[-1], dz)
        comps = _fix_signs(comps)
        return PCAModel(mu_z, comps, w / (nz - 1), nz, total_variance=total_scatter / (nz - 1))

    # ------------------------------------------------------------------ serialisation

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """Named arrays for :func:`hierface.io.files.write_npz`.

        Keys: ``{prefix}mean`` (D,), ``{prefix}components`` (k, D),
        ``{prefix}eigenvalues`` (k,), ``{prefix}n_samples`` (), ``{prefix}total_variance`` ().
        """
        return {
            f"{prefix}mean": self.mean_,
            f"{prefix}components": self.components_,
            f"{prefix}eigenvalues": self.eigenvalues_,
            f"{prefix}n_samples": np.asarray(self.n_samples_, dtype=np.int64),
            f"{prefix}total_variance": np.asarray(self.total_variance_, dtype=np.float64),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str = "", *, source: str = "") -> "PCAModel":
        """Rebuild a model from :meth:`to_arrays` output, checking every shape.

        Raises
        ------
        ModelFileError
            If an array is missing, of the wrong shape, or not finite.
        """
        mean = require_array(arrays, f"{prefix}mean", (None,), source=source)
        d = mean.shape[0]
        eig = require_array(arrays, f"{prefix}eigenvalues", (None,), source=source)
        k = eig.shape[0]
        comps = require_array(arrays, f"{prefix}components", (k, d), source=source)
        n = require_array(arrays, f"{prefix}n_samples", (), source=source, dtype_kind="iu")
        tv = require_array(arrays, f"{prefix}total_variance", (), source=source)
        src = source or "model arrays"
        if k and np.any(eig < 0):
            raise ModelFileError(f"{src}: array {prefix + 'eigenvalues'!r} has negative values; the model file is corrupt")
        if k > 0 and int(n) < 2:
            raise ModelFileError(f"{src}: array {prefix + 'n_samples'!r} is {int(n)} but the model has {k} components")
        return cls(mean, comps, eig, int(n), total_variance=float(tv))

    def __repr__(self) -> str:
        return (
            f"PCAModel(D={self.n_features}, k={self.n_components}, n_samples={self.n_samples_}, "
            f"energy={self.explained_energy:.4f})"
        )


def _polish(G: np.ndarray, comps: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Refine snapshot eigenvectors: orthonormalise, then rotate within their span.

    The Gram matrix squares the data's condition number, so eigenvectors of
    small eigenvalues come out slightly non-orthogonal. A QR of the
    ``k x D`` basis and an SVD of the data projected onto it restores orthonormality and accurate eigenvalues at ``O(k^2 D)``
    extra cost and ``O(k D)`` memory.
    """
    if comps.shape[0] == 0:
        return comps, np.zeros(0)
    Q, _ = np.linalg.qr(comps.T)  # (D, k)
    Y = G @ Q  # (N, k)
    _, s, Rt = np.linalg.svd(Y, full_matrices=False)
    w = s**2
    k = _keep_nonnegligible(w, floor)
    return Rt[:k] @ Q.T, w[:k]


def _as_data(X: np.ndarray) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"expected data of shape (N, D), got {X.shape}")
    if X.shape[0] == 0 or X.shape[1] == 0:
        raise ValueError(f"expected a non-empty (N, D) data matrix, got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("data contains NaN or infinite values")
    return X


def iter_row_chunks(X: np.ndarray, chunk_size: int = 1000) -> Iterator[np.ndarray]:
    """Yield consecutive row blocks of ``X`` of at most ``chunk_size`` rows."""
    for i in range(0, X.shape[0], chunk_size):
        yield X[i : i + chunk_size]
