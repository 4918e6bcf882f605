"""RGB <-> YIQ."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.testing import assert_allclose

from hierface.models.colour import RGB_TO_YIQ, YIQ_TO_RGB, rgb_to_yiq, yiq_to_rgb


def test_known_values():
    assert_allclose(rgb_to_yiq(np.array([1.0, 1.0, 1.0])), [1.0, 0.0, 0.0], atol=1e-12)
    assert_allclose(rgb_to_yiq(np.array([1.0, 0.0, 0.0])), [0.299, 0.596, 0.211], atol=1e-12)
    assert_allclose(rgb_to_yiq(np.array([0.0, 0.0, 1.0])), [0.114, -0.322, 0.312], atol=1e-12)
    grey = rgb_to_yiq(np.full((2, 2, 3), 128, dtype=np.uint8))
    assert grey.dtype == np.float32
    assert_allclose(grey[..., 0], 128.0, rtol=1e-6)
    assert_allclose(grey[..., 1:], 0.0, atol=1e-4)
    assert_allclose(YIQ_TO_RGB @ RGB_TO_YIQ, np.eye(3), atol=1e-14)
    # the familiar inverse coefficients (R = Y + 0.956 I + 0.621 Q ...)
    assert_allclose(YIQ_TO_RGB[0], [1.0, 0.956, 0.621], atol=2e-3)


@settings(max_examples=50, deadline=None)
@given(arrays(np.float32, (7, 3), elements=st.floats(0, 255, width=32)))
def test_round_trip_float32(rgb):
    yiq = rgb_to_yiq(rgb)
    assert yiq.dtype == np.float32
    assert_allclose(yiq_to_rgb(yiq), rgb, atol=1e-3)


def test_round_trip_float64_exact_and_vectorised():
    rgb = np.random.default_rng(0).uniform(0, 1, size=(4, 5, 6, 3))
    out = yiq_to_rgb(rgb_to_yiq(rgb))
    assert out.dtype == np.float64 and out.shape == rgb.shape
    assert_allclose(out, rgb, atol=1e-14)
    assert_allclose(yiq_to_rgb(np.array([[2.0, 0.0, 0.0]]), clip=(0, 1)), [[1.0, 1.0, 1.0]])
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        rgb_to_yiq(np.zeros((4, 4)))
