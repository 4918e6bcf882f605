"""Speech front ends: how each recording's MFCCs are normalised before the speech PCA.

Beyond the thesis (its Sec. 13.2 names speaker normalisation as further work). The speech stage
learns speech -> mouth from one speaker; a front end tries to make another voice's features look
like that speaker's. Each is selected at training time (``hierface train --speech-frontend``) and
stored with the speech model:

``cmn``
    The thesis's: subtract the recording's mean MFCC vector (removes a fixed channel).
``cmvn``
    Subtract the mean *and* divide each coefficient by its standard deviation over the recording.
``vtln``
    Vocal-tract-length normalisation, then CMN: the recording's mel filterbank is warped by the
    factor ``alpha`` (:func:`hierface.speech.mfcc.vtln_warp_hz`, a grid 0.82-1.18) under which its
    CMN features are most likely under a diagonal Gaussian mixture of the training speaker's CMN
    features (:class:`WarpSelector`), the maximum-likelihood warp of Lee & Rose (1996). Training
    recordings are warped the same way, against the mixture fitted to their unwarped features.
``vtln-cmvn``
    The same warp, with CMVN in place of CMN (for the mixture and the output).
``phones``
    ``vtln-cmvn`` plus phone-class tracks from pocketsphinx's speaker-independent phone decoder
    (:mod:`hierface.speech.phones`), scaled by :data:`PHONE_SCALE`, before the PCA. Needs the
    ``pocketsphinx`` package; it has no streaming form (the decoder revises its phones as speech
    goes on), so ``hierface serve`` refuses it.

Every front end but ``cmn`` first floors the log frame energy (the first coefficient, with the
default ``c0="log_energy"``) at :data:`ENERGY_RANGE` below the recording's loudest frame
(:func:`floor_energy`, HTK's ``SILFLOOR``): digital silence (synthetic speech, a muted microphone)
would otherwise give log energies near ``log(1e-10) = -23``, outliers that dominate a variance.

``hierface train`` fits ``vtln`` unless told otherwise (:data:`DEFAULT_FRONTEND`); a
:class:`~hierface.speech.model.SpeechModel` built without a front end, and a model saved before front
ends existed (no ``frontend`` setting), use the thesis's ``cmn`` (:data:`THESIS_FRONTEND`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from hierface.errors import HierfaceError, ModelFileError

__all__ = ["FRONTENDS", "DEFAULT_FRONTEND", "THESIS_FRONTEND", "VTLN_WARPS", "FrontendError", "check_frontend",
           "uses_warp", "uses_variance", "uses_phones", "streamable", "PHONE_SCALE", "ENERGY_RANGE", "floor_energy",
           "WarpSelector"]

#: front-end name -> one line for help texts
FRONTENDS: dict[str, str] = {
    "cmn": "per-recording cepstral mean normalisation (the thesis)",
    "cmvn": "per-recording cepstral mean and variance normalisation",
    "vtln": "vocal-tract-length warp chosen per recording by maximum likelihood, then CMN",
    "vtln-cmvn": "the vtln warp, then CMVN",
    "phones": "vtln-cmvn plus phone-class tracks from pocketsphinx's phone decoder (no live streaming)",
}
#: floor of the log frame energy below the recording's loudest frame, nats: 50 dB (HTK's SILFLOOR),
#: about the range of a quiet studio recording (GRID's clips span 11-13 nats)
ENERGY_RANGE = float(np.log(1e5))
#: weight of the phone-class tracks beside the unit-variance CMVN coefficients: an indicator that is
#: on half of the time then has variance 1, as each coefficient has
PHONE_SCALE = 2.0
#: what ``hierface train`` (and cross-validation, and ``make demo``) fits unless told otherwise: VTLN
#: follows other voices better than the thesis's CMN and is level on the training speaker's own
#: (docs/speech.md, "Which front end, measured")
DEFAULT_FRONTEND = "vtln"
#: the thesis's front end: a :class:`hierface.speech.model.SpeechModel` built without one, and a
#: speech model saved before front ends existed (no ``frontend`` setting), use it
THESIS_FRONTEND = "cmn"
#: the warp factors VTLN chooses from: 0.82 to 1.18 in steps of 0.03 (1.0, the training speaker's own
#: scale, among them); adult vocal tracts differ by up to about 20 % in length
VTLN_WARPS: tuple[float, ...] = tuple(round(0.82 + 0.03 * i, 2) for i in range(13))


class FrontendError(HierfaceError):
    """An unknown speech front end was asked for."""


def check_frontend(name: str) -> str:
    """``name`` if it is a known front end, else a :class:`FrontendError` naming the choices."""
    if name not in FRONTENDS:
        raise FrontendError(f"unknown speech front end {name!r}; choose from {', '.join(FRONTENDS)}")
    return name


def floor_energy(feats: np.ndarray, *, top: float | None = None) -> np.ndarray:
    """Raw MFCCs with column 0 (log frame energy) raised to at least ``top - ENERGY_RANGE``.

    ``top`` defaults to the recording's own highest log energy (a causal caller passes its running
    maximum)."""
    f = np.array(feats, dtype=np.float64)
    if len(f):
        hi = float(f[:, 0].max()) if top is None else float(top)
        f[:, 0] = np.maximum(f[:, 0], hi - ENERGY_RANGE)
    return f


def uses_warp(name: str) -> bool:
    """Whether front end ``name`` warps the filterbank per recording (VTLN)."""
    return check_frontend(name).startswith("vtln") or name == "phones"


def uses_variance(name: str) -> bool:
    """Whether front end ``name`` divides by each coefficient's standard deviation (CMVN)."""
    return check_frontend(name).endswith("cmvn") or name == "phones"


