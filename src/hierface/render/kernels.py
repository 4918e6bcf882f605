"""Compiled (numba) kernels for the per-frame warps of the renderer.

The renderer warps two images every frame onto a shape that changes every
frame: the background footage (Sec. 9.4) and the reconstructed face (9.2 end).
Both are piecewise-affine warps. Done with numpy and OpenCV they cost a Python
call per triangle plus several full-size temporary arrays; here each is a scan
over the target pixels of each triangle.

The pixel rule is :func:`hierface.models.warp._rasterise`'s, so the result
equals :meth:`PiecewiseAffineWarp.render` up to float32 rounding: pixel
centres at integer coordinates, a pixel belongs to a triangle when all three
barycentric coordinates are >= -1e-9, the first triangle (in the given order)
wins a pixel on a shared edge, degenerate triangles (|det| < 1e-12) cover
nothing, and the barycentric coordinates are clipped to [0, 1]. Sampling is
:func:`hierface.models.warp.bilinear_sample`'s (coordinates clamped to the
image, border replicated).

The scan (:func:`_scan_triangles`, shared by the two warps) is written for
LLVM's loop vectoriser: a triangle's row spans come from one branch-free loop
over its rows (:func:`_row_spans`), and each row is one loop over whole
vectors of pixels whose per-pixel work is straight-line code with masked
stores (lanes past the span or failing the test store nothing). It tests every
pixel of a row's span with the rule above, so the covered pixels do not depend
on the vectorisation. It records each pixel it fills in per-pixel scratch
arrays; a second pass writes the caller's arrays (the map, or the texture
sample, whose gathers stay scalar). The face warp converts the texture
elements to RGB before the interpolation rather than after (the conversion is
linear: the result differs by float rounding only, at most one float32 ulp).

A few small kernels (:func:`point_bounds`, :func:`all_rows_moved`,
:func:`grid_points`, :func:`identity_grid`) replace chains of numpy calls on the 70-odd points of a
shape: each numpy call costs a microsecond or two of overhead, a compiled call
a few tenths. They do the same IEEE operations as the numpy expressions they
stand for (documented with each), so the results are the same bit for bit.

Every kernel releases the GIL (``nogil``), so the renderer's threads overlap,
and is cached on disk after its first compilation (``cache=True``). The two
warps share one compiled function; the kernels read their arrays without
bounds checks, so callers pass the shapes (and C-contiguous arrays) documented.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["triangle_inverse_map", "warp_texture_rgb", "blend_face", "point_bounds", "all_rows_moved", "grid_points",
           "identity_grid"]

_EPS = 1e-9
# error_model="numpy": the branch-free span loop divides by zero on purpose (the result is discarded)
_OPT = dict(cache=True, nogil=True, boundscheck=False, error_model="numpy")
_VEC = 8  # a row's pixel loop runs over whole multiples of _VEC pixels (no scalar remainder)
# per-pixel scan state: >= 0 filled by this call (a reference pixel index, or 0 for a map)
_FREE = -1  # still to fill
_HELD = -2  # covered on entry (kept), or the slack past the end
# placeholders for the arguments a warp does not use (passed in: numba needs typed, writable arrays)
_NO_MAP = np.zeros((1, 1, 2), dtype=np.float32)
_NO_TEXTURE = np.zeros((3, 1), dtype=np.float32)
_NO_INDEX = np.zeros(1, dtype=np.int32)
_NO_MATRIX = np.zeros((3, 3), dtype=np.float32)
_NO_OUT = np.zeros((1, 1, 3), dtype=np.float32)


@njit(inline="always", **_OPT)
def _row_spans(ylo, nrows, ax, ay, bx, by, cx, cy, inv, xlo, xhi, span_lo, span_hi):
    """Pixels ``x`` of rows ``ylo + r`` (r < nrows) that can lie in the triangle: [span_lo[r], span_hi[r]].

    The barycentric coordinates are affine in x along a row (``l = A x + B``); each
    ``l >= -eps`` bounds x on one side. The span is widened by one pixel each side (so
    floating-point rounding cannot drop an edge pixel; the caller tests every pixel of it),
    and is empty (1, 0) when the row misses the triangle. Branch-free so that the loop over
    the rows vectorises: every bound is computed and the ones that do not apply are
    discarded (a division by a zero ``A`` included: the caller must be compiled with
    ``error_model="numpy"``). ``nrows`` may exceed the triangle's rows (whole vectors).
    """
    a1 = (cy - ay) * inv
    a2 = -(by - ay) * inv
    a0 = -a1 - a2
    flo = float(xlo)
    fhi = float(xhi)
    for r in range(nrows):
        dy = (ylo + r) - ay
        b1 = (-ax * (cy - ay) - (cx - ax) * dy) * inv
        b2 = ((bx - ax) * dy + ax * (by - ay)) * inv
        b0 = 1.0 - b1 - b2
        q0 = (-_EPS - b0) / a0
        q1 = (-_EPS - b1) / a1
        q2 = (-_EPS - b2) / a2
        lo = max(flo, q0) if a0 > 0.0 else flo
        hi = min(fhi, q0) if a0 < 0.0 else fhi
        lo = max(lo, q1) if a1 > 0.0 else lo
        hi = min(hi, q1) if a1 < 0.0 else hi
        lo = max(lo, q2) if a2 > 0.0 else lo
        hi = min(hi, q2) if a2 < 0.0 else hi
        # a row parallel to an edge, on its outer side, or an empty interval
        empty = (((a0 == 0.0) & (b0 < -_EPS)) | ((a1 == 0.0) & (b1 < -_EPS)) | ((a2 == 0.0) & (b2 < -_EPS))
                 | (lo > hi + 2.0))
        # bounded before the integer conversion (a no-op unless the row is empty)
        lo = min(lo, fhi + 3.0)
        hi = max(hi, flo - 3.0)
        span_lo[r] = 1 if empty else max(int(np.floor(lo)) - 1, xlo)
        span_hi[r] = 0 if empty else min(int(np.ceil(hi)) + 1, xhi)


@njit(inline="always", **_OPT)
def _scan_triangles(src_pts, dst_pts, tris, x0, y0, bh, bw, state, s0, s1, ref_h, ref_w, sample):
    """The pixel scan shared by the warps.

    ``state`` (bh * bw + _VEC,) is _FREE at the pixels to fill. A pixel the scan fills gets,
    without ``sample``, its source position (``s0``, ``s1``, float32) and state 0; with
    ``sample``, its bilinear-sampling cell in the (ref_h, ref_w) reference image: the
    reference pixel index ``yi * ref_w + xi`` as its state and the fractions (``s0``, ``s1``;
    exact in float32, as fractional parts of float32 values).
    """
    xmax = ref_w - 1.0
    ymax = ref_h - 1.0
    xim = max(ref_w - 2, 0)
    yim = max(ref_h - 2, 0)
    span_lo = np.empty(bh + _VEC, np.intp)
    span_hi = np.empty(bh + _VEC, np.intp)
    for t in range(tris.shape[0]):
        i, j, k = tris[t, 0], tris[t, 1], tris[t, 2]
        ax, ay = dst_pts[i, 0], dst_pts[i, 1]
        bx, by = dst_pts[j, 0], dst_pts[j, 1]
        cx, cy = dst_pts[k, 0], dst_pts[k, 1]
        det = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        if abs(det) < 1e-12:
            continue
        xlo = max(int(np.ceil(min(ax, bx, cx) - _EPS)), x0)
        xhi = min(int(np.floor(max(ax, bx, cx) + _EPS)), x0 + bw - 1)
        ylo = max(int(np.ceil(min(ay, by, cy) - _EPS)), y0)
        yhi = min(int(np.floor(max(ay, by, cy) + _EPS)), y0 + bh - 1)
        if xlo > xhi or ylo > yhi:
            continue
        sax, say = src_pts[i, 0], src_pts[i, 1]
        sbx, sby = src_pts[j, 0], src_pts[j, 1]
        scx, scy = src_pts[k, 0], src_pts[k, 1]
        inv = 1.0 / det
        e1x, e1y = cx - ax, cy - ay
        e2x, e2y = bx - ax, by - ay
        nrows = yhi - ylo + 1
        _row_spans(ylo, (nrows + _VEC - 1) // _VEC * _VEC, ax, ay, bx, by, cx, cy, inv, xlo, xhi, span_lo, span_hi)
        for r in range(nrows):
            xs, xe = span_lo[r], span_hi[r]
            if xs > xe:
                continue
            dy = (ylo + r) - ay
            k1 = e1x * dy
            k2 = e2x * dy
            base = (ylo + r - y0) * bw - x0
            # whole vectors: the lanes past xe (at most _VEC - 1, inside state's slack) store nothing
            for x in range(xs, xs + (xe - xs + _VEC) // _VEC * _VEC):
                p = np.uintp(base + x)
                dx = x - ax
                l1 = (dx * e1y - k1) * inv
                l2 = (k2 - dx * e2y) * inv
                l0 = 1.0 - l1 - l2
                if (x <= xe) & (state[p] == _FREE) & (l0 >= -_EPS) & (l1 >= -_EPS) & (l2 >= -_EPS):
                    l0 = min(max(l0, 0.0), 1.0)
                    l1 = min(max(l1, 0.0), 1.0)
                    l2 = min(max(l2, 0.0), 1.0)
                    # the source position, rounded to float32 as a map holds it
                    sx = np.float32(l0 * sax + l1 * sbx + l2 * scx)
                    sy = np.float32(l0 * say + l1 * sby + l2 * scy)
                    if sample:
                        # bilinear_sample's cell and fractions (coordinates clamped to the image)
                        xx = min(max(np.float64(sx), 0.0), xmax)
                        yy = min(max(np.float64(sy), 0.0), ymax)
                        xi = min(int(xx), xim)  # xx >= 0: int() is floor()
                        yi = min(int(yy), yim)
                        s0[p] = np.float32(xx - xi)
                        s1[p] = np.float32(yy - yi)
                        state[p] = np.int32(yi * ref_w + xi)
                    else:
                        s0[p] = sx
                        s1[p] = sy
                        state[p] = 0


@njit(inline="always", **_OPT)
def _scan_state(covered):
    """The scan's state array for ``covered``: _FREE where it is zero, _HELD elsewhere and in the slack."""
    n = covered.size
    flat = covered.reshape(n)
    state = np.empty(n + _VEC, np.int32)
    for p in range(n):
        state[p] = _FREE if flat[p] == 0 else _HELD
    for p in range(n, n + _VEC):
        state[p] = _HELD
    return state


