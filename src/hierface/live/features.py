"""Incremental speech features: the speech model's 50 Hz MFCCs, computed as audio arrives.

Speech frame ``j`` covers samples ``[j * hop, j * hop + L)`` (hop 320 and L 320 at 16 kHz: see
:mod:`hierface.speech.mfcc`), so it can be computed as soon as those samples are in:
:class:`StreamingMFCC` keeps the pre-emphasis state and the unfinished tail and returns exactly
the rows :func:`hierface.speech.mfcc.mfcc` gives for the whole signal (the test checks it).

The speech model subtracts each recording's mean MFCC vector (CMN), which needs the whole
recording. :class:`CausalCMN` is the causal replacement used live *and* by the offline path
that must agree with it: a running mean that starts from the training recordings' mean MFCC
vector and follows the stream, ``mu_t = mu_{t-1} + (x_t - mu_{t-1}) / n_t`` with
``n_t = min(prior_frames + t + 1, horizon_frames)`` (a cumulative mean weighted by
``prior_frames`` of the prior, turning into an exponential average over ``horizon_frames``), and
``x_t - mu_t`` is the normalised vector.

The other speech front ends (:mod:`hierface.speech.frontend`) stream the same way; their floor of
the log energy is taken below the stream's loudest frame so far.
:class:`CausalCMVN` (front ends ``cmvn`` and ``vtln-cmvn``) also keeps a running variance with the same weights,
started from the training recordings' variance, and divides by its square root. For the VTLN front ends
the stream's MFCCs are computed under every candidate warp at once, each normalised by its own
causal CMN or CMVN; :class:`CausalWarp` sums each warp's frame log-likelihood under the model's
mixture (with the same forgetting) and, from :data:`WARP_MIN_FRAMES` frames on, uses the warp with
the highest sum (before that, 1.0: the training speaker's own scale). The whole-recording choice of
the offline path may differ in the first seconds; what streams equals :func:`causal_speech_params`.
"""

from __future__ import annotations

import logging

import numpy as np

from hierface.errors import HierfaceError
from hierface.speech.frontend import ENERGY_RANGE, streamable, uses_variance, uses_warp
from hierface.speech.mfcc import mfcc, mfcc_warped

log = logging.getLogger(__name__)

#: prior weight of the training mean, frames (1 s at 50 Hz)
PRIOR_FRAMES = 50
#: memory of the running mean, frames (30 s at 50 Hz)
HORIZON_FRAMES = 1500
#: frames of speech before the live VTLN leaves the warp 1.0 (1 s at 50 Hz)
WARP_MIN_FRAMES = 50


def _mfcc_options(speech_model) -> dict:
    sm = speech_model
    return {"sample_rate": sm.sample_rate, "rate": sm.rate, "win_length_s": sm.win_length_s, "n_mfcc": sm.n_mfcc,
            "n_mels": sm.n_mels, "fmin_hz": sm.fmin_hz, "fmax_hz": sm.fmax_hz, "lifter": sm.lifter, "c0": sm.c0}


