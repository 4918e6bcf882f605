"""Loading speech: any file, any rate, any channels -> mono float32 at 16 kHz.

:func:`load_speech` reads WAV/FLAC/OGG/... with ``soundfile`` and anything
else FFmpeg understands (MP3, the MP2 track of an MPEG-1 video, AAC in MP4
...) with PyAV. Channels are averaged to mono; the rate is changed with
:func:`resample` (``scipy.signal.resample_poly``, a linear-phase polyphase FIR
whose delay it compensates, so sample ``n`` of the output is at time
``n / sample_rate`` just as in the input: resampling does not move speech
events relative to the video).

Internal rate: :data:`SPEECH_RATE` = 16 kHz. The 20 ms frame is then exactly
320 samples, the 512-point FFT covers 0-8 kHz, which holds all the speech
information the mel filterbank uses, and 44.1 kHz GRID audio reduces by the
exact ratio 160/441.

Timing: for a file with a video stream, the audio is shifted so that sample 0
is the start time of the first video frame (the container's stream start
times; zero for GRID), padding the head by mirroring or dropping samples.
:func:`fit_length` pads or trims the tail to a frame count; see
:mod:`hierface.speech.mfcc` for the alignment convention.

Checks (:func:`check_speech`), each an :class:`~hierface.errors.AudioError`
saying what to do: unreadable file, no audio stream, empty signal, NaN/inf,
silent (RMS below -60 dBFS), or shorter than 3 parameter frames (60 ms).
"""

from __future__ import annotations

import logging
import math
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from hierface.errors import AudioError

__all__ = [
    "SPEECH_RATE",
    "SILENCE_DBFS",
    "MIN_FRAMES",
    "load_speech",
    "to_mono",
    "resample",
    "rms_dbfs",
    "check_speech",
    "fit_length",
]

log = logging.getLogger(__name__)

#: internal sampling rate of speech, Hz
SPEECH_RATE = 16000
#: signals whose RMS is below this level (dB re full scale 1.0) are "silent"
SILENCE_DBFS = -60.0
#: minimum length of speech in 50 Hz parameter frames
MIN_FRAMES = 3


def to_mono(samples: np.ndarray, *, channel_axis: int = -1) -> np.ndarray:
    """Average the channels of ``samples`` to one; 1-D input is returned as float32.

    Parameters
    ----------
    samples : (n,) or 2-D array
    channel_axis : int
        The axis holding channels (soundfile gives ``(n, channels)``: -1).
    """
    a = np.asarray(samples)
    if a.ndim == 1:
        return a.astype(np.float32, copy=False)
    if a.ndim != 2:
        raise AudioError(f"audio must be 1-D or 2-D (samples x channels), got shape {a.shape}")
    return a.astype(np.float32, copy=False).mean(axis=channel_axis, dtype=np.float64).astype(np.float32)


def resample(signal: np.ndarray, *, orig_rate: int, target_rate: int = SPEECH_RATE) -> np.ndarray:
    """Change the sampling rate with ``scipy.signal.resample_poly`` (exact rational ratio).

    ``up / down = target_rate / orig_rate`` in lowest terms; the default
    Kaiser-windowed (beta 5) anti-aliasing filter. Output length is
    ``ceil(n * up / down)``; time zero stays at sample zero.

    Parameters
    ----------
    signal : (n,) array
    orig_rate, target_rate : int
        Rates in Hz (whole numbers).

    Returns
    -------
    ndarray, shape (m,), float32
    """
    if orig_rate <= 0 or target_rate <= 0:
        raise AudioError(f"sample rates must be positive, got {orig_rate} -> {target_rate} Hz")
    x = np.asarray(signal, dtype=np.float32)
    if int(orig_rate) == int(target_rate):
        return x
    ratio = Fraction(int(target_rate), int(orig_rate))
    from scipy.signal import resample_poly  # imported here: scipy.signal takes ~0.4 s to import

    y = resample_poly(x.astype(np.float64), ratio.numerator, ratio.denominator)
    return y.astype(np.float32)


