"""Phone-class tracks from pocketsphinx's phone decoder: speech features that no speaker owns.

Beyond the thesis. The ``pocketsphinx`` wheel ships a speaker-independent en-US acoustic model and
a phone language model; decoding a recording in *allphone* mode (every phone a word, as Rhubarb Lip
Sync does) gives phone segments at 100 frames/s, offline. :func:`phone_class_tracks` turns them
into one track per lip-relevant phone class (:data:`PHONE_CLASSES`, after the usual viseme groups):
at each 50 Hz speech frame, the fraction of its 20 ms that the decoder labelled with a phone of that
class. Nothing is downloaded: the model files are inside the installed package.
"""

from __future__ import annotations

import logging
import os
import threading

import numpy as np

from hierface.errors import HierfaceError

__all__ = ["PHONE_CLASSES", "PhoneDecoderError", "decode_phones", "phone_class_tracks"]

log = logging.getLogger(__name__)

#: lip-relevant class -> the CMU (pocketsphinx en-us) phones in it; anything else (SIL, noise) is silence
PHONE_CLASSES: dict[str, tuple[str, ...]] = {
    "bilabial": ("P", "B", "M"),
    "labiodental": ("F", "V"),
    "rounded": ("W", "R", "UW", "UH", "OW", "OY"),
    "open": ("AA", "AE", "AH", "AO", "AW", "AY"),
    "mid": ("EH", "ER", "EY"),
    "close": ("IY", "IH", "Y"),
    "dental": ("TH", "DH"),
    "alveolar": ("T", "D", "N", "L", "S", "Z"),
    "postalveolar": ("SH", "ZH", "CH", "JH"),
    "back": ("K", "G", "NG", "HH"),
}
_CLASS_OF = {p: i for i, phones in enumerate(PHONE_CLASSES.values()) for p in phones}
#: pocketsphinx's frame rate (10 ms frames)
DECODER_RATE = 100.0

_lock = threading.Lock()
_config = None


class PhoneDecoderError(HierfaceError):
    """pocketsphinx or its en-US model is not available."""


def _new_decoder():
    """A fresh decoder per recording: one that has decoded earlier audio carries state into the next
    utterance (the same recording twice can then give different phones)."""
    global _config
    try:
        from pocketsphinx import Config, Decoder, get_model_path
    except ImportError:
        raise PhoneDecoderError("the phones front end needs pocketsphinx; run `pip install pocketsphinx==5.1.1`"
                                ) from None
    if _config is None:
        root = os.path.join(get_model_path(), "en-us")
        hmm, lm = os.path.join(root, "en-us"), os.path.join(root, "en-us-phone.lm.bin")
        if not (os.path.isdir(hmm) and os.path.exists(lm)):
            raise PhoneDecoderError(f"pocketsphinx's en-US model is missing under {root}; reinstall pocketsphinx")
        _config = dict(hmm=hmm, allphone=lm, lw=2.0, beam=1e-10, pbeam=1e-10, samprate=16000, cmn="batch",
                       loglevel="FATAL")
    return Decoder(Config(**_config))


def decode_phones(signal: np.ndarray, *, sample_rate: int = 16000) -> list[tuple[str, int, int]]:
    """Phone segments of a 16 kHz mono recording: ``(phone, first frame, last frame)`` at 100 frames/s.

    Raises
    ------
    PhoneDecoderError
        When pocketsphinx is missing, or ``sample_rate`` is not 16 kHz.
    """
    if int(sample_rate) != 16000:
        raise PhoneDecoderError(f"the phone decoder needs 16 kHz audio, got {sample_rate} Hz")
    pcm = (np.clip(np.asarray(signal, np.float64), -1.0, 1.0) * 32767).astype("<i2").tobytes()
    with _lock:
        d = _new_decoder()
        d.start_utt()
        d.process_raw(pcm, full_utt=True)
        d.end_utt()
        return [(s.word, int(s.start_frame), int(s.end_frame)) for s in d.seg()]


def phone_class_tracks(segments, n_frames: int, *, rate: float = 50.0) -> np.ndarray:
    """``(n_frames, len(PHONE_CLASSES))``: per speech frame, the fraction of it in each phone class.

    ``segments`` are :func:`decode_phones` triples (inclusive 10 ms frame ranges); frames of silence
    or noise (and frames the decoder did not reach) have all zeros.
    """
    n_dec = int(round(n_frames * DECODER_RATE / rate))
    labels = np.full(n_dec, -1)
    for phone, a, b in segments:
        c = _CLASS_OF.get(phone.split("(")[0].upper(), -1)
        labels[max(a, 0):min(b + 1, n_dec)] = c
    onehot = np.zeros((n_dec, len(PHONE_CLASSES)))
    ok = labels >= 0
    onehot[np.flatnonzero(ok), labels[ok]] = 1.0
    # decoder frame k covers [k / 100, (k + 1) / 100) s; speech frame j covers [j / rate, (j + 1) / rate)
    per = int(round(DECODER_RATE / rate))
    if abs(DECODER_RATE / rate - per) > 1e-9:
        raise ValueError(f"the speech rate {rate} Hz must divide the decoder's {DECODER_RATE} Hz")
    return onehot.reshape(n_frames, per, -1).mean(axis=1)
