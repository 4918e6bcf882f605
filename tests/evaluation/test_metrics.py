from __future__ import annotations

import numpy as np
import pytest

from hierface.evaluation import metrics as m


def test_rms_and_shape_rms_by_hand():
    assert m.rms([1.0, 3.0], [0.0, 0.0]) == pytest.approx(np.sqrt(5.0))
    a = np.zeros((2, 2, 2))
    b = a.copy()
    b[0, 0] = [3.0, 4.0]  # one point 5 px off out of 4 points
    assert m.shape_rms_px(a, b) == pytest.approx(np.sqrt(25 / 4))
    np.testing.assert_allclose(m.rms_per_frame(a, b), [np.sqrt(25 / 4), 0.0])
    with pytest.raises(ValueError):
        m.rms(np.zeros(3), np.zeros(4))


def test_correlation_and_lag():
    t = np.sin(np.linspace(0, 12, 200)) + 0.3 * np.cos(np.linspace(0, 41, 200))
    assert m.correlation(t, 2 * t + 1) == pytest.approx(1.0)
    assert m.correlation(t, -t) == pytest.approx(-1.0)
    assert np.isnan(m.correlation(t, np.ones_like(t)))
    late = np.roll(t, 3)  # synthetic 3 frames late
    assert m.best_lag(late, t) == 3
    assert m.best_lag(np.roll(t, -2), t) == -2
    assert m.best_lag(t, t) == 0


def test_mouth_geometry():
    lm = np.zeros((1, 68, 2))
    lm[0, 61:64, 1] = 10.0
    lm[0, 65:68, 1] = 14.0
    lm[0, 48], lm[0, 54] = [0, 0], [30, 0]
    assert m.inner_lip_height(lm)[0] == pytest.approx(4.0)
    assert m.mouth_width(lm)[0] == pytest.approx(30.0)
    assert m.summarise([1.0, 3.0, float("nan")]) == {"mean": 2.0, "std": 1.0}
