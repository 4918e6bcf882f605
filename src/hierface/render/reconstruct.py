"""Reconstruction of a full face from per-node appearance parameters (thesis Sec. 9.1-9.3).

For one output frame, given ``{node: c}`` (luminance-appearance parameters):

1. **Node textures** (9.1). Each node's shape (model frame) and luminance come
   from its appearance model (eqs 4.26, 4.27), the luminance denormalised with
   the node's training-mean ``alpha``/``beta`` (or per-frame values given by the
   caller); a child's hue and saturation come from its colour look-up table
   (nearest training luminance, Sec. 4.7.1). A node that is absent or whose
   parameters are all zero keeps its mean (its luminance, hue and saturation
   PCA means). The root (a "dumb" node) always contributes its mean L, H, S.
2. **LUT flicker filter** (9.1 / 8.3). Over a sequence, each child's looked-up
   H and S vectors are smoothed over time with the inverse-local-s.d. Gaussian
   (:class:`StreamingInverseSD`): a 3-frame filter, so the reconstruction runs
   one frame behind its input.
3. **Top-down merge** (9.1.1). Starting from the root's mean shape-free L, H, S,
   every child's shape-free texture is warped onto its *mean* position in the
   root's reference frame, in :meth:`HierarchySpec.top_down` order (each child
   over its parent, grandchildren last). The warps are fixed, so each is a
   precomputed sparse bilinear operator (:class:`MergeOperator`).
4. **Combined shape** (9.1.1). ``x_final = x_bar + x_offset``: the root's mean
   landmarks plus, per landmark, the offset of the owning node's shape from
   its mean, rotated into the root frame (:func:`combine_shapes`). Where
   several nodes hold a landmark the higher ``precedence`` wins (ties: the
   node later in merge order); every node's ``anchors`` keep the mean face
   position.
5. **Parent approximation** (9.2, eqs 9.1-9.6). The merged L, H, S vectors are
   projected through the root's luminance/hue/saturation PCA models, the
   weights clamped to +-``clamp_sd`` s.d., and reconstructed.
6. **Image** (9.2 end, 9.3). The texture is painted in the root's reference
   frame and converted YIQ -> RGB; :mod:`hierface.render.renderer` warps it from
   the root mean shape onto the combined shape in the output frame and applies
   the optional unsharp mask (eq. 9.7) there. :meth:`Reconstructor.face_image`
   does the same inside the root's reference frame (for tests and figures).

Coordinates: every shape returned here is in the root node's *reference*
frame (pixels; the root's mean shape there is ``root.warp.reference``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from hierface.errors import HierfaceError, ModelFileError
from hierface.hierarchy.lut import colour_outlier_scores
from hierface.hierarchy.spec import HierarchySpec
from hierface.models.colour import YIQ_TO_RGB
from hierface.models.warp import PiecewiseAffineWarp
from hierface.render.batch_kernels import (interpolate_elements, inverse_sd_windows, merge_textures, nearest_keys,
                                           repeats_previous)

__all__ = [
    "Reconstructor",
    "Reconstruction",
    "ReconstructionSteps",
    "NodeOutput",
    "MergeOperator",
    "ChromaGrid",
    "StreamingInverseSD",
    "combine_shapes",
    "owned_landmarks",
    "shape_owners",
    "parent_approximation",
    "texture_to_rgb_image",
]

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- shapes


def shape_owners(spec: HierarchySpec) -> dict[int, str]:
    """Which node's shape gives each landmark of the combined shape (Sec. 9.1.1).

    Among the non-root nodes holding a landmark, the highest
    :attr:`NodeSpec.precedence` wins; on a tie the node later in
    :meth:`HierarchySpec.top_down` order (the deeper one, painted later) wins.
    Landmarks no child holds are absent (they stay at the mean face).
    """
    owners: dict[int, tuple[int, int, str]] = {}
    for order, node in enumerate(spec.top_down()):
        if node.parent is None:
            continue
        for lm in node.landmarks:
            key = (node.precedence, order)
            if lm not in owners or key > owners[lm][:2]:
                owners[lm] = (node.precedence, order, node.name)
    return {lm: v[2] for lm, v in owners.items()}


def combine_shapes(
    spec: HierarchySpec,
    mean_landmarks: np.ndarray,
    offsets: Mapping[str, np.ndarray],
) -> np.ndarray:
    """``x_final = x_bar + x_offset`` with precedence and anchors (Sec. 9.1.1, steps 1-4).

    Parameters
    ----------
    spec : HierarchySpec
    mean_landmarks : (68, 2) array
        The mean face's landmarks (root reference frame).
    offsets : mapping node name -> (n_landmarks_of_node, 2) array
        Each node's shape minus its mean shape, already in the root frame, for
        the node's *landmarks* (``NodeSpec.landmarks`` order; padding points
        are not part of the face shape). Missing nodes contribute no offset.

    Returns
    -------
    (68, 2) float64 combined landmarks. Landmarks owned by a node absent from
    ``offsets``, held by no child, or listed as an anchor by any node keep
    ``mean_landmarks``.
    """
    mean = np.asarray(mean_landmarks, dtype=np.float64)
    if mean.shape != (68, 2):
        raise ValueError(f"mean_landmarks must be (68, 2), got {mean.shape}")
    out = mean.copy()
    owned = owned_landmarks(spec)
    for name, off in offsets.items():
        node = spec.node(name)
        off = np.asarray(off, dtype=np.float64)
        if off.shape != (len(node.landmarks), 2):
            raise ValueError(f"offsets[{name!r}] must be ({len(node.landmarks)}, 2), got {off.shape}")
        js, lms = owned[name]
        out[lms] = mean[lms] + off[js]
    return out


def owned_landmarks(spec: HierarchySpec) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per child node, the landmarks its shape sets in the combined shape: (indices into the node's
    ``landmarks``, landmark numbers). A landmark is set by its owner (:func:`shape_owners`) unless
    some node lists it as an anchor (then it keeps the mean face's position)."""
    owners = shape_owners(spec)
    anchors = {a for n in spec.nodes for a in n.anchors}
    out = {}
    for node in spec.nodes:
        if node.parent is None:
            continue
        pairs = [(j, lm) for j, lm in enumerate(node.landmarks) if owners.get(lm) == node.name and lm not in anchors]
        out[node.name] = (np.array([j for j, _ in pairs], dtype=np.intp),
                          np.array([lm for _, lm in pairs], dtype=np.intp))
    return out


# ----------------------------------------------------------------------------- merge


class MergeOperator:
    """The fixed warp of a child's shape-free texture onto its mean position in the root frame.

    ``merged[rows] = matrix @ child_texture``: ``rows`` are the root texture
    elements covered by the child's triangulation placed at its mean points in
    the root frame (:meth:`HierarchicalModel.root_frame_points`), ``matrix`` the
    4-tap bilinear sample of the child's reference image (extended past its
    hull by the nearest texture element) at the corresponding child-frame point.

    Parameters
    ----------
    root_warp : the root's reference-frame warp.
    child_warp : the child's reference-frame warp.
    target : (P_child, 2) the child's mean points in the root reference frame.
    """

    def __init__(self, root_warp: PiecewiseAffineWarp, child_warp: PiecewiseAffineWarp, target: np.ndarray) -> None:
        target = np.asarray(target, dtype=np.float64)
        try:
            placed = PiecewiseAffineWarp(target, frame_shape=root_warp.frame_shape, triangles=child_warp.triangles)
        except ValueError as exc:
            raise ModelFileError(f"a child node does not cover any pixel of the root frame ({exc})") from None
        # root texture element of each root-frame pixel (-1 outside the root mask)
        root_of_pixel = np.full(root_warp.frame_shape[0] * root_warp.frame_shape[1], -1, dtype=np.intp)
        root_of_pixel[root_warp.pixel_index] = np.arange(root_warp.n_pixels)
        keep = root_of_pixel[placed.pixel_index] >= 0
        self.rows = root_of_pixel[placed.pixel_index[keep]]
        bary = placed.pixel_bary[keep]
        verts = child_warp.triangles[placed.pixel_triangle[keep]]
        src = np.einsum("nk,nkd->nd", bary, child_warp.reference[verts])  # child reference (x, y)
        ch, cw = child_warp.frame_shape
        x = np.clip(src[:, 0], 0.0, cw - 1.0)
        y = np.clip(src[:, 1], 0.0, ch - 1.0)
        x0 = np.minimum(np.floor(x).astype(np.intp), max(cw - 2, 0))
        y0 = np.minimum(np.floor(y).astype(np.intp), max(ch - 2, 0))
        fx, fy = x - x0, y - y0
        # texture element nearest to every child-frame pixel (the paint(fill=None) extension)
        nearest = child_warp.nearest_element
        taps = [(y0, x0, (1 - fx) * (1 - fy)), (y0, x0 + 1, fx * (1 - fy)),
                (y0 + 1, x0, (1 - fx) * fy), (y0 + 1, x0 + 1, fx * fy)]
        n = self.rows.size
        r = np.concatenate([np.arange(n)] * 4)
        c = np.concatenate([nearest[np.minimum(yy, ch - 1) * cw + np.minimum(xx, cw - 1)] for yy, xx, _ in taps])
        w = np.concatenate([ww for _, _, ww in taps])
        self.matrix = sp.csr_matrix((w, (r, c)), shape=(n, child_warp.n_pixels))
        self.matrix.sum_duplicates()

    @property
    def n_rows(self) -> int:
        return int(self.rows.size)

    def apply(self, merged: np.ndarray, child_texture: np.ndarray) -> None:
        """Paint ``child_texture`` ((n_child,) or (n_child, C)) over ``merged`` in place."""
        merged[self.rows] = self.matrix @ np.asarray(child_texture, dtype=np.float64)


