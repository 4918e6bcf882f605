"""Colour look-up tables (thesis Sec. 4.7.1).

Animation gives a node a *luminance* image; its hue (I) and saturation (Q)
images are fetched from the training frame whose luminance is nearest in
Euclidean distance. The thesis stores the raw (L, H, S) rows of every training
frame. Here, to keep a 13,500-frame table small and fast:

* **keys** are the rows' luminance-PCA weights ``b_l`` (float32) plus each
  row's squared residual ``|r_i|^2 = |l_i - l_bar|^2 - |b_l,i|^2`` outside the
  PCA subspace. For a query ``q`` *inside* the subspace (every synthesised
  luminance decoded from PCA weights is) ``|q - l_i|^2 = |b_q - b_i|^2 +
  |r_i|^2`` exactly, so the match equals raw-space matching. For a query with
  its own residual ``r_q`` (a real frame's luminance) the cross term
  ``-2 r_q . r_i`` is unknown, so such queries are matched on ``b_l`` alone
  (training rows then find themselves; agreement with raw matching for
  perturbed / appearance-model luminance is measured in the tests and
  benchmarks).
* **values** are the raw I and Q rows quantised to uint8 over a per-node range
  (``lo + scale * code``, range estimated from a subsample with a 10 % margin,
  clipped), in a plain ``.npy`` opened with ``mmap_mode="r"``: only the rows
  looked up are read. Quantisation step is about ``range / 255`` (~0.1-0.3 of
  a grey level for the I/Q ranges of a face).

Files (in the model directory): ``lut/NODE.keys.npz`` (``keys`` (N, k)
float32, ``residual2`` (N,) float32, ``frames`` (N,) int64 the corpus frame of
each row, ``lo`` (2,), ``scale`` (2,)) and ``lut/NODE.values.npy`` (N, n_pixels,
2) uint8.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hierface.errors import ModelFileError
from hierface.io.files import read_npz
from hierface.models.pca import PCAModel, require_array

__all__ = ["ColourLUT", "LUTValueWriter", "colour_outlier_scores", "quantise", "dequantise", "quantisation_range"]


def quantisation_range(samples: np.ndarray, *, margin: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel ``(lo, scale)`` for uint8 codes from (…, 2) sample values, with a relative margin."""
    s = np.asarray(samples, dtype=np.float64).reshape(-1, 2)
    lo, hi = s.min(axis=0), s.max(axis=0)
    pad = margin * np.maximum(hi - lo, 1e-6)
    lo, hi = lo - pad, hi + pad
    return lo, (hi - lo) / 255.0


