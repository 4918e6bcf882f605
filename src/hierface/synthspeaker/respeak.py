"""A generated speaker's sentences spoken again, in another espeak-ng voice, with the true mouth for it.

The synthetic speaker (:func:`hierface.synthspeaker.generate.generate_speaker`) knows its true mouth:
the face is driven by espeak-ng's phoneme timings. Speak a clip's sentence in *another* voice and the
same face, driven by the same viseme mapping from the new phoneme timings, gives the true mouth for
that voice -- a ground truth for "does another voice drive the head" (issue 19) that needs no other
person's face, and no video: the mouth opening is computed from the face rig's landmarks.

* :func:`speaker_plan` replays a generated speaker's speech plan (text, espeak-ng settings, silent
  lead and tail of every clip) from the seed and length its manifest records;
* :class:`VoiceVariant` names a voice relative to the speaker's: an espeak-ng voice (``en-us+f3``,
  ``en``, ``en-gb-scotland`` ...; ``None`` keeps the speaker's) and a change of each clip's rate
  and pitch;
* :func:`respeak` speaks the clips in a voice (in a fresh worker process, as the generator does, so
  the speaker's own voice reproduces its audio) and returns each clip's audio, padded phoneme
  timings, mouth parameter track and true inner-lip opening (:func:`true_mouth`).

The re-spoken clip keeps the clip's silent lead and tail; its length follows its own speech.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from hierface.errors import HierfaceError
from hierface.evaluation.metrics import inner_lip_height
from hierface.synthspeaker import face as _face
from hierface.synthspeaker.generate import (
    FORMAT,
    ClipPlan,
    _speak_all,
    clip_frames,
    default_sentences,
    padded_audio,
    padded_phonemes,
    plan_speech,
)

__all__ = ["RespeakError", "VoiceVariant", "TRAINING_VOICE", "OTHER_VOICES", "RespokenClip", "speaker_plan",
           "true_mouth", "respeak", "parse_voice"]


class RespeakError(HierfaceError):
    """A synthetic speaker's clips cannot be spoken again (not a generated speaker, or its plan does not replay)."""


@dataclass(frozen=True)
class VoiceVariant:
    """A voice relative to a synthetic speaker's own.

    Attributes
    ----------
    name
        A label (``"training"``, ``"f3"`` ...).
    voice
        espeak-ng voice name, with an optional ``+variant`` (``"en-us+f3"``); ``None``: the speaker's.
    rate_factor
        Each clip's speaking rate (words/minute) is multiplied by this (then clipped to 80-450).
    pitch_shift
        Added to each clip's base pitch (espeak's 0-100 scale, clipped).
    """

    name: str
    voice: str | None = None
    rate_factor: float = 1.0
    pitch_shift: int = 0

    def job(self, plan: ClipPlan) -> tuple[str, str, int, int, int]:
        """``(text, voice, rate, pitch, pitch_range)`` for one clip of the speaker's plan."""
        rate = int(np.clip(round(plan.rate * self.rate_factor), 80, 450))
        pitch = int(np.clip(plan.pitch + self.pitch_shift, 0, 100))
        return (plan.text, self.voice or plan.voice, rate, pitch, plan.pitch_range)


#: The speaker's own voice and settings: re-speaking with it reproduces the stored truth.
TRAINING_VOICE = VoiceVariant("training")

#: Other voices of the bundled espeak-ng (checked to exist): another timbre with the same accent,
#: other accents, and the speaker's own voice faster and higher.
OTHER_VOICES = (
    VoiceVariant("en-us+f3", "en-us+f3"),
    VoiceVariant("en+f2", "en+f2"),
    VoiceVariant("en-gb-scotland", "en-gb-scotland"),
    VoiceVariant("fast-high", None, rate_factor=1.25, pitch_shift=25),
)


