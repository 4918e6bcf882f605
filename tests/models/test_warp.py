"""Piecewise-affine warp: identity, affine maps, sample -> render round trip."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.ndimage import binary_erosion

from hierface.errors import ModelFileError
from hierface.models.warp import PiecewiseAffineWarp, bilinear_sample, reference_frame

# a hexagon-ish shape with an interior point, in a 40 x 50 frame
REF = np.array([[5.0, 5.0], [25.0, 3.0], [44.0, 8.0], [45.0, 30.0], [24.0, 36.0], [4.0, 30.0], [24.0, 18.0]])


def smooth(x, y, c=0):
    """A smooth test image value at (x, y)."""
    return 100 + 40 * np.sin(0.15 * x + 0.3 * c) + 30 * np.cos(0.11 * y) + 0.5 * x


def smooth_image(h, w, channels=None, affine=None):
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    if affine is not None:  # image2(p) = f(A^-1 (p - t))
        A, t = affine
        Ai = np.linalg.inv(A)
        pts = np.stack([xs - t[0], ys - t[1]], axis=-1) @ Ai.T
        xs, ys = pts[..., 0], pts[..., 1]
    if channels is None:
        return smooth(xs, ys)
    return np.stack([smooth(xs, ys, c) for c in range(channels)], axis=-1)


def test_bilinear_sample_hand_made():
    img = np.array([[0.0, 10.0], [20.0, 30.0]])
    assert_allclose(bilinear_sample(img, np.array([0.5, 0.0, 1.0, 5.0]), np.array([0.5, 1.0, 0.0, -3.0])), [15.0, 20.0, 10.0, 10.0])


def test_tables_and_mask():
    w = PiecewiseAffineWarp(REF, frame_shape=(40, 50))
    assert w.mask.shape == (40, 50)
    assert w.mask.sum() == w.n_pixels
    assert_allclose(w.pixel_bary.sum(axis=1), 1.0)
    # each table entry reproduces its own pixel position
    rec = np.einsum("nk,nkd->nd", w.pixel_bary, REF[w.triangles[w.pixel_triangle]])
    assert_allclose(rec, w.pixel_xy, atol=1e-9)
    # mask == pixels inside the convex hull
    from scipy.spatial import Delaunay

    ys, xs = np.mgrid[0:40, 0:50]
    inside = Delaunay(REF).find_simplex(np.column_stack([xs.ravel(), ys.ravel()]), tol=1e-9) >= 0
    assert np.array_equal(inside.reshape(40, 50), w.mask)


def test_identity_warp_returns_the_image():
    w = PiecewiseAffineWarp(REF, frame_shape=(40, 50))
    img = np.random.default_rng(0).uniform(0, 255, size=(40, 50, 3))
    tex = w.sample(img, REF, dtype=np.float64)
    assert tex.shape == (w.n_pixels, 3)
    assert_allclose(tex, img[w.mask], atol=1e-9)
    assert_allclose(w.paint(tex, dtype=np.float64)[w.mask], img[w.mask])
    out, mask = w.render(tex, REF, (40, 50))
    assert np.array_equal(mask, w.mask)
    assert_allclose(out[mask], img[mask], atol=1e-3)


def test_affine_transformed_image_warps_back():
    A = np.array([[1.3, 0.25], [-0.2, 0.9]])
    t = np.array([30.0, 20.0])
    img2 = smooth_image(100, 120, affine=(A, t))
    shape2 = REF @ A.T + t
    w = PiecewiseAffineWarp(REF, frame_shape=(40, 50))
    tex = w.sample(img2, shape2, dtype=np.float64)
    xy = w.pixel_xy
    # a smooth image: bilinear interpolation error only
    assert_allclose(tex, smooth(xy[:, 0], xy[:, 1]), atol=0.6)


@settings(max_examples=25, deadline=None)
@given(
    a=st.floats(0.6, 1.6),
    b=st.floats(-0.4, 0.4),
    c=st.floats(-0.4, 0.4),
    d=st.floats(0.6, 1.6),
    rot=st.floats(-np.pi, np.pi),
    tx=st.floats(70, 90),
    ty=st.floats(70, 90),
)
def test_random_affine_maps(a, b, c, d, rot, tx, ty):
    R = np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]])
    A = R @ np.array([[a, b], [c, d]])
    if abs(np.linalg.det(A)) < 0.3:
        return
    t = np.array([tx, ty]) - (REF.mean(0) @ A.T)
    img2 = smooth_image(170, 170, affine=(A, t))
    shape2 = REF @ A.T + t
    w = PiecewiseAffineWarp(REF, frame_shape=(40, 50))
    tex = w.sample(img2, shape2, dtype=np.float64)
    xy = w.pixel_xy
    assert_allclose(tex, smooth(xy[:, 0], xy[:, 1]), atol=1.0)
    # the inverse: render the true reference texture onto the target shape
    ref_img = smooth_image(40, 50)
    out, mask = w.render(ref_img, shape2, (170, 170))
    assert mask.sum() > 0.8 * abs(np.linalg.det(A)) * w.n_pixels
    assert_allclose(out[mask], img2[mask], atol=1.5)


def test_round_trip_sample_render_recovers_interior():
    img = smooth_image(120, 140, channels=3)
    shape = np.array([[20.0, 30.0], [70.0, 15.0], [120.0, 35.0], [115.0, 100.0], [60.0, 110.0], [15.0, 95.0], [65.0, 60.0]])
    # a reference of similar size (mean-shape-like): a perturbed copy of the target
    ref = shape + np.random.default_rng(1).normal(size=shape.shape)
    w = PiecewiseAffineWarp.from_shape(ref, margin=3)
    tex = w.sample(img, shape)
    assert tex.dtype == np.float32
    out, mask = w.render(tex, shape, (120, 140))
    interior = binary_erosion(mask, iterations=2)
    assert interior.sum() > 5000
    err = np.abs(out[interior] - img[interior])
    assert err.max() < 1.5 and err.mean() < 0.3  # two bilinear resamplings of a smooth image
    # with a background the outside is kept
    bg = np.full((120, 140, 3), 7.0)
    out_bg, _ = w.render(tex, shape, (120, 140), background=bg)
    assert_allclose(out_bg[~mask], 7.0)


def test_explicit_triangles_reused():
    w1 = PiecewiseAffineWarp(REF, frame_shape=(40, 50))
    moved = REF.copy()
    moved[6] = [10.0, 20.0]  # would change Delaunay's choice
    w2 = PiecewiseAffineWarp(moved, frame_shape=(40, 50), triangles=w1.triangles)
    assert np.array_equal(w2.triangles, w1.triangles)
    # a single triangle
    w3 = PiecewiseAffineWarp(REF, frame_shape=(40, 50), triangles=[[0, 1, 6]])
    assert w3.n_pixels < w1.n_pixels / 3


def test_reference_frame():
    pts, (h, w) = reference_frame(np.array([[-10.0, 5.0], [10.0, 25.5], [0.0, 6.0]]), margin=2)
    assert_allclose(pts.min(0), [2.0, 2.0])
    assert (h, w) == (26, 25)  # y up to 22.5 -> rows 0..25; x up to 22 -> cols 0..24


def test_errors_and_serialisation():
    w = PiecewiseAffineWarp(REF, frame_shape=(40, 50))
    with pytest.raises(ValueError, match="has 6 points but this warp's reference has 7"):
        w.sample(np.zeros((40, 50)), REF[:6])
    with pytest.raises(ValueError, match="target_shape has 8 points"):
        w.render(np.zeros(w.n_pixels), np.zeros((8, 2)), (10, 10))
    with pytest.raises(ValueError, match="texture must have shape"):
        w.paint(np.zeros(w.n_pixels + 1))
    w2 = PiecewiseAffineWarp.from_arrays(w.to_arrays("m.w."), "m.w.", source="s")
    assert np.array_equal(w2.pixel_index, w.pixel_index)
    bad = dict(w.to_arrays(), triangles=np.zeros((3, 2), dtype=np.int64))
    with pytest.raises(ModelFileError, match=r"s: array 'triangles' has shape \(3, 2\), expected \(\*, 3\)"):
        PiecewiseAffineWarp.from_arrays(bad, source="s")


def test_nearest_element_is_what_an_extended_paint_shows():
    w = PiecewiseAffineWarp(REF, frame_shape=(40, 50))
    elements = np.arange(w.n_pixels, dtype=np.float64)
    np.testing.assert_array_equal(w.nearest_element, w.paint(elements, fill=None, dtype=np.float64).ravel())
    np.testing.assert_array_equal(w.nearest_element[w.pixel_index], np.arange(w.n_pixels))
    assert not w.mask.all()  # the frame has pixels outside the hull, each given an element
