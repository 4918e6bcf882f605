"""Putting a synthetic face back into background footage (thesis Sec. 9.4).

The steps, for every output frame:

1. :func:`align_to_background` - the best rotation and translation (no
   scale) taking the synthetic face shape onto the landmarks of the
   background frame. The synthetic face keeps its own shape; only its pose
   follows the background.
2. :func:`warp_background` - the background frame is warped so that its
   face's landmarks move to the aligned synthetic shape. The triangulation
   includes fixed *anchor points* (:func:`anchor_points`): a ring around the
   face (its landmarks' box grown by a margin) and the frame border, so the
   whole frame is covered and the warp fades to the identity at the ring;
   the rest of the frame does not move. This is what stops lowered
   synthetic eyebrows from revealing the background's own brows above them.
3. The synthetic face is rendered onto the aligned shape in frame coordinates
   (the caller's renderer, e.g. :meth:`PiecewiseAffineWarp.render`).
4. :func:`paste` - the face is linearly blended with the background across a
   10-pixel band inside the face mask's edge.

:func:`insert_face` does all four; :class:`BackgroundSequence` supplies the
background frames and landmarks, looping or ping-ponging the source when the
animation is longer, or a plain colour (``mode="none"``).

Coordinates are pixel (x, y) = (column, row), as in :mod:`hierface.models.warp`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import NamedTuple

import cv2
import numpy as np
from scipy.spatial import Delaunay

from hierface.errors import InputFileError
from hierface.models.pdm import fit_similarity
from hierface.models.warp import PiecewiseAffineWarp

__all__ = [
    "BackgroundFrame",
    "BackgroundSequence",
    "align_to_background",
    "anchor_points",
    "anchors_hold",
    "anchors_hold_box",
    "apply_rigid",
    "blend_weights",
    "border_points",
    "insert_face",
    "paste",
    "sequence_index",
    "warp_background",
]

log = logging.getLogger(__name__)

BACKGROUND_MODES = ("loop", "pingpong", "once", "none")

# the background warp's ring: the face landmarks' box grown by this fraction of its size on each side
BACKGROUND_MARGIN = 0.35


# --------------------------------------------------------------------------- alignment


def _as_points(a: np.ndarray, name: str) -> np.ndarray:
    pts = np.asarray(a, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name} must have shape (P, 2), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return pts


def align_to_background(
    synthetic_shape: np.ndarray,
    background_landmarks: np.ndarray,
    *,
    points: Sequence[int] | np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Best rotation + translation (no scale) taking the synthetic shape onto background landmarks.

    Parameters
    ----------
    synthetic_shape : (P, 2) array
        The synthesised face shape (e.g. ``x_final`` of Sec. 9.1.1).
    background_landmarks : (P, 2) array
        The same landmarks on the background frame.
    points : sequence of int, optional
        Indices of the landmarks to fit on (e.g. rigid points: eye corners,
        nose) so that a synthetic mouth or brow movement does not tilt the
        face; default all.

    Returns
    -------
    R : (2, 2) rotation matrix
    t : (2,) translation
        ``background ~= synthetic @ R.T + t`` in the least-squares sense;
        :func:`apply_rigid` applies it.
    """
    src = _as_points(synthetic_shape, "synthetic_shape")
    dst = _as_points(background_landmarks, "background_landmarks")
    if src.shape != dst.shape:
        raise ValueError(f"synthetic_shape {src.shape} and background_landmarks {dst.shape} must match")
    if points is not None:
        idx = np.asarray(points, dtype=np.intp).reshape(-1)
        if idx.size < 2:
            raise ValueError("points must name at least two landmarks")
        src, dst = src[idx], dst[idx]
    _, R, t = fit_similarity(src, dst, scale=False)
    return R, t


