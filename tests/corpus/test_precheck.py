"""Input checks before the long work (hierface.corpus.precheck), on hand-made signals and real clips."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hierface.cli import main
from hierface.corpus.precheck import audio_warnings, check_clip, check_inputs
from hierface.errors import CorpusError, MediaError
from hierface.io import media
from tests.media_helpers import ffmpeg, write_clip

RATE = 16000


def _tone(seconds: float = 2.0, amp: float = 0.1) -> np.ndarray:
    t = np.arange(int(seconds * RATE)) / RATE
    return (amp * np.sin(2 * np.pi * 220 * t)).astype(np.float32)


def test_good_audio_has_no_warnings():
    assert audio_warnings(_tone(), RATE, name="x") == []


def test_clipped_loud_and_offset_audio_warn():
    clipped = np.clip(_tone(amp=3.0), -1, 1)
    msgs = " ".join(audio_warnings(clipped, RATE, name="x"))
    assert "clipped" in msgs and "loud" in msgs
    offset = _tone(amp=0.02) + 0.3
    assert any("DC offset" in m for m in audio_warnings(offset, RATE, name="x"))


@pytest.mark.parametrize("signal, words", [(np.zeros(RATE, np.float32), "silent"),
                                           (np.full(RATE, 0.4, np.float32), "DC only"),
                                           (_tone(0.05), "truncated")])
def test_audio_without_sound_is_refused(signal, words):
    with pytest.raises(MediaError, match=words):
        audio_warnings(signal, RATE, name="x")


@pytest.fixture(scope="module")
def grid_frames(grid_clips):
    return list(media.iter_frames(grid_clips[0])), media.read_audio(grid_clips[0])[0]


def test_real_clip_passes(grid_clips):
    c = check_clip(grid_clips[0])
    assert c.duration_s == pytest.approx(3.0, abs=0.05) and c.audio_rate == 44100
    assert 0.6 < c.speech_s < 2.5 and c.warnings == ()


def test_truncated_files_are_called_truncated(grid_clips, tmp_path):
    small = tmp_path / "cut.mpg"
    small.write_bytes(grid_clips[0].read_bytes()[:20000])
    with pytest.raises(MediaError, match="truncated"):
        check_clip(small)
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00garbage" * 1000)
    with pytest.raises(MediaError, match="truncated, damaged or not a video"):
        check_clip(junk)


def test_truncated_video_that_still_decodes_warns(grid_clips, tmp_path):
    whole = tmp_path / "whole.mp4"
    ffmpeg("-i", str(grid_clips[0]), "-c:v", "libx264", "-c:a", "aac", "-movflags", "+faststart", str(whole))
    half = tmp_path / "half.mp4"
    half.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    assert check_clip(whole).warnings == ()
    c = check_clip(half)
    assert any("looks truncated" in w and "ends at" in w for w in c.warnings)
    assert c.duration_s < 2.0


def test_no_audio_and_bad_frame_rate_are_refused(grid_frames, tmp_path):
    frames, audio = grid_frames
    silent = write_clip(tmp_path / "mute.mp4", frames[:50])
    with pytest.raises(MediaError, match="no audio stream"):
        check_clip(silent)
    slow = write_clip(tmp_path / "slow.mp4", frames[:20], fps=5, audio=audio[: 4 * 44100])
    with pytest.raises(MediaError, match="frame rate 5 fps"):
        check_clip(slow)


def test_too_little_speech_and_small_faces_are_refused(grid_clips, tmp_path):
    with pytest.raises(CorpusError, match="only .* s of speech"):
        check_inputs(grid_clips[:1], min_speech_s=20, face_frames=0)
    tiny = tmp_path / "tiny.mp4"  # the ~100-px GRID face shrunk to ~40 px in a frame of the same size
    ffmpeg("-i", str(grid_clips[0]), "-vf", "scale=144:116,pad=360:288:108:86", "-c:v", "libx264", "-c:a", "aac", str(tiny))
    with pytest.raises(CorpusError, match="face is only .* px wide|no face found"):
        check_inputs([tiny])
    ok = check_inputs(grid_clips[:2])
    assert all(80 < w < 130 for w in ok.face_widths_px)


def test_cli_refusals_are_one_line_within_10_seconds_and_write_nothing(grid_frames, grid_clips, tmp_path, capsys):
    frames, audio = grid_frames
    cases = {
        "mute": write_clip(tmp_path / "mute.mp4", frames[:50]),
        "cut": tmp_path / "cut.mpg",
    }
    cases["cut"].write_bytes(grid_clips[0].read_bytes()[:20000])
    for name, clip in cases.items():
        out = tmp_path / f"out_{name}"
        t = time.perf_counter()
        assert main(["-q", "corpus", "build", str(clip), "--out", str(out)]) != 0
        assert time.perf_counter() - t < 10
        err = capsys.readouterr().err
        assert err.count("hierface: error:") == 1 and "Traceback" not in err and str(clip) in err
        assert not out.exists()  # a build that never started writes nothing (no work/build_state.json)
