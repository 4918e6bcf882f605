"""Image post-processing of synthetic faces: unsharp masking (thesis Sec. 9.3, eq. 9.7).

PCA reconstruction drops low-energy modes and with them the noise and fine
detail of real footage; a synthetic face pasted into real video then looks too
smooth. The thesis restores some of it with the 3x3 unsharp filter of
eq. (9.7) (the filter of MATLAB's ``fspecial('unsharp', alpha)``), with
``alpha = 0.1``; it is applied by default to hierarchical model 1 animations.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
from scipy.ndimage import correlate

__all__ = ["unsharp_kernel", "unsharp_mask"]


def unsharp_kernel(alpha: float = 0.1) -> np.ndarray:
    """The 3x3 unsharp filter of eq. (9.7).

    ``1/(alpha+1) * [[-a, a-1, -a], [a-1, a+5, a-1], [-a, a-1, -a]]``. Its
    entries sum to 1, so flat areas are unchanged.

    Parameters
    ----------
    alpha : float in [0, 1]
        Shape of the underlying Laplacian (0: 4-neighbour, 1: diagonal only).

    Returns
    -------
    (3, 3) float64
    """
    a = float(alpha)
    if not (0.0 <= a <= 1.0):
        raise ValueError(f"alpha must lie in [0, 1], got {alpha!r}")
    k = np.array([[-a, a - 1, -a], [a - 1, a + 5, a - 1], [-a, a - 1, -a]], dtype=np.float64)
    return k / (a + 1.0)


@functools.lru_cache(maxsize=16)
def _cached_kernel(alpha: float, dtype: np.dtype) -> np.ndarray:
    """:func:`unsharp_kernel` cast to ``dtype``, kept (read-only): the renderer filters every frame."""
    k = unsharp_kernel(alpha).astype(dtype)
    k.setflags(write=False)
    return k


def unsharp_mask(image: np.ndarray, *, alpha: float = 0.1) -> np.ndarray:
    """Sharpen ``image`` with the eq. (9.7) filter.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array, uint8 or float
        Channels are filtered independently. Edges are handled by repeating
        the border pixels.
    alpha : float in [0, 1], keyword-only
        The thesis uses 0.1.

    Returns
    -------
    array of the same shape and dtype
        uint8 input is rounded and clipped to [0, 255]; float input is not
        clipped (its range is the caller's business).
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {img.shape}")
    if img.dtype != np.uint8 and img.dtype.kind != "f":  # (kind "f": np.issubdtype(dtype, np.floating))
        raise TypeError(f"image must be uint8 or float, got {img.dtype}")
    work = img.astype(np.float64 if img.dtype == np.float64 else np.float32, copy=False)
    k = _cached_kernel(float(alpha), work.dtype)
    if img.size == 0:
        out = work.copy()
    elif img.ndim == 2 or img.shape[2] <= 4:
        # OpenCV's correlation filters each channel on its own; BORDER_REPLICATE = scipy's mode="nearest"
        out = cv2.filter2D(np.ascontiguousarray(work), -1, k, borderType=cv2.BORDER_REPLICATE)
        out = out.reshape(work.shape)
    else:
        out = correlate(work, k[:, :, None], mode="nearest")
    if img.dtype == np.uint8:
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)
    return out.astype(img.dtype, copy=False)
