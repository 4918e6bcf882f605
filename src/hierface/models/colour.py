"""RGB <-> YIQ colour conversion (thesis Sec. 4.7).

The hierarchy models luminance (Y) with appearance models and hue (I) and
saturation (Q) with PCA models. The matrix is the NTSC (FCC) YIQ transform
with the usual 3-decimal coefficients::

    [Y]   [0.299  0.587  0.114] [R]
    [I] = [0.596 -0.274 -0.322] [G]
    [Q]   [0.211 -0.523  0.312] [B]

Each chroma row sums to zero, so greys (R = G = B) have I = Q = 0 and Y = R.
The inverse is the exact matrix inverse of this one (computed in float64),
so ``yiq_to_rgb(rgb_to_yiq(x)) == x`` up to floating-point round-off. Both
functions are linear: values keep the input's units (0-1 or 0-255).
"""

from __future__ import annotations

import numpy as np

__all__ = ["RGB_TO_YIQ", "YIQ_TO_RGB", "rgb_to_yiq", "yiq_to_rgb"]

#: NTSC RGB -> YIQ matrix (rows Y, I, Q).
RGB_TO_YIQ = np.array(
    [
        [0.299, 0.587, 0.114],
        [0.596, -0.274, -0.322],
        [0.211, -0.523, 0.312],
    ],
    dtype=np.float64,
)
RGB_TO_YIQ.setflags(write=False)

#: its exact inverse.
YIQ_TO_RGB = np.linalg.inv(RGB_TO_YIQ)
YIQ_TO_RGB.setflags(write=False)


def _apply(matrix: np.ndarray, x: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.shape[-1:] != (3,):
        raise ValueError(f"{name} must have shape (..., 3), got {a.shape}")
    out_dtype = np.float64 if a.dtype == np.float64 else np.float32
    return (a.astype(np.float64, copy=False) @ matrix.T).astype(out_dtype, copy=False)


def rgb_to_yiq(rgb: np.ndarray) -> np.ndarray:
    """Convert ``(..., 3)`` RGB to YIQ. uint8/float32 in -> float32 out; float64 -> float64.

    Values keep the input's units: uint8 input gives Y in 0..255.
    """
    return _apply(RGB_TO_YIQ, rgb, "rgb")


def yiq_to_rgb(yiq: np.ndarray, *, clip: tuple[float, float] | None = None) -> np.ndarray:
    """Convert ``(..., 3)`` YIQ to RGB (float32, or float64 for float64 input).

    ``clip=(0, 255)`` (for instance) clips the result to a valid range.
    """
    out = _apply(YIQ_TO_RGB, yiq, "yiq")
    if clip is not None:
        np.clip(out, clip[0], clip[1], out=out)
    return out
