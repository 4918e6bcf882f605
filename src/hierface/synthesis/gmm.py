"""Gaussian mixture model of appearance parameters (thesis Sec. 5.2).

This module holds the statistical pieces shared by the SAM (:mod:`.sam`) and the
HMCM (:mod:`.hmcm`):

* :class:`EnergyPCA` -- the "appearance energy" reduction of Sec. 5.2.2: the
  appearance vectors are projected onto the fewest principal axes holding a
  given fraction (65 % by default) of their total variance before they are
  clustered;
* :class:`GMM` -- a full-covariance Gaussian mixture (5.1)/(5.2) fitted by EM,
  initialised by 10 iterations of k-means, seeded;
* :func:`mahalanobis_sq` / :func:`mahalanobis_assign` -- the strict
  minimum-Mahalanobis cluster assignment (5.3) (no priors, no log-determinant);
* :func:`select_k` / :func:`find_plateau` / :func:`plot_select_k` -- the trial
  search for the number of clusters and the appearance energy (Sec. 5.2.2,
  also used for the HMM of Sec. 7.4 / 11.2.1 with ``model="hmm"``).

Input tracks are lists of ``(T_i, d)`` float64 arrays (one per observation, at
50 Hz); they are concatenated for every frame-level statistic.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from hierface.errors import HierfaceError, ModelFileError

log = logging.getLogger(__name__)

__all__ = [
    "TrackError",
    "EnergyPCA",
    "GMM",
    "mahalanobis_sq",
    "mahalanobis_assign",
    "select_k",
    "find_plateau",
    "plot_select_k",
]


class TrackError(HierfaceError):
    """Parameter tracks handed to a synthesis model are malformed.

    (Wrong number of dimensions, mismatched lengths between appearance and
    speech, too few frames, non-finite values, a different dimension from the
    one the model was trained with ...)
    """


# ----------------------------------------------------------------------------
# track helpers
# ----------------------------------------------------------------------------
def as_track_list(tracks: np.ndarray | Sequence[np.ndarray], *, name: str) -> list[np.ndarray]:
    """Return ``tracks`` as a list of 2-D float64 arrays of one common width.

    A single ``(T, d)`` array is taken as one observation.
    """
    if isinstance(tracks, np.ndarray):
        tracks = [tracks]
    out: list[np.ndarray] = []
    for i, t in enumerate(tracks):
        a = np.asarray(t, dtype=np.float64)
        if a.ndim != 2:
            raise TrackError(f"{name}[{i}] has shape {a.shape}; expected a (T, d) track")
        if a.shape[0] == 0:
            raise TrackError(f"{name}[{i}] is empty; drop empty observations before training")
        if not np.all(np.isfinite(a)):
            raise TrackError(f"{name}[{i}] contains NaN or infinite values; clean the track first")
        out.append(a)
    if not out:
        raise TrackError(f"{name} holds no observations")
    widths = {a.shape[1] for a in out}
    if len(widths) != 1:
        raise TrackError(f"{name}: observations have different widths {sorted(widths)}")
    return out


def paired_tracks(
    A_list: np.ndarray | Sequence[np.ndarray], S_list: np.ndarray | Sequence[np.ndarray]
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Validate appearance/speech observation lists of matching lengths."""
    A = as_track_list(A_list, name="A_list")
    S = as_track_list(S_list, name="S_list")
    if len(A) != len(S):
        raise TrackError(f"{len(A)} appearance observations but {len(S)} speech observations")
    for i, (a, s) in enumerate(zip(A, S)):
        if a.shape[0] != s.shape[0]:
            raise TrackError(
                f"observation {i}: appearance has {a.shape[0]} frames, speech {s.shape[0]}; "
                "both must be 50 Hz tracks of the same length (interpolate appearance to 50 Hz)"
            )
    return A, S


