"""Tests of the streaming MP4 writer."""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np
import pytest

from hierface.errors import MediaError
from hierface.io.encode import VideoWriter, write_video


def _frames(n, w, h):
    for i in range(n):
        f = np.zeros((h, w, 3), np.uint8)
        f[..., 0] = 20 + 4 * i
        f[..., 1] = 128
        f[..., 2] = 200 - 3 * i
        yield f


def _audio(seconds, rate):
    t = np.arange(int(seconds * rate)) / rate
    return (0.4 * np.sin(2 * np.pi * 330 * t)).astype(np.float32)


def test_clip_with_audio_reads_back(tmp_path):
    path = tmp_path / "clip.mp4"
    audio = _audio(1.6, 22050)
    with VideoWriter(path, fps=25, size=(64, 48), audio=audio, audio_rate=22050) as vw:
        for f in _frames(40, 64, 48):
            vw.write(f)
    assert vw.frames_written == 40
    with av.open(str(path)) as c:
        v = c.streams.video[0]
        a = c.streams.audio[0]
        assert v.codec_context.name == "h264"
        assert a.codec_context.name == "aac"
        assert v.average_rate == Fraction(25)
        assert (v.width, v.height) == (64, 48)
        assert v.codec_context.pix_fmt == "yuv420p"
        assert a.rate == 22050
        assert float(a.duration * a.time_base) == pytest.approx(1.6, abs=0.05)
        decoded = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(decoded) == 40
    # colours survive encoding (flat frames, crf 18)
    want = next(iter(_frames(1, 64, 48)))
    assert np.abs(decoded[0].astype(int) - want.astype(int)).mean() < 4
    with av.open(str(path)) as c:
        n_samples = sum(fr.samples for fr in c.decode(audio=0))
    # decoders keep the AAC priming samples, so allow a little slack
    assert n_samples / 22050 == pytest.approx(1.6, abs=0.08)


def test_odd_size_is_padded_to_even(tmp_path):
    path = tmp_path / "odd.mp4"
    n = write_video(path, _frames(5, 33, 21), fps=25)
    assert n == 5
    with av.open(str(path)) as c:
        v = c.streams.video[0]
        assert (v.width, v.height) == (34, 22)
        assert sum(1 for _ in c.decode(video=0)) == 5


def test_error_inside_block_leaves_no_file(tmp_path):
    path = tmp_path / "broken.mp4"
    with pytest.raises(KeyError):
        with VideoWriter(path, fps=25, size=(32, 32)) as vw:
            vw.write(np.zeros((32, 32, 3), np.uint8))
            raise KeyError("boom")
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []


def test_no_frames_is_an_error_and_no_file(tmp_path):
    path = tmp_path / "empty.mp4"
    with pytest.raises(MediaError, match="no frames"):
        with VideoWriter(path, fps=25, size=(32, 32)):
            pass
    assert list(tmp_path.iterdir()) == []


def test_wrong_frame_shape_is_refused(tmp_path):
    with pytest.raises(ValueError, match="frame must be"):
        with VideoWriter(tmp_path / "x.mp4", fps=25, size=(32, 32)) as vw:
            vw.write(np.zeros((30, 32, 3), np.uint8))
    assert list(tmp_path.iterdir()) == []


def test_audio_needs_a_rate():
    with pytest.raises(MediaError, match="audio_rate"):
        VideoWriter("x.mp4", fps=25, size=(32, 32), audio=np.zeros(100, np.int16))


def test_single_thread_encoding_is_a_function_of_the_frames(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(12)]
    paths = []
    for k in range(2):
        paths.append(tmp_path / f"t{k}.mp4")
        with VideoWriter(paths[-1], fps=25, size=(64, 48), threads=1) as vw:
            for f in frames:
                vw.write(f)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    with av.open(str(paths[0])) as c:
        assert sum(1 for _ in c.decode(video=0)) == 12
    with pytest.raises(ValueError, match="threads"):
        VideoWriter(tmp_path / "bad.mp4", fps=25, size=(64, 48), threads=0)
