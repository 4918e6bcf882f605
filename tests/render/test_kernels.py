"""The compiled warp and blend kernels agree with the numpy reference implementations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay

from hierface.models.colour import YIQ_TO_RGB
from hierface.models.warp import PiecewiseAffineWarp, _rasterise
from hierface.render.background import blend_weights
from hierface.render.kernels import blend_face, triangle_inverse_map, warp_texture_rgb


def _mesh(rng, n=12, size=(40, 50)):
    h, w = size
    pts = np.vstack([[[2, 2], [w - 3, 2], [w - 3, h - 3], [2, h - 3]], rng.uniform([5, 5], [w - 6, h - 6], (n, 2))])
    return pts, Delaunay(pts).simplices


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_inverse_map_has_the_reference_pixels_and_positions(seed):
    rng = np.random.default_rng(seed)
    src, tri = _mesh(rng)
    tgt = src * 1.3 + [4.0, -2.0] + rng.normal(0, 1.5, src.shape)  # includes folded triangles now and then
    hw = (70, 80)
    pix, owner, bary = _rasterise(tgt, tri, hw)
    want = np.einsum("nk,nkd->nd", bary, src[tri[owner]])
    map_xy = np.full(hw + (2,), -1.0, np.float32)
    covered = np.zeros(hw, np.uint8)
    triangle_inverse_map(src, tgt, tri, 0, 0, map_xy, covered)
    np.testing.assert_array_equal(np.flatnonzero(covered.ravel()), pix)  # same pixels, first triangle wins
    np.testing.assert_allclose(map_xy.reshape(-1, 2)[pix], want, atol=1e-4)
    assert (map_xy.reshape(-1, 2)[covered.ravel() == 0] == -1).all()  # the rest untouched


def test_inverse_map_in_a_box_equals_the_full_frame():
    rng = np.random.default_rng(4)
    src, tri = _mesh(rng)
    tgt = src + rng.normal(0, 1.0, src.shape)
    full = np.zeros((60, 70, 2), np.float32)
    fc = np.zeros((60, 70), np.uint8)
    triangle_inverse_map(src, tgt, tri, 0, 0, full, fc)
    x0, y0 = 7, 9
    box = np.zeros((30, 25, 2), np.float32)
    bc = np.zeros((30, 25), np.uint8)
    triangle_inverse_map(src, tgt, tri, x0, y0, box, bc)
    np.testing.assert_array_equal(bc, fc[y0:y0 + 30, x0:x0 + 25])
    np.testing.assert_array_equal(box[bc == 1], full[y0:y0 + 30, x0:x0 + 25][bc == 1])


def test_texture_sampling_equals_paint_render_and_rgb():
    rng = np.random.default_rng(5)
    ref, tri = _mesh(rng, size=(30, 34))
    warp = PiecewiseAffineWarp(ref, frame_shape=(30, 34), triangles=tri)
    texture = np.column_stack([rng.uniform(0.2, 0.8, warp.n_pixels), rng.normal(0, 0.05, (warp.n_pixels, 2))])
    target = ref * 1.5 + [3, 5] + rng.normal(0, 0.8, ref.shape)
    hw = (55, 65)
    img, mask = warp.render(texture, target, hw, dtype=np.float64)
    want = img @ (YIQ_TO_RGB.T * 255.0)
    index = warp.paint(np.arange(warp.n_pixels, dtype=np.float64), fill=None, dtype=np.float64).ravel().astype(np.int32)
    covered = np.zeros(hw, np.uint8)
    out = np.zeros(hw + (3,), np.float32)
    warp_texture_rgb(warp.reference, target, warp.triangles, 0, 0, np.ascontiguousarray(texture.T, dtype=np.float32),
                     index, 30, 34, (YIQ_TO_RGB * 255.0).astype(np.float32), out, covered)
    np.testing.assert_array_equal(covered.astype(bool), mask)
    np.testing.assert_allclose(out[mask], want[mask], atol=2e-3)
    assert (out[~mask] == 0).all()


@pytest.mark.parametrize("band", [10.0, 3.5])
def test_blend_equals_blend_weights(band):
    import cv2

    rng = np.random.default_rng(6)
    yy, xx = np.mgrid[0:60, 0:70]
    mask = ((yy - 30) ** 2 / 500 + (xx - 33) ** 2 / 700) < 1
    region = rng.integers(0, 256, (60, 70, 3)).astype(np.uint8)
    face = rng.uniform(-20, 280, (60, 70, 3)).astype(np.float32)  # out-of-range values are clipped
    w = blend_weights(mask, band=band)[:, :, None]
    want = np.clip(np.rint(w * face + (1.0 - w) * region.astype(np.float32)), 0, 255).astype(np.uint8)
    got = region.copy()
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    blend_face(got, face, dist, mask, band)
    diff = np.abs(got.astype(int) - want.astype(int))
    assert diff.max() <= 1 and (diff > 0).mean() < 1e-3  # float64 vs float32 rounding at .5 only
    np.testing.assert_array_equal(got[~mask], region[~mask])

