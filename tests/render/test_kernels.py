"""The compiled warp and blend kernels agree with the numpy reference implementations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay

from hierface.models.colour import YIQ_TO_RGB
from hierface.models.warp import PiecewiseAffineWarp, _rasterise, bilinear_sample
from hierface.render.background import BAND_DISTANCE, blend_weights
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



# ------------------------------------------------------------------ the scan against a per-pixel reference

_EPS = 1e-9


def _reference_scan(src, dst, tris, x0, y0, covered):
    """The pixel rule applied pixel by pixel: every pixel of each triangle's bounding box is tested
    (no row spans), in triangle order, the first triangle winning; same arithmetic as the kernel."""
    bh, bw = covered.shape
    covered = covered.copy()
    free = covered == 0
    map_xy = np.full((bh, bw, 2), -7.0, np.float32)
    for i, j, k in tris:
        (ax, ay), (bx, by), (cx, cy) = dst[i], dst[j], dst[k]
        det = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        if abs(det) < 1e-12:
            continue
        inv = 1.0 / det
        xlo = max(int(np.ceil(min(ax, bx, cx) - _EPS)), x0)
        xhi = min(int(np.floor(max(ax, bx, cx) + _EPS)), x0 + bw - 1)
        ylo = max(int(np.ceil(min(ay, by, cy) - _EPS)), y0)
        yhi = min(int(np.floor(max(ay, by, cy) + _EPS)), y0 + bh - 1)
        for y in range(ylo, yhi + 1):
            for x in range(xlo, xhi + 1):
                if not free[y - y0, x - x0]:
                    continue
                dx, dy = x - ax, y - ay
                l1 = (dx * (cy - ay) - (cx - ax) * dy) * inv
                l2 = ((bx - ax) * dy - dx * (by - ay)) * inv
                l0 = 1.0 - l1 - l2
                if l0 < -_EPS or l1 < -_EPS or l2 < -_EPS:
                    continue
                l0, l1, l2 = (min(max(v, 0.0), 1.0) for v in (l0, l1, l2))
                free[y - y0, x - x0] = False
                covered[y - y0, x - x0] = 1
                map_xy[y - y0, x - x0] = (np.float32(l0 * src[i, 0] + l1 * src[j, 0] + l2 * src[k, 0]),
                                          np.float32(l0 * src[i, 1] + l1 * src[j, 1] + l2 * src[k, 1]))
    return covered, map_xy


def _hard_mesh(rng, kind):
    """Target vertices and triangles that stress the row spans: pixel centres on edges and vertices
    (integer and half-integer vertices, shared, horizontal and vertical edges), folds (overlapping
    triangles), slivers thinner than a pixel, degenerate and nearly degenerate triangles."""
    if kind in ("integer", "half"):
        grid = np.stack(np.meshgrid(np.arange(0, 45, 3), np.arange(0, 33, 3)), -1).reshape(-1, 2).astype(float)
        pts = np.unique(np.vstack([grid[rng.random(len(grid)) < 0.5], grid[[0, -1]],
                                   rng.integers(0, 45, (15, 2))]), axis=0).astype(float)
        pts = pts * (0.5 if kind == "half" else 1.0) + (7.5 if kind == "half" else 0.0)
    else:
        pts = np.vstack([[[0, 0], [44, 0], [44, 32], [0, 32]], rng.uniform(0, [44, 32], (20, 2))])
    tri = Delaunay(pts).simplices
    if kind == "folded":
        pts = pts + rng.normal(0, 4.0, pts.shape)  # overlapping triangles: first one wins
    n = len(pts)
    extra = [pts[rng.integers(0, n)] + [[0, 0], [d, 0], [2 * d, 1e-7]] for d in (5.0, 11.0)]  # collinear-ish
    a = pts[rng.integers(0, n)]
    extra += [
        np.array([a, a, a + [3, 4]]),  # repeated vertex
        np.array([a, a + [4, 2], a + [8, 4]]),  # exactly collinear
        np.array([[2, 3.0], [40, 3.4], [41, 3.0]]),  # sliver thinner than a pixel along a row
        np.array([[5.0, 1], [5.3, 30], [5.0, 31]]),  # sliver along a column
        np.array([[10.0, 10], [30, 10], [20, 10 + 1e-11]]),  # |det| just above the degenerate limit
        np.array([[3.0, -2], [30, -2], [16.5, -2 + 1e-14]]),  # just below it, on a pixel row outside the mesh
        np.array([[3.0, 3], [30, 3], [30, 3]]),  # zero area on a pixel row
    ]
    for t in extra:
        pts = np.vstack([pts, t])
        tri = np.vstack([tri, [[len(pts) - 3, len(pts) - 2, len(pts) - 1]]])
    tri = tri[rng.permutation(len(tri))]  # any order; first wins
    flip = rng.random(len(tri)) < 0.5
    tri[flip] = tri[flip][:, ::-1]  # both orientations
    return pts, np.ascontiguousarray(tri, dtype=np.intp)


@pytest.mark.parametrize("kind", ["integer", "half", "random", "folded"])
@pytest.mark.parametrize("seed", range(6))
def test_scan_equals_the_per_pixel_reference(kind, seed):
    rng = np.random.default_rng(100 + seed)
    dst, tri = _hard_mesh(rng, kind)
    src = dst @ rng.normal([[1.1, 0.1], [-0.1, 0.9]], 0.05) + rng.normal(0, 0.5, dst.shape) + [2.0, -1.0]
    # a box cutting through the mesh (triangles cross all four sides), a few pixels covered on entry
    x0, y0 = int(rng.integers(-4, 6)), int(rng.integers(-4, 6))
    bh, bw = int(rng.integers(12, 40)), int(rng.integers(10, 50))
    covered = np.where(rng.random((bh, bw)) < 0.05, rng.integers(1, 256, (bh, bw)), 0).astype(np.uint8)
    want_cov, want_map = _reference_scan(src, dst, tri, x0, y0, covered)
    map_xy = np.full((bh, bw, 2), -7.0, np.float32)
    got_cov = covered.copy()
    triangle_inverse_map(src, dst, tri, x0, y0, map_xy, got_cov)
    np.testing.assert_array_equal(got_cov, want_cov)  # same pixels; pixels covered on entry kept as they were
    np.testing.assert_array_equal(map_xy, want_map)  # same float32 positions; the rest untouched

    # the face warp scans the same pixels and samples bilinear_sample's way (reference image 29 x 38)
    ref_h, ref_w = 29, 38
    n_tex = 700
    texture = rng.uniform(-1, 1, (3, n_tex)).astype(np.float32)
    index = rng.integers(0, n_tex, ref_h * ref_w).astype(np.int32)
    m = (YIQ_TO_RGB * 255.0).astype(np.float32)
    out = np.full((bh, bw, 3), -5.0, np.float32)
    warp_cov = covered.copy()
    warp_texture_rgb(src, dst, tri, x0, y0, texture, index, ref_h, ref_w, m, out, warp_cov)
    np.testing.assert_array_equal(warp_cov, want_cov)
    new = (want_cov != covered)
    img = texture.T[index].reshape(ref_h, ref_w, 3).astype(np.float64)
    want = bilinear_sample(img, want_map[new][:, 0], want_map[new][:, 1]) @ m.astype(np.float64).T
    np.testing.assert_allclose(out[new], want, rtol=0, atol=2e-4)  # float32 rounding
    assert (out[~new] == -5.0).all()


@pytest.mark.parametrize("ref_hw", [(1, 6), (5, 1), (1, 1), (2, 2)])
def test_warp_samples_tiny_reference_images(ref_hw):
    """bilinear_sample's neighbours are clamped in a 1-pixel-wide or -high reference image."""
    rng = np.random.default_rng(7)
    ref_h, ref_w = ref_hw
    dst, tri = _mesh(rng, n=6, size=(20, 24))
    src = rng.uniform(-1.5, [ref_w + 0.5, ref_h + 0.5], dst.shape)  # inside and outside the image
    texture = rng.uniform(-1, 1, (3, ref_h * ref_w)).astype(np.float32)
    index = rng.permutation(ref_h * ref_w).astype(np.int32)
    m = (YIQ_TO_RGB * 255.0).astype(np.float32)
    want_cov, want_map = _reference_scan(src, dst, tri, 0, 0, np.zeros((20, 24), np.uint8))
    out = np.zeros((20, 24, 3), np.float32)
    cov = np.zeros((20, 24), np.uint8)
    warp_texture_rgb(src, dst, tri, 0, 0, texture, index, ref_h, ref_w, m, out, cov)
    np.testing.assert_array_equal(cov, want_cov)
    sel = cov == 1
    img = texture.T[index].reshape(ref_h, ref_w, 3).astype(np.float64)
    want = bilinear_sample(img, want_map[sel][:, 0], want_map[sel][:, 1]) @ m.astype(np.float64).T
    np.testing.assert_allclose(out[sel], want, rtol=0, atol=2e-4)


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
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, BAND_DISTANCE)  # blend_weights' distance
    blend_face(got, face, dist, mask, band)
    diff = np.abs(got.astype(int) - want.astype(int))
    assert diff.max() <= 1 and (diff > 0).mean() < 1e-3  # float64 vs float32 rounding at .5 only
    np.testing.assert_array_equal(got[~mask], region[~mask])


