"""Window predictors and their bounded-lookahead streaming form.

A *window predictor* maps a ``(T, k)`` speech track to a ``(T, d)`` appearance track such that
output row ``t`` depends only on speech rows ``t - past .. t + future`` (beyond the track's ends
the predictor sees whatever its own edge rule gives, e.g. the end rows repeated). It has
attributes ``past`` and ``future`` and a method ``predict(S)``.

With a lookahead of ``L`` frames (``L <= future``) the output at ``t`` is *what the predictor
gives at t when the speech ends at frame t + L*: ``predict(S[t - P' : t + L + 1])`` read at
``t`` (``P'`` = ``past``). With ``L >= future`` that is exactly the full-context prediction.
:class:`StreamingWindow` emits frame ``t`` as soon as frame ``t + L`` has arrived, keeping only
the last ``past + L + 1`` rows; :func:`bounded_predict` computes the same on a whole track
(the same rows through the same calls: they agree to the last bit). With ``L >= future``
both equal ``predict(S)`` up to rounding.

Adapters: :class:`RegressWindow` (the context-window trajectory regressor, ``method="regress"``),
:class:`SAMWindow` (the SAM: one frame's speech picks its cluster, plus an optional 3-frame
median), :class:`DeltaWindow` (speech deltas in front of another predictor).
:func:`window_predictor` picks one for a model's speech stage.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from hierface.errors import HierfaceError
from hierface.speech.context import append_deltas

#: methods usable live: their output depends on a bounded window of speech frames
LIVE_METHODS = ("regress", "sam")


class WindowPredictor(Protocol):
    """Output row t of ``predict(S)`` depends only on ``S[t - past : t + future + 1]``."""

    past: int
    future: int

    def predict(self, S: np.ndarray) -> np.ndarray: ...


class RegressWindow:
    """The trajectory regressor's own trajectory (its ``regress``: ridge or perceptrons), context from the regressor."""

    def __init__(self, regressor) -> None:
        self.regressor = regressor
        self.past, self.future = (int(v) for v in regressor.context_)

    def predict(self, S: np.ndarray) -> np.ndarray:
        return self.regressor.regress(S)


class SAMWindow:
    """The SAM: cluster by the frame's own speech, local linear map, optional 3-frame median."""

    def __init__(self, sam) -> None:
        self.sam = sam
        self.past = self.future = 1 if getattr(sam, "postprocess", None) == "median3" else 0

    def predict(self, S: np.ndarray) -> np.ndarray:
        return self.sam.predict(S)


class DeltaWindow:
    """``inner.predict(append_deltas(S))``: deltas widen the context by ``order * window`` each side."""

    def __init__(self, inner: WindowPredictor, *, order: int, window: int) -> None:
        self.inner, self.order, self.window = inner, int(order), int(window)
        self.past = inner.past + self.order * self.window
        self.future = inner.future + self.order * self.window

    def predict(self, S: np.ndarray) -> np.ndarray:
        return self.inner.predict(append_deltas(S, order=self.order, window=self.window))


def window_predictor(synth, method: str) -> WindowPredictor:
    """The window predictor of a :class:`~hierface.synthesis.pipeline.SpeechSynthesiser`'s ``method``.

    Raises
    ------
    HierfaceError
        The method is not trained in this model, or needs the whole utterance (HMCM).
    """
    if method not in LIVE_METHODS:
        raise HierfaceError(f"method {method!r} cannot run live (it needs the whole utterance); choose "
                            f"{' or '.join(LIVE_METHODS)}")
    if method not in synth.methods:
        raise HierfaceError(f"this model has no {method.upper()} (it has {', '.join(synth.methods) or 'none'}); "
                            f"train it with --synth {method}")
    inner = RegressWindow(synth.synths[method]) if method == "regress" else SAMWindow(synth.synths[method])
    if synth.speech_deltas:
        return DeltaWindow(inner, order=synth.speech_deltas, window=synth.delta_window)
    return inner


def default_method(synth) -> str:
    """``regress`` when the model has it, else ``sam``."""
    for m in LIVE_METHODS:
        if m in synth.methods:
            return m
    raise HierfaceError(f"this model has no speech synthesiser that runs live (it has {', '.join(synth.methods)}); "
                        "train it with --synth regress or --synth sam")


def check_lookahead(predictor: WindowPredictor, lookahead: int | None) -> int:
    """The lookahead in frames: ``lookahead`` (0 .. ``future``), or the predictor's full ``future``."""
    if lookahead is None:
        return int(predictor.future)
    L = int(lookahead)
    if L < 0:
        raise HierfaceError(f"the lookahead must be >= 0 frames, got {L}")
    return min(L, int(predictor.future))


def _row(predictor: WindowPredictor, rows: np.ndarray, t_in_rows: int) -> np.ndarray:
    return np.asarray(predictor.predict(rows), dtype=np.float64)[t_in_rows]


def bounded_predict(predictor: WindowPredictor, S: np.ndarray, *, lookahead: int | None = None) -> np.ndarray:
    """The whole-track form of :class:`StreamingWindow`: row t predicted with speech up to t + L only."""
    S = np.asarray(S, dtype=np.float64)
    L = check_lookahead(predictor, lookahead)
    T = len(S)
    P = int(predictor.past)
    out = [_row(predictor, S[max(0, t - P): min(T, t + L + 1)], t - max(0, t - P)) for t in range(T)]
    return np.asarray(out)


class StreamingWindow:
    """Feed speech rows as they come; get each output row once its lookahead has arrived.

    Parameters
    ----------
    predictor : WindowPredictor
    lookahead : frames of future speech to wait for (default the predictor's whole ``future``)
    """

    def __init__(self, predictor: WindowPredictor, *, lookahead: int | None = None) -> None:
        self.predictor = predictor
        self.lookahead = check_lookahead(predictor, lookahead)
        self.past = int(predictor.past)
        # full context: rows t-P .. t+F must all be present (or the stream ended)
        self._keep = self.past + self.lookahead + 1
        self._rows: list[np.ndarray] = []
        self._first = 0  # stream index of self._rows[0]
        self.n_in = 0
        self.n_out = 0

    def _emit(self, t: int, end: int) -> np.ndarray:
        lo = max(0, t - self.past)
        rows = np.asarray(self._rows[lo - self._first: end - self._first])
        return _row(self.predictor, rows, t - lo)

    def push(self, rows: np.ndarray) -> np.ndarray:
        """Add speech rows ``(k, n)``; return the output rows now complete ``(m, d)`` (m may be 0)."""
        out = []
        for r in np.asarray(rows, dtype=np.float64):
            self._rows.append(r)
            self.n_in += 1
            t = self.n_in - 1 - self.lookahead
            if t >= 0:
                out.append(self._emit(t, self.n_in))
                self.n_out += 1
            excess = len(self._rows) - self._keep
            if excess > 0:
                del self._rows[:excess]
                self._first += excess
        return np.asarray(out).reshape(len(out), -1) if out else np.zeros((0, 0))

    def flush(self) -> np.ndarray:
        """The remaining output rows at the end of the stream."""
        out = []
        while self.n_out < self.n_in:
            out.append(self._emit(self.n_out, self.n_in))
            self.n_out += 1
        return np.asarray(out) if out else np.zeros((0, 0))
