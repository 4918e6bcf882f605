"""Delta (regression) coefficients for speech tracks (hierface.speech.context)."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.speech.context import append_deltas, deltas


def test_deltas_hand_values():
    x = np.array([[0.0], [1.0], [4.0], [9.0], [16.0]])
    # window 1: (x[t+1] - x[t-1]) / 2, ends replicated
    np.testing.assert_allclose(deltas(x, window=1)[:, 0], [0.5, 2.0, 4.0, 6.0, 3.5])
    # window 2 at t = 2: (1 * (9 - 1) + 2 * (16 - 0)) / (2 * (1 + 4)) = 40 / 10
    d2 = deltas(x, window=2)[:, 0]
    assert d2[2] == pytest.approx(4.0)
    # t = 0: x[-1] = x[-2] = x[0] = 0 -> (1 * (1 - 0) + 2 * (4 - 0)) / 10
    assert d2[0] == pytest.approx(0.9)


def test_deltas_of_a_ramp_are_its_slope_and_constants_give_zero():
    t = np.arange(20.0)
    x = np.stack([3.0 * t, np.full(20, 7.0)], axis=1)
    d = deltas(x, window=2)
    np.testing.assert_allclose(d[2:-2, 0], 3.0)  # exact away from the ends
    np.testing.assert_allclose(d[:, 1], 0.0)


def test_append_deltas_shapes_and_order():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 4))
    np.testing.assert_array_equal(append_deltas(x, order=0), x)
    y = append_deltas(x, order=2, window=2)
    assert y.shape == (30, 12)
    np.testing.assert_array_equal(y[:, :4], x)
    np.testing.assert_allclose(y[:, 4:8], deltas(x, window=2))
    np.testing.assert_allclose(y[:, 8:], deltas(deltas(x, window=2), window=2))


def test_bad_arguments():
    with pytest.raises(ValueError):
        deltas(np.zeros(5), window=2)
    with pytest.raises(ValueError):
        deltas(np.zeros((5, 2)), window=0)
    with pytest.raises(ValueError):
        append_deltas(np.zeros((5, 2)), order=-1)


def test_a_stack_of_tracks_gets_each_tracks_own_deltas():
    rng = np.random.default_rng(3)
    stack = rng.normal(size=(5, 9, 3))  # five 9-frame tracks: each with its own replicated ends
    got = append_deltas(stack, order=2, window=2)
    assert got.shape == (5, 9, 9)
    for i in range(5):
        np.testing.assert_array_equal(got[i], append_deltas(stack[i], order=2, window=2))
