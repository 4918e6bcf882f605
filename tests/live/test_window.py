"""Window predictors: streaming with a bounded lookahead equals the whole-track form."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from hierface.errors import HierfaceError
from hierface.live.window import (
    DeltaWindow,
    RegressWindow,
    StreamingWindow,
    bounded_predict,
    check_lookahead,
    predict_rows,
    stream_mfcc,
)
from hierface.speech.context import append_deltas


class LinearWindow:
    """A small window predictor: y_t = sum_o S[clip(t + o)] @ W_o for o in -past..future."""

    def __init__(self, past: int, future: int, k: int, d: int, seed: int = 0) -> None:
        self.past, self.future = past, future
        self.W = np.random.default_rng(seed).standard_normal((past + future + 1, k, d))

    def predict(self, S: np.ndarray) -> np.ndarray:
        T = len(S)
        idx = np.clip(np.arange(T)[:, None] + np.arange(-self.past, self.future + 1)[None, :], 0, T - 1)
        return np.einsum("tok,okd->td", S[idx], self.W)


def _stream(sw, S, step):
    parts = [sw.push(S[i:i + step]) for i in range(0, len(S), step)] + [sw.flush()]
    return np.concatenate([p for p in parts if p.size])


@pytest.mark.parametrize("lookahead", [0, 1, 3, 5, None])
@pytest.mark.parametrize("step", [1, 4, 100])
def test_streaming_equals_bounded_predict(lookahead, step):
    pred = LinearWindow(3, 5, 4, 2)
    S = np.random.default_rng(2).standard_normal((57, 4))
    got = _stream(StreamingWindow(pred, lookahead=lookahead), S, step)
    assert_array_equal(got, bounded_predict(pred, S, lookahead=lookahead))


def test_full_lookahead_is_the_full_context_prediction():
    pred = LinearWindow(2, 4, 3, 2, seed=1)
    S = np.random.default_rng(4).standard_normal((40, 3))
    assert_allclose(bounded_predict(pred, S, lookahead=4), pred.predict(S), atol=1e-12)
    assert_allclose(bounded_predict(pred, S, lookahead=99), pred.predict(S), atol=1e-12)


def test_short_lookahead_sees_the_speech_as_if_it_ended_at_t_plus_L():
    pred = LinearWindow(1, 3, 1, 1, seed=2)
    S = np.arange(10, dtype=float)[:, None]
    got = bounded_predict(pred, S, lookahead=1)
    t = 4  # window S[3..5], then S[5] repeated for the frames the predictor would read beyond
    cut = S[3:6]
    assert_allclose(got[t], pred.predict(cut)[1])
    W = pred.W[:, 0, 0]
    assert_allclose(got[t, 0], W[0] * 3 + W[1] * 4 + W[2] * 5 + W[3] * 5 + W[4] * 5)


def test_streaming_waits_exactly_the_lookahead():
    pred = LinearWindow(2, 6, 2, 1)
    sw = StreamingWindow(pred, lookahead=3)
    S = np.ones((10, 2))
    assert sw.push(S[:3]).shape[0] == 0  # frames 0..2: frame 0 needs frame 3
    assert sw.push(S[3:4]).shape[0] == 1
    assert sw.push(S[4:9]).shape[0] == 5
    assert sw.flush().shape[0] == 3
    assert len(sw._rows) <= 2 + 3 + 1  # only past + lookahead + 1 rows are kept


def test_delta_window_widens_the_context():
    inner = LinearWindow(2, 3, 6, 2)
    dw = DeltaWindow(inner, order=1, window=2)
    assert (dw.past, dw.future) == (4, 5)
    S = np.random.default_rng(5).standard_normal((30, 3))
    assert_allclose(dw.predict(S), inner.predict(append_deltas(S, order=1, window=2)))
    got = _stream(StreamingWindow(dw, lookahead=2), S, 3)
    assert_array_equal(got, bounded_predict(dw, S, lookahead=2))


def test_lookahead_checks():
    pred = LinearWindow(1, 4, 1, 1)
    assert check_lookahead(pred, None) == 4 and check_lookahead(pred, 9) == 4 and check_lookahead(pred, 2) == 2
    with pytest.raises(HierfaceError, match=">= 0"):
        check_lookahead(pred, -1)


def _per_window(pred, S, L):
    """bounded_predict's definition, one predict() per row (the reference)."""
    T, P = len(S), pred.past
    return np.array([pred.predict(S[max(0, t - P): min(T, t + L + 1)])[t - max(0, t - P)] for t in range(T)])


class _Counting:
    """A predictor wrapper counting predict / predict_at calls."""

    def __init__(self, inner) -> None:
        self.inner, self.past, self.future = inner, inner.past, inner.future
        self.calls = 0

    def predict(self, S):
        self.calls += 1
        return self.inner.predict(S)

    def predict_at(self, windows, index):
        self.calls += 1
        return self.inner.predict_at(windows, index)


