"""Piecewise-affine image warping between landmark shapes (thesis Sec. 4.1.2, Fig. 4.5).

A :class:`PiecewiseAffineWarp` is built once on a *reference* shape placed in
a pixel frame (typically a node's mean shape translated so that it fits
inside an ``(H, W)`` frame with a margin). The reference is triangulated
(Delaunay, or triangles given by the caller) and, for every pixel of the
frame inside the triangulation (the *mask*), the containing triangle and its
barycentric coordinates are precomputed. Then

* :meth:`~PiecewiseAffineWarp.sample` - image under landmarks ``shape`` ->
  shape-free texture vector: the barycentric coordinates map each reference
  pixel into the image's triangle, where the image is bilinearly sampled.
  One vectorised gather per image.
* :meth:`~PiecewiseAffineWarp.paint` - texture vector -> reference-frame image.
* :meth:`~PiecewiseAffineWarp.render` - the inverse direction: a
  reference-frame texture drawn onto an arbitrary target shape in an output
  image. The target changes every call, so its pixel -> triangle table is
  computed per call, vectorised per triangle over the triangle's bounding box.

Coordinates are pixel (x, y) = (column, row); pixel ``(r, c)`` has its centre
at ``x = c, y = r``. Samples outside the image are clamped to its border.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial import Delaunay

from hierface.errors import ModelFileError
from hierface.models.pca import require_array

__all__ = ["PiecewiseAffineWarp", "bilinear_sample", "reference_frame"]

_EPS = 1e-9


def reference_frame(points: np.ndarray, *, margin: int = 2) -> tuple[np.ndarray, tuple[int, int]]:
    """Translate ``points`` so their bounding box starts at ``margin`` pixels.

    Returns the translated (P, 2) points and the frame size ``(H, W)`` that
    holds them with ``margin`` pixels to spare on every side.
    """
    pts = np.asarray(points, dtype=np.float64)
    lo = pts.min(axis=0)
    out = pts - lo + margin
    hi = out.max(axis=0)
    w = int(np.ceil(hi[0])) + margin + 1
    h = int(np.ceil(hi[1])) + margin + 1
    return out, (h, w)


def bilinear_sample(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinearly sample ``image`` (H, W[, C]) at float pixel coordinates, clamping to the border.

    Returns ``(n,)`` or ``(n, C)`` float64.
    """
    img = np.asarray(image)
    h, w = img.shape[:2]
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, w - 1.0)
    y = np.clip(np.asarray(y, dtype=np.float64), 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.intp), max(w - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.intp), max(h - 2, 0))
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = x - x0
    fy = y - y0
    if img.ndim == 3:
        fx = fx[:, None]
        fy = fy[:, None]
    f = img.astype(np.float64, copy=False)
    top = f[y0, x0] * (1 - fx) + f[y0, x1] * fx
    bot = f[y1, x0] * (1 - fx) + f[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def _rasterise(
    vertices: np.ndarray, triangles: np.ndarray, out_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of an ``(H, W)`` grid covered by the triangles of ``vertices``.

    Returns flat pixel indices (row-major), the triangle index of each and the
    (n, 3) barycentric coordinates with respect to that triangle. A pixel
    covered by several triangles (a shared edge, or a folded target shape)
    goes to the first one. Degenerate (zero-area) triangles cover nothing.
    """
    h, w = out_hw
    owner = np.full(h * w, -1, dtype=np.intp)
    bary = np.zeros((h * w, 3))
    for t, (i, j, k) in enumerate(triangles):
        a, b, c = vertices[i], vertices[j], vertices[k]
        det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
        if abs(det) < 1e-12:
            continue
        tri = np.array([a, b, c])
        x_lo = max(int(np.ceil(tri[:, 0].min() - _EPS)), 0)
        x_hi = min(int(np.floor(tri[:, 0].max() + _EPS)), w - 1)
        y_lo = max(int(np.ceil(tri[:, 1].min() - _EPS)), 0)
        y_hi = min(int(np.floor(tri[:, 1].max() + _EPS)), h - 1)
        if x_lo > x_hi or y_lo > y_hi:
            continue
        ys, xs = np.mgrid[y_lo : y_hi + 1, x_lo : x_hi + 1]
        xs = xs.ravel().astype(np.float64)
        ys = ys.ravel().astype(np.float64)
        l1 = ((xs - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (ys - a[1])) / det
        l2 = ((b[0] - a[0]) * (ys - a[1]) - (xs - a[0]) * (b[1] - a[1])) / det
        l0 = 1.0 - l1 - l2
        inside = (l0 >= -_EPS) & (l1 >= -_EPS) & (l2 >= -_EPS)
        if not inside.any():
            continue
        flat = ys[inside].astype(np.intp) * w + xs[inside].astype(np.intp)
        free = owner[flat] < 0
        flat = flat[free]
        owner[flat] = t
        bary[flat] = np.column_stack([l0[inside][free], l1[inside][free], l2[inside][free]])
    pix = np.flatnonzero(owner >= 0)
    return pix, owner[pix], np.clip(bary[pix], 0.0, 1.0)


class PiecewiseAffineWarp:
    """Piecewise-affine warp to and from a fixed reference shape.

    Parameters
    ----------
    reference : (P, 2) array
        Reference landmark positions in pixel (x, y) of the reference frame.
    frame_shape : (H, W), optional
        Size of the reference frame; default just holds the reference
        (``ceil(max) + 1``). Use :func:`reference_frame` to place a mean
        shape with a margin.
    triangles : (M, 3) int array, optional
        Explicit triangulation (indices into the points), e.g. ``other.triangles``
        to reuse one triangulation; default Delaunay of ``reference``.

    Attributes
    ----------
    reference : (P, 2) float64
    triangles : (M, 3) intp
    frame_shape : (H, W)
    mask : (H, W) bool, the reference pixels covered by the triangulation.
    pixel_index : (n_pixels,) flat (row-major) index of each texture element.
    pixel_triangle : (n_pixels,) triangle of each texture element.
    pixel_bary : (n_pixels, 3) barycentric coordinates of each texture element.
    """

    def __init__(
        self,
        reference: np.ndarray,
        *,
        frame_shape: tuple[int, int] | None = None,
        triangles: np.ndarray | None = None,
    ) -> None:
        ref = np.asarray(reference, dtype=np.float64)
        if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] < 3:
            raise ValueError(f"reference must have shape (P, 2) with P >= 3, got {ref.shape}")
        if not np.all(np.isfinite(ref)):
            raise ValueError("reference contains NaN or infinite values")
        if triangles is None:
            triangles = Delaunay(ref).simplices
        tri = np.asarray(triangles)
        if tri.ndim != 2 or tri.shape[1] != 3 or tri.shape[0] == 0:
            raise ValueError(f"triangles must have shape (M, 3), got {tri.shape}")
        if tri.min() < 0 or tri.max() >= ref.shape[0]:
            raise ValueError(f"triangle indices must lie in [0, {ref.shape[0]}), got [{tri.min()}, {tri.max()}]")
        self.reference = ref
        self.triangles = tri.astype(np.intp)
        if frame_shape is None:
            frame_shape = (int(np.ceil(ref[:, 1].max())) + 1, int(np.ceil(ref[:, 0].max())) + 1)
        self.frame_shape = (int(frame_shape[0]), int(frame_shape[1]))
        pix, owner, bary = _rasterise(ref, self.triangles, self.frame_shape)
        if pix.size == 0:
            raise ValueError("the reference triangulation covers no pixel of the frame")
        self.pixel_index = pix
        self.pixel_triangle = owner
        self.pixel_bary = bary
        self._pixel_vertices = self.triangles[owner]  # (n_pixels, 3)
        mask = np.zeros(self.frame_shape[0] * self.frame_shape[1], dtype=bool)
        mask[pix] = True
        self.mask = mask.reshape(self.frame_shape)
        # nearest masked pixel for every frame pixel, to extend textures past the hull
        _, (iy, ix) = distance_transform_edt(~self.mask, return_indices=True)
        self._nearest = (iy * self.frame_shape[1] + ix).ravel()

    @classmethod
    def from_shape(cls, points: np.ndarray, *, margin: int = 2, triangles: np.ndarray | None = None) -> "PiecewiseAffineWarp":
        """Build on ``points`` translated into a frame with ``margin`` pixels around them."""
        ref, hw = reference_frame(points, margin=margin)
        return cls(ref, frame_shape=hw, triangles=triangles)

    # ------------------------------------------------------------------ properties

    @property
    def n_points(self) -> int:
        return int(self.reference.shape[0])

    @property
    def n_pixels(self) -> int:
        """Length of a (single-channel) texture vector."""
        return int(self.pixel_index.size)

    @property
    def nearest_element(self) -> np.ndarray:
        """(H * W,) the texture element every reference-frame pixel shows, extended past the hull
        (each outside pixel takes its nearest masked pixel's): what ``paint(..., fill=None)`` reads."""
        element = np.zeros(self.frame_shape[0] * self.frame_shape[1], dtype=np.intp)
        element[self.pixel_index] = np.arange(self.n_pixels)
        return element[self._nearest]

    @property
    def pixel_xy(self) -> np.ndarray:
        """(n_pixels, 2) reference-frame (x, y) of every texture element."""
        w = self.frame_shape[1]
        return np.column_stack([self.pixel_index % w, self.pixel_index // w]).astype(np.float64)

    def _check_shape(self, shape: np.ndarray, name: str = "shape") -> np.ndarray:
        pts = np.asarray(shape, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"{name} must have shape (P, 2), got {pts.shape}")
        if pts.shape[0] != self.n_points:
            raise ValueError(
                f"{name} has {pts.shape[0]} points but this warp's reference has {self.n_points}; "
                "use the landmarks of the same node"
            )
        return pts

    # ------------------------------------------------------------------ image -> texture

    def sample(self, image: np.ndarray, shape: np.ndarray, *, dtype: type = np.float32) -> np.ndarray:
        """Shape-free texture of ``image`` whose landmarks are at ``shape``.

        Parameters
        ----------
        image : (H, W) or (H, W, C) array
        shape : (P, 2) landmark (x, y) positions in ``image``.
        dtype : output dtype (default float32).

        Returns
        -------
        (n_pixels,) or (n_pixels, C) array, in the order of :attr:`pixel_index`.
        """
        pts = self._check_shape(shape)
        img = np.asarray(image)
        if img.ndim not in (2, 3):
            raise ValueError(f"image must be (H, W) or (H, W, C), got {img.shape}")
        src = np.einsum("nk,nkd->nd", self.pixel_bary, pts[self._pixel_vertices])
        return bilinear_sample(img, src[:, 0], src[:, 1]).astype(dtype, copy=False)

    def paint(self, texture: np.ndarray, *, fill: float | None = 0.0, dtype: type = np.float32) -> np.ndarray:
        """Put a texture vector back into a reference-frame image ``(H, W[, C])``.

        ``fill`` is the value outside the mask; ``fill=None`` extends the
        texture outwards (each outside pixel takes its nearest masked pixel),
        which keeps bilinear sampling near the hull free of dark seams.
        """
        tex = np.asarray(texture)
        if tex.shape[0] != self.n_pixels or tex.ndim not in (1, 2):
            raise ValueError(f"texture must have shape ({self.n_pixels},) or ({self.n_pixels}, C), got {tex.shape}")
        h, w = self.frame_shape
        flat = np.zeros((h * w,) + tex.shape[1:], dtype=dtype)
        flat[self.pixel_index] = tex
        if fill is None:
            flat = flat[self._nearest]
        elif fill != 0:
            outside = np.ones(h * w, dtype=bool)
            outside[self.pixel_index] = False
            flat[outside] = fill
        return flat.reshape((h, w) + tex.shape[1:])

    # ------------------------------------------------------------------ texture -> image

    def render(
        self,
        texture: np.ndarray,
        target_shape: np.ndarray,
        out_shape: tuple[int, int],
        *,
        background: np.ndarray | None = None,
        dtype: type = np.float32,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Warp a reference-frame texture onto ``target_shape`` in an ``out_shape`` image.

        Parameters
        ----------
        texture : texture vector (n_pixels[, C]) or reference-frame image (H_ref, W_ref[, C]).
            A vector is painted with the texture extended past the mask
            (``paint(fill=None)``); an image is used as it is.
        target_shape : (P, 2) landmark (x, y) positions in the output image.
        out_shape : (H, W) of the output image.
        background : optional (H, W[, C]) image to draw onto (copied); zeros otherwise.

        Returns
        -------
        image : (H, W[, C]) array of ``dtype``
        mask : (H, W) bool, the output pixels covered by the warped triangles.
        """
        pts = self._check_shape(target_shape, "target_shape")
        tex = np.asarray(texture)
        if tex.ndim in (2, 3) and tex.shape[:2] == self.frame_shape:
            # used as given, including pixels just outside the mask (bilinear
            # samples at the hull border read them): paint(..., fill=None) them
            ref_img = tex.astype(np.float64, copy=False)
        else:
            ref_img = self.paint(tex, fill=None, dtype=np.float64)
        h, w = int(out_shape[0]), int(out_shape[1])
        chans = ref_img.shape[2:]
        if background is not None:
            bg = np.asarray(background)
            if bg.shape != (h, w) + chans:
                raise ValueError(f"background must have shape {(h, w) + chans}, got {bg.shape}")
            out = bg.astype(dtype, copy=True).reshape((h * w,) + chans)
        else:
            out = np.zeros((h * w,) + chans, dtype=dtype)
        pix, owner, bary = _rasterise(pts, self.triangles, (h, w))
        if pix.size:
            src = np.einsum("nk,nkd->nd", bary, self.reference[self.triangles[owner]])
            out[pix] = bilinear_sample(ref_img, src[:, 0], src[:, 1])
        mask = np.zeros(h * w, dtype=bool)
        mask[pix] = True
        return out.reshape((h, w) + chans), mask.reshape(h, w)

    # ------------------------------------------------------------------ serialisation

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """``{prefix}reference`` (P, 2), ``{prefix}triangles`` (M, 3), ``{prefix}frame_shape`` (2,)."""
        return {
            f"{prefix}reference": self.reference,
            f"{prefix}triangles": self.triangles.astype(np.int64),
            f"{prefix}frame_shape": np.asarray(self.frame_shape, dtype=np.int64),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str = "", *, source: str = "") -> "PiecewiseAffineWarp":
        """Rebuild from :meth:`to_arrays` output (tables are recomputed), checking shapes."""
        ref = require_array(arrays, f"{prefix}reference", (None, 2), source=source)
        tri = require_array(arrays, f"{prefix}triangles", (None, 3), source=source, dtype_kind="iu")
        hw = require_array(arrays, f"{prefix}frame_shape", (2,), source=source, dtype_kind="iu")
        if tri.size and (tri.min() < 0 or tri.max() >= ref.shape[0]):
            raise ModelFileError(
                f"{source or 'model arrays'}: array {prefix + 'triangles'!r} indexes points outside "
                f"[0, {ref.shape[0]}); the model file is corrupt"
            )
        return cls(ref, frame_shape=(int(hw[0]), int(hw[1])), triangles=tri)

    def __repr__(self) -> str:
        return (
            f"PiecewiseAffineWarp(P={self.n_points}, triangles={len(self.triangles)}, "
            f"frame={self.frame_shape}, n_pixels={self.n_pixels})"
        )
