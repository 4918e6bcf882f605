"""Hidden Markov Coarticulation Model (thesis Ch. 7 and 8).

Learning (Sec. 7.5):

1. appearance vectors ``c`` are reduced to ``appearance_energy`` (65 %) by PCA
   (Sec. 7.4 / 11.2.1 use the same 120 states / 65 % as the GMM);
2. a ``k``-state full-covariance Gaussian HMM ``lambda_A`` is trained on the
   reduced appearance observations by Baum-Welch (hmmlearn ``GaussianHMM``,
   ``implementation="scaling"``; initial means from 10 iterations of k-means,
   as for the GMM);
3. the state posteriors ``gamma_t(j)`` over the training set give per-state
   speech means (7.5) and covariances (7.6): the dual-input HMM ``lambda_M``
   shares ``lambda_A``'s priors and transitions but emits speech;
4. training frames are strictly assigned to the state with the smallest
   appearance Mahalanobis distance under ``lambda_A`` (Sec. 7.3), giving each
   state its candidate joint vectors ``a = [c; b_m]``.

Synthesis (Sec. 8.4):

1. Viterbi on the new speech through ``lambda_M`` gives a state ``Q_t`` per frame;
2. trellis column ``t`` = the training vectors assigned to ``Q_t``;
3. errors (8.1) at ``t = 1`` and (8.2) for ``t >= 2`` (``b_m^1`` in the printed
   (8.2) read as the input speech at time ``t``);
4. the lowest-error vector of each column (8.3) -> its appearance part (the
   full-energy ``c`` of that training frame);
5. the inverse local-s.d. Gaussian filter of Sec. 8.3
   (:func:`~.smoothing.inverse_sd_gaussian`).

Options beyond the thesis (all off by default): ``trellis="viterbi"`` (a
dynamic programme over the candidates minimising the summed speech cost plus
``smooth_weight`` times the appearance link cost), ``pathlet=L`` (candidates are
runs of ``L`` consecutive training frames, Sec. 11.5), and ``hybrid=True``
(the SAM-HMCM hybrid of the Ch. 7 introduction: Viterbi state selection, then
the SAM in-state projection (6.4)/(6.2) and the SAM median filter).

Degenerate states: a state to which no training frame is strictly assigned
gets, as its candidates, the ``n_fallback`` training frames with the highest
posterior for it. Speech covariances of states with little posterior mass
(``sum_t gamma_t(j) <= d_s``) are shrunk toward the pooled covariance (see
:func:`~.sam.shrunk_speech_covs`).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
from scipy.linalg import solve_triangular
from scipy.spatial.distance import cdist

from hierface.io.model_arrays import check_format, check_model_array, scalar
from hierface.models.gaussian import EnergyPCA, floor_covs, mahalanobis_assign, mahalanobis_sq
from hierface.models.tracks import TrackError, as_track_list, paired_tracks

from .sam import LocalLinear, Projection, shrunk_speech_covs
from .smoothing import gaussian_smooth, inverse_sd_gaussian, median3

log = logging.getLogger(__name__)

__all__ = [
    "HMCM",
    "fit_gaussian_hmm",
    "viterbi",
    "gaussian_log_emissions",
    "thesis_column_errors",
    "trellis_search",
]


# ----------------------------------------------------------------------------
# HMM pieces
# ----------------------------------------------------------------------------
class StandardisedHMM:
    """A Gaussian HMM fitted on standardised data, seen in the data's own units.

    ``means_`` and ``covars_`` are in the units of the data; :meth:`score` and
    :meth:`predict_proba` take raw data (the log-likelihood includes the
    Jacobian of the standardisation, so it is the raw data's likelihood).
    """

    def __init__(self, hmm: Any, mu: np.ndarray, sd: np.ndarray) -> None:
        self._hmm, self._mu, self._sd = hmm, mu, sd
        self.startprob_ = np.asarray(hmm.startprob_, dtype=np.float64)
        self.transmat_ = np.asarray(hmm.transmat_, dtype=np.float64)
        self.means_ = np.asarray(hmm.means_, dtype=np.float64) * sd + mu
        covs = np.asarray(hmm.covars_, dtype=np.float64) * np.outer(sd, sd)[None]
        self.covars_ = 0.5 * (covs + np.transpose(covs, (0, 2, 1)))
        self.monitor_ = hmm.monitor_

    def _std(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, dtype=np.float64) - self._mu) / self._sd

    def score(self, X: np.ndarray, lengths: Sequence[int] | None = None) -> float:
        X = np.asarray(X, dtype=np.float64)
        return float(self._hmm.score(self._std(X), lengths)) - X.shape[0] * float(np.log(self._sd).sum())

    def predict_proba(self, X: np.ndarray, lengths: Sequence[int] | None = None) -> np.ndarray:
        return self._hmm.predict_proba(self._std(X), lengths)


def fit_gaussian_hmm(
    X: np.ndarray,
    lengths: Sequence[int],
    *,
    n_states: int,
    n_iter: int = 20,
    tol: float = 1e-2,
    kmeans_iter: int = 10,
    reg_covar: float = 1e-3,
    random_state: int = 0,
) -> Any:
    """Train a full-covariance Gaussian HMM by Baum-Welch (hmmlearn, scaling implementation, with the
    E-step vectorised: :class:`~.gaussian_hmm.BatchedGaussianHMM`).

    Initial means: ``kmeans_iter`` iterations of k-means (k-means++ seed, one
    run, ``random_state``); initial covariances: the data covariance; uniform
    start and transition probabilities (hmmlearn's defaults). The HMM is fitted
    on standardised data (each dimension to zero mean, unit variance) and
    mapped back, so ``reg_covar`` (hmmlearn's ``min_covar`` and inverse-Wishart
    ``covars_prior``) is in units of each dimension's variance. Baum-Welch runs
    one iteration at a time and keeps the last valid model should a state
    degenerate (a non-positive-definite or NaN update).

    Returns
    -------
    StandardisedHMM
        The fitted hmmlearn model, seen in the data's units; ``n_iter_`` Baum-Welch
        iterations were kept (``converged_`` when the gain fell below ``tol``).
    """
    from sklearn.cluster import KMeans

    from .gaussian_hmm import BatchedGaussianHMM

    X = np.asarray(X, dtype=np.float64)
    if X.shape[0] < n_states:
        raise TrackError(f"cannot train {n_states} HMM states on {X.shape[0]} frames; use fewer states")
    # Fit in standardised units (zero mean, unit variance per dimension): appearance
    # parameters span several orders of magnitude, and hmmlearn's M-step loses
    # positive-definiteness to cancellation on raw values. The model is mapped back
    # to the data's units afterwards, so callers never see the standardisation.
    mu = X.mean(axis=0)
    sd = X.std(axis=0)
    sd = np.where(sd > 1e-12, sd, 1.0)
    Xs = (X - mu) / sd
    km = KMeans(n_clusters=n_states, init="k-means++", n_init=1, max_iter=int(kmeans_iter), random_state=random_state)
    km.fit(Xs)
    hl = logging.getLogger("hmmlearn")
    old_level = hl.level
    hl.setLevel(logging.ERROR)  # its "not converging" chatter; we log convergence ourselves
    reg = float(reg_covar)
    d = Xs.shape[1]
    # Inverse-Wishart prior worth one pseudo-frame of covariance ``reg * I`` per state: hmmlearn's
    # full-covariance M-step is ``(covars_prior + S_j) / (covars_weight - d + sum_t gamma_t(j))``, so a
    # *scalar* covars_prior (added to every entry: a rank-one matrix) with covars_weight = 1 is no ridge
    # at all, and a state that loses its frames gets a singular covariance (Baum-Welch then stopped after
    # 1-9 of its 20 iterations on the synthetic speaker). With this prior every update is positive definite.
    hmm = BatchedGaussianHMM(
        n_components=n_states,
        covariance_type="full",
        min_covar=reg,
        covars_prior=reg * np.eye(d),
        covars_weight=d + 1,
        n_iter=1,
        tol=tol,
        random_state=random_state,
        implementation="scaling",
        init_params="stc",
        params="stmc",
    )
    hmm.means_ = np.asarray(km.cluster_centers_, dtype=np.float64)
    keys = ("startprob_", "transmat_", "means_", "_covars_")
    # Baum-Welch one iteration at a time, keeping the last valid model: a state that
    # loses (almost) all its frames can make hmmlearn's next M-step non-positive-definite
    # or NaN; then training stops at the previous iteration instead of failing.
    good = None
    last = -np.inf
    iters, converged = 0, False
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for it in range(max(1, int(n_iter))):
                try:
                    hmm.fit(Xs, lengths=list(lengths))
                    ok = all(np.all(np.isfinite(getattr(hmm, k))) for k in keys)
                    if ok:
                        np.linalg.cholesky(hmm.covars_)  # the next E-step needs positive-definite covariances
                except (ValueError, np.linalg.LinAlgError) as exc:
                    log.info("HMM update failed: %s", exc)
                    ok = False
                if not ok:
                    if good is None:
                        raise TrackError(f"HMM training failed at its first iteration with {n_states} states; "
                                         "use fewer states (--states)")
                    for k, v in good.items():
                        setattr(hmm, k, v)
                    log.warning("HMM: a state degenerated at iteration %d; keeping iteration %d", it + 1, it)
                    break
                good = {k: np.array(getattr(hmm, k), copy=True) for k in keys}
                iters = it + 1
                hmm.init_params = ""  # continue from the current parameters
                score = float(hmm.monitor_.history[-1]) if hmm.monitor_.history else -np.inf
                if np.isfinite(last) and score - last < tol:
                    converged = True
                    break
                last = score
    finally:
        hl.setLevel(old_level)
    log.info("HMM: %d states, %d Baum-Welch iterations, converged=%s", n_states, iters, converged)
    out = StandardisedHMM(hmm, mu, sd)
    out.n_iter_, out.converged_ = iters, converged
    return out


def gaussian_log_emissions(X: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """log N(x_t; mu_j, Sigma_j) for every frame and state, (T, k)."""
    d = X.shape[1]
    m2 = mahalanobis_sq(X, means, covs)
    logdet = np.array([np.linalg.slogdet(c)[1] for c in covs])
    return -0.5 * (m2 + logdet[None, :] + d * np.log(2.0 * np.pi))


def viterbi(log_start: np.ndarray, log_trans: np.ndarray, log_emis: np.ndarray) -> np.ndarray:
    """Most probable state path (log domain).

    Parameters
    ----------
    log_start : (k,)
    log_trans : (k, k), ``log P(q_{t+1}=j | q_t=i)`` at ``[i, j]``
    log_emis : (T, k)

    Returns
    -------
    (T,) int64 path; ties go to the lowest state index.
    """
    T, k = log_emis.shape
    delta = log_start + log_emis[0]
    back = np.empty((T, k), dtype=np.int64)
    back[0] = 0
    for t in range(1, T):
        scores = delta[:, None] + log_trans  # (i, j)
        back[t] = np.argmax(scores, axis=0)
        delta = scores[back[t], np.arange(k)] + log_emis[t]
    path = np.empty(T, dtype=np.int64)
    path[-1] = int(np.argmax(delta))
    for t in range(T - 1, 0, -1):
        path[t - 1] = back[t, path[t]]
    return path


# ----------------------------------------------------------------------------
# trellis (Sec. 8.2)
# ----------------------------------------------------------------------------
def _whiten(X: np.ndarray, chol: np.ndarray) -> np.ndarray:
    """Rows of ``X`` mapped by ``L^{-1}`` so Euclidean distance = Mahalanobis under ``L L^T``."""
    return solve_triangular(chol, np.atleast_2d(X).T, lower=True, check_finite=False).T


def _link_sums(prev_w: np.ndarray, cur_w: np.ndarray) -> np.ndarray:
    """``sum_i |prev_w[i] - cur_w[j]|^2`` for every ``j`` (= ``cdist(prev_w, cur_w, "sqeuclidean").sum(axis=0)``).

    Centred on the previous points' mean ``m``: ``sum_i |p_i - m|^2 + r |c_j - m|^2``, an identity
    that costs O((r + p) d) instead of the (r, p) distance table, and keeps the rounding of the
    distances' scale (no large squared norms cancel).
    """
    mu = prev_w.mean(axis=0)
    dp = prev_w - mu
    dc = cur_w - mu
    return np.einsum("ij,ij->", dp, dp) + prev_w.shape[0] * np.einsum("ij,ij->i", dc, dc)


def thesis_column_errors(
    prev_app: np.ndarray | None,
    cur_app: np.ndarray,
    cur_speech: np.ndarray,
    speech_in: np.ndarray,
    app_cov: np.ndarray,
    speech_cov: np.ndarray,
) -> np.ndarray:
    """Errors of the candidates of one trellis column, (8.1) or (8.2).

    Parameters
    ----------
    prev_app : (r, d_A) or None
        Appearance parts ``c_{t-1}^i`` of *all* candidates of the previous
        column; ``None`` at ``t = 1``, giving (8.1).
    cur_app : (p, d_A)
        Appearance parts ``c_t^j`` of this column's candidates.
    cur_speech : (p, d_s)
        Speech parts ``b_m^j``.
    speech_in : (d_s,)
        Input speech at time ``t``.
    app_cov : (d_A, d_A)
        ``Sigma_A^{Q_t}`` (appearance covariance of this column's state).
    speech_cov : (d_s, d_s)
        ``Sigma_M^{Q_t}``.

    Returns
    -------
    (p,) errors: ``m_M(b^j - b_t)`` at ``t = 1``;
    ``[sum_i m_A(c_{t-1}^i - c_t^j)] * m_M(b^j - b_t)`` after, with ``m`` the
    squared Mahalanobis distance.
    """
    Ls = np.linalg.cholesky(speech_cov)
    ws = _whiten(np.atleast_2d(cur_speech) - np.asarray(speech_in)[None, :], Ls)
    e_speech = np.einsum("ij,ij->i", ws, ws)
    if prev_app is None:
        return e_speech
    La = np.linalg.cholesky(app_cov)
    link = cdist(_whiten(prev_app, La), _whiten(cur_app, La), "sqeuclidean")  # (r, p)
    return link.sum(axis=0) * e_speech


def trellis_search(
    states: np.ndarray,
    speech_in: np.ndarray,
    members: Sequence[np.ndarray],
    train_app: np.ndarray,
    train_speech: np.ndarray,
    seq_end: np.ndarray,
    app_covs: np.ndarray,
    speech_covs: np.ndarray,
    *,
    method: Literal["thesis", "viterbi"] = "thesis",
    pathlet: int = 1,
    smooth_weight: float = 1.0,
    top_k: int = 1,
) -> np.ndarray:
    """Choose a training frame for every output frame from the state trellis.

    Output frames are grouped into segments of ``pathlet`` frames (the last
    may be shorter). The column of segment ``[t0, t0 + L)`` holds the training
    frames assigned to state ``Q_{t0}``; a candidate starting at training frame
    ``s`` supplies frames ``s, s+1, ...`` (clipped at the end of its
    observation). With ``pathlet=1`` every frame is its own column, as in the thesis.

    Costs, with ``m`` the squared Mahalanobis distance:

    * speech cost of candidate ``s``: ``sum_u m(b_{s+u} - b_in_{t0+u}; Sigma_M^{Q_{t0+u}})``;
    * link cost from previous candidate ``i`` to ``s``:
      ``m(c_{last(i)} - c_s; Sigma_A^{Q_{t0}})`` (reduced appearance).

    ``method="thesis"``: (8.1) for the first column, (8.2) afterwards
    (sum of links from *all* previous candidates times the speech cost), and
    the cheapest candidate of each column (8.3) independently.
    ``method="viterbi"``: the path minimising ``sum speech + smooth_weight * sum link``
    by dynamic programming.

    ``top_k > 1`` (``method="thesis"`` only; an option, not the thesis) returns the ``k``
    lowest-error candidates of every column, best first (fewer when a column is smaller:
    the best is then repeated), for averaging.

    Returns
    -------
    (T,) int64 indices into the training frames, or (T, top_k) with ``top_k > 1``.
    """
    T = states.shape[0]
    L = max(int(pathlet), 1)
    starts = list(range(0, T, L))
    # whitening by the inverse Cholesky factors: x L^-T, one small matrix product per column
    white_a = np.linalg.inv(np.linalg.cholesky(app_covs)).transpose(0, 2, 1)
    white_s = np.linalg.inv(np.linalg.cholesky(speech_covs)).transpose(0, 2, 1)
    K = max(int(top_k), 1)
    if K > 1 and method != "thesis":
        raise ValueError("top_k > 1 needs method='thesis'")
    out = np.empty((T, K) if K > 1 else T, dtype=np.int64)

    def frames_of(cands: np.ndarray, n: int) -> np.ndarray:  # (p, n) training indices
        idx = cands[:, None] + np.arange(n)[None, :]
        return np.minimum(idx, seq_end[cands][:, None])

    cols: list[np.ndarray] = []
    speech_costs: list[np.ndarray] = []
    for t0 in starts:
        n = min(L, T - t0)
        cands = members[int(states[t0])]
        fr = frames_of(cands, n)
        sc = np.zeros(cands.shape[0])
        for u in range(n):
            q = int(states[t0 + u])
            w = (train_speech[fr[:, u]] - speech_in[t0 + u]) @ white_s[q]
            sc += np.einsum("ij,ij->i", w, w)
        cols.append(fr)
        speech_costs.append(sc)

    def whitened_ends(c: int) -> tuple[np.ndarray, np.ndarray]:  # previous column's last, this column's first
        W = white_a[int(states[starts[c]])]
        return train_app[cols[c - 1][:, -1]] @ W, train_app[cols[c][:, 0]] @ W

    def links(c: int) -> np.ndarray:  # (r, p) link costs into column c
        return cdist(*whitened_ends(c), "sqeuclidean")

    if method == "thesis":
        for c, t0 in enumerate(starts):
            E = speech_costs[c] if c == 0 else _link_sums(*whitened_ends(c)) * speech_costs[c]
            if K > 1:
                order = np.argsort(E, kind="stable")[:K]
                order = np.concatenate([order, np.full(K - order.size, order[0])])
                out[t0 : t0 + cols[c].shape[1]] = cols[c][order].T
                continue
            j = int(np.argmin(E))
            out[t0 : t0 + cols[c].shape[1]] = cols[c][j]
    elif method == "viterbi":
        D = speech_costs[0].copy()
        backs: list[np.ndarray] = [np.zeros(0, dtype=np.int64)]
        for c in range(1, len(starts)):
            tot = D[:, None] + float(smooth_weight) * links(c)
            b = np.argmin(tot, axis=0)
            D = tot[b, np.arange(tot.shape[1])] + speech_costs[c]
            backs.append(b)
        j = int(np.argmin(D))
        for c in range(len(starts) - 1, -1, -1):
            t0 = starts[c]
            out[t0 : t0 + cols[c].shape[1]] = cols[c][j]
            if c > 0:
                j = int(backs[c][j])
    else:
        raise ValueError(f"method must be 'thesis' or 'viterbi', got {method!r}")
    return out


# ----------------------------------------------------------------------------
# HMCM
# ----------------------------------------------------------------------------
class HMCM:
    """Hidden Markov Coarticulation Model: dual-input HMM + trellis search (Ch. 7-8).

    Parameters
    ----------
    n_states : int
        HMM states ``k``. Sec. 7.4 chooses it with the same trial search as
        the GMM (:func:`~.gmm.select_k` with ``model="hmm"``); Sec. 11.2.1
        reports the result: 120 states at 65 % appearance energy (default).
    appearance_energy : float
        Energy of the appearance PCA the HMM is trained on (65 %). Candidates
        are output with their *full* appearance vectors.
    n_iter, tol : int, float
        Baum-Welch iterations / tolerance (hmmlearn).
    kmeans_iter : int
        k-means iterations for the initial state means (10).
    reg_covar : float
        Relative ridge for the HMM covariances and the speech covariances.
    trellis : {"thesis", "viterbi"}
        Trellis search: greedy (8.1)-(8.3) (thesis) or dynamic programming.
    pathlet : int
        Candidate run length ``L`` (1 = thesis; 3-5 suggested in Sec. 11.5).
    smooth_weight : float
        Weight of the appearance link cost in ``trellis="viterbi"``.
    hybrid : bool
        SAM-HMCM hybrid: per-state joint PCA + (6.4)/(6.2) instead of the trellis.
    joint_energy, projection, speech_weight :
        The hybrid's per-state joint PCA (see :class:`~.sam.LocalLinear`).
    postprocess : {"auto", "inverse_sd", "median3", "gaussian", "none"}
        ``"auto"``: inverse local-s.d. Gaussian (Sec. 8.3) for the trellis,
        width-3 median (Sec. 6.3) for the hybrid. ``"gaussian"`` (option): a fixed
        Gaussian of ``smooth_sigma`` frames (:func:`~.smoothing.gaussian_smooth`).
    n_fallback : int
        Candidates given to states that receive no training frame by (7.3).
    average : int
        Option (1 = thesis): output the mean appearance of the ``average`` lowest-error
        candidates of each column of the thesis trellis instead of the single best, an
        estimate of the conditional mean that does not copy one training frame's
        tracking jitter.
    random_state : int
        Seed of the k-means start and of hmmlearn.

    The synthesis-time options (``trellis``, ``pathlet``, ``smooth_weight``,
    ``hybrid``, ``postprocess``, ``average``, ``smooth_sigma``) are not used by :meth:`fit` and may be changed
    on a fitted model to compare variants without re-training.

    Attributes
    ----------
    appearance_pca_ : EnergyPCA
    startprob_ : (k,)   pi, shared by lambda_A and lambda_M
    transmat_ : (k, k)   zeta, shared
    app_means_, app_covs_ : (k, d_A), (k, d_A, d_A)   lambda_A emissions (reduced appearance)
    speech_means_, speech_covs_ : (k, d_s), (k, d_s, d_s)   lambda_M emissions (7.5), (7.6)
    state_mass_ : (k,)   sum_t gamma_t(j)
    labels_ : (N,)   strict state of each training frame (7.3)
    members_ : list of (n_j,) int arrays   trellis candidates per state
    train_app_ : (N, d_a)   full appearance of the training frames
    train_app_reduced_ : (N, d_A)
    train_speech_ : (N, d_s)
    seq_end_ : (N,)   index of the last frame of each frame's observation
    local_ : LocalLinear   per-state joint PCA (used by the hybrid)
    nll_ : float   negative log-likelihood of the training appearance under lambda_A
    """

    def __init__(
        self,
        *,
        n_states: int = 120,
        appearance_energy: float = 0.65,
        n_iter: int = 20,
        tol: float = 1e-2,
        kmeans_iter: int = 10,
        reg_covar: float = 1e-3,
        trellis: Literal["thesis", "viterbi"] = "thesis",
        pathlet: int = 1,
        smooth_weight: float = 1.0,
        hybrid: bool = False,
        joint_energy: float = 0.9,
        projection: Projection = "transpose",
        speech_weight: float = 1.0,
        postprocess: Literal["auto", "inverse_sd", "median3", "gaussian", "none"] = "auto",
        n_fallback: int = 5,
        average: int = 1,
        smooth_sigma: float = 2.0,
        random_state: int = 0,
    ) -> None:
        self.n_states = n_states
        self.appearance_energy = appearance_energy
        self.n_iter = n_iter
        self.tol = tol
        self.kmeans_iter = kmeans_iter
        self.reg_covar = reg_covar
        self.trellis = trellis
        self.pathlet = pathlet
        self.smooth_weight = smooth_weight
        self.hybrid = hybrid
        self.joint_energy = joint_energy
        self.projection = projection
        self.speech_weight = speech_weight
        self.postprocess = postprocess
        self.n_fallback = n_fallback
        self.average = average
        self.smooth_sigma = smooth_sigma
        self.random_state = random_state
        self._local: LocalLinear | None = None

    @property
    def local_(self) -> LocalLinear:
        """The hybrid's per-state joint PCA, fitted on first use (a loaded model that never runs the
        hybrid does not pay for it)."""
        if self._local is None:
            self._fit_local()
        return self._local

    @local_.setter
    def local_(self, value: LocalLinear) -> None:
        self._local = value

    # -- learning ---------------------------------------------------------
    def fit(self, A_list: np.ndarray | Sequence[np.ndarray], S_list: np.ndarray | Sequence[np.ndarray]) -> HMCM:
        """Build lambda_A, lambda_M and the state candidates (Sec. 7.5).

        Parameters
        ----------
        A_list : list of (T_i, d_a) arrays   50 Hz appearance observations
        S_list : list of (T_i, d_s) arrays   matching 50 Hz speech observations

        Returns
        -------
        self
        """
        A, S = paired_tracks(A_list, S_list)
        lengths = np.array([a.shape[0] for a in A], dtype=np.int64)
        C = np.concatenate(A)
        B = np.concatenate(S)
        N = C.shape[0]
        k = int(self.n_states)
        self.appearance_pca_ = EnergyPCA(energy=self.appearance_energy).fit(C)
        Z = self.appearance_pca_.transform(C)
        log.info("HMCM: %d frames in %d observations, appearance %d -> %d dims, %d states",
                 N, len(A), C.shape[1], Z.shape[1], k)
        hmm = fit_gaussian_hmm(
            Z,
            lengths,
            n_states=k,
            n_iter=self.n_iter,
            tol=self.tol,
            kmeans_iter=self.kmeans_iter,
            reg_covar=self.reg_covar,
            random_state=self.random_state,
        )
        self.startprob_ = np.asarray(hmm.startprob_, dtype=np.float64)
        self.transmat_ = np.asarray(hmm.transmat_, dtype=np.float64)
        self.app_means_ = np.asarray(hmm.means_, dtype=np.float64)
        # hmmlearn can leave nearly unvisited states with (numerically) indefinite
        # covariances; floor the eigenvalues at the same relative ridge
        floor = float(self.reg_covar) * max(float(Z.var(axis=0).mean()), 1e-300)
        self.app_covs_ = floor_covs(np.asarray(hmm.covars_, dtype=np.float64), floor)
        self.nll_ = float(-hmm.score(Z, lengths))
        gamma = hmm.predict_proba(Z, lengths)  # (N, k), gamma_t(j)
        # (7.5), (7.6)
        self.speech_means_, self.speech_covs_, self.state_mass_ = shrunk_speech_covs(
            B, gamma, reg_covar=self.reg_covar
        )
        # (7.3): strict appearance assignment
        self.labels_ = mahalanobis_assign(Z, self.app_means_, self.app_covs_)
        members: list[np.ndarray] = []
        n_empty = 0
        for j in range(k):
            m = np.flatnonzero(self.labels_ == j)
            if m.size == 0:
                n_empty += 1
                nf = min(int(self.n_fallback), N)
                m = np.sort(np.argsort(-gamma[:, j], kind="stable")[:nf])
            members.append(m.astype(np.int64))
        if n_empty:
            log.info("HMCM: %d states got no frame by (7.3); using their %d most probable frames", n_empty,
                     self.n_fallback)
        self.members_ = members
        self.train_app_ = C
        self.train_app_reduced_ = Z
        self.train_speech_ = B
        self.seq_end_ = np.repeat(np.cumsum(lengths) - 1, lengths).astype(np.int64)
        self.lengths_ = lengths
        self._fit_local()
        return self

    def _fit_local(self) -> None:
        idx = np.concatenate(self.members_)
        lab = np.concatenate([np.full(m.size, j, dtype=np.int64) for j, m in enumerate(self.members_)])
        self.local_ = LocalLinear(
            int(self.n_states),
            joint_energy=self.joint_energy,
            projection=self.projection,
            speech_weight=float(self.speech_weight),
        ).fit(self.train_app_[idx], self.train_speech_[idx], lab)

    # -- synthesis -------------------------------------------------------
    def decode_states(self, S: np.ndarray) -> np.ndarray:
        """Viterbi state sequence of speech ``S`` (T, d_s) through lambda_M."""
        self._check_fitted()
        (S,) = as_track_list(S, name="S")
        self._check_speech(S)
        with np.errstate(divide="ignore"):
            ls = np.log(self.startprob_)
            lt = np.log(self.transmat_)
        return viterbi(ls, lt, gaussian_log_emissions(S, self.speech_means_, self.speech_covs_))

    def trellis_path(self, S: np.ndarray, *, top_k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """States ``Q`` (T,) and chosen training-frame indices (T,) for speech ``S``
        ((T, top_k), best first, with ``top_k > 1``; thesis trellis only)."""
        Q = self.decode_states(S)
        S = np.asarray(S, dtype=np.float64)
        src = trellis_search(
            Q,
            S,
            self.members_,
            self.train_app_reduced_,
            self.train_speech_,
            self.seq_end_,
            self.app_covs_,
            self.speech_covs_,
            method=self.trellis,
            pathlet=self.pathlet,
            smooth_weight=self.smooth_weight,
            top_k=top_k,
        )
        return Q, src

    def predict(
        self, S: np.ndarray, *, return_states: bool = False, postprocess: bool | None = None
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Synthesise an appearance track (T, d_a) from speech ``S`` (T, d_s) (Sec. 8.4).

        Parameters
        ----------
        S : (T, d_s) 50 Hz speech parameters
        return_states : bool
            Also return the Viterbi state sequence ``Q`` (T,).
        postprocess : bool or None
            ``False`` returns the raw trellis / hybrid output; ``None`` or
            ``True`` apply ``self.postprocess``.
        """
        self._check_fitted()
        if self.trellis not in ("thesis", "viterbi"):
            raise ValueError(f"trellis must be 'thesis' or 'viterbi', got {self.trellis!r}")
        if self.postprocess not in ("auto", "inverse_sd", "median3", "gaussian", "none"):
            raise ValueError(f"unknown postprocess {self.postprocess!r}")
        (S,) = as_track_list(S, name="S")
        self._check_speech(S)
        if self.hybrid:
            Q = self.decode_states(S)
            A_hat = self.local_.predict(S, Q)
        elif int(self.average) > 1:
            Q, src = self.trellis_path(S, top_k=int(self.average))
            A_hat = self.train_app_[src].mean(axis=1)
        else:
            Q, src = self.trellis_path(S)
            A_hat = self.train_app_[src].copy()
        mode = self.postprocess
        if mode == "auto":
            mode = "median3" if self.hybrid else "inverse_sd"
        if postprocess is False:
            mode = "none"
        if mode == "inverse_sd":
            A_hat = inverse_sd_gaussian(A_hat)
        elif mode == "median3":
            A_hat = median3(A_hat)
        elif mode == "gaussian":
            A_hat = gaussian_smooth(A_hat, sigma=float(self.smooth_sigma))
        return (A_hat, Q) if return_states else A_hat

    def _check_fitted(self) -> None:
        if not hasattr(self, "members_"):
            raise TrackError("this HMCM is not fitted yet; call fit(A_list, S_list) first")

    def _check_speech(self, S: np.ndarray) -> None:
        ds = self.speech_means_.shape[1]
        if S.shape[1] != ds:
            raise TrackError(f"speech track has {S.shape[1]} parameters per frame; this HMCM was trained with {ds}")

    # -- serialisation ---------------------------------------------------
    _HP_INT = ("n_states", "n_iter", "kmeans_iter", "pathlet", "n_fallback", "random_state")
    # later options (type = the default's type): files written before them load with the default
    _HP_OPTIONAL = {"average": 1, "smooth_sigma": 2.0}
    _HP_FLOAT = ("appearance_energy", "tol", "reg_covar", "smooth_weight", "joint_energy", "speech_weight")
    _HP_STR = ("trellis", "projection", "postprocess")

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Hyper-parameters and learned arrays for :func:`hierface.io.files.write_npz`."""
        self._check_fitted()
        out: dict[str, np.ndarray] = {"format": np.asarray("hierface.HMCM"), "version": np.asarray(1)}
        for n in self._HP_INT:
            out[f"hp_{n}"] = np.asarray(int(getattr(self, n)))
        for n in self._HP_FLOAT:
            out[f"hp_{n}"] = np.asarray(float(getattr(self, n)))
        for n in self._HP_STR:
            out[f"hp_{n}"] = np.asarray(str(getattr(self, n)))
        out["hp_hybrid"] = np.asarray(bool(self.hybrid))
        for n, default in self._HP_OPTIONAL.items():
            out[f"hp_{n}"] = np.asarray(type(default)(getattr(self, n)))
        sizes = np.array([m.size for m in self.members_], dtype=np.int64)
        out.update(
            {
                "startprob": self.startprob_,
                "transmat": self.transmat_,
                "app_means": self.app_means_,
                "app_covs": self.app_covs_,
                "speech_means": self.speech_means_,
                "speech_covs": self.speech_covs_,
                "state_mass": self.state_mass_,
                "labels": self.labels_,
                "member_index": np.concatenate(self.members_),
                "member_sizes": sizes,
                "train_app": self.train_app_,
                "train_app_reduced": self.train_app_reduced_,
                "train_speech": self.train_speech_,
                "lengths": self.lengths_,
                "nll": np.asarray(self.nll_),
            }
        )
        out.update(self.appearance_pca_.to_arrays("apca_"))
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], *, source: str = "") -> HMCM:
        """Rebuild a fitted HMCM from :meth:`to_arrays` output; raises ModelFileError on any mismatch."""
        from hierface.errors import ModelFileError

        check_format(arrays, "HMCM", source=source)
        kw: dict[str, Any] = {}
        for n in cls._HP_INT:
            kw[n] = int(scalar(arrays, f"hp_{n}", source=source))
        for n in cls._HP_FLOAT:
            kw[n] = float(scalar(arrays, f"hp_{n}", source=source))
        for n in cls._HP_STR:
            kw[n] = str(scalar(arrays, f"hp_{n}", source=source))
        kw["hybrid"] = bool(scalar(arrays, "hp_hybrid", source=source))
        for n, default in cls._HP_OPTIONAL.items():
            kw[n] = type(default)(scalar(arrays, f"hp_{n}", source=source)) if f"hp_{n}" in arrays else default
        obj = cls(**kw)
        k = obj.n_states
        g = lambda name, shape: check_model_array(arrays, name, shape, source=source)  # noqa: E731
        obj.appearance_pca_ = EnergyPCA.from_arrays(arrays, "apca_", source=source)
        dA = obj.appearance_pca_.n_components
        da = obj.appearance_pca_.mean_.shape[0]
        obj.startprob_ = g("startprob", (k,)).astype(np.float64)
        obj.transmat_ = g("transmat", (k, k)).astype(np.float64)
        obj.app_means_ = g("app_means", (k, dA)).astype(np.float64)
        obj.app_covs_ = g("app_covs", (k, dA, dA)).astype(np.float64)
        obj.speech_means_ = g("speech_means", (k, None)).astype(np.float64)
        ds = obj.speech_means_.shape[1]
        obj.speech_covs_ = g("speech_covs", (k, ds, ds)).astype(np.float64)
        obj.state_mass_ = g("state_mass", (k,)).astype(np.float64)
        obj.train_app_ = g("train_app", (None, da)).astype(np.float64)
        N = obj.train_app_.shape[0]
        obj.train_app_reduced_ = g("train_app_reduced", (N, dA)).astype(np.float64)
        obj.train_speech_ = g("train_speech", (N, ds)).astype(np.float64)
        obj.labels_ = g("labels", (N,)).astype(np.int64)
        obj.lengths_ = g("lengths", (None,)).astype(np.int64)
        if obj.lengths_.sum() != N or np.any(obj.lengths_ < 1):
            raise ModelFileError(f"{source}: observation lengths do not add up to {N} training frames")
        sizes = g("member_sizes", (k,)).astype(np.int64)
        idx = g("member_index", (int(sizes.sum()),)).astype(np.int64)
        if np.any(sizes < 1) or np.any(idx < 0) or np.any(idx >= N):
            raise ModelFileError(f"{source}: state candidate lists are damaged")
        obj.members_ = np.split(idx, np.cumsum(sizes)[:-1])
        obj.seq_end_ = np.repeat(np.cumsum(obj.lengths_) - 1, obj.lengths_).astype(np.int64)
        obj.nll_ = float(scalar(arrays, "nll", source=source))
        obj._local = None  # the hybrid's local models are refitted from the members when first used
        return obj