@njit(inline="always", **_OPT)
def _inverse_map(src_pts, dst_pts, tris, x0, y0, covered, map_xy):
    """:func:`triangle_inverse_map`: the scan, then the filled pixels copied into ``map_xy``."""
    bh, bw = covered.shape
    n = bh * bw
    state = _scan_state(covered)
    sx = np.empty(n + _VEC, np.float32)
    sy = np.empty(n + _VEC, np.float32)
    _scan_triangles(src_pts, dst_pts, tris, x0, y0, bh, bw, state, sx, sy, 1, 1, False)
    flat = covered.reshape(n)
    mp = map_xy.reshape(2 * n)
    for p in range(n):
        if state[p] >= 0:
            flat[p] = 1
            mp[2 * p] = sx[p]
            mp[2 * p + 1] = sy[p]


@njit(inline="always", **_OPT)
def _warp_rgb(src_pts, dst_pts, tris, x0, y0, covered, texture, index, ref_h, ref_w, yiq_to_rgb, out):
    """:func:`warp_texture_rgb`: the texture converted to RGB, the scan, then the samples."""
    # the texture in RGB (float64): the conversion is linear, so it commutes with the interpolation
    n_tex = texture.shape[1]
    rgb = np.empty((3, n_tex), np.float64)
    m00, m01, m02 = np.float64(yiq_to_rgb[0, 0]), np.float64(yiq_to_rgb[0, 1]), np.float64(yiq_to_rgb[0, 2])
    m10, m11, m12 = np.float64(yiq_to_rgb[1, 0]), np.float64(yiq_to_rgb[1, 1]), np.float64(yiq_to_rgb[1, 2])
    m20, m21, m22 = np.float64(yiq_to_rgb[2, 0]), np.float64(yiq_to_rgb[2, 1]), np.float64(yiq_to_rgb[2, 2])
    t0, t1, t2 = texture[0], texture[1], texture[2]
    r0, r1, r2 = rgb[0], rgb[1], rgb[2]
    for e in range(n_tex):
        v0, v1, v2 = np.float64(t0[e]), np.float64(t1[e]), np.float64(t2[e])
        r0[e] = m00 * v0 + m01 * v1 + m02 * v2
        r1[e] = m10 * v0 + m11 * v1 + m12 * v2
        r2[e] = m20 * v0 + m21 * v1 + m22 * v2
    bh, bw = covered.shape
    n = bh * bw
    state = _scan_state(covered)
    fx = np.empty(n + _VEC, np.float32)
    fy = np.empty(n + _VEC, np.float32)
    _scan_triangles(src_pts, dst_pts, tris, x0, y0, bh, bw, state, fx, fy, ref_h, ref_w, True)
    # the samples (scalar: four gathers through the paint index, then twelve from the texture)
    ox = 1 if ref_w >= 2 else 0  # bilinear_sample's right and lower neighbours (none in a 1-pixel image)
    oy = ref_w if ref_h >= 2 else 0
    flat = covered.reshape(n)
    of = out.reshape(3 * n)
    for p in range(n):
        b = state[p]
        if b < 0:
            continue
        flat[p] = 1
        u = np.float64(fx[p])
        v = np.float64(fy[p])
        w00 = (1.0 - u) * (1.0 - v)
        w01 = u * (1.0 - v)
        w10 = (1.0 - u) * v
        w11 = u * v
        e00 = np.uintp(index[np.uintp(b)])
        e01 = np.uintp(index[np.uintp(b + ox)])
        e10 = np.uintp(index[np.uintp(b + oy)])
        e11 = np.uintp(index[np.uintp(b + oy + ox)])
        q = np.uintp(3 * p)
        of[q] = w00 * r0[e00] + w01 * r0[e01] + w10 * r0[e10] + w11 * r0[e11]
        of[q + 1] = w00 * r1[e00] + w01 * r1[e01] + w10 * r1[e10] + w11 * r1[e11]
        of[q + 2] = w00 * r2[e00] + w01 * r2[e01] + w10 * r2[e10] + w11 * r2[e11]


