"""McGurk tuples (thesis Sec. 12.2): audio word, video word, expected McGurk response.

A tuple file is TOML::

    format = "hierface-mcgurk-tuples"
    version = 1
    description = "..."

    [[example]]            # unscored practice trials shown first (Sec. 12.3)
    audio = "might"
    video = "die"
    mcgurk = "night"

    [[tuple]]
    id = "bat-vet-vat"     # optional; default AUDIO-VIDEO-MCGURK
    audio = "bat"          # the dubbed audio word
    video = "vet"          # the source video word
    mcgurk = "vat"         # the expected McGurk response
    [tuple.any]            # "Any Audio - Any McGurk" (Table 12.2)
    audio = ["bat"]
    mcgurk = ["vat", "fat"]
    [tuple.expected]       # "Expected Audio - Expected McGurk - Other" (Table 12.3)
    audio = ["bat"]
    mcgurk = ["vat", "fat"]
    other = []

Optional per word: ``audio_observation`` / ``video_observation`` (corpus observation name) and
``audio_occurrence`` / ``video_occurrence`` (0-based index among that word's occurrences) pick a
particular recording of the word; the default is the first occurrence in the corpus.

The audio word and the McGurk word are always accepted under their own category, whether or not
the lists repeat them. Lists are compared after :func:`normalise_response`.
"""

from __future__ import annotations

import logging
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hierface.errors import SpecError
from hierface.io.files import read_text

log = logging.getLogger(__name__)

FORMAT = "hierface-mcgurk-tuples"
VERSION = 1

_WORD_KEYS = {"audio", "video", "mcgurk"}
_TUPLE_KEYS = _WORD_KEYS | {"id", "any", "expected", "note", "audio_observation", "video_observation",
                            "audio_occurrence", "video_occurrence"}
_EXAMPLE_KEYS = _WORD_KEYS | {"id", "note", "audio_observation", "video_observation", "audio_occurrence",
                              "video_occurrence"}
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def normalise_response(text: str) -> str:
    """Lower-case, keep letters, digits and apostrophes, collapse spaces.

    ``"  Vat! "`` -> ``"vat"``; ``"B."`` -> ``"b"``; ``"Kneel "`` -> ``"kneel"``.
    """
    t = str(text).strip().lower().replace("\u2019", "'")
    t = re.sub(r"[^a-z0-9' ]+", " ", t)
    return re.sub(r"\s+", " ", t).strip(" '")


@dataclass(frozen=True)
class WordChoice:
    """Which recording of a word to use: an observation name and/or an occurrence index."""

    word: str
    observation: str | None = None
    occurrence: int | None = None


@dataclass(frozen=True)
class McGurkTuple:
    """One McGurk tuple with the accepted responses of both coding schemes.

    Attributes
    ----------
    id : str
        Stable identifier (used in file names and the database).
    audio, video, mcgurk : str
        Dubbed audio word, source video word, expected McGurk response.
    any_audio, any_mcgurk : tuple of str
        Table 12.2 lists (normalised). Under this scheme every response not coded "audio" is "mcgurk".
    expected_audio, expected_mcgurk, expected_other : tuple of str
        Table 12.3 lists (normalised). Responses in neither of the first two lists are "other";
        ``expected_other`` records the responses the table lists explicitly.
    """

    id: str
    audio: str
    video: str
    mcgurk: str
    any_audio: tuple[str, ...]
    any_mcgurk: tuple[str, ...]
    expected_audio: tuple[str, ...]
    expected_mcgurk: tuple[str, ...]
    expected_other: tuple[str, ...] = ()
    audio_choice: WordChoice | None = None
    video_choice: WordChoice | None = None
    note: str = ""
    line: int | None = None

    @property
    def label(self) -> str:
        """``Audio-Video-McGurk`` as the thesis writes it."""
        return f"{self.audio}-{self.video}-{self.mcgurk}"

    def to_dict(self) -> dict:
        return {
            "id": self.id, "audio": self.audio, "video": self.video, "mcgurk": self.mcgurk,
            "any": {"audio": list(self.any_audio), "mcgurk": list(self.any_mcgurk)},
            "expected": {"audio": list(self.expected_audio), "mcgurk": list(self.expected_mcgurk),
                         "other": list(self.expected_other)},
            "audio_observation": self.audio_choice.observation if self.audio_choice else None,
            "audio_occurrence": self.audio_choice.occurrence if self.audio_choice else None,
            "video_observation": self.video_choice.observation if self.video_choice else None,
            "video_occurrence": self.video_choice.occurrence if self.video_choice else None,
            "note": self.note,
        }