def quantise(values: np.ndarray, lo: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(…, 2) float -> uint8 codes (clipped)."""
    q = np.rint((np.asarray(values, dtype=np.float64) - lo) / scale)
    return np.clip(q, 0, 255).astype(np.uint8)


def colour_outlier_scores(b_h: np.ndarray, b_s: np.ndarray, hue_sd: np.ndarray, sat_sd: np.ndarray) -> np.ndarray:
    """Per table row, the largest ``|b| / s.d.`` over the hue and saturation PCA modes of its training colour.

    A few training frames carry a colour cast (e.g. GRID mouth rows ~7 s.d. out
    on a hue mode); the renderer never matches rows above a threshold
    (``Reconstructor(lut_outlier_sd=...)``). NaN weights are ignored.

    Parameters
    ----------
    b_h, b_s : (N, k_h), (N, k_s) the rows' hue and saturation PCA weights.
    hue_sd, sat_sd : (k_h,), (k_s,) the models' standard deviations.

    Returns
    -------
    (N,) float32
    """
    z = np.zeros(np.shape(b_h)[0])
    for b, sd in ((b_h, hue_sd), (b_s, sat_sd)):
        b = np.asarray(b, dtype=np.float64)
        sd = np.asarray(sd, dtype=np.float64)
        if b.shape[1] == 0:
            continue
        r = np.abs(b) / np.where(sd > 0, sd, np.inf)  # a zero-variance mode never flags a row
        z = np.maximum(z, np.where(np.isnan(r), 0.0, r).max(axis=1))
    return z.astype(np.float32)


def dequantise(codes: np.ndarray, lo: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """uint8 codes -> (…, 2) float32."""
    return (np.asarray(codes, dtype=np.float32) * scale.astype(np.float32) + lo.astype(np.float32)).astype(np.float32)


class LUTValueWriter:
    """Streams quantised I/Q rows into ``NODE.values.npy`` (written to a temp file, renamed by :meth:`close`).

    Rows go to the file with ordinary writes (:class:`~hierface.io.rowfile.NpyRowWriter`), so the
    table, which grows with the corpus, is never held in the training process's memory.
    """

    def __init__(self, path: str | os.PathLike, n_rows: int, n_pixels: int, lo: np.ndarray, scale: np.ndarray, *,
                 create: bool = True) -> None:
        from hierface.io.rowfile import NpyRowWriter

        self.path = Path(path)
        self.lo, self.scale = np.asarray(lo, dtype=np.float64), np.asarray(scale, dtype=np.float64)
        # create=False: write rows into a file another process created (a cluster worker's chunk)
        self._file = NpyRowWriter(self.path, (n_rows, n_pixels, 2), np.uint8, create=create)
        self.tmp = self._file.tmp
        self.n_rows = n_rows
        self.clipped = 0

    def quantise(self, iq: np.ndarray) -> np.ndarray:
        """uint8 codes of (..., n_pixels, 2) I/Q values (counting the clipped ones)."""
        q = (np.asarray(iq, dtype=np.float64) - self.lo) / self.scale
        self.clipped += int(np.count_nonzero((q < -0.5) | (q > 255.5)))
        return np.clip(np.rint(q), 0, 255).astype(np.uint8)

    def write(self, row: int, iq: np.ndarray) -> None:
        """Store row ``row`` from an (n_pixels, 2) I/Q texture."""
        self._file.write_rows(row, self.quantise(iq)[None])

    def write_block(self, first_row: int, iq: np.ndarray) -> None:
        """Store rows ``first_row ..`` from (n, n_pixels, 2) I/Q textures."""
        self._file.write_rows(first_row, self.quantise(iq))

    def close(self) -> None:
        self._file.close()

    def detach(self) -> None:
        """Close this handle, leaving the file unfinished for its creator to close."""
        self._file.detach()

    def abort(self) -> None:
        self._file.abort()


class ColourLUT:
    """A node's colour look-up table: luminance key -> (hue, saturation) of the nearest training frame.

    Parameters
    ----------
    keys : (N, k) float32 luminance-PCA weights of the training rows.
    residual2 : (N,) squared distance of each row from the PCA subspace.
    frames : (N,) corpus frame index of each row.
    values : (N, n_pixels, 2) uint8 (usually a read-only memmap).
    lo, scale : (2,) dequantisation (``value = lo + scale * code``).
    luminance : the node's luminance PCA (to project raw luminance queries).
    """

    def __init__(self, keys: np.ndarray, residual2: np.ndarray, frames: np.ndarray, values: np.ndarray,
                 lo: np.ndarray, scale: np.ndarray, *, luminance: PCAModel | None = None,
                 colour_z: np.ndarray | None = None) -> None:
        self.keys = np.asarray(keys, dtype=np.float32)
        self.residual2 = np.asarray(residual2, dtype=np.float32)
        self.frames = np.asarray(frames, dtype=np.int64)
        self.values = values
        self.lo = np.asarray(lo, dtype=np.float64)
        self.scale = np.asarray(scale, dtype=np.float64)
        self.luminance = luminance
        self.colour_z = None if colour_z is None else np.asarray(colour_z, dtype=np.float32)
        self.key_sq = np.einsum("ij,ij->i", self.keys, self.keys, dtype=np.float64)  # (N,) |key|^2, float64

    @property
    def n_rows(self) -> int:
        return int(self.keys.shape[0])

    def nearest(self, b_l: np.ndarray, *, use_residual: bool = True) -> np.ndarray:
        """Row index of the nearest training row for each query ``b_l`` ((k,) -> (), (Q, k) -> (Q,)).

        Queries shorter than ``k`` are padded with zeros. With ``use_residual`` the rows' distance from
        the PCA subspace is added (exact raw-space matching for in-subspace queries).
        """
        b = np.asarray(b_l, dtype=np.float64)
        single = b.ndim == 1
        b = np.atleast_2d(b)
        k = self.keys.shape[1]
        if b.shape[1] > k:
            b = b[:, :k]
        elif b.shape[1] < k:
            b = np.hstack([b, np.zeros((b.shape[0], k - b.shape[1]))])
        d2 = self.key_sq[None, :] - 2.0 * (b @ self.keys.T.astype(np.float64))
        if use_residual:
            d2 = d2 + self.residual2[None, :]
        idx = np.argmin(d2, axis=1)
        return idx[0] if single else idx

    def project(self, l_vector: np.ndarray) -> np.ndarray:
        """Luminance texture(s) -> ``b_l`` keys."""
        if self.luminance is None:
            raise ValueError("this look-up table was loaded without its luminance model; pass b_l instead")
        return self.luminance.project(l_vector)

    def row(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Dequantised (hue, saturation) textures (n_pixels,) of row ``index``."""
        v = dequantise(np.asarray(self.values[int(index)]), self.lo, self.scale)
        return v[:, 0], v[:, 1]

    def rows(self, indices: np.ndarray) -> np.ndarray:
        """Dequantised (hue, saturation) textures of several rows: (len(indices), n_pixels, 2) float32."""
        return dequantise(np.asarray(self.values[np.asarray(indices, dtype=np.intp)]), self.lo, self.scale)

    def match(self, l_vectors: np.ndarray) -> np.ndarray:
        """Row indices for raw luminance texture(s) (n_pixels,) or (Q, n_pixels).

        A query lying in the luminance PCA subspace (e.g. decoded from PCA
        weights) is matched exactly (the rows' residuals are added); any other
        query is matched on ``b_l`` alone, since its own residual's overlap
        with each row's residual is unknown (training rows then find
        themselves).
        """
        L = np.asarray(l_vectors, dtype=np.float64)
        single = L.ndim == 1
        L = np.atleast_2d(L)
        b = self.project(L)
        D = L - self.luminance.mean_
        r2 = np.einsum("ij,ij->i", D, D) - np.einsum("ij,ij->i", b, b)
        in_sub = r2 <= 1e-8 * np.maximum(np.einsum("ij,ij->i", D, D), 1e-30)
        idx = np.empty(L.shape[0], dtype=np.intp)
        if in_sub.any():
            idx[in_sub] = self.nearest(b[in_sub], use_residual=True)
        if (~in_sub).any():
            idx[~in_sub] = self.nearest(b[~in_sub], use_residual=False)
        return idx[0] if single else idx

    def lookup(self, l_vector: np.ndarray | None = None, *, b_l: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
        """(hue (n_pixels,), saturation (n_pixels,), row index) for a luminance texture or its ``b_l``.

        Give exactly one of ``l_vector`` (a raw luminance texture, see
        :meth:`match`) or ``b_l`` (PCA weights: the query is the subspace
        point they define, matched exactly).
        """
        if (l_vector is None) == (b_l is None):
            raise ValueError("give exactly one of l_vector or b_l")
        if l_vector is not None:
            idx = int(self.match(l_vector))
        else:
            idx = int(self.nearest(np.asarray(b_l, dtype=np.float64), use_residual=True))
        h, s = self.row(idx)
        return h, s, idx

    # ------------------------------------------------------------------ files

    @staticmethod
    def key_arrays(keys: np.ndarray, residual2: np.ndarray, frames: np.ndarray, lo: np.ndarray,
                   scale: np.ndarray, colour_z: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The arrays of the ``NODE.keys.npz`` file (``colour_z``: see :func:`colour_outlier_scores`).

        ``keys`` may be a :class:`~hierface.io.files.RowBlocks` (written block by block)."""
        from hierface.io.files import RowBlocks

        keys = keys if isinstance(keys, RowBlocks) else np.asarray(keys, dtype=np.float32)
        arrays = {"keys": keys, "residual2": np.asarray(residual2, dtype=np.float32),
                  "frames": np.asarray(frames, dtype=np.int64), "lo": np.asarray(lo, dtype=np.float64),
                  "scale": np.asarray(scale, dtype=np.float64)}
        if colour_z is not None:
            arrays["colour_z"] = np.asarray(colour_z, dtype=np.float32)
        return arrays

    @classmethod
    def load(cls, keys_path: str | os.PathLike, values_path: str | os.PathLike, *, n_pixels: int,
             luminance: PCAModel | None = None, n_rows: int | None = None) -> "ColourLUT":
        """Load a table, checking every array's shape (:class:`ModelFileError`); values are memory-mapped."""
        keys_path, values_path = Path(keys_path), Path(values_path)
        src = str(keys_path)
        try:
            arrays = read_npz(keys_path, mmap=True)  # (written uncompressed by now: mapped, not copied)
        except Exception as exc:  # InputFileError or worse: the file is the problem
            raise ModelFileError(f"{keys_path}: cannot read the look-up table keys ({exc}); retrain the model") from None
        k = None if luminance is None else luminance.n_components
        keys = require_array(arrays, "keys", (n_rows, k), source=src)
        n = keys.shape[0]
        res = require_array(arrays, "residual2", (n,), source=src)
        frames = require_array(arrays, "frames", (n,), source=src, dtype_kind="iu")
        lo = require_array(arrays, "lo", (2,), source=src)
        scale = require_array(arrays, "scale", (2,), source=src)
        # per-row colour outlier scores: absent from tables written before they were added
        colour_z = require_array(arrays, "colour_z", (n,), source=src) if "colour_z" in arrays else None
        try:
            values = np.load(values_path, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError:
            raise ModelFileError(f"{values_path}: look-up table values are missing; retrain the model") from None
        except (OSError, ValueError) as exc:
            raise ModelFileError(f"{values_path}: not a readable .npy array ({exc}); retrain the model") from None
        if values.dtype != np.uint8 or values.shape != (n, n_pixels, 2):
            raise ModelFileError(
                f"{values_path}: array 'values' has shape {values.shape} and dtype {values.dtype}, "
                f"expected ({n}, {n_pixels}, 2) uint8"
            )
        return cls(keys, res, frames, values, lo, scale, luminance=luminance, colour_z=colour_z)
