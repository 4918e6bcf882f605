"""Streaming MP4 writer: H.264 (yuv420p) video with an optional AAC audio track.

Frames are encoded as they arrive, so a long video never sits in memory. The
file is written under a temporary name beside the target and renamed into
place only when the writer closes without an error: a crash or an exception
inside the ``with`` block leaves no half-written file behind.

PyAV's wheel ships ``libx264`` and FFmpeg's native ``aac`` encoder, so no
external ``ffmpeg`` process is needed.

Examples
--------
>>> with VideoWriter("out.mp4", fps=25, size=(360, 288),
...                  audio=samples, audio_rate=22050) as vw:  # doctest: +SKIP
...     for frame in frames:
...         vw.write(frame)
"""

from __future__ import annotations

import contextlib
import logging
import os
from fractions import Fraction
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from hierface.errors import MediaError
from hierface.io.files import atomic_path

log = logging.getLogger(__name__)

__all__ = ["VideoWriter", "write_video"]

_AUDIO_CHUNK = 4096  # samples per audio frame handed to the AAC encoder


def _as_fraction(fps: float | int | Fraction) -> Fraction:
    if isinstance(fps, Fraction):
        return fps
    if isinstance(fps, int):
        return Fraction(fps, 1)
    return Fraction(fps).limit_denominator(1001)


