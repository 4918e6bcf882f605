"""Changing the rate of parameter tracks: 25 fps appearance <-> 50 Hz speech (thesis Sec. 5.1).

The thesis linearly interpolates the 25 fps mouth appearance parameters to
50 Hz so every 20 ms speech frame has an appearance vector. Here a frame at
rate ``r`` covers ``[t / r, (t + 1) / r)`` s and stands for the *centre* of
that interval, ``(t + 0.5) / r`` (the convention of
:mod:`hierface.speech.mfcc`). So, for 25 fps video frames ``i`` and 50 Hz
speech frames ``j``::

    time (ms)        0        20       40       60       80
    video frames     |------- v0 ------|------- v1 ------|
    video centres             *(20)             *(60)
    speech frames    |-- s0 --|-- s1 --|-- s2 --|-- s3 --|
    speech centres       *(10)    *(30)    *(50)    *(70)

    s_{2i}   = 0.75 v_i + 0.25 v_{i-1}     (centre 10 ms before v_i's)
    s_{2i+1} = 0.75 v_i + 0.25 v_{i+1}     (centre 10 ms after v_i's)

Before the first and after the last source centre the track is held
constant (so ``s_0 = v_0`` and ``s_{2N-1} = v_{N-1}``). Downsampling
50 -> 25 evaluates the same centre-aligned linear interpolant, which at video
centre ``(2i + 1) / 50`` is the mean of ``s_{2i}`` and ``s_{2i+1}``.

The thesis's own wording ("averaged bridges between their neighbours") fits
keeping each video frame and inserting midpoints, which puts video frame
``i`` at the time of speech frame ``2 i``'s centre: a 10 ms shift against the
interval convention above. The centred form keeps audio and video on one
time axis; the difference is a quarter of a video frame.
"""

from __future__ import annotations

import numpy as np

__all__ = ["resample_track", "upsample_tracks", "downsample_tracks", "frame_centres"]


def frame_centres(n_frames: int, *, rate: float) -> np.ndarray:
    """Times in seconds of the centres of ``n_frames`` frames at ``rate`` Hz: ``(t + 0.5) / rate``."""
    return (np.arange(int(n_frames), dtype=np.float64) + 0.5) / float(rate)


def _n_out(n_in: int, src_rate: float, dst_rate: float, n_frames: int | None) -> int:
    if n_frames is not None:
        if n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {n_frames}")
        return int(n_frames)
    exact = n_in * float(dst_rate) / float(src_rate)
    n = int(round(exact))
    if abs(exact - n) > 1e-9:
        raise ValueError(
            f"{n_in} frames at {src_rate} Hz span {exact} frames at {dst_rate} Hz, not a whole number; "
            "pass n_frames= to choose the output length"
        )
    return n


def resample_track(
    track: np.ndarray,
    *,
    src_rate: float,
    dst_rate: float,
    n_frames: int | None = None,
) -> np.ndarray:
    """Resample a ``(T, d)`` parameter track by centre-aligned linear interpolation.

    Output frame ``j`` takes the value of the piecewise-linear curve through
    the source frames (placed at their centres ``(t + 0.5) / src_rate``) at
    time ``(j + 0.5) / dst_rate``, held constant beyond the first and last
    source centres.

    Parameters
    ----------
    track : (T, d) or (T,) array
        Parameters at ``src_rate`` Hz.
    src_rate, dst_rate : float
        Frame rates in Hz.
    n_frames : int, optional
        Output length; by default ``T * dst_rate / src_rate``, which must then
        be a whole number.

    Returns
    -------
    ndarray, shape (n_frames, d) (or (n_frames,) for 1-D input), float64
    """
    x = np.asarray(track, dtype=np.float64)
    one_d = x.ndim == 1
    if one_d:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"track must be a non-empty (T, d) array, got shape {np.shape(track)}")
    if src_rate <= 0 or dst_rate <= 0:
        raise ValueError(f"rates must be positive, got {src_rate} and {dst_rate}")
    n_out = _n_out(x.shape[0], src_rate, dst_rate, n_frames)
    # position of each output centre in source-frame units (source frame t at position t)
    # (j + 0.5) / dst * src - 0.5, written so whole-number rates give exact positions
    j2 = 2.0 * np.arange(n_out, dtype=np.float64) + 1.0
    pos = (j2 * float(src_rate) - float(dst_rate)) / (2.0 * float(dst_rate))
    pos = np.clip(pos, 0.0, x.shape[0] - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, x.shape[0] - 1)
    w = (pos - lo)[:, None]
    out = (1.0 - w) * x[lo] + w * x[hi]
    return out[:, 0] if one_d else out


def upsample_tracks(track: np.ndarray, *, src_rate: float = 25.0, dst_rate: float = 50.0) -> np.ndarray:
    """25 fps appearance parameters -> 50 Hz: exactly ``2 N`` rows for ``N`` (thesis Sec. 5.1).

    See the module docstring for the weights (0.75 / 0.25) and
    :func:`resample_track` for the general rule.
    """
    if dst_rate < src_rate:
        raise ValueError(f"upsample_tracks needs dst_rate >= src_rate, got {src_rate} -> {dst_rate}")
    return resample_track(track, src_rate=src_rate, dst_rate=dst_rate)


def downsample_tracks(
    track: np.ndarray, *, src_rate: float = 50.0, dst_rate: float = 25.0, n_frames: int | None = None
) -> np.ndarray:
    """50 Hz parameters -> 25 fps: row ``i`` is the mean of rows ``2 i`` and ``2 i + 1``.

    ``T`` must be even unless ``n_frames`` is given (an odd final 20 ms frame
    then counts as half a video frame and is held). For rate ratios above 2
    this is plain linear interpolation with no anti-alias filter; smooth the
    track first if it holds energy above the new Nyquist rate.
    """
    if dst_rate > src_rate:
        raise ValueError(f"downsample_tracks needs dst_rate <= src_rate, got {src_rate} -> {dst_rate}")
    return resample_track(track, src_rate=src_rate, dst_rate=dst_rate, n_frames=n_frames)