@njit(**_OPT)
def _warp(src_pts, dst_pts, tris, x0, y0, covered, map_xy, texture, index, ref_h, ref_w, yiq_to_rgb, out, sample):
    """Both warps in one compiled (and cached) function: one cache entry to load, not two."""
    if sample:
        _warp_rgb(src_pts, dst_pts, tris, x0, y0, covered, texture, index, ref_h, ref_w, yiq_to_rgb, out)
    else:
        _inverse_map(src_pts, dst_pts, tris, x0, y0, covered, map_xy)


def triangle_inverse_map(src_pts, dst_pts, tris, x0, y0, map_xy, covered):
    """Source position of every target pixel inside a triangle of ``dst_pts``.

    Parameters
    ----------
    src_pts, dst_pts : (P, 2) float64 vertex positions (x, y) in the source and target images.
    tris : (M, 3) integer triangles (indices into the points).
    x0, y0 : target coordinates of ``map_xy[0, 0]``.
    map_xy : (bh, bw, 2) float32, C-contiguous, written for the covered pixels only (the caller
        initialises the rest).
    covered : (bh, bw) uint8, C-contiguous, zero on entry for the pixels to fill; set to 1 where a
        triangle covers the pixel. A pixel already non-zero is left alone (so the first triangle wins).
    """
    _warp(src_pts, dst_pts, tris, x0, y0, covered, map_xy, _NO_TEXTURE, _NO_INDEX, 1, 1, _NO_MATRIX, _NO_OUT, False)


