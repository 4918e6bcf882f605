"""Mel-frequency cepstral coefficients at the 50 Hz speech-parameter rate.

Thesis Sec. 4.9: speech is cut into 20 ms frames, each weighted by a 20 ms
Hamming window; each frame's power spectrum is pooled by a mel filterbank,
logged and turned into cepstra by a DCT; the cepstra of each recording are
then mean-normalised (cepstral mean normalisation, CMN).

Steps of :func:`mfcc` (all options keyword-only, units in the names)::

    signal --pre-emphasis y[n] = x[n] - a x[n-1]   (a = 0.97; 0 turns it off)
           --frames of win_length_s, hop 1/rate    (20 ms, 20 ms: 50 Hz)
           --Hamming window (numpy.hamming, symmetric)
           --|rfft(frame, n_fft)|^2 / n_fft         (power spectrum, n_fft 512 at 16 kHz)
           --triangular mel filterbank              (26 filters, 0 Hz .. Nyquist)
           --log (floored at floor)
           --orthonormal DCT-II, keep n_mfcc        (13: c0 .. c12)
           --c0 replaced by the frame's log energy  (c0="log_energy", default)
           --optional lifter                        (off by default)

The alignment convention
------------------------
With the default ``framing="aligned"``, speech frame ``j`` is the window that
*starts* at sample ``round(j * sample_rate / rate)`` and is ``win_length_s``
long, i.e. with the default 20 ms window and 50 Hz rate it covers exactly
``[j / 50, (j + 1) / 50)`` seconds: no centring offset, no padding at the head.
Video frame ``i`` at 25 fps covers ``[i / 25, (i + 1) / 25)`` s, so speech
frames ``2 i`` and ``2 i + 1`` lie inside video frame ``i``::

    time (ms)   0        20       40       60       80
    video       |------- v0 ------|------- v1 ------|
    speech      |-- s0 --|-- s1 --|-- s2 --|-- s3 --|

The number of frames is ``n_frames`` when given (an ``N``-frame 25 fps clip
needs ``2 N``: see :func:`n_frames_for_video`), otherwise ``round(duration *
rate)``. A signal too short for the frames asked for is lengthened at its tail
by mirroring its last samples (``numpy.pad(mode="reflect")``), so padded
frames look like the recording's own final sound (usually room noise) rather
than digital silence, whose log spectrum would be a huge outlier; samples
past the last frame are ignored.

``framing="psf"`` reproduces python_speech_features' framing instead
(window length and hop rounded half-up to samples, frame count
``1 + ceil((n - L) / hop)``, last frame zero-padded), and together with
``filter_edges="fft_bin"``, ``floor="eps"`` and the
same other settings gives the same numbers as
``python_speech_features.mfcc(..., winfunc=numpy.hamming)``.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np

from hierface.errors import AudioError

__all__ = [
    "DEFAULT_RATE",
    "DEFAULT_WIN_LENGTH_S",
    "hz_to_mel",
    "mel_to_hz",
    "mel_filterbank",
    "frame_starts",
    "frame_signal",
    "power_spectrum",
    "vtln_warp_hz",
    "mfcc",
    "mfcc_warped",
    "cepstral_mean_normalize",
    "cepstral_mean_variance_normalize",
    "n_frames_for_video",
]

log = logging.getLogger(__name__)

#: speech parameter rate, frames per second (thesis: 20 ms frames)
DEFAULT_RATE = 50.0
#: analysis window length in seconds (thesis: 20 ms Hamming window)
DEFAULT_WIN_LENGTH_S = 0.020

#: frames are processed in blocks of this many, to bound memory on long audio
_BLOCK_FRAMES = 4096


def hz_to_mel(hz: np.ndarray | float) -> np.ndarray:
    """Hertz to mel, ``2595 log10(1 + f / 700)`` (the HTK / O'Shaughnessy formula)."""
    return 2595.0 * np.log10(1.0 + np.asarray(hz, dtype=np.float64) / 700.0)


def mel_to_hz(mel: np.ndarray | float) -> np.ndarray:
    """Mel to hertz, the inverse of :func:`hz_to_mel`."""
    return 700.0 * (10.0 ** (np.asarray(mel, dtype=np.float64) / 2595.0) - 1.0)


def mel_filterbank(
    *,
    n_mels: int,
    n_fft: int,
    sample_rate: float,
    fmin_hz: float = 0.0,
    fmax_hz: float | None = None,
    filter_edges: Literal["exact", "fft_bin"] = "exact",
    warp: float = 1.0,
) -> np.ndarray:
    """Triangular mel filters as a ``(n_mels, n_fft // 2 + 1)`` weight matrix.

    Filter ``m`` rises linearly from edge ``m`` to a peak of 1 at edge
    ``m + 1`` and falls to 0 at edge ``m + 2``, where the ``n_mels + 2`` edges
    are equally spaced in mel between ``fmin_hz`` and ``fmax_hz``.

    Parameters
    ----------
    n_mels : int
        Number of filters.
    n_fft : int
        FFT length in samples.
    sample_rate : float
        Sampling rate in Hz.
    fmin_hz, fmax_hz : float
        Lowest and highest band edge in Hz; ``fmax_hz=None`` is the Nyquist
        frequency.
    filter_edges : {"exact", "fft_bin"}
        ``"exact"`` evaluates each triangle at the FFT bin frequencies
        ``k * sample_rate / n_fft`` with edges at their true frequencies (no
        filter can collapse). ``"fft_bin"`` first snaps every edge to the FFT
        bin ``floor((n_fft + 1) * f / sample_rate)`` and builds the triangles
        on bin numbers, as python_speech_features does.
    warp : float
        Vocal-tract-length warp factor ``alpha`` (1: none; ``"exact"`` edges only): each FFT bin's
        frequency ``f`` is first mapped by :func:`vtln_warp_hz`, so a filter centred at ``F`` pools
        the input's energy near ``F / alpha``. ``alpha < 1`` moves a higher-formant (shorter vocal
        tract) voice down onto a lower one.

    Returns
    -------
    ndarray, shape (n_mels, n_fft // 2 + 1), float64
    """
    if n_mels < 1:
        raise ValueError(f"n_mels must be >= 1, got {n_mels}")
    nyquist = sample_rate / 2.0
    fmax_hz = nyquist if fmax_hz is None else float(fmax_hz)
    if not (0.0 <= fmin_hz < fmax_hz <= nyquist + 1e-9):
        raise ValueError(f"need 0 <= fmin_hz < fmax_hz <= {nyquist} Hz, got {fmin_hz}, {fmax_hz}")
    n_bins = n_fft // 2 + 1
    edges_hz = mel_to_hz(np.linspace(hz_to_mel(fmin_hz), hz_to_mel(fmax_hz), n_mels + 2))
    if warp != 1.0 and filter_edges != "exact":
        raise ValueError("a vocal-tract-length warp needs filter_edges='exact'")
    if filter_edges == "exact":
        freqs = np.arange(n_bins) * (sample_rate / n_fft)
        if warp != 1.0:
            freqs = vtln_warp_hz(freqs, warp, nyquist_hz=nyquist)
        lo, mid, hi = edges_hz[:-2, None], edges_hz[1:-1, None], edges_hz[2:, None]
        rising = (freqs[None, :] - lo) / (mid - lo)
        falling = (hi - freqs[None, :]) / (hi - mid)
        return np.maximum(0.0, np.minimum(rising, falling))
    if filter_edges == "fft_bin":
        edge_bins = np.floor((n_fft + 1) * edges_hz / sample_rate)
        fb = np.zeros((n_mels, n_bins))
        k = np.arange(n_bins, dtype=np.float64)
        for m in range(n_mels):
            a, b, c = edge_bins[m], edge_bins[m + 1], edge_bins[m + 2]
            up = (k >= a) & (k < b)
            down = (k >= b) & (k < c)
            fb[m, up] = (k[up] - a) / (b - a)
            fb[m, down] = (c - k[down]) / (c - b)
        return fb
    raise ValueError(f"filter_edges must be 'exact' or 'fft_bin', got {filter_edges!r}")


def vtln_warp_hz(freqs_hz: np.ndarray, alpha: float, *, nyquist_hz: float, cutoff: float = 0.85) -> np.ndarray:
    """The piecewise-linear vocal-tract-length warp of frequencies (HTK's ``WARPFREQ``, one-sided).

    ``f -> alpha f`` up to the break frequency ``f_b = cutoff * nyquist * min(1, 1 / alpha)``, then a
    straight line from ``(f_b, alpha f_b)`` to ``(nyquist, nyquist)``, so the band's ends stay put
    and the map is continuous and increasing.

    Parameters
    ----------
    freqs_hz : array
        Frequencies in Hz, ``0 .. nyquist_hz``.
    alpha : float
        Warp factor (> 0; 1 is the identity).
    nyquist_hz : float
        Upper band edge in Hz.
    cutoff : float
        Break frequency as a fraction of ``nyquist_hz`` (0.85).
    """
    if alpha <= 0:
        raise ValueError(f"the warp factor must be > 0, got {alpha}")
    f = np.asarray(freqs_hz, dtype=np.float64)
    fb = cutoff * nyquist_hz * min(1.0, 1.0 / alpha)
    upper = alpha * fb + (f - fb) * (nyquist_hz - alpha * fb) / (nyquist_hz - fb)
    return np.where(f <= fb, alpha * f, upper)


def _round_half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


def frame_starts(
    n_frames: int, *, sample_rate: float, rate: float = DEFAULT_RATE
) -> np.ndarray:
    """First sample of each aligned speech frame: ``round(j * sample_rate / rate)``.

    Computed from ``j`` directly (never by accumulating a rounded hop), so a
    non-integer hop such as 220.5 samples at 11.025 kHz does not drift.
    """
    j = np.arange(int(n_frames), dtype=np.float64)
    return np.floor(j * (float(sample_rate) / float(rate)) + 0.5).astype(np.int64)


def n_frames_for_video(n_video_frames: int, *, fps: float = 25.0, rate: float = DEFAULT_RATE) -> int:
    """Number of speech frames that span ``n_video_frames`` video frames exactly.

    ``n_video_frames * rate / fps``; 2 N for the default 25 fps video and 50 Hz
    speech. Raises ``ValueError`` when that is not a whole number.
    """
    exact = n_video_frames * float(rate) / float(fps)
    n = int(round(exact))
    if abs(exact - n) > 1e-9:
        raise ValueError(
            f"{n_video_frames} frames at {fps} fps is {exact} speech frames at {rate} Hz, not a whole number"
        )
    return n


def _window(window: str | Callable[[int], np.ndarray], length: int) -> np.ndarray:
    if callable(window):
        w = np.asarray(window(length), dtype=np.float64)
    elif window == "hamming":
        w = np.hamming(length)
    elif window in ("rect", "boxcar", "none"):
        w = np.ones(length)
    else:
        raise ValueError(f"window must be 'hamming', 'rect' or a callable, got {window!r}")
    if w.shape != (length,):
        raise ValueError(f"window function returned shape {w.shape}, expected ({length},)")
    return w


def _framing(
    n_samples: int,
    *,
    sample_rate: float,
    rate: float,
    win_length_s: float,
    framing: str,
    n_frames: int | None,
) -> tuple[np.ndarray, int, int]:
    """Frame start samples, frame length, and the padded signal length needed."""
    if framing == "aligned":
        frame_len = _round_half_up(win_length_s * sample_rate)
        if n_frames is None:
            n_frames = _round_half_up(n_samples * float(rate) / float(sample_rate))
        starts = frame_starts(n_frames, sample_rate=sample_rate, rate=rate)
        need = int(starts[-1]) + frame_len if n_frames > 0 else 0
        return starts, frame_len, need
    if framing == "psf":
        frame_len = _round_half_up(win_length_s * sample_rate)
        hop = _round_half_up(sample_rate / float(rate))
        if n_frames is None:
            if n_samples <= frame_len:
                n_frames = 1
            else:
                n_frames = 1 + int(math.ceil((n_samples - frame_len) / hop))
        starts = np.arange(n_frames, dtype=np.int64) * hop
        need = int(starts[-1]) + frame_len if n_frames > 0 else 0
        return starts, frame_len, need
    raise ValueError(f"framing must be 'aligned' or 'psf', got {framing!r}")


def frame_signal(
    signal: np.ndarray,
    *,
    sample_rate: float,
    rate: float = DEFAULT_RATE,
    win_length_s: float = DEFAULT_WIN_LENGTH_S,
    framing: Literal["aligned", "psf"] = "aligned",
    n_frames: int | None = None,
) -> np.ndarray:
    """Cut ``signal`` into (un-windowed) frames, ``(n_frames, frame_len)`` float64.

    See the module docstring for the two framing conventions and the tail
    padding (mirror for ``"aligned"``, zeros for ``"psf"``).
    """
    x = np.asarray(signal, dtype=np.float64).reshape(-1)
    starts, frame_len, need = _framing(
        x.size, sample_rate=sample_rate, rate=rate, win_length_s=win_length_s, framing=framing, n_frames=n_frames
    )
    x = _pad_tail(x, need, mode="reflect" if framing == "aligned" else "zeros")
    return x[starts[:, None] + np.arange(frame_len)[None, :]]


def _pad_tail(x: np.ndarray, need: int, *, mode: str) -> np.ndarray:
    if need <= x.size:
        return x
    if mode == "zeros" or x.size < 2:
        return np.concatenate([x, np.zeros(need - x.size)])
    return np.pad(x, (0, need - x.size), mode="reflect")


def power_spectrum(frames: np.ndarray, *, n_fft: int) -> np.ndarray:
    """``|rfft(frame, n_fft)|^2 / n_fft`` per row; frames longer than ``n_fft`` are truncated."""
    spec = np.fft.rfft(frames, n=n_fft, axis=-1)
    return (spec.real**2 + spec.imag**2) / n_fft


def _dct_matrix(n_in: int, n_out: int) -> np.ndarray:
    """Orthonormal DCT-II as an ``(n_in, n_out)`` matrix: ``c = x @ D``."""
    n = np.arange(n_in)[:, None]
    k = np.arange(n_out)[None, :]
    d = np.cos(np.pi * k * (2 * n + 1) / (2.0 * n_in)) * np.sqrt(2.0 / n_in)
    d[:, 0] = np.sqrt(1.0 / n_in)
    return d


def mfcc(
    signal: np.ndarray,
    *,
    sample_rate: float,
    rate: float = DEFAULT_RATE,
    win_length_s: float = DEFAULT_WIN_LENGTH_S,
    n_mfcc: int = 13,
    n_mels: int = 26,
    n_fft: int | None = None,
    fmin_hz: float = 0.0,
    fmax_hz: float | None = None,
    preemphasis: float = 0.97,
    window: str | Callable[[int], np.ndarray] = "hamming",
    lifter: float = 0.0,
    c0: Literal["log_energy", "dct"] = "log_energy",
    floor: float | Literal["eps"] = 1e-10,
    filter_edges: Literal["exact", "fft_bin"] = "exact",
    framing: Literal["aligned", "psf"] = "aligned",
    n_frames: int | None = None,
) -> np.ndarray:
    """MFCCs of a mono signal, one row per speech frame, ``(T, n_mfcc)`` float64.

    Parameters
    ----------
    signal : (n,) array
        Mono samples, nominally in [-1, 1].
    sample_rate : float
        Sampling rate of ``signal`` in Hz.
    rate : float
        Frames per second (hop = ``1 / rate`` s). Default 50 Hz (20 ms hop).
    win_length_s : float
        Analysis window length in seconds. Default 0.020 (thesis Sec. 4.9).
    n_mfcc : int
        Cepstral coefficients kept, ``c0 .. c(n_mfcc-1)``. Default 13.
    n_mels : int
        Mel filters. Default 26.
    n_fft : int, optional
        FFT length in samples; default the smallest power of two >= the
        window (512 for 20 ms at 16 kHz).
    fmin_hz, fmax_hz : float
        Filterbank band edges in Hz; ``fmax_hz=None`` is Nyquist.
    preemphasis : float
        Coefficient ``a`` of ``y[n] = x[n] - a x[n-1]`` (``y[0] = x[0]``),
        applied to the whole signal before framing. Default 0.97; 0 disables.
    window : "hamming", "rect" or callable
        ``"hamming"`` is ``numpy.hamming(frame_len)`` (symmetric). A callable
        gets the frame length and returns the window.
    lifter : float
        Sinusoidal lifter ``1 + (L/2) sin(pi n / L)``; 0 (default) disables.
    c0 : {"log_energy", "dct"}
        What the first coefficient holds. ``"log_energy"`` (default): the
        natural log of the frame's total power ``sum(power_spectrum)`` (of
        the pre-emphasised, windowed frame), as HTK's ``_E`` and
        python_speech_features' ``appendEnergy``. ``"dct"``: the DCT's own
        zeroth term, ``sqrt(n_mels)`` times the mean log filter energy, so
        the vector is an orthonormal transform of the log-mel spectrum; its
        variance is then ~``n_mels`` times that of the log energy and
        dominates a PCA (see docs/speech.md).
    floor : float or "eps"
        Filterbank energies (and the frame energy) below ``floor`` are raised
        to it before the log. Default 1e-10 (about the level of 16-bit
        quantisation noise in one filter). ``"eps"`` replaces exact zeros
        only, by ``numpy.finfo(float).eps`` (python_speech_features).
    filter_edges : {"exact", "fft_bin"}
        See :func:`mel_filterbank`.
    framing : {"aligned", "psf"}
        Frame layout, see the module docstring. Default ``"aligned"``.
    n_frames : int, optional
        Exact number of frames to return (the signal's tail is padded or
        ignored). Use ``n_frames_for_video(N)`` to match an ``N``-frame clip.

    Returns
    -------
    ndarray, shape (T, n_mfcc), float64

    Raises
    ------
    AudioError
        If the signal is empty or gives no frame.
    """
    options = {k: v for k, v in locals().items() if k != "signal"}  # every keyword argument above
    return _mfcc_stack(signal, (1.0,), options)[0]


def mfcc_warped(signal: np.ndarray, *, warps: Sequence[float], **options) -> np.ndarray:
    """MFCCs of one signal under several vocal-tract-length warps, ``(len(warps), T, n_mfcc)``.

    The frames and their power spectra are computed once; each warp ``alpha`` only changes the
    filterbank (:func:`mel_filterbank` with ``warp=alpha``). ``options`` are those of :func:`mfcc`;
    ``warps=[1.0]`` gives exactly ``mfcc(signal, **options)[None]``.
    """
    if not len(warps):
        raise ValueError("give at least one warp factor")
    return _mfcc_stack(signal, tuple(float(a) for a in warps), options)


def _mfcc_stack(signal: np.ndarray, warps: tuple[float, ...], options: dict) -> np.ndarray:
    """The MFCCs of :func:`mfcc` (``options`` its keyword arguments) under each warp, ``(W, T, n_mfcc)``."""
    unknown = set(options) - set(mfcc.__kwdefaults__) - {"sample_rate"}
    if unknown or "sample_rate" not in options:
        raise TypeError(f"MFCC options need sample_rate and take those of mfcc(); unknown: {sorted(unknown)}")
    o = {**mfcc.__kwdefaults__, **options}
    sample_rate, rate, n_mfcc, n_mels, n_fft = o["sample_rate"], o["rate"], o["n_mfcc"], o["n_mels"], o["n_fft"]
    c0, floor, framing, n_frames, lifter = o["c0"], o["floor"], o["framing"], o["n_frames"], o["lifter"]
    preemphasis = o["preemphasis"]
    x = np.asarray(signal, dtype=np.float64)
    if x.ndim != 1:
        raise AudioError(f"mfcc needs a mono 1-D signal, got shape {x.shape}; mix the channels down first")
    if x.size == 0:
        raise AudioError("the audio signal is empty; give a recording with speech in it")
    if n_frames is not None and n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if c0 not in ("log_energy", "dct"):
        raise ValueError(f"c0 must be 'log_energy' or 'dct', got {c0!r}")
    if not (1 <= n_mfcc <= n_mels):
        raise ValueError(f"need 1 <= n_mfcc <= n_mels, got n_mfcc={n_mfcc}, n_mels={n_mels}")

    if preemphasis:
        x = np.concatenate([x[:1], x[1:] - preemphasis * x[:-1]])

    starts, frame_len, need = _framing(
        x.size, sample_rate=sample_rate, rate=rate, win_length_s=o["win_length_s"], framing=framing,
        n_frames=n_frames,
    )
    if starts.size == 0:
        raise AudioError(
            f"the audio is too short ({x.size / sample_rate * 1000:.1f} ms) for one {1000 / rate:.0f} ms frame"
        )
    x = _pad_tail(x, need, mode="reflect" if framing == "aligned" else "zeros")
    if n_fft is None:
        n_fft = 1 << max(0, (frame_len - 1).bit_length())
    if frame_len > n_fft:
        log.warning("frame length %d exceeds n_fft %d; frames are truncated", frame_len, n_fft)

    win = _window(o["window"], frame_len)
    fbs_t = _filterbanks_t(n_mels, n_fft, float(sample_rate), float(o["fmin_hz"]),
                           None if o["fmax_hz"] is None else float(o["fmax_hz"]), o["filter_edges"], warps)
    dct = _dct_matrix(n_mels, n_mfcc)
    offsets = np.arange(frame_len)
    out = np.empty((len(warps), starts.size, n_mfcc))
    for b in range(0, starts.size, _BLOCK_FRAMES):
        s = starts[b : b + _BLOCK_FRAMES]
        frames = x[s[:, None] + offsets[None, :]] * win
        pspec = power_spectrum(frames, n_fft=n_fft)
        energy = np.log(_apply_floor(pspec.sum(axis=1), floor)) if c0 == "log_energy" else None
        for w, fb_t in enumerate(fbs_t):
            cep = np.log(_apply_floor(pspec @ fb_t, floor)) @ dct
            if energy is not None:
                cep[:, 0] = energy
            out[w, b : b + s.size] = cep
    if lifter > 0:
        n = np.arange(n_mfcc)
        out *= 1.0 + (lifter / 2.0) * np.sin(np.pi * n / lifter)  # 1 at n = 0: c0 / energy untouched
    return out


@functools.lru_cache(maxsize=16)
def _filterbanks_t(n_mels: int, n_fft: int, sample_rate: float, fmin_hz: float, fmax_hz: float | None,
                   filter_edges: str, warps: tuple[float, ...]) -> tuple[np.ndarray, ...]:
    """The transposed filterbank of each warp, ``(n_fft // 2 + 1, n_mels)`` each, read-only and kept:
    a live stream asks for the same ones every 20 ms (building 13 of them cost more than the rest of
    its speech path)."""
    out = []
    for alpha in warps:
        fb_t = mel_filterbank(n_mels=n_mels, n_fft=n_fft, sample_rate=sample_rate, fmin_hz=fmin_hz,
                              fmax_hz=fmax_hz, filter_edges=filter_edges, warp=alpha).T
        fb_t.flags.writeable = False
        out.append(fb_t)
    return tuple(out)


def _apply_floor(a: np.ndarray, floor: float | str) -> np.ndarray:
    if floor == "eps":
        return np.where(a == 0, np.finfo(np.float64).eps, a)
    return np.maximum(a, float(floor))


def cepstral_mean_normalize(features: np.ndarray) -> np.ndarray:
    """Subtract the per-coefficient mean over time (CMN, thesis Sec. 4.9).

    Apply per recording: a fixed channel (microphone) multiplies the spectrum,
    i.e. adds a constant to the log spectrum and to every cepstral vector, and
    the mean over the recording estimates and removes that constant.

    Parameters
    ----------
    features : (T, d) array

    Returns
    -------
    ndarray, shape (T, d), float64, with column means zero.
    """
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2 or f.shape[0] == 0:
        raise ValueError(f"features must be a non-empty (T, d) array, got shape {f.shape}")
    return f - f.mean(axis=0, keepdims=True)


def cepstral_mean_variance_normalize(features: np.ndarray, *, min_std: float = 1e-8) -> np.ndarray:
    """Per-coefficient mean *and variance* normalisation over time (CMVN), per recording.

    Beyond the thesis. CMN removes a fixed channel; dividing each coefficient by its standard
    deviation over the recording also evens out how strongly a voice (or a loudness habit)
    modulates it, so another speaker's feature ranges meet the training speaker's.

    Parameters
    ----------
    features : (T, d) array
    min_std : standard deviations below this (a constant coefficient) are raised to it.

    Returns
    -------
    ndarray, shape (T, d), float64, column means 0 and standard deviations 1 (constant columns 0).
    """
    f = cepstral_mean_normalize(features)
    return f / np.maximum(f.std(axis=0, keepdims=True), min_std)
