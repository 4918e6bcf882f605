"""Decoding video frames and audio with PyAV.

Frames come out as ``(H, W, 3)`` uint8 RGB, numbered from 0 in decode order.
Audio comes out as mono float32 in [-1, 1] at the file's *native* sample rate
(channels are averaged; nothing is resampled here). Every decoding problem is
turned into a :class:`~hierface.errors.MediaError` that names the file.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import av
import numpy as np

from hierface.errors import MediaError

log = logging.getLogger(__name__)

_AV_ERRORS: tuple[type[BaseException], ...] = (av.error.FFmpegError, OSError, ValueError, IndexError)


@dataclass(frozen=True)
class MediaInfo:
    """What a media file holds, measured by decoding it.

    Attributes
    ----------
    path : Path
    fps : Fraction
        Nominal video frame rate.
    n_frames : int
        Frames actually decoded (container metadata is not trusted).
    width, height : int
    audio_rate : int or None
        Native audio sample rate, ``None`` when the file has no audio stream.
    audio_channels : int or None
    n_audio_samples : int or None
        Decoded audio samples (per channel).
    """

    path: Path
    fps: Fraction
    n_frames: int
    width: int
    height: int
    audio_rate: int | None
    audio_channels: int | None
    n_audio_samples: int | None

    @property
    def duration_s(self) -> float:
        return self.n_frames / float(self.fps)

    @property
    def has_audio(self) -> bool:
        return self.audio_rate is not None


def _open(path: str | os.PathLike) -> av.container.InputContainer:
    path = Path(path)
    if not path.exists():
        raise MediaError(f"{path}: file not found")
    if path.is_dir():
        raise MediaError(f"{path}: is a directory, expected a video file")
    try:
        return av.open(str(path))
    except _AV_ERRORS as exc:
        raise MediaError(f"{path}: cannot be read as a video: the file is truncated, damaged or not a video "
                         f"({exc}); re-export or re-copy it") from None


def _video_stream(container: av.container.InputContainer, path: Path) -> av.video.stream.VideoStream:
    if not container.streams.video:
        raise MediaError(f"{path}: has no video stream")
    stream = container.streams.video[0]
    stream.thread_type = "AUTO"
    return stream


def _frame_rate(stream, path: Path) -> Fraction:
    fps = stream.average_rate or stream.base_rate or stream.guessed_rate
    if not fps:
        raise MediaError(f"{path}: the video stream has no frame rate")
    return Fraction(fps)


def probe(path: str | os.PathLike) -> MediaInfo:
    """Decode ``path`` once (video and audio) and report what it holds."""
    path = Path(path)
    with _open(path) as container:
        stream = _video_stream(container, path)
        fps = _frame_rate(stream, path)
        width, height = stream.codec_context.width, stream.codec_context.height
        n_frames = 0
        try:
            for packet in container.demux(stream):
                n_frames += len(packet.decode())
        except _AV_ERRORS as exc:
            raise MediaError(f"{path}: video is corrupt after frame {n_frames} ({exc})") from None
    if n_frames == 0:
        raise MediaError(f"{path}: no video frame could be decoded (corrupt or empty file)")
    rate = channels = n_samples = None
    with _open(path) as container:
        if container.streams.audio:
            astream = container.streams.audio[0]
            rate, channels = astream.codec_context.sample_rate, astream.codec_context.channels
            n_samples = 0
            try:
                for frame in container.decode(astream):
                    n_samples += frame.samples
            except _AV_ERRORS as exc:
                raise MediaError(f"{path}: audio is corrupt after {n_samples} samples ({exc})") from None
    return MediaInfo(path, Fraction(fps), n_frames, width, height, rate, channels, n_samples)


def iter_frames(path: str | os.PathLike, *, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
    """Yield RGB frames ``start`` .. ``stop - 1`` (decode-order indices from 0).

    For ``start > 0`` the reader seeks to a keyframe some way before the wanted
    frame and numbers frames from their timestamps. Some containers (MPEG
    program streams among them) seek imprecisely and may land *after* the
    target; then it seeks further back, and finally decodes from the start, so
    the indices are always exact.
    """
    path = Path(path)
    margins_s = (1.0, 10.0, 60.0, None) if start > 0 else (None,)
    for margin in margins_s:
        with _open(path) as container:
            stream = _video_stream(container, path)
            fps = _frame_rate(stream, path)
            t0 = stream.start_time if stream.start_time is not None else 0
            index: int | None = 0
            if margin is not None:
                seconds = max(0.0, start / float(fps) - margin)
                if seconds <= 0.0:
                    continue  # seeking to 0 gains nothing; try the next margin / plain decode
                container.seek(int(seconds / stream.time_base) + t0, stream=stream, backward=True, any_frame=False)
                index = None
            try:
                for frame in container.decode(stream):
                    if index is None:
                        if frame.pts is None:
                            break  # no timestamps: fall back to decoding from the start
                        index = int(round(float((frame.pts - t0) * stream.time_base * fps)))
                        if index > start:
                            break  # overshot: seek further back
                    if stop is not None and index >= stop:
                        return
                    if index >= start:
                        yield frame.to_ndarray(format="rgb24")
                    index += 1
                else:
                    return
            except _AV_ERRORS as exc:
                raise MediaError(f"{path}: video is corrupt at frame {index} ({exc})") from None
    raise MediaError(f"{path}: cannot position the decoder at frame {start}")  # pragma: no cover


def read_frame(path: str | os.PathLike, index: int) -> np.ndarray:
    """Decode one frame by index."""
    for frame in iter_frames(path, start=index, stop=index + 1):
        return frame
    raise MediaError(f"{path}: has no frame {index}")


def frame_near(path: str | os.PathLike, seconds: float) -> np.ndarray:
    """The first frame decodable at or before ``seconds`` (a keyframe; fast, but not frame-exact)."""
    path = Path(path)
    with _open(path) as container:
        stream = _video_stream(container, path)
        t0 = stream.start_time if stream.start_time is not None else 0
        try:
            if seconds > 0:
                container.seek(int(seconds / stream.time_base) + t0, stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                return frame.to_ndarray(format="rgb24")
        except _AV_ERRORS as exc:
            raise MediaError(f"{path}: video cannot be decoded near {seconds:.2f} s ({exc}); the file is damaged") from None
    if seconds > 0:
        return frame_near(path, 0.0)
    raise MediaError(f"{path}: no video frame can be decoded; the file is truncated or damaged")


def read_audio(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """Decode the first audio stream as mono float32 at its native rate.

    Returns
    -------
    samples : ndarray, shape (n,), float32 in [-1, 1]
        The mean of all channels.
    rate : int
        Samples per second.
    """
    path = Path(path)
    with _open(path) as container:
        if not container.streams.audio:
            raise MediaError(f"{path}: has no audio stream; hierface needs the speech track")
        stream = container.streams.audio[0]
        rate = stream.codec_context.sample_rate
        # Convert to planar float and average the channels ourselves: FFmpeg's
        # mono down-mix scales by sqrt(2) and can exceed [-1, 1].
        resampler = av.AudioResampler(format="fltp", rate=rate)
        chunks: list[np.ndarray] = []
        try:
            for frame in container.decode(stream):
                for out in resampler.resample(frame):
                    chunks.append(out.to_ndarray().mean(axis=0))
            for out in resampler.resample(None):
                chunks.append(out.to_ndarray().mean(axis=0))
        except _AV_ERRORS as exc:
            raise MediaError(f"{path}: audio is corrupt ({exc})") from None
    if not chunks:
        raise MediaError(f"{path}: the audio stream holds no samples")
    return np.concatenate(chunks).astype(np.float32, copy=False), int(rate)


@dataclass(frozen=True)
class QuickInfo:
    """Stream facts read from the container header, without decoding."""

    path: Path
    fps: Fraction
    width: int
    height: int
    audio_rate: int | None
    audio_channels: int | None
    duration_s: float | None


def _stated_duration(container, stream) -> float | None:
    """The duration the header states: the video stream's, else the container's (seconds), else None."""
    if stream.duration is not None and stream.time_base is not None:
        return float(stream.duration * stream.time_base)
    if container.duration is not None:
        return container.duration / 1_000_000
    return None


def quick_info(path: str | os.PathLike) -> QuickInfo:
    """Open ``path`` and read its stream parameters (fast; frame counts are not exact)."""
    path = Path(path)
    with _open(path) as container:
        stream = _video_stream(container, path)
        fps = _frame_rate(stream, path)
        duration = _stated_duration(container, stream)
        rate = channels = None
        if container.streams.audio:
            a = container.streams.audio[0].codec_context
            rate, channels = a.sample_rate, a.channels
        return QuickInfo(path, Fraction(fps), stream.codec_context.width, stream.codec_context.height,
                         rate, channels, duration)


@dataclass(frozen=True)
class StreamScan:
    """What a quick pass over a file's packets finds (video is demuxed, not decoded; audio is decoded).

    Attributes
    ----------
    path : Path
    fps : Fraction
    width, height : int
    container_duration_s : float or None
        The duration the container header states.
    video_end_s : float
        End time of the last video packet (start time of the stream = 0).
    n_video_packets : int
        Video packets read (one per frame for the usual codecs).
    audio_rate : int or None
        ``None`` when the file has no audio stream.
    audio : ndarray (n,) float32 or None
        Decoded mono audio (mean of the channels) in [-1, 1].
    error : str or None
        Why reading stopped early, if it did.
    """

    path: Path
    fps: Fraction
    width: int
    height: int
    container_duration_s: float | None
    video_end_s: float
    n_video_packets: int
    audio_rate: int | None
    audio: np.ndarray | None
    error: str | None = None

    @property
    def audio_s(self) -> float:
        """Seconds of decoded audio (0 without an audio stream)."""
        return 0.0 if self.audio is None or not self.audio_rate else len(self.audio) / self.audio_rate


def _to_mono(arrays: list[np.ndarray], *, planar: bool, n_channels: int) -> np.ndarray:
    """Decoded audio frames' arrays (one stream, one format) as mono float32 in [-1, 1]."""
    a = np.concatenate(arrays, axis=1)
    if not planar:
        a = a.reshape(-1, max(1, n_channels)).T
    if np.issubdtype(a.dtype, np.integer):
        info = np.iinfo(a.dtype)
        a = (a.astype(np.float32) - (info.max + 1 + info.min) / 2) / (info.max + 1)
    return a.astype(np.float32, copy=False).mean(axis=0, dtype=np.float32)