def warp_texture_rgb(src_pts, dst_pts, tris, x0, y0, texture, index, ref_h, ref_w, yiq_to_rgb, out, covered):
    """A shape-free YIQ texture warped onto ``dst_pts`` and converted to RGB.

    The texture is read as the reference-frame image ``PiecewiseAffineWarp.paint(texture,
    fill=None)`` (each pixel outside the mask takes its nearest texture element), without
    building that image: ``index`` (ref_h * ref_w,) gives the texture element of every
    reference pixel. The YIQ -> RGB conversion (``rgb = yiq_to_rgb @ yiq``, already scaled to
    0..255) is applied to the texture elements, in float64, before the interpolation (it is
    linear, so the order changes the result by float rounding only: at most one float32 ulp).

    Parameters
    ----------
    src_pts, dst_pts, tris, x0, y0, covered : as :func:`triangle_inverse_map`.
    texture : (3, n) float32 YIQ, channel-major (``texture_n3.T``).
    index : (ref_h * ref_w,) int32.
    yiq_to_rgb : (3, 3) float32.
    out : (bh, bw, 3) float32, C-contiguous, written at the covered pixels.
    """
    _warp(src_pts, dst_pts, tris, x0, y0, covered, _NO_MAP, texture, index, ref_h, ref_w, yiq_to_rgb, out, True)