@dataclass(frozen=True)
class TupleSet:
    """The tuples of an experiment and its unscored example trials."""

    tuples: tuple[McGurkTuple, ...]
    examples: tuple[McGurkTuple, ...] = ()
    description: str = ""
    source: str = ""
    path: str | None = None
    raw: dict = field(default_factory=dict, compare=False, repr=False)

    def by_id(self) -> dict[str, McGurkTuple]:
        return {t.id: t for t in self.tuples}

    def __len__(self) -> int:
        return len(self.tuples)


def _header_lines(text: str, header: str) -> list[int]:
    """1-based line numbers of each ``[[header]]`` array-of-tables header, in order."""
    pat = re.compile(r"^\s*\[\[\s*" + re.escape(header) + r"\s*\]\]\s*(#.*)?$")
    return [i + 1 for i, line in enumerate(text.splitlines()) if pat.match(line)]


def _where(path: str, line: int | None, what: str) -> str:
    return f"{path}:{line}: {what}" if line else f"{path}: {what}"


def _word(value: Any, key: str, *, path: str, line: int | None, what: str) -> str:
    if not isinstance(value, str) or not normalise_response(value):
        raise SpecError(_where(path, line, f"{what}: {key!r} must be a non-empty word (a string), got {value!r}"))
    return value.strip()


