"""Compiled (numba) kernels of the reconstruction stream (:meth:`Reconstructor.stream`).

Steps of every batch of frames, each one pass over its arrays instead of a
dozen numpy temporaries:

* :func:`nearest_keys` — each frame's nearest look-up-table row from the
  folded key distances (:class:`~hierface.render.reconstruct._NodeLinear`);
* :func:`repeats_previous` — which frames of a batch repeat the frame before
  (so their results are copied, not recomputed);

* :func:`inverse_sd_windows` — the Sec. 8.3 inverse-local-s.d. Gaussian on
  full 3-frame windows, with the running per-element minimum and maximum of
  the local s.d. (:class:`~hierface.render.reconstruct.StreamingInverseSD`);
* :func:`merge_textures` — the top-down merge of the children's shape-free
  textures into the root frame through their fixed sparse bilinear warps
  (:class:`~hierface.render.reconstruct.MergeOperator`), written straight into
  a float32 batch;
* :func:`interpolate_elements` — hue and saturation reconstructed on a coarse
  grid of texture elements spread bilinearly to every element
  (:class:`~hierface.render.reconstruct.ChromaGrid`).

All release the GIL (``nogil``) and are cached on disk after their first
compilation. They read their arrays without bounds checks: the callers pass
the shapes documented.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["interpolate_elements", "inverse_sd_windows", "merge_textures", "nearest_keys", "repeats_previous"]


@njit(cache=True, nogil=True)
def nearest_keys(P, ku, base, kv2, alpha, beta, rows):
    """``rows[i] = argmin_j ((ku[j] + P[i, j]) (-2 alpha[i]) + base[j] - beta[i] kv2[j])``.

    The same float64 operations in the same order as the numpy expression
    (``P`` float32 is widened first), and ``np.argmin``'s ties: the first
    minimum, or the first NaN.

    Parameters
    ----------
    P : (B, R) float32; ku, base, kv2 : (R,) float64; alpha, beta : (B,) float64.
    rows : (B,) intp, written.
    """
    R = P.shape[1]
    d = np.empty(R)
    for i in range(P.shape[0]):
        m = -2.0 * alpha[i]
        b = beta[i]
        for j in range(R):  # (vectorised: element-wise, no reordering)
            d[j] = (ku[j] + np.float64(P[i, j])) * m + base[j] - b * kv2[j]
        best = d[0]
        arg = 0
        if best == best:
            for j in range(1, R):
                v = d[j]
                if v < best:
                    best = v
                    arg = j
                elif v != v:  # NaN: np.argmin's answer
                    arg = j
                    break
        rows[i] = arg


@njit(cache=True, nogil=True)
def repeats_previous(rows, previous, has_previous, same):
    """``same[i]``: row ``i`` of ``rows`` (B, d) equals row ``i - 1`` (row 0: ``previous`` (d,) when
    ``has_previous``). Element-wise ``==``, so a NaN never repeats; each comparison stops at its
    first difference."""
    B = rows.shape[0]
    d = rows.shape[1]
    for i in range(B):
        if i == 0 and not has_previous:
            same[0] = False
            continue
        eq = True
        for j in range(d):
            if i == 0:
                if rows[0, j] != previous[j]:
                    eq = False
                    break
            elif rows[i, j] != rows[i - 1, j]:
                eq = False
                break
        same[i] = eq


@njit(cache=True, nogil=True)
def inverse_sd_windows(S, lo, hi, fixed, fixed_lo, fixed_span, out):
    """Filter the full windows of ``S``: ``out[t]`` from ``(S[t], S[t + 1], S[t + 2])``, centred on ``S[t + 1]``.

    Per element: the local s.d. ``sd`` of the three values (population s.d.,
    as ``np.std``); unless ``fixed``, the running ``lo = min(lo, sd)`` and
    ``hi = max(hi, sd)`` (updated in place, frame after frame) give the
    normalisation ``(lo, hi - lo)``, else ``(fixed_lo, fixed_span)``;
    ``sigma = 1 - (sd - lo) / span`` (``0`` normalised s.d. when ``span <= 0``)
    and the 3-tap Gaussian ``w = exp(-1 / (2 sigma^2))`` (0 when ``sigma <= 0``)
    gives ``(x + w p + w n) / (1 + 2 w)``. An element equal in all three
    frames has s.d. 0 and comes out unchanged.

    Parameters
    ----------
    S : (m + 2, d) float64 frames in order.
    lo, hi : (d,) float64 running minimum / maximum s.d. so far (+inf / -inf before the first).
    fixed : bool, use ``fixed_lo`` and ``fixed_span`` instead of the running values.
    fixed_lo, fixed_span : (d,) float64 (any (d,) arrays when not ``fixed``).
    out : (m, d) float64, written.
    """
    m = S.shape[0] - 2
    d = S.shape[1]
    for t in range(m):
        for j in range(d):
            p = S[t, j]
            x = S[t + 1, j]
            q = S[t + 2, j]
            const = p == x and q == x
            if const:
                sd = 0.0
            else:
                mu = (p + x + q) / 3.0
                sd = math.sqrt(((p - mu) ** 2 + (x - mu) ** 2 + (q - mu) ** 2) / 3.0)
            if fixed:
                low = fixed_lo[j]
                span = fixed_span[j]
            else:
                if sd < lo[j]:
                    lo[j] = sd
                if sd > hi[j]:
                    hi[j] = sd
                low = lo[j]
                span = hi[j] - low
            if const:
                out[t, j] = x
                continue
            sigma = 1.0 - ((sd - low) / span if span > 0.0 else 0.0)
            w = math.exp(-1.0 / (2.0 * sigma * sigma)) if sigma > 0.0 else 0.0
            out[t, j] = (x + w * p + w * q) / (1.0 + w + w)


@njit(cache=True, nogil=True)
def merge_textures(indptr, indices, weights, rows, lum, hs, merged):
    """``merged[b, rows[r], c] = sum_k weights[k] texture[b, indices[k], c]`` over ``k`` in row ``r`` of a CSR matrix,
    with the child texture's channels given as luminance ``lum`` (c = 0) and hue, saturation ``hs`` (c = 1, 2).

    Parameters
    ----------
    indptr, indices, weights : the CSR arrays of the (n_rows, n_node) merge matrix (float64 weights).
    rows : (n_rows,) root texture element of each matrix row.
    lum : (B, n_node) float64 child luminance; hs : (B, n_node, 2) float64 child hue and saturation.
    merged : (B, n_root, 3) float32, the rows written (others left alone).
    """
    B = lum.shape[0]
    for b in range(B):
        for r in range(rows.shape[0]):
            v0 = 0.0
            v1 = 0.0
            v2 = 0.0
            for k in range(indptr[r], indptr[r + 1]):
                e = indices[k]
                wk = weights[k]
                v0 += wk * lum[b, e]
                v1 += wk * hs[b, e, 0]
                v2 += wk * hs[b, e, 1]
            o = rows[r]
            merged[b, o, 0] = v0
            merged[b, o, 1] = v1
            merged[b, o, 2] = v2


@njit(cache=True, nogil=True)
def interpolate_elements(sub, taps, weights, out):
    """``out[b, e] = sum_j weights[e, j] sub[b, taps[e, j]]``: a batch of values on a coarse set of
    texture elements spread to every element (:class:`~hierface.render.reconstruct.ChromaGrid`).

    Parameters
    ----------
    sub : (B, m) float32 values on the coarse elements.
    taps : (n, 4) int32 coarse element of each tap (< m); weights : (n, 4) float32.
    out : (B, n) float32, written (it may be a strided view of a larger array: rows are contiguous).
    """
    n = taps.shape[0]
    for b in range(sub.shape[0]):
        s = sub[b]
        o = out[b]
        for e in range(n):
            o[e] = (weights[e, 0] * s[taps[e, 0]] + weights[e, 1] * s[taps[e, 1]]
                    + weights[e, 2] * s[taps[e, 2]] + weights[e, 3] * s[taps[e, 3]])