class StreamingMFCC:
    """MFCC rows of a signal that arrives in pieces, equal to the batch :func:`~hierface.speech.mfcc.mfcc`.

    Parameters
    ----------
    speech_model : SpeechModel
        Its MFCC settings are used (its sample rate is the stream's).
    warps : sequence of float, optional
        VTLN warp factors: every call then returns ``(len(warps), k, n_mfcc)`` rows, those of
        :func:`~hierface.speech.mfcc.mfcc_warped`.

    Raises
    ------
    HierfaceError
        When the model's hop or window is not a whole number of samples (no exact streaming form).
    """

    def __init__(self, speech_model, *, warps=None) -> None:
        self.warps = None if warps is None else tuple(float(a) for a in warps)
        self.options = _mfcc_options(speech_model)
        self.preemphasis = float(speech_model.preemphasis)
        sr, rate = float(speech_model.sample_rate), float(speech_model.rate)
        hop = sr / rate
        win = speech_model.win_length_s * sr
        if abs(hop - round(hop)) > 1e-9 or abs(win - round(win)) > 1e-9:
            raise HierfaceError(f"the speech model's frames ({hop} samples hop, {win} window) are not whole samples; "
                                "live synthesis needs a 16 kHz, 50 Hz model")
        self.hop, self.win = int(round(hop)), int(round(win))
        self._last = None  # last raw sample (pre-emphasis state)
        self._buf = np.zeros(0)  # pre-emphasised samples not yet consumed by a whole frame
        self._hist = np.zeros(0)  # the consumed samples just before them (the tail's mirror reads them)
        self.n_frames = 0  # rows returned so far
        self.n_samples = 0

    def push(self, samples: np.ndarray) -> np.ndarray:
        """Add mono samples (float, [-1, 1]); return the newly complete MFCC rows ``(k, n_mfcc)``."""
        x = np.asarray(samples, dtype=np.float64).reshape(-1)
        if x.size == 0:
            return self._empty()
        self.n_samples += x.size
        if self.preemphasis:
            prev = x[0] if self._last is None else self._last  # y[0] = x[0], as the batch form
            y = x - self.preemphasis * np.concatenate([[prev], x[:-1]])
            if self._last is None:
                y[0] = x[0]
        else:
            y = x
        self._last = float(x[-1])
        self._buf = np.concatenate([self._buf, y])
        n = 0 if self._buf.size < self.win else (self._buf.size - self.win) // self.hop + 1
        return self._frames(n)

    def _empty(self) -> np.ndarray:
        shape = (0, self.options["n_mfcc"])
        return np.zeros(shape if self.warps is None else (len(self.warps), *shape))

    def _frames(self, n: int, *, buf: np.ndarray | None = None) -> np.ndarray:
        b = self._buf if buf is None else buf
        if n <= 0:
            return self._empty()
        piece = b[: (n - 1) * self.hop + self.win]
        if self.warps is None:
            out = mfcc(piece, preemphasis=0.0, n_frames=n, **self.options)
        else:
            out = mfcc_warped(piece, warps=self.warps, preemphasis=0.0, n_frames=n, **self.options)
        self._hist = np.concatenate([self._hist, b[: n * self.hop]])[-2 * self.win:]
        self._buf = b[n * self.hop:]
        self.n_frames += n
        return out

    def flush(self) -> np.ndarray:
        """The last rows at the end of the stream: ``round(n_samples / hop)`` in all, the tail mirrored
        as the batch form pads it."""
        total = int(np.floor(self.n_samples / self.hop + 0.5))
        n = total - self.n_frames
        if n <= 0 or self._buf.size == 0:
            return self._empty()
        need = (n - 1) * self.hop + self.win
        buf = self._buf
        if buf.size < need:
            whole = np.concatenate([self._hist, buf])  # mirror the signal's end, as the batch form does
            pad = need - buf.size
            whole = np.pad(whole, (0, pad), mode="reflect") if whole.size >= 2 else np.concatenate(
                [whole, np.zeros(pad)])
            buf = whole[self._hist.size:]
        return self._frames(n, buf=buf)


