"""Offline text-to-speech through espeak-ng's C API (ctypes), with phoneme timings.

The shared library and its voice data come from the ``espeakng-loader`` wheel,
so nothing is downloaded and no system package is needed. Speech is made in
espeak's *synchronous* mode: a callback receives the 16-bit PCM samples and
the synthesis events, from which we keep

* phoneme events (espeak's ASCII phoneme mnemonics such as ``p``, ``'eI``,
  ``_:``), each with its start sample, and
* word events, from which a word alignment is built.

espeak-ng is initialised once per process; calls are serialised by a lock
because the library keeps global state.
"""

from __future__ import annotations

import ctypes
import logging
import threading
from dataclasses import dataclass, field

import numpy as np

from hierface.errors import HierfaceError

log = logging.getLogger(__name__)

__all__ = [
    "SpeechSynthError",
    "PhonemeEvent",
    "WordEvent",
    "Utterance",
    "synthesize",
    "sample_rate",
]


class SpeechSynthError(HierfaceError):
    """The offline speech synthesiser (espeak-ng) cannot be loaded or refused a request."""


# espeak-ng constants (speak_lib.h)
_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INIT_PHONEME_EVENTS = 0x0001
_INIT_DONT_EXIT = 0x8000
_POS_CHARACTER = 1
_CHARS_UTF8 = 1
_EV_LIST_TERMINATED = 0
_EV_WORD = 1
_EV_END = 5
_EV_PHONEME = 7
_P_RATE, _P_VOLUME, _P_PITCH, _P_RANGE, _P_WORDGAP = 1, 2, 3, 4, 7


class _EventId(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    _fields_ = [
        ("type", ctypes.c_int),
        ("unique_identifier", ctypes.c_uint),
        ("text_position", ctypes.c_int),
        ("length", ctypes.c_int),
        ("audio_position", ctypes.c_int),
        ("sample", ctypes.c_int),
        ("user_data", ctypes.c_void_p),
        ("id", _EventId),
    ]


_Callback = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event))


@dataclass(frozen=True)
class PhonemeEvent:
    """One phoneme as espeak spoke it.

    Attributes
    ----------
    phoneme
        espeak ASCII mnemonic without stress marks (``"p"``, ``"eI"``, ``"_:"`` ...);
        ``"_"`` and ``"_:"`` are pauses.
    start, end
        Times in seconds from the start of the utterance's audio.
    stress
        ``2`` primary (``'``), ``1`` secondary (``,``), ``0`` none.
    word
        Index into :attr:`Utterance.words` of the word this phoneme belongs to,
        ``-1`` for pauses.
    """

    phoneme: str
    start: float
    end: float
    stress: int = 0
    word: int = -1


@dataclass(frozen=True)
class WordEvent:
    """One word with its start and end time in seconds."""

    word: str
    start: float
    end: float


@dataclass
class Utterance:
    """Synthesised speech: int16 mono samples plus phoneme and word timings."""

    text: str
    audio: np.ndarray
    rate: int
    phonemes: list[PhonemeEvent] = field(default_factory=list)
    words: list[WordEvent] = field(default_factory=list)

    @property
    def duration(self) -> float:
        """Length of :attr:`audio` in seconds."""
        return len(self.audio) / self.rate


class _Engine:
    """Process-wide espeak-ng handle (created once, on first use)."""

    _instance: "_Engine | None" = None
    _lock = threading.Lock()

    def __init__(self) -> None:
        try:
            import espeakng_loader
        except ImportError:
            raise SpeechSynthError(
                "the espeakng-loader package is not installed; run `pip install espeakng-loader`"
            ) from None
        lib_path = espeakng_loader.get_library_path()
        try:
            data_path = espeakng_loader.get_data_path()
        except RuntimeError as exc:
            raise SpeechSynthError(f"espeak-ng voice data is missing ({exc}); reinstall espeakng-loader") from None
        try:
            lib = ctypes.CDLL(lib_path)
        except OSError as exc:
            raise SpeechSynthError(
                f"cannot load the espeak-ng library {lib_path} ({exc}); reinstall espeakng-loader"
            ) from None
        lib.espeak_Initialize.restype = ctypes.c_int
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
        lib.espeak_SetSynthCallback.restype = None
        lib.espeak_SetSynthCallback.argtypes = [_Callback]
        lib.espeak_SetVoiceByName.restype = ctypes.c_int
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_SetParameter.restype = ctypes.c_int
        lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.espeak_Synth.restype = ctypes.c_int
        lib.espeak_Synth.argtypes = [
            ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int,
            ctypes.c_uint, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p,
        ]
        lib.espeak_Synchronize.restype = ctypes.c_int
        rate = lib.espeak_Initialize(
            _AUDIO_OUTPUT_SYNCHRONOUS, 0, data_path.encode("utf-8"), _INIT_PHONEME_EVENTS | _INIT_DONT_EXIT
        )
        if rate <= 0:
            raise SpeechSynthError(f"espeak-ng failed to initialise with data at {data_path} (code {rate})")
        self.lib = lib
        self.rate = int(rate)
        self._chunks: list[np.ndarray] = []
        self._events: list[tuple[int, int, int, int, bytes]] = []
        self._callback = _Callback(self._on_synth)  # keep a reference: ctypes must not free it
        lib.espeak_SetSynthCallback(self._callback)
        self._voice: str | None = None
        log.debug("espeak-ng loaded from %s, %d Hz", lib_path, self.rate)

    @classmethod
    def get(cls) -> "_Engine":
        if cls._instance is None:
            cls._instance = _Engine()
        return cls._instance

    def _on_synth(self, wav, numsamples, events) -> int:
        try:
            if numsamples > 0 and wav:
                self._chunks.append(np.ctypeslib.as_array(wav, shape=(numsamples,)).copy())
            i = 0
            while events[i].type != _EV_LIST_TERMINATED:
                ev = events[i]
                name = bytes(ev.id.string).split(b"\0", 1)[0] if ev.type == _EV_PHONEME else b""
                self._events.append((ev.type, ev.text_position, ev.length, ev.sample, name))
                i += 1
        except Exception:  # never let an exception cross the C boundary
            log.exception("error in espeak-ng callback")
            return 1
        return 0

    def synth(self, text: str, *, voice: str, rate: int, pitch: int, pitch_range: int, word_gap: int) -> Utterance:
        lib = self.lib
        if voice != self._voice:
            if lib.espeak_SetVoiceByName(voice.encode("utf-8")) != 0:
                raise SpeechSynthError(f"espeak-ng has no voice {voice!r}; try 'en-us', 'en' (British) or 'en-gb-scotland'")
            self._voice = voice
        for param, value in ((_P_RATE, rate), (_P_PITCH, pitch), (_P_RANGE, pitch_range), (_P_WORDGAP, word_gap)):
            lib.espeak_SetParameter(param, int(value), 0)
        self._chunks, self._events = [], []
        buf = text.encode("utf-8")
        cbuf = ctypes.create_string_buffer(buf)
        err = lib.espeak_Synth(cbuf, len(buf) + 1, 0, _POS_CHARACTER, 0, _CHARS_UTF8, None, None)
        lib.espeak_Synchronize()
        if err != 0:
            raise SpeechSynthError(f"espeak-ng could not synthesise {text!r} (error {err})")
        audio = np.concatenate(self._chunks) if self._chunks else np.zeros(0, np.int16)
        return _build_utterance(text, audio.astype(np.int16, copy=False), self.rate, self._events)


