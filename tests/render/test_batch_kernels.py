"""The reconstruction stream's compiled kernels against their numpy definitions."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.render.batch_kernels import nearest_keys, repeats_previous
from hierface.render.reconstruct import _reuse_index


def _nearest_reference(P, ku, base, kv2, alpha, beta):
    """The numpy expression nearest_keys replaces (as _NodeLinear.decode computed it)."""
    rows = np.empty(len(P), dtype=np.intp)
    d2 = np.empty(P.shape[1])
    for i in range(len(P)):
        np.add(ku, P[i], out=d2)
        d2 *= -2.0 * alpha[i]
        d2 += base
        d2 -= beta[i] * kv2
        rows[i] = np.argmin(d2)
    return rows


@pytest.mark.parametrize("seed", range(6))
def test_nearest_keys_equals_the_numpy_argmin(seed):
    rng = np.random.default_rng(seed)
    B, R = 17, 2000
    P = rng.normal(size=(B, R)).astype(np.float32)
    ku, kv2 = rng.normal(size=R), rng.normal(size=R)
    base = rng.normal(size=R) * 10
    base[rng.integers(0, R, 50)] = np.inf  # excluded rows (outlier colours) are never nearest
    alpha, beta = rng.uniform(0.5, 2, B), rng.normal(size=B)
    if seed % 2:  # near ties: coarse values, so many distances are equal
        P, ku, kv2 = np.round(P), np.round(ku), np.round(kv2)
        base[np.isfinite(base)] = np.round(base[np.isfinite(base)])
    got = np.empty(B, dtype=np.intp)
    nearest_keys(P, ku, base, kv2, alpha, beta, got)
    np.testing.assert_array_equal(got, _nearest_reference(P, ku, base, kv2, alpha, beta))


def test_nearest_keys_ties_and_nan_follow_argmin():
    P = np.zeros((3, 4), dtype=np.float32)
    ku = np.zeros(4)
    kv2 = np.zeros(4)
    alpha, beta = np.ones(3), np.zeros(3)
    base = np.array([3.0, 1.0, 1.0, 2.0])  # a tie: the first of the two
    got = np.empty(3, dtype=np.intp)
    nearest_keys(P, ku, base, kv2, alpha, beta, got)
    assert list(got) == [1, 1, 1]
    base = np.array([3.0, 1.0, np.nan, 0.0])  # a NaN wins, as in np.argmin
    nearest_keys(P, ku, base, kv2, alpha, beta, got)
    assert list(got) == [2, 2, 2] == [np.argmin(base)] * 3
    base = np.full(4, np.inf)  # every row excluded: the first
    nearest_keys(P, ku, base, kv2, alpha, beta, got)
    assert list(got) == [0, 0, 0] == [np.argmin(base)] * 3


def test_repeats_previous_marks_rows_equal_to_the_one_before():
    rows = np.array([[1, 2], [1, 2], [1, 3], [1, 3], [1, 3], [0, 0]], dtype=np.float32)
    same = np.zeros(6, dtype=bool)
    repeats_previous(rows, rows[0], False, same)
    assert list(same) == [False, True, False, True, True, False]
    repeats_previous(rows, np.array([1, 2], np.float32), True, same)
    assert same[0]
    repeats_previous(rows, np.array([1, 2.5], np.float32), True, same)
    assert not same[0]
    nan = np.full((2, 2), np.nan)
    repeats_previous(nan, nan[0], True, np.zeros(2, bool))
    out = np.ones(2, bool)
    repeats_previous(nan, nan[0], True, out)
    assert not out.any()  # NaN never equals itself (as numpy's ==)


def test_reuse_index_points_repeats_at_the_last_fresh_row():
    rows = np.array([[5.0], [5.0], [6.0], [6.0], [7.0]])
    np.testing.assert_array_equal(_reuse_index(rows, None), [0, 0, 2, 2, 4])
    # the first rows repeat the previous batch's last row: index B stands for it
    np.testing.assert_array_equal(_reuse_index(rows, np.array([5.0])), [5, 5, 2, 2, 4])
    np.testing.assert_array_equal(_reuse_index(rows[:0], None), np.zeros(0))
