"""Tests of re-speaking a synthetic speaker's clips in other voices, with the true mouth for each."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hierface.evaluation.speech_eval import synthetic_true_opening
from hierface.io.files import read_npz
from hierface.synthspeaker import face as F
from hierface.synthspeaker import generate_speaker
from hierface.synthspeaker.generate import ClipPlan, padded_phonemes
from hierface.synthspeaker.respeak import (
    TRAINING_VOICE,
    RespeakError,
    VoiceVariant,
    parse_voice,
    respeak,
    speaker_plan,
    true_mouth,
)
from hierface.synthspeaker.tts import SpeechSynthError

FPS = 25


def _rest() -> np.ndarray:
    """A plausible 68-point face (the rig needs lips, jaw and eyes where a face has them)."""
    return np.asarray(F.load_face().landmarks, np.float64)


def _plan(**kw) -> ClipPlan:
    base = dict(text="bin blue", voice="en-us", rate=160, pitch=50, pitch_range=50, lead=0.3, tail=0.4,
                base_rate=160, base_pitch=50)
    return ClipPlan(**{**base, **kw})


# ------------------------------------------------------------------ tiny inputs
def test_voice_variant_job_scales_rate_shifts_pitch_and_keeps_the_rest():
    plan = _plan(rate=200, pitch=90, pitch_range=44)
    assert TRAINING_VOICE.job(plan) == ("bin blue", "en-us", 200, 90, 44)
    assert VoiceVariant("x", "en+f2", rate_factor=1.5, pitch_shift=20).job(plan) == ("bin blue", "en+f2", 300, 100, 44)
    assert VoiceVariant("slow", None, rate_factor=0.1).job(plan)[2] == 80  # espeak's floor
    assert VoiceVariant("low", None, pitch_shift=-120).job(plan)[3] == 0


def test_parse_voice_forms_and_errors():
    assert parse_voice("training") is TRAINING_VOICE
    v = parse_voice("en-us+f3")
    assert (v.voice, v.rate_factor, v.pitch_shift) == ("en-us+f3", 1.0, 0)
    v = parse_voice("-@1.25@25")
    assert (v.voice, v.rate_factor, v.pitch_shift, v.name) == (None, 1.25, 25, "-@1.25@25")
    for bad in ("", "@1.2", "en@x", "en@1@2.5", "en@0", "a@1@2@3"):
        with pytest.raises(RespeakError):
            parse_voice(bad)


def test_true_mouth_rests_in_pauses_and_opens_on_its_own_vowel():
    rest = _rest()
    n = 50  # 2 s
    silent, silent_open = true_mouth([("_", 0.0, 2.0)], n_frames=n, fps=FPS, rest_landmarks=rest)
    assert silent.shape == (n, 6) and silent_open.shape == (n,)
    np.testing.assert_allclose(silent, 0.0, atol=1e-6)
    assert np.ptp(silent_open) < 1e-6  # the closed neutral mouth throughout

    def vowel_at(t):
        return padded_phonemes([("A:", t, t + 0.2)], lead=0.0, clip_end=2.0)

    _, early = true_mouth(vowel_at(0.4), n_frames=n, fps=FPS, rest_landmarks=rest)
    _, late = true_mouth(vowel_at(1.2), n_frames=n, fps=FPS, rest_landmarks=rest)
    assert early.max() > silent_open.max() + 5.0  # an open vowel opens the mouth by pixels
    assert 10 <= int(np.argmax(early)) <= 15 and 30 <= int(np.argmax(late)) <= 35  # within the vowel's frames

    def centre(o):  # the opening's centre of mass in frames
        w = o - o.min()
        return float((np.arange(n) * w).sum() / w.sum())

    assert centre(early) == pytest.approx(12.5, abs=1.0) and centre(late) == pytest.approx(32.5, abs=1.0)


def test_true_mouth_closes_for_a_bilabial_between_vowels():
    ph = [("_", 0.0, 0.3), ("A:", 0.3, 0.5), ("m", 0.5, 0.6), ("A:", 0.6, 0.8), ("_", 0.8, 1.2)]
    _, opening = true_mouth(ph, n_frames=30, fps=FPS, rest_landmarks=_rest())
    m = int(round(0.55 * FPS))
    assert opening[m] < 0.3 * min(opening[10], opening[17])


# ------------------------------------------------------------------ a generated speaker
@pytest.fixture(scope="module")
def speaker(tmp_path_factory):
    return generate_speaker(tmp_path_factory.mktemp("spk"), minutes=0.1, seed=11, progress=False)


def test_plan_replays_the_generator(speaker):
    plan = speaker_plan(speaker.out_dir)
    man = json.loads(speaker.manifest.read_text())
    assert list(plan) == [c["name"] for c in man["clips"]]
    assert [p.text for p in plan.values()] == speaker.texts
    assert all(p.voice == "en-us" and 80 <= p.rate <= 450 and 0.25 <= p.lead <= 0.55 for p in plan.values())


def test_same_voice_reproduces_the_stored_truth_bit_for_bit(speaker):
    stored = synthetic_true_opening(speaker.out_dir)
    truth = read_npz(speaker.truth)
    again = respeak(speaker.out_dir)
    assert list(again) == list(stored)
    for k, (name, clip) in enumerate(again.items()):
        start, n = int(truth["clip_start"][k]), int(truth["clip_frames"][k])
        assert clip.n_frames == n and len(clip.audio) == round(n / FPS * clip.audio_rate)
        np.testing.assert_array_equal(clip.opening, stored[name])
        np.testing.assert_array_equal(clip.mouth, truth["mouth"][start:start + n])


def test_one_clip_alone_is_within_a_pixel_tenth_of_the_stored_truth(speaker):
    # espeak-ng's state from earlier utterances moves a phoneme by a few samples; no more
    stored = synthetic_true_opening(speaker.out_dir)
    name = list(stored)[-1]
    clip = respeak(speaker.out_dir, names=[name])[name]
    assert clip.n_frames == len(stored[name])
    assert np.max(np.abs(clip.opening - stored[name])) < 0.1


def _target_jaw(phonemes, n):
    """Per frame, the jaw target of the viseme sounding then (a step function of the timings)."""
    t = np.arange(n) / FPS
    out = np.zeros(n)
    for vis, s, e in F.viseme_segments(phonemes):
        out[(t >= s) & (t < e)] = F.VISEMES[vis][0]
    return out


def test_another_voice_has_its_own_length_and_a_truth_that_follows_its_own_phonemes(speaker):
    own = respeak(speaker.out_dir)
    fast = respeak(speaker.out_dir, VoiceVariant("fast-high", None, rate_factor=1.4, pitch_shift=25))
    other = respeak(speaker.out_dir, VoiceVariant("f3", "en-us+f3"))
    assert all(fast[n].n_frames < own[n].n_frames for n in own if len(own[n].text) > 12)
    assert all(other[n].phonemes != own[n].phonemes for n in own)  # another timbre also times its phonemes anew
    for name, clip in fast.items():
        if len(clip.text) <= 12:
            continue
        assert clip.duration == pytest.approx(len(clip.audio) / clip.audio_rate, abs=1e-9)
        n = clip.n_frames
        mine = np.corrcoef(clip.opening, _target_jaw(clip.phonemes, n))[0, 1]
        stored = np.corrcoef(clip.opening, _target_jaw(own[name].phonemes, n))[0, 1]
        assert mine > 0.5 and mine > stored + 0.1, (name, mine, stored)
        assert not np.allclose(clip.opening[:n], own[name].opening[:n])


def test_bad_requests_fail_with_clear_errors(speaker, tmp_path):
    with pytest.raises(RespeakError, match="no clip"):
        respeak(speaker.out_dir, names=["s999"])
    with pytest.raises(RespeakError, match="manifest"):
        respeak(tmp_path)
    with pytest.raises(RespeakError, match="other sentences"):
        speaker_plan(speaker.out_dir, sentences=["hello there"])
    with pytest.raises(SpeechSynthError, match="no voice"):
        respeak(speaker.out_dir, VoiceVariant("nope", "xx-nope"))