# ----------------------------------------------------------------------------- coarse chroma


class ChromaGrid:
    """The root's texture elements on a grid every ``step`` reference pixels, and the bilinear weights
    that spread values on them back to every element.

    The parent approximation's hue and saturation (eq. 9.4 through the root's hundreds of modes)
    can be reconstructed on these few elements alone and interpolated: the video is encoded as
    yuv420p (and JPEG as 4:2:0), which keeps the chroma at half resolution in each direction anyway.
    Element ``e`` at reference pixel (x, y) takes the grid pixels ``(x - x mod step, y - y mod
    step)``, one step right and one down, with the bilinear weights; a grid pixel outside the mask
    stands for its nearest texture element (as :meth:`PiecewiseAffineWarp.paint` extends a
    texture past its hull), and one past the frame edge gets no weight. Elements on the grid keep
    their own value.

    Parameters
    ----------
    warp : the root's reference-frame warp.
    step : grid spacing in reference pixels (>= 2).

    Attributes
    ----------
    elements : (m,) the texture elements values are needed on (m ~ n / step^2, plus a few at the
        mask's edge).
    taps : (n, 4) int32 index into ``elements`` of each element's four grid neighbours.
    weights : (n, 4) float32 their bilinear weights (summing to 1).
    """

    def __init__(self, warp: PiecewiseAffineWarp, step: int) -> None:
        step = int(step)
        if step < 2:
            raise HierfaceError(f"the chroma grid step must be >= 2, got {step}")
        self.step = step
        h, w = warp.frame_shape
        pix = np.asarray(warp.pixel_index, dtype=np.intp)
        x, y = pix % w, pix // w
        gx, gy = x - x % step, y - y % step
        fx, fy = (x - gx) / step, (y - gy) / step
        gx1, gy1 = gx + step, gy + step
        fx = np.where(gx1 < w, fx, 0.0)  # (past the frame edge: the tap gets no weight)
        fy = np.where(gy1 < h, fy, 0.0)
        gx1, gy1 = np.minimum(gx1, w - 1), np.minimum(gy1, h - 1)
        nearest = warp.nearest_element
        corners = [(gy, gx, (1 - fx) * (1 - fy)), (gy, gx1, fx * (1 - fy)), (gy1, gx, (1 - fx) * fy),
                   (gy1, gx1, fx * fy)]
        tap_elements = np.stack([nearest[yy * w + xx] for yy, xx, _ in corners], axis=1)  # (n, 4)
        weights = np.stack([ww for _, _, ww in corners], axis=1)
        # a tap without weight reads the first corner (whose weight is never 0), so it adds no element
        tap_elements = np.where(weights > 0, tap_elements, tap_elements[:, :1])
        self.elements, inverse = np.unique(tap_elements, return_inverse=True)
        self.taps = np.ascontiguousarray(inverse.reshape(tap_elements.shape), dtype=np.int32)
        self.weights = np.ascontiguousarray(weights, dtype=np.float32)

    @property
    def n_elements(self) -> int:
        return int(self.elements.size)

    def spread(self, sub: np.ndarray, out: np.ndarray) -> None:
        """Values ``sub`` (B, m) float32 on :attr:`elements` spread to every element, into ``out`` (B, n) float32."""
        sub = np.ascontiguousarray(sub, dtype=np.float32)
        if sub.ndim != 2 or sub.shape[1] != self.n_elements or out.shape != (sub.shape[0], len(self.taps)) \
                or out.dtype != np.float32 or out.strides[1] != 4:  # (the kernel reads without bounds checks)
            raise ValueError(f"spread takes (B, {self.n_elements}) values into a (B, {len(self.taps)}) float32 "
                             f"array with contiguous rows, got {sub.shape} and {out.shape}")
        interpolate_elements(sub, self.taps, self.weights, out)


# ----------------------------------------------------------------------------- parent approximation


def parent_approximation(merged: np.ndarray, pcas, *, clamp_sd: float | None = 2.0) -> tuple[np.ndarray, list[np.ndarray]]:
    """Eqs 9.1-9.6: project each channel of ``merged`` (n, 3) through its PCA model, clamp, reconstruct.

    Parameters
    ----------
    merged : (n_pixels, 3) YIQ texture (shape-free, root frame).
    pcas : three :class:`~hierface.models.pca.PCAModel` (luminance, hue, saturation).
    clamp_sd : +- limit in standard deviations (thesis: 2); None = no clamp.

    Returns
    -------
    texture : (n_pixels, 3) float64, the approximated texture.
    params : the three clamped weight vectors ``b_l, b_h, b_s``.
    """
    out = np.empty(merged.shape, dtype=np.float64)
    params = []
    for ch, pca in enumerate(pcas):
        b = pca.project(merged[:, ch])
        if clamp_sd is not None:
            b = pca.clamp(b, clamp_sd)
        out[:, ch] = pca.reconstruct(b)
        params.append(b)
    return out, params


def texture_to_rgb_image(warp: PiecewiseAffineWarp, texture: np.ndarray) -> np.ndarray:
    """(n_pixels, 3) YIQ texture (Y in [0, 1]) -> (H_ref, W_ref, 3) float32 RGB in 0..255, extended past the hull."""
    img = warp.paint(np.asarray(texture, dtype=np.float32), fill=None, dtype=np.float32)
    rgb = img @ (YIQ_TO_RGB.T * 255.0).astype(np.float32)
    return rgb


# ----------------------------------------------------------------------------- temporal filter


