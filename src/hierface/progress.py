"""Progress on long work: a tqdm bar on a terminal, one plain line every half minute in a log.

A tqdm bar redraws itself with carriage returns several times a second. On a terminal that is what a
user wants; written to a file (a CI log, ``cmd > log 2>&1``, a benchmark's captured output) it turns
into one line of hundreds of kilobytes that no one can read. :func:`progress_bar` picks by the
stream: a terminal gets tqdm, anything else gets :class:`LineProgress`, which writes
``DESC: k/n unit (r/s)`` at most every :data:`PROGRESS_LINE_S` seconds and once at the end.

Both answer the part of tqdm's interface the package uses: iteration over a wrapped iterable,
``update(n)``, ``close()`` and use as a context manager.
"""

from __future__ import annotations

import sys
import time
from typing import IO, Iterable, Iterator

#: Seconds between two progress lines when the output is not a terminal.
PROGRESS_LINE_S = 30.0


def stream_is_terminal(stream: IO | None) -> bool:
    """True when ``stream`` is an interactive terminal (False for files, pipes and closed streams)."""
    try:
        return bool(stream is not None and stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


class LineProgress:
    """tqdm's ``update``/``close``/iteration, reported as plain lines.

    ``DESC: k/n unit (r unit/s)`` (``DESC: k unit`` without a total) goes to ``stream`` when at least
    ``every_s`` seconds have passed since the last line, and once more on :meth:`close` unless that
    count was just written. Nothing is written when ``enabled`` is false.
    """

    def __init__(self, iterable: Iterable | None = None, *, total: int | None = None, desc: str = "",
                 unit: str = "it", initial: int = 0, stream: IO | None = None, every_s: float | None = None,
                 enabled: bool = True, clock=time.monotonic):
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total = total
        self.desc = desc
        self.unit = unit
        self.n = int(initial)
        self.stream = stream if stream is not None else sys.stderr
        self.every_s = PROGRESS_LINE_S if every_s is None else float(every_s)
        self.enabled = enabled
        self._clock = clock
        self._start = clock()
        self._last_line = self._start
        self._written_n: int | None = None
        self._closed = False

    # tqdm-like interface ---------------------------------------------------------------------------
    def __iter__(self) -> Iterator:
        if self.iterable is None:
            raise TypeError("LineProgress was made without an iterable; call update() instead")
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def update(self, n: int = 1) -> None:
        self.n += int(n)
        now = self._clock()
        if now - self._last_line >= self.every_s:
            self._write(now)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._written_n != self.n:
            self._write(self._clock())

    def __enter__(self) -> "LineProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -----------------------------------------------------------------------------------------------
    def line(self, now: float | None = None) -> str:
        """The progress line for the current count (``now``: the clock's reading, for the rate)."""
        elapsed = (self._clock() if now is None else now) - self._start
        head = f"{self.desc}: " if self.desc else ""
        count = f"{self.n}/{self.total}" if self.total is not None else f"{self.n}"
        rate = f" ({self.n / elapsed:.1f} {self.unit}/s)" if elapsed > 0 and self.n else ""
        return f"{head}{count} {self.unit}{rate}"

    def _write(self, now: float) -> None:
        self._last_line = now
        if not self.enabled:
            return
        self._written_n = self.n
        try:
            print(self.line(now), file=self.stream, flush=True)
        except (ValueError, OSError):  # a closed or broken stream must not stop the work it reports on
            self.enabled = False


def progress_bar(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "",
                 unit: str = "frame", enabled: bool = True, initial: int = 0, leave: bool = True,
                 stream: IO | None = None, every_s: float | None = None):
    """A progress reporter for ``iterable`` (or for ``update()`` calls): tqdm on a terminal,
    :class:`LineProgress` otherwise. ``enabled=False`` reports nothing (the iterable still passes
    through). ``stream`` defaults to ``sys.stderr`` at call time."""
    stream = sys.stderr if stream is None else stream
    if enabled and stream_is_terminal(stream):
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, leave=leave, file=stream,
                    dynamic_ncols=True)
    return LineProgress(iterable, total=total, desc=desc, unit=unit, initial=initial, stream=stream,
                        every_s=every_s, enabled=enabled)
