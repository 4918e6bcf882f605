"""Compiled (numba) kernels of the reconstruction stream (:meth:`Reconstructor.stream`).

Two element-wise steps of every batch of frames, each one pass over its
arrays instead of a dozen numpy temporaries:

* :func:`inverse_sd_windows` — the Sec. 8.3 inverse-local-s.d. Gaussian on
  full 3-frame windows, with the running per-element minimum and maximum of
  the local s.d. (:class:`~hierface.render.reconstruct.StreamingInverseSD`);
* :func:`merge_textures` — the top-down merge of the children's shape-free
  textures into the root frame through their fixed sparse bilinear warps
  (:class:`~hierface.render.reconstruct.MergeOperator`), written straight into
  a float32 batch.

Both release the GIL (``nogil``) and are cached on disk after their first
compilation. They read their arrays without bounds checks: the callers pass
the shapes documented.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = ["inverse_sd_windows", "merge_textures"]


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
def merge_textures(indptr, indices, weights, rows, texture, merged):
    """``merged[b, rows[r], c] = sum_k weights[k] texture[b, indices[k], c]`` over ``k`` in row ``r`` of a CSR matrix.

    Parameters
    ----------
    indptr, indices, weights : the CSR arrays of the (n_rows, n_node) merge matrix (float64 weights).
    rows : (n_rows,) root texture element of each matrix row.
    texture : (B, n_node, 3) float64 child textures.
    merged : (B, n_root, 3) float32, the rows written (others left alone).
    """
    B = texture.shape[0]
    for b in range(B):
        for r in range(rows.shape[0]):
            v0 = 0.0
            v1 = 0.0
            v2 = 0.0
            for k in range(indptr[r], indptr[r + 1]):
                e = indices[k]
                wk = weights[k]
                v0 += wk * texture[b, e, 0]
                v1 += wk * texture[b, e, 1]
                v2 += wk * texture[b, e, 2]
            o = rows[r]
            merged[b, o, 0] = v0
            merged[b, o, 1] = v1
            merged[b, o, 2] = v2
