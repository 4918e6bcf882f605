"""Appearance-track interpolation 25 <-> 50 Hz (thesis Sec. 5.1), centre-aligned."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.testing import assert_allclose, assert_array_equal

from hierface.models.interpolate import (
    downsample_tracks,
    frame_centres,
    resample_track,
    upsample_tracks,
)

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


def test_hand_made_weights():
    v = np.array([[0.0, 10.0], [4.0, 20.0], [8.0, 60.0]])
    up = upsample_tracks(v)
    assert up.shape == (6, 2)
    expected = np.array([
        v[0],                        # s0: before the first centre, held
        0.75 * v[0] + 0.25 * v[1],   # s1
        0.25 * v[0] + 0.75 * v[1],   # s2
        0.75 * v[1] + 0.25 * v[2],   # s3
        0.25 * v[1] + 0.75 * v[2],   # s4
        v[2],                        # s5: after the last centre, held
    ])
    assert_allclose(up, expected, atol=1e-12)


def test_downsample_is_pair_mean():
    s = np.arange(12.0).reshape(6, 2) ** 2
    d = downsample_tracks(s)
    assert d.shape == (3, 2)
    assert_allclose(d, 0.5 * (s[0::2] + s[1::2]))
    with pytest.raises(ValueError, match="whole number"):
        downsample_tracks(s[:5])
    assert downsample_tracks(s[:5], n_frames=3).shape == (3, 2)


def test_one_d_and_errors():
    assert upsample_tracks(np.array([1.0, 3.0])).shape == (4,)
    with pytest.raises(ValueError):
        upsample_tracks(np.zeros((0, 3)))
    with pytest.raises(ValueError):
        upsample_tracks(np.zeros((4, 3)), src_rate=50, dst_rate=25)
    with pytest.raises(ValueError):
        downsample_tracks(np.zeros((4, 3)), src_rate=25, dst_rate=50)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 40), d=st.integers(1, 4), data=st.data())
def test_exactly_two_rows_per_input_row(n, d, data):
    v = data.draw(arrays(np.float64, (n, d), elements=finite))
    up = upsample_tracks(v)
    assert up.shape == (2 * n, d)
    # every value is a convex combination of the neighbouring video frames
    i = np.arange(2 * n) // 2
    lo = np.minimum(v[np.maximum(i - 1, 0)], v[np.minimum(i + 1, n - 1)])
    lo = np.minimum(lo, v[i])
    hi = np.maximum(np.maximum(v[np.maximum(i - 1, 0)], v[np.minimum(i + 1, n - 1)]), v[i])
    assert np.all(up >= lo - 1e-9) and np.all(up <= hi + 1e-9)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 40), a=finite, b=finite)
def test_a_linear_motion_is_sampled_at_the_speech_frame_centres(n, a, b):
    # appearance moving linearly in time, seen at the video frame centres ...
    f = lambda t: a + b * t  # noqa: E731
    v = f(frame_centres(n, rate=25))[:, None]
    up = upsample_tracks(v)[:, 0]
    # ... is, between the first and last video centres, exactly that motion at the speech centres
    t = frame_centres(2 * n, rate=50)
    assert_allclose(up[1:-1], f(t[1:-1]), atol=1e-9 * (1 + abs(a) + abs(b) * n))
    # and the pair mean of the speech frames gives back the video frames' values
    down = downsample_tracks(f(t)[:, None])[:, 0]
    assert_allclose(down, v[:, 0], atol=1e-9 * (1 + abs(a) + abs(b) * n))


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 30), c=finite)
def test_constants_stay_constant(n, c):
    assert_allclose(upsample_tracks(np.full((n, 3), c)), c, atol=1e-9)


def test_round_trip_is_a_mild_smoothing():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(20, 3))
    back = downsample_tracks(upsample_tracks(v))
    # interior rows: 1/8, 3/4, 1/8 of the neighbouring video frames
    assert_allclose(back[1:-1], 0.125 * v[:-2] + 0.75 * v[1:-1] + 0.125 * v[2:], atol=1e-12)


def test_general_rates_keep_the_same_clock():
    v = np.arange(10.0)[:, None]  # value = video frame index
    up = resample_track(v, src_rate=25, dst_rate=100)
    assert up.shape == (40, 1)
    # 100 Hz frame 9 has its centre at 95 ms: video position 95 ms * 25 Hz - 0.5 = 1.875
    assert_allclose(up[9, 0], 1.875)
    assert_array_equal(resample_track(v, src_rate=25, dst_rate=25), v)
