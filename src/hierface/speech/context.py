"""Temporal context for speech parameter tracks: delta (regression) coefficients.

The thesis drives the HMCM with one 20 ms speech vector per frame (Sec. 4.9).
A frame alone cannot tell a mouth that is closing from one that is opening,
nor see the neighbouring sound that coarticulation anticipates. The standard
ASR remedy is to append time derivatives estimated by linear regression over
``±window`` frames (HTK's ``_D``/``_A``):

``d_t = sum_{n=1..N} n (x_{t+n} - x_{t-n}) / (2 sum_{n=1..N} n^2)``

with the first and last frames replicated at the ends. ``order=2`` appends the
deltas of the deltas as well. This is an option (``speech_deltas``) of
:class:`hierface.synthesis.pipeline.SpeechSynthesiser`; the default (0) is the
thesis's plain speech vector.
"""

from __future__ import annotations

import numpy as np

__all__ = ["deltas", "append_deltas"]


def deltas(track: np.ndarray, *, window: int = 2) -> np.ndarray:
    """Regression deltas of a (T, d) track over ``±window`` frames (ends replicated), (T, d).

    A stack of tracks (..., T, d) gives each track's own deltas (each with its own ends).
    """
    x = np.asarray(track, dtype=np.float64)
    if x.ndim < 2:
        raise ValueError(f"expected a (T, d) track, got shape {x.shape}")
    N = int(window)
    if N < 1:
        raise ValueError(f"delta window must be >= 1, got {window}")
    T = x.shape[-2]
    p = np.pad(x, ((0, 0),) * (x.ndim - 2) + ((N, N), (0, 0)), mode="edge")
    num = np.zeros_like(x)
    for n in range(1, N + 1):
        num += n * (p[..., N + n : N + n + T, :] - p[..., N - n : N - n + T, :])
    return num / (2.0 * sum(n * n for n in range(1, N + 1)))


def append_deltas(track: np.ndarray, *, order: int = 1, window: int = 2) -> np.ndarray:
    """``[x, dx, d2x, ...]`` up to ``order`` (0 returns the track unchanged), (T, d * (order + 1)).

    A stack of tracks (..., T, d) gives (..., T, d * (order + 1)), each track on its own.
    """
    x = np.asarray(track, dtype=np.float64)
    order = int(order)
    if order < 0:
        raise ValueError(f"delta order must be >= 0, got {order}")
    parts = [x]
    for _ in range(order):
        parts.append(deltas(parts[-1], window=window))
    return np.concatenate(parts, axis=-1) if order else x
