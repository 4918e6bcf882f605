"""Compiled (numba) kernels for the per-frame warps of the renderer.

The renderer warps two images every frame onto a shape that changes every
frame: the background footage (Sec. 9.4) and the reconstructed face (9.2 end).
Both are piecewise-affine warps. Done with numpy and OpenCV they cost a Python
call per triangle plus several full-size temporary arrays; here each is one
pass over the target pixels of each triangle.

The pixel rule is :func:`hierface.models.warp._rasterise`'s, so the result
equals :meth:`PiecewiseAffineWarp.render` up to float32 rounding: pixel
centres at integer coordinates, a pixel belongs to a triangle when all three
barycentric coordinates are >= -1e-9, the first triangle (in the given order)
wins a pixel on a shared edge, degenerate triangles (|det| < 1e-12) cover
nothing, and the barycentric coordinates are clipped to [0, 1]. Sampling is
:func:`hierface.models.warp.bilinear_sample`'s (coordinates clamped to the
image, border replicated).

Every kernel releases the GIL (``nogil``), so the renderer's threads overlap,
and is cached on disk after its first compilation (``cache=True``). The two
warps share one compiled scan (:func:`_scan_triangles`); the kernels read
their arrays without bounds checks, so callers pass the shapes documented.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["triangle_inverse_map", "warp_texture_rgb", "blend_face"]

_EPS = 1e-9
# placeholders for the arguments a scan does not use (passed in: numba needs typed, writable arrays)
_NO_MAP = np.zeros((1, 1, 2), dtype=np.float32)
_NO_TEXTURE = np.zeros((3, 1), dtype=np.float32)
_NO_INDEX = np.zeros(1, dtype=np.int32)
_NO_MATRIX = np.zeros((3, 3), dtype=np.float32)
_NO_OUT = np.zeros((1, 1, 3), dtype=np.float32)


@njit(cache=True, nogil=True, inline="always")
def _row_span(y, ax, ay, bx, by, cx, cy, inv, xlo, xhi):
    """Pixels ``x`` of row ``y`` that can lie in the triangle: [xs, xe], widened by one pixel each side.

    The barycentric coordinates are affine in x along a row (``l = A x + B``); each
    ``l >= -eps`` bounds x on one side. The caller still tests every pixel of the span (the
    widening keeps floating-point rounding from dropping an edge pixel).
    """
    dy = y - ay
    a1 = (cy - ay) * inv
    b1 = (-ax * (cy - ay) - (cx - ax) * dy) * inv
    a2 = -(by - ay) * inv
    b2 = ((bx - ax) * dy + ax * (by - ay)) * inv
    a0 = -a1 - a2
    b0 = 1.0 - b1 - b2
    lo = float(xlo)
    hi = float(xhi)
    for a, b in ((a0, b0), (a1, b1), (a2, b2)):
        if a > 0.0:
            lo = max(lo, (-_EPS - b) / a)
        elif a < 0.0:
            hi = min(hi, (-_EPS - b) / a)
        elif b < -_EPS:
            return 1, 0
    if lo > hi + 2.0:
        return 1, 0
    return max(int(np.floor(lo)) - 1, xlo), min(int(np.ceil(hi)) + 1, xhi)


@njit(cache=True, nogil=True, inline="always")
def _sample_rgb(texture, index, ref_h, ref_w, yiq_to_rgb, sx, sy, out, r, q):
    x = min(max(sx, 0.0), ref_w - 1.0)
    y = min(max(sy, 0.0), ref_h - 1.0)
    xi = min(int(np.floor(x)), max(ref_w - 2, 0))
    yi = min(int(np.floor(y)), max(ref_h - 2, 0))
    xj = min(xi + 1, ref_w - 1)
    yj = min(yi + 1, ref_h - 1)
    fx = x - xi
    fy = y - yi
    w00 = (1.0 - fx) * (1.0 - fy)
    w01 = fx * (1.0 - fy)
    w10 = (1.0 - fx) * fy
    w11 = fx * fy
    e00 = index[yi * ref_w + xi]
    e01 = index[yi * ref_w + xj]
    e10 = index[yj * ref_w + xi]
    e11 = index[yj * ref_w + xj]
    v0 = w00 * texture[0, e00] + w01 * texture[0, e01] + w10 * texture[0, e10] + w11 * texture[0, e11]
    v1 = w00 * texture[1, e00] + w01 * texture[1, e01] + w10 * texture[1, e10] + w11 * texture[1, e11]
    v2 = w00 * texture[2, e00] + w01 * texture[2, e01] + w10 * texture[2, e10] + w11 * texture[2, e11]
    for c in range(3):
        out[r, q, c] = yiq_to_rgb[c, 0] * v0 + yiq_to_rgb[c, 1] * v1 + yiq_to_rgb[c, 2] * v2


@njit(cache=True, nogil=True)
def _scan_triangles(src_pts, dst_pts, tris, x0, y0, covered, map_xy, texture, index, ref_h, ref_w, yiq_to_rgb,
                    out, sample):
    """The pixel scan shared by the warps: each target pixel's source position goes into ``map_xy``
    or, with ``sample``, straight into a texture sample written to ``out`` (then ``map_xy`` is unused)."""
    bh, bw = covered.shape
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
        for y in range(ylo, yhi + 1):
            dy = y - ay
            xs, xe = _row_span(y, ax, ay, bx, by, cx, cy, inv, xlo, xhi)
            for x in range(xs, xe + 1):
                if covered[y - y0, x - x0]:
                    continue
                dx = x - ax
                l1 = (dx * (cy - ay) - (cx - ax) * dy) * inv
                l2 = ((bx - ax) * dy - dx * (by - ay)) * inv
                l0 = 1.0 - l1 - l2
                if l0 < -_EPS or l1 < -_EPS or l2 < -_EPS:
                    continue
                l0 = min(max(l0, 0.0), 1.0)
                l1 = min(max(l1, 0.0), 1.0)
                l2 = min(max(l2, 0.0), 1.0)
                covered[y - y0, x - x0] = 1
                # the source position, rounded to float32 as a map holds it
                sx = np.float32(l0 * sax + l1 * sbx + l2 * scx)
                sy = np.float32(l0 * say + l1 * sby + l2 * scy)
                if sample:
                    _sample_rgb(texture, index, ref_h, ref_w, yiq_to_rgb, np.float64(sx), np.float64(sy), out,
                                y - y0, x - x0)
                else:
                    map_xy[y - y0, x - x0, 0] = sx
                    map_xy[y - y0, x - x0, 1] = sy


def triangle_inverse_map(src_pts, dst_pts, tris, x0, y0, map_xy, covered):
    """Source position of every target pixel inside a triangle of ``dst_pts``.

    Parameters
    ----------
    src_pts, dst_pts : (P, 2) float64 vertex positions (x, y) in the source and target images.
    tris : (M, 3) integer triangles (indices into the points).
    x0, y0 : target coordinates of ``map_xy[0, 0]``.
    map_xy : (bh, bw, 2) float32, written for the covered pixels only (the caller initialises the rest).
    covered : (bh, bw) uint8, zero on entry for the pixels to fill; set to 1 where a triangle covers
        the pixel. A pixel already non-zero is left alone (so the first triangle wins).
    """
    _scan_triangles(src_pts, dst_pts, tris, x0, y0, covered, map_xy, _NO_TEXTURE, _NO_INDEX, 1, 1, _NO_MATRIX,
                    _NO_OUT, False)


def warp_texture_rgb(src_pts, dst_pts, tris, x0, y0, texture, index, ref_h, ref_w, yiq_to_rgb, out, covered):
    """A shape-free YIQ texture warped onto ``dst_pts`` and converted to RGB, in one pass.

    The texture is read as the reference-frame image ``PiecewiseAffineWarp.paint(texture,
    fill=None)`` (each pixel outside the mask takes its nearest texture element), without
    building that image: ``index`` (ref_h * ref_w,) gives the texture element of every
    reference pixel. The YIQ -> RGB conversion (``rgb = yiq_to_rgb @ yiq``, already scaled to
    0..255) is applied after the interpolation (it is linear, so the order does not matter).

    Parameters
    ----------
    src_pts, dst_pts, tris, x0, y0, covered : as :func:`triangle_inverse_map`.
    texture : (3, n) float32 YIQ, channel-major (``texture_n3.T``).
    index : (ref_h * ref_w,) int32.
    yiq_to_rgb : (3, 3) float32.
    out : (bh, bw, 3) float32, written at the covered pixels.
    """
    _scan_triangles(src_pts, dst_pts, tris, x0, y0, covered, _NO_MAP, texture, index, ref_h, ref_w, yiq_to_rgb,
                    out, True)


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
    for r in range(h):
        for q in range(w):
            if not mask[r, q]:
                continue
            wt = min(max((distance[r, q] - 1.0) / band, 0.0), 1.0)
            if wt == 0.0:
                continue
            for c in range(nc):
                v = np.rint(wt * face[r, q, c] + (1.0 - wt) * region[r, q, c])
                region[r, q, c] = min(max(v, 0.0), 255.0)
