"""A full-covariance Gaussian HMM whose E-step is vectorised over states and sequences.

:class:`BatchedGaussianHMM` is hmmlearn's ``GaussianHMM`` (``covariance_type="full"``,
``implementation="scaling"``; its initialisation, M-step, priors and convergence monitor are
unchanged) with the three per-sequence loops of its E-step replaced:

* the emission log-densities of all frames and states are one matrix product
  (:func:`~hierface.models.gaussian.log_gaussian_densities`) with the states' precision factors
  computed once per parameter update, instead of a Cholesky factorisation and a triangular
  solve per state per sequence;
* the scaled forward and backward recursions run on all sequences at once (one
  ``(sequences, k) @ (k, k)`` product per time step, sequences sorted by length), and the
  expected transition counts are one ``(k, T) @ (T, k)`` product;
* the sufficient statistics of the means and covariances are matrix products of the
  posteriors with the frames and their outer products.

The recursions are hmmlearn's own (``_hmmc.forward_scaling``, ``backward_scaling``,
``compute_scaling_xi_sum``), term for term; only the order of the sums differs, so the
results agree to round-off (tested against hmmlearn).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from hmmlearn.hmm import GaussianHMM

from hierface.models.gaussian import log_gaussian_densities, precision_cholesky, weighted_moments

__all__ = ["BatchedGaussianHMM"]

#: sequences whose recursions run together (bounds the (sequences, length, k) lattices)
_GROUP = 64
#: hmmlearn's underflow threshold of a forward step's sum
_MIN_SUM = 1e-300


class BatchedGaussianHMM(GaussianHMM):
    """hmmlearn ``GaussianHMM`` (full covariance, scaling) with a vectorised E-step.

    Takes the same parameters as ``hmmlearn.hmm.GaussianHMM``; ``covariance_type`` must be
    ``"full"`` and ``implementation`` ``"scaling"``.
    """

    _cache: tuple | None = None

    # -- emissions ------------------------------------------------------------------
    def _precision_factors(self) -> np.ndarray:
        """Precision Cholesky factors of the current covariances, recomputed only when they change."""
        covs = np.asarray(self.covars_, dtype=np.float64)
        if self._cache is not None and self._cache[0].shape == covs.shape and np.array_equal(self._cache[0], covs):
            return self._cache[1]
        try:
            factors = precision_cholesky(covs)
        except np.linalg.LinAlgError:
            factors = np.empty_like(covs)
            eye = np.eye(covs.shape[-1])
            for j, cv in enumerate(covs):  # hmmlearn retries a failing state with min_covar added
                try:
                    factors[j] = precision_cholesky(cv[None])[0]
                except np.linalg.LinAlgError:
                    try:
                        factors[j] = precision_cholesky((cv + self.min_covar * eye)[None])[0]
                    except np.linalg.LinAlgError:
                        raise ValueError("'covars' must be symmetric, positive-definite") from None
        self._cache = (covs.copy(), factors)
        return factors

    def _compute_log_likelihood(self, X: np.ndarray) -> np.ndarray:
        return log_gaussian_densities(X, np.asarray(self.means_, dtype=np.float64), self._precision_factors())

    # -- forward-backward on all sequences -------------------------------------------
    def _forward_backward(self, X: np.ndarray, lengths: Sequence[int] | None, *, posteriors: bool,
                          transitions: bool) -> tuple[float, np.ndarray | None, np.ndarray | None, np.ndarray]:
        """Log-likelihood, posteriors (N, k) in the input order, summed transition posteriors (k, k) and
        the summed first-frame posteriors (k,)."""
        X = np.asarray(X, dtype=np.float64)
        lengths = np.asarray([X.shape[0]] if lengths is None else lengths, dtype=np.int64)
        if lengths.sum() != X.shape[0]:
            raise ValueError(f"lengths array {lengths} doesn't sum to {X.shape[0]} samples")
        k = self.n_components
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        order = np.argsort(-lengths, kind="stable")
        A = np.asarray(self.transmat_, dtype=np.float64)
        pi = np.asarray(self.startprob_, dtype=np.float64)
        post = np.empty((X.shape[0], k)) if posteriors else None
        xi = np.zeros((k, k)) if transitions else None
        first = np.zeros(k)
        log_prob = 0.0
        for g in range(0, order.size, _GROUP):
            seqs = order[g:g + _GROUP]
            lens = lengths[seqs]
            S, L = seqs.size, int(lens[0])
            rows = np.concatenate([np.arange(starts[s], starts[s] + n) for s, n in zip(seqs, lens)])
            valid = np.arange(L)[None, :] < lens[:, None]  # (S, L)
            F = np.zeros((S, L, k))
            with np.errstate(under="ignore"):
                F[valid] = np.exp(self._compute_log_likelihood(X[rows]))
            active = (lens[None, :] > np.arange(L)[:, None]).sum(axis=1)  # sequences longer than t
            fwd = np.zeros((S, L, k))
            scale = np.zeros((S, L))
            a = pi * F[:, 0]
            for t in range(L):
                n = int(active[t])
                if t:
                    a = (fwd[:n, t - 1] @ A) * F[:n, t]
                s = a.sum(axis=1)
                if np.any(s < _MIN_SUM):
                    raise ValueError("forward pass failed with underflow; consider using implementation='log' instead")
                fwd[:n, t] = a / s[:, None]
                scale[:n, t] = 1.0 / s
            log_prob -= float(np.log(scale[valid]).sum())
            if not (posteriors or transitions):
                continue
            bwd = np.zeros((S, L, k))
            last = lens - 1
            bwd[np.arange(S), last] = scale[np.arange(S), last][:, None]
            for t in range(L - 2, -1, -1):
                n = int(active[t + 1])
                bwd[:n, t] = ((F[:n, t + 1] * bwd[:n, t + 1]) @ A.T) * scale[:n, t, None]
            gamma = fwd * bwd
            norm = gamma.sum(axis=2, keepdims=True)
            gamma = np.divide(gamma, norm, out=np.zeros_like(gamma), where=norm > 0)
            first += gamma[:, 0].sum(axis=0)
            if posteriors:
                post[rows] = gamma[valid]
            if transitions and L > 1:
                nxt = (F[:, 1:] * bwd[:, 1:]).reshape(-1, k)  # padding is zero in fwd, F and bwd
                xi += A * (fwd[:, :-1].reshape(-1, k).T @ nxt)
        return log_prob, post, xi, first

    # -- hmmlearn hooks ------------------------------------------------------------------
    def _check_supported(self) -> None:
        if self.covariance_type != "full" or self.implementation != "scaling":
            raise ValueError("BatchedGaussianHMM supports covariance_type='full' with implementation='scaling'")

    def _do_estep(self, X, lengths):
        self._check_supported()
        stats = self._initialize_sufficient_statistics()
        log_prob, post, xi, first = self._forward_backward(X, lengths, posteriors=True, transitions='t' in self.params)
        stats["nobs"] = len(lengths) if lengths is not None else 1
        if "s" in self.params:
            stats["start"] += first
        if "t" in self.params:
            stats["trans"] += xi
        if self._needs_sufficient_statistics_for_mean() or self._needs_sufficient_statistics_for_covars():
            mass, sx, sxx = weighted_moments(X, post)
            stats["post"] += mass
            stats["obs"] += sx
            if self._needs_sufficient_statistics_for_covars():
                stats["obs*obs.T"] += sxx
        return stats, log_prob

    def _score(self, X, lengths=None, *, compute_posteriors):
        self._check_supported()
        self._check()
        log_prob, post, _, _ = self._forward_backward(X, lengths, posteriors=compute_posteriors, transitions=False)
        return log_prob, (post if compute_posteriors else np.empty((0, self.n_components)))
