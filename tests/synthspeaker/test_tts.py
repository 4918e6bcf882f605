"""Tests of the espeak-ng text-to-speech wrapper."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.synthspeaker.tts import SpeechSynthError, sample_rate, synthesize


def test_audio_and_phoneme_events():
    u = synthesize("Place blue at F two now.")
    assert u.rate == sample_rate() == 22050
    assert u.audio.dtype == np.int16 and u.audio.ndim == 1
    assert u.duration > 0.8
    assert np.abs(u.audio.astype(np.int32)).max() > 1000  # not silent
    starts = np.array([p.start for p in u.phonemes])
    ends = np.array([p.end for p in u.phonemes])
    assert len(starts) >= 12
    assert np.all(np.diff(starts) > 0)
    assert np.all(ends > starts)
    assert starts[0] >= 0 and ends[-1] <= u.duration + 1e-9
    names = [p.phoneme for p in u.phonemes]
    assert names[0] == "p" and "b" in names and "f" in names
    assert [w.word for w in u.words] == ["Place", "blue", "at", "F", "two", "now"]
    for w in u.words:
        assert 0 <= w.start < w.end <= u.duration


def test_events_point_at_sound():
    u = synthesize("Ah")
    vowel = [p for p in u.phonemes if not p.phoneme.startswith("_")][0]
    a, b = int(vowel.start * u.rate), int(vowel.end * u.rate)
    loud = np.abs(u.audio[a:b].astype(np.float64)).mean()
    assert loud > 5 * (np.abs(u.audio[-200:].astype(np.float64)).mean() + 1)


def test_rate_changes_length():
    slow = synthesize("bin red by g nine soon", rate=120)
    fast = synthesize("bin red by g nine soon", rate=240)
    assert slow.duration > 1.4 * fast.duration
    # espeak keeps wave-generator state between calls: a repeat is close, not bit-exact
    again = synthesize("bin red by g nine soon", rate=120)
    assert abs(len(again.audio) - len(slow.audio)) < 0.01 * len(slow.audio)
    assert [p.phoneme for p in again.phonemes] == [p.phoneme for p in slow.phonemes]


def test_fresh_process_reproduces_audio():
    from hierface.synthspeaker.generate import _speak_all

    jobs = [("bin red by g nine soon", "en-us", 150, 50, 50), ("hello there", "en", 170, 45, 50)]
    a = _speak_all(jobs)
    b = _speak_all(jobs)
    for (xa, *_), (xb, *_) in zip(a, b):
        np.testing.assert_array_equal(xa, xb)


def test_voices_and_pitch():
    us = synthesize("hello there", voice="en-us", pitch=30)
    gb = synthesize("hello there", voice="en", pitch=70)
    assert not (len(us.audio) == len(gb.audio) and np.array_equal(us.audio, gb.audio))


@pytest.mark.parametrize("kwargs", [{"voice": "xx-nonexistent"}, {"rate": 20}, {"pitch": 200}])
def test_bad_options_raise(kwargs):
    with pytest.raises(SpeechSynthError):
        synthesize("hello", **kwargs)


def test_empty_text_raises():
    with pytest.raises(SpeechSynthError, match="nothing to say"):
        synthesize("   ")


def test_the_voices_an_unknown_voice_error_suggests_exist():
    """The error for an unknown voice names voices that espeak-ng has (each of them speaks)."""
    import re

    with pytest.raises(SpeechSynthError) as err:
        synthesize("hello", voice="xx-nonexistent")
    suggested = re.findall(r"'([^']+)'", str(err.value).split(";", 1)[1])
    assert len(suggested) >= 2
    for voice in suggested:
        assert len(synthesize("hello", voice=voice).audio) > 0
