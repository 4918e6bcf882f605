"""Speech-Appearance Model (thesis Ch. 5 and 6).

Construction (Sec. 5.4):

1. appearance vectors ``c`` (already 50 Hz) are reduced to ``appearance_energy``
   (65 %) of their variance by PCA (Sec. 5.2.2) and a ``k``-component GMM
   (k = 120) is fitted to the reduced vectors (:class:`~.gmm.GMM`);
2. every training frame is strictly assigned to the GMM cluster with the
   smallest Mahalanobis distance (5.3) (in the reduced space);
3. joint vectors ``a = [c; w * b_m]`` are formed from the *full* appearance
   vector and its speech vector (the thesis concatenates them unweighted,
   ``w = 1``; ``speech_weight="balance"`` is an option);
4. PCA of each cluster's joint vectors gives (5.4) ``a = abar^r + A^r b_a^r``,
   keeping ``joint_energy`` of the cluster's variance.

Synthesis (Sec. 6.4), for every input speech frame ``b_m``:

a. cluster ``r`` = the smallest Mahalanobis distance between ``b_m`` and each
   cluster's speech mean under that cluster's speech covariance (Sec. 6.2);
b. ``b_a = A_M^{rT} (b_m - bbar_m^r)`` (6.4) and ``c = cbar^r + A_Q^r b_a`` (6.2);
c. the whole track is median filtered with width 3 (Sec. 6.3).

Degenerate clusters
-------------------
An empty cluster (no frame assigned by (5.3)) can never be selected. A cluster
with ``n <= d_s`` members cannot estimate a full-rank speech covariance; its
covariance is shrunk toward the pooled within-cluster speech covariance with
``d_s + 1 - n`` pseudo-frames: ``S = (n S_ml + (d_s + 1 - n) S_pool) / (d_s + 1)``.
Larger clusters use their own (maximum-likelihood) covariance. A tiny ridge
(``reg_covar`` times the mean speech variance) is added to every covariance.
A cluster's joint PCA keeps at most ``n - 1`` axes; with one member, or no
variance, the prediction is the cluster's mean appearance.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np

from hierface.errors import ModelFileError

from hierface.io.model_arrays import check_format, check_model_array, scalar
from hierface.models.gaussian import (EnergyPCA, covariances_from_moments, label_moments, mahalanobis_assign,
                                      mahalanobis_sq, weighted_covariances)
from hierface.models.tracks import TrackError, as_track_list, paired_tracks

from .gmm import GMM
from .smoothing import median3

log = logging.getLogger(__name__)

__all__ = ["SAM", "LocalLinear"]

Projection = Literal["transpose", "lstsq", "regression"]


# ----------------------------------------------------------------------------
# per-cluster joint PCA (5.4) and the in-cluster estimate (6.1)-(6.4)
# ----------------------------------------------------------------------------
class LocalLinear:
    """Per-cluster PCA of joint vectors ``a = [c; w b]`` and the (6.4)/(6.2) estimate.

    Shared by :class:`SAM` and the SAM-HMCM hybrid of :class:`~.hmcm.HMCM`.

    Parameters
    ----------
    n_clusters : int
    joint_energy : float
        Fraction of each cluster's joint variance kept by its PCA, in (0, 1).
        Must be below 1: with *every* axis kept, ``A`` is square orthogonal,
        ``A_Q A_M^T = 0`` and (6.4)+(6.2) return the cluster mean.
    projection : {"transpose", "lstsq", "regression"}
        How ``b_a`` is found from the speech part. ``"transpose"`` is (6.4),
        ``b_a = A_M^T (b - bbar)``, which assumes the speech rows of ``A`` are
        orthonormal (they are not exactly; this shrinks the estimate).
        ``"lstsq"`` uses the pseudo-inverse of ``A_M`` (the point on the
        cluster's principal subspace whose speech part best matches ``b``);
        ``"regression"`` uses the conditional Gaussian mean under the cluster's
        PCA covariance ``A diag(lambda) A^T``.
    speech_weight : float
        ``w`` multiplying the speech part of the joint vectors.

    Attributes
    ----------
    means_ : (k, d_a + d_s)   joint means (speech part weighted)
    components_ : (k, m_max, d_a + d_s)   eigenvectors as rows, zero-padded
    eigenvalues_ : (k, m_max)   zero-padded
    n_components_ : (k,) int
    sizes_ : (k,) int   members per cluster
    """

    def __init__(
        self, n_clusters: int, *, joint_energy: float, projection: Projection = "transpose", speech_weight: float = 1.0
    ) -> None:
        self.n_clusters = n_clusters
        self.joint_energy = joint_energy
        self.projection = projection
        self.speech_weight = speech_weight

    def fit(self, C: np.ndarray, B: np.ndarray, labels: np.ndarray) -> LocalLinear:
        """Fit one PCA per cluster on ``[C, w B]`` rows grouped by ``labels``."""
        if not 0.0 < self.joint_energy < 1.0:
            raise ValueError(f"joint_energy must be in (0, 1), got {self.joint_energy}")
        if self.projection not in ("transpose", "lstsq", "regression"):
            raise ValueError(f"projection must be 'transpose', 'lstsq' or 'regression', got {self.projection!r}")
        k = int(self.n_clusters)
        self.d_a_ = C.shape[1]
        self.d_s_ = B.shape[1]
        J = np.concatenate([C, float(self.speech_weight) * B], axis=1)
        D = J.shape[1]
        self.sizes_ = np.bincount(labels, minlength=k).astype(np.int64)
        means = np.zeros((k, D))
        comps: list[np.ndarray] = []
        evs: list[np.ndarray] = []
        for r in range(k):
            M = J[labels == r]
            if M.shape[0] == 0:
                comps.append(np.zeros((0, D)))
                evs.append(np.zeros(0))
                continue
            means[r] = M.mean(axis=0)
            if M.shape[0] < 2:
                comps.append(np.zeros((0, D)))
                evs.append(np.zeros(0))
                continue
            _, s, vt = np.linalg.svd(M - means[r], full_matrices=False)
            ev = s**2 / M.shape[0]
            tot = ev.sum()
            if tot <= 0:
                comps.append(np.zeros((0, D)))
                evs.append(np.zeros(0))
                continue
            m = int(np.searchsorted(np.cumsum(ev) / tot, self.joint_energy - 1e-12) + 1)
            m = min(m, int(np.sum(ev > tot * 1e-12)))
            v = vt[:m].copy()
            idx = np.argmax(np.abs(v), axis=1)
            v *= np.sign(v[np.arange(m), idx])[:, None]
            comps.append(v)
            evs.append(ev[:m])
        m_max = max([c.shape[0] for c in comps] + [1])
        self.means_ = means
        self.components_ = np.zeros((k, m_max, D))
        self.eigenvalues_ = np.zeros((k, m_max))
        self.n_components_ = np.zeros(k, dtype=np.int64)
        for r in range(k):
            m = comps[r].shape[0]
            self.components_[r, :m] = comps[r]
            self.eigenvalues_[r, :m] = evs[r]
            self.n_components_[r] = m
        self._build_maps()
        return self

    def _build_maps(self) -> None:
        """Per-cluster linear map ``G_r`` with ``c = cbar + G_r (b - bbar)`` (unweighted speech)."""
        k, _, D = self.components_.shape
        da, ds = self.d_a_, self.d_s_
        w = float(self.speech_weight)
        G = np.zeros((k, da, ds))
        for r in range(k):
            m = int(self.n_components_[r])
            if m == 0:
                continue
            A = self.components_[r, :m].T  # (D, m), columns = eigenvectors
            AQ, AM = A[:da], A[da:]
            if self.projection == "transpose":  # (6.4) then (6.2)
                G[r] = AQ @ AM.T * w
            elif self.projection == "lstsq":
                G[r] = AQ @ np.linalg.pinv(AM, rcond=1e-10) * w
            else:  # conditional mean under A diag(lam) A^T
                lam = self.eigenvalues_[r, :m]
                Sbb = (AM * lam) @ AM.T
                Scb = (AQ * lam) @ AM.T
                ridge = 1e-9 * max(float(np.trace(Sbb)) / ds, 1e-300)
                G[r] = Scb @ np.linalg.inv(Sbb + ridge * np.eye(ds)) * w
        self.maps_ = G

    def predict(self, B: np.ndarray, clusters: np.ndarray) -> np.ndarray:
        """Appearance estimates for speech rows ``B`` (T, d_s) in the given clusters (T,)."""
        w = float(self.speech_weight)
        cbar = self.means_[clusters, : self.d_a_]
        bbar = self.means_[clusters, self.d_a_ :] / w
        diff = B - bbar
        return cbar + np.einsum("tij,tj->ti", self.maps_[clusters], diff)

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """Arrays for :func:`hierface.io.files.write_npz`."""
        return {
            f"{prefix}joint_energy": np.asarray(float(self.joint_energy)),
            f"{prefix}projection": np.asarray(str(self.projection)),
            f"{prefix}speech_weight": np.asarray(float(self.speech_weight)),
            f"{prefix}d_a": np.asarray(int(self.d_a_)),
            f"{prefix}d_s": np.asarray(int(self.d_s_)),
            f"{prefix}means": self.means_,
            f"{prefix}components": self.components_,
            f"{prefix}eigenvalues": self.eigenvalues_,
            f"{prefix}n_components": self.n_components_,
            f"{prefix}sizes": self.sizes_,
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str = "", *, source: str = "") -> LocalLinear:
        """Rebuild from :meth:`to_arrays` output (shapes checked)."""
        da = int(scalar(arrays, f"{prefix}d_a", source=source))
        ds = int(scalar(arrays, f"{prefix}d_s", source=source))
        means = check_model_array(arrays, f"{prefix}means", (None, da + ds), source=source)
        k = means.shape[0]
        comps = check_model_array(arrays, f"{prefix}components", (k, None, da + ds), source=source)
        m_max = comps.shape[1]
        obj = cls(
            k,
            joint_energy=float(scalar(arrays, f"{prefix}joint_energy", source=source)),
            projection=str(scalar(arrays, f"{prefix}projection", source=source)),  # type: ignore[arg-type]
            speech_weight=float(scalar(arrays, f"{prefix}speech_weight", source=source)),
        )
        if obj.projection not in ("transpose", "lstsq", "regression"):
            raise ModelFileError(f"{source}: unknown projection {obj.projection!r}")
        obj.d_a_, obj.d_s_ = da, ds
        obj.means_ = means.astype(np.float64)
        obj.components_ = comps.astype(np.float64)
        obj.eigenvalues_ = check_model_array(arrays, f"{prefix}eigenvalues", (k, m_max), source=source).astype(
            np.float64
        )
        obj.n_components_ = check_model_array(arrays, f"{prefix}n_components", (k,), source=source).astype(np.int64)
        obj.sizes_ = check_model_array(arrays, f"{prefix}sizes", (k,), source=source).astype(np.int64)
        if np.any(obj.n_components_ > m_max) or np.any(obj.n_components_ < 0):
            raise ModelFileError(f"{source}: n_components out of range")
        obj._build_maps()
        return obj


def shrunk_speech_covs(
    B: np.ndarray, weights: np.ndarray, *, reg_covar: float, n_clusters: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-cluster (or per-state) weighted speech means and covariances with shrinkage.

    Parameters
    ----------
    B : (N, d_s) speech frames
    weights : (N, k) membership weights (gamma for HMM states), or (N,) integer labels of strict
        clusters (their one-hot weights, built a block of rows at a time: no (N, k) array)
    reg_covar : float
        Ridge, relative to the mean speech variance.
    n_clusters : int
        ``k`` when ``weights`` are labels.

    Returns
    -------
    means (k, d_s), covs (k, d_s, d_s), mass (k,)
        ``mass_j = sum_t weights[t, j]``. A cluster with ``mass <= d_s`` is shrunk
        toward the pooled within-cluster covariance with ``d_s + 1 - mass``
        pseudo-frames; clusters with zero mass get the pooled covariance and the
        global mean.
    """
    N, ds = B.shape
    gmean = B.mean(axis=0)
    # all clusters at once, on the centred frames (weighted_covariances: moments as matrix products)
    if np.ndim(weights) == 1:
        if n_clusters is None:
            raise ValueError("n_clusters is required when weights are cluster labels")
        mass, means, covs = covariances_from_moments(*label_moments(B - gmean, weights, int(n_clusters)))
    else:
        mass, means, covs = weighted_covariances(B - gmean, weights)
    means += gmean
    means[mass <= 0] = gmean
    pooled = np.einsum("j,jab->ab", mass, covs) / max(mass.sum(), 1e-300)
    ridge = float(reg_covar) * max(float(B.var(axis=0).mean()), 1e-300)
    tau = np.maximum(0.0, ds + 1.0 - mass)
    covs = (mass[:, None, None] * covs + tau[:, None, None] * pooled) / (mass + tau)[:, None, None]
    covs = 0.5 * (covs + np.swapaxes(covs, 1, 2)) + ridge * np.eye(ds)
    return means, covs, mass


# ----------------------------------------------------------------------------
# SAM
# ----------------------------------------------------------------------------
class SAM:
    """Speech-Appearance Model: GMM clusters of appearance + per-cluster joint PCA (Ch. 5-6).

    Parameters
    ----------
    n_clusters : int
        GMM components ``k`` (thesis Sec. 5.2.2: 120).
    appearance_energy : float
        Energy of the appearance PCA used for the GMM and the assignment (5.3)
        (thesis: 65 %). The joint vectors always use the full appearance vector.
    joint_energy : float
        Energy kept by each cluster's joint PCA (5.4); the thesis does not give
        a value. Must be < 1 (see :class:`LocalLinear`).
    speech_weight : float or "balance"
        Multiplier of the speech part of ``a``. ``1.0`` (thesis: plain
        concatenation). ``"balance"`` scales speech by
        ``sqrt(total appearance variance / total speech variance)`` like the
        ``W = r I`` weighting of the combined appearance model.
    projection : {"transpose", "lstsq", "regression"}
        In-cluster estimate; ``"transpose"`` is (6.4) (see :class:`LocalLinear`).
    postprocess : {"median3", "none"}
        Post-filter of Sec. 6.3 (width-3 median) or none.
    kmeans_iter, gmm_max_iter, reg_covar :
        Passed to :class:`~.gmm.GMM`; ``reg_covar`` is also the relative
        ridge of the speech covariances.
    random_state : int
        Seed of the GMM's k-means start.

    Attributes
    ----------
    appearance_pca_ : EnergyPCA
    gmm_ : GMM
    labels_ : (N,) int   training-frame cluster labels (5.3)
    local_ : LocalLinear   per-cluster joint PCA (5.4) and maps (6.2)/(6.4)
    speech_means_ : (k, d_s)
    speech_covs_ : (k, d_s, d_s)
    active_ : (k,) bool   clusters that can be selected (non-empty)
    speech_weight_ : float   the weight actually used
    n_features_appearance_, n_features_speech_ : int
    """

    def __init__(
        self,
        *,
        n_clusters: int = 120,
        appearance_energy: float = 0.65,
        joint_energy: float = 0.9,
        speech_weight: float | Literal["balance"] = 1.0,
        projection: Projection = "transpose",
        postprocess: Literal["median3", "none"] = "median3",
        kmeans_iter: int = 10,
        gmm_max_iter: int = 100,
        reg_covar: float = 1e-4,
        random_state: int = 0,
    ) -> None:
        self.n_clusters = n_clusters
        self.appearance_energy = appearance_energy
        self.joint_energy = joint_energy
        self.speech_weight = speech_weight
        self.projection = projection
        self.postprocess = postprocess
        self.kmeans_iter = kmeans_iter
        self.gmm_max_iter = gmm_max_iter
        self.reg_covar = reg_covar
        self.random_state = random_state

    # -- learning ---------------------------------------------------------
    def fit(self, A_list: np.ndarray | Sequence[np.ndarray], S_list: np.ndarray | Sequence[np.ndarray]) -> SAM:
        """Build the SAM from paired 50 Hz appearance and speech observations (Sec. 5.4).

        Parameters
        ----------
        A_list : list of (T_i, d_a) arrays
        S_list : list of (T_i, d_s) arrays, same lengths

        Returns
        -------
        self
        """
        if self.postprocess not in ("median3", "none"):
            raise ValueError(f"postprocess must be 'median3' or 'none', got {self.postprocess!r}")
        A, S = paired_tracks(A_list, S_list)
        C = np.concatenate(A)
        B = np.concatenate(S)
        k = int(self.n_clusters)
        self.n_features_appearance_ = C.shape[1]
        self.n_features_speech_ = B.shape[1]
        self.appearance_pca_ = EnergyPCA(energy=self.appearance_energy).fit(C)
        Z = self.appearance_pca_.transform(C)
        log.info(
            "SAM: %d frames, appearance %d -> %d dims (%.1f %% energy), k=%d",
            C.shape[0],
            C.shape[1],
            Z.shape[1],
            100 * self.appearance_pca_.energy_kept_,
            k,
        )
        self.gmm_ = GMM(
            k,
            kmeans_iter=self.kmeans_iter,
            max_iter=self.gmm_max_iter,
            reg_covar=self.reg_covar,
            random_state=self.random_state,
        ).fit(Z)
        self.labels_ = mahalanobis_assign(Z, self.gmm_.means_, self.gmm_.covariances_)
        if self.speech_weight == "balance":
            w = float(np.sqrt(C.var(axis=0).sum() / max(B.var(axis=0).sum(), 1e-300)))
        else:
            w = float(self.speech_weight)
            if not w > 0:
                raise ValueError(f"speech_weight must be positive or 'balance', got {self.speech_weight!r}")
        self.speech_weight_ = w
        self.local_ = LocalLinear(k, joint_energy=self.joint_energy, projection=self.projection, speech_weight=w).fit(
            C, B, self.labels_
        )
        self.speech_means_, self.speech_covs_, mass = shrunk_speech_covs(B, self.labels_, reg_covar=self.reg_covar,
                                                                         n_clusters=k)
        self.active_ = mass > 0
        n_empty = int(np.sum(~self.active_))
        n_small = int(np.sum((mass > 0) & (mass <= B.shape[1])))
        if n_empty or n_small:
            log.info("SAM: %d empty clusters (never selected), %d small clusters (shrunk covariance)", n_empty, n_small)
        return self

    # -- synthesis -------------------------------------------------------
    def select_clusters(self, S: np.ndarray) -> np.ndarray:
        """Cluster per input speech frame: minimum speech Mahalanobis distance (Sec. 6.2)."""
        d2 = mahalanobis_sq(S, self.speech_means_, self.speech_covs_)
        d2[:, ~self.active_] = np.inf
        return np.argmin(d2, axis=1).astype(np.int64)

    def predict(
        self, S: np.ndarray, *, return_clusters: bool = False, postprocess: bool | None = None
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Synthesise an appearance track from a speech track (Sec. 6.4).

        Parameters
        ----------
        S : (T, d_s) speech parameters at 50 Hz
        return_clusters : bool
            Also return the chosen cluster per frame.
        postprocess : bool or None
            Override ``self.postprocess`` (None: use it).

        Returns
        -------
        A_hat : (T, d_a), and clusters (T,) if requested
        """
        self._check_fitted()
        (S,) = as_track_list(S, name="S")
        if S.shape[1] != self.n_features_speech_:
            raise TrackError(
                f"speech track has {S.shape[1]} parameters per frame; this SAM was trained with "
                f"{self.n_features_speech_}"
            )
        r = self.select_clusters(S)
        A_hat = self.local_.predict(S, r)
        do_post = (self.postprocess == "median3") if postprocess is None else bool(postprocess)
        if do_post:
            A_hat = median3(A_hat)
        return (A_hat, r) if return_clusters else A_hat

    def _check_fitted(self) -> None:
        if not hasattr(self, "local_"):
            raise TrackError("this SAM is not fitted yet; call fit(A_list, S_list) first")

    # -- serialisation ---------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """All hyper-parameters and learned arrays, for :func:`hierface.io.files.write_npz`."""
        self._check_fitted()
        out: dict[str, np.ndarray] = {
            "format": np.asarray("hierface.SAM"),
            "version": np.asarray(1),
            "hp_n_clusters": np.asarray(int(self.n_clusters)),
            "hp_appearance_energy": np.asarray(float(self.appearance_energy)),
            "hp_joint_energy": np.asarray(float(self.joint_energy)),
            "hp_speech_weight": np.asarray(str(self.speech_weight)),
            "hp_projection": np.asarray(str(self.projection)),
            "hp_postprocess": np.asarray(str(self.postprocess)),
            "hp_kmeans_iter": np.asarray(int(self.kmeans_iter)),
            "hp_gmm_max_iter": np.asarray(int(self.gmm_max_iter)),
            "hp_reg_covar": np.asarray(float(self.reg_covar)),
            "hp_random_state": np.asarray(int(self.random_state)),
            "speech_weight_": np.asarray(self.speech_weight_),
            "labels": self.labels_,
            "speech_means": self.speech_means_,
            "speech_covs": self.speech_covs_,
            "active": self.active_,
        }
        out.update(self.appearance_pca_.to_arrays("apca_"))
        out.update(self.gmm_.to_arrays("gmm_"))
        out.update(self.local_.to_arrays("local_"))
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], *, source: str = "") -> SAM:
        """Rebuild a fitted SAM from :meth:`to_arrays` output; raises ModelFileError on any mismatch."""
        check_format(arrays, "SAM", source=source)
        sw = str(scalar(arrays, "hp_speech_weight", source=source))
        obj = cls(
            n_clusters=int(scalar(arrays, "hp_n_clusters", source=source)),
            appearance_energy=float(scalar(arrays, "hp_appearance_energy", source=source)),
            joint_energy=float(scalar(arrays, "hp_joint_energy", source=source)),
            speech_weight="balance" if sw == "balance" else float(sw),
            projection=str(scalar(arrays, "hp_projection", source=source)),  # type: ignore[arg-type]
            postprocess=str(scalar(arrays, "hp_postprocess", source=source)),  # type: ignore[arg-type]
            kmeans_iter=int(scalar(arrays, "hp_kmeans_iter", source=source)),
            gmm_max_iter=int(scalar(arrays, "hp_gmm_max_iter", source=source)),
            reg_covar=float(scalar(arrays, "hp_reg_covar", source=source)),
            random_state=int(scalar(arrays, "hp_random_state", source=source)),
        )
        k = obj.n_clusters
        obj.appearance_pca_ = EnergyPCA.from_arrays(arrays, "apca_", source=source)
        obj.gmm_ = GMM.from_arrays(arrays, "gmm_", source=source)
        obj.local_ = LocalLinear.from_arrays(arrays, "local_", source=source)
        da, ds = obj.local_.d_a_, obj.local_.d_s_
        if obj.gmm_.means_.shape != (k, obj.appearance_pca_.n_components) or obj.local_.means_.shape[0] != k:
            raise ModelFileError(f"{source}: GMM / cluster arrays do not match n_clusters={k}")
        if obj.appearance_pca_.mean_.shape[0] != da:
            raise ModelFileError(f"{source}: appearance PCA width does not match the joint model")
        obj.speech_weight_ = float(scalar(arrays, "speech_weight_", source=source))
        obj.labels_ = check_model_array(arrays, "labels", (None,), source=source).astype(np.int64)
        obj.speech_means_ = check_model_array(arrays, "speech_means", (k, ds), source=source).astype(np.float64)
        obj.speech_covs_ = check_model_array(arrays, "speech_covs", (k, ds, ds), source=source).astype(np.float64)
        obj.active_ = check_model_array(arrays, "active", (k,), source=source).astype(bool)
        obj.n_features_appearance_ = da
        obj.n_features_speech_ = ds
        return obj