def uses_phones(name: str) -> bool:
    """Whether front end ``name`` appends phone-class tracks (no streaming form)."""
    return check_frontend(name) == "phones"


def streamable(name: str) -> bool:
    """Whether ``hierface serve`` can compute front end ``name`` causally, as audio arrives."""
    return not uses_phones(name)


class WarpSelector:
    """A diagonal Gaussian mixture of the training speaker's features that picks a VTLN warp.

    Parameters
    ----------
    n_components : int
        Mixture components (32).
    warps : sequence of float
        The candidate warp factors.
    random_state : int
        Seed of the mixture's k-means start.

    Attributes
    ----------
    weights_ : (K,) mixture weights
    means_, variances_ : (K, d) component means and diagonal variances
    """

    def __init__(self, *, n_components: int = 32, warps=VTLN_WARPS, random_state: int = 0) -> None:
        self.n_components = int(n_components)
        self.warps = tuple(float(a) for a in warps)
        self.random_state = int(random_state)

    def fit(self, X: np.ndarray) -> "WarpSelector":
        """Fit the mixture to ``(n, d)`` feature rows (all frames of the training speaker)."""
        from sklearn.mixture import GaussianMixture

        X = np.asarray(X, np.float64)
        k = max(1, min(self.n_components, len(X) // 20))
        gmm = GaussianMixture(n_components=k, covariance_type="diag", reg_covar=1e-4, max_iter=200,
                              random_state=self.random_state).fit(X)
        self.weights_ = np.asarray(gmm.weights_, np.float64)
        self.means_ = np.asarray(gmm.means_, np.float64)
        self.variances_ = np.asarray(gmm.covariances_, np.float64)
        return self

    def frame_log_likelihood(self, X: np.ndarray) -> np.ndarray:
        """``log p(x_t)`` of each row of ``(T, d)`` features under the mixture, ``(T,)``."""
        X = np.asarray(X, np.float64)
        inv = 1.0 / self.variances_
        const = np.log(self.weights_) - 0.5 * (np.log(2 * np.pi * self.variances_).sum(axis=1))
        quad = (X**2) @ inv.T - 2.0 * X @ (self.means_ * inv).T + (self.means_**2 * inv).sum(axis=1)
        logp = const[None, :] - 0.5 * quad
        top = logp.max(axis=1, keepdims=True)
        return (top + np.log(np.exp(logp - top).sum(axis=1, keepdims=True)))[:, 0]

    def choose(self, candidates: np.ndarray) -> int:
        """Index of the warp whose ``(T, d)`` features (``candidates[w]``) have the highest mean log-likelihood."""
        scores = [float(self.frame_log_likelihood(c).mean()) for c in candidates]
        return int(np.argmax(scores))

    # -- files -----------------------------------------------------------------------
    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {prefix + "weights": self.weights_, prefix + "means": self.means_,
                prefix + "variances": self.variances_, prefix + "warps": np.asarray(self.warps, np.float64)}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str, *, n_features: int,
                    source: str = "") -> "WarpSelector":
        """Rebuild from :meth:`to_arrays`; :class:`ModelFileError` when an array is missing or misshapen."""
        src = source or "speech model arrays"
        names = ("weights", "means", "variances", "warps")
        missing = [prefix + n for n in names if prefix + n not in arrays]
        if missing:
            raise ModelFileError(f"{src}: VTLN arrays {missing} are missing; retrain the speech stage")
        w, mu, var, warps = (np.asarray(arrays[prefix + n], np.float64) for n in names)
        k = len(w)
        if (w.ndim != 1 or mu.shape != (k, n_features) or var.shape != (k, n_features) or warps.ndim != 1
                or not len(warps) or np.any(var <= 0) or np.any(w <= 0) or np.any(warps <= 0)):
            raise ModelFileError(f"{src}: the VTLN mixture's arrays do not fit together ({k} weights, means "
                                 f"{mu.shape}, variances {var.shape}, {warps.shape} warps); retrain the speech stage")
        sel = cls(n_components=k, warps=tuple(warps))
        sel.weights_, sel.means_, sel.variances_ = w, mu, var
        return sel
