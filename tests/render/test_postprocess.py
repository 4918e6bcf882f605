"""Unsharp masking, eq. (9.7)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from hierface.render.postprocess import unsharp_kernel, unsharp_mask


def test_kernel_is_eq_9_7_and_sums_to_one():
    k = unsharp_kernel(0.1)
    expected = np.array([[-0.1, -0.9, -0.1], [-0.9, 5.1, -0.9], [-0.1, -0.9, -0.1]]) / 1.1
    assert_allclose(k, expected)
    assert k.sum() == pytest.approx(1.0)


@given(st.floats(0.0, 1.0))
def test_kernel_sums_to_one_for_any_alpha(alpha):
    assert unsharp_kernel(alpha).sum() == pytest.approx(1.0)


def test_against_hand_computation():
    # a 5x5 image with two non-zero pixels, every output worked out by hand
    img = np.zeros((5, 5))
    img[2, 2] = 10.0
    img[1, 2] = 1.0  # a 4-neighbour of the centre
    out = unsharp_mask(img, alpha=0.1)
    # centre: 5.1/1.1 * 10 + (-0.9/1.1) * 1
    assert out[2, 2] == pytest.approx((5.1 * 10 - 0.9 * 1) / 1.1)
    # pixel (1, 2): centre weight on itself (1) and 4-neighbour weight on (2, 2) (10)
    assert out[1, 2] == pytest.approx((5.1 * 1 - 0.9 * 10) / 1.1)
    # diagonal neighbour (1, 1) of the centre: -0.1 * 10 + (-0.9) * 1 (its neighbour (1, 2))
    assert out[1, 1] == pytest.approx((-0.1 * 10 - 0.9 * 1) / 1.1)
    # far corner sees nothing
    assert out[4, 4] == pytest.approx(0.0)


def test_flat_image_unchanged_including_edges():
    img = np.full((6, 7, 3), 0.37, dtype=np.float32)
    out = unsharp_mask(img)
    assert out.dtype == np.float32
    assert_allclose(out, img, atol=1e-6)


def test_uint8_is_clipped_and_keeps_dtype():
    img = np.full((5, 5, 3), 128, dtype=np.uint8)
    img[2, 2] = 250
    img[0, 0] = 5
    out = unsharp_mask(img)
    assert out.dtype == np.uint8 and out.shape == img.shape
    assert out[2, 2, 0] == 255  # 128 + 5.1/1.1*122 overflows
    assert out[1, 2, 0] < 128  # the halo beside a bright pixel is darker
    # channels are filtered independently: equal channels stay equal
    assert_array_equal(out[..., 0], out[..., 1])


def test_channels_independent():
    rng = np.random.default_rng(0)
    img = rng.random((8, 9, 3))
    out = unsharp_mask(img, alpha=0.3)
    for c in range(3):
        assert_allclose(out[..., c], unsharp_mask(img[..., c], alpha=0.3))


def test_bad_input():
    with pytest.raises(ValueError):
        unsharp_kernel(-0.5)
    with pytest.raises(ValueError):
        unsharp_mask(np.zeros(4))
    with pytest.raises(TypeError):
        unsharp_mask(np.zeros((3, 3), dtype=np.int32))


@pytest.mark.parametrize("shape", [(9, 11), (9, 11, 3), (7, 8, 6)])
def test_unsharp_mask_equals_scipy_correlation(shape):
    """The OpenCV filter used for speed = eq. (9.7) by scipy's correlate with repeated borders."""
    from scipy.ndimage import correlate

    img = np.random.default_rng(1).random(shape) * 255.0
    k = unsharp_kernel(0.1)
    want = correlate(img, k if img.ndim == 2 else k[:, :, None], mode="nearest")
    np.testing.assert_allclose(unsharp_mask(img, alpha=0.1), want, atol=1e-9)
    np.testing.assert_allclose(unsharp_mask(img.astype(np.float32), alpha=0.1), want, atol=2e-3)


def test_kept_kernel_is_the_fresh_one_and_read_only():
    """unsharp_mask keeps its cast kernel per (alpha, dtype); the filter is the same as with a fresh kernel."""
    import cv2

    from hierface.render.postprocess import _cached_kernel

    img = np.random.default_rng(2).random((10, 12, 3)).astype(np.float32) * 255
    for _ in range(2):  # (the second call uses the kept kernel)
        want = cv2.filter2D(img, -1, unsharp_kernel(0.25).astype(np.float32), borderType=cv2.BORDER_REPLICATE)
        assert_array_equal(unsharp_mask(img, alpha=0.25), want)
    k = _cached_kernel(0.25, np.dtype(np.float32))
    assert not k.flags.writeable
    unsharp_kernel(0.25)[:] = 0.0  # the public kernel is a fresh array each time: changing it changes nothing
    assert_array_equal(unsharp_mask(img, alpha=0.25), want)
    with pytest.raises(TypeError):
        unsharp_mask(np.zeros((3, 3), dtype=np.complex64))
