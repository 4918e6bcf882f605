"""The speech model: MFCC -> per-recording normalisation -> PCA (thesis Sec. 4.9, eqs 4.24-4.25).

The normalisation is the model's speech *front end* (:mod:`hierface.speech.frontend`): the
thesis's cepstral mean normalisation (``cmn``, the default and what every model saved before
front ends existed uses), mean and variance normalisation (``cmvn``) or vocal-tract-length
normalisation followed by CMVN (``vtln``).

A speech frame's normalised MFCC vector ``m`` is modelled as
``m = m_bar + M b_m`` and parameterised by ``b_m = M^T (m - m_bar)``; the PCA
keeps the fewest components holding 98 % of the variance (the thesis: 10).
One speech model serves the whole hierarchy. Parameters come at 50 Hz under
the alignment convention of :mod:`hierface.speech.mfcc` (speech frame ``j``
covers ``[j / 50, (j + 1) / 50)`` s; frames ``2 i`` and ``2 i + 1`` belong to
25 fps video frame ``i``).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from hierface.errors import AudioError, ModelFileError
from hierface.models.pca import PCAModel
from hierface.speech.audio import SPEECH_RATE, check_speech, resample
from hierface.speech.frontend import (
    THESIS_FRONTEND,
    FRONTENDS,
    VTLN_WARPS,
    WarpSelector,
    PHONE_SCALE,
    check_frontend,
    floor_energy,
    uses_phones,
    uses_variance,
    uses_warp,
)
from hierface.speech.mfcc import (
    DEFAULT_RATE,
    DEFAULT_WIN_LENGTH_S,
    cepstral_mean_normalize,
    cepstral_mean_variance_normalize,
    mfcc,
    mfcc_warped,
)

__all__ = ["SpeechModel", "FORMAT_NAME", "FORMAT_VERSION"]

log = logging.getLogger(__name__)

FORMAT_NAME = "hierface.speech_model"
FORMAT_VERSION = 1

_PARAM_NAMES = (
    "energy",
    "n_components",
    "n_mfcc",
    "n_mels",
    "sample_rate",
    "rate",
    "win_length_s",
    "preemphasis",
    "fmin_hz",
    "fmax_hz",
    "lifter",
    "c0",
    "cmn",
    "frontend",
)


class SpeechModel:
    """MFCC + cepstral mean normalisation + PCA: speech -> 50 Hz parameter tracks.

    Parameters
    ----------
    energy : float in (0, 1]
        Fraction of the normalised-MFCC variance the PCA keeps (thesis: 0.98).
    n_components : int, optional
        Upper bound on the number of components (applied with ``energy``).
    n_mfcc, n_mels : int
        Cepstra kept (``c0 .. c12`` by default) and mel filters (26).
    sample_rate : int
        Internal audio rate in Hz; other rates are resampled to it (16 kHz).
    rate : float
        Speech-parameter rate in Hz (50: 20 ms frames).
    win_length_s : float
        Hamming window length in seconds (0.020).
    preemphasis : float
        Pre-emphasis coefficient (0.97; 0 disables).
    fmin_hz, fmax_hz : float
        Filterbank band edges in Hz (0, Nyquist).
    lifter : float
        Cepstral lifter (0: none).
    c0 : {"log_energy", "dct"}
        First coefficient: the frame's log energy (default) or the DCT's c0.
    cmn : bool
        Normalise each recording as ``frontend`` says (thesis: yes); False gives raw MFCCs.
    frontend : {"cmn", "cmvn", "vtln", "vtln-cmvn", "phones"}
        The per-recording normalisation (:mod:`hierface.speech.frontend`; default ``"cmn"``, the
        thesis's, as for a file saved before front ends existed; ``hierface train`` fits ``"vtln"``).

    Attributes
    ----------
    pca_ : PCAModel
        PCA of the normalised MFCC vectors of all training frames.
    n_components_ : int
        Components kept.
    explained_energy_ : float
        Fraction of the variance they hold.
    n_recordings_, n_frames_ : int
        Training recordings and frames.
    warp_selector_ : WarpSelector
        (``frontend="vtln"``) the training speaker's feature mixture that chooses each recording's warp.
    last_warp_ : float
        (``frontend="vtln"``) the warp factor chosen for the most recent recording.
    """

    def __init__(
        self,
        *,
        energy: float = 0.98,
        n_components: int | None = None,
        n_mfcc: int = 13,
        n_mels: int = 26,
        sample_rate: int = SPEECH_RATE,
        rate: float = DEFAULT_RATE,
        win_length_s: float = DEFAULT_WIN_LENGTH_S,
        preemphasis: float = 0.97,
        fmin_hz: float = 0.0,
        fmax_hz: float | None = None,
        lifter: float = 0.0,
        c0: str = "log_energy",
        cmn: bool = True,
        frontend: str = THESIS_FRONTEND,
    ) -> None:
        self.energy = energy
        self.n_components = n_components
        self.n_mfcc = n_mfcc
        self.n_mels = n_mels
        self.sample_rate = sample_rate
        self.rate = rate
        self.win_length_s = win_length_s
        self.preemphasis = preemphasis
        self.fmin_hz = fmin_hz
        self.fmax_hz = fmax_hz
        self.lifter = lifter
        self.c0 = c0
        self.cmn = cmn
        self.frontend = frontend

    # ------------------------------------------------------------------ settings

    def get_params(self) -> dict[str, Any]:
        """The constructor settings as a JSON-compatible dict."""
        return {name: getattr(self, name) for name in _PARAM_NAMES}

    def __repr__(self) -> str:
        fitted = f", fitted k={self.n_components_}" if hasattr(self, "pca_") else ""
        return (f"SpeechModel(energy={self.energy}, n_mfcc={self.n_mfcc}, n_mels={self.n_mels}, "
                f"frontend={self.frontend!r}{fitted})")

    # ------------------------------------------------------------------ features

    @property
    def n_features(self) -> int:
        """Columns of :meth:`features`: ``n_mfcc``, plus the phone classes for the ``phones`` front end."""
        if self.cmn and uses_phones(self.frontend):
            from hierface.speech.phones import PHONE_CLASSES

            return self.n_mfcc + len(PHONE_CLASSES)
        return self.n_mfcc

    def features(self, signal: np.ndarray, *, sample_rate: int, n_frames: int | None = None,
                 phones: bool = True) -> np.ndarray:
        """Normalised MFCCs of one mono recording, ``(T, n_features)`` float64 at :attr:`rate` Hz.

        Parameters
        ----------
        signal : (n,) array
            Mono samples in [-1, 1].
        sample_rate : int
            Rate of ``signal`` in Hz; resampled to :attr:`sample_rate` if different.
        n_frames : int, optional
            Exact frame count (``2 N`` for an ``N``-frame 25 fps clip); the
            audio's tail is padded or trimmed to it.
        phones : bool
            (``phones`` front end) append the phone-class tracks; False gives the MFCC part only.

        Raises
        ------
        AudioError
            Empty, silent or too-short signal.
        """
        x = check_speech(np.asarray(signal), sample_rate=sample_rate, rate=self.rate)
        if int(sample_rate) != int(self.sample_rate):
            x = resample(x, orig_rate=int(sample_rate), target_rate=int(self.sample_rate))
        if n_frames is not None:
            have = x.size * self.rate / self.sample_rate
            # AAC adds ~46 ms of padding at the end; GRID's MP2 audio ends ~20 ms early
            if abs(have - n_frames) > 5:  # more than 100 ms at 50 Hz
                log.warning(
                    "audio lasts %.3f s but %d frames (%.3f s) were asked for; padding/trimming the tail",
                    x.size / self.sample_rate, n_frames, n_frames / self.rate,
                )
        options = dict(
            sample_rate=self.sample_rate,
            rate=self.rate,
            win_length_s=self.win_length_s,
            n_mfcc=self.n_mfcc,
            n_mels=self.n_mels,
            fmin_hz=self.fmin_hz,
            fmax_hz=self.fmax_hz,
            preemphasis=self.preemphasis,
            lifter=self.lifter,
            c0=self.c0,
            n_frames=n_frames,
        )
        if self.cmn and uses_warp(self.frontend):
            feats = self._warped_features(x, options)
            if phones and uses_phones(self.frontend):
                from hierface.speech.phones import decode_phones, phone_class_tracks

                tracks = phone_class_tracks(decode_phones(x, sample_rate=self.sample_rate), len(feats),
                                            rate=self.rate)
                feats = np.hstack([feats, PHONE_SCALE * tracks])
            return feats
        feats = mfcc(x, **options)
        return self.normalise(feats) if self.cmn else feats

    def normalise(self, feats: np.ndarray) -> np.ndarray:
        """One recording's raw ``(T, n_mfcc)`` MFCCs normalised as the front end says (CMN or CMVN).

        For the VTLN front ends this is the normalisation that follows the warp (the warp itself
        needs the audio). Every front end but ``cmn`` floors the log energy first
        (:func:`~hierface.speech.frontend.floor_energy`)."""
        if check_frontend(self.frontend) == "cmn":
            return cepstral_mean_normalize(feats)
        if self.c0 == "log_energy":
            feats = floor_energy(feats)
        if uses_variance(self.frontend):
            return cepstral_mean_variance_normalize(feats)
        return cepstral_mean_normalize(feats)

    def _warped_features(self, x: np.ndarray, options: dict) -> np.ndarray:
        selector = getattr(self, "warp_selector_", None)
        warps = selector.warps if selector is not None else VTLN_WARPS
        if selector is None:  # first pass of fit: the training speaker's own scale
            self.last_warp_ = 1.0
            return self.normalise(mfcc(x, **options))
        stack = [self.normalise(f) for f in mfcc_warped(x, warps=warps, **options)]
        best = selector.choose(stack)
        self.last_warp_ = float(warps[best])
        return stack[best]

    def _as_features(self, rec: np.ndarray, *, sample_rate: int | None, n_frames: int | None, index: int,
                     phones: bool = True) -> np.ndarray:
        a = np.asarray(rec() if callable(rec) else rec)
        if a.ndim == 1:
            if sample_rate is None:
                raise ValueError("sample_rate= is required when recordings are audio signals")
            return self.features(a, sample_rate=sample_rate, n_frames=n_frames, phones=phones)
        if a.ndim == 2:
            if a.shape[1] != self.n_mfcc:
                raise ValueError(
                    f"recording {index}: MFCC track has {a.shape[1]} columns, the model uses n_mfcc={self.n_mfcc}"
                )
            if a.shape[0] == 0:
                raise AudioError(f"recording {index}: the MFCC track is empty")
            if not np.all(np.isfinite(a)):
                raise AudioError(f"recording {index}: the MFCC track contains NaN or infinite values")
            if self.cmn and uses_warp(self.frontend):
                raise ValueError(f"the {self.frontend} front end warps the filterbank: give audio signals, "
                                 "not MFCC tracks")
            a = a.astype(np.float64)
            return self.normalise(a) if self.cmn else a
        raise ValueError(f"recording {index}: expected a 1-D signal or a (T, n_mfcc) MFCC track, got shape {a.shape}")

    # ------------------------------------------------------------------ learning

    def fit(
        self,
        recordings: Sequence[np.ndarray],
        *,
        sample_rate: int | None = None,
        n_frames: Sequence[int | None] | None = None,
    ) -> "SpeechModel":
        """Learn the PCA of normalised MFCCs over all frames of all recordings.

        Parameters
        ----------
        recordings : sequence of arrays
            Mono signals ``(n,)`` at ``sample_rate``, or precomputed MFCC
            tracks ``(T, n_mfcc)`` (CMN is applied to each track here; it is
            idempotent, so already-normalised tracks are unchanged); or functions
            of no arguments that return a signal, called each time it is needed
            (the VTLN front ends read each recording twice), so that no more than
            one recording's audio is held at a time.
        sample_rate : int, optional
            Rate of the signals in Hz (required for signals).
        n_frames : sequence of int or None, optional
            Per-recording frame counts (``2 N`` for ``N`` video frames).

        Returns
        -------
        self
        """
        self.fit_features_of(recordings, sample_rate=sample_rate, n_frames=n_frames)
        return self

    def fit_features_of(
        self,
        recordings: Sequence[np.ndarray],
        *,
        sample_rate: int | None = None,
        n_frames: Sequence[int | None] | None = None,
        unwarped: Sequence[np.ndarray] | None = None,
    ) -> list[np.ndarray]:
        """:meth:`fit`, returning each recording's normalised features as the fitted model gives them
        (what :meth:`features` of that recording gives now; :meth:`project_features` turns them into
        the speech parameters :meth:`transform` gives), so that a caller need not read them again.

        ``unwarped`` (VTLN front ends): the recordings' first-pass features, computed beforehand by
        :meth:`features` with ``phones=False`` on a model not fitted yet (the training speaker's own
        scale); then each recording is read only once more, for its warp."""
        recordings = list(recordings)
        if not recordings:
            raise AudioError("no recordings given; the speech model needs at least one")
        check_frontend(self.frontend)
        self.__dict__.pop("warp_selector_", None)
        if n_frames is not None and len(n_frames) != len(recordings):
            raise ValueError(f"n_frames has {len(n_frames)} entries for {len(recordings)} recordings")
        warp = self.cmn and uses_warp(self.frontend)
        if unwarped is not None:
            if not warp or len(unwarped) != len(recordings):
                raise ValueError(f"unwarped features are for a VTLN front end, one per recording "
                                 f"({len(unwarped)} for {len(recordings)}, front end {self.frontend})")
            tracks = [np.asarray(t, np.float64) for t in unwarped]
        else:
            tracks = [
                self._as_features(r, sample_rate=sample_rate, n_frames=None if n_frames is None else n_frames[i],
                                  index=i, phones=not warp)
                for i, r in enumerate(recordings)
            ]
        X = np.concatenate(tracks, axis=0)
        if X.shape[0] < 2:
            raise AudioError("the recordings give fewer than 2 speech frames; give more speech")
        if warp:
            # the training speaker's unwarped features define the target; then every training
            # recording is warped towards it, as a new recording will be
            self.warp_selector_ = WarpSelector().fit(X)
            tracks, warps = [], []
            for i, r in enumerate(recordings):
                tracks.append(self._as_features(r, sample_rate=sample_rate,
                                                n_frames=None if n_frames is None else n_frames[i], index=i))
                warps.append(self.last_warp_)
            X = np.concatenate(tracks, axis=0)
            self.training_warps_ = np.asarray(warps)
            log.info("VTLN: training warps %s", dict(zip(*np.unique(np.round(warps, 2), return_counts=True))))
        self._fit_pca(X, n_recordings=len(tracks))
        return tracks

    def fit_features(self, tracks: Sequence[np.ndarray]) -> "SpeechModel":
        """:meth:`fit` on the recordings' :meth:`features`, computed beforehand (one recording's audio at a
        time, by a caller that lets each go after its features): the same model as :meth:`fit` on the
        signals. Not for the front ends that warp the filterbank (their warp needs the audio)."""
        tracks = list(tracks)
        if not tracks:
            raise AudioError("no recordings given; the speech model needs at least one")
        check_frontend(self.frontend)
        if self.cmn and uses_warp(self.frontend):
            raise ValueError(f"the {self.frontend} front end warps the filterbank: fit it on the audio signals")
        self.__dict__.pop("warp_selector_", None)
        X = np.concatenate([np.asarray(t, dtype=np.float64) for t in tracks], axis=0)
        if X.shape[0] < 2:
            raise AudioError("the recordings give fewer than 2 speech frames; give more speech")
        return self._fit_pca(X, n_recordings=len(tracks))

    def _fit_pca(self, X: np.ndarray, *, n_recordings: int) -> "SpeechModel":
        """The PCA of the stacked normalised MFCCs ``X`` of ``n_recordings`` recordings."""
        self.pca_ = PCAModel.fit(X, energy=self.energy, n_components=self.n_components)
        self.n_components_ = self.pca_.n_components
        self.explained_energy_ = self.pca_.explained_energy
        self.n_recordings_ = int(n_recordings)
        self.n_frames_ = int(X.shape[0])
        log.info(
            "speech model: %d recordings, %d frames, %d components hold %.2f %% of the variance",
            self.n_recordings_, self.n_frames_, self.n_components_, 100 * self.explained_energy_,
        )
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "pca_"):
            raise RuntimeError("this SpeechModel is not fitted yet; call fit() or from_arrays() first")

    # ------------------------------------------------------------------ use

    def transform(self, signal: np.ndarray, *, sample_rate: int, n_frames: int | None = None) -> np.ndarray:
        """Speech parameters ``b_m`` of a recording, ``(T, k)`` float64 at :attr:`rate` Hz (eq. 4.25).

        Parameters as for :meth:`features`.
        """
        self._check_fitted()
        return self.pca_.project(self.features(signal, sample_rate=sample_rate, n_frames=n_frames))

    def project_features(self, features: np.ndarray) -> np.ndarray:
        """Speech parameters of a recording's :meth:`features` (what :meth:`transform` projects)."""
        self._check_fitted()
        return self.pca_.project(features)

    def transform_features(self, track: np.ndarray) -> np.ndarray:
        """Speech parameters of a precomputed ``(T, n_mfcc)`` MFCC track (CMN applied if enabled)."""
        self._check_fitted()
        return self.pca_.project(self._as_features(track, sample_rate=None, n_frames=None, index=0))

    def inverse_transform(self, params: np.ndarray) -> np.ndarray:
        """Normalised MFCCs ``m_bar + M b_m`` (eq. 4.24) from ``(T, k)`` parameters."""
        self._check_fitted()
        return self.pca_.reconstruct(np.asarray(params, dtype=np.float64))

    # ------------------------------------------------------------------ saving

    def to_arrays(self, prefix: str = "speech.") -> dict[str, np.ndarray]:
        """Named arrays for :func:`hierface.io.files.write_npz`: the PCA plus a JSON settings string.

        Keys: ``{prefix}pca.*`` (see :meth:`PCAModel.to_arrays`),
        ``{prefix}config`` (0-d unicode array holding JSON: format, version,
        settings, training counts).
        """
        self._check_fitted()
        config = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "params": self.get_params(),
            "n_recordings": self.n_recordings_,
            "n_frames": self.n_frames_,
        }
        arrays = self.pca_.to_arrays(prefix + "pca.")
        if hasattr(self, "warp_selector_"):
            arrays.update(self.warp_selector_.to_arrays(prefix + "vtln."))
        arrays[prefix + "config"] = np.asarray(json.dumps(config, sort_keys=True))
        return arrays

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str = "speech.", *, source: str = "") -> "SpeechModel":
        """Rebuild a fitted model from :meth:`to_arrays` output.

        Raises
        ------
        ModelFileError
            Missing arrays, another format or version, or shapes that do not fit.
        """
        src = source or "speech model arrays"
        key = prefix + "config"
        if key not in arrays:
            raise ModelFileError(f"{src}: array {key!r} is missing; this is not a hierface speech model")
        raw = np.asarray(arrays[key])
        if raw.ndim != 0 or raw.dtype.kind != "U":
            raise ModelFileError(f"{src}: array {key!r} should be a JSON string, got {raw.dtype} {raw.shape}")
        try:
            config = json.loads(str(raw))
        except json.JSONDecodeError as exc:
            raise ModelFileError(f"{src}: array {key!r} is not valid JSON ({exc})") from None
        if not isinstance(config, dict) or config.get("format") != FORMAT_NAME:
            raise ModelFileError(f"{src}: not a {FORMAT_NAME} (format {config.get('format')!r})")
        if config.get("version") != FORMAT_VERSION:
            raise ModelFileError(
                f"{src}: speech model version {config.get('version')!r}, this hierface reads version "
                f"{FORMAT_VERSION}; rebuild the model"
            )
        params = config.get("params", {})
        unknown = set(params) - set(_PARAM_NAMES)
        if unknown:
            raise ModelFileError(f"{src}: unknown speech model settings {sorted(unknown)}; rebuild the model")
        if params.get("frontend", THESIS_FRONTEND) not in FRONTENDS:
            raise ModelFileError(f"{src}: unknown speech front end {params.get('frontend')!r}; this hierface knows "
                                 f"{', '.join(FRONTENDS)}")
        model = cls(**params)
        pca = PCAModel.from_arrays(arrays, prefix + "pca.", source=src)
        if uses_warp(model.frontend) and model.cmn:
            model.warp_selector_ = WarpSelector.from_arrays(arrays, prefix + "vtln.", n_features=model.n_mfcc,
                                                            source=src)
        if pca.n_features != model.n_features:
            raise ModelFileError(
                f"{src}: the PCA models {pca.n_features}-dimensional vectors but the front end gives "
                f"{model.n_features}"
            )
        model.pca_ = pca
        model.n_components_ = pca.n_components
        model.explained_energy_ = pca.explained_energy
        model.n_recordings_ = int(config.get("n_recordings", 0))
        model.n_frames_ = int(config.get("n_frames", pca.n_samples_))
        return model
