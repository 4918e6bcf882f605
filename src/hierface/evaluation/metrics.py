"""Error measures of synthesised against true parameter tracks (thesis Sec. 11.1).

All functions take time-aligned arrays ``(T, ...)`` at the same rate and
return floats; they know nothing of models, so they are easy to check by
hand (see ``tests/evaluation``).
"""

from __future__ import annotations

import numpy as np


def rms(a: np.ndarray, b: np.ndarray) -> float:
    """Root mean square difference over every element."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} vs {b.shape}")
    return float(np.sqrt(np.mean((a - b) ** 2)))


def rms_per_frame(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """RMS difference of each frame (first axis)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.sqrt(np.mean((a - b).reshape(len(a), -1) ** 2, axis=1))


def shape_rms_px(shapes_a: np.ndarray, shapes_b: np.ndarray) -> float:
    """RMS point-to-point distance (pixels) between (T, P, 2) shape tracks.

    This is the RMS over frames and points of the Euclidean point error, i.e.
    ``sqrt(mean(|p_a - p_b|^2))`` — the thesis's "shape coordinate RMS".
    """
    d2 = np.sum((np.asarray(shapes_a, np.float64) - np.asarray(shapes_b, np.float64)) ** 2, axis=-1)
    return float(np.sqrt(d2.mean()))


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two 1-D signals (NaN when either is constant)."""
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    sa, sb = a.std(), b.std()
    if sa < 1e-12 or sb < 1e-12:
        return float("nan")
    return float(np.mean((a - a.mean()) * (b - b.mean())) / (sa * sb))


def best_lag(synthetic: np.ndarray, truth: np.ndarray, *, max_lag: int = 10) -> int:
    """The lag (frames) maximising the correlation of ``synthetic`` shifted against ``truth``.

    A positive lag means the synthetic signal is *late*: ``synthetic[t + lag]``
    matches ``truth[t]`` best. 0 means in sync.
    """
    s, t = np.asarray(synthetic, np.float64).ravel(), np.asarray(truth, np.float64).ravel()
    n = min(len(s), len(t))
    s, t = s[:n], t[:n]
    best, best_r = 0, -np.inf
    for lag in range(-max_lag, max_lag + 1):
        if lag >= 0:
            a, b = s[lag:], t[: n - lag]
        else:
            a, b = s[: n + lag], t[-lag:]
        if len(a) < 5:
            continue
        r = correlation(a, b)
        if np.isfinite(r) and r > best_r + 1e-12:
            best, best_r = lag, r
    return best


def inner_lip_height(landmarks_or_mouth: np.ndarray, *, inner_top=(61, 62, 63), inner_bottom=(67, 66, 65)) -> np.ndarray:
    """Mouth opening per frame: mean distance between the inner upper and lower lip points.

    Accepts (T, 68, 2) landmarks, or (T, P, 2) where the iBUG indices are given
    relative to P (pass ``inner_top``/``inner_bottom`` accordingly).
    """
    x = np.asarray(landmarks_or_mouth, np.float64)
    top = x[:, list(inner_top)]
    bottom = x[:, list(inner_bottom)]
    return np.linalg.norm(top - bottom, axis=-1).mean(axis=1)


def mouth_width(landmarks_or_mouth: np.ndarray, *, corners=(48, 54)) -> np.ndarray:
    x = np.asarray(landmarks_or_mouth, np.float64)
    return np.linalg.norm(x[:, corners[0]] - x[:, corners[1]], axis=-1)


def summarise(values) -> dict:
    """``{"mean": ..., "std": ...}`` over observations, ignoring NaN."""
    v = np.asarray(list(values), np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan")}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=0))}
