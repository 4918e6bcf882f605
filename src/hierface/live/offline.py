"""The live computation on a whole recording: what streaming it gives, in one call.

:func:`live_mouth_track` runs the same code as a live session (causal CMN, the window predictor
with the same lookahead) on a whole signal; ``POST /animate`` renders it, and the tests check
that streaming the recording through the WebSocket gives the same mouth parameters.
"""

from __future__ import annotations

import os

import numpy as np

from hierface.live.features import causal_speech_params
from hierface.live.window import bounded_predict, stream_mfcc
from hierface.synthesis.pipeline import speech_signal


def live_mouth_track(live, audio: np.ndarray, audio_rate: int, *, method: str | None = None,
                     lookahead: int | None = None) -> np.ndarray:
    """The speech node's 50 Hz appearance track ``(T, d)`` a live session gives for ``audio``.

    Parameters
    ----------
    live : :class:`~hierface.live.engine.LiveModel`
    audio : mono samples in [-1, 1] at ``audio_rate`` Hz
    method : "regress" or "sam" (default: regress when the model has it)
    lookahead : 50 Hz frames (default: :meth:`LiveModel.lookahead_frames` of None)
    """
    pred = live.predictor(method)
    if lookahead is None:
        lookahead = live.lookahead_frames(method, None)
    sig = speech_signal(np.asarray(audio, np.float32), int(audio_rate))
    S = causal_speech_params(live.synth.speech_model, sig, live.prior_mean, prior_var=live.prior_var,
                             n_mfcc=stream_mfcc(pred))
    return bounded_predict(pred, S, lookahead=lookahead)


def animate_live(live, audio: np.ndarray, audio_rate: int, out_mp4: str | os.PathLike, *, method: str | None = None,
                 lookahead: int | None = None, fps: float = 25, background: str = "corpus",
                 renderer=None) -> dict:
    """Render ``audio`` with the live computation into an MP4 (the speech as its sound).

    Returns :func:`hierface.render.renderer.render_video`'s summary plus ``n_params``.
    """
    from hierface.render.renderer import render_video

    mouth = live_mouth_track(live, audio, audio_rate, method=method, lookahead=lookahead)
    tracks = {n: np.zeros((len(mouth), len(sd))) for n, sd in live.sds.items()}
    tracks[live.node] = mouth
    info = render_video(live.model, tracks, out_mp4, rate=50, fps=fps, audio=np.asarray(audio, np.float32),
                        audio_rate=int(audio_rate), background=background, background_mode="pingpong",
                        progress=False, renderer=renderer)
    info["n_params"] = len(mouth)
    return info
