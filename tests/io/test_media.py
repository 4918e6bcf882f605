from __future__ import annotations

import numpy as np
import pytest

from hierface.errors import MediaError
from hierface.io import media
from tests.media_helpers import frame_index_of, numbered_frames, write_clip


def test_grid_clip_frames_fps_and_audio(grid_clips):
    for clip in grid_clips:
        info = media.probe(clip)
        assert info.fps == 25
        assert (info.width, info.height) == (360, 288)
        assert info.n_frames in (74, 75)
        assert info.audio_rate == 44100 and info.audio_channels == 2
        audio, rate = media.read_audio(clip)
        assert rate == 44100 and audio.ndim == 1 and audio.dtype == np.float32
        # the speech lasts as long as the video, to within a video frame
        assert abs(len(audio) / rate - info.n_frames / 25) < 0.05
        assert np.abs(audio).max() <= 1.0
        assert len(list(media.iter_frames(clip))) == info.n_frames


def test_random_access_matches_sequential_decode_on_grid(grid_clips):
    clip = grid_clips[0]
    frames = list(media.iter_frames(clip))
    for i in (0, 1, 12, 13, 40, len(frames) - 1):
        np.testing.assert_array_equal(media.read_frame(clip, i), frames[i])
    tail = list(media.iter_frames(clip, start=len(frames) - 5))
    assert len(tail) == 5
    np.testing.assert_array_equal(tail[0], frames[-5])


def test_seek_gives_exact_indices_on_long_generated_video(tmp_path):
    path = write_clip(tmp_path / "long.mp4", numbered_frames(110), gop=10)
    assert media.probe(path).n_frames == 110
    for i in (0, 9, 10, 57, 99, 109):
        assert frame_index_of(media.read_frame(path, i)) == i
    got = [frame_index_of(f) for f in media.iter_frames(path, start=33, stop=41)]
    assert got == list(range(33, 41))


def test_missing_corrupt_and_audio_less_files(tmp_path):
    with pytest.raises(MediaError, match="not found"):
        media.probe(tmp_path / "nope.mpg")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 100)
    with pytest.raises(MediaError):
        media.probe(junk)
    silent = write_clip(tmp_path / "silent.mp4", numbered_frames(5))
    assert not media.probe(silent).has_audio
    with pytest.raises(MediaError, match="no audio"):
        media.read_audio(silent)


def test_truncated_grid_clip_is_reported(grid_clips, tmp_path):
    data = grid_clips[0].read_bytes()
    cut = tmp_path / "cut.mpg"
    cut.write_bytes(data[: len(data) // 3])
    # a truncated MPEG stream decodes its first part; what matters is no crash
    # and fewer frames than the original
    info = media.probe(cut)
    assert 0 < info.n_frames < 75
