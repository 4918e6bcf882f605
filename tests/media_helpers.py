"""Writing small test videos with PyAV (MPEG-4 Part 2 video, AAC audio)."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np


def write_clip(path: Path, frames: list[np.ndarray], *, fps: int = 25, audio: np.ndarray | None = None,
               rate: int = 44100, gop: int = 12) -> Path:
    """Write RGB ``frames`` (and mono float ``audio``) to ``path``."""
    h, w = frames[0].shape[:2]
    with av.open(str(path), "w") as out:
        vs = out.add_stream("mpeg4", rate=fps)
        vs.width, vs.height, vs.pix_fmt = w, h, "yuv420p"
        vs.codec_context.gop_size = gop
        vs.codec_context.bit_rate = 4_000_000
        astream = None
        if audio is not None:
            astream = out.add_stream("aac", rate=rate)
            astream.layout = "mono"
        for f in frames:
            for pkt in vs.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                out.mux(pkt)
        for pkt in vs.encode():
            out.mux(pkt)
        if astream is not None:
            samples = np.asarray(audio, np.float32).reshape(1, -1)
            step = 1024
            for k, i in enumerate(range(0, samples.shape[1], step)):
                chunk = np.ascontiguousarray(samples[:, i:i + step])
                frame = av.AudioFrame.from_ndarray(chunk, format="flt", layout="mono")
                frame.sample_rate = rate
                frame.pts = i
                frame.time_base = Fraction(1, rate)
                for pkt in astream.encode(frame):
                    out.mux(pkt)
            for pkt in astream.encode():
                out.mux(pkt)
    return path


def numbered_frames(n: int, *, size=(96, 64)) -> list[np.ndarray]:
    """Frames that encode their index (< 110) in two grey blocks: tens left, units right."""
    w, h = size
    frames = []
    for i in range(n):
        f = np.empty((h, w, 3), np.uint8)
        f[:, : w // 2] = 20 + 20 * (i // 10)
        f[:, w // 2:] = 20 + 20 * (i % 10)
        frames.append(f)
    return frames


def frame_index_of(frame: np.ndarray) -> int:
    w = frame.shape[1]
    tens = (float(frame[:, 4: w // 2 - 4].mean()) - 20) / 20
    units = (float(frame[:, w // 2 + 4: -4].mean()) - 20) / 20
    return int(round(tens)) * 10 + int(round(units))


def ffmpeg(*args: str) -> None:
    """Run the FFmpeg shipped by ``imageio-ffmpeg`` (quiet; raises on failure)."""
    import subprocess

    import imageio_ffmpeg

    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", *args], check=True)


def join_clips(clips: list[Path], out: Path, *, height: int | None = None, fps: int | None = None,
               width: int | None = None) -> Path:
    """Concatenate ``clips`` (every frame and sample, FFmpeg's concat filter) into one H.264/AAC mono recording;
    optionally scaled to ``height`` (padded to ``width``) and resampled to ``fps``."""
    inputs = [a for c in clips for a in ("-i", str(c))]
    chain = "".join(f"[{k}:v:0][{k}:a:0]" for k in range(len(clips))) + f"concat=n={len(clips)}:v=1:a=1[v][a]"
    post = []
    if height is not None:
        post.append(f"scale=-2:{height}")
        if width is not None:
            post.append(f"pad={width}:{height}:(ow-iw)/2:0")
    if fps is not None:
        post.append(f"fps={fps}")
    graph = chain + (f";[v]{','.join(post)}[vo]" if post else "")
    ffmpeg(*inputs, "-filter_complex", graph, "-map", "[vo]" if post else "[v]", "-map", "[a]",
           "-c:v", "libx264", "-preset", "veryfast", "-crf", "20", "-pix_fmt", "yuv420p", "-c:a", "aac", "-ac", "1",
           "-movflags", "+faststart", str(out))
    return out