class CausalCMN:
    """Causal cepstral mean normalisation: subtract a running mean started from a prior mean.

    Parameters
    ----------
    prior_mean : (n_mfcc,) array or None
        Mean raw MFCC vector of the training recordings (:func:`training_mfcc_mean`); None starts
        from the first frame.
    prior_frames : weight of the prior in frames (default 50 = 1 s)
    horizon_frames : the running mean's memory once the stream is long, frames (default 1500 = 30 s)
    """

    _STATS = ("mean",)  # the running statistics, widened together by _rows

    def __init__(self, prior_mean: np.ndarray | None, *, prior_frames: int = PRIOR_FRAMES,
                 horizon_frames: int = HORIZON_FRAMES) -> None:
        if horizon_frames < 1 or prior_frames < 0:
            raise HierfaceError("horizon_frames must be >= 1 and prior_frames >= 0")
        self.mean = None if prior_mean is None else np.asarray(prior_mean, dtype=np.float64).copy()
        self.prior_frames = int(prior_frames) if prior_mean is not None else 0
        self.horizon = int(horizon_frames)
        self.t = 0

    def _rows(self, rows: np.ndarray) -> np.ndarray:
        """``rows`` as float ``(..., k, d)``, the statistics widened to its leading axes on first use
        (``(W, k, d)``: one stream under W warps, each normalised on its own)."""
        X = np.asarray(rows, dtype=np.float64)
        shape = X.shape[:-2] + X.shape[-1:]
        for name in self._STATS:
            v = getattr(self, name)
            if v is not None and v.shape != shape:
                setattr(self, name, np.broadcast_to(v, shape).copy())
        return X

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        """Normalise the next rows of the stream, ``(k, d)`` -> ``(k, d)`` (or ``(W, k, d)``, each of
        the W streams by its own running mean)."""
        X = self._rows(rows)
        out = np.empty_like(X)
        for i in range(X.shape[-2]):
            x = X[..., i, :]
            if self.mean is None:
                self.mean = x.copy()
            else:
                n = min(self.prior_frames + self.t + 1, self.horizon)
                self.mean += (x - self.mean) / n
            self.t += 1
            out[..., i, :] = x - self.mean
        return out


class CausalCMVN(CausalCMN):
    """Causal mean and variance normalisation: :class:`CausalCMN` plus a running variance.

    ``v_t = v_{t-1} + ((x_t - mu_{t-1}) (x_t - mu_t) - v_{t-1}) / n_t`` with the same ``n_t``,
    started from ``prior_var`` (weight ``prior_frames``); the output is ``(x_t - mu_t) / sqrt(v_t)``.

    Parameters
    ----------
    prior_mean, prior_var : (n_mfcc,) arrays or None
        Mean and variance of the training recordings' raw MFCCs (:func:`training_mfcc_stats`).
        Without them the statistics start from the stream itself (the first frames are then
        normalised by a variance of few frames, floored at ``min_var``).
    prior_frames, horizon_frames : as :class:`CausalCMN`
    min_var : floor of the variance
    """

    _STATS = ("mean", "var")

    def __init__(self, prior_mean: np.ndarray | None, prior_var: np.ndarray | None, *,
                 prior_frames: int = PRIOR_FRAMES, horizon_frames: int = HORIZON_FRAMES,
                 min_var: float = 1e-6) -> None:
        use_prior = prior_mean is not None and prior_var is not None
        super().__init__(prior_mean if use_prior else None, prior_frames=prior_frames, horizon_frames=horizon_frames)
        self.var = np.asarray(prior_var, np.float64).copy() if use_prior else None
        self.min_var = float(min_var)

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        X = self._rows(rows)
        out = np.empty_like(X)
        for i in range(X.shape[-2]):
            x = X[..., i, :]
            if self.mean is None:
                self.mean, self.var = x.copy(), np.zeros_like(x)
            else:
                n = min(self.prior_frames + self.t + 1, self.horizon)
                prev = self.mean.copy()
                self.mean += (x - prev) / n
                self.var += ((x - prev) * (x - self.mean) - self.var) / n
            self.t += 1
            out[..., i, :] = (x - self.mean) / np.sqrt(np.maximum(self.var, self.min_var))
        return out