def parse_voice(text: str) -> VoiceVariant:
    """``VOICE`` or ``VOICE@RATE_FACTOR@PITCH_SHIFT`` (``training`` = the speaker's own; ``-`` in the
    voice place keeps the speaker's voice), e.g. ``en-us+m5``, ``-@1.25@25``."""
    parts = text.strip().split("@")
    if not parts[0] or len(parts) > 3:
        raise RespeakError(f"voice {text!r}: give VOICE or VOICE@RATE_FACTOR@PITCH_SHIFT, e.g. en-us+f3 or -@1.25@25")
    if parts[0] == "training" and len(parts) == 1:
        return TRAINING_VOICE
    try:
        factor = float(parts[1]) if len(parts) > 1 else 1.0
        shift = int(parts[2]) if len(parts) > 2 else 0
    except ValueError:
        raise RespeakError(f"voice {text!r}: RATE_FACTOR must be a number and PITCH_SHIFT an integer") from None
    if factor <= 0:
        raise RespeakError(f"voice {text!r}: RATE_FACTOR must be positive")
    return VoiceVariant(text.strip(), None if parts[0] == "-" else parts[0], factor, shift)


def _manifest(speaker_dir: Path) -> dict:
    path = speaker_dir / "manifest.json"
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RespeakError(f"{speaker_dir} has no manifest.json; is it a `hierface synth-speaker` output?") from None
    except json.JSONDecodeError as exc:
        raise RespeakError(f"{path} is not valid JSON ({exc})") from None
    if manifest.get("format") != FORMAT:
        raise RespeakError(f"{path} is not a synthetic speaker's manifest (format {manifest.get('format')!r})")
    return manifest


def _speaker_voice(manifest: dict) -> str:
    """The espeak-ng voice the speaker was generated with (manifests before ``voice`` name it in provenance)."""
    if "voice" in manifest:
        return str(manifest["voice"])
    found = re.search(r"voice '([^']+)'", manifest.get("provenance", {}).get("speech", ""))
    if not found:
        raise RespeakError("the speaker's manifest does not say which espeak-ng voice it was generated with")
    return found.group(1)


def speaker_plan(speaker_dir, *, sentences: Sequence[str] | None = None) -> dict[str, ClipPlan]:
    """Each clip's :class:`~hierface.synthspeaker.generate.ClipPlan`, ``{clip name: plan}``.

    Replays :func:`~hierface.synthspeaker.generate.plan_speech` with the manifest's seed and requested
    length (and ``sentences``, default :func:`default_sentences`, as the generator's default).

    Raises
    ------
    RespeakError
        When ``speaker_dir`` is no generated speaker, or the replayed texts differ from the manifest's
        (it was generated from other sentences: pass them).
    """
    d = Path(speaker_dir)
    manifest = _manifest(d)
    rng = np.random.default_rng(int(manifest["seed"]))
    plan = plan_speech(rng, minutes=float(manifest["minutes_requested"]),
                       sentences=list(sentences) if sentences is not None else default_sentences(),
                       voice=_speaker_voice(manifest))
    clips = manifest["clips"]
    if [p.text for p in plan] != [c["text"] for c in clips]:
        raise RespeakError(f"replaying {d}'s seed does not give its sentences; it was generated from other "
                           "sentences (pass them as `sentences`)")
    return {c["name"]: p for c, p in zip(clips, plan)}


