"""GRID-style word alignments (``.align`` files).

Each line is ``start end word`` with times in 1/25000 s, so at 25 fps
``start // 1000`` is the video frame index. ``sil`` marks silence and ``sp``
a short pause; both are kept as entries but left out of the transcript.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

from hierface.errors import AlignmentError
from hierface.io.files import read_text

ALIGN_TICKS_PER_SECOND = 25_000
NON_WORDS = frozenset({"sil", "sp"})


@dataclass(frozen=True)
class AlignedWord:
    """One aligned token: times in seconds from the start of its clip."""

    word: str
    start_s: float
    end_s: float

    @property
    def is_silence(self) -> bool:
        return self.word in NON_WORDS

    def frame_range(self, fps: float) -> tuple[int, int]:
        """Video frames ``[first, stop)`` the token overlaps at ``fps``."""
        first = int(self.start_s * fps + 1e-9)
        stop = max(first + 1, int(-(-self.end_s * fps // 1)))  # ceil
        return first, stop

    def to_dict(self) -> dict:
        return asdict(self)


def parse_align(path: str | os.PathLike) -> list[AlignedWord]:
    """Read a ``.align`` file; raise :class:`AlignmentError` naming the line on bad input."""
    path = Path(path)
    text = read_text(path, what="alignment file", error=AlignmentError)
    words: list[AlignedWord] = []
    previous_end = 0
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 3:
            raise AlignmentError(f"{path}:{lineno}: expected 'start end word', got {line.strip()!r}")
        try:
            start, end = int(parts[0]), int(parts[1])
        except ValueError:
            raise AlignmentError(f"{path}:{lineno}: start and end must be integers (1/25000 s), got {line.strip()!r}") from None
        if start < 0 or end < start:
            raise AlignmentError(f"{path}:{lineno}: bad time range {start}..{end}")
        if start < previous_end:
            raise AlignmentError(f"{path}:{lineno}: starts at {start}, before the previous entry ends ({previous_end})")
        previous_end = end
        words.append(AlignedWord(parts[2], start / ALIGN_TICKS_PER_SECOND, end / ALIGN_TICKS_PER_SECOND))
    if not words:
        raise AlignmentError(f"{path}: holds no alignment lines")
    return words


def transcript(words: list[AlignedWord]) -> str:
    """The spoken words, silences left out."""
    return " ".join(w.word for w in words if not w.is_silence)


def check_fits(words: list[AlignedWord], *, duration_s: float, path: str | os.PathLike, tolerance_s: float = 0.1) -> None:
    """Raise :class:`AlignmentError` when an alignment runs past its clip's end.

    GRID alignments end a few milliseconds before or after the last frame, so a
    small ``tolerance_s`` is allowed.
    """
    end = words[-1].end_s
    if end > duration_s + tolerance_s:
        raise AlignmentError(
            f"{path}: alignment ends at {end:.3f} s but its clip lasts {duration_s:.3f} s; "
            "is it the alignment of another clip?"
        )
