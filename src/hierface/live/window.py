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
(the same windows through :func:`predict_rows`). With ``L >= future`` both equal ``predict(S)``
up to rounding.

Only one row of each window's prediction is wanted, so a predictor may offer
``predict_at(windows, index)``: row ``index`` of ``predict(w)`` for each of a stack of equal windows
``(N, W, k) -> (N, d)``, computing that row alone for the whole stack at once (the regressor's
window is 21-39 rows, so this is 20-40x less work and one matrix product instead of N). Without
it, :func:`predict_rows` calls ``predict`` window by window. The two agree to rounding (the same
operations; a matrix product over N rows may round differently from one over W rows).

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
from hierface.synthesis.regress import window_offsets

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
        #: the front-end cepstra its windows hold (0: speech parameters), see :func:`stream_mfcc`
        self.input_mfcc = int(getattr(regressor, "input_mfcc", 0))

    def predict(self, S: np.ndarray) -> np.ndarray:
        return self.regressor.regress(S)

    def predict_at(self, windows: np.ndarray, index: int) -> np.ndarray:
        """Row ``index`` of :meth:`predict` of each window ``(N, W, k)`` -> ``(N, d)``.

        The regressor's steps (its deltas and standardisation) on the window rows that row ``index``
        reads (its context offsets, clipped to the window as ``stack_window`` clips them), stacked
        and centred as :meth:`TrajectoryRegressor.regress` stacks them, then its
        :meth:`~TrajectoryRegressor.predict_design` (perceptrons or ridge, rest gate) for all N
        windows in one product.
        """
        r = self.regressor
        W = np.asarray(windows, dtype=np.float64)
        n, width, k = W.shape
        if k != r.n_features_in_:
            raise HierfaceError(f"speech windows have {k} columns; this regressor was trained on {r.n_features_in_}")
        F = append_deltas(W, order=r.deltas, window=r.delta_window) if r.deltas else W
        idx = np.clip(int(index) + window_offsets(r.past_, r.future_, r.stride), 0, width - 1)
        return r.predict_design(((F[:, idx, :] - r.s_mean_) / r.s_std_).reshape(n, -1) - r.x_mean_)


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

    def predict_at(self, windows: np.ndarray, index: int) -> np.ndarray:
        """Row ``index`` of :meth:`predict` of each window ``(N, W, k)`` (each with its own deltas)."""
        return predict_rows(self.inner, append_deltas(windows, order=self.order, window=self.window), index)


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
    if synth.speech_deltas and not stream_mfcc(inner):  # the speech stage's deltas are of speech parameters
        return DeltaWindow(inner, order=synth.speech_deltas, window=synth.delta_window)
    return inner


def stream_mfcc(predictor: WindowPredictor) -> int | None:
    """The normalised cepstra ``predictor`` reads (``StreamingSpeech(n_mfcc=...)``), None for speech parameters."""
    return int(getattr(predictor, "input_mfcc", 0)) or None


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


def predict_rows(predictor: WindowPredictor, windows: np.ndarray, index: int) -> np.ndarray:
    """Row ``index`` of ``predictor.predict(w)`` for each window of ``windows`` ``(N, W, k)`` -> ``(N, d)``.

    One call of the predictor's ``predict_at`` when it has one, else ``predict`` window by window.
    """
    at = getattr(predictor, "predict_at", None)
    if at is not None:
        return np.asarray(at(windows, index), dtype=np.float64)
    return np.stack([np.asarray(predictor.predict(w), dtype=np.float64)[index] for w in windows])


#: windows predicted together by :func:`bounded_predict` (bounds the memory of a long recording)
BATCH_WINDOWS = 512


def bounded_predict(predictor: WindowPredictor, S: np.ndarray, *, lookahead: int | None = None) -> np.ndarray:
    """The whole-track form of :class:`StreamingWindow`: row t predicted with speech up to t + L only.

    Row ``t`` is row ``t - lo`` of the prediction of the window ``S[lo : hi]``,
    ``lo = max(0, t - past)``, ``hi = min(T, t + L + 1)``. Windows of the same width and row (all
    but the first ``past`` and the last ``L`` rows share one) are predicted together
    (:func:`predict_rows`, at most :data:`BATCH_WINDOWS` at a time).
    """
    S = np.asarray(S, dtype=np.float64)
    L = check_lookahead(predictor, lookahead)
    T = len(S)
    P = int(predictor.past)
    if T == 0:
        return np.zeros((0, 0))
    t = np.arange(T)
    lo = np.maximum(0, t - P)
    width = np.minimum(T, t + L + 1) - lo
    groups: dict[tuple[int, int], list[int]] = {}
    for ti, w, i in zip(t.tolist(), width.tolist(), (t - lo).tolist()):
        groups.setdefault((w, i), []).append(ti)
    out = None
    for (w, i), ts in groups.items():
        view = np.lib.stride_tricks.sliding_window_view(S, w, axis=0)  # (T - w + 1, k, w)
        for b in range(0, len(ts), BATCH_WINDOWS):
            rows = np.asarray(ts[b:b + BATCH_WINDOWS])
            windows = np.ascontiguousarray(view[lo[rows]].transpose(0, 2, 1))  # (n, w, k)
            pred = predict_rows(predictor, windows, i)
            if out is None:
                out = np.empty((T, pred.shape[1]))
            out[rows] = pred
    return out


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
        return predict_rows(self.predictor, rows[None], t - lo)[0]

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