def rms_dbfs(signal: np.ndarray) -> float:
    """RMS level in dB relative to a full-scale (1.0) constant; ``-inf`` for all zeros."""
    x = np.asarray(signal, dtype=np.float64)
    ms = float(np.mean(x * x)) if x.size else 0.0
    return 10.0 * math.log10(ms) if ms > 0 else -math.inf


def check_speech(
    signal: np.ndarray,
    *,
    sample_rate: float,
    min_frames: int = MIN_FRAMES,
    rate: float = 50.0,
    silence_dbfs: float = SILENCE_DBFS,
    source: str = "audio",
) -> np.ndarray:
    """Return ``signal`` as mono float32 if it is usable speech, else raise :class:`AudioError`.

    Parameters
    ----------
    signal : (n,) array
    sample_rate : float
        Hz.
    min_frames : int
        Minimum duration in frames of ``1 / rate`` s (default 3 x 20 ms).
    silence_dbfs : float
        RMS level (dBFS) below which the signal counts as silent.
    source : str
        Name used in messages (e.g. the file path).
    """
    x = np.asarray(signal)
    if x.ndim != 1:
        raise AudioError(f"{source}: expected mono 1-D samples, got shape {x.shape}; use to_mono() first")
    if x.size == 0:
        raise AudioError(f"{source}: the audio is empty; give a recording that contains speech")
    if not np.all(np.isfinite(x)):
        raise AudioError(f"{source}: the audio contains NaN or infinite samples; re-export it")
    need = min_frames * sample_rate / rate
    if x.size < need:
        raise AudioError(
            f"{source}: the audio is {x.size / sample_rate * 1000:.1f} ms long; at least "
            f"{need / sample_rate * 1000:.0f} ms ({min_frames} frames of {1000 / rate:.0f} ms) is needed"
        )
    level = rms_dbfs(x)
    if level < silence_dbfs:
        raise AudioError(
            f"{source}: the audio is silent (RMS {level:.1f} dBFS, below {silence_dbfs:.0f} dBFS); "
            "check the recording level or that the right track was chosen"
        )
    return x.astype(np.float32, copy=False)


def fit_length(signal: np.ndarray, n_samples: int) -> np.ndarray:
    """Trim the tail of ``signal``, or pad it by mirroring its last samples, to ``n_samples``."""
    x = np.asarray(signal)
    if n_samples <= x.size:
        return x[:n_samples]
    if x.size < 2:
        return np.concatenate([x, np.zeros(n_samples - x.size, dtype=x.dtype)])
    return np.pad(x, (0, n_samples - x.size), mode="reflect")


def _read_soundfile(path: Path) -> tuple[np.ndarray, int] | None:
    try:
        import soundfile as sf
    except ImportError:  # pragma: no cover - soundfile is a dependency
        return None
    try:
        data, rate = sf.read(str(path), dtype="float32", always_2d=True)
    except (sf.LibsndfileError, RuntimeError, TypeError, ValueError):
        return None
    return to_mono(data, channel_axis=1), int(rate)


def _frame_to_float(frame) -> np.ndarray:  # noqa: ANN001 - av.AudioFrame
    """One decoded frame as float32 ``(channels, samples)``."""
    a = frame.to_ndarray()
    fmt = frame.format
    n_ch = len(frame.layout.channels)
    if not fmt.is_planar:  # packed: (1, samples * channels) interleaved
        a = a.reshape(-1, n_ch).T
    kind = a.dtype.kind
    if kind == "f":
        return a.astype(np.float32, copy=False)
    if kind == "i":
        return (a.astype(np.float32) / float(2 ** (8 * a.dtype.itemsize - 1))).astype(np.float32)
    if kind == "u":  # u8: offset binary
        half = float(2 ** (8 * a.dtype.itemsize - 1))
        return ((a.astype(np.float32) - half) / half).astype(np.float32)
    raise AudioError(f"unsupported audio sample format {fmt.name}")