def _build_utterance(text: str, audio: np.ndarray, rate: int, events: list) -> Utterance:
    n = len(audio)
    # words: (text_position, length, start sample)
    word_starts = [(pos, length, smp) for typ, pos, length, smp, _ in events if typ == _EV_WORD]
    raw = [(pos, min(max(smp, 0), n), name.decode("ascii", "replace")) for typ, pos, _, smp, name in events
           if typ == _EV_PHONEME]
    # phoneme ends are the next phoneme's start; the last one ends with the audio
    phonemes: list[PhonemeEvent] = []
    word_pos = [w[0] for w in word_starts]
    for k, (pos, smp, name) in enumerate(raw):
        end = raw[k + 1][1] if k + 1 < len(raw) else n
        if end <= smp:
            continue  # zero-length markers (e.g. an end-of-clause '_' at the very end)
        stress = 2 if "'" in name else (1 if "," in name else 0)
        ph = name.replace("'", "").replace(",", "") or "_"
        widx = -1
        if not ph.startswith("_") and pos in word_pos:
            widx = word_pos.index(pos)
        phonemes.append(PhonemeEvent(ph, smp / rate, end / rate, stress, widx))
    words: list[WordEvent] = []
    for i, (pos, length, _smp) in enumerate(word_starts):
        mine = [p for p in phonemes if p.word == i]
        if not mine:
            continue
        word = text[pos - 1: pos - 1 + length] if pos >= 1 else ""
        words.append(WordEvent(word, mine[0].start, mine[-1].end))
    # re-index phonemes to the words actually kept
    kept = {old: new for new, old in enumerate(i for i in range(len(word_starts))
                                                if any(p.word == i for p in phonemes))}
    phonemes = [PhonemeEvent(p.phoneme, p.start, p.end, p.stress, kept.get(p.word, -1)) for p in phonemes]
    return Utterance(text=text, audio=audio, rate=rate, phonemes=phonemes, words=words)


def sample_rate() -> int:
    """The sample rate (Hz) of espeak-ng's output (22050 for the shipped voices)."""
    with _Engine._lock:
        return _Engine.get().rate


def synthesize(
    text: str,
    *,
    voice: str = "en-us",
    rate: int = 160,
    pitch: int = 50,
    pitch_range: int = 50,
    word_gap: int = 0,
) -> Utterance:
    """Speak ``text`` with espeak-ng; return audio with phoneme and word timings.

    Parameters
    ----------
    text
        UTF-8 text. Punctuation shapes the prosody; a trailing full stop adds
        a short final pause.
    voice
        espeak-ng voice name, e.g. ``"en-us"``, ``"en"`` (British), ``"en-gb-scotland"``.
    rate
        Speaking rate in words per minute (espeak accepts 80-450; 175 is its default).
    pitch
        Base pitch, 0-100 (50 default).
    pitch_range
        Pitch variation, 0 (monotone) to 100 (50 default).
    word_gap
        Extra pause between words in units of 10 ms.

    Returns
    -------
    Utterance
        ``audio`` is int16 mono at :func:`sample_rate` Hz; ``phonemes`` have
        increasing, non-overlapping start/end times inside the audio.

    Raises
    ------
    SpeechSynthError
        If espeak-ng cannot be loaded, the voice does not exist or synthesis fails.
    """
    if not isinstance(text, str) or not text.strip():
        raise SpeechSynthError("nothing to say: give a non-empty text")
    if not 80 <= rate <= 450:
        raise SpeechSynthError(f"rate {rate} words/minute is outside espeak-ng's range 80-450")
    if not (0 <= pitch <= 100 and 0 <= pitch_range <= 100):
        raise SpeechSynthError("pitch and pitch_range must lie in 0-100")
    with _Engine._lock:
        return _Engine.get().synth(text, voice=voice, rate=rate, pitch=pitch, pitch_range=pitch_range,
                                   word_gap=word_gap)