@pytest.mark.parametrize("band", [10.0, 3.5])
def test_blend_is_the_formula_bit_for_bit(band):
    """blend_face = rint(w face + (1 - w) region) in float64, clipped; the region kept where w = 0."""
    import cv2

    rng = np.random.default_rng(11)
    yy, xx = np.mgrid[0:50, 0:64]
    mask = ((yy - 25) ** 2 / 400 + (xx - 30) ** 2 / 600) < 1
    frame = rng.integers(0, 256, (60, 80, 3)).astype(np.uint8)
    region = frame[4:54, 9:73]  # a view, as the renderer passes it
    face = rng.uniform(-20, 280, (50, 64, 3)).astype(np.float32)
    face[5, 5] = [-0.0, 0.5, 254.5]  # (ties of rint: to even)
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, BAND_DISTANCE)
    w = np.clip((dist.astype(np.float64) - 1.0) / band, 0.0, 1.0)
    w[~mask] = 0.0
    w = w[:, :, None]
    v = np.clip(np.rint(w * face.astype(np.float64) + (1.0 - w) * region.astype(np.float64)), 0, 255)
    want = np.where(w > 0, v, region).astype(np.uint8)
    outside = frame.copy()
    blend_face(region, face, dist, mask, band)
    np.testing.assert_array_equal(region, want)
    outside[4:54, 9:73] = want
    np.testing.assert_array_equal(frame, outside)  # nothing outside the view changed