def _read_av(path: Path, *, align_to_video: bool) -> tuple[np.ndarray, int]:
    import av

    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise AudioError(
            f"{path}: cannot be read as audio ({exc}); give a WAV, FLAC, MP3 or a video with a sound track"
        ) from None
    with container:
        if not container.streams.audio:
            raise AudioError(f"{path}: has no audio stream; hierface needs the speech track")
        stream = container.streams.audio[0]
        rate = int(stream.codec_context.sample_rate or stream.rate or 0)
        chunks: list[np.ndarray] = []
        first_time: float | None = None
        try:
            for frame in container.decode(stream):
                if first_time is None and frame.time is not None:
                    first_time = float(frame.time)
                chunks.append(to_mono(_frame_to_float(frame), channel_axis=0))
                rate = int(frame.sample_rate) or rate
        except av.error.FFmpegError as exc:
            raise AudioError(f"{path}: the audio track is corrupt after {len(chunks)} frames ({exc})") from None
        video_start: float | None = None
        if align_to_video and container.streams.video:
            vs = container.streams.video[0]
            if vs.start_time is not None and vs.time_base is not None:
                video_start = float(vs.start_time * vs.time_base)
    if not chunks:
        raise AudioError(f"{path}: the audio track holds no samples")
    x = np.concatenate(chunks)
    if video_start is not None and first_time is not None and rate > 0:
        shift = int(round((first_time - video_start) * rate))
        if shift > 0:  # audio starts after the first video frame: pad the head
            log.debug("%s: audio starts %d samples after the video; padding the head", path, shift)
            x = np.pad(x, (shift, 0), mode="reflect") if x.size > shift else np.pad(x, (shift, 0))
        elif shift < 0:  # audio starts before the video: drop the lead-in
            log.debug("%s: audio starts %d samples before the video; trimming the head", path, -shift)
            x = x[-shift:]
    return x.astype(np.float32, copy=False), rate


def load_speech(
    path: str | os.PathLike,
    *,
    sample_rate: int = SPEECH_RATE,
    align_to_video: bool = True,
    check: bool = True,
) -> tuple[np.ndarray, int]:
    """Read the speech in ``path`` as mono float32 at ``sample_rate``.

    Parameters
    ----------
    path : path-like
        An audio file ``soundfile`` can read, or any file with an audio
        stream that FFmpeg (PyAV) can decode, including video files.
    sample_rate : int
        Output rate in Hz; default :data:`SPEECH_RATE` (16 kHz).
    align_to_video : bool
        For files with a video stream, make sample 0 coincide with the start
        of the first video frame (see the module docstring).
    check : bool
        Apply :func:`check_speech` (empty, silent, too short).

    Returns
    -------
    signal : ndarray, shape (n,), float32
    sample_rate : int
        The rate of ``signal`` (the ``sample_rate`` asked for).

    Raises
    ------
    AudioError
        Missing or unreadable file, no audio stream, or unusable speech.
    """
    path = Path(path)
    if not path.is_file():
        raise AudioError(f"{path}: no such file; check the path")
    got = _read_soundfile(path)
    if got is None:
        got = _read_av(path, align_to_video=align_to_video)
    x, rate = got
    if rate <= 0:
        raise AudioError(f"{path}: the file does not state a sample rate")
    if x.size == 0:
        raise AudioError(f"{path}: the audio is empty; give a recording that contains speech")
    x = resample(x, orig_rate=rate, target_rate=sample_rate)
    log.debug("%s: %d samples at %d Hz -> %d at %d Hz", path, got[0].size, rate, x.size, sample_rate)
    if check:
        x = check_speech(x, sample_rate=sample_rate, source=str(path))
    return x, int(sample_rate)
