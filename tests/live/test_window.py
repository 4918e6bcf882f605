"""Window predictors: streaming with a bounded lookahead equals the whole-track form."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from hierface.errors import HierfaceError
from hierface.live.window import DeltaWindow, StreamingWindow, bounded_predict, check_lookahead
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