class CausalWarp:
    """Causal choice of the VTLN warp: the candidate with the highest forgetting sum of log-likelihoods.

    Parameters
    ----------
    selector : :class:`~hierface.speech.frontend.WarpSelector`
        The model's mixture and candidate warps.
    min_frames : frames before leaving the warp nearest 1.0
    horizon_frames : memory of the sums (frames), as :class:`CausalCMN`
    """

    def __init__(self, selector, *, min_frames: int = WARP_MIN_FRAMES, horizon_frames: int = HORIZON_FRAMES) -> None:
        self.selector = selector
        self.default = int(np.argmin(np.abs(np.asarray(selector.warps) - 1.0)))
        self.scores = np.zeros(len(selector.warps))
        self.min_frames = int(min_frames)
        self.horizon = int(horizon_frames)
        self.t = 0
        self.chosen: list[int] = []

    def __call__(self, candidates: np.ndarray) -> np.ndarray:
        """``(W, k, d)`` normalised rows of every warp -> the ``(k, d)`` rows of the warp chosen per frame."""
        W, k, d = candidates.shape
        # every warp's rows in one call (a call per warp cost more than the mixture's arithmetic)
        ll = self.selector.frame_log_likelihood(candidates.reshape(W * k, d)).reshape(W, k).T  # (k, W)
        out = np.empty(candidates.shape[1:])
        for i in range(ll.shape[0]):
            self.t += 1
            n = min(self.t, self.horizon)
            self.scores += (ll[i] - self.scores) / n
            w = int(np.argmax(self.scores)) if self.t >= self.min_frames else self.default
            self.chosen.append(w)
            out[i] = candidates[w, i]
        return out

    @property
    def warp(self) -> float:
        """The warp factor in use now."""
        return float(self.selector.warps[self.chosen[-1] if self.chosen else self.default])


def raw_mfcc_model(speech_model):
    """A copy of ``speech_model``'s settings without CMN (for raw MFCC vectors)."""
    from hierface.speech.model import SpeechModel

    return SpeechModel(**{**speech_model.get_params(), "cmn": False})


def training_mfcc_mean(speech_model, recordings, *, sample_rate: int) -> np.ndarray:
    """Mean raw MFCC vector over every frame of ``recordings`` (mono signals at ``sample_rate``)."""
    return training_mfcc_stats(speech_model, recordings, sample_rate=sample_rate)[0]