def check_model_array(
    arrays: Mapping[str, np.ndarray], name: str, shape: tuple[int | None, ...], *, source: str
) -> np.ndarray:
    """Fetch ``arrays[name]`` and check its shape, raising :class:`ModelFileError`."""
    if name not in arrays:
        raise ModelFileError(f"{source or 'model arrays'}: array {name!r} is missing")
    arr = np.asarray(arrays[name])
    if arr.ndim != len(shape) or any(w is not None and g != w for g, w in zip(arr.shape, shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ModelFileError(f"{source or 'model arrays'}: array {name!r} has shape {arr.shape}, expected {want}")
    if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
        raise ModelFileError(f"{source or 'model arrays'}: array {name!r} holds non-finite values")
    return arr


def scalar(arrays: Mapping[str, np.ndarray], name: str, *, source: str) -> Any:
    """Fetch a 0-d array as a Python scalar (str, int, float, bool)."""
    arr = check_model_array(arrays, name, (), source=source)
    return arr.item()


def check_format(arrays: Mapping[str, np.ndarray], kind: str, *, version: int = 1, source: str) -> None:
    """Raise ModelFileError unless ``arrays`` hold a ``hierface.<kind>`` model of ``version``."""
    from hierface.errors import ModelFileError

    fmt = scalar(arrays, "format", source=source)
    if fmt != f"hierface.{kind}":
        raise ModelFileError(f"{source}: format {fmt!r} is not a hierface {kind}")
    if int(scalar(arrays, "version", source=source)) != version:
        raise ModelFileError(f"{source}: unsupported {kind} version; re-train the model")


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
        """Fit the mixture on ``X`` (N, d); returns self."""
        from sklearn.cluster import KMeans
        from sklearn.mixture import GaussianMixture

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
        weights = np.bincount(labels, minlength=k).astype(np.float64)
        means = np.asarray(km.cluster_centers_, dtype=np.float64)
        covs = np.empty((k, d, d))
        for j in range(k):
            m = X[labels == j]
            covs[j] = np.cov(m, rowvar=False, bias=True).reshape(d, d) if m.shape[0] > 1 else np.zeros((d, d))
        covs = regularise_covs(covs, reg)
        weights = np.maximum(weights, 1e-3)
        weights /= weights.sum()
        precisions = np.linalg.inv(covs)
        precisions = 0.5 * (precisions + np.swapaxes(precisions, 1, 2))
        gm = GaussianMixture(
            n_components=k,
            covariance_type="full",
            tol=self.tol,
            reg_covar=reg,
            max_iter=int(self.max_iter),
            init_params="random_from_data",  # overridden by the three *_init below
            weights_init=weights,
            means_init=means,
            precisions_init=precisions,
            random_state=self.random_state,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ConvergenceWarning: reported via converged_
            gm.fit(X)
        self.weights_ = np.asarray(gm.weights_, dtype=np.float64)
        self.means_ = np.asarray(gm.means_, dtype=np.float64)
        self.covariances_ = np.asarray(gm.covariances_, dtype=np.float64)
        self.converged_ = bool(gm.converged_)
        self.n_iter_ = int(gm.n_iter_)
        self.nll_ = float(-gm.score(X) * N)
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


# ----------------------------------------------------------------------------
# Sec. 5.2.2: choosing k and the appearance energy
# ----------------------------------------------------------------------------
def select_k(
    A_list: np.ndarray | Sequence[np.ndarray],
    *,
    ks: Sequence[int] = (10, 20, 40, 60, 80, 100, 120, 140),
    energies: Sequence[float] = (0.95, 0.85, 0.75, 0.65, 0.55),
    trials: int = 20,
    time_budget_s: float | None = None,
    model: Literal["gmm", "hmm"] = "gmm",
    random_state: int = 0,
    kmeans_iter: int = 10,
    max_iter: int = 100,
    plateau_tol: float = 0.05,
) -> list[dict[str, Any]]:
    """Trial search for the number of clusters and appearance energy (Sec. 5.2.2).

    For each appearance energy the appearance vectors are reduced by
    :class:`EnergyPCA`; for each ``k``, ``trials`` mixtures (or HMMs, Sec. 7.4)
    are fitted with seeds ``random_state + trial`` and the lowest negative
    log-likelihood is kept with the seed that gave it.

    Parameters
    ----------
    A_list : list of (T_i, d_a) arrays
        50 Hz appearance tracks.
    ks, energies : sequences
        Grid to search (thesis: 20 trials per k; the plateau is reported at
        k = 120, 65 % energy).
    trials : int
        Fits per (energy, k) cell.
    time_budget_s : float or None
        Stop starting new fits once this much wall-clock time has passed; cells
        not reached are absent from the table, and the cell being filled records
        how many trials it completed.
    model : {"gmm", "hmm"}
        ``"hmm"`` fits a full-covariance Gaussian HMM (hmmlearn, scaling) on the
        observation sequences instead, as in Sec. 7.4 / 11.2.1.
    plateau_tol : float
        See :func:`find_plateau`.

    Returns
    -------
    list of dict
        One row per (energy, k): ``energy``, ``n_dims``, ``energy_kept``, ``k``,
        ``trials_done``, ``nll`` (lowest negative total log-likelihood),
        ``nll_per_frame``, ``best_seed``, ``all_nll`` (list) and ``plateau_k``
        (the plateau of that energy's curve, or ``None``).
    """
    A = as_track_list(A_list, name="A_list")
    X = np.concatenate(A)
    lengths = [a.shape[0] for a in A]
    t0 = time.monotonic()
    table: list[dict[str, Any]] = []
    out_of_time = False
    for energy in energies:
        pca = EnergyPCA(energy=float(energy)).fit(X)
        Z = pca.transform(X)
        for k in ks:
            if k > Z.shape[0]:
                log.warning("select_k: skipping k=%d > %d frames", k, Z.shape[0])
                continue
            nlls: list[float] = []
            seeds: list[int] = []
            for trial in range(int(trials)):
                if time_budget_s is not None and time.monotonic() - t0 > time_budget_s:
                    out_of_time = True
                    break
                seed = int(random_state) + trial
                nll = _trial_nll(Z, lengths, k, seed, model=model, kmeans_iter=kmeans_iter, max_iter=max_iter)
                nlls.append(nll)
                seeds.append(seed)
            if nlls:
                best = int(np.argmin(nlls))
                table.append(
                    {
                        "energy": float(energy),
                        "n_dims": pca.n_components,
                        "energy_kept": pca.energy_kept_,
                        "k": int(k),
                        "trials_done": len(nlls),
                        "nll": float(nlls[best]),
                        "nll_per_frame": float(nlls[best] / Z.shape[0]),
                        "best_seed": seeds[best],
                        "all_nll": [float(v) for v in nlls],
                    }
                )
                log.info("select_k energy=%.2f k=%d nll=%.6g (%d trials)", energy, k, nlls[best], len(nlls))
            if out_of_time:
                break
        if out_of_time:
            log.warning("select_k: time budget of %.1f s used up; table is partial", time_budget_s)
            break
    plateaus = find_plateau(table, rel_tol=plateau_tol)
    for row in table:
        row["plateau_k"] = plateaus.get(row["energy"])
    return table


def _trial_nll(
    Z: np.ndarray, lengths: list[int], k: int, seed: int, *, model: str, kmeans_iter: int, max_iter: int
) -> float:
    if model == "gmm":
        return GMM(k, kmeans_iter=kmeans_iter, max_iter=max_iter, random_state=seed).fit(Z).nll_
    if model == "hmm":
        from .hmcm import fit_gaussian_hmm

        hmm = fit_gaussian_hmm(Z, lengths, n_states=k, n_iter=max_iter, random_state=seed)
        return float(-hmm.score(Z, lengths))
    raise ValueError(f"model must be 'gmm' or 'hmm', got {model!r}")


def find_plateau(table: Sequence[Mapping[str, Any]], *, rel_tol: float = 0.05) -> dict[float, int | None]:
    """Find, per appearance energy, where the NLL-versus-k curve flattens.

    With the curve sorted by ``k``, each step's drop in NLL is expressed as a
    fraction of the whole drop from the smallest to the best ``k``. The plateau
    is the smallest ``k`` after which every further step gains less than
    ``rel_tol`` of that total. ``None`` when the curve has fewer than 3 points.

    Returns
    -------
    dict
        ``{energy: k or None}``.
    """
    out: dict[float, int | None] = {}
    energies = sorted({float(r["energy"]) for r in table}, reverse=True)
    for e in energies:
        rows = sorted((r for r in table if float(r["energy"]) == e), key=lambda r: r["k"])
        if len(rows) < 3:
            out[e] = None
            continue
        ks = [int(r["k"]) for r in rows]
        nll = np.array([float(r["nll"]) for r in rows])
        span = nll[0] - nll.min()
        if span <= 0:
            out[e] = ks[0]
            continue
        drops = (nll[:-1] - nll[1:]) / span  # gain of step i -> i+1
        plateau = ks[-1]
        for i in range(len(ks) - 1):
            if np.all(drops[i:] < rel_tol):
                plateau = ks[i]
                break
        out[e] = plateau
    return out


def plot_select_k(table: Sequence[Mapping[str, Any]], path: str) -> None:
    """Plot negative log-likelihood against ``k``, one line per appearance energy (cf. Fig. 5.2).

    Written with matplotlib's Agg backend to ``path`` (format from the suffix);
    plateau points are marked.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from hierface.io.files import atomic_path

    fig = Figure(figsize=(6.4, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    energies = sorted({float(r["energy"]) for r in table}, reverse=True)
    for e in energies:
        rows = sorted((r for r in table if float(r["energy"]) == e), key=lambda r: r["k"])
        ks = [r["k"] for r in rows]
        ax.plot(ks, [r["nll"] for r in rows], marker="o", label=f"{100 * e:.0f} % energy")
        pk = rows[0].get("plateau_k") if rows else None
        if pk is not None:
            y = [r["nll"] for r in rows if r["k"] == pk]
            if y:
                ax.plot([pk], y, marker="*", markersize=14, color="k", linestyle="none")
    ax.set_xlabel("number of clusters k")
    ax.set_ylabel("lowest negative log-likelihood")
    ax.set_title("Cluster / energy trials (Sec. 5.2.2); * = plateau")
    ax.legend(fontsize="small")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=str(path).rsplit(".", 1)[-1] if "." in str(path) else "png")