class StreamingInverseSD:
    """The Sec. 8.3 inverse-local-s.d. Gaussian, applied frame by frame with one frame of look-ahead.

    :func:`hierface.synthesis.smoothing.inverse_sd_gaussian` normalises the
    local (3-frame) s.d. by its minimum and maximum over the whole track. A
    stream does not know those, so here they are the running minimum and
    maximum over the frames seen so far (per element), unless a fixed
    ``normalisation=(lo, span)`` is given (then the result equals the batch
    filter with the same normalisation; with the batch filter's own global
    ``lo``/``span`` it equals the batch filter exactly).

    Use :meth:`push` with each new vector; it returns the filtered vector of
    the *previous* frame (None for the first push); :meth:`flush` returns the
    last one.
    """

    def __init__(self, *, normalisation: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self._buf: list[np.ndarray] = []  # up to 3 frames: t-1, t, t+1
        self._fixed = normalisation
        self._lo: np.ndarray | None = None
        self._hi: np.ndarray | None = None
        self._t = 0  # index of the next frame to emit

    @staticmethod
    def _sd(frames: list[np.ndarray]) -> np.ndarray:
        return np.std(np.stack(frames), axis=0)

    def _emit(self, window: list[np.ndarray], centre: int) -> np.ndarray:
        x = window[centre]
        if all(v is x or np.array_equal(v, x) for v in window):
            # a constant window (a node held still, e.g. at its mean): s.d. 0, the output is x itself
            if self._fixed is None:
                self._lo = np.zeros_like(x) if self._lo is None else np.minimum(self._lo, 0.0)
                self._hi = np.zeros_like(x) if self._hi is None else np.maximum(self._hi, 0.0)
            return x.astype(np.float64, copy=True)
        sd = self._sd(window)
        if self._fixed is not None:
            lo, span = (np.asarray(a, dtype=np.float64) for a in self._fixed)
        else:
            self._lo = sd.copy() if self._lo is None else np.minimum(self._lo, sd)
            self._hi = sd.copy() if self._hi is None else np.maximum(self._hi, sd)
            lo, span = self._lo, self._hi - self._lo
        with np.errstate(invalid="ignore", divide="ignore"):
            norm = np.where(span > 0, (sd - lo) / np.where(span > 0, span, 1.0), 0.0)
        sigma = 1.0 - norm
        num = x.astype(np.float64).copy()
        den = np.ones_like(num)
        for j, v in enumerate(window):
            if j == centre:
                continue
            with np.errstate(divide="ignore", over="ignore", under="ignore"):
                w = np.where(sigma > 0, np.exp(-1.0 / (2.0 * np.maximum(sigma, 1e-300) ** 2)), 0.0)
            num += w * v
            den += w
        return num / den

    def _filter_full(self, S: np.ndarray) -> np.ndarray:
        """Filtered full windows of the (m + 2, d) frames ``S``: (m, d), the running s.d. range updated."""
        S = np.ascontiguousarray(S, dtype=np.float64)
        d = S.shape[1]
        out = np.empty((S.shape[0] - 2, d))
        if self._fixed is not None:
            lo, span = (np.array(np.broadcast_to(np.asarray(a, dtype=np.float64), (d,))) for a in self._fixed)
            inverse_sd_windows(S, lo, span, True, lo, span, out)  # lo and span are only read
        else:
            if self._lo is None:
                self._lo, self._hi = np.full(d, np.inf), np.full(d, -np.inf)
            inverse_sd_windows(S, self._lo, self._hi, False, self._lo, self._hi, out)
        return out

    def push(self, x: np.ndarray) -> np.ndarray | None:
        """Add the next frame's vector; return the filtered previous frame (None on the first call)."""
        self._buf.append(np.asarray(x, dtype=np.float64))
        if len(self._buf) == 1:
            return None
        if len(self._buf) == 2:  # first frame: window (0, 1), truncated
            out = self._emit(self._buf, 0)
        else:
            out = self._filter_full(np.stack(self._buf))[0]
            self._buf.pop(0)
        self._t += 1
        return out

    def push_batch(self, X: np.ndarray) -> np.ndarray:
        """:meth:`push` every row of ``X`` (m, d) in turn; returns the filtered frames emitted, (k, d).

        k = m, or m - 1 on the first call (a stream runs one frame behind). The
        full 3-frame windows are filtered together (same arithmetic as :meth:`push`).
        """
        X = np.asarray(X, dtype=np.float64)
        outs = []
        i = 0
        while i < len(X) and len(self._buf) < 2:  # the first frames: truncated windows, one at a time
            o = self.push(X[i])
            i += 1
            if o is not None:
                outs.append(o[None])
        if i < len(X):
            # the buffer is [previous, pending]: windows centred on the pending frame and the new ones
            S = np.concatenate([np.stack(self._buf), X[i:]])
            outs.append(self._filter_full(S))
            self._buf = [S[-2], S[-1]]
            self._t += len(S) - 2
        return np.concatenate(outs) if len(outs) > 1 else outs[0] if outs else np.empty((0,) + X.shape[1:])

    def flush(self) -> np.ndarray | None:
        """Filtered last frame (window truncated at the end); None if nothing is pending."""
        if not self._buf:
            return None
        if len(self._buf) == 1:  # a one-frame stream
            out = self._buf[0].copy()
        else:
            out = self._emit(self._buf[-2:], 1)
        self._buf = []
        return out


# ----------------------------------------------------------------------------- reconstruction


def _reuse_index(rows: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
    """For each row of ``rows`` (B, ...), the row to take its result from: itself, or the last earlier row
    it equals when it equals its predecessor (``B`` stands for ``previous``, the last row of the batch before).
    """
    B = rows.shape[0]
    if B == 0:
        return np.zeros(0, dtype=np.intp)
    flat = rows.reshape(B, -1)
    same = np.zeros(B, dtype=bool)
    prev = flat[0] if previous is None else np.asarray(previous, dtype=flat.dtype).reshape(-1)
    if prev.shape != flat.shape[1:]:  # (a previous row of another size never repeats)
        prev, previous = flat[0], None
    repeats_previous(flat, prev, previous is not None, same)
    src = np.where(same, -1, np.arange(B))
    src = np.maximum.accumulate(src)  # -1 before the first fresh row: the previous batch's last row
    return np.where(src < 0, B, src)


def _gather_rows(fresh_rows: np.ndarray, src: np.ndarray, last: np.ndarray | None, compute) -> np.ndarray:
    """Rows ``compute(fresh)`` for the fresh rows of a batch, the others copied per ``src`` (see :func:`_reuse_index`).

    ``last`` is the previous batch's last row (index ``B`` in ``src``).
    """
    B = src.shape[0]
    if fresh_rows.size == B:
        return compute(fresh_rows)
    if fresh_rows.size == 0:
        return np.broadcast_to(last, (B,) + last.shape)
    fresh_vals = compute(fresh_rows)
    out = np.empty((B + 1,) + fresh_vals.shape[1:], dtype=fresh_vals.dtype)
    if last is not None:
        out[B] = last
    out[fresh_rows] = fresh_vals
    return out[src]


def _parameter_rows(node: str, t: int, cs: list) -> np.ndarray:
    """The frames' parameter vectors of ``node`` stacked (len(cs), t) float64, or a clear error."""
    try:
        C = np.array(cs, dtype=np.float64)
    except (TypeError, ValueError):  # ragged, or not numbers: find the first bad one
        C = None
    if C is None or C.shape != (len(cs), t):
        for c in cs:
            shape = np.shape(c)
            if shape != (t,):
                raise HierfaceError(f"node {node!r} takes {t} appearance parameters, got shape {shape}; "
                                    "use parameters from this model")
        raise HierfaceError(f"node {node!r}: the parameters are not numbers")
    if not np.all(np.isfinite(C)):
        raise HierfaceError(f"node {node!r}: the parameters contain NaN or infinite values")
    return C


class _NodeLinear:
    """A node's appearance decoding and LUT key as small precomputed linear maps of ``c``.

    ``shape = x_bar + c A_x`` and ``g = g_bar + c A_g`` (eqs 4.26, 4.27 folded
    through the combined model), luminance ``l = alpha g + beta``, and the LUT
    key ``b_l = L^T (l - l_bar) = alpha (u + c G) + beta v - w``: every product
    is with a (t, .) matrix, t = the node's few appearance parameters.
    """

    def __init__(self, node, lut, exclude: np.ndarray | None = None) -> None:
        app = node.appearance
        kx = app.n_shape_
        Q = app.Q_  # (kx + kg, t): b = c @ Q.T
        self.n_params = int(app.n_components)
        self.Ax = (Q[:kx].T / app.r_) @ app.shape_pca_.components_[:kx]  # (t, 2P)
        self.x_bar = app.shape_pca_.mean_
        kg = app.n_texture_
        self.Ag = Q[kx:kx + kg].T @ app.texture_pca_.components_[:kg]  # (t, n)
        self.g_bar = app.texture_pca_.mean_
        self.alpha = float(node.glm.default_alpha)
        self.beta = float(node.glm.default_beta)
        self.mean_colour = node.colour()
        self.lut = lut
        if lut is not None:
            L = node.luminance.components_  # (k, n)
            self.G = self.Ag @ L.T  # (t, k)
            self.u = L @ self.g_bar
            self.v = L.sum(axis=1)
            self.w = L @ node.luminance.mean_
            k64 = np.asarray(lut.keys, dtype=np.float64)
            self.key_sq = lut.key_sq.copy()  # (rows with an outlier colour are set to inf below)
            if exclude is not None and exclude.any() and not exclude.all():
                self.key_sq[exclude] = np.inf  # never the nearest match
            # b_l . key_j is affine in c: fold the keys through G once (a (rows, t) matrix, t << k);
            # a query shorter than the keys is zero-padded, a longer one cut (ColourLUT.nearest)
            m = min(k64.shape[1], self.G.shape[1])
            km = k64[:, :m]
            # (the largest product of start-up, rows x k x t: in float32, as the keys are stored and P is used)
            G32 = np.ascontiguousarray(self.G[:, :m], dtype=np.float32)
            self.KG = np.ascontiguousarray(G32 @ np.asarray(lut.keys, dtype=np.float32)[:, :m].T)  # (t, rows)
            self.ku, self.kv, self.kw = km @ self.u[:m], km @ self.v[:m], km @ self.w[:m]
            self._base = self.key_sq + 2.0 * self.kw
            self._kv2 = 2.0 * self.kv

    def decode(self, C: np.ndarray, alpha: np.ndarray, beta: np.ndarray):
        """(B, t) parameters -> shapes (B, P, 2), luminances (B, n), LUT rows (B,) or None."""
        shapes = (self.x_bar + C @ self.Ax).reshape(len(C), -1, 2)
        g = self.g_bar + C @ self.Ag
        lum = alpha[:, None] * g + beta[:, None]
        if self.lut is None:
            return shapes, lum, None
        # = ColourLUT.match(lum): an appearance-model luminance is not in the luminance PCA
        # subspace, so it is matched on its b_l alone
        # (b_l = alpha (u + c G) + beta v - w, and d2_j = |key_j|^2 - 2 b_l . key_j + const)
        # d2 = |key|^2 + 2 w - 2 alpha (u' + c KG) - 2 beta v', row by row (each row stays in cache)
        P = C.astype(np.float32) @ self.KG
        rows = np.empty(len(C), dtype=np.intp)
        nearest_keys(P, self.ku, self._base, self._kv2, np.ascontiguousarray(alpha, dtype=np.float64),
                     np.ascontiguousarray(beta, dtype=np.float64), rows)  # (row by row, in cache)
        return shapes, lum, rows


class _LuminanceFold:
    """The parent approximation's luminance terms of one painter region, folded through its node's model.

    On region ``r`` (owned by child ``n``) the merged luminance is ``S l`` (``S`` the rows of
    ``n``'s merge operator that land on ``r``) with ``l = alpha (g_bar + c A_g) + beta`` the node's
    appearance-model luminance, or its mean luminance ``l_m``. The region's share of the
    projection (eq. 9.1) ``C_r (S l - mean_r)`` and of the reconstruction (eq. 9.4) are therefore
    affine in ``(alpha c, alpha, beta)``: with ``G = C_r S A_g^T`` (k, t) and ``W = G^T C`` (t, n),

        b_r   = alpha (c G^T + g1) + beta g2 - g3        (mean node: b_mean)
        rec_r = alpha (c W + w1) + beta w2 - w3          (mean node: rec_mean)

    i.e. ``x G_s`` and ``x W_s`` with the coefficients ``x = [alpha c, alpha, beta, 1, 0]`` of a
    moving frame or ``[0, ..., 0, 1]`` of a frame at the mean (:meth:`coefficients`) and the
    stacked maps ``G_s = [G^T; g1; g2; -g3; b_mean]`` (t + 4, k), ``W_s = [W; w1; w2; -w3;
    rec_mean]`` (t + 4, n). A frame costs (t + 4) x n multiply-adds per node (t = the node's few
    appearance parameters) instead of k x n for the whole texture (k = the root's hundreds of modes).
    """

    def __init__(self, mean: np.ndarray, comps: np.ndarray, idx: np.ndarray, merge_op: MergeOperator,
                 lin: _NodeLinear, node_mean_l: np.ndarray, n_root: int) -> None:
        where = np.full(n_root, -1, dtype=np.intp)
        where[merge_op.rows] = np.arange(merge_op.n_rows)
        S = merge_op.matrix[where[idx]]  # (|r|, n_node)
        Cr = comps[:, idx].astype(np.float64)  # (k, |r|)
        g3 = Cr @ mean[idx].astype(np.float64)
        b_mean = Cr @ (S @ node_mean_l) - g3  # the node at its mean
        G = Cr @ (S @ lin.Ag.T)  # (k, t)
        g1, g2 = Cr @ (S @ lin.g_bar), Cr @ (S @ np.ones(S.shape[1]))
        self.n_params = int(G.shape[1])
        self.Gs = np.vstack([G.T, g1, g2, -g3, b_mean])  # (t + 4, k) float64
        # the reconstruction's rows, each the projection's row through the (float32) basis
        self.Ws = np.ascontiguousarray(self.Gs.astype(np.float32) @ comps)  # (t + 4, n)

    @staticmethod
    def coefficients(C: np.ndarray, alpha: np.ndarray, beta: np.ndarray, live: np.ndarray) -> np.ndarray:
        """(B, t + 4) coefficients of the stacked maps for frames with parameters ``C`` (B, t)."""
        B, t = C.shape
        x = np.zeros((B, t + 4))
        li = np.flatnonzero(live)
        x[li, :t] = alpha[li, None] * C[li]
        x[li, t] = alpha[li]
        x[li, t + 1] = beta[li]
        x[li, t + 2] = 1.0
        x[~live, t + 3] = 1.0
        return x


@dataclass
class NodeOutput:
    """One node's outputs for one frame, before merging.

    Attributes
    ----------
    shape : (P, 2) model-frame shape.
    texture : (n_pixels, 3) YIQ shape-free texture (H and S from the LUT, possibly smoothed).
    lut_row : look-up table row used (-1: none, the node's mean colour).
    at_mean : whether the node was absent / all-zero.
    luminance : where ``texture[:, 0]`` came from, when the reconstructor made it: ``(c, alpha,
        beta)`` (the appearance-model luminance ``alpha (g_bar + c A_g) + beta``), or ``(None, None,
        None)`` (the node's mean luminance). The parent approximation then works from these
        parameters instead of the texture (the same result, faster). None (the default, e.g. a
        hand-made output or one whose luminance was changed): the texture is used as it is.
    """

    shape: np.ndarray
    texture: np.ndarray
    lut_row: int = -1
    at_mean: bool = False
    luminance: tuple | None = None


@dataclass
class _NodeFrames:
    """One child's outputs for a batch of B frames, as arrays (the stream's working form of :class:`NodeOutput`).

    ``shapes`` (B, P, 2), luminance ``lum`` (B, n_node) and hue, saturation ``hs`` (B, n_node, 2)
    (a frame's YIQ texture is the two side by side: :meth:`output`), ``rows`` (B,) LUT rows (-1: mean colour),
    ``live`` (B,) False for a node at its mean, and the luminance's source ``C`` (B, t), ``alpha``,
    ``beta`` (B,) (see ``NodeOutput.luminance``; ``known`` False when it is not known). The
    channels are kept apart so the colour filter and the merge read them without copies.
    """

    shapes: np.ndarray
    lum: np.ndarray
    hs: np.ndarray
    rows: np.ndarray
    live: np.ndarray
    C: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    known: bool = True

    def __len__(self) -> int:
        return len(self.live)

    def take(self, sl: slice) -> "_NodeFrames":
        return _NodeFrames(self.shapes[sl], self.lum[sl], self.hs[sl], self.rows[sl], self.live[sl], self.C[sl],
                           self.alpha[sl], self.beta[sl], self.known)

    @staticmethod
    def concat(a: "_NodeFrames", b: "_NodeFrames") -> "_NodeFrames":
        if not len(a):
            return b
        return _NodeFrames(*(np.concatenate([x, y]) for x, y in zip(
            (a.shapes, a.lum, a.hs, a.rows, a.live, a.C, a.alpha, a.beta),
            (b.shapes, b.lum, b.hs, b.rows, b.live, b.C, b.alpha, b.beta))), a.known and b.known)

    def with_colour(self, hs: np.ndarray) -> "_NodeFrames":
        """These frames with their hue and saturation replaced by ``hs`` (B, n_node * 2), e.g. filtered."""
        return _NodeFrames(self.shapes, self.lum, hs.reshape(len(self), self.lum.shape[1], 2), self.rows, self.live,
                           self.C, self.alpha, self.beta, self.known)

    def output(self, i: int) -> NodeOutput:
        lum = (self.C[i], float(self.alpha[i]), float(self.beta[i])) if self.live[i] else (None, None, None)
        texture = np.concatenate([self.lum[i, :, None], self.hs[i]], axis=1)
        return NodeOutput(self.shapes[i], texture, int(self.rows[i]), not bool(self.live[i]),
                          lum if self.known else None)

    @staticmethod
    def from_outputs(outs: list[NodeOutput], n_params: int) -> "_NodeFrames":
        B = len(outs)
        C = np.zeros((B, n_params))
        alpha = np.zeros(B)
        beta = np.zeros(B)
        live = np.array([not o.at_mean for o in outs], dtype=bool)
        known = all(o.luminance is not None for o in outs)
        if known:
            for i, o in enumerate(outs):
                c, a, be = o.luminance
                live[i] = c is not None
                if c is not None:
                    C[i], alpha[i], beta[i] = c, a, be
        texture = np.stack([o.texture for o in outs]).astype(np.float64, copy=False)
        return _NodeFrames(np.stack([o.shape for o in outs]), np.ascontiguousarray(texture[:, :, 0]),
                           np.ascontiguousarray(texture[:, :, 1:]),
                           np.array([o.lut_row for o in outs], dtype=np.intp), live, C, alpha, beta, known)


@dataclass
class Reconstruction:
    """One reconstructed frame (root reference frame).

    Attributes
    ----------
    landmarks : (68, 2) combined shape ``x_final`` (landmarks).
    shape : (P_root, 2) the root's points of ``x_final`` (landmarks then padding): the warp target.
    merged : (n_root_pixels, 3) float32 YIQ merged texture before parent approximation.
    texture : (n_root_pixels, 3) YIQ texture after parent approximation (= ``merged`` when it is off).
    approx_params : clamped ``b_l, b_h, b_s`` of the parent approximation (None when off).
    lut_rows : node -> LUT row used.
    """

    landmarks: np.ndarray
    shape: np.ndarray
    merged: np.ndarray
    texture: np.ndarray
    approx_params: list[np.ndarray] | None = None
    lut_rows: dict[str, int] = field(default_factory=dict)


class Reconstructor:
    """Per-node appearance parameters -> full-face texture and shape (Sec. 9.1-9.2).

    Parameters
    ----------
    model : HierarchicalModel
    parent_approximation : bool, keyword-only
        Apply Sec. 9.2 (default on).
    clamp_sd : float, keyword-only
        Parent-approximation weight limit in s.d. (thesis: 2).
    unsharp : bool or None, keyword-only
        Unsharp mask (Sec. 9.3) in the final images; None = the hierarchy's
        default (``spec.unsharp_mask``, ``spec.unsharp_alpha``).
    unsharp_alpha : float or None, keyword-only
        Override the spec's alpha.
    lut_smoothing : bool, keyword-only
        Temporal inverse-s.d. filter on the children's looked-up H, S in
        :meth:`stream` (default on).
    lut_outlier_sd : float or None, keyword-only
        Look-up-table rows whose training hue or saturation lies beyond this
        many s.d. on any mode of the node's hue/saturation PCA are never
        matched (default 6; ``None`` keeps every row). A few GRID frames carry a
        colour cast (mouth rows with mean hue 0.26 against 0.16, ~7 s.d. out);
        a nearest-luminance match on one tints a single frame orange.
    chroma_step : int, keyword-only
        With the parent approximation, reconstruct the hue and saturation (eq. 9.4) on the root's
        texture elements every ``chroma_step`` reference pixels only and interpolate them bilinearly
        to the others (:class:`ChromaGrid`; 2 costs about a quarter of the full product). For video
        that is encoded with half-resolution chroma (yuv420p, 4:2:0 JPEG) the difference is below
        what the encoder keeps (docs/render.md). Default 1: every element. The luminance, the
        projections and ``approx_params`` are unchanged.

    Examples
    --------
    >>> rec = Reconstructor(model)                                 # doctest: +SKIP
    >>> r = rec.frame({"mouth": c_mouth})                          # one frame, no smoothing
    >>> for r in rec.stream(({"mouth": c} for c in track)): ...    # a sequence, smoothed
    """

    def __init__(self, model, *, parent_approximation: bool = True, clamp_sd: float = 2.0,
                 unsharp: bool | None = None, unsharp_alpha: float | None = None,
                 lut_smoothing: bool = True, lut_outlier_sd: float | None = 6.0, chroma_step: int = 1) -> None:
        if clamp_sd <= 0:
            raise HierfaceError(f"clamp_sd must be positive (the thesis uses 2), got {clamp_sd}")
        if int(chroma_step) < 1:
            raise HierfaceError(f"chroma_step must be >= 1 (1: every texture element), got {chroma_step}")
        self.model = model
        self.spec: HierarchySpec = model.spec
        self.parent_approximation = bool(parent_approximation)
        self.clamp_sd = float(clamp_sd)
        self.unsharp = bool(self.spec.unsharp_mask) if unsharp is None else bool(unsharp)
        self.unsharp_alpha = float(self.spec.unsharp_alpha if unsharp_alpha is None else unsharp_alpha)
        self.lut_smoothing = bool(lut_smoothing)
        self.lut_outlier_sd = None if lut_outlier_sd is None else float(lut_outlier_sd)
        self.root_name = self.spec.root.name
        self.root = model.node_model(self.root_name)
        self.order = [n.name for n in self.spec.top_down() if n.parent is not None]
        self.nodes = {n: model.node_model(n) for n in self.order}
        self.luts = {}
        for n in self.order:
            try:
                self.luts[n] = model.lut(n)
            except ModelFileError:
                log.warning("node %s has no colour look-up table; its mean hue and saturation are used", n)
        self.mean_landmarks = model.root_mean_landmarks()
        if not np.all(np.isfinite(self.mean_landmarks[list(self.spec.root.landmarks)])):
            raise ModelFileError("the root's mean landmarks are not finite; retrain the model")
        # per child: linear part of model frame -> root frame, and the fixed merge warp
        self.to_root: dict[str, np.ndarray] = {}
        self.merge_ops: dict[str, MergeOperator] = {}
        for n in self.order:
            self.to_root[n] = model.model_to_root(n).matrix
            self.merge_ops[n] = MergeOperator(self.root.warp, self.nodes[n].warp, model.root_frame_points(n))
        self.root_mean_texture = self.root.colour()  # (n, 3) mean L, H, S
        self.root_pcas = (self.root.luminance, self.root.hue, self.root.saturation)
        # float32 copies for the parent approximation (batched products)
        self._pa = [(p.mean_.astype(np.float32), np.ascontiguousarray(p.components_, dtype=np.float32),
                     (self.clamp_sd * p.std_).astype(np.float32)) for p in self.root_pcas]
        self._region_owner, self._regions = self._painter_regions()
        self.chroma_step = int(chroma_step)
        self.chroma_grid = ChromaGrid(self.root.warp, self.chroma_step) \
            if self.chroma_step > 1 and self.parent_approximation else None
        # the hue and saturation means and bases on the grid's elements (the reconstruction's products)
        self._pa_grid = {} if self.chroma_grid is None else {
            ch: (self._pa[ch][0][self.chroma_grid.elements],
                 np.ascontiguousarray(self._pa[ch][1][:, self.chroma_grid.elements])) for ch in (1, 2)}
        self._owned = owned_landmarks(self.spec)
        self._lum_stack: list | None = None  # the regions' luminance folds (built on first use)
        # parent-approximation state carried from one batch to the next (see _approximate)
        self._last_region: dict[int, tuple[np.ndarray, list[np.ndarray]]] = {}  # region -> (values, terms)
        self._last_weights: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # channel -> (weights, texture)
        self._columns: dict[tuple[int, int], np.ndarray] = {}  # (region, channel) -> kept column block
        self._columns_seen: set[tuple[int, int]] = set()
        self._lin = {n: _NodeLinear(self.nodes[n], self.luts.get(n), self._colour_outliers(n)) for n in self.order}
        self._names_checked: set[str] = set()  # node names of the parameters already checked against the spec

    # ------------------------------------------------------------------ stage 1: nodes

    def node_outputs_batch(self, params: list[Mapping[str, np.ndarray | None]], *,
                           photometric: list[Mapping[str, tuple[float, float]] | None] | None = None,
                           ) -> list[dict[str, NodeOutput]]:
        """:meth:`node_outputs` of several frames at once (the decoding and LUT products are batched)."""
        frames = self._decode(params, photometric)
        return [{n: frames[n].output(i) for n in self.order} for i in range(len(params))]

    def _decode(self, params: list[Mapping[str, np.ndarray | None]],
                photometric: list[Mapping[str, tuple[float, float]] | None] | None = None) -> dict[str, _NodeFrames]:
        """Every child's shapes, L, H, S and LUT rows for a batch of frames (Sec. 9.1), as arrays."""
        B = len(params)
        for p in params:
            for k in p:
                if k not in self._names_checked:
                    self.spec.node(k)  # raises on a name the hierarchy does not have
                    self._names_checked.add(k)
            if self.root_name in p and p[self.root_name] is not None and np.any(p[self.root_name]):
                log.debug("the root node %s is a driven node: its own parameters are not used", self.root_name)
        out: dict[str, _NodeFrames] = {}
        for n in self.order:
            lin = self._lin[n]
            t = lin.n_params
            C = np.zeros((B, t))
            live = np.zeros(B, dtype=bool)
            alpha = np.full(B, lin.alpha)
            beta = np.full(B, lin.beta)
            given = [(i, c) for i, c in enumerate(p.get(n) for p in params) if c is not None]
            if given:
                at = np.fromiter((i for i, _ in given), dtype=np.intp, count=len(given))
                cs = _parameter_rows(n, t, [c for _, c in given])
                C[at] = cs
                live[at] = cs.any(axis=1)
                if photometric is not None:
                    for i in at:
                        ph = (photometric[i] or {}).get(n)
                        if ph is not None:
                            alpha[i] = lin.alpha if ph[0] is None else ph[0]
                            beta[i] = lin.beta if ph[1] is None else ph[1]
            node = self.nodes[n]
            shapes = np.broadcast_to(node.mean_shape, (B,) + node.mean_shape.shape).copy()
            mean = lin.mean_colour
            lum = np.empty((B, mean.shape[0]))
            hs = np.empty((B, mean.shape[0], 2))
            rows = np.full(B, -1, dtype=np.intp)
            idx = np.flatnonzero(live)
            with_table = lin.lut is not None
            lum[~live] = mean[:, 0]  # a node at its mean: the mean L, H, S
            hs[~live if with_table else slice(None)] = mean[:, 1:]  # (without a table: the mean H, S always)
            if idx.size:
                sh, lums, lut_rows = lin.decode(C[idx], alpha[idx], beta[idx])
                shapes[idx] = sh
                lum[idx] = lums
                if with_table:
                    rows[idx] = lut_rows
                    hs[idx] = self.luts[n].rows(lut_rows)
            out[n] = _NodeFrames(shapes, lum, hs, rows, live, C, alpha, beta)
        return out

    def _colour_outliers(self, name: str) -> np.ndarray | None:
        """Rows of node ``name``'s LUT whose training colour is an outlier (see ``lut_outlier_sd``)."""
        lut = self.luts.get(name)
        if lut is None or self.lut_outlier_sd is None:
            return None
        z = lut.colour_z
        if z is None:  # a table written before the scores were stored with it: compute them (slow)
            node = self.nodes[name]
            params = self.model.params(name)
            frames = np.asarray(lut.frames)
            z = colour_outlier_scores(params["b_h"][frames], params["b_s"][frames], node.hue.std_,
                                      node.saturation.std_)
        bad = z > self.lut_outlier_sd
        if bad.any():
            log.info("%s: %d of %d look-up rows have an outlier colour (> %g s.d.) and are not matched",
                     name, int(bad.sum()), len(bad), self.lut_outlier_sd)
        return bad

    def node_output(self, name: str, c: np.ndarray | None, *, alpha: float | None = None,
                    beta: float | None = None) -> NodeOutput:
        """Shape and L, H, S of one child node (Sec. 9.1); ``c`` None or all zero -> the node's mean."""
        if name not in self.nodes:
            self.spec.node(name)
            raise HierfaceError(f"{name!r} is the root; it has no outputs of its own")
        return self.node_outputs_batch([{name: c}], photometric=[{name: (alpha, beta)}])[0][name]

    def node_outputs(self, params: Mapping[str, np.ndarray | None], *,
                     photometric: Mapping[str, tuple[float, float]] | None = None) -> dict[str, NodeOutput]:
        """:meth:`node_output` of every child; unknown node names raise, the root's entry is ignored."""
        return self.node_outputs_batch([params], photometric=[photometric])[0]

    # ------------------------------------------------------------------ stage 2: merge

    def merge(self, outputs: Mapping[str, NodeOutput]) -> np.ndarray:
        """Top-down merge of the children's shape-free textures over the root's mean texture (Sec. 9.1.1)."""
        return self._merge_batch({n: o.texture[None] for n, o in outputs.items() if n in self.merge_ops}, 1)[0]

    def _merge_batch(self, textures: Mapping[str, np.ndarray | tuple[np.ndarray, np.ndarray]], B: int) -> np.ndarray:
        """(B, n, 3) float32 :meth:`merge` of ``textures[node]``: (B, n_node, 3) YIQ, or its luminance
        (B, n_node) and hue, saturation (B, n_node, 2) as a pair; nodes left out are not painted."""
        merged = np.empty((B,) + self.root_mean_texture.shape, dtype=np.float32)
        merged[:] = self.root_mean_texture
        for n in self.order:
            tex = textures.get(n)
            if tex is None:
                continue
            op = self.merge_ops[n]
            m = op.matrix
            if isinstance(tex, tuple):
                lum, hs = (np.ascontiguousarray(a, dtype=np.float64) for a in tex)
            else:
                tex = np.asarray(tex)
                lum, hs = (np.ascontiguousarray(a, dtype=np.float64) for a in (tex[..., 0], tex[..., 1:]))
            if lum.shape != (B, m.shape[1]) or hs.shape != (B, m.shape[1], 2):  # (read without bounds checks)
                raise HierfaceError(f"node {n!r}: its texture must be ({m.shape[1]}, 3) per frame, "
                                    f"got {np.shape(tex)[1:] if not isinstance(tex, tuple) else (lum.shape, hs.shape)}")
            merge_textures(m.indptr, m.indices, m.data, op.rows, lum, hs, merged)
        return merged

    def combined_shape(self, outputs: Mapping[str, NodeOutput]) -> tuple[np.ndarray, np.ndarray]:
        """(68, 2) combined landmarks and the root's (P_root, 2) points of them (root reference frame)."""
        lm, shape = self._combined_shapes({n: o.shape[None] for n, o in outputs.items()}, 1)
        return lm[0], shape[0]

    def _combined_shapes(self, shapes: Mapping[str, np.ndarray], B: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`combined_shape` of B frames from ``shapes[node]`` (B, P, 2): (B, 68, 2) and (B, P_root, 2).

        Each node's offset from its mean shape is rotated into the root frame and added to the mean
        face at the landmarks it sets (:func:`combine_shapes`'s rule, :func:`owned_landmarks`).
        """
        lm = np.empty((B, 68, 2))
        lm[:] = self.mean_landmarks
        for n, sh in shapes.items():
            js, lms = self._owned[n]
            if js.size:
                d = sh[:, js] - self.nodes[n].mean_shape[js]
                lm[:, lms] = self.mean_landmarks[lms] + d @ self.to_root[n].T
        delta = np.nan_to_num(lm - self.mean_landmarks)  # landmarks the root lacks stay NaN: no offset
        return lm, self.root.warp.reference + self.spec.root.points(delta)

    def assemble(self, outputs: Mapping[str, NodeOutput]) -> Reconstruction:
        """Merge, combine shapes and (optionally) parent-approximate a frame's node outputs."""
        return self.assemble_batch([outputs])[0]

    def assemble_batch(self, outputs: list[Mapping[str, NodeOutput]]) -> list[Reconstruction]:
        """:meth:`assemble` of several frames (the parent approximation is one matrix product per channel)."""
        if all(set(o) >= set(self.order) for o in outputs):
            frames = {n: _NodeFrames.from_outputs([o[n] for o in outputs], self._lin[n].n_params) for n in self.order}
            return self._assemble_frames(frames)
        # frames that leave nodes out: those are not painted and keep the mean face's shape
        merged = np.stack([self.merge(o) for o in outputs])  # (B, n, 3)
        shapes = [self.combined_shape(o) for o in outputs]
        if self.parent_approximation:
            tex, params = self._approximate(merged)
        else:
            tex, params = merged, None
        return [Reconstruction(lm, shape, merged[i], tex[i], None if params is None else [p[i] for p in params],
                               {n: o.lut_row for n, o in outputs[i].items()})
                for i, ((lm, shape), o) in enumerate(zip(shapes, outputs))]

    def _assemble_frames(self, frames: Mapping[str, _NodeFrames]) -> list[Reconstruction]:
        """:meth:`assemble_batch` of every child's outputs for a batch of frames, as arrays."""
        B = len(frames[self.order[0]])
        merged = self._merge_batch({n: (f.lum, f.hs) for n, f in frames.items()}, B)
        lms, shapes = self._combined_shapes({n: f.shapes for n, f in frames.items()}, B)
        if self.parent_approximation:
            lum = {n: (f.C, f.alpha, f.beta, f.live) for n, f in frames.items()} \
                if all(f.known for f in frames.values()) else None
            tex, params = self._approximate(merged, lum)
        else:
            tex, params = merged, None
        return [Reconstruction(lms[i], shapes[i], merged[i], tex[i],
                               None if params is None else [p[i] for p in params],
                               {n: int(f.rows[i]) for n, f in frames.items()})
                for i in range(B)]

    def _painter_regions(self) -> tuple[list[str | None], list[np.ndarray]]:
        """Root texture elements grouped by the node painted last on them (the root's own first).

        The merge order and the merge warps are fixed, so every element of the
        merged texture always comes from the same node (or the root's mean).
        Returns the owner of each region (a child's name, None for the root) and its elements.
        """
        owner = np.full(self.root.n_pixels, -1, dtype=np.intp)
        for k, n in enumerate(self.order):
            owner[self.merge_ops[n].rows] = k
        owners, regions = [], []
        for k in range(-1, len(self.order)):
            idx = np.flatnonzero(owner == k)
            if idx.size:
                owners.append(None if k < 0 else self.order[k])
                regions.append(idx)
        return owners, regions

    def _region_columns(self, r: int, ch: int) -> np.ndarray:
        """(|region|, k) root components of painter region ``r``, channel ``ch``: gathered on each use,
        kept once a region has changed twice (a moving node; static regions are projected once)."""
        key = (r, ch)
        if key in self._columns:
            return self._columns[key]
        out = np.ascontiguousarray(self._pa[ch][1][:, self._regions[r]].T)
        if key in self._columns_seen:
            self._columns[key] = out
        self._columns_seen.add(key)
        return out

    def _approximate(self, merged: np.ndarray,
                     luminance: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None = None,
                     ) -> tuple[np.ndarray, list[np.ndarray]]:
        """:func:`parent_approximation` of (B, n, 3) textures with the root's models, in float32.

        The projection ``b = (m - mean) C^T`` is a sum over the painter regions
        (:meth:`_painter_regions`); a region whose merged values equal the
        previous frame's (a node held still: eyes open, lower face at its mean)
        reuses its term, and a frame whose clamped weights equal the previous
        frame's reuses its reconstruction. Given ``luminance`` (every child's
        (C, alpha, beta, live) arrays: where its luminance came from, see
        ``NodeOutput.luminance``), the luminance channel is computed from the
        nodes' parameters (:class:`_LuminanceFold`) and the clamp's corrections.
        Same result as one full product, up to float32 rounding.

        Returns the (B, n, 3) float32 textures (a view of one channel-major (3, B, n) array, so each
        frame's ``texture.T`` is contiguous) and the three (B, k) float64 clamped weights.
        """
        B = merged.shape[0]
        folded = luminance is not None
        channels = (1, 2) if folded else (0, 1, 2)
        m32 = np.asarray(merged, dtype=np.float32)
        b = [np.zeros((B, comps.shape[0]), dtype=np.float32) for _, comps, _ in self._pa]
        for r, idx in enumerate(self._regions):
            vals = np.take(m32, idx, axis=1)  # (C-contiguous, unlike m32[:, idx, :]; and ~3x faster)
            last = self._last_region.get(r)  # (values, per-channel terms) of the last frame computed
            if last is not None and any(last[1][ch] is None for ch in channels):
                last = None  # the luminance was folded last time: no term to reuse
            src = _reuse_index(vals, None if last is None else last[0])
            fresh = np.flatnonzero(src == np.arange(B))
            terms = [None, None, None]
            for ch in channels:
                mean = self._pa[ch][0]

                def project(rows, ch=ch, mean=mean):
                    x = vals[rows, :, ch] if rows.size < B else vals[:, :, ch]
                    return (x - mean[idx]) @ self._region_columns(r, ch)
                t = _gather_rows(fresh, src, None if last is None else last[1][ch], project)
                b[ch] += t
                terms[ch] = t[-1].copy()
            self._last_region[r] = (vals[-1].copy(), terms)
        out = np.empty((3, B, merged.shape[1]), dtype=np.float32)
        params = [None, None, None]
        if folded:
            params[0] = self._approximate_luminance(luminance, out[0])
        for ch in channels:
            mean, comps, lim = self._pa[ch]
            bc = b[ch]
            np.clip(bc, -lim, lim, out=bc)
            last = self._last_weights.get(ch)
            src = _reuse_index(bc, None if last is None else last[0])
            fresh = np.flatnonzero(src == np.arange(B))
            grid = self.chroma_grid if ch > 0 else None
            if grid is not None:  # hue and saturation on the coarse grid, spread to every element
                mean_g, comps_g = self._pa_grid[ch]

                def reconstruct(rows, comps=comps_g, mean=mean_g, bc=bc, grid=grid):
                    sub = bc[rows] @ comps if rows.size < B else bc @ comps
                    sub += mean
                    full = np.empty((len(rows), grid.taps.shape[0]), dtype=np.float32)
                    grid.spread(sub, full)
                    return full
                if fresh.size == B:
                    sub = bc @ comps_g
                    sub += mean_g
                    grid.spread(sub, out[ch])
                else:
                    out[ch] = _gather_rows(fresh, src, None if last is None else last[1], reconstruct)
            elif fresh.size == B:
                np.matmul(bc, comps, out=out[ch])
                out[ch] += mean
            else:
                def reconstruct(rows, comps=comps, mean=mean, bc=bc):
                    return mean + bc[rows] @ comps
                out[ch] = _gather_rows(fresh, src, None if last is None else last[1], reconstruct)
            self._last_weights[ch] = (bc[-1].copy(), out[ch, -1].copy())
            params[ch] = bc.astype(np.float64)
        return out.transpose(1, 2, 0), params

    def _fold(self, r: int) -> _LuminanceFold:
        """Painter region ``r``'s :class:`_LuminanceFold`."""
        mean, comps, _ = self._pa[0]
        owner = self._region_owner[r]
        lin = self._lin[owner]
        return _LuminanceFold(mean, comps, self._regions[r], self.merge_ops[owner], lin, lin.mean_colour[:, 0],
                              self.root.n_pixels)

    def prepare(self) -> None:
        """Build now the operators :meth:`stream` otherwise builds on first use: every child region's
        luminance fold and its hue and saturation basis columns (a renderer calls this once, at
        start-up; the columns are ~2 x 800 x 4 bytes per child texture element, 55 MB on model1)."""
        if self.parent_approximation:
            self._luminance_stack()
            for r, owner in enumerate(self._region_owner):
                if owner is not None:
                    for ch in (1, 2):  # (the luminance is folded: its columns are used only off the stream)
                        self._columns_seen.add((r, ch))
                        self._region_columns(r, ch)

    def _luminance_stack(self) -> list[tuple[str, _LuminanceFold]]:
        """Every child region's (owner, :class:`_LuminanceFold`), built on first use."""
        if self._lum_stack is None:
            self._lum_stack = [(owner, self._fold(r)) for r, owner in enumerate(self._region_owner) if owner is not None]
        return self._lum_stack

    def _approximate_luminance(self, luminance: Mapping[str, tuple[np.ndarray, ...]], out: np.ndarray) -> np.ndarray:
        """The luminance channel of :meth:`_approximate` from the nodes' parameters, into ``out`` (B, n).

        ``mean + sum_r rec_r`` (:class:`_LuminanceFold`: one product per moving node, a constant per
        node at its mean) is the unclamped reconstruction; the weights ``b = sum_r b_r`` are clamped
        and only the clamped modes' corrections are added. The root's own region holds the root
        mean, which contributes nothing. When the moving nodes' parameters and the clamped modes
        together outnumber the root's modes (many nodes moving, many weights clamped), the
        reconstruction ``mean + clamp(b) C`` (eq. 9.4) is cheaper and is used instead: the same
        result up to float32 rounding. Returns the clamped (B, k) weights.
        """
        mean, comps, lim = self._pa[0]
        k = comps.shape[0]
        B = out.shape[0]
        base_b = np.zeros(k)
        base = mean.copy()
        b = np.zeros((B, k))
        moving = []
        for owner, fold in self._luminance_stack():
            C, alpha, beta, live = luminance[owner][:4]
            if not live.any():  # the node at its mean all batch: a constant
                base_b += fold.Gs[-1]
                base += fold.Ws[-1]
                continue
            x = _LuminanceFold.coefficients(C, alpha, beta, live)
            b += x @ fold.Gs
            moving.append((x, fold))
        b += base_b
        clamped = np.clip(b, -lim, lim)
        excess = clamped - b
        J = np.flatnonzero(np.any(excess != 0, axis=0))
        if sum(x.shape[1] for x, _ in moving) + J.size >= k:
            np.matmul(clamped.astype(np.float32), comps, out=out)
            out += mean
            return clamped
        out[:] = base
        for x, fold in moving:
            out += x.astype(np.float32) @ fold.Ws
        if J.size:
            out += excess[:, J].astype(np.float32) @ comps[J]
        return clamped

    # ------------------------------------------------------------------ frames and streams

    def frame(self, params: Mapping[str, np.ndarray | None], *,
              photometric: Mapping[str, tuple[float, float]] | None = None) -> Reconstruction:
        """Reconstruct one frame on its own (no temporal filtering)."""
        return self.assemble(self.node_outputs(params, photometric=photometric))

    def stream(self, frames: Iterable[Mapping[str, np.ndarray | None]], *,
               photometric: Iterable[Mapping[str, tuple[float, float]] | None] | None = None,
               batch: int = 16, first_batch: int | None = None) -> Iterator[Reconstruction]:
        """Reconstruct a sequence of ``{node: c}`` frames, yielding one :class:`Reconstruction` per frame.

        Frames are read ``batch`` at a time and go through every step as arrays
        (batched matrix products; memory stays a few frames). With
        ``lut_smoothing`` the children's H and S are filtered over time (Sec. 8.3),
        which needs one frame of look-ahead. With ``first_batch`` the batches start at that size and
        double up to ``batch`` (the first frames come out sooner; the result is the same).
        """
        if batch < 1 or (first_batch is not None and first_batch < 1):
            raise ValueError("batch and first_batch must be >= 1")
        size = batch if first_batch is None else min(int(first_batch), batch)
        photo = iter(photometric) if photometric is not None else None
        steps = self.steps()
        chunk: list = []
        pchunk: list = []
        for p in frames:
            chunk.append(p)
            pchunk.append(next(photo) if photo else None)
            if len(chunk) == size:
                yield from steps.push(chunk, pchunk)
                chunk, pchunk = [], []
                size = min(2 * size, batch)
        if chunk:
            yield from steps.push(chunk, pchunk)
        yield from steps.flush()

    def steps(self) -> "ReconstructionSteps":
        """A :class:`ReconstructionSteps`: :meth:`stream` for a caller that decides each batch itself."""
        return ReconstructionSteps(self)

    # ------------------------------------------------------------------ images in the reference frame

    def reference_image(self, texture: np.ndarray) -> np.ndarray:
        """(H_ref, W_ref, 3) float32 RGB 0..255 of a root-frame YIQ texture (mean shape, extended past the hull)."""
        return texture_to_rgb_image(self.root.warp, texture)

    def face_image(self, rec: Reconstruction, *, texture: str = "texture") -> tuple[np.ndarray, np.ndarray]:
        """The face at its combined shape, drawn in the root's reference frame: ((H, W, 3) uint8, (H, W) mask).

        ``texture`` picks ``"texture"`` (final) or ``"merged"`` (before parent
        approximation). The unsharp mask is applied when enabled.
        """
        from hierface.render.postprocess import unsharp_mask

        tex = getattr(rec, texture)
        img = self.reference_image(tex)
        out, mask = self.root.warp.render(img, rec.shape, self.root.warp.frame_shape)
        if self.unsharp:
            out = unsharp_mask(out, alpha=self.unsharp_alpha)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8), mask

    @property
    def n_children(self) -> int:
        return len(self.order)


class ReconstructionSteps:
    """One sequence of frames reconstructed in batches the caller chooses (:meth:`Reconstructor.steps`).

    :meth:`Reconstructor.stream` reads its frames from an iterator ``batch`` at a time, so a batch
    waits until it is full. A live stream cannot wait that way: it decides, frame by frame, whether
    to reconstruct what it has now or to hold it for the next frame's audio. ``push`` takes a batch of
    any size (>= 1) and returns the frames reconstructed so far, oldest first; ``flush`` the ones the
    look-up-table filter still holds (it needs one frame of look-ahead; without ``lut_smoothing``
    every pushed frame comes straight back). The frames are those of :meth:`Reconstructor.stream` for
    any batching (the filter's and the parent approximation's state carries from one batch to the
    next), up to float32 rounding: BLAS blocks its products by batch size.
    """

    def __init__(self, rec: Reconstructor) -> None:
        self.rec = rec
        self._filters = {n: StreamingInverseSD() for n in rec.order} if rec.lut_smoothing else None
        self._pending: dict[str, _NodeFrames] | None = None  # decoded, not yet filtered and assembled

    def push(self, frames: list[Mapping[str, np.ndarray | None]],
             photometric: list[Mapping[str, tuple[float, float]] | None] | None = None) -> list[Reconstruction]:
        """Reconstruct ``frames`` (``{node: c}`` each) as one batch; returns the frames now ready."""
        if not frames:
            return []
        rec = self.rec
        new = rec._decode(list(frames), photometric)
        pending = self._pending
        pending = new if pending is None else {n: _NodeFrames.concat(pending[n], new[n]) for n in rec.order}
        if self._filters is None:
            self._pending = None
            return rec._assemble_frames(pending)
        ready = {}
        for n in rec.order:
            f = new[n]
            hs = self._filters[n].push_batch(f.hs.reshape(len(f), -1))
            k = len(hs)
            ready[n] = pending[n].take(slice(0, k)).with_colour(hs)
            pending[n] = pending[n].take(slice(k, None))
        self._pending = pending
        return rec._assemble_frames(ready) if k else []

    def flush(self) -> list[Reconstruction]:
        """The frames still held by the look-up-table filter (the end of the sequence)."""
        pending, self._pending = self._pending, None
        if self._filters is None or pending is None or not len(pending[self.rec.order[0]]):
            return []
        return self.rec._assemble_frames({n: pending[n].with_colour(self._filters[n].flush()) for n in self.rec.order})