@pytest.fixture(scope="module", params=["ridge", "mlp", "mlp+rest gate"])
def regress_window(request):
    """A small trajectory regressor (internal deltas; ridge or perceptrons; with or without the rest
    gate, learnt from the quiet first channel) as a window predictor."""
    from hierface.synthesis.regress import TrajectoryRegressor

    rng = np.random.default_rng(7)
    S = [rng.standard_normal((60, 3)) for _ in range(4)]
    A = [np.tanh(np.cumsum(s, axis=0)[:, :2] * 0.3) for s in S]
    gate = request.param.endswith("gate")
    silent = [s[:, 0] < -0.3 for s in S] if gate else None
    r = TrajectoryRegressor(windows=[(4, 6)], alphas=[1.0], stride=2, deltas=1, delta_window=2,
                            model=request.param.split("+")[0], hidden=16, rest_modes=2,
                            random_state=0).fit(A, S, silent=silent)
    assert r.has_rest_gate == gate
    if gate:
        r.rest_radius_ *= 0.01  # a narrow range of resting mouths: the gate moves every silent-sounding row
    return RegressWindow(r)


@pytest.mark.parametrize("index", [0, 3, 8, 16])
def test_regressor_predict_at_is_the_row_of_predict(regress_window, index):
    windows = np.random.default_rng(index).standard_normal((6, 17, 3))
    windows[:3, :, 0] -= 1.0  # half of them quiet in the channel the gate learnt silence from
    got = predict_rows(regress_window, windows, index)
    want = np.stack([regress_window.predict(w)[index] for w in windows])
    assert got.shape == (6, 2)
    assert_allclose(got, want, rtol=0, atol=1e-12)
    r = regress_window.regressor
    if r.has_rest_gate:  # the gate is part of the row (it moves these rows)
        r.rest_gate = False
        try:
            ungated = predict_rows(regress_window, windows, index)
        finally:
            r.rest_gate = True
        assert np.abs(got - ungated).max() > 1e-3


@pytest.mark.parametrize("lookahead", [0, 2, 5, 99])
def test_bounded_predict_batches_the_windows(regress_window, lookahead):
    S = np.random.default_rng(11).standard_normal((300, 3))
    counting = _Counting(regress_window)
    got = bounded_predict(counting, S, lookahead=lookahead)
    assert_allclose(got, _per_window(regress_window, S, lookahead), rtol=0, atol=1e-12)
    # one call per distinct (width, row) of window: the first `past` rows, the last L, one for the rest
    L = min(lookahead, regress_window.future)
    assert counting.calls == regress_window.past + L + 1
    streamed = _stream(StreamingWindow(regress_window, lookahead=lookahead), S, 7)
    assert_allclose(streamed, got, rtol=0, atol=1e-12)


def test_delta_window_predict_at_gives_each_window_its_own_deltas():
    from hierface.synthesis.regress import TrajectoryRegressor

    rng = np.random.default_rng(8)
    S = [rng.standard_normal((50, 3)) for _ in range(3)]
    A = [np.cumsum(s, axis=0)[:, :2] * 0.1 for s in S]
    r = TrajectoryRegressor(windows=[(3, 4)], alphas=[1.0], stride=1).fit(A, [append_deltas(s, order=1) for s in S])
    dw = DeltaWindow(RegressWindow(r), order=1, window=2)  # the speech stage's deltas in front of the regressor
    windows = rng.standard_normal((5, 13, 3))
    assert_allclose(dw.predict_at(windows, 9), np.stack([dw.predict(w)[9] for w in windows]), rtol=0, atol=1e-12)
    track = rng.standard_normal((80, 3))
    assert_allclose(bounded_predict(dw, track, lookahead=2), _per_window(dw, track, 2), rtol=0, atol=1e-12)
    with pytest.raises(HierfaceError, match="columns"):
        RegressWindow(r).predict_at(windows, 0)  # 3 columns; the regressor takes 6 (speech + deltas)


def test_bounded_predict_keeps_memory_bounded_on_a_long_track(regress_window, monkeypatch):
    import hierface.live.window as window

    monkeypatch.setattr(window, "BATCH_WINDOWS", 64)
    counting = _Counting(regress_window)
    S = np.random.default_rng(5).standard_normal((1000, 3))
    got = bounded_predict(counting, S, lookahead=3)
    assert counting.calls == regress_window.past + 3 + int(np.ceil((1000 - regress_window.past - 3) / 64))
    assert_allclose(got[::37], _per_window(regress_window, S, 3)[::37], rtol=0, atol=1e-12)


def test_real_speech_through_a_trained_regressor(live_model, shared_data):
    """LibriVox speech through the model's speech features and trained regressor: the batched rows are
    the per-window predictions."""
    from hierface.live.features import causal_speech_params
    from hierface.speech.audio import load_speech
    from hierface.synthesis.pipeline import speech_signal

    audio, rate = load_speech(sorted((shared_data / "speech" / "librivox").glob("*.wav"))[0])
    pred = live_model.predictor("regress")
    assert stream_mfcc(pred) is None  # the default regressor reads the speech PCA, as SAM does
    S = causal_speech_params(live_model.synth.speech_model, speech_signal(audio, rate), live_model.prior_mean,
                             n_mfcc=stream_mfcc(pred))
    assert S.shape[1] == live_model.synth.speech_model.n_components_
    L = live_model.lookahead_frames("regress", None)
    got = bounded_predict(pred, S, lookahead=L)
    want = _per_window(pred, S, L)
    assert got.shape == want.shape and len(got) > 300
    assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.std(got[:, 0]) > 0.05 * live_model.sds[live_model.node][0]  # not a constant track