def scan(path: str | os.PathLike) -> StreamScan:
    """Read every packet of ``path`` once: video timing without decoding, audio decoded.

    Much faster than :func:`probe` (no video decoding), so it suits checking
    inputs before long work. A read error part-way is recorded in
    :attr:`StreamScan.error` rather than raised, so the caller can say how far
    the file is readable.
    """
    path = Path(path)
    with _open(path) as container:
        vstream = _video_stream(container, path)
        fps = _frame_rate(vstream, path)
        duration = _stated_duration(container, vstream)
        astream = container.streams.audio[0] if container.streams.audio else None
        tb = vstream.time_base
        t0 = vstream.start_time or 0
        end, n_packets, chunks, error, layout = 0.0, 0, [], None, None
        streams = [vstream] + ([astream] if astream is not None else [])
        try:
            for packet in container.demux(*streams):
                if packet.stream.index == vstream.index:
                    if packet.pts is None or packet.size == 0:
                        continue
                    n_packets += 1
                    step = float(packet.duration * tb) if packet.duration else 1.0 / float(fps)
                    end = max(end, float((packet.pts - t0) * tb) + step)
                else:
                    for frame in packet.decode():
                        if layout is None:
                            layout = (frame.format.is_planar, len(frame.layout.channels))
                        chunks.append(frame.to_ndarray())
        except _AV_ERRORS as exc:
            error = str(exc)
        audio = None if astream is None else np.zeros(0, np.float32)
        if chunks:
            audio = _to_mono(chunks, planar=layout[0], n_channels=layout[1])
        return StreamScan(path, fps, vstream.codec_context.width, vstream.codec_context.height, duration, end,
                          n_packets, astream.codec_context.sample_rate if astream is not None else None, audio, error)