class VideoWriter:
    """Write RGB frames (and optionally one audio track) to an MP4 file.

    Parameters
    ----------
    path
        Target ``.mp4`` file. It appears only when the writer closes successfully.
    fps
        Frame rate in frames per second (e.g. ``25``).
    size
        Frame size ``(W, H)`` in pixels of the frames passed to :meth:`write`.
        Odd sizes are allowed: frames are padded on the right/bottom by edge
        replication to the next even size, because yuv420p needs even sizes;
        :attr:`encoded_size` gives the size in the file.
    audio
        Optional audio samples, shape ``(N,)`` (mono) or ``(N, C)``; int16 or
        float in ``[-1, 1]``. Encoded as AAC and muxed with the video. The
        audio track keeps its own length (it is not cut to the video).
    audio_rate
        Sample rate of ``audio`` in Hz; required when ``audio`` is given.
    crf
        x264 constant rate factor (0 lossless .. 51 worst; 18 is visually
        near-lossless).
    preset
        x264 speed preset (``"ultrafast"`` .. ``"veryslow"``).
    audio_bitrate
        AAC bit rate in bits per second.
    threads
        x264 encoder threads (default: x264's own choice, ~1.5 per core). With
        several threads x264's output can differ from run to run when the
        machine is busy (a few macroblocks, then everything predicted from
        them); ``threads=1`` removes that source of variation.

    Raises
    ------
    MediaError
        If the encoder cannot be opened or the audio is malformed.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        fps: float | int | Fraction,
        size: tuple[int, int],
        audio: np.ndarray | None = None,
        audio_rate: int | None = None,
        crf: int = 18,
        preset: str = "medium",
        audio_bitrate: int = 96_000,
        threads: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.fps = _as_fraction(fps)
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        w, h = (int(size[0]), int(size[1]))
        if w < 2 or h < 2:
            raise ValueError(f"frame size must be at least 2x2, got {size}")
        self.size = (w, h)
        self.encoded_size = (w + (w & 1), h + (h & 1))
        self.crf = int(crf)
        self.preset = preset
        self.audio_bitrate = int(audio_bitrate)
        if threads is not None and int(threads) < 1:
            raise ValueError(f"threads must be >= 1 (or None for x264's default), got {threads}")
        self.threads = None if threads is None else int(threads)
        self._audio = self._prepare_audio(audio, audio_rate)
        self.audio_rate = int(audio_rate) if audio is not None else None
        self.frames_written = 0
        self._audio_pos = 0
        self._stack: contextlib.ExitStack | None = None
        self._container = None
        self._vstream = None
        self._astream = None

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _prepare_audio(audio: np.ndarray | None, rate: int | None) -> np.ndarray | None:
        if audio is None:
            return None
        if rate is None or int(rate) <= 0:
            raise MediaError("audio was given without a positive audio_rate; pass audio_rate=<Hz>")
        a = np.asarray(audio)
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[1] not in (1, 2):
            raise MediaError(f"audio must have shape (N,) or (N, 1|2), got {np.shape(audio)}")
        if a.dtype == np.int16:
            f = a.astype(np.float32) / 32768.0
        elif np.issubdtype(a.dtype, np.floating):
            f = np.clip(a.astype(np.float32), -1.0, 1.0)
        else:
            raise MediaError(f"audio must be int16 or float, got dtype {a.dtype}")
        if not np.all(np.isfinite(f)):
            raise MediaError("audio contains NaN or infinite samples")
        # planar layout (channels, samples) for the 'fltp' AAC encoder
        return np.ascontiguousarray(f.T)

    def __enter__(self) -> "VideoWriter":
        self.open()
        return self

    def open(self) -> None:
        """Open the encoder (called by ``with``; call :meth:`close` yourself otherwise)."""
        import av

        if self._stack is not None:
            raise RuntimeError("VideoWriter is already open")
        stack = contextlib.ExitStack()
        try:
            tmp = stack.enter_context(atomic_path(self.path))
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # a normal file once published, not mkstemp's 0600
            container = av.open(str(tmp), mode="w", format="mp4", options={"movflags": "+faststart"})
            stack.callback(container.close)
            vs = container.add_stream("libx264", rate=self.fps)
            vs.width, vs.height = self.encoded_size
            vs.pix_fmt = "yuv420p"
            vs.codec_context.time_base = 1 / self.fps
            vs.options = {"crf": str(self.crf), "preset": self.preset}
            if self.threads is not None:
                vs.options = {**vs.options, "threads": str(self.threads)}
            self._vstream = vs
            if self._audio is not None:
                layout = "mono" if self._audio.shape[0] == 1 else "stereo"
                ast = container.add_stream("aac", rate=self.audio_rate, layout=layout)
                ast.bit_rate = self.audio_bitrate
                self._astream = ast
            self._container = container
        except BaseException as exc:
            stack.close()
            if isinstance(exc, av.error.FFmpegError):
                raise MediaError(f"{self.path}: cannot open the MP4 encoder ({exc})") from None
            raise
        self._stack = stack
        self.frames_written = 0
        self._audio_pos = 0

    # ------------------------------------------------------------------ write
    def write(self, frame: np.ndarray) -> None:
        """Encode one frame, shape ``(H, W, 3)`` uint8 RGB with ``(W, H) == size``."""
        import av

        if self._container is None:
            raise RuntimeError("VideoWriter is not open; use it as a context manager")
        frame = np.asarray(frame)
        w, h = self.size
        if frame.shape != (h, w, 3) or frame.dtype != np.uint8:
            raise ValueError(f"frame must be ({h}, {w}, 3) uint8 RGB, got {frame.shape} {frame.dtype}")
        ew, eh = self.encoded_size
        if (ew, eh) != (w, h):
            frame = np.pad(frame, ((0, eh - h), (0, ew - w), (0, 0)), mode="edge")
        # RGB -> yuv420p by OpenCV (BT.601, limited range: the conversion FFmpeg makes of rgb24 by default,
        # within 1 grey level of luma and a few of chroma; ~5x less CPU than FFmpeg's swscale at 360x288),
        # wrapped without a copy: x264 has read it by the time encode() returns
        yuv = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2YUV_I420)
        vf = av.VideoFrame.from_numpy_buffer(yuv, format="yuv420p")
        vf.pts = self.frames_written
        for packet in self._vstream.encode(vf):
            self._container.mux(packet)
        self.frames_written += 1
        # keep the audio roughly interleaved with the video as we go
        if self._audio is not None:
            t = self.frames_written / self.fps
            self._write_audio_until(int(t * self.audio_rate))

    def _write_audio_until(self, stop: int) -> None:
        import av

        a = self._audio
        stop = min(stop, a.shape[1])
        layout = "mono" if a.shape[0] == 1 else "stereo"
        while self._audio_pos < stop:
            end = min(self._audio_pos + _AUDIO_CHUNK, stop)
            af = av.AudioFrame.from_ndarray(np.ascontiguousarray(a[:, self._audio_pos:end]), format="fltp", layout=layout)
            af.sample_rate = self.audio_rate
            af.pts = self._audio_pos
            af.time_base = Fraction(1, self.audio_rate)
            for packet in self._astream.encode(af):
                self._container.mux(packet)
            self._audio_pos = end

    # ------------------------------------------------------------------ close
    def close(self, *, success: bool = True) -> None:
        """Flush the encoders and publish the file (or discard it if ``success`` is false)."""
        stack, self._stack = self._stack, None
        if stack is None:
            return
        try:
            if success:
                if self.frames_written == 0:
                    raise MediaError(f"{self.path}: no frames were written; an MP4 needs at least one frame")
                for packet in self._vstream.encode(None):
                    self._container.mux(packet)
                if self._audio is not None:
                    self._write_audio_until(self._audio.shape[1])
                    for packet in self._astream.encode(None):
                        self._container.mux(packet)
                log.debug("wrote %s: %d frames at %s fps", self.path, self.frames_written, self.fps)
        except BaseException:
            self._container = None
            stack.__exit__(*_exc_info_placeholder())
            raise
        self._container = None
        if success:
            stack.close()
        else:
            stack.__exit__(*_exc_info_placeholder())

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close(success=exc_type is None)


class _Abort(Exception):
    """Raised into the atomic-path context so that it discards the temporary file."""


def _exc_info_placeholder() -> tuple[type[BaseException], BaseException, None]:
    err = _Abort()
    return (_Abort, err, None)


def write_video(
    path: str | os.PathLike,
    frames,
    *,
    fps: float | int | Fraction,
    size: tuple[int, int] | None = None,
    audio: np.ndarray | None = None,
    audio_rate: int | None = None,
    crf: int = 18,
    preset: str = "medium",
) -> int:
    """Write an iterable of RGB frames to ``path``; return the number of frames written.

    ``size`` defaults to the size of the first frame. See :class:`VideoWriter`.
    """
    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        raise MediaError(f"{path}: no frames to write") from None
    first = np.asarray(first)
    if size is None:
        size = (first.shape[1], first.shape[0])
    with VideoWriter(path, fps=fps, size=size, audio=audio, audio_rate=audio_rate, crf=crf, preset=preset) as vw:
        vw.write(first)
        for fr in it:
            vw.write(fr)
        return vw.frames_written
