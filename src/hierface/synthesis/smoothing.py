"""Post-processing filters for synthetic appearance tracks.

* :func:`median3` -- the SAM post-process of Sec. 6.3: a running median of
  width 3, removing one-frame spikes caused by a wrong cluster choice.
* :func:`inverse_sd_gaussian` -- the HMCM post-process of Sec. 8.3: a 3-tap
  Gaussian whose standard deviation at each frame is the inverted, [0, 1]
  normalised local (3-frame) standard deviation of the signal, so quiet,
  jittery stretches are smoothed and fast articulatory changes are kept.

Both work on ``(T, d)`` tracks, each column (parameter) independently, and
return a new float64 array of the same shape. A 1-D ``(T,)`` signal is accepted
and returned 1-D.

Edge handling
-------------
``median3`` replicates the first and last frame (so ``y[0] = median(x0, x0, x1) = x0``
and likewise at the end: the end frames are never changed).
``inverse_sd_gaussian`` *truncates* windows at the edges: the local s.d. at the
first/last frame is taken over the frames that exist (2 for window 3), and the
Gaussian mask is cut to the existing taps and renormalised to sum to one.
"""

from __future__ import annotations

import numpy as np

__all__ = ["median3", "local_sd", "inverse_sd_gaussian", "gaussian_smooth"]


def _as_2d(track: np.ndarray) -> tuple[np.ndarray, bool]:
    x = np.asarray(track, dtype=np.float64)
    if x.ndim == 1:
        return x[:, None], True
    if x.ndim != 2:
        raise ValueError(f"expected a (T,) or (T, d) track, got shape {x.shape}")
    return x, False


def median3(track: np.ndarray) -> np.ndarray:
    """Width-3 running median of each column (Sec. 6.3), end frames replicated.

    Parameters
    ----------
    track : ndarray (T, d) or (T,)

    Returns
    -------
    ndarray, same shape, float64
    """
    x, flat = _as_2d(track)
    if x.shape[0] < 3:
        y = x.copy()
    else:
        pad = np.concatenate([x[:1], x, x[-1:]], axis=0)
        stack = np.stack([pad[:-2], pad[1:-1], pad[2:]], axis=0)
        y = np.median(stack, axis=0)
    return y[:, 0] if flat else y


def local_sd(track: np.ndarray, *, window: int = 3) -> np.ndarray:
    """Standard deviation (ddof=0) of each column over a centred window.

    Windows are truncated at the ends (the first value uses frames 0..h, where
    ``h = window // 2``).
    """
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd integer, got {window}")
    x, flat = _as_2d(track)
    T = x.shape[0]
    h = window // 2
    # cumulative sums for windowed mean / mean of squares
    c1 = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    c2 = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x * x, axis=0)])
    lo = np.clip(np.arange(T) - h, 0, T)
    hi = np.clip(np.arange(T) + h + 1, 0, T)
    n = (hi - lo)[:, None].astype(np.float64)
    m = (c1[hi] - c1[lo]) / n
    var = (c2[hi] - c2[lo]) / n - m * m
    sd = np.sqrt(np.maximum(var, 0.0))
    return sd[:, 0] if flat else sd


def inverse_sd_gaussian(track: np.ndarray, *, window: int = 3, mask_width: int = 3) -> np.ndarray:
    """Adaptive Gaussian smoothing driven by the inverted local s.d. (Sec. 8.3).

    For each column ``x`` of the track:

    1. ``s_t`` = standard deviation of ``x`` over frames ``t-1, t, t+1``
       (``window`` frames, truncated at the ends);
    2. ``n_t = (s_t - min s) / (max s - min s)`` (``n = 0`` everywhere when the
       s.d. is constant);
    3. ``sigma_t = 1 - n_t`` (the "inverse": quiet, low-s.d. frames get the
       widest Gaussian, busy frames ``sigma -> 0``);
    4. ``y_t = sum_k w_k x_{t+k} / sum_k w_k`` with ``w_k = exp(-k^2 / (2 sigma_t^2))``,
       ``k = -h..h``, ``h = mask_width // 2`` (``sigma_t = 0`` gives ``y_t = x_t``).

    Parameters
    ----------
    track : ndarray (T, d) or (T,)
    window : int
        Odd width of the local s.d. window (thesis: 3).
    mask_width : int
        Odd width of the Gaussian mask (thesis: 3).

    Returns
    -------
    ndarray, same shape, float64

    Notes
    -----
    The thesis does not say whether "its inverse" means ``1 - n`` or ``1 / n``;
    ``1 / n`` is unbounded at the least active frame and would not keep a
    3-frame mask meaningful, so ``1 - n`` is used. With sigma at most 1 the
    strongest smoothing is the mask ``(0.274, 0.452, 0.274)``.
    """
    if mask_width < 1 or mask_width % 2 == 0:
        raise ValueError(f"mask_width must be a positive odd integer, got {mask_width}")
    x, flat = _as_2d(track)
    T, d = x.shape
    sd = local_sd(x, window=window)
    lo = sd.min(axis=0)
    span = sd.max(axis=0) - lo
    norm = np.where(span > 0, (sd - lo) / np.where(span > 0, span, 1.0), 0.0)
    sigma = 1.0 - norm  # (T, d)
    h = mask_width // 2
    num = np.zeros((T, d))
    den = np.zeros((T, d))
    for k in range(-h, h + 1):
        if k == 0:
            w = np.ones((T, d))
        else:
            with np.errstate(divide="ignore", over="ignore", under="ignore"):
                w = np.where(sigma > 0, np.exp(-(k * k) / (2.0 * np.maximum(sigma, 1e-300) ** 2)), 0.0)
        idx = np.arange(T) + k
        valid = (idx >= 0) & (idx < T)
        src = np.zeros((T, d))
        src[valid] = x[idx[valid]]
        w = w * valid[:, None]
        num += w * src
        den += w
    y = num / den
    return y[:, 0] if flat else y


def gaussian_smooth(track: np.ndarray, *, sigma: float = 2.0) -> np.ndarray:
    """Fixed Gaussian smoothing of each column (an option, not the thesis).

    ``y_t = sum_k w_k x_{t+k} / sum_k w_k``, ``w_k = exp(-k^2 / (2 sigma^2))``,
    ``k = -h..h`` with ``h = ceil(3 sigma)``; the mask is truncated at the ends
    and renormalised (as :func:`inverse_sd_gaussian`). ``sigma = 0`` returns
    the track unchanged. At 50 Hz, ``sigma = 2`` frames is 40 ms: the trellis's
    frame-to-frame jumps between training frames are removed while syllable-rate
    mouth movement (~4-5 Hz) is kept.
    """
    if not sigma >= 0:
        raise ValueError(f"sigma must be >= 0, got {sigma}")
    x, flat = _as_2d(track)
    if sigma == 0 or x.shape[0] < 2:
        y = x.copy()
        return y[:, 0] if flat else y
    T = x.shape[0]
    h = int(np.ceil(3.0 * sigma))
    num = np.zeros_like(x)
    den = np.zeros((T, 1))
    for k in range(-h, h + 1):
        w = float(np.exp(-(k * k) / (2.0 * sigma * sigma)))
        idx = np.arange(T) + k
        valid = (idx >= 0) & (idx < T)
        num[valid] += w * x[idx[valid]]
        den[valid, 0] += w
    y = num / den
    return y[:, 0] if flat else y