@njit(cache=True, nogil=True)
def blend_face(region, face, distance, mask, band):
    """Paste ``face`` over ``region`` (in place) with the Sec. 9.4 border blend.

    The weight of a mask pixel at Euclidean ``distance`` d from the nearest non-mask pixel (1 at
    the outermost mask pixels) is ``clip((d - 1) / band, 0, 1)``, outside the mask 0 (as
    :func:`hierface.render.background.blend_weights`); the result is
    ``rint(w face + (1 - w) region)`` clipped to 0..255.

    Parameters
    ----------
    region : (h, w, C) uint8, modified in place.
    face : (h, w, C) float32 on the 0..255 scale.
    distance : (h, w) float32 (``cv2.distanceTransform`` of the mask).
    mask : (h, w) bool or uint8.
    band : blend width in pixels (> 0).
    """
    h, w, nc = region.shape
    wts = np.empty(w, np.float64)
    for r in range(h):
        # a row's weights first (a loop without branches), then its pixels
        dr, mr = distance[r], mask[r]
        for q in range(w):
            wt = min(max((dr[q] - 1.0) / band, 0.0), 1.0)
            wts[q] = wt if mr[q] else 0.0
        fr, rr = face[r], region[r]
        for q in range(w):
            wt = wts[q]
            if wt == 0.0:
                continue
            if wt == 1.0:  # (1 f + 0 region is f: the face's pixels 10 px in, half of them)
                for c in range(nc):
                    rr[q, c] = min(max(np.rint(np.float64(fr[q, c])), 0.0), 255.0)
                continue
            for c in range(nc):
                v = np.rint(wt * fr[q, c] + (1.0 - wt) * rr[q, c])
                rr[q, c] = min(max(v, 0.0), 255.0)


# ----------------------------------------------------------------------------- small helpers on point sets


@njit(**_OPT)
def point_bounds(points, start, stop):
    """``(xmin, ymin, xmax, ymax)`` of ``points[start:stop]`` ((P, 2) float64, ``start < stop``).

    As ``points[start:stop].min(axis=0)`` and ``.max(axis=0)``: a NaN coordinate makes that
    column's bounds NaN, an infinite one an infinite bound, so the four are finite exactly when
    the points are.
    """
    xmin = ymin = np.inf
    xmax = ymax = -np.inf
    for i in range(start, stop):
        x = points[i, 0]
        y = points[i, 1]
        # (once a bound is NaN it stays NaN: nothing compares below or above it)
        if x < xmin or x != x:
            xmin = x
        if x > xmax or x != x:
            xmax = x
        if y < ymin or y != y:
            ymin = y
        if y > ymax or y != y:
            ymax = y
    return xmin, ymin, xmax, ymax


@njit(**_OPT)
def all_rows_moved(a, b, tol):
    """``np.any(np.abs(a - b) > tol, axis=1).all()`` for (P, 2) float64 ``a`` and ``b``."""
    for i in range(a.shape[0]):
        if not (abs(a[i, 0] - b[i, 0]) > tol or abs(a[i, 1] - b[i, 1]) > tol):
            return False
    return True


@njit(**_OPT)
def grid_points(moving, fixed, ox, oy, step, out):
    """``(np.vstack([moving, fixed]) - [ox, oy]) / step + 0.5`` into ``out`` ((len(moving) + len(fixed), 2) float64).

    ``step`` is a float (the numpy expression divides by the integer step converted to float64).
    """
    n = moving.shape[0]
    for i in range(n):
        out[i, 0] = (moving[i, 0] - ox) / step + 0.5
        out[i, 1] = (moving[i, 1] - oy) / step + 0.5
    for i in range(fixed.shape[0]):
        out[n + i, 0] = (fixed[i, 0] - ox) / step + 0.5
        out[n + i, 1] = (fixed[i, 1] - oy) / step + 0.5


@njit(**_OPT)
def identity_grid(x0, y0, step, out):
    """``out[j, i] = (x0 + (i - 0.5) * step - 0.5, y0 + (j - 0.5) * step - 0.5)`` ((ch, cw, 2) float32).

    Computed in float64 and rounded to float32, as numpy's broadcast of the same expression
    assigned into the array.
    """
    ch, cw = out.shape[0], out.shape[1]
    for j in range(ch):
        y = np.float32(y0 + (j - 0.5) * step - 0.5)
        for i in range(cw):
            out[j, i, 0] = np.float32(x0 + (i - 0.5) * step - 0.5)
            out[j, i, 1] = y
