"""Speech -> appearance: training data, fitting and synthesis around SAM and HMCM.

This glues the speech model (:mod:`hierface.speech.model`) to the synthesisers
(:mod:`hierface.synthesis.sam`, :mod:`hierface.synthesis.hmcm`) on generic
per-observation data, so it knows nothing of the hierarchy's files:

* an *observation* is an appearance track at the video rate (e.g. the mouth
  node's ``c`` at 25 fps, NaN rows where no face was found) and its audio;
* appearance tracks are interpolated to 50 Hz (Sec. 5.1,
  :func:`hierface.models.interpolate.resample_track`), exactly ``2N`` rows
  for ``N`` video frames at 25 fps, lined up with the 50 Hz speech frames
  (see ``docs/speech.md`` for the convention);
* short gaps (no-face frames) are filled by linear interpolation in time;
  observations with more than ``max_missing`` of their frames missing are
  left out and reported.

:class:`SpeechSynthesiser` bundles the fitted speech model and synthesisers
and saves them as pickle-free ``.npz`` files in one folder.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from hierface.errors import AudioError, ModelFileError
from hierface.io.files import read_json, read_npz, write_json, write_npz
from hierface.speech.activity import energy_silence
from hierface.speech.audio import check_speech, resample, SPEECH_RATE
from hierface.speech.context import append_deltas
from hierface.speech.frontend import DEFAULT_FRONTEND, uses_warp
from hierface.speech.model import SpeechModel
from hierface.models.interpolate import resample_track

log = logging.getLogger(__name__)

PARAM_RATE = 50.0
FORMAT = "hierface-speech-synth"
VERSION = 1
METHODS = ("sam", "hmcm", "regress")
#: Synthesis methods a user can name: each is a fitted synthesiser and its synthesis-time options.
SYNTHESIS_METHODS: dict[str, tuple[str, dict]] = {
    "select": ("regress", {"output": "select"}),
    "regress": ("regress", {"output": "regress"}),
    "hmcm": ("hmcm", {}),
    "sam": ("sam", {}),
}
#: The trajectory regressor ``hierface train`` fits: the window and penalty chosen by ridge
#: cross-validation, then an average of perceptrons on that window, on the speech PCA that SAM
#: and HMCM read (``input_mfcc`` 0). The front end's 26 normalised cepstra (``input_mfcc`` 26,
#: ``train --regress-input 26``) follow the training speaker's own voice about 1 % better and
#: other voices and synthetic speech clearly worse (docs/synthesis.md has the figures).
REGRESS_DEFAULTS: dict = {"model": "mlp", "hidden": 256, "n_ensemble": 3, "input_mfcc": 0}
#: The method ``animate`` and ``mcgurk build`` use unless told otherwise (the best on held-out data,
#: docs/synthesis.md); ``THESIS_METHOD`` is the thesis's own.
DEFAULT_METHOD = "select"
THESIS_METHOD = "hmcm"


@dataclass
class Observation:
    """One training observation: appearance at ``fps`` and its mono audio at ``audio_rate``.

    ``audio``: the samples, or a function of no arguments that reads them (a corpus's observation
    audio, read when the observation's features are computed and let go after them, so that fitting
    on an hour of speech never holds the whole corpus's audio; :meth:`signal` gives the samples).
    ``silent`` (optional): ``(N,)`` bool, the frames in a silence of its word alignment; without it
    the silences are found from the audio's energy (:func:`hierface.speech.activity.energy_silence`)."""

    name: str
    appearance: np.ndarray  # (N, d), NaN rows allowed
    audio: np.ndarray | Callable[[], np.ndarray]  # (n,), or a reader of them
    audio_rate: int
    fps: float
    silent: np.ndarray | None = None

    def signal(self) -> np.ndarray:
        """The ``(n,)`` audio samples (read now if :attr:`audio` is a reader)."""
        return np.asarray(self.audio() if callable(self.audio) else self.audio)


@dataclass
class TrainingSet:
    """50 Hz appearance and speech tracks, one pair per usable observation."""

    names: list[str]
    appearance: list[np.ndarray]  # (T, d) at 50 Hz
    speech: list[np.ndarray]  # (T, k) at 50 Hz
    skipped: dict[str, str] = field(default_factory=dict)
    frames: list[np.ndarray] = field(default_factory=list)  # (N, d) at the video rate, gaps filled
    fps: float = 25.0
    silent: list[np.ndarray] = field(default_factory=list)  # (T,) bool at 50 Hz: silence labels
    features: list[np.ndarray] = field(default_factory=list)  # (T, n) at 50 Hz: regressor_features, if asked


def fill_gaps(track: np.ndarray) -> tuple[np.ndarray, float]:
    """Linearly interpolate NaN rows of a (N, d) track in time; return it and the missing fraction."""
    x = np.asarray(track, dtype=np.float64).copy()
    bad = ~np.isfinite(x).all(axis=1)
    frac = float(bad.mean()) if len(x) else 1.0
    if bad.any() and not bad.all():
        t = np.arange(len(x))
        for j in range(x.shape[1]):
            x[bad, j] = np.interp(t[bad], t[~bad], x[~bad, j])
    return x, frac


def to_param_rate(track: np.ndarray, *, fps: float) -> np.ndarray:
    """A video-rate track -> 50 Hz, ``round(N * 50 / fps)`` rows (2N at 25 fps)."""
    n_out = int(round(len(track) * PARAM_RATE / fps))
    return resample_track(track, src_rate=fps, dst_rate=PARAM_RATE, n_frames=n_out)


def speech_signal(audio: np.ndarray, audio_rate: int) -> np.ndarray:
    """Mono audio at any rate -> float32 at the speech model's internal rate."""
    audio = np.asarray(audio, dtype=np.float32)
    if audio_rate == SPEECH_RATE:
        return audio
    return resample(audio, orig_rate=audio_rate, target_rate=SPEECH_RATE)


def feature_model(speech_model: SpeechModel, n_mfcc: int) -> SpeechModel | None:
    """The speech model's front end keeping ``n_mfcc`` cepstra and no PCA (the trajectory regressor's input).

    Its :meth:`~SpeechModel.features` are ``speech_model``'s MFCC settings and normalisation with
    ``n_mfcc`` coefficients (at most its ``n_mels``). None for the front ends that warp the
    filterbank per recording (``vtln``, ``vtln-cmvn``, ``phones``): their warp is chosen by the
    fitted model, so the regressor takes the speech parameters there."""
    if uses_warp(speech_model.frontend):
        return None
    n = int(n_mfcc)
    if not 1 <= n <= speech_model.n_mels:
        raise ValueError(f"the regressor's input_mfcc must be 1..{speech_model.n_mels} (n_mels), got {n_mfcc}")
    return SpeechModel(**{**speech_model.get_params(), "n_mfcc": n})


def regressor_input_mfcc(frontend: str, regress_options: dict | None = None) -> int:
    """The cepstra a regressor fitted with ``regress_options`` on front end ``frontend`` reads (0: speech
    parameters; see :func:`feature_model`)."""
    n = int({**REGRESS_DEFAULTS, **(regress_options or {})}["input_mfcc"])
    return 0 if uses_warp(frontend) else n


def make_regressor(regress_options: dict | None, *, cepstra: bool, speech_deltas: int = 0, seed: int = 0):
    """The unfitted :class:`TrajectoryRegressor` that :meth:`SpeechSynthesiser.fit` fits: ``REGRESS_DEFAULTS``
    updated by ``regress_options``, reading the front end's cepstra with deltas of its own (``cepstra``) or
    the speech parameters (deltas unless the speech parameters already carry them)."""
    from hierface.synthesis.regress import TrajectoryRegressor

    opts = {**REGRESS_DEFAULTS, **(regress_options or {})}
    opts = {"deltas": 1, **opts} if cepstra else {"deltas": 0 if speech_deltas else 1, **opts, "input_mfcc": 0}
    return TrajectoryRegressor(random_state=seed, **opts)


def build_training_set(observations: Sequence[Observation], speech_model: SpeechModel | None = None, *,
                       max_missing: float = 0.2, energy: float = 0.98, speech_deltas: int = 0,
                       delta_window: int = 2, speech_options: dict | None = None,
                       feature_mfcc: int = 0) -> tuple[TrainingSet, SpeechModel]:
    """Fill gaps, interpolate to 50 Hz, fit the speech model (unless given) and transform the audio.

    ``speech_deltas`` > 0 appends that many orders of regression deltas over ``±delta_window``
    frames to each speech track (:func:`hierface.speech.context.append_deltas`; 0 = the thesis).
    ``speech_options``: further :class:`SpeechModel` settings (e.g. ``frontend="vtln"``, ``n_mfcc=26``).
    ``feature_mfcc`` > 0 also gives each observation's :func:`feature_model` features with that many
    cepstra (``TrainingSet.features``; empty when the front end has none).

    One observation's audio is in memory at a time: it is read, resampled, and turned into its
    normalised MFCCs (and the regressor's features), which the speech model is then fitted on and
    projects (the same numbers as fitting on the signals and transforming them, since both compute
    these MFCCs). The front ends that warp the filterbank per recording (``vtln``, ``phones``) need
    each signal twice, before and after the training speaker's mixture is fitted: the first pass's
    features are computed as the audio is read, and each observation's audio is read again for the
    second, so that they, too, hold one observation's audio at a time (holding the 16 kHz signals
    would be 230 MB of float32 for an hour of speech)."""
    kept: list[tuple[str, np.ndarray, int, np.ndarray, np.ndarray]] = []
    readers: list[Callable[[], np.ndarray]] = []  # 16 kHz signals read again, only for a warping front end
    mfccs: list[np.ndarray] = []  # normalised MFCCs, (T, n_mfcc), to fit the speech model on
    speech: list[np.ndarray] = []  # speech parameters, when the speech model is given
    features: list[np.ndarray] = []
    skipped: dict[str, str] = {}
    front = speech_model if speech_model is not None else SpeechModel(energy=energy, **(speech_options or {}))
    warp = front.cmn and uses_warp(front.frontend)
    fm = feature_model(front, feature_mfcc) if feature_mfcc else None
    for obs in observations:
        app, missing = fill_gaps(obs.appearance)
        if missing > max_missing:
            skipped[obs.name] = f"{missing:.0%} of frames have no parameters (no face, or not used to train the model)"
            continue
        a50 = to_param_rate(app, fps=obs.fps)
        sig = _speech_signal_of(obs)
        try:
            check_speech(sig, sample_rate=SPEECH_RATE, source=obs.name)
        except AudioError as exc:
            skipped[obs.name] = str(exc)
            continue
        kept.append((obs.name, a50, len(a50), app, silence_labels(obs, sig, len(a50))))
        if speech_model is not None:
            speech.append(speech_model.transform(sig, sample_rate=SPEECH_RATE, n_frames=len(a50)))
        elif warp:  # the first pass now (the speaker's own scale), the warped second pass after the fit
            mfccs.append(front.features(sig, sample_rate=SPEECH_RATE, n_frames=len(a50), phones=False))
            readers.append(functools.partial(_speech_signal_of, obs))
        else:
            mfccs.append(front.features(sig, sample_rate=SPEECH_RATE, n_frames=len(a50)))
        if fm is not None and not warp:
            features.append(fm.features(sig, sample_rate=SPEECH_RATE, n_frames=len(a50)))
        del sig
    if skipped:
        log.warning("left out %d observation(s): %s", len(skipped), "; ".join(f"{k}: {v}" for k, v in list(skipped.items())[:3]))
    if len(kept) < 2:
        raise ModelFileError("fewer than 2 usable observations for the speech models; is the corpus long enough?")
    lengths = [k[2] for k in kept]
    if speech_model is None and warp:
        tracks = front.fit_features_of(readers, sample_rate=SPEECH_RATE, n_frames=lengths, unwarped=mfccs)
        del mfccs
        speech_model = front
        speech = [speech_model.project_features(t) for t in tracks]
        del tracks
    elif speech_model is None:
        speech_model = front.fit_features(mfccs)
        speech = [speech_model.project_features(m) for m in mfccs]
        del mfccs
    speech = [append_deltas(b, order=speech_deltas, window=delta_window) for b in speech]
    fps = float(observations[0].fps) if observations else 25.0
    return (TrainingSet([k[0] for k in kept], [k[1] for k in kept], speech, skipped, [k[3] for k in kept], fps,
                        [k[4] for k in kept], features), speech_model)


def _speech_signal_of(obs: Observation) -> np.ndarray:
    """``obs``'s audio at :data:`SPEECH_RATE` (read now, if it is read on demand)."""
    return speech_signal(obs.signal(), obs.audio_rate)


def silence_labels(obs: Observation, signal: np.ndarray, n_frames: int) -> np.ndarray:
    """``(n_frames,)`` bool at 50 Hz: ``obs``'s silent frames, from its alignment, else from the energy of
    ``signal`` (its audio at :data:`SPEECH_RATE`)."""
    if obs.silent is not None and len(obs.silent) == len(obs.appearance):
        held = np.minimum(((np.arange(n_frames) + 0.5) * obs.fps / PARAM_RATE).astype(np.int64), len(obs.silent) - 1)
        return np.asarray(obs.silent, bool)[held]
    return energy_silence(signal, sample_rate=SPEECH_RATE, n_frames=n_frames)


class SpeechSynthesiser:
    """A fitted speech model plus SAM and/or HMCM for one node's appearance parameters."""

    def __init__(self, *, node: str, speech_model: SpeechModel, synths: dict, settings: dict) -> None:
        self.node = node
        self.speech_model = speech_model
        self.synths = synths
        self.settings = settings

    @property
    def methods(self) -> list[str]:
        return list(self.synths)

    @classmethod
    def fit(cls, observations: Sequence[Observation], *, node: str, methods: Sequence[str] = METHODS,
            n_states: int = 120, n_clusters: int = 120, appearance_energy: float = 0.65,
            speech_energy: float = 0.98, speech_deltas: int = 0, delta_window: int = 2, seed: int = 0,
            regress_options: dict | None = None, speech_frontend: str = DEFAULT_FRONTEND, speech_n_mfcc: int = 13,
            progress=None) -> "SpeechSynthesiser":
        """Fit the speech model and the synthesisers on ``observations``.

        ``speech_deltas`` (option, 0 = thesis): append delta (1) or delta and delta-delta (2)
        coefficients over ``±delta_window`` 50 Hz frames to the speech vectors the synthesisers
        see (stored in ``settings`` and applied again by :meth:`speech_params`).
        ``speech_frontend``, ``speech_n_mfcc``: the speech model's front end
        (:mod:`hierface.speech.frontend`; default ``vtln``, the thesis's is ``cmn``) and cepstra kept;
        every synthesiser sees its output."""
        from hierface.synthesis.hmcm import HMCM
        from hierface.synthesis.sam import SAM

        unknown = [m for m in methods if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown synthesis method(s) {unknown}; choose from {', '.join(METHODS)}")
        t0 = time.perf_counter()
        regress_opts = {**REGRESS_DEFAULTS, **(regress_options or {})}
        data, speech_model = build_training_set(observations, energy=speech_energy, speech_deltas=speech_deltas,
                                                delta_window=delta_window,
                                                speech_options={"frontend": speech_frontend, "n_mfcc": speech_n_mfcc},
                                                feature_mfcc=int(regress_opts["input_mfcc"]) if "regress" in methods
                                                else 0)
        n_frames = sum(len(a) for a in data.appearance)
        # with little data, fewer clusters/states than the thesis's 120: at least ~100
        # 50 Hz frames per state (Baum-Welch leaves starved states NaN below that)
        cap = max(2, n_frames // 100)
        timings = {"speech_s": round(time.perf_counter() - t0, 2)}
        synths: dict = {}
        for m in methods:
            t = time.perf_counter()
            if progress:
                progress(f"fitting {m.upper()} on {len(data.names)} observations ({n_frames} frames at 50 Hz)")
            if m == "regress":
                cepstra = bool(regress_opts["input_mfcc"] and data.features)
                synths[m] = make_regressor(regress_opts, cepstra=cepstra, speech_deltas=speech_deltas, seed=seed).fit(
                    data.appearance, data.features if cepstra else data.speech, frames=data.frames, fps=data.fps,
                    silent=data.silent)
            elif m == "sam":
                synths[m] = SAM(n_clusters=min(n_clusters, cap), appearance_energy=appearance_energy,
                                random_state=seed).fit(data.appearance, data.speech)
            else:
                synths[m] = HMCM(n_states=min(n_states, cap), appearance_energy=appearance_energy,
                                 random_state=seed).fit(data.appearance, data.speech)
            timings[f"{m}_s"] = round(time.perf_counter() - t, 2)
        settings = {"n_states": min(n_states, cap), "n_clusters": min(n_clusters, cap),
                    "appearance_energy": appearance_energy, "speech_energy": speech_energy,
                    "speech_deltas": int(speech_deltas), "delta_window": int(delta_window), "seed": seed,
                    "speech_frontend": speech_frontend, "speech_n_mfcc": int(speech_n_mfcc),
                    "regress_input_mfcc": int(synths["regress"].input_mfcc) if "regress" in synths else 0,
                    "n_observations": len(data.names), "n_frames_50hz": n_frames,
                    "skipped_observations": data.skipped, "speech_components": int(speech_model.n_components_),
                    "timings": timings}
        return cls(node=node, speech_model=speech_model, synths=synths, settings=settings)

    # -- synthesis ---------------------------------------------------------------
    def speech_params(self, audio: np.ndarray, audio_rate: int, *, n_frames: int | None = None) -> np.ndarray:
        sig = speech_signal(audio, audio_rate)
        check_speech(sig, sample_rate=SPEECH_RATE, source="speech")
        b = self.speech_model.transform(sig, sample_rate=SPEECH_RATE, n_frames=n_frames)
        return append_deltas(b, order=self.speech_deltas, window=self.delta_window)

    def regressor_input(self, audio: np.ndarray, audio_rate: int, *, n_frames: int | None = None) -> np.ndarray:
        """The speech rows the trajectory regressor reads: its front-end cepstra, or the speech parameters."""
        n = int(getattr(self.synths["regress"], "input_mfcc", 0))
        if not n:
            return self.speech_params(audio, audio_rate, n_frames=n_frames)
        fm = feature_model(self.speech_model, n)
        if fm is None:
            raise ModelFileError(f"this model's regressor reads {n} cepstra, which its {self.speech_model.frontend} "
                                 "front end cannot give; retrain the speech stage")
        sig = speech_signal(audio, audio_rate)
        check_speech(sig, sample_rate=SPEECH_RATE, source="speech")
        return fm.features(sig, sample_rate=SPEECH_RATE, n_frames=n_frames)

    @property
    def speech_deltas(self) -> int:
        return int(self.settings.get("speech_deltas", 0))

    @property
    def delta_window(self) -> int:
        return int(self.settings.get("delta_window", 2))

    def resolve_method(self, method: str | None) -> str:
        """``method``, or for ``None`` the default method if this model has it, else the thesis HMCM."""
        if method is not None:
            return method
        if SYNTHESIS_METHODS[DEFAULT_METHOD][0] in self.synths:
            return DEFAULT_METHOD
        log.warning("this model has no trajectory regressor (trained without it, or before it existed); using the "
                    "thesis HMCM. Retrain the speech stage (hierface train ... --synth sam,hmcm,regress) for the "
                    "better mouth")
        return THESIS_METHOD

    def predict(self, audio: np.ndarray, audio_rate: int, *, method: str = "hmcm",
                n_frames: int | None = None, **options) -> np.ndarray:
        """Audio -> (T, d) appearance track at 50 Hz.

        ``method``: a name of :data:`SYNTHESIS_METHODS` (``"select"`` and ``"regress"`` both use the
        fitted trajectory regressor). ``options`` set synthesis-time switches of the synthesiser
        (e.g. ``trellis="viterbi"``, ``pathlet=3``, ``hybrid=True`` for HMCM)."""
        if method in SYNTHESIS_METHODS:
            method, implied = SYNTHESIS_METHODS[method]
            options = {**implied, **options}
        if method not in self.synths:
            raise ModelFileError(f"this model has no {method.upper()} (it has {', '.join(self.methods) or 'none'}); "
                                 f"train with --synth {method}")
        if method == "regress":
            S = self.regressor_input(audio, audio_rate, n_frames=n_frames)
        else:
            S = self.speech_params(audio, audio_rate, n_frames=n_frames)
        synth = self.synths[method]
        saved = {k: getattr(synth, k) for k in options}
        try:
            for k, v in options.items():
                setattr(synth, k, v)
            return synth.predict(S)
        finally:
            for k, v in saved.items():
                setattr(synth, k, v)

    # -- files ---------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> None:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        write_npz(d / "speech_model.npz", self.speech_model.to_arrays())
        for m, s in self.synths.items():
            write_npz(d / f"{m}.npz", s.to_arrays(), compress=False)  # read at every animate: fast to load
        write_json(d / "synth.json", {"format": FORMAT, "version": VERSION, "node": self.node,
                                       "methods": self.methods, "settings": self.settings})

    @classmethod
    def load(cls, directory: str | os.PathLike) -> "SpeechSynthesiser":
        from hierface.synthesis.hmcm import HMCM
        from hierface.synthesis.sam import SAM

        d = Path(directory)
        if not (d / "synth.json").exists():
            raise ModelFileError(f"{d}: no speech synthesisers in this model; train with --synth sam,hmcm")
        meta = read_json(d / "synth.json")
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise ModelFileError(f"{d / 'synth.json'}: format {meta.get('format')} v{meta.get('version')} is not "
                                 f"{FORMAT} v{VERSION}; retrain the model")
        speech = SpeechModel.from_arrays(read_npz(d / "speech_model.npz"), source=str(d / "speech_model.npz"))
        from hierface.synthesis.regress import TrajectoryRegressor

        classes = {"sam": SAM, "hmcm": HMCM, "regress": TrajectoryRegressor}
        synths = _LazySynths({m: (lambda m=m: classes[m].from_arrays(read_npz(d / f"{m}.npz"),
                                                                   source=str(d / f"{m}.npz")))
                              for m in meta["methods"]})
        return cls(node=meta["node"], speech_model=speech, synths=synths, settings=meta["settings"])


class _LazySynths(Mapping):
    """method -> synthesiser, each read from its file on first use (an HMCM file is tens of MB)."""

    def __init__(self, loaders: dict) -> None:
        self._loaders = loaders
        self._loaded: dict = {}

    def __getitem__(self, method):
        if method not in self._loaded:
            self._loaded[method] = self._loaders[method]()  # KeyError for an unknown method
        return self._loaded[method]

    def __iter__(self):
        return iter(self._loaders)

    def __len__(self) -> int:
        return len(self._loaders)


def describe(s: SpeechSynthesiser) -> str:
    return json.dumps({"node": s.node, "methods": s.methods, **s.settings}, indent=2)