def training_mfcc_stats(speech_model, recordings, *, sample_rate: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of the raw MFCC vectors over every frame of ``recordings``."""
    raw = raw_mfcc_model(speech_model)
    total, sq, n = None, None, 0
    for sig in recordings:
        f = raw.features(np.asarray(sig), sample_rate=sample_rate)
        total = f.sum(axis=0) if total is None else total + f.sum(axis=0)
        sq = (f**2).sum(axis=0) if sq is None else sq + (f**2).sum(axis=0)
        n += len(f)
    if not n:
        raise HierfaceError("no training recordings to take the mean MFCC vector from")
    mean = total / n
    return mean, np.maximum(sq / n - mean**2, 0.0)


def check_streamable(frontend: str) -> None:
    """A :class:`HierfaceError` when speech front end ``frontend`` has no streaming form."""
    if not streamable(frontend):
        raise HierfaceError(f"this model's speech front end {frontend!r} cannot be streamed (its phone decoder "
                            "needs the whole recording); hierface serve streams cmn, cmvn, vtln and vtln-cmvn: "
                            "retrain the speech stage with one of them (hierface train ... --speech-frontend vtln)")


class StreamingSpeech:
    """Audio chunks -> speech-parameter rows (the front end's causal form, then the speech PCA), at 50 Hz.

    Parameters
    ----------
    speech_model : SpeechModel (fitted)
    prior_mean : see :class:`CausalCMN` (a longer vector is cut to the cepstra the stream keeps: the
        first ``k`` cepstra of a filterbank do not depend on how many more are computed)
    prior_var : see :class:`CausalCMVN` (front ends ``cmvn`` and ``vtln``)
    n_mfcc : int, optional
        Give the front end's first ``n_mfcc`` normalised cepstra instead of speech parameters (no PCA:
        the trajectory regressor's input, :func:`hierface.synthesis.pipeline.feature_model`).
    """

    def __init__(self, speech_model, prior_mean: np.ndarray | None, *, prior_var: np.ndarray | None = None,
                 n_mfcc: int | None = None, **cmn_options) -> None:
        self.speech_model = speech_model
        frontend = getattr(speech_model, "frontend", "cmn")
        check_streamable(frontend)
        self.project = not n_mfcc
        if n_mfcc:
            from hierface.synthesis.pipeline import feature_model

            wide = feature_model(speech_model, n_mfcc)
            if wide is None:
                raise HierfaceError(f"the {frontend} front end gives no cepstra without the speech PCA; "
                                    "stream the speech parameters")
            speech_model = wide
        n = speech_model.n_mfcc
        prior_mean = None if prior_mean is None else np.asarray(prior_mean)[:n]
        prior_var = None if prior_var is None else np.asarray(prior_var)[:n]

        def normaliser():
            return (CausalCMVN(prior_mean, prior_var, **cmn_options) if uses_variance(frontend)
                    else CausalCMN(prior_mean, **cmn_options))

        # the energy floor of every front end but cmn, below the stream's loudest frame so far
        self.floor = frontend != "cmn" and speech_model.c0 == "log_energy"
        self.top = -np.inf
        self.warp = None
        if uses_warp(frontend):
            selector = speech_model.warp_selector_
            self.mfcc = StreamingMFCC(speech_model, warps=selector.warps)
            self.warped = normaliser()  # (W, k, d): each warp's rows by their own running statistics
            self.warp = CausalWarp(selector, horizon_frames=cmn_options.get("horizon_frames", HORIZON_FRAMES))
        else:
            self.mfcc = StreamingMFCC(speech_model)
            self.cmn = normaliser()

    def _floor(self, rows: np.ndarray) -> np.ndarray:
        """Raise column 0 (log energy) to the running maximum minus ENERGY_RANGE, frame by frame."""
        if not self.floor:
            return rows
        out = np.array(rows, dtype=np.float64)
        e = out[..., 0]
        flat = e.reshape(-1, e.shape[-1])  # (warps or 1, k): the energy is the same under every warp
        top = np.maximum.accumulate(np.concatenate([[self.top], flat[0]]))[1:]
        self.top = float(top[-1])
        out[..., 0] = np.maximum(e, top - ENERGY_RANGE)
        return out

    def _normalise(self, rows: np.ndarray) -> np.ndarray:
        rows = self._floor(rows)
        if self.warp is None:
            return self.cmn(rows)
        return self.warp(self.warped(rows))

    def _params(self, rows: np.ndarray) -> np.ndarray:
        if not self.project:
            return self._normalise(rows) if rows.shape[-2] else np.zeros((0, rows.shape[-1]))
        if not rows.shape[-2]:
            return np.zeros((0, self.speech_model.n_components_))
        return self.speech_model.pca_.project(self._normalise(rows))

    def push(self, samples: np.ndarray) -> np.ndarray:
        """New speech-parameter rows ``(k, n_components)`` for the new samples."""
        return self._params(self.mfcc.push(samples))

    def flush(self) -> np.ndarray:
        """The last rows at the end of the stream."""
        return self._params(self.mfcc.flush())


def causal_speech_params(speech_model, signal: np.ndarray, prior_mean: np.ndarray | None, *,
                         prior_var: np.ndarray | None = None, n_mfcc: int | None = None,
                         **cmn_options) -> np.ndarray:
    """The speech-parameter track of a whole recording with the causal front end (what the stream gives;
    ``n_mfcc``: its normalised cepstra instead, see :class:`StreamingSpeech`)."""
    s = StreamingSpeech(speech_model, prior_mean, prior_var=prior_var, n_mfcc=n_mfcc, **cmn_options)
    rows = [s.push(signal), s.flush()]
    return np.concatenate(rows)
