"""Streaming renderer: per-node parameter tracks -> colour video frames (thesis Sec. 9.1-9.4).

:func:`render_frames` is a generator (a 10-minute animation never sits in
memory): for each output frame it reconstructs the face
(:class:`~hierface.render.reconstruct.Reconstructor`, one frame of look-ahead
for the LUT flicker filter), then, with background footage (Sec. 9.4):

1. aligns the combined shape to the background frame's landmarks by rotation +
   translation (:func:`~hierface.render.background.align_to_background`, no scale);
2. warps the background frame so its landmarks move to the aligned shape
   (the same warp as :func:`~hierface.render.background.warp_background`:
   landmarks plus fixed anchor points, a ring around the face and the frame
   border, piecewise affine; nothing beyond the ring moves);
3. warps the face texture from the root mean shape onto the aligned shape;
4. applies the optional unsharp mask (Sec. 9.3) to the face;
5. pastes it with the 10-pixel linear border blend
   (:func:`~hierface.render.background.blend_weights`).

Steps 2 and 3 are piecewise-affine warps onto a shape that changes every
frame. Their inverse maps come from compiled kernels
(:mod:`hierface.render.kernels`) with :meth:`PiecewiseAffineWarp.render`'s
pixel rule, restricted to the bounding box of the moving triangles; the face
is sampled by the same kernel from the shape-free texture, the background with
``cv2.remap`` (:class:`TriangleRemap`, maps every ``background_step`` pixels
interpolated). The tests check them against the numpy reference.

:func:`render_video` streams the frames into an H.264 MP4 with optional audio.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import queue
import sys
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import Delaunay

from hierface.errors import CorpusError, HierfaceError, ModelFileError
from hierface.models.colour import YIQ_TO_RGB
from hierface.models.pdm import Pose, fit_similarity_centred
from hierface.render.background import (
    BAND_DISTANCE,
    BackgroundSequence,
    BACKGROUND_MARGIN,
    align_to_background,
    anchor_points,
    anchors_hold_box,
    apply_rigid,
    paste,
)
from hierface.render.kernels import (
    all_rows_moved,
    blend_face,
    grid_points,
    identity_grid,
    point_bounds,
    triangle_inverse_map,
    warp_texture_rgb,
)
from hierface.render.postprocess import unsharp_mask
from hierface.render.reconstruct import Reconstruction, Reconstructor

__all__ = ["TriangleRemap", "Renderer", "RenderedFrame", "render_frames", "render_stream", "render_video",
           "make_renderer", "corpus_background", "prepare_tracks", "VIDEO_CHROMA_STEP"]

log = logging.getLogger(__name__)

_ENCODE_QUEUE = 16  # frames rendered ahead of the encoder thread (~0.3 MB each at 360x288)

#: The ``chroma_step`` (:class:`~hierface.render.reconstruct.Reconstructor`) of renderers made for
#: video: yuv420p keeps the chroma at half resolution, so the hue and saturation are reconstructed
#: on every second texture element in each direction (docs/render.md gives the difference).
VIDEO_CHROMA_STEP = 2


class TriangleRemap:
    """Piecewise-affine warp of a source image from ``source_points`` onto a per-call target shape.

    The inverse map (target pixel -> source position) is computed by a compiled kernel
    (:func:`hierface.render.kernels.triangle_inverse_map`) with the pixel rule of
    :meth:`PiecewiseAffineWarp.render`; the sampling is ``cv2.remap`` (bilinear, border replicated).

    Parameters
    ----------
    source_points : (P, 2) vertex positions in the source image.
    triangles : (M, 3) triangulation (indices into the points).
    """

    def __init__(self, source_points: np.ndarray, triangles: np.ndarray) -> None:
        self.source = np.ascontiguousarray(source_points, dtype=np.float64)
        self.triangles = np.ascontiguousarray(triangles, dtype=np.intp)
        self._vertices = np.unique(self.triangles)
        # every point is a vertex (the usual case): the box is the whole target's
        n = len(self.source)
        v = self._vertices
        self._every_point = bool(len(v) == n and n > 0 and v[0] == 0 and v[-1] == n - 1)

    def bbox(self, target: np.ndarray, out_hw: tuple[int, int],
             triangles: np.ndarray | None = None) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1) (exclusive end) of the pixels the ``triangles`` (default all) of ``target`` can cover."""
        tgt = np.asarray(target)
        if triangles is None and self._every_point and tgt.dtype == np.float64 and tgt.shape == self.source.shape:
            bounds = point_bounds(tgt, 0, len(tgt))  # (a compiled min / max: the numpy calls cost 10x more)
            if all(map(math.isfinite, bounds)):
                return _pixel_box(bounds, out_hw)
        used = tgt[self._vertices if triangles is None else np.unique(triangles)]
        lo = np.floor(used.min(axis=0)).astype(int)
        hi = np.ceil(used.max(axis=0)).astype(int) + 1
        return max(lo[0], 0), max(lo[1], 0), min(hi[0], int(out_hw[1])), min(hi[1], int(out_hw[0]))

    def maps(self, target: np.ndarray, out_hw: tuple[int, int], *, bbox: tuple[int, int, int, int] | None = None,
             triangles: np.ndarray | None = None, identity_outside: bool = False):
        """Inverse map for the pixels of ``bbox`` = (x0, y0, x1, y1) (exclusive end; default the targets' box).

        Returns ``(map_xy, mask, bbox)``: ``map_xy`` (bh, bw, 2) float32 source (x, y) of each
        pixel (cv2.remap's one-array map), ``mask`` (bh, bw) bool the pixels inside a
        (non-degenerate) target triangle. Map values outside the mask are -1, or the pixel itself
        with ``identity_outside``.
        """
        tgt = np.ascontiguousarray(target, dtype=np.float64)
        tri = self.triangles if triangles is None else np.ascontiguousarray(triangles, dtype=np.intp)
        if bbox is None:
            bbox = self.bbox(tgt, out_hw, triangles)
        x0, y0, x1, y1 = bbox
        bw, bh = max(x1 - x0, 0), max(y1 - y0, 0)
        if identity_outside:
            map_xy = np.empty((bh, bw, 2), dtype=np.float32)
            map_xy[:, :, 0] = np.arange(x0, x0 + bw, dtype=np.float32)[None, :]
            map_xy[:, :, 1] = np.arange(y0, y0 + bh, dtype=np.float32)[:, None]
        else:
            map_xy = np.full((bh, bw, 2), -1.0, dtype=np.float32)
        covered = np.zeros((bh, bw), dtype=np.uint8)
        if bh and bw:
            triangle_inverse_map(self.source, tgt, tri, int(x0), int(y0), map_xy, covered)
        return map_xy, covered.view(bool), bbox

    def warp(self, image: np.ndarray, target: np.ndarray, out_hw: tuple[int, int], *,
             bbox: tuple[int, int, int, int] | None = None,
             triangles: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]:
        """Warp ``image`` onto ``target``: (patch of the bbox (bh, bw, C) float32, mask (bh, bw), bbox).

        Bilinear, border-replicated; pixels outside the mask hold samples at -1 (edge replicas).
        """
        map_xy, mask, bbox = self.maps(target, out_hw, bbox=bbox, triangles=triangles)
        if map_xy.size == 0:
            return np.zeros(map_xy.shape[:2] + image.shape[2:], np.float32), mask, bbox
        patch = cv2.remap(np.ascontiguousarray(image, dtype=np.float32), map_xy, None, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        return patch, mask, bbox


def _pixel_box(bounds: tuple[float, float, float, float], out_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """:meth:`TriangleRemap.bbox` of finite point bounds (xmin, ymin, xmax, ymax)."""
    xmin, ymin, xmax, ymax = bounds
    return (max(math.floor(xmin), 0), max(math.floor(ymin), 0), min(math.ceil(xmax) + 1, int(out_hw[1])),
            min(math.ceil(ymax) + 1, int(out_hw[0])))


@dataclass
class RenderedFrame:
    """One output frame with what the metrics need.

    Attributes
    ----------
    image : (H, W, 3) uint8 RGB.
    mask : (H, W) bool, the face pixels (inside the warped face triangulation). A frame from
        :meth:`Renderer.composite` builds it when it is first read (most frames are only encoded).
    shape : (P_root, 2) the face shape in frame coordinates.
    reconstruction : the :class:`Reconstruction` it came from.
    background_index : source frame of the background (-1 for a plain background).
    """

    image: np.ndarray
    mask: np.ndarray
    shape: np.ndarray
    reconstruction: Reconstruction
    background_index: int

    @classmethod
    def _with_box_mask(cls, image: np.ndarray, hw: tuple[int, int], box: tuple[int, int, int, int],
                       box_mask: np.ndarray, shape: np.ndarray, reconstruction: Reconstruction,
                       background_index: int) -> RenderedFrame:
        """A frame whose ``mask`` is ``box_mask`` at the pixels ``box`` = (x0, y0, x1, y1) of an
        (H, W) = ``hw`` frame and False elsewhere, made when first read (``box_mask`` must not change)."""
        frame = cls.__new__(cls)
        frame.image = image
        frame.shape = shape
        frame.reconstruction = reconstruction
        frame.background_index = background_index
        frame._mask_parts = (hw, box, box_mask)
        return frame

    def __getattr__(self, name: str):
        # called only for a missing attribute: the ``mask`` of a frame made by _with_box_mask, until first read
        parts = self.__dict__.get("_mask_parts") if name == "mask" else None
        if parts is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        (h, w), (x0, y0, x1, y1), box_mask = parts
        mask = np.zeros((h, w), dtype=bool)
        mask[y0:y1, x0:x1] = box_mask
        self.__dict__["mask"] = mask
        del self.__dict__["_mask_parts"]
        return mask


class _FrameData:
    """What compositing onto one background frame needs of that frame alone (:meth:`Renderer._frame_data`).

    Attributes
    ----------
    landmarks : (n, 2) float64, the root's landmarks on the frame (a copy).
    key : their bytes (the entry of a frame index is rebuilt when its landmarks change).
    finite : whether they are all finite (else the renderer takes the checked path, which raises).
    fit_mean, fit_centred : :func:`~hierface.models.pdm.fit_similarity`'s mean and centred points of
        the background side of the alignment (the landmarks, or the renderer's ``align_points`` of them).
    hold_box : :func:`~hierface.render.background.anchors_hold`'s box (xlo, ylo, xhi, yhi) or None
        (no ring).
    warps : ringed (bool) -> :class:`_AnchoredWarp`, made when first needed.
    """

    __slots__ = ("landmarks", "key", "finite", "fit_mean", "fit_centred", "hold_box", "warps")


class _AnchoredWarp:
    """One background frame's warp with one set of anchor points (:meth:`Renderer._anchored_warp`).

    Attributes
    ----------
    anchors : (A, 2) the fixed points (:func:`~hierface.render.background.anchor_points`).
    source : (n + A, 2) the landmarks then the anchors.
    tri : (M, 3) their Delaunay triangulation.
    remap : :class:`TriangleRemap` of the triangles with a landmark corner (those that move when every
        landmark does).
    fixed_bounds : (xmin, ymin, xmax, ymax) of the anchors that are corners of ``remap``'s triangles, or
        None when some landmark is no corner of them (then the box is found from all the target points).
    """

    __slots__ = ("anchors", "source", "tri", "remap", "fixed_bounds")


def _mean_root_pose(model) -> Pose:
    """The median training pose of the root (places a face on a plain background)."""
    root = model.spec.root.name
    try:
        pose = np.asarray(model.params(root)["pose"], dtype=np.float64)
        pose = pose[np.all(np.isfinite(pose), axis=1)]
    except (ModelFileError, KeyError):
        pose = np.zeros((0, 4))
    if len(pose) == 0:
        w, h = model.manifest.get("corpus", {}).get("frame_size", (360, 288))
        return Pose(w / 2.0, h / 2.0, 0.0, 1.0)
    med = np.median(pose, axis=0)
    return Pose(float(med[0]), float(med[1]), float(med[2]), float(med[3]))


class Renderer:
    """Composites reconstructed faces into output frames (Sec. 9.3, 9.4); see the module docs.

    Parameters
    ----------
    model : HierarchicalModel
    reconstructor : Reconstructor, optional (default: ``Reconstructor(model, **reconstruct_options)``)
    background : BackgroundSequence or None
        None: a plain background of ``size`` with the face at its median training pose.
    size : (W, H) of the output for a plain background (default: the corpus frame size).
    colour : plain background colour.
    band : border blend width in pixels (thesis 10).
    background_fps, fps : background frame rate and output rate (background frame for output
        frame ``i`` is ``floor(i * background_fps / fps)``, then looped / ping-ponged by the sequence).
    align_points : landmarks used for the rigid alignment (default all the root's landmarks).
    warp_background : warp the background to the new face shape (default on).
    background_step : the background warp's maps are computed every this many pixels and
        interpolated (1 = every pixel; default 2). The face is always warped at every pixel.
    background_margin : the background warp moves nothing beyond a ring this fraction of the face's
        size outside its landmarks' box (default 0.35; None: the warp reaches the frame edge, see
        :func:`~hierface.render.background.anchor_points`).
    """

    def __init__(self, model, *, reconstructor: Reconstructor | None = None,
                 background: BackgroundSequence | None = None, size: tuple[int, int] | None = None,
                 colour: tuple[int, int, int] = (0, 0, 0), band: float = 10, background_fps: float | None = None,
                 fps: float = 50, align_points=None, warp_background: bool = True, background_step: int = 2,
                 background_margin: float | None = BACKGROUND_MARGIN, **reconstruct_options) -> None:
        self.model = model
        self.rec = reconstructor if reconstructor is not None else Reconstructor(model, **reconstruct_options)
        self.rec.prepare()
        self.background = background
        self.band = float(band)
        self.fps = float(fps)
        self.background_fps = float(background_fps) if background_fps is not None else self.fps
        self.warp_bg = bool(warp_background)
        if int(background_step) < 1:
            raise HierfaceError(f"background_step must be >= 1, got {background_step}")
        self.background_step = int(background_step)
        if background_margin is not None and not (np.isfinite(background_margin) and background_margin > 0):
            raise HierfaceError(f"background_margin must be positive or None, got {background_margin}")
        self.background_margin = None if background_margin is None else float(background_margin)
        root = self.rec.root
        self.root_spec = model.spec.root
        self.n_lm = len(self.root_spec.landmarks)
        self._lm_index = np.asarray(list(self.root_spec.landmarks), dtype=np.intp)
        # the root's landmarks are the background's first n_lm in order (ibug68: all of them): no gather needed
        self._lm_identity = bool(np.array_equal(self._lm_index, np.arange(self.n_lm)))
        self.align_points = None if align_points is None else np.asarray(align_points, dtype=np.intp)
        # the fit's points, as align_to_background takes them (fewer than two: its checks raise)
        self._align_index = None if self.align_points is None else self.align_points.reshape(-1)
        self.face_warp = TriangleRemap(root.warp.reference, root.warp.triangles)
        # texture element of every reference-frame pixel, extended past the hull (= warp.paint(fill=None))
        self._paint_index = root.warp.nearest_element.astype(np.int32)
        self._ref_hw = (int(root.warp.frame_shape[0]), int(root.warp.frame_shape[1]))
        self._n_texture = int(root.n_pixels)
        self._yiq_to_rgb = np.ascontiguousarray(YIQ_TO_RGB * 255.0, dtype=np.float32)
        if size is None:
            fs = model.manifest.get("corpus", {}).get("frame_size")
            if fs is None:
                raise ModelFileError("the model records no corpus frame size; pass size=(W, H)")
            size = (int(fs[0]), int(fs[1]))
        self.size = (int(size[0]), int(size[1]))
        self.plain = np.empty((self.size[1], self.size[0], 3), dtype=np.uint8)
        self.plain[:] = np.asarray(colour, dtype=np.uint8)
        self.plain_pose = _mean_root_pose(model)
        self._ref_offset = root.ref_offset
        # reference-frame units per image pixel (below 1 for a capped HD face, models.pdm.frame_scale)
        self._frame_scale = float(getattr(root.pdm, "frame_scale", 1.0))
        self._frames: dict[tuple[int, tuple[int, int]], _FrameData] = {}

    # ------------------------------------------------------------------ pieces

    def _root_landmarks(self, landmarks: np.ndarray) -> np.ndarray:
        """The root's landmarks of a background frame's (68, 2) ``landmarks``, (n_lm, 2) float64 C-contiguous."""
        lm = np.asarray(landmarks, dtype=np.float64)
        if not (self._lm_identity and lm.ndim == 2 and lm.shape[0] == self.n_lm):
            lm = lm[self._lm_index]
        return np.ascontiguousarray(lm)

    def _frame_data(self, index: int, landmarks: np.ndarray, hw: tuple[int, int]) -> _FrameData:
        """Background frame ``index``'s :class:`_FrameData` for its root ``landmarks`` (float64, C-contiguous),
        kept per (index, frame size) and rebuilt when the landmarks differ from the kept ones."""
        key = landmarks.tobytes()
        hit = self._frames.get((index, hw))
        if hit is not None and hit.key == key:
            return hit
        data = _FrameData()
        data.landmarks = landmarks.copy()
        data.key = key
        data.finite = bool(np.all(np.isfinite(landmarks)))
        data.fit_mean = data.fit_centred = data.hold_box = None
        if data.finite:
            # fit_similarity's background side (mean, centred points), as align_to_background would pass it
            dst = data.landmarks if self._align_index is None else data.landmarks[self._align_index]
            data.fit_mean = dst.mean(axis=0)
            data.fit_centred = dst - data.fit_mean
            if self.background_margin is not None:
                lo, hi = anchors_hold_box(data.landmarks, self.background_margin)
                data.hold_box = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        data.warps = {}
        if len(self._frames) < 4096:
            self._frames[(index, hw)] = data
        return data

    def _anchored_warp(self, data: _FrameData, ringed: bool, hw: tuple[int, int]) -> _AnchoredWarp:
        """The frame's warp with its ring (``ringed``) or with the frame border alone (kept in ``data``)."""
        warp = data.warps.get(ringed)
        if warp is None:
            lm = data.landmarks
            n = len(lm)
            warp = _AnchoredWarp()
            warp.anchors = anchor_points(lm, hw[0], hw[1], margin=self.background_margin if ringed else None)
            warp.source = np.vstack([lm, warp.anchors])
            warp.tri = Delaunay(warp.source).simplices
            # the triangles with a landmark corner: they all move when every landmark does
            warp.remap = TriangleRemap(warp.source, warp.tri[(warp.tri < n).any(axis=1)])
            corners = warp.remap._vertices
            fixed = corners[corners >= n]
            warp.fixed_bounds = None
            if np.count_nonzero(corners < n) == n:  # (a landmark Delaunay dropped as a duplicate is no corner)
                warp.fixed_bounds = point_bounds(np.ascontiguousarray(warp.source[fixed]), 0, len(fixed))
            data.warps[ringed] = warp
        return warp

    def _warp_background(self, image: np.ndarray, landmarks: np.ndarray, new: np.ndarray, index: int) -> np.ndarray:
        """The Sec. 9.4 background warp (landmarks + fixed anchor points), on the moving triangles' box only.

        ``landmarks`` are the root's landmarks on background frame ``index`` (what the frame's kept data
        is checked against), ``new`` (n, 2) where they go.
        """
        h, w = image.shape[:2]
        data = self._frame_data(index, np.ascontiguousarray(landmarks, dtype=np.float64), (h, w))
        return self._warp_frame(image, data, np.ascontiguousarray(new, dtype=np.float64))

    def _warp_frame(self, image: np.ndarray, data: _FrameData, new: np.ndarray) -> np.ndarray:
        """:meth:`_warp_background` of a frame's kept data; ``new`` (n, 2) float64 C-contiguous."""
        h, w = image.shape[:2]
        landmarks = data.landmarks
        n = len(landmarks)
        if new.shape != landmarks.shape:  # (the compiled helpers below read without bounds checks)
            raise HierfaceError(f"the new landmarks must be {landmarks.shape}, got {new.shape}")
        # anchors_hold(landmarks, new, margin) from the kept box: the ring stays unless new leaves it
        nb = point_bounds(new, 0, n)
        hb = data.hold_box
        ringed = self.background_margin is not None and hb is not None and \
            nb[0] >= hb[0] and nb[1] >= hb[1] and nb[2] <= hb[2] and nb[3] <= hb[3]
        warp = self._anchored_warp(data, ringed, (h, w))
        anchors = warp.anchors
        bbox = None
        if all_rows_moved(new, landmarks, 1e-9):  # (the anchors stay put)
            # the usual case: every triangle with a landmark moves, the same set every time
            remap = warp.remap
            if warp.fixed_bounds is not None and all(map(math.isfinite, nb)):
                # remap.bbox(vstack([new, anchors])): the anchors' part of the box is kept
                fb = warp.fixed_bounds
                bbox = _pixel_box((min(nb[0], fb[0]), min(nb[1], fb[1]), max(nb[2], fb[2]), max(nb[3], fb[3])), (h, w))
        else:
            moved = np.any(np.abs(new - landmarks) > 1e-9, axis=1)
            tri = warp.tri[np.append(moved, np.zeros(len(anchors), dtype=bool))[warp.tri].any(axis=1)]
            if tri.size == 0:
                return np.array(image, dtype=np.uint8, copy=True)  # nothing moved (composite blends into uint8)
            remap = TriangleRemap(warp.source, tri)
        if self.background_step > 1:
            maps, (x0, y0, x1, y1) = self._coarse_maps(remap, new, (h, w), bbox=bbox, fixed=anchors)
        else:
            maps, _, (x0, y0, x1, y1) = remap.maps(np.vstack([new, anchors]), (h, w), bbox=bbox,
                                                  identity_outside=True)
        if (x0, y0, x1, y1) == (0, 0, w, h):  # the moving triangles span the frame (no ring)
            return cv2.remap(image, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out = image.copy()
        if maps.size:
            box = out[y0:y1, x0:x1]
            warped = cv2.remap(image, maps, None, cv2.INTER_LINEAR, dst=box, borderMode=cv2.BORDER_REPLICATE)
            if warped is not box:  # (cv2 writes into the box's view in place; had it made an array, copy it in)
                box[:] = warped
        return out

    def _coarse_maps(self, remap: TriangleRemap, tgt: np.ndarray, hw: tuple[int, int], *,
                     bbox: tuple[int, int, int, int] | None = None, fixed: np.ndarray | None = None):
        """Background maps computed every ``background_step`` pixels and interpolated bilinearly.

        The target points are ``tgt``, followed by ``fixed`` when given (the anchors); ``bbox`` is
        ``remap.bbox`` of them when known. Returns ``((bh, bw, 2) float32 (x, y) source positions, bbox)``.

        The warp is piecewise affine and continuous, so the interpolation is exact inside triangles
        and off by at most (change of slope across an edge) x step / 2 in cells crossing an edge.
        The interpolation is ``cv2.resize`` by the integer factor ``st``, which samples the coarse
        grid at ``(x + 0.5) / st - 0.5``: so the coarse point ``i`` sits at the fine position
        ``x0 + (i - 0.5) st - 0.5`` (one cell before the box, so no fine pixel is extrapolated).
        """
        st = self.background_step
        tgt = np.ascontiguousarray(tgt, dtype=np.float64)
        fixed = tgt[:0] if fixed is None else np.ascontiguousarray(fixed, dtype=np.float64)
        if bbox is None:
            bbox = remap.bbox(np.vstack([tgt, fixed]), hw)
        x0, y0, x1, y1 = bbox
        bw, bh = x1 - x0, y1 - y0
        if bw <= 0 or bh <= 0:
            return np.zeros((0, 0, 2), np.float32), (x0, y0, x1, y1)
        cw, ch = -(-(bw - 1) // st) + 2, -(-(bh - 1) // st) + 2
        # outside every moved triangle the warp is the identity
        coarse = np.empty((ch, cw, 2), dtype=np.float32)
        identity_grid(x0, y0, st, coarse)
        covered = np.zeros((ch, cw), dtype=np.uint8)
        # the targets in coarse-grid units (the point i above is at i), the sources at full resolution
        scaled = np.empty((len(tgt) + len(fixed), 2))
        grid_points(tgt, fixed, x0 - 0.5, y0 - 0.5, float(st), scaled)
        triangle_inverse_map(remap.source, scaled, remap.triangles, 0, 0, coarse, covered)
        # both channels at once: cv2 resizes a 2-channel (x, y) map as it is
        fine = cv2.resize(coarse, (cw * st, ch * st), interpolation=cv2.INTER_LINEAR)
        return fine[st:st + bh, st:st + bw], (x0, y0, x1, y1)

    def _paint_face(self, texture: np.ndarray, shape: np.ndarray, x0: int, y0: int, out: np.ndarray,
                    covered: np.ndarray) -> None:
        """Paint the root-frame YIQ ``texture`` warped onto ``shape`` as RGB into ``out`` (in place).

        ``out`` (bh, bw, 3) float32 and ``covered`` (bh, bw) uint8 (zero on entry) are the frame's
        box whose top-left pixel is (``x0``, ``y0``); the face's pixels in the box are written and
        marked in ``covered``, the others left alone. Same as ``face_warp.warp(rec.reference_image(
        texture), shape, hw)`` pasted where it covers (the painted reference image is never built:
        the kernel reads the texture through the paint index).
        """
        # the kernel reads its arrays without bounds checks
        if texture.shape != (self._n_texture, 3):
            raise HierfaceError(f"the face texture must be ({self._n_texture}, 3), got {texture.shape}")
        if out.dtype != np.float32 or out.ndim != 3 or out.shape[2] != 3 or not out.flags.c_contiguous \
                or covered.shape != out.shape[:2] or covered.dtype != np.uint8 or not covered.flags.c_contiguous:
            raise HierfaceError("the face is painted into a C-contiguous (h, w, 3) float32 box with an (h, w) "
                                "uint8 coverage mask")
        if out.size:
            warp_texture_rgb(self.face_warp.source, np.ascontiguousarray(shape, dtype=np.float64),
                             self.face_warp.triangles, int(x0), int(y0),
                             np.ascontiguousarray(texture.T, dtype=np.float32), self._paint_index,
                             self._ref_hw[0], self._ref_hw[1], self._yiq_to_rgb, out, covered)

    def _face_shape(self, rec: Reconstruction, landmarks: np.ndarray | None, *,
                    data: _FrameData | None = None) -> np.ndarray:
        """The combined shape (root reference frame) moved into the output frame.

        ``data``: the background frame's kept data (for the alignment's background side).
        """
        if landmarks is None:
            return self.plain_pose.apply(rec.shape - self._ref_offset)
        # the rigid fit onto the background needs image-pixel units
        px = rec.shape if self._frame_scale == 1.0 else rec.shape / self._frame_scale
        if data is not None and data.finite:
            shape = self._aligned(px, data)
            if shape is not None:
                return shape
        R, t = align_to_background(px[: self.n_lm], self._root_landmarks(landmarks), points=self.align_points)
        return apply_rigid(px, R, t)

    def _aligned(self, shape: np.ndarray, data: _FrameData) -> np.ndarray | None:
        """``apply_rigid(shape, *align_to_background(shape[:n_lm], landmarks, points=align_points))``
        with the background side of the fit kept in ``data``: the same arithmetic, without the checks.

        None when ``shape`` is not what those functions take without complaint (not (P, 2) float64,
        not finite, too few alignment points): the caller then takes their checked path.
        """
        if shape.dtype != np.float64 or shape.ndim != 2 or shape.shape[1] != 2 or len(shape) < self.n_lm:
            return None
        syn = shape[: self.n_lm]
        if self._align_index is not None:
            if self._align_index.size < 2:
                return None
            syn = syn[self._align_index]
        bc = data.fit_centred
        if syn.shape != bc.shape:
            return None
        # fit_similarity(syn, background, scale=False) with the background's side kept
        ma = syn.mean(axis=0)
        _, R, t = fit_similarity_centred(ma, syn - ma, data.fit_mean, bc, scale=False)
        out = shape @ R.T + t  # apply_rigid
        if not all(map(math.isfinite, point_bounds(out, 0, len(out)))):
            return None  # a NaN or infinite point: the checked path says so
        return out

    def composite(self, rec: Reconstruction, background: np.ndarray, landmarks: np.ndarray | None,
                  *, index: int = -1) -> RenderedFrame:
        """One output frame from a reconstruction and a background frame (with its (68, 2) landmarks or None)."""
        h, w = background.shape[:2]
        if landmarks is None:
            shape = self._face_shape(rec, None)
            bg = np.array(background, dtype=np.uint8, copy=True)
        else:
            data = self._frame_data(index, self._root_landmarks(landmarks), (h, w))
            shape = self._face_shape(rec, landmarks, data=data)
            if self.warp_bg:
                bg = self._warp_frame(background, data, shape[: self.n_lm])
            else:
                bg = np.array(background, dtype=np.uint8, copy=True)
        x0, y0, x1, y1 = self.face_warp.bbox(shape, (h, w))
        if not (x1 > x0 and y1 > y0):
            return RenderedFrame(bg, np.zeros((h, w), dtype=bool), shape, rec, index)
        # the face's box with a 2-px margin, so the blend weights equal the full-frame ones
        cx0, cy0, cx1, cy1 = max(x0 - 2, 0), max(y0 - 2, 0), min(x1 + 2, w), min(y1 + 2, h)
        region = bg[cy0:cy1, cx0:cx1]  # a view: blended in place
        if self.rec.unsharp or self.band <= 0:
            face = region.astype(np.float32)  # the background where the face does not reach (the filter reads it)
        else:
            face = np.empty(region.shape, dtype=np.float32)  # the blend reads the painted pixels only
        covered = np.zeros(face.shape[:2], dtype=np.uint8)
        self._paint_face(rec.texture, shape, cx0, cy0, face, covered)
        m = covered.view(bool)
        if self.rec.unsharp:
            face = unsharp_mask(face, alpha=self.rec.unsharp_alpha)
        # (the box's 2-px margin is outside the face unless the frame edge cuts it: its corner decides at once)
        if self.band > 0 and not (m[0, 0] and m.all()):
            # blend_weights' distances, the weights and the blend in one pass
            dist = cv2.distanceTransform(covered, cv2.DIST_L2, BAND_DISTANCE)
            blend_face(region, face, dist, m, self.band)
        else:
            region[:] = paste(face, m, region, band=self.band)
        return RenderedFrame._with_box_mask(bg, (h, w), (cx0, cy0, cx1, cy1), m, shape, rec, index)

    # ------------------------------------------------------------------ streams

    def frames(self, params: Iterator[Mapping[str, np.ndarray | None]], *,
               photometric=None, prefetch: bool = True) -> Iterator[RenderedFrame]:
        """Render a stream of ``{node: c}`` frames (at the output rate).

        With ``prefetch`` the reconstruction (node decoding, merge, parent
        approximation: mostly matrix products that release the GIL) runs in a
        background thread a few frames ahead of the compositing (warps, blending).
        """
        # the root models are streamed from memory once per batch: 64 frames make their products ~25 % cheaper
        # than 32; the batches start at 8 frames and double, so compositing and encoding start ~60 ms sooner
        # (a background-decoding thread was tried: no faster on 2 cores)
        recs = self.rec.stream(params, photometric=photometric, batch=64, first_batch=8)
        if prefetch:
            recs = prefetched(recs, depth=96, name="hierface-reconstruct")
        for i, rec in enumerate(recs):
            yield self._output_frame(i, rec)

    def _output_frame(self, i: int, rec: Reconstruction) -> RenderedFrame:
        """Output frame ``i``: ``rec`` composited onto its background frame."""
        if self.background is None:
            return self.composite(rec, self.plain, None)
        k = int(np.floor(i * self.background_fps / self.fps + 1e-9))
        bgf = self.background[k]
        if bgf.landmarks is None:
            img = bgf.image
            if img.shape[:2] != (self.size[1], self.size[0]):
                img = np.broadcast_to(img[:1, :1], (self.size[1], self.size[0], 3))
            return self.composite(rec, np.asarray(img), None)
        return self.composite(rec, bgf.image, bgf.landmarks, index=bgf.index)

    def warm_up(self) -> None:
        """Render a few frames once and drop them: every node a little off its mean (so the look-up
        tables and the colour filter run), one at a time, then the same frame again (the paths of a
        frame that repeats the one before), then a batch.

        The compiled kernels load (from numba's disk cache) on their first call and the footage
        opens on its first frame: ~0.2-1.7 s that would otherwise delay the first real frame.
        Rendering afterwards gives the same frames (what is kept is per background frame and checked,
        or read-only).
        """
        sds = {n: np.asarray(self.model.node_model(n).appearance.std_, np.float64) for n in self.model.node_names}
        moved = [{n: 0.1 * (j + 1) * sd for n, sd in sds.items()} for j in range(3)]
        for frames, batch in (([moved[0], moved[0]], 1), (moved, 3)):
            for i, rec in enumerate(self.rec.stream(iter(frames), batch=batch)):
                self._output_frame(i, rec)


# ----------------------------------------------------------------------------- helpers


def prefetched(items: Iterator, *, depth: int = 16, name: str = "hierface-prefetch") -> Iterator:
    """Iterate ``items`` in a background thread, up to ``depth`` items ahead of the consumer.

    An exception in the producer is re-raised in the consumer at the point it
    happened; closing the returned generator early stops the producer.
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
    stop = threading.Event()
    done = object()

    def produce() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        q.put((True, item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put((True, done))
        except BaseException as exc:  # handed to the consumer
            q.put((False, exc))

    th = threading.Thread(target=produce, name=name, daemon=True)
    th.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is done:
                return
            yield item
    finally:
        stop.set()
        while th.is_alive():  # unblock a producer waiting on a full queue
            try:
                q.get_nowait()
            except queue.Empty:
                th.join(timeout=0.05)



@contextlib.contextmanager
def _switch_interval(seconds: float):
    """Python's GIL switch interval set to ``seconds`` for the block (restored after).

    The reconstruction, compositing and encoding threads hand the GIL to each other thousands of
    times a second; a 1-ms interval instead of the default 5 ms made ``render_video`` ~7 % faster
    (median of 5 runs, model1 animation, 2 cores) before the kernels took most of the Python work
    off those threads; since then 0.2, 1 and 5 ms measure the same.
    """
    old = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    try:
        yield
    finally:
        sys.setswitchinterval(old)


@contextlib.contextmanager
def _opencv_threads(n: int):
    """OpenCV's own thread pool limited to ``n`` threads for the block (restored after).

    ``render_video`` already runs three threads on what are usually few cores; OpenCV splitting each
    full-frame remap and resize across its pool as well only adds synchronisation (~10 % more CPU
    per frame on 2 cores).
    """
    old = cv2.getNumThreads()
    cv2.setNumThreads(int(n))
    try:
        yield
    finally:
        cv2.setNumThreads(old)


@contextlib.contextmanager
def _blas_threads(n: int):
    """The BLAS libraries' thread pools limited to ``n`` threads for the block (restored after).

    The reconstruction's matrix products run in one of ``render_video``'s three threads; with
    BLAS's default of a thread per core they fight the compositing and the encoder for the same
    cores (``hierface animate`` on 49.5 s of speech, 2 cores: 11.6-12.3 s with the default,
    8.8 s with one BLAS thread).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=int(n), user_api="blas"):
        yield


def prepare_tracks(model, tracks: Mapping[str, np.ndarray], *, rate: float, fps: float,
                   n_frames: int | None = None) -> tuple[dict[str, np.ndarray], int]:
    """Check per-node ``(T, k)`` tracks at ``rate`` and resample them to ``fps``; NaN rows become the mean (0).

    Returns the resampled tracks and the output frame count (``round(T * fps / rate)`` unless given).
    """
    from hierface.models.interpolate import resample_track

    if not tracks:
        raise HierfaceError("no parameter tracks given; pass {node: (T, k) array} for at least one node")
    lengths = set()
    out = {}
    for name, tr in tracks.items():
        model.spec.node(name)
        a = np.asarray(tr, dtype=np.float64)
        k = model.node_model(name).appearance.n_components
        if a.ndim != 2 or a.shape[1] != k:
            raise HierfaceError(f"track of node {name!r} must be (T, {k}), got shape {a.shape}")
        bad = ~np.all(np.isfinite(a), axis=1)
        if bad.any():
            log.warning("node %s: %d frame(s) without parameters are rendered at the node's mean", name, int(bad.sum()))
            a = a.copy()
            a[bad] = 0.0
        lengths.add(a.shape[0])
        out[name] = a
    if len(lengths) != 1:
        raise HierfaceError(f"the node tracks have different lengths {sorted(lengths)}; give every node the same "
                            "number of frames")
    T = lengths.pop()
    if T == 0:
        raise HierfaceError("the parameter tracks are empty")
    if n_frames is None:
        n_frames = max(1, int(round(T * float(fps) / float(rate))))
    if float(rate) != float(fps) or n_frames != T:
        out = {n: resample_track(a, src_rate=rate, dst_rate=fps, n_frames=n_frames) for n, a in out.items()}
    return out, int(n_frames)


def corpus_background(model, *, observation: str | None = None, mode: str = "loop",
                      corpus=None) -> tuple[BackgroundSequence, float]:
    """A :class:`BackgroundSequence` of a corpus observation's frames and landmarks (default: the first).

    Frames are decoded on demand in order (the source is read once per pass;
    looping re-reads it), so only one frame is held at a time. Returns the
    sequence and the corpus frame rate.
    """
    from hierface.corpus.store import Corpus

    if corpus is None:
        path = model.manifest.get("corpus", {}).get("path")
        if not path or not Path(path).is_dir():
            raise CorpusError(f"the corpus this model was trained on ({path}) is not available; put it back or "
                              "render with background='none'")
        corpus = Corpus(path)
    obs = corpus.observation(observation) if observation is not None else corpus.observations[0]
    lm = corpus.landmarks
    good = [i for i in range(obs.frame_start, obs.frame_stop) if np.all(np.isfinite(lm[i]))]
    if not good:
        raise CorpusError(f"observation {obs.name!r} has no landmarked frame to use as background")
    return BackgroundSequence(_CorpusFrames(corpus, good), mode=mode), corpus.fps


class _CorpusFrames:
    """Sequence view of corpus frames (with landmarks) that decodes sequentially.

    Footage of up to ``cache_frames`` frames (a sentence) is kept once decoded, so looping and
    ping-ponging do not decode again; longer footage keeps only the last frame (then a jump back,
    or playing backwards, re-opens the decoder).
    """

    def __init__(self, corpus, indices: list[int], *, cache_frames: int = 300) -> None:
        self.corpus = corpus
        self.indices = indices
        self._it = None
        self._next = None  # position the iterator will yield next
        self._last: tuple[int, tuple[np.ndarray, np.ndarray]] | None = None
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] | None = {} if len(indices) <= cache_frames else None

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int):
        if self._last is not None and self._last[0] == k:
            return self._last[1]
        if self._cache is not None and k in self._cache:
            return self._cache[k]
        g = self.indices[k]
        contiguous = self._it is not None and self._next is not None and self.indices[self._next - 1] < g and \
            g - self.indices[self._next - 1] < 16
        if not contiguous:
            self._it = self.corpus.iter_frames(g, self.indices[-1] + 1)
            cur = g
        else:
            cur = self.indices[self._next - 1] + 1
        frame = None
        while cur <= g:
            frame = next(self._it)
            cur += 1
        self._next = k + 1
        item = (frame, self.corpus.landmarks[g].astype(np.float64))
        self._last = (k, item)
        if self._cache is not None:
            self._cache[k] = item
        return item


def render_frames(model, tracks: Mapping[str, np.ndarray], *, rate: float = 50, fps: float = 50,
                  background: str | BackgroundSequence | None = "corpus", background_observation: str | None = None,
                  background_mode: str = "loop", background_fps: float | None = None,
                  n_frames: int | None = None, renderer: Renderer | None = None,
                  **options) -> Iterator[np.ndarray]:
    """Render per-node appearance tracks into (H, W, 3) uint8 RGB frames, one at a time.

    Parameters
    ----------
    model : HierarchicalModel
    tracks : mapping node -> (T, k) appearance parameters ``c`` at ``rate`` Hz
        Nodes left out stay at their mean.
    rate : parameter rate (Hz), keyword-only; default 50.
    fps : output frame rate; tracks are resampled when it differs from ``rate``.
    background : "corpus" (frames of ``background_observation`` of the model's
        corpus, default its first observation), "none" (a plain frame of the
        corpus frame size) or a :class:`BackgroundSequence`.
    background_mode : "loop" or "pingpong" for an animation longer than the footage.
    background_fps : rate of a given BackgroundSequence (default ``fps``; the corpus rate for "corpus").
    n_frames : output length (default ``round(T * fps / rate)``).
    renderer : a prepared :class:`Renderer` (then ``background`` and ``options`` are ignored).
    **options : passed to :class:`Renderer` / :class:`Reconstructor` (``parent_approximation``,
        ``unsharp``, ``lut_smoothing``, ``clamp_sd``, ``band``, ...).

    Yields
    ------
    (H, W, 3) uint8 RGB frames.
    """
    for f in render_stream(model, tracks, rate=rate, fps=fps, background=background,
                           background_observation=background_observation, background_mode=background_mode,
                           background_fps=background_fps, n_frames=n_frames, renderer=renderer, **options):
        yield f.image


def make_renderer(model, *, fps: float, background: str | BackgroundSequence | None = "corpus",
                  background_observation: str | None = None, background_mode: str = "loop",
                  background_fps: float | None = None, **options) -> Renderer:
    """A :class:`Renderer` for the ``background`` choice of :func:`render_frames`."""
    if background_mode not in ("loop", "pingpong", "once"):
        raise HierfaceError(f"background_mode must be loop or pingpong, got {background_mode!r}")
    if isinstance(background, BackgroundSequence):
        seq, bfps = background, (fps if background_fps is None else background_fps)
    elif background in (None, "none"):
        seq, bfps = None, fps
    elif background == "corpus":
        seq, bfps = corpus_background(model, observation=background_observation, mode=background_mode)
        if background_fps is not None:
            bfps = background_fps
    else:
        raise HierfaceError(f"background must be 'corpus', 'none' or a BackgroundSequence, got {background!r}")
    return Renderer(model, background=seq, fps=fps, background_fps=bfps, **options)


def render_stream(model, tracks: Mapping[str, np.ndarray], *, rate: float = 50, fps: float = 50,
                  background: str | BackgroundSequence | None = "corpus", background_observation: str | None = None,
                  background_mode: str = "loop", background_fps: float | None = None,
                  n_frames: int | None = None, renderer: Renderer | None = None, photometric=None,
                  **options) -> Iterator[RenderedFrame]:
    """Like :func:`render_frames` but yields :class:`RenderedFrame` (image, face mask, shape, reconstruction)."""
    tr, n = prepare_tracks(model, tracks, rate=rate, fps=fps, n_frames=n_frames)
    if renderer is None:
        renderer = make_renderer(model, fps=fps, background=background, background_observation=background_observation,
                                 background_mode=background_mode, background_fps=background_fps, **options)
    names = list(tr)
    params = ({name: tr[name][i] for name in names} for i in range(n))
    yield from renderer.frames(params, photometric=photometric)


def _encode_frames(model, tr, n, out_mp4, *, renderer, fps, audio, audio_rate, crf, preset, encoder_threads,
                   progress) -> tuple[int, tuple[int, int]]:
    """:func:`render_video`'s pipeline: render ``tr`` into ``out_mp4``, encoding in a second thread."""
    from hierface.io.encode import VideoWriter

    it = render_frames(model, tr, rate=fps, fps=fps, n_frames=n, renderer=renderer)
    if progress:
        from hierface.progress import progress_bar

        it = progress_bar(it, total=n, desc="render", unit="frame", leave=False)
    it = iter(it)
    try:
        first = next(it)
    except StopIteration:
        raise HierfaceError("nothing to render: the tracks give no output frame") from None
    size = (first.shape[1], first.shape[0])
    count = 0
    # encode in a second thread (PyAV/x264 release the GIL) while the next frames are rendered
    q: queue.Queue = queue.Queue(maxsize=_ENCODE_QUEUE)
    failure: list[BaseException] = []

    def writer(vw) -> None:
        try:
            while (frame := q.get()) is not None:
                vw.write(frame)
        except BaseException as exc:  # reported in the main thread
            failure.append(exc)
            while q.get() is not None:  # drain so the producer never blocks
                pass

    with VideoWriter(out_mp4, fps=fps, size=size, audio=audio, audio_rate=audio_rate, crf=crf, preset=preset,
                     threads=encoder_threads) as vw:
        th = threading.Thread(target=writer, args=(vw,), name="hierface-encode", daemon=True)
        th.start()
        try:
            q.put(first)
            count = 1
            for frame in it:
                if failure:
                    break
                q.put(frame)
                count += 1
        finally:
            q.put(None)
            th.join()
        if failure:
            raise failure[0]
    return count, size


def render_video(model, tracks: Mapping[str, np.ndarray], out_mp4: str | os.PathLike, *, rate: float = 50,
                 fps: float = 50, audio: np.ndarray | None = None, audio_rate: int | None = None,
                 background: str | BackgroundSequence | None = "corpus", background_observation: str | None = None,
                 background_mode: str = "loop", progress: bool = True, crf: int = 18, preset: str = "veryfast",
                 encoder_threads: int | None = 1, renderer: Renderer | None = None, **options) -> dict:
    """Render tracks straight into an MP4 (H.264, AAC audio when given), streaming.

    Parameters as :func:`render_frames` (a prepared ``renderer`` replaces ``background`` and ``options``);
    ``audio`` (N,) samples at ``audio_rate`` Hz are muxed in.
    ``crf`` and ``preset`` are x264's quality and speed settings (``"veryfast"``
    encodes ~2x faster than ``"medium"`` at 360x288 with a smaller file at the same crf).
    ``encoder_threads`` is x264's thread count (None: x264's default, ~1.5 per core). The default 1
    suits rendering: the renderer's own threads keep the other core busy, one x264 thread needs
    about a quarter less CPU per frame than several, and its output is the same on every run.
    A renderer it makes itself reconstructs the chroma at the video's resolution
    (``chroma_step=VIDEO_CHROMA_STEP`` unless ``options`` say otherwise).
    While it runs, BLAS and OpenCV keep to one thread each (process-wide; restored after): its own
    three threads already use the cores.

    Returns
    -------
    dict with ``path``, ``n_frames``, ``fps``, ``size`` (W, H).
    """
    tr, n = prepare_tracks(model, tracks, rate=rate, fps=fps)
    if renderer is None:
        options.setdefault("chroma_step", VIDEO_CHROMA_STEP)
        renderer = make_renderer(model, fps=fps, background=background, background_observation=background_observation,
                                 background_mode=background_mode, **options)
    # the renderer's threads (reconstruction, compositing, encoding) share the cores: one BLAS and one
    # OpenCV thread each, and a short GIL switch interval
    with contextlib.ExitStack() as limits:
        for ctx in (_switch_interval(0.001), _opencv_threads(1), _blas_threads(1)):
            limits.enter_context(ctx)
        count, size = _encode_frames(model, tr, n, out_mp4, renderer=renderer, fps=fps, audio=audio,
                                     audio_rate=audio_rate, crf=crf, preset=preset, encoder_threads=encoder_threads,
                                     progress=progress)
    log.info("wrote %s: %d frames at %g fps", out_mp4, count, fps)
    return {"path": str(out_mp4), "n_frames": count, "fps": fps, "size": size}