def true_mouth(phonemes: Sequence[tuple[str, float, float]], *, n_frames: int, fps: float,
               rest_landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The generator's mouth for clip-relative ``(phoneme, start, end)`` timings: ``(mouth (N, 6), opening (N,))``.

    The same chain as :func:`~hierface.synthspeaker.generate.generate_speaker`: phonemes -> viseme
    segments -> coarticulated mouth track -> :class:`~hierface.synthspeaker.face.FaceRig` landmarks
    of the face with ``rest_landmarks`` -> inner-lip height (landmarks 61-63 against 67-65, what
    :func:`hierface.evaluation.speech_eval.synthetic_true_opening` reads from ``truth.npz``). Blinks
    and brow raises do not move the lips, so they are left out.
    """
    mouth = _face.mouth_track(_face.viseme_segments(phonemes), n_frames=n_frames, fps=fps)
    landmarks = _face.FaceRig(rest_landmarks).shapes(mouth)
    return mouth, inner_lip_height(landmarks)


@dataclass
class RespokenClip:
    """One clip's sentence in one voice, with its true mouth.

    Attributes
    ----------
    name, text, voice
        The clip, what it says, and the :class:`VoiceVariant` that spoke it.
    audio, audio_rate
        int16 mono speech between the clip's silent lead and tail, ``n_frames / fps`` seconds long.
    n_frames, fps
        Video frames of the re-spoken clip (its own length) and their rate.
    phonemes
        Clip-relative ``(phoneme, start, end)`` seconds, pauses filling lead and tail.
    mouth, opening
        The true mouth parameters ``(n_frames, 6)`` and inner-lip height ``(n_frames,)`` in pixels.
    """

    name: str
    text: str
    voice: VoiceVariant
    audio: np.ndarray
    audio_rate: int
    n_frames: int
    fps: int
    phonemes: list[tuple[str, float, float]]
    mouth: np.ndarray
    opening: np.ndarray

    @property
    def duration(self) -> float:
        """Length of the clip in seconds."""
        return self.n_frames / self.fps


def respeak(speaker_dir, voice: VoiceVariant = TRAINING_VOICE, *, names: Sequence[str] | None = None,
            sentences: Sequence[str] | None = None) -> dict[str, RespokenClip]:
    """Speak clips of a generated speaker in ``voice``; each with its true mouth opening.

    Parameters
    ----------
    speaker_dir
        What :func:`~hierface.synthspeaker.generate.generate_speaker` wrote (``manifest.json`` and
        ``truth.npz`` are read; no video).
    voice
        The voice (:data:`TRAINING_VOICE`: the speaker's own settings, which reproduces the stored
        truth when every clip is spoken, as the generator speaks them all in order in one worker).
    names
        Clips to speak (default: all), in the speaker's order.
    sentences
        The sentences the speaker was generated from, if not the default ones.

    Returns
    -------
    dict
        ``{clip name: RespokenClip}`` in the speaker's clip order.

    Raises
    ------
    RespeakError
        Unknown clip names, or see :func:`speaker_plan`.
    SpeechSynthError
        espeak-ng has no such voice.
    """
    from hierface.synthspeaker.tts import synthesize

    d = Path(speaker_dir)
    plan = speaker_plan(d, sentences=sentences)
    wanted = list(plan) if names is None else list(names)
    unknown = [n for n in wanted if n not in plan]
    if unknown:
        raise RespeakError(f"{d} has no clip {unknown[0]!r} (it has {next(iter(plan))} .. {next(reversed(plan))})")
    keep = set(wanted)
    wanted = [n for n in plan if n in keep]
    fps = int(_manifest(d)["fps"])
    try:
        with np.load(d / "truth.npz") as truth:
            rest = np.asarray(truth["rest_landmarks"], np.float64)
    except (FileNotFoundError, KeyError) as exc:
        raise RespeakError(f"{d}/truth.npz is missing or has no rest_landmarks ({exc})") from None
    jobs = [voice.job(plan[n]) for n in wanted]
    for espeak_voice in sorted({j[1] for j in jobs}):
        synthesize("check", voice=espeak_voice)  # a bad voice fails here, in this process, with a clear error
    out: dict[str, RespokenClip] = {}
    for name, (audio, sr, phon, _words) in zip(wanted, _speak_all(jobs)):
        p = plan[name]
        n = clip_frames(len(audio), sr, lead=p.lead, tail=p.tail, fps=fps)
        padded = padded_audio(audio, sr, lead=p.lead, n_frames=n, fps=fps)
        phonemes = padded_phonemes(phon, lead=p.lead, clip_end=n / fps)
        mouth, opening = true_mouth(phonemes, n_frames=n, fps=fps, rest_landmarks=rest)
        out[name] = RespokenClip(name, p.text, voice, padded, int(sr), n, fps, phonemes, mouth, opening)
    return out