def _word_list(value: Any, key: str, *, path: str, line: int | None, what: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise SpecError(_where(path, line, f"{what}: {key!r} must be a list of strings, e.g. {key} = [\"vat\", \"fat\"]"))
    out: list[str] = []
    for v in value:
        n = normalise_response(v)
        if not n:
            raise SpecError(_where(path, line, f"{what}: {key!r} holds an empty word {v!r}; remove it"))
        if n not in out:
            out.append(n)
    return tuple(out)


def _choice(entry: dict, which: str, word: str, *, path: str, line: int | None, what: str) -> WordChoice | None:
    obs = entry.get(f"{which}_observation")
    occ = entry.get(f"{which}_occurrence")
    if obs is not None and not isinstance(obs, str):
        raise SpecError(_where(path, line, f"{what}: {which}_observation must be an observation name (string)"))
    if occ is not None and (not isinstance(occ, int) or isinstance(occ, bool) or occ < 0):
        raise SpecError(_where(path, line, f"{what}: {which}_occurrence must be an integer >= 0"))
    if obs is None and occ is None:
        return None
    return WordChoice(word, obs, occ)


def _parse_entry(entry: Any, *, kind: str, index: int, path: str, line: int | None) -> McGurkTuple:
    what = f"{kind} {index + 1}"
    if not isinstance(entry, dict):
        raise SpecError(_where(path, line, f"{what} must be a table ([[{kind}]])"))
    allowed = _TUPLE_KEYS if kind == "tuple" else _EXAMPLE_KEYS
    unknown = sorted(set(entry) - allowed)
    if unknown:
        raise SpecError(_where(path, line, f"{what}: unknown key(s) {', '.join(unknown)}; "
                                           f"allowed: {', '.join(sorted(allowed))}"))
    missing = sorted(k for k in _WORD_KEYS if k not in entry)
    if missing:
        raise SpecError(_where(path, line, f"{what}: missing {', '.join(missing)} (every {kind} needs the audio "
                                           "word, the video word and the expected McGurk response)"))
    audio = _word(entry["audio"], "audio", path=path, line=line, what=what)
    video = _word(entry["video"], "video", path=path, line=line, what=what)
    mcgurk = _word(entry["mcgurk"], "mcgurk", path=path, line=line, what=what)
    if normalise_response(audio) == normalise_response(video):
        raise SpecError(_where(path, line, f"{what}: the audio and video words are the same ({audio!r}); a McGurk "
                                           "tuple dubs one word onto the video of a different word"))
    tid = entry.get("id", f"{audio}-{video}-{mcgurk}".lower())
    if not isinstance(tid, str) or not _ID_RE.match(tid):
        raise SpecError(_where(path, line, f"{what}: id {tid!r} must be 1-64 letters, digits, '.', '_' or '-'"))
    note = entry.get("note", "")
    if not isinstance(note, str):
        raise SpecError(_where(path, line, f"{what}: note must be a string"))
    a_n, m_n = normalise_response(audio), normalise_response(mcgurk)
    any_t = entry.get("any", {}) if kind == "tuple" else {}
    exp_t = entry.get("expected", {}) if kind == "tuple" else {}
    for name, table, keys in (("any", any_t, {"audio", "mcgurk"}), ("expected", exp_t, {"audio", "mcgurk", "other"})):
        if not isinstance(table, dict):
            raise SpecError(_where(path, line, f"{what}: [{kind}.{name}] must be a table"))
        bad = sorted(set(table) - keys)
        if bad:
            raise SpecError(_where(path, line, f"{what}: [{kind}.{name}] has unknown key(s) {', '.join(bad)}; "
                                               f"allowed: {', '.join(sorted(keys))}"))

    def with_word(words: tuple[str, ...], w: str) -> tuple[str, ...]:
        return words if w in words else (w,) + words

    any_audio = with_word(_word_list(any_t.get("audio"), "any.audio", path=path, line=line, what=what), a_n)
    any_mcgurk = with_word(_word_list(any_t.get("mcgurk"), "any.mcgurk", path=path, line=line, what=what), m_n)
    exp_audio = with_word(_word_list(exp_t.get("audio"), "expected.audio", path=path, line=line, what=what), a_n)
    exp_mcgurk = with_word(_word_list(exp_t.get("mcgurk"), "expected.mcgurk", path=path, line=line, what=what), m_n)
    exp_other = _word_list(exp_t.get("other"), "expected.other", path=path, line=line, what=what)
    for scheme, aud, mcg in (("any", any_audio, any_mcgurk), ("expected", exp_audio, exp_mcgurk)):
        both = sorted(set(aud) & set(mcg))
        if both:
            raise SpecError(_where(path, line, f"{what}: {', '.join(both)} accepted both as audio and as McGurk under "
                                               f"[{kind}.{scheme}]; a response can have one code only"))
    clash = sorted(set(exp_other) & (set(exp_audio) | set(exp_mcgurk)))
    if clash:
        raise SpecError(_where(path, line, f"{what}: {', '.join(clash)} listed under expected.other and also as "
                                           "audio or McGurk; remove one"))
    return McGurkTuple(
        id=tid, audio=audio, video=video, mcgurk=mcgurk, any_audio=any_audio, any_mcgurk=any_mcgurk,
        expected_audio=exp_audio, expected_mcgurk=exp_mcgurk, expected_other=exp_other,
        audio_choice=_choice(entry, "audio", audio, path=path, line=line, what=what),
        video_choice=_choice(entry, "video", video, path=path, line=line, what=what),
        note=note, line=line,
    )


def parse_tuples(text: str, *, path: str = "<tuples>") -> TupleSet:
    """Parse the TOML text of a tuple file (see the module docstring); :class:`SpecError` on any problem."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: not valid TOML ({exc}); fix the syntax at that line") from None
    fmt = data.get("format")
    if fmt != FORMAT:
        raise SpecError(f"{path}: format = {fmt!r}; a tuple file starts with format = \"{FORMAT}\"")
    if data.get("version") != VERSION:
        raise SpecError(f"{path}: version = {data.get('version')!r}; this hierface reads version = {VERSION}")
    unknown = sorted(set(data) - {"format", "version", "description", "source", "tuple", "example"})
    if unknown:
        raise SpecError(f"{path}: unknown top-level key(s) {', '.join(unknown)}")
    raw_tuples = data.get("tuple")
    if not isinstance(raw_tuples, list) or not raw_tuples:
        raise SpecError(f"{path}: no [[tuple]] entries; add at least one tuple (audio, video, mcgurk)")
    raw_examples = data.get("example", [])
    if not isinstance(raw_examples, list):
        raise SpecError(f"{path}: 'example' must be [[example]] tables")
    t_lines = _header_lines(text, "tuple")
    e_lines = _header_lines(text, "example")
    tuples = [_parse_entry(e, kind="tuple", index=i, path=path, line=t_lines[i] if i < len(t_lines) else None)
              for i, e in enumerate(raw_tuples)]
    examples = [_parse_entry(e, kind="example", index=i, path=path, line=e_lines[i] if i < len(e_lines) else None)
                for i, e in enumerate(raw_examples)]
    seen: dict[str, int | None] = {}
    for t in tuples + examples:
        if t.id in seen:
            raise SpecError(_where(path, t.line, f"duplicate id {t.id!r} (first at line {seen[t.id]}); give each "
                                                 "tuple and example a unique id"))
        seen[t.id] = t.line
    for key in ("description", "source"):
        if not isinstance(data.get(key, ""), str):
            raise SpecError(f"{path}: {key} must be a string")
    return TupleSet(tuples=tuple(tuples), examples=tuple(examples), description=data.get("description", ""),
                    source=data.get("source", ""), path=path, raw=data)


def load_tuples(path: str | os.PathLike) -> TupleSet:
    """Read and validate a tuple file.

    Raises
    ------
    SpecError
        If the file is missing, not TOML, or any tuple is malformed (with the line of the tuple).
    """
    p = Path(path)
    text = read_text(p, what="tuple file", error=SpecError,
                     hint="see examples/mcgurk_thesis_tuples.toml for the format")
    return parse_tuples(text, path=str(p))