def apply_rigid(shape: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``shape @ R.T + t``: a (P, 2) shape moved by the transform of :func:`align_to_background`."""
    return _as_points(shape, "shape") @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64)


# --------------------------------------------------------------------------- background warp


def border_points(height: int, width: int, *, per_side: int = 4) -> np.ndarray:
    """Points on the border of an ``(height, width)`` frame: the corners and ``per_side - 1`` more per side.

    Pixel centres run from 0 to ``W - 1`` and ``H - 1``, so the hull of these
    points covers every pixel of the frame.
    """
    if per_side < 1:
        raise ValueError("per_side must be >= 1")
    xs = np.linspace(0.0, width - 1.0, per_side + 1)
    ys = np.linspace(0.0, height - 1.0, per_side + 1)
    top = np.column_stack([xs[:-1], np.zeros(per_side)])
    right = np.column_stack([np.full(per_side, width - 1.0), ys[:-1]])
    bottom = np.column_stack([xs[::-1][:-1], np.full(per_side, height - 1.0)])
    left = np.column_stack([np.zeros(per_side), ys[::-1][:-1]])
    return np.vstack([top, right, bottom, left])


def _ring_box(shape: np.ndarray, height: int, width: int, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The ring's box (lo, hi): the landmarks' box grown by ``margin`` x its size, kept inside the frame."""
    lo, hi = shape.min(axis=0), shape.max(axis=0)
    grow = margin * np.maximum(hi - lo, 1.0)
    frame_hi = np.array([width - 1.0, height - 1.0])
    return np.clip(lo - grow, 0.0, frame_hi), np.clip(hi + grow, 0.0, frame_hi)


def anchor_points(shape: np.ndarray, height: int, width: int, *, margin: float | None = BACKGROUND_MARGIN,
                  per_side: int = 4) -> np.ndarray:
    """The fixed points of the background warp around the face landmarks ``shape`` (P, 2).

    The frame's :func:`border_points` and, unless ``margin`` is None, a *ring*:
    points on the landmarks' bounding box grown by ``margin`` times its width
    (height) left and right (above and below), kept inside the frame, spaced
    at most half the margin apart. A triangle with a landmark corner then has
    its other corners on the landmarks or on the ring, so the warp moves
    nothing outside the ring: the background away from the face (shoulders,
    the wall behind) stays still, and warping it costs only the ring's box.
    ``margin=None`` anchors at the frame border alone (the displacement
    falls to zero at the frame edge).

    Ring points closer than half a pixel to a border point are left out (the
    border point stands for them).
    """
    shape = _as_points(shape, "shape")
    border = border_points(height, width, per_side=per_side)
    if margin is None:
        return border
    if not np.isfinite(margin) or margin <= 0:
        raise ValueError(f"margin must be positive (or None: anchor at the frame border), got {margin}")
    lo, hi = _ring_box(shape, height, width, margin)
    gap = max(0.5 * margin * float(np.min(shape.max(axis=0) - shape.min(axis=0))), 2.0)
    nx = max(int(np.ceil((hi[0] - lo[0]) / gap)), 1)
    ny = max(int(np.ceil((hi[1] - lo[1]) / gap)), 1)
    xs, ys = np.linspace(lo[0], hi[0], nx + 1), np.linspace(lo[1], hi[1], ny + 1)
    ring = np.vstack([np.column_stack([xs[:-1], np.full(nx, lo[1])]),
                      np.column_stack([np.full(ny, hi[0]), ys[:-1]]),
                      np.column_stack([xs[::-1][:-1], np.full(nx, hi[1])]),
                      np.column_stack([np.full(ny, lo[0]), ys[::-1][:-1]])])
    near = np.min(np.abs(ring[:, None, :] - border[None, :, :]).max(axis=2), axis=1) < 0.5
    return np.vstack([ring[~near], border])


def anchors_hold(shape: np.ndarray, new_shape: np.ndarray, margin: float | None = BACKGROUND_MARGIN) -> bool:
    """Whether the ring of :func:`anchor_points` (around ``shape``) suits a warp onto ``new_shape``:
    every new landmark stays within half the margin of the old landmarks' box (else the warp could
    fold over the ring; the caller anchors at the frame border instead)."""
    if margin is None:
        return True
    lo, hi = anchors_hold_box(shape, margin)
    return bool(np.all(new_shape >= lo) and np.all(new_shape <= hi))


def anchors_hold_box(shape: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`anchors_hold`'s box (lo, hi) around ``shape``: its landmarks' box grown by half the margin."""
    lo, hi = shape.min(axis=0), shape.max(axis=0)
    grow = 0.5 * margin * np.maximum(hi - lo, 1.0)
    return lo - grow, hi + grow


def warp_background(
    background_image: np.ndarray,
    background_shape: np.ndarray,
    new_shape: np.ndarray,
    *,
    margin: float | None = BACKGROUND_MARGIN,
    per_side: int = 4,
) -> np.ndarray:
    """Warp a background frame so its face landmarks move to ``new_shape`` (Sec. 9.4).

    A piecewise-affine warp over a Delaunay triangulation of the background
    landmarks plus :func:`anchor_points` (which stay put): the whole frame is
    covered and the displacement falls to zero at the ring around the face
    (or at the frame edge with ``margin=None``, or when a new landmark leaves
    the ring's inner half: :func:`anchors_hold`).

    Parameters
    ----------
    background_image : (H, W) or (H, W, C) array, uint8 or float
    background_shape : (P, 2) the face landmarks on ``background_image``.
    new_shape : (P, 2) where they should go (the aligned synthetic shape).
    margin : float or None, keyword-only
        The ring's distance from the landmarks' box, as a fraction of its size
        (default 0.35; None: no ring).
    per_side : int, keyword-only
        Border points per side of the frame (see :func:`border_points`).

    Returns
    -------
    Warped image, same shape and dtype (uint8 is rounded).

    Notes
    -----
    With ``new_shape == background_shape`` the result is the input. A target
    shape that folds a triangle over its neighbours (a landmark moved past
    another) gives a locally wrong but still complete image.
    """
    img = np.asarray(background_image)
    if img.ndim not in (2, 3):
        raise ValueError(f"background_image must be (H, W) or (H, W, C), got {img.shape}")
    src = _as_points(background_shape, "background_shape")
    dst = _as_points(new_shape, "new_shape")
    if src.shape != dst.shape:
        raise ValueError(f"background_shape {src.shape} and new_shape {dst.shape} must match")
    h, w = img.shape[:2]
    if np.array_equal(src, dst):
        return img.copy()
    if not anchors_hold(src, dst, margin):
        margin = None
    anchors = anchor_points(src, h, w, margin=margin, per_side=per_side)
    ref = np.vstack([src, anchors])
    tgt = np.vstack([dst, anchors])
    tri = Delaunay(ref).simplices
    # triangles none of whose corners move are the identity: leave their pixels as they are
    moved = np.any(np.abs(tgt - ref) > 1e-9, axis=1)
    tri = tri[moved[tri].any(axis=1)]
    if tri.size == 0:
        return img.copy()
    try:
        pwa = PiecewiseAffineWarp(ref, frame_shape=(h, w), triangles=tri)
    except ValueError:  # the moving triangles are too small to hold a pixel
        log.debug("warp_background: the moved triangles cover no pixel; frame left as it is")
        return img.copy()
    work = img.astype(np.float64 if img.dtype == np.float64 else np.float32, copy=False)
    out, _ = pwa.render(work, tgt, (h, w), background=work, dtype=work.dtype)
    if img.dtype == np.uint8:
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)
    return out.astype(img.dtype, copy=False)


# --------------------------------------------------------------------------- blending


# OpenCV's 5x5 chamfer distance for the border band: 2.5x faster than its exact (DIST_MASK_PRECISE)
# transform, within 2 % of the Euclidean distance (0.17 px at most inside a 10-px band, so a blend
# weight moves by <= 0.02)
BAND_DISTANCE = cv2.DIST_MASK_5


def blend_weights(face_mask: np.ndarray, *, band: float = 10) -> np.ndarray:
    """Face weight for :func:`paste`: 0 at the mask's edge, rising linearly to 1 at ``band`` pixels in.

    A mask pixel ``k`` pixels (by a 5x5 chamfer distance transform, within 2 % of the
    Euclidean distance) inside the outermost mask pixels gets ``min(k / band, 1)``; outside the mask the
    weight is 0. The image border is not treated as a mask edge (a face cut
    by the frame edge is not blended there).

    Returns
    -------
    (H, W) float32 in [0, 1]
    """
    mask = np.asarray(face_mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"face_mask must be (H, W), got {mask.shape}")
    if band <= 0:
        return mask.astype(np.float32)
    if mask.all():
        return np.ones(mask.shape, dtype=np.float32)
    # distance to the nearest non-mask pixel (1 at the outermost mask pixels, 0 outside; pixels beyond
    # the image border do not count): BAND_DISTANCE's 5x5 chamfer, within 2 % of Euclidean
    d = cv2.distanceTransform(np.ascontiguousarray(mask, dtype=np.uint8), cv2.DIST_L2, BAND_DISTANCE)
    wgt = np.clip((d - 1.0) / float(band), 0.0, 1.0)
    wgt[~mask] = 0.0
    return wgt.astype(np.float32)


def paste(face_image: np.ndarray, face_mask: np.ndarray, background: np.ndarray, *, band: float = 10) -> np.ndarray:
    """Blend a face rendered in frame coordinates into ``background`` across a border band.

    Parameters
    ----------
    face_image : (H, W[, C]) array, uint8 or float on the background's scale
    face_mask : (H, W) bool, where the face was drawn
    background : (H, W[, C]) array, uint8 or float
    band : float, keyword-only
        Width in pixels of the blend inside the mask edge (10 in the thesis).

    Returns
    -------
    Image of ``background``'s shape and dtype: ``w * face + (1 - w) * background``
    with ``w = blend_weights(face_mask, band=band)``.
    """
    bg = np.asarray(background)
    face = np.asarray(face_image)
    if face.shape != bg.shape:
        raise ValueError(f"face_image {face.shape} and background {bg.shape} must have the same shape")
    if np.asarray(face_mask).shape != bg.shape[:2]:
        raise ValueError(f"face_mask must have shape {bg.shape[:2]}, got {np.asarray(face_mask).shape}")
    wgt = blend_weights(face_mask, band=band)
    if bg.ndim == 3:
        wgt = wgt[:, :, None]
    out = wgt * face.astype(np.float32) + (1.0 - wgt) * bg.astype(np.float32)
    if bg.dtype == np.uint8:
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)
    return out.astype(bg.dtype, copy=False)


# --------------------------------------------------------------------------- background source


class BackgroundFrame(NamedTuple):
    """One background frame: the image, its face landmarks (None for a plain colour) and its source index."""

    image: np.ndarray
    landmarks: np.ndarray | None
    index: int


def sequence_index(i: int, n: int, *, mode: str) -> int:
    """Source frame for output frame ``i`` from ``n`` source frames.

    ``loop``: 0, 1, ..., n-1, 0, 1, ...; ``pingpong``: 0, 1, ..., n-1, n-2, ..., 1,
    0, 1, ... (the end frames are not repeated); ``once``: ``i`` itself, which
    must be below ``n``.
    """
    if n <= 0:
        raise ValueError("n must be positive")
    if i < 0:
        raise ValueError("i must be >= 0")
    if mode == "loop":
        return i % n
    if mode == "pingpong":
        if n == 1:
            return 0
        k = i % (2 * n - 2)
        return k if k < n else 2 * n - 2 - k
    if mode == "once":
        if i >= n:
            raise IndexError(i)
        return i
    raise ValueError(f"mode must be one of loop, pingpong, once, got {mode!r}")


class BackgroundSequence:
    """Background frames and landmarks for an animation of any length.

    Parameters
    ----------
    source : sequence or iterable of (image, landmarks), optional
        The background footage in order: ``(H, W, 3)`` uint8 RGB frames with
        their ``(P, 2)`` face landmarks. A sequence (list, or anything with
        ``len`` and indexing) is read on demand; any other iterable is read
        once and kept in memory as it is consumed (for loop/ping-pong).
    mode : {"loop", "pingpong", "once", "none"}, keyword-only
        What happens when the animation is longer than the source: start again
        (``loop``), run backwards and forwards (``pingpong``, no jump at the
        turn), or fail (``once``). ``none`` uses no footage: a plain
        ``colour`` frame of ``size``, with landmarks None.
    size : (H, W), keyword-only
        Frame size for ``mode="none"``.
    colour : (r, g, b), keyword-only
        Background colour for ``mode="none"`` (default black).

    Examples
    --------
    >>> seq = BackgroundSequence([(frame0, lm0), (frame1, lm1)], mode="pingpong")
    >>> for bg in seq.frames(100): ...
    """

    def __init__(
        self,
        source: Sequence[tuple[np.ndarray, np.ndarray]] | Iterable[tuple[np.ndarray, np.ndarray]] | None = None,
        *,
        mode: str = "loop",
        size: tuple[int, int] | None = None,
        colour: tuple[int, int, int] = (0, 0, 0),
    ) -> None:
        if mode not in BACKGROUND_MODES:
            raise ValueError(f"mode must be one of {', '.join(BACKGROUND_MODES)}, got {mode!r}")
        self.mode = mode
        self._seq: Sequence | None = None
        self._iter: Iterator | None = None
        self._cache: list[tuple[np.ndarray, np.ndarray]] = []
        self._exhausted = False
        self._plain: np.ndarray | None = None
        self._frame_hw: tuple[int, int] | None = None
        if mode == "none":
            if size is None:
                raise ValueError('mode="none" needs size=(H, W)')
            h, w = int(size[0]), int(size[1])
            if h <= 0 or w <= 0:
                raise ValueError(f"size must be positive, got {size!r}")
            c = np.asarray(colour, dtype=np.int64)
            if c.shape != (3,) or c.min() < 0 or c.max() > 255:
                raise ValueError(f"colour must be three values in 0..255, got {colour!r}")
            self._plain = np.empty((h, w, 3), dtype=np.uint8)
            self._plain[:] = c.astype(np.uint8)
            self._plain.flags.writeable = False
            return
        if source is None:
            raise ValueError(f"mode={mode!r} needs a source of (frame, landmarks)")
        if hasattr(source, "__len__") and hasattr(source, "__getitem__"):
            self._seq = source  # type: ignore[assignment]
            if len(source) == 0:  # type: ignore[arg-type]
                raise InputFileError("the background source has no frames; give footage with at least one frame, or use mode='none'")
        else:
            self._iter = iter(source)

    @classmethod
    def plain(cls, *, size: tuple[int, int], colour: tuple[int, int, int] = (0, 0, 0)) -> "BackgroundSequence":
        """A plain-colour background (``mode="none"``)."""
        return cls(None, mode="none", size=size, colour=colour)

    # ------------------------------------------------------------------ access

    def _check(self, item: tuple[np.ndarray, np.ndarray], index: int) -> tuple[np.ndarray, np.ndarray]:
        try:
            image, landmarks = item
        except (TypeError, ValueError):
            raise ValueError(f"background item {index} must be a (frame, landmarks) pair") from None
        image = np.asarray(image)
        landmarks = _as_points(landmarks, f"landmarks of background frame {index}")
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"background frame {index} must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
        if self._frame_hw is None:
            self._frame_hw = image.shape[:2]
        elif image.shape[:2] != self._frame_hw:
            raise ValueError(f"background frame {index} is {image.shape[:2]}, the first was {self._frame_hw}")
        return image, landmarks

    def _source_len(self) -> int | None:
        if self._seq is not None:
            return len(self._seq)
        return len(self._cache) if self._exhausted else None

    def _fill(self, k: int) -> None:
        """Read the iterator until frame ``k`` is cached or the iterator ends."""
        while len(self._cache) <= k and not self._exhausted:
            try:
                item = next(self._iter)  # type: ignore[arg-type]
            except StopIteration:
                self._exhausted = True
                break
            self._cache.append(self._check(item, len(self._cache)))

    def _get(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if self._seq is not None:
            return self._check(self._seq[k], k)
        self._fill(k)
        return self._cache[k]

    def __getitem__(self, i: int) -> BackgroundFrame:
        """Background for output frame ``i`` (>= 0)."""
        i = int(i)
        if i < 0:
            raise IndexError("background frame index must be >= 0")
        if self._plain is not None:
            return BackgroundFrame(self._plain, None, 0)
        if self._seq is None:
            # an iterator: read in order as far as needed; below the source
            # length every mode maps output frame i to source frame i
            self._fill(i)
            if i < len(self._cache):
                img, lm = self._cache[i]
                return BackgroundFrame(img, lm, i)
            if not self._cache:
                raise InputFileError("the background source has no frames; give footage with at least one frame, or use mode='none'")
        n = self._source_len()
        assert n is not None
        try:
            k = sequence_index(i, n, mode=self.mode)
        except IndexError:
            raise InputFileError(
                f"the animation needs background frame {i + 1} but the background footage has only {n}; "
                "use a longer clip or mode='loop' / mode='pingpong'"
            ) from None
        img, lm = self._get(k)
        return BackgroundFrame(img, lm, k)

    def frames(self, n_frames: int) -> Iterator[BackgroundFrame]:
        """The backgrounds of output frames ``0 .. n_frames - 1``, in order."""
        for i in range(int(n_frames)):
            yield self[i]


# --------------------------------------------------------------------------- all together


def insert_face(
    render_face: Callable[[np.ndarray, tuple[int, int]], tuple[np.ndarray, np.ndarray]],
    synthetic_shape: np.ndarray,
    background: BackgroundFrame | tuple[np.ndarray, np.ndarray | None],
    *,
    points: Sequence[int] | np.ndarray | None = None,
    band: float = 10,
    warp: bool = True,
) -> np.ndarray:
    """Align, warp the background, render and paste: one output frame (Sec. 9.4).

    Parameters
    ----------
    render_face : callable ``(shape, (H, W)) -> (image, mask)``
        Draws the synthetic face onto ``shape`` (frame coordinates) in an
        ``(H, W)`` image, e.g. ``lambda s, hw: pwa.render(texture, s, hw)``.
    synthetic_shape : (P, 2) synthesised face shape.
    background : BackgroundFrame or (image, landmarks)
        With landmarks None (a plain background) the face is drawn at
        ``synthetic_shape`` as it is and the background is not warped.
    points : landmarks used for the alignment (see :func:`align_to_background`).
    band : blend width in pixels (see :func:`paste`).
    warp : whether to warp the background to the new shape (on by default).

    Returns
    -------
    The composited frame, dtype of the background image.
    """
    image, landmarks = background[0], background[1]
    image = np.asarray(image)
    hw = image.shape[:2]
    if landmarks is None:
        shape = _as_points(synthetic_shape, "synthetic_shape")
        bg = image
    else:
        R, t = align_to_background(synthetic_shape, landmarks, points=points)
        shape = apply_rigid(synthetic_shape, R, t)
        bg = warp_background(image, landmarks, shape) if warp else image
    face, mask = render_face(shape, hw)
    return paste(face, mask, bg, band=band)
