"""How well other voices drive the mouth: mouth-opening correlation against each voice's own face.

The speech stage learns speech -> mouth from one speaker; here other people's (or a synthetic
voice's) speech drives it and the opening of the predicted mouth is compared with a real opening:

* :func:`cross_speaker` -- a corpus of *other speakers* (one or more clips each, landmarked like any
  corpus): each clip's own audio drives the model; the inner-lip height of the predicted mouth shape
  (decoded through the node's shape model, at the video rate) is correlated with the inner-lip height
  the landmarker read from that clip's own video (``own``) and from every *other* clip's video
  (``mismatched``, the chance level of a sentence-shaped mouth);
* :func:`tts_against_speaker` -- synthetic speech (espeak-ng) of each transcript of a corpus of the
  training speaker: the predicted opening is time-warped onto the real recording of the same sentence
  by the word boundaries of both (espeak-ng's own word events and the corpus's word alignment:
  piecewise-linear between corresponding word starts and ends) and correlated with the speaker's real
  opening over the words' span.

Correlation is scale-free, so the model frame (predicted shapes) and image pixels (landmarks) need no
common unit.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from hierface.evaluation import metrics as M
from hierface.models.interpolate import downsample_tracks
from hierface.synthesis.pipeline import PARAM_RATE, SpeechSynthesiser

log = logging.getLogger(__name__)

__all__ = ["predicted_opening", "landmark_openings", "correlate_openings", "cross_speaker", "word_time_map",
           "tts_against_speaker"]


def predicted_opening(model, synth: SpeechSynthesiser, audio: np.ndarray, audio_rate: int, *, n_frames: int,
                      fps: float, method: str = "select") -> np.ndarray:
    """Inner-lip height of the mouth ``synth`` predicts for ``audio``, ``(n_frames,)`` at ``fps``.

    Parameters
    ----------
    model : HierarchicalModel
        The model whose speech node's shape model decodes the prediction.
    synth : SpeechSynthesiser
        The speech stage (saved or freshly fitted).
    audio, audio_rate : mono samples and their rate in Hz.
    n_frames : video frames to predict.
    fps : video frame rate.
    method : a synthesis method of :data:`hierface.synthesis.pipeline.SYNTHESIS_METHODS`.
    """
    from hierface.evaluation.speech_eval import NodeGeometry

    nm = model.node_model(synth.node)
    geom = NodeGeometry(nm, tuple(model.spec.node(synth.node).landmarks))
    n50 = int(round(n_frames * PARAM_RATE / fps))
    c50 = synth.predict(audio, audio_rate, method=method, n_frames=n50)
    c25 = downsample_tracks(c50, src_rate=PARAM_RATE, dst_rate=fps, n_frames=n_frames)
    shapes = nm.appearance.decode_shape(c25).reshape(n_frames, -1, 2)[:, : len(geom.landmark_ids)]
    return geom.opening(shapes)


def landmark_openings(corpus) -> dict[str, np.ndarray]:
    """Inner-lip height the landmarker read, per observation of ``corpus`` (NaN where no face)."""
    lm = np.asarray(corpus.landmarks, np.float64)
    return {o.name: M.inner_lip_height(lm[o.frame_start:o.frame_stop]) for o in corpus.observations}


def correlate_openings(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson r of two opening tracks over their common length and the frames both have (NaN below 5)."""
    n = min(len(a), len(b))
    a, b = np.asarray(a[:n], np.float64), np.asarray(b[:n], np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    return M.correlation(a[ok], b[ok]) if ok.sum() >= 5 else float("nan")


def cross_speaker(model, synth: SpeechSynthesiser, corpus, *, method: str = "select",
                  names: Sequence[str] | None = None) -> dict:
    """Each clip's own speech drives ``synth``; its opening against its own and the other clips' videos.

    Returns
    -------
    dict
        ``own`` ({clip: r}), ``mismatched`` ({clip: mean r against every other clip's video}),
        ``mean_own``, ``min_own``, ``mean_mismatched``, ``margin`` (``mean_own - mean_mismatched``)
        and ``predicted`` ({clip: the predicted opening}).
    """
    truth = landmark_openings(corpus)
    obs = [o for o in corpus.observations if names is None or o.name in set(names)]
    if not obs:
        raise ValueError("no observation to drive the model with")
    pred = {o.name: predicted_opening(model, synth, corpus.observation_audio(o.name), corpus.audio_sample_rate,
                                      n_frames=o.n_frames, fps=corpus.fps, method=method) for o in obs}
    own = {n: correlate_openings(p, truth[n]) for n, p in pred.items()}
    mis = {n: (float(np.nanmean([correlate_openings(p, truth[m]) for m in pred if m != n])) if len(pred) > 1
               else float("nan")) for n, p in pred.items()}
    vals = np.array(list(own.values()))
    mean_mis = float(np.nanmean(list(mis.values()))) if len(pred) > 1 else float("nan")
    return {"own": own, "mismatched": mis, "mean_own": float(np.nanmean(vals)), "min_own": float(np.nanmin(vals)),
            "mean_mismatched": mean_mis, "margin": float(np.nanmean(vals)) - mean_mis, "predicted": pred}


def word_time_map(src_words: Sequence[tuple[float, float]], dst_words: Sequence[tuple[float, float]], *,
                  src_end: float, dst_end: float) -> tuple[np.ndarray, np.ndarray]:
    """Anchor points of a piecewise-linear time warp from one rendition of a sentence to another.

    ``src_words`` and ``dst_words`` are the ``(start, end)`` times (s) of the same words in the same
    order. The anchors are ``0``, every word start and end, and each recording's end, made
    non-decreasing; ``numpy.interp(t_dst, dst, src)`` maps a time of the destination onto the source.

    Returns
    -------
    (dst, src) : two (2 W + 2,) arrays of anchor times in seconds.

    Raises
    ------
    ValueError
        When the two word lists differ in length or are empty.
    """
    if len(src_words) != len(dst_words) or not src_words:
        raise ValueError(f"need the same non-empty word sequence on both sides, got {len(src_words)} and "
                         f"{len(dst_words)} words")
    src = [0.0] + [t for w in src_words for t in w] + [float(src_end)]
    dst = [0.0] + [t for w in dst_words for t in w] + [float(dst_end)]
    return np.maximum.accumulate(np.asarray(dst, np.float64)), np.maximum.accumulate(np.asarray(src, np.float64))


def tts_against_speaker(model, synth: SpeechSynthesiser, corpus, *, method: str = "select", voice: str = "en-us",
                        rate: int = 160, names: Sequence[str] | None = None) -> dict:
    """espeak-ng speaks each transcript of ``corpus``; the predicted opening against the real one.

    Each observation needs a word alignment. espeak-ng's word events give the synthetic word times;
    the predicted opening (at the corpus's frame rate) is warped onto the real recording's frames by
    :func:`word_time_map` and correlated with the landmarked opening from the first word's start to
    the last word's end.

    Returns
    -------
    dict
        ``per_observation`` ({name: r}), ``mean``, ``skipped`` ({name: why}).
    """
    from hierface.synthspeaker.tts import synthesize

    truth = landmark_openings(corpus)
    per: dict[str, float] = {}
    skipped: dict[str, str] = {}
    fps = float(corpus.fps)
    for o in corpus.observations:
        if names is not None and o.name not in set(names):
            continue
        words = [w for w in o.words if not w.is_silence]
        if not words:
            skipped[o.name] = "no word alignment"
            continue
        text = " ".join(w.word for w in words)
        utt = synthesize(text, voice=voice, rate=rate)
        if len(utt.words) != len(words):
            skipped[o.name] = f"espeak-ng gave {len(utt.words)} word events for {len(words)} words"
            continue
        audio = utt.audio.astype(np.float32) / 32768.0
        n_src = int(round(len(audio) / utt.rate * fps))
        p = predicted_opening(model, synth, audio, utt.rate, n_frames=n_src, fps=fps, method=method)
        dst, src = word_time_map([(w.start, w.end) for w in utt.words], [(w.start_s, w.end_s) for w in words],
                                 src_end=len(audio) / utt.rate, dst_end=o.n_frames / fps)
        t_dst = (np.arange(o.n_frames) + 0.5) / fps
        warped = np.interp(np.interp(t_dst, dst, src), (np.arange(n_src) + 0.5) / fps, p)
        span = (t_dst >= words[0].start_s) & (t_dst < words[-1].end_s)
        per[o.name] = correlate_openings(warped[span], truth[o.name][span])
    vals = [v for v in per.values() if np.isfinite(v)]
    return {"per_observation": per, "mean": float(np.mean(vals)) if vals else float("nan"), "skipped": skipped}