def test_point_bounds_equal_numpy_min_max():
    from hierface.render.kernels import point_bounds

    rng = np.random.default_rng(12)
    pts = rng.normal(0, 50, (40, 2))
    for start, stop in [(0, 40), (0, 1), (7, 23)]:
        want = np.concatenate([pts[start:stop].min(axis=0), pts[start:stop].max(axis=0)])[[0, 1, 2, 3]]
        np.testing.assert_array_equal(point_bounds(pts, start, stop), want)
    for bad in (np.nan, np.inf, -np.inf):
        p = pts.copy()
        p[9, 0] = bad
        got = np.array(point_bounds(p, 0, 40))
        with np.errstate(invalid="ignore"):
            want = np.concatenate([p.min(axis=0), p.max(axis=0)])
        np.testing.assert_array_equal(got, want)  # (NaN where numpy has NaN)
        assert not np.isfinite(got).all()


def test_all_rows_moved_is_the_numpy_expression():
    from hierface.render.kernels import all_rows_moved

    rng = np.random.default_rng(13)
    a = rng.normal(0, 30, (20, 2))
    cases = []
    b = a + rng.normal(0, 1, a.shape)
    cases.append(b)
    for row, delta in [(3, [0.0, 0.0]), (5, [1e-10, -1e-10]), (7, [0.0, 2e-9]), (8, [np.nan, 0.0]),
                       (9, [np.nan, 1.0]), (10, [np.nan, np.nan])]:
        c = b.copy()
        c[row] = a[row] + delta
        cases.append(c)
    for c in cases:
        assert all_rows_moved(c, a, 1e-9) == bool(np.any(np.abs(c - a) > 1e-9, axis=1).all())


@pytest.mark.parametrize("step", [1, 2, 3])
def test_grid_points_and_identity_grid_equal_numpy(step):
    from hierface.render.kernels import grid_points, identity_grid

    rng = np.random.default_rng(14 + step)
    moving, fixed = rng.uniform(-5, 300, (30, 2)), rng.uniform(0, 280, (9, 2))
    x0, y0 = 17, 41
    want = (np.vstack([moving, fixed]) - [x0 - 0.5, y0 - 0.5]) / step + 0.5
    got = np.empty_like(want)
    grid_points(moving, fixed, x0 - 0.5, y0 - 0.5, float(step), got)
    np.testing.assert_array_equal(got, want)
    ch, cw = 23, 31
    want = np.empty((ch, cw, 2), dtype=np.float32)
    want[:, :, 0] = (x0 + (np.arange(cw) - 0.5) * step - 0.5)[None, :]
    want[:, :, 1] = (y0 + (np.arange(ch) - 0.5) * step - 0.5)[:, None]
    got = np.full((ch, cw, 2), np.nan, dtype=np.float32)
    identity_grid(x0, y0, step, got)
    np.testing.assert_array_equal(got, want)
