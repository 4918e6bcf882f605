"""Parameter tracks for an animation: speech drives the speech node, keyframes the rest.

:func:`animation_tracks` returns ``{node: (T, k) appearance parameters}`` at
50 Hz for every node of the model (nodes nobody drives stay at 0, their
mean), ready for :func:`hierface.render.renderer.render_video`.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import numpy as np

from hierface.errors import AudioError, HierfaceError
from hierface.synthesis.pipeline import PARAM_RATE

log = logging.getLogger(__name__)


@dataclass
class Animation:
    tracks: dict[str, np.ndarray]
    rate: float
    audio: np.ndarray | None
    audio_rate: int | None

    @property
    def n_frames(self) -> int:
        return len(next(iter(self.tracks.values())))

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.rate


def _node_sds(model) -> dict[str, np.ndarray]:
    return {n: np.asarray(model.node_model(n).appearance.std_, np.float64) for n in model.node_names}


def load_mode_map(model):
    """The model's semantic modes (which mode closes an eye, raises a brow); computed once and cached.

    Roles whose best mode correlates only weakly with its landmark measure are
    included (the best the data offers) with a warning, rather than refusing
    the keyframe file.
    """
    from hierface.hierarchy import semantics

    strict = semantics.mode_map_for(model)
    loose = semantics.mode_map_for(model, include_weak=True)
    for role in ("eye_close", "eye_widen", "brow_raise"):
        weak = sorted(set(getattr(loose, role)) - set(getattr(strict, role)))
        if weak:
            log.warning("the model's %s mode for %s is only weakly identified; keyframes using it may look subtle "
                        "(see `hierface modes MODEL --describe`)", role, "/".join(weak))
    if loose.smile is not None and strict.smile is None:
        log.warning("the model's smile mode is only weakly identified")
    return loose


def data_limits(model, mode_map, *, percentile: float = 0.5, floor_sd: float = 3.0) -> list:
    """Per-mode keyframe limits (s.d.) from the training data, like Table 10.1.

    For every mode the mode map drives, the range the training frames
    actually reach (``percentile`` .. ``100 - percentile`` of ``c / s.d.``),
    widened to at least ``+-floor_sd``: a fully closed eye can sit 4-5 s.d.
    from the mean when blinks are rare in the corpus, which the thesis's
    +-3 s.d. would never reach.
    """
    from hierface.synthesis.keyframes import Limit

    refs = []
    for role in ("eye_close", "eye_widen", "brow_raise"):
        refs += [r for r in (getattr(mode_map, role, None) or {}).values() if r is not None]
    if getattr(mode_map, "smile", None) is not None:
        refs.append(mode_map.smile)
    limits, seen = [], set()
    for ref in refs:
        key = (ref.node, ref.mode)
        if key in seen:
            continue
        seen.add(key)
        c = model.params(ref.node)["c"][:, ref.mode]
        sd = float(model.node_model(ref.node).appearance.std_[ref.mode])
        z = c[np.isfinite(c)] / sd
        if z.size < 10:
            continue
        lo, hi = np.percentile(z, [percentile, 100 - percentile])
        limits.append(Limit(ref.node, int(ref.mode), float(min(lo, -floor_sd)), float(max(hi, floor_sd))))
    return limits


def animation_tracks(model, *, speech: str | os.PathLike | None = None, method: str | None = None,
                     keyframes: str | os.PathLike | None = None, seconds: float | None = None,
                     synth_options: dict | None = None) -> Animation:
    """Build every node's 50 Hz parameter track for an animation.

    ``method``: speech -> mouth method (:data:`hierface.synthesis.pipeline.SYNTHESIS_METHODS`);
    ``None`` = the default method when the model has it, else the thesis HMCM."""
    from hierface.speech.audio import load_speech
    from hierface.synthesis.keyframes import load_keyframes, sd_to_params

    if speech is None and keyframes is None and seconds is None:
        raise HierfaceError("nothing to animate: give --speech, --keyframes or --seconds")
    audio = audio_rate = None
    script = load_keyframes(keyframes) if keyframes is not None else None
    if speech is not None:
        audio, audio_rate = load_speech(speech)  # mono 16 kHz; raises AudioError for bad/silent/short audio
        duration = len(audio) / audio_rate
    elif seconds is not None:
        duration = float(seconds)
    else:
        duration = script.duration_s
    if seconds is not None:
        duration = float(seconds)
    n = int(round(duration * PARAM_RATE))
    if n < 3:
        raise AudioError(f"the animation would last {duration:.3f} s; it needs at least 60 ms")
    sds = _node_sds(model)
    tracks = {name: np.zeros((n, len(sd))) for name, sd in sds.items()}
    if audio is not None:
        from hierface.synthesis.stage import load_speech_stage

        synth = load_speech_stage(model)
        if len(audio) < n * audio_rate / PARAM_RATE:
            audio = np.concatenate([audio, np.zeros(int(n * audio_rate / PARAM_RATE) - len(audio), audio.dtype)])
        tracks[synth.node] = synth.predict(audio[: int(round(n * audio_rate / PARAM_RATE))], audio_rate,
                                           method=synth.resolve_method(method), n_frames=n,
                                           **(synth_options or {}))
    if script is not None:
        mode_map = load_mode_map(model)
        given = {(lim.node, lim.mode) for lim in script.limits}
        script.limits.extend(lim for lim in data_limits(model, mode_map) if (lim.node, lim.mode) not in given)
        sd_tracks = script.render(rate=PARAM_RATE, n_frames=n, mode_map=mode_map, nodes=sds)
        for name, params in sd_to_params(sd_tracks, sds).items():
            if np.any(params):
                tracks[name] = tracks[name] + params
    return Animation(tracks, PARAM_RATE, audio, audio_rate)
