"""Post-processing filters against hand-computed values (Sec. 6.3 and 8.3)."""

from __future__ import annotations

import math

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal

from hierface.synthesis.smoothing import inverse_sd_gaussian, local_sd, median3


def test_median3_hand_values_and_edges():
    x = np.array([0.0, 5.0, 1.0, 2.0, 8.0, 3.0])
    # padded: 0 0 5 1 2 8 3 3 -> medians of each window of three
    assert_array_equal(median3(x), [0.0, 1.0, 2.0, 2.0, 3.0, 3.0])


def test_median3_removes_single_frame_spike_per_column():
    x = np.zeros((7, 2))
    x[3, 0] = 10.0
    x[:, 1] = np.arange(7.0)  # a ramp is left alone
    y = median3(x)
    assert_array_equal(y[:, 0], np.zeros(7))
    assert_array_equal(y[:, 1], np.arange(7.0))


def test_median3_short_tracks_unchanged():
    assert_array_equal(median3(np.array([[1.0], [9.0]])), [[1.0], [9.0]])


def test_local_sd_hand_values_truncated_at_edges():
    x = np.array([0.0, 3.0, 0.0, 0.0])
    # windows: [0,3] [0,3,0] [3,0,0] [0,0]
    assert_allclose(local_sd(x), [1.5, math.sqrt(2.0), math.sqrt(2.0), 0.0], atol=1e-12)


def test_inverse_sd_gaussian_hand_values():
    x = np.array([1.0, 2.0, 2.0, 2.0, 6.0])
    # local s.d. (ddof 0): [0.5, sqrt(2)/3, 0, sqrt(32/9)=4*sqrt(2)/3, 2]; min 0, max 2
    sd = np.array([0.5, math.sqrt(2) / 3, 0.0, 4 * math.sqrt(2) / 3, 2.0])
    sigma = 1.0 - sd / 2.0
    expected = np.empty(5)
    # t=0: mask truncated to taps 0, +1
    w = math.exp(-1 / (2 * sigma[0] ** 2))
    expected[0] = (1.0 * 1 + w * 2) / (1 + w)
    for t in (1, 2, 3):
        w = math.exp(-1 / (2 * sigma[t] ** 2))
        expected[t] = (w * x[t - 1] + x[t] + w * x[t + 1]) / (1 + 2 * w)
    expected[4] = 6.0  # sigma = 0: identity
    got = inverse_sd_gaussian(x)
    assert_allclose(got, expected, rtol=1e-12)
    assert_allclose(got[0], 1.29134, atol=1e-4)
    assert_allclose(got[1], 1.77031, atol=1e-4)


def test_inverse_sd_gaussian_keeps_big_steps_and_smooths_quiet_jitter():
    rng = np.random.default_rng(0)
    x = np.concatenate([np.zeros(20), 10 * np.ones(20)]) + 0.05 * rng.normal(size=40)
    y = inverse_sd_gaussian(x[:, None])[:, 0]
    # the step (largest local s.d.) is kept almost exactly
    assert abs(y[19] - x[19]) < 0.05 and abs(y[20] - x[20]) < 0.05
    # jitter away from the step is reduced
    quiet = slice(2, 17)
    assert np.std(np.diff(y[quiet])) < 0.8 * np.std(np.diff(x[quiet]))


def test_inverse_sd_gaussian_constant_and_columns_independent():
    x = np.column_stack([np.full(6, 3.0), np.array([0, 1, 0, 1, 0, 1.0])])
    y = inverse_sd_gaussian(x)
    assert_allclose(y[:, 0], 3.0)
    assert_allclose(inverse_sd_gaussian(x[:, 1]), y[:, 1])
