"""Keyframe files for the eyes, eyebrows and other keyframed nodes (thesis Ch. 10, 13.4).

A keyframe file (TOML, or the same structure as JSON) says how the
keyframed sub-facial nodes move over time. It holds

* **tracks** - for one node and one appearance mode, *key-moments* (a time
  and a value in standard deviations of that mode), linearly in-betweened and
  held constant before the first and after the last key-moment (Sec. 10.2);
* **behaviours** - ``blink``, ``wink``, ``brow_raise``, ``brow_lower``,
  ``eyes_widen``, ``eyes_narrow`` and ``smile``: an intensity (s.d.) and a
  start time, with onset / hold (apex) / offset durations whose defaults come
  from the thesis's analysis of real trajectories (Sec. 10.1: a blink closes
  in 3 frames and opens in 7 at 25 fps; an eyebrow raise has an onset of about
  6 frames and an offset of about 10);
* **limits** - per node and mode, overriding the default of +-3 s.d.
  (Table 10.1).

Behaviours are written in terms of *semantic* modes ("eye closure", "brow
height", "smile"). Which node, mode and sign carries each of these is found
from the training data and stored with the model as a :class:`ModeMap`; the
same keyframe file therefore animates any model that has such a map.

Behaviours **add** to the key-moment tracks (so a blink on top of eyes that a
track holds half shut closes them further, and overlapping behaviours sum);
the sum is then clipped to the mode's limits, with a ``logging`` warning.

Time. Every frame of a track rendered at ``rate`` Hz stands for the *centre*
of its interval, ``(t + 0.5) / rate`` seconds (the convention of
:mod:`hierface.models.interpolate`). ``frame = k`` in a file means video
frame ``k`` at the file's ``fps`` (default 25), i.e. the time
``(k + 0.5) / fps``; ``time = s`` means ``s`` seconds. Durations (``onset``,
``hold``, ``apex``, ``offset``) are numbers of frames at ``fps``, or seconds
when written ``onset_s`` etc. So a file renders at 25 fps with its key-moments
exactly on frames, and at 50 Hz it equals the 25 fps rendering upsampled by
:func:`hierface.models.interpolate.upsample_tracks`.

Mode indices count from 0 (the thesis's "mode 1" is mode 0 here).

See ``docs/keyframes.md`` for the format and ``examples/keyframes.toml`` for a
worked example.
"""

from __future__ import annotations

import difflib
import json
import logging
import math
import os
import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hierface.errors import SpecError
from hierface.hierarchy.mode_map import SIDES, THESIS_MODEL1_MODE_MAP, ModeMap, ModeRef
from hierface.io.files import read_text

__all__ = [
    "BEHAVIOURS",
    "Behaviour",
    "BehaviourKind",
    "KeyMoment",
    "KeyframeScript",
    "Limit",
    "ModeMap",
    "ModeRef",
    "NodeModes",
    "SIDES",
    "THESIS_MODEL1_MODE_MAP",
    "Track",
    "load_keyframes",
    "parse_keyframes",
    "sd_to_params",
    "params_to_sd",
]

log = logging.getLogger(__name__)

DEFAULT_FPS = 25.0
#: longest animation a keyframe file may describe (every time, duration and end; also ``animate --seconds``)
MAX_SECONDS = 3600.0
DEFAULT_LIMIT_SD = 3.0

@dataclass(frozen=True)
class NodeModes:
    """The appearance modes of one node: the standard deviation of each (``sqrt`` of its eigenvalue)."""

    sd: np.ndarray

    def __post_init__(self) -> None:
        sd = np.asarray(self.sd, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(sd)) or np.any(sd < 0):
            raise ValueError("NodeModes.sd must be finite and >= 0")
        object.__setattr__(self, "sd", sd)

    @property
    def n_modes(self) -> int:
        return int(self.sd.size)


def _as_node_modes(nodes: Mapping[str, NodeModes | Sequence[float] | np.ndarray]) -> dict[str, NodeModes]:
    return {name: m if isinstance(m, NodeModes) else NodeModes(np.asarray(m)) for name, m in nodes.items()}


def sd_to_params(
    tracks_sd: Mapping[str, np.ndarray], nodes: Mapping[str, NodeModes | Sequence[float] | np.ndarray]
) -> dict[str, np.ndarray]:
    """Convert tracks in s.d. units to appearance parameters (multiply each mode by its s.d.).

    Parameters
    ----------
    tracks_sd : {node: (T, n_modes) array}
        As returned by :meth:`KeyframeScript.render`.
    nodes : {node: NodeModes or per-mode s.d. sequence}

    Returns
    -------
    {node: (T, n_modes) float64 array}
    """
    modes = _as_node_modes(nodes)
    out = {}
    for name, tr in tracks_sd.items():
        tr = np.asarray(tr, dtype=np.float64)
        sd = modes[name].sd
        if tr.ndim != 2 or tr.shape[1] != sd.size:
            raise ValueError(f"track of node {name!r} has shape {tr.shape}; expected (T, {sd.size})")
        out[name] = tr * sd
    return out


def params_to_sd(
    params: Mapping[str, np.ndarray], nodes: Mapping[str, NodeModes | Sequence[float] | np.ndarray]
) -> dict[str, np.ndarray]:
    """Inverse of :func:`sd_to_params` (modes with zero s.d. map to 0)."""
    modes = _as_node_modes(nodes)
    out = {}
    for name, tr in params.items():
        sd = modes[name].sd
        tr = np.asarray(tr, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            out[name] = np.where(sd > 0, tr / np.where(sd > 0, sd, 1.0), 0.0)
    return out


# --------------------------------------------------------------------------- behaviours


@dataclass(frozen=True)
class BehaviourKind:
    """A behaviour type: the semantic role it drives, its direction and default timing (file frames at 25 fps)."""

    role: str
    direction: float
    sides: tuple[str, ...]  # allowed values of ``side``; () = the file may not give a side
    default_side: str | None  # the side when none is given; None with non-empty sides: required
    onset: float
    hold: float
    offset: float
    hold_key: str = "hold"
    summary: str = ""


#: The behaviours a keyframe file may use. Durations are frames at the file's fps.
BEHAVIOURS: dict[str, BehaviourKind] = {
    "blink": BehaviourKind("eye_close", +1.0, (), "both", 3, 0, 7,
                           summary="both eyes close (onset 3 frames) and open again (offset 7), Sec. 10.1"),
    "wink": BehaviourKind("eye_close", +1.0, ("left", "right"), None, 3, 0, 7,
                          summary="one eye closes and opens, blink timing"),
    "brow_raise": BehaviourKind("brow_raise", +1.0, ("left", "right", "both"), "both", 6, 25, 10,
                                summary="eyebrow(s) up: onset about 6 frames, offset about 10 (Sec. 10.1)"),
    "brow_lower": BehaviourKind("brow_raise", -1.0, ("left", "right", "both"), "both", 6, 25, 10,
                                summary="eyebrow(s) down, brow timing"),
    "eyes_widen": BehaviourKind("eye_widen", +1.0, ("left", "right", "both"), "both", 6, 25, 10,
                                summary="eye(s) wider; follows the brows' timing (Sec. 10.1, Fig. 10.6)"),
    "eyes_narrow": BehaviourKind("eye_widen", -1.0, ("left", "right", "both"), "both", 6, 25, 10,
                                 summary="eye(s) narrower, brow timing"),
    "smile": BehaviourKind("smile", +1.0, (), None, 10, 25, 15, hold_key="apex",
                           summary="lower-face smile with onset, apex and offset (Sec. 13.4); timings are ours"),
}

_ROLE_WORDS = {
    "eye_close": "eye-closure",
    "eye_widen": "eye-widen",
    "brow_raise": "eyebrow raise",
    "smile": "smile",
}


@dataclass(frozen=True)
class KeyMoment:
    """A value (s.d.) at a time (s) on a track; ``line`` is where the file gives it."""

    time_s: float
    value: float
    line: int = 0


@dataclass(frozen=True)
class Track:
    """Key-moments for one mode of one node."""

    node: str
    mode: int
    keys: tuple[KeyMoment, ...]
    line: int = 0
    node_line: int = 0
    mode_line: int = 0

    def evaluate(self, times: np.ndarray) -> np.ndarray:
        """Linear in-betweening of the key-moments at ``times`` (s), held beyond the ends."""
        kt = np.array([k.time_s for k in self.keys])
        kv = np.array([k.value for k in self.keys])
        return np.interp(times, kt, kv)


@dataclass(frozen=True)
class Behaviour:
    """One behaviour occurrence: a trapezoid 0 -> intensity -> hold -> 0 starting at ``start_s``."""

    kind: str
    start_s: float
    intensity: float
    side: str | None
    onset_s: float
    hold_s: float
    offset_s: float
    line: int = 0

    @property
    def end_s(self) -> float:
        return self.start_s + self.onset_s + self.hold_s + self.offset_s

    def envelope(self, times: np.ndarray) -> np.ndarray:
        """Amount (s.d., >= 0 for a positive intensity) of the behaviour at ``times`` (s)."""
        t = np.asarray(times, dtype=np.float64)
        a = self.start_s
        b = a + self.onset_s
        c = b + self.hold_s
        d = c + self.offset_s
        out = np.zeros_like(t)
        if self.onset_s > 0:
            m = (t > a) & (t < b)
            out[m] = (t[m] - a) / self.onset_s
        out[(t >= b) & (t <= c)] = 1.0
        if self.offset_s > 0:
            m = (t > c) & (t < d)
            out[m] = (d - t[m]) / self.offset_s
        out[out < 1e-9] = 0.0  # a frame centred on an end point (up to rounding) is at rest
        return out * self.intensity

    def sides(self) -> tuple[str, ...]:
        """The sides the behaviour acts on (``()`` for the unsided smile)."""
        if self.side is None:
            return ()
        return SIDES if self.side == "both" else (self.side,)


@dataclass(frozen=True)
class Limit:
    """Allowed range (s.d.) of one mode of one node."""

    node: str
    mode: int
    lo: float
    hi: float
    line: int = 0


# --------------------------------------------------------------------------- script


@dataclass
class KeyframeScript:
    """A parsed keyframe file; :meth:`render` turns it into per-node tracks.

    Attributes
    ----------
    source : str
        The file name (or ``<string>``) used in messages.
    fps : float
        Frame rate of ``frame =`` times and durations in the file.
    tracks : list of Track
    behaviours : list of Behaviour
    limits : list of Limit
        Overrides of ``default_limit``.
    default_limit : float
        Limit (+-, s.d.) of every mode without an override (3 unless the file says).
    declared_duration_s : float or None
        ``duration`` / ``duration_s`` from the file, if given.
    """

    source: str
    fps: float = DEFAULT_FPS
    tracks: list[Track] = field(default_factory=list)
    behaviours: list[Behaviour] = field(default_factory=list)
    limits: list[Limit] = field(default_factory=list)
    default_limit: float = DEFAULT_LIMIT_SD
    declared_duration_s: float | None = None

    @property
    def duration_s(self) -> float:
        """Length in seconds: the declared duration, else up to the last key-moment or behaviour end.

        The last event's frame is included (half a file frame is added after it).
        """
        if self.declared_duration_s is not None:
            return self.declared_duration_s
        ends = [k.time_s for tr in self.tracks for k in tr.keys] + [b.end_s for b in self.behaviours]
        if not ends:
            return 0.0
        return max(ends) + 0.5 / self.fps

    def n_frames(self, *, rate: float) -> int:
        """Number of frames at ``rate`` Hz that cover :attr:`duration_s`."""
        _check_rate(rate)
        return int(math.ceil(self.duration_s * rate - 1e-9))

    def _err(self, line: int, message: str) -> SpecError:
        where = f"{self.source}, line {line}" if line else self.source
        return SpecError(f"{where}: {message}")

    def validate(
        self, *, mode_map: ModeMap, nodes: Mapping[str, NodeModes | Sequence[float] | np.ndarray]
    ) -> None:
        """Check the file against a model: nodes and modes exist, behaviours have modes.

        Raises
        ------
        SpecError
            Naming the file and line, and what to write instead.
        """
        self._resolve(mode_map, _as_node_modes(nodes))

    def _check_node_mode(self, node: str, mode: int, modes: dict[str, NodeModes], node_line: int, mode_line: int) -> None:
        if node not in modes:
            hint = _did_you_mean(node, modes)
            raise self._err(node_line, f"unknown node {node!r}{hint}; this model's nodes are {', '.join(sorted(modes))}")
        n = modes[node].n_modes
        if mode >= n:
            raise self._err(
                mode_line,
                f"node {node!r} has {n} mode(s) (indices 0 to {n - 1}, counting from 0), not mode {mode}; "
                f"write mode = {max(n - 1, 0)} or less",
            )

    def _resolve(self, mode_map: ModeMap, modes: dict[str, NodeModes]) -> list[tuple[Behaviour, list[ModeRef]]]:
        seen: dict[tuple[str, int], Track] = {}
        for tr in self.tracks:
            self._check_node_mode(tr.node, tr.mode, modes, tr.node_line or tr.line, tr.mode_line or tr.line)
            if (tr.node, tr.mode) in seen:
                first = seen[(tr.node, tr.mode)]
                raise self._err(
                    tr.line,
                    f"a second track for node {tr.node!r} mode {tr.mode} (the first is at line {first.line}); "
                    "put all its key-moments in one track",
                )
            seen[(tr.node, tr.mode)] = tr
        for lim in self.limits:
            self._check_node_mode(lim.node, lim.mode, modes, lim.line, lim.line)
        resolved = []
        for b in self.behaviours:
            kind = BEHAVIOURS[b.kind]
            refs = []
            sides = b.sides() or (None,)
            for side in sides:
                ref = mode_map.lookup(kind.role, side)
                what = _ROLE_WORDS[kind.role] + (f" mode for the {side} side" if side else " mode")
                if ref is None:
                    raise self._err(
                        b.line,
                        f"behaviour {b.kind!r} needs the model's {what}, and this model's mode map has none; "
                        "find the mode from the data and add it to the model's mode map, or key the mode "
                        "directly with a [[track]]",
                    )
                if ref.node not in modes or ref.mode >= modes[ref.node].n_modes:
                    raise self._err(
                        b.line,
                        f"behaviour {b.kind!r}: the model's mode map points the {what} at node {ref.node!r} "
                        f"mode {ref.mode}, which the model does not have; the mode map is inconsistent with the model",
                    )
                refs.append(ref)
            resolved.append((b, refs))
        return resolved

    def limits_for(self, node: str, n_modes: int) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper limits (s.d.) of each of a node's ``n_modes`` modes."""
        lo = np.full(n_modes, -self.default_limit)
        hi = np.full(n_modes, self.default_limit)
        for lim in self.limits:
            if lim.node == node and lim.mode < n_modes:
                lo[lim.mode], hi[lim.mode] = lim.lo, lim.hi
        return lo, hi

    def render(
        self,
        *,
        rate: float,
        n_frames: int | None = None,
        mode_map: ModeMap,
        nodes: Mapping[str, NodeModes | Sequence[float] | np.ndarray],
    ) -> dict[str, np.ndarray]:
        """Evaluate the file into a parameter track for every node, in s.d. units.

        Parameters
        ----------
        rate : float
            Output frame rate in Hz (e.g. 50 for parameter tracks, 25 for video).
            Frame ``t`` is evaluated at time ``(t + 0.5) / rate``.
        n_frames : int, optional
            Number of output frames; default covers :attr:`duration_s`.
        mode_map : ModeMap
            The model's semantic modes (which mode closes an eye, raises a brow ...).
        nodes : {node name: NodeModes or per-mode s.d. sequence}
            Every node of the model with its number of modes (the length of its
            s.d. vector). Nodes the file does not touch get zeros (the mean).

        Returns
        -------
        {node: (T, n_modes) float64}
            Values in s.d. of each mode; :func:`sd_to_params` converts them to
            appearance parameters.

        Raises
        ------
        SpecError
            An unknown node or mode, or a behaviour the mode map cannot drive.
        """
        _check_rate(rate)
        modes = _as_node_modes(nodes)
        resolved = self._resolve(mode_map, modes)
        if n_frames is None:
            n_frames = self.n_frames(rate=rate)
        if int(n_frames) != n_frames or n_frames < 0:
            raise ValueError(f"n_frames must be a non-negative integer, got {n_frames!r}")
        n_frames = int(n_frames)
        times = (np.arange(n_frames, dtype=np.float64) + 0.5) / float(rate)
        out = {name: np.zeros((n_frames, m.n_modes)) for name, m in modes.items()}
        for tr in self.tracks:
            out[tr.node][:, tr.mode] = tr.evaluate(times)
        for b, refs in resolved:
            env = b.envelope(times) * BEHAVIOURS[b.kind].direction
            for ref in refs:
                out[ref.node][:, ref.mode] += ref.sign * env
        for name, tr in out.items():
            lo, hi = self.limits_for(name, tr.shape[1])
            for j in range(tr.shape[1]):
                col = tr[:, j]
                bad = (col < lo[j] - 1e-12) | (col > hi[j] + 1e-12)
                if bad.any():
                    first = int(np.flatnonzero(bad)[0])
                    last = int(np.flatnonzero(bad)[-1])
                    log.warning(
                        "%s: node %r mode %d goes beyond its limits [%g, %g] s.d. (extreme %.3g) in %d frame(s) "
                        "between %.3f s and %.3f s (frames %d-%d at %g Hz); clipped",
                        self.source, name, j, lo[j], hi[j],
                        float(col[bad][np.argmax(np.abs(col[bad]))]), int(bad.sum()),
                        float(times[first]), float(times[last]), first, last, rate,
                    )
                np.clip(col, lo[j], hi[j], out=col)
        return out


def _check_rate(rate: float) -> None:
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive number of frames per second, got {rate!r}")


def _did_you_mean(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(str(word), list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


# --------------------------------------------------------------------------- locating lines


class _Locator:
    """Finds the line of a table, an array element or a key in TOML or JSON text (best effort).

    Every method falls back to something sensible (the enclosing element's
    first line) rather than failing: it only serves error messages.
    """

    def __init__(self, text: str) -> None:
        self.text = _mask_comments(text)
        self._headers = [
            (m.start(), m.group(1), m.group(2).strip())
            for m in re.finditer(r"(?m)^[ \t]*(\[\[?)([^\[\]\n]+)\]\]?", text)
        ]

    def line(self, offset: int) -> int:
        return self.text.count("\n", 0, max(offset, 0)) + 1

    def _table_end(self, start: int, name: str) -> int:
        for pos, _, hname in self._headers:
            if pos > start and not hname.startswith(name + "."):
                return pos
        return len(self.text)

    def element(self, name: str, index: int, within: tuple[int, int] | None = None,
                header: str | None = None) -> tuple[int, int] | None:
        """Span of element ``index`` of array ``name`` (``[[header]]`` tables or ``name = [...]``)."""
        lo, hi = within if within is not None else (0, len(self.text))
        header = header or name
        starts = [pos for pos, br, hname in self._headers if br == "[[" and hname == header and lo <= pos < hi]
        if starts:
            if index < len(starts):
                s = starts[index]
                return s, min(self._table_end(s, header), hi)
            return None
        key = self.key(name, (lo, hi))
        if key is None:
            return None
        open_pos = self.text.find("[", key, hi)
        if open_pos < 0:
            return None
        elems = _array_elements(self.text, open_pos, hi)
        return elems[index] if index < len(elems) else None

    def key(self, name: str, within: tuple[int, int] | None = None) -> int | None:
        """Offset of ``name =`` / ``"name":`` inside ``within`` (first match)."""
        lo, hi = within if within is not None else (0, len(self.text))
        pat = re.compile(r"(?:^|[{,\s])([\"']?)" + re.escape(name) + r"\1\s*[=:]", re.M)
        m = pat.search(self.text, lo, hi)
        if m is None:
            return None
        return m.start() + (len(m.group(0)) - len(m.group(0).lstrip("{, \t\r\n")))

    def table(self, dotted: str) -> tuple[int, int] | None:
        """Span of a ``[dotted]`` table header."""
        for pos, br, hname in self._headers:
            if br == "[" and hname == dotted:
                return pos, self._table_end(pos, dotted)
        return None


def _mask_comments(text: str) -> str:
    """``text`` with every ``# ...`` comment (outside strings) blanked out, offsets unchanged."""
    out = list(text)
    i = 0
    while i < len(text):
        c = text[i]
        if c in "\"'":
            i = _skip_string(text, i)
            continue
        if c == "#":
            j = text.find("\n", i)
            j = len(text) if j < 0 else j
            out[i:j] = " " * (j - i)
            i = j
            continue
        i += 1
    return "".join(out)


def _skip_string(text: str, i: int) -> int:
    q = text[i]
    if text.startswith(q * 3, i):
        end = text.find(q * 3, i + 3)
        return len(text) if end < 0 else end + 3
    j = i + 1
    while j < len(text):
        c = text[j]
        if c == "\\" and q == '"':
            j += 2
            continue
        if c == q or c == "\n":
            return j + 1
        j += 1
    return j


def _array_elements(text: str, open_pos: int, hi: int) -> list[tuple[int, int]]:
    """(start, end) offsets of the top-level elements of the array opening at ``open_pos``."""
    depth = 0
    start: int | None = None
    elems: list[tuple[int, int]] = []
    i = open_pos
    while i < hi:
        c = text[i]
        if c == "#":
            nl = text.find("\n", i)
            if nl < 0:
                break
            i = nl
            continue
        if depth == 1 and start is None and c not in " \t\r\n,]":
            start = i
        if c in "\"'":
            i = _skip_string(text, i)
            continue
        if c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
            if depth == 0:
                if start is not None:
                    elems.append((start, i))
                break
        elif c == "," and depth == 1:
            if start is not None:
                elems.append((start, i))
            start = None
        i += 1
    return elems


# --------------------------------------------------------------------------- parsing

_TOP_KEYS = ("fps", "duration", "duration_s", "default_limit", "limits", "track", "behaviour", "description")
_TRACK_KEYS = ("node", "mode", "keys")
_KEY_KEYS = ("frame", "time", "value")
_DURATION_KEYS = ("onset", "hold", "apex", "offset")


class _Parser:
    def __init__(self, text: str, source: str) -> None:
        self.text = text
        self.source = source
        self.loc = _Locator(text)
        self.fps = DEFAULT_FPS

    # -- errors
    def fail(self, line: int, message: str) -> SpecError:
        where = f"{self.source}, line {line}" if line else self.source
        return SpecError(f"{where}: {message}")

    def key_line(self, name: str, span: tuple[int, int] | None, default: int = 0) -> int:
        off = self.loc.key(name, span)
        if off is None:
            return default or (self.loc.line(span[0]) if span else 1)
        return self.loc.line(off)

    # -- values
    def bounded(self, seconds: float, what: str, line: int) -> float:
        """``seconds`` if within :data:`MAX_SECONDS`, else a :class:`SpecError` saying the bound."""
        if seconds > MAX_SECONDS:
            raise self.fail(line, f"{what} is {seconds:.4g} s; keyframe files are limited to {MAX_SECONDS:g} s "
                                  f"({MAX_SECONDS / 3600:g} hour): split a longer animation")
        return seconds

    def number(self, value: Any, what: str, line: int, example: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(line, f"{what} must be a number, got {value!r}; write e.g. {example}")
        return float(value)

    def check_keys(self, table: Mapping, allowed: Sequence[str], what: str, span: tuple[int, int] | None) -> None:
        for k in table:
            if k not in allowed:
                hint = _did_you_mean(k, allowed)
                raise self.fail(
                    self.key_line(k, span),
                    f"unknown key {k!r} in {what}{hint}; the keys allowed there are {', '.join(allowed)}",
                )

    def moment(self, table: Mapping, what: str, span: tuple[int, int] | None, *, required: bool = True) -> float | None:
        """Seconds of ``frame = k`` (frame centre) or ``time = s``."""
        has_f, has_t = "frame" in table, "time" in table
        line0 = self.loc.line(span[0]) if span else 0
        if has_f and has_t:
            raise self.fail(self.key_line("time", span, line0),
                            f"{what} gives both frame and time; keep one (frame = N at {self.fps:g} fps, or time = seconds)")
        if not (has_f or has_t):
            if not required:
                return None
            raise self.fail(line0, f"{what} has no time; add frame = N (a frame at {self.fps:g} fps) or time = S (seconds)")
        key = "frame" if has_f else "time"
        line = self.key_line(key, span, line0)
        v = self.number(table[key], key, line, f"{key} = 12" if has_f else f"{key} = 0.48")
        if v < 0:
            raise self.fail(line, f"{key} = {table[key]!r} is negative; times start at {key} = 0")
        return self.bounded((v + 0.5) / self.fps if has_f else v, f"{key} = {table[key]!r}", line)

    def duration(self, table: Mapping, name: str, default_frames: float, span: tuple[int, int] | None) -> float:
        a, b = name, name + "_s"
        line0 = self.loc.line(span[0]) if span else 0
        if a in table and b in table:
            raise self.fail(self.key_line(b, span, line0), f"give {a} (frames) or {b} (seconds), not both")
        if a in table or b in table:
            k = a if a in table else b
            line = self.key_line(k, span, line0)
            v = self.number(table[k], k, line, f"{k} = 3")
            if v < 0:
                raise self.fail(line, f"{k} = {table[k]!r} is negative; durations are >= 0")
            return self.bounded(v / self.fps if k == a else v, f"{k} = {table[k]!r}", line)
        return default_frames / self.fps

    # -- sections
    def parse(self, data: Mapping[str, Any]) -> KeyframeScript:
        if not isinstance(data, Mapping):
            raise self.fail(1, "a keyframe file must be a table of settings, tracks and behaviours")
        first_header = self.loc._headers[0][0] if self.loc._headers else len(self.text)
        top = (0, first_header)
        for k in data:
            if k not in _TOP_KEYS:
                hint = _did_you_mean(k, _TOP_KEYS)
                off = self.loc.key(k) or next((p for p, _, h in self.loc._headers if h.split(".")[0] == k), 0)
                raise self.fail(self.loc.line(off),
                                f"unknown section or key {k!r}{hint}; a keyframe file has {', '.join(_TOP_KEYS)}")
        if "fps" in data:
            line = self.key_line("fps", top)
            self.fps = self.number(data["fps"], "fps", line, "fps = 25")
            if self.fps <= 0:
                raise self.fail(line, f"fps must be positive, got {data['fps']!r}; write e.g. fps = 25")
        script = KeyframeScript(source=self.source, fps=self.fps)
        if "description" in data and not isinstance(data["description"], str):
            raise self.fail(self.key_line("description", top), 'description must be a string: description = "..."')
        if "duration" in data and "duration_s" in data:
            raise self.fail(self.key_line("duration_s", top), "give duration (frames) or duration_s (seconds), not both")
        for k in ("duration", "duration_s"):
            if k in data:
                line = self.key_line(k, top)
                v = self.number(data[k], k, line, f"{k} = 200" if k == "duration" else f"{k} = 8.0")
                if v < 0:
                    raise self.fail(line, f"{k} must be >= 0, got {data[k]!r}")
                script.declared_duration_s = self.bounded(v / self.fps if k == "duration" else v,
                                                          f"{k} = {data[k]!r}", line)
        if "default_limit" in data:
            line = self.key_line("default_limit", top)
            v = self.number(data["default_limit"], "default_limit", line, "default_limit = 3.0")
            if v <= 0:
                raise self.fail(line, f"default_limit must be positive (s.d.), got {data['default_limit']!r}")
            script.default_limit = v
        script.tracks = self.tracks(data.get("track", []))
        script.behaviours = self.behaviours(data.get("behaviour", []))
        for b in script.behaviours:
            self.bounded(b.end_s, f"the end of this {b.kind} (start + onset + hold + offset)", b.line)
        script.limits = self.limits(data.get("limits", {}))
        return script

    def _array(self, items: Any, name: str, example: str) -> list:
        if isinstance(items, Mapping):
            items = [items]
        if not isinstance(items, list):
            off = self.loc.key(name) or 0
            raise self.fail(self.loc.line(off), f"{name} must be a list of tables; write {example}")
        return items

    def tracks(self, items: Any) -> list[Track]:
        out = []
        for i, tr in enumerate(self._array(items, "track", "[[track]] tables")):
            span = self.loc.element("track", i)
            line0 = self.loc.line(span[0]) if span else 0
            if not isinstance(tr, Mapping):
                raise self.fail(line0, f"track {i + 1} must be a table with node, mode and keys")
            self.check_keys(tr, _TRACK_KEYS, "a [[track]]", span)
            for req, ex in (("node", 'node = "left_eyebrow"'), ("mode", "mode = 0"), ("keys", "keys = [{ frame = 0, value = 0.0 }]")):
                if req not in tr:
                    raise self.fail(line0, f"[[track]] has no {req}; add {ex}")
            node_line = self.key_line("node", span, line0)
            if not isinstance(tr["node"], str) or not tr["node"]:
                raise self.fail(node_line, f'node must be a node name in quotes, e.g. node = "left_eye", got {tr["node"]!r}')
            mode_line = self.key_line("mode", span, line0)
            m = tr["mode"]
            if isinstance(m, bool) or not isinstance(m, int) or m < 0:
                raise self.fail(mode_line, f"mode must be a whole number >= 0 (modes count from 0), got {m!r}; write e.g. mode = 0")
            keys_raw = tr["keys"]
            if not isinstance(keys_raw, list) or not keys_raw:
                raise self.fail(self.key_line("keys", span, line0),
                                "keys must be a non-empty list, e.g. keys = [{ frame = 0, value = 0.0 }, { frame = 25, value = 2.0 }]")
            keys = []
            for j, k in enumerate(keys_raw):
                kspan = self.loc.element("keys", j, span, header="track.keys") if span else None
                kline = self.loc.line(kspan[0]) if kspan else line0
                if not isinstance(k, Mapping):
                    raise self.fail(kline, f"key-moment {j + 1} must be a table like {{ frame = 12, value = 1.5 }}, got {k!r}")
                self.check_keys(k, _KEY_KEYS, "a key-moment", kspan)
                t = self.moment(k, "key-moment", kspan or (0, 0))
                if "value" not in k:
                    raise self.fail(kline, "key-moment has no value; add value = 1.5 (in s.d. of the mode)")
                v = self.number(k["value"], "value", self.key_line("value", kspan, kline), "value = 1.5")
                keys.append(KeyMoment(t, v, kline))
            keys.sort(key=lambda km: km.time_s)
            for a, b in zip(keys, keys[1:]):
                if abs(a.time_s - b.time_s) < 1e-9:
                    raise self.fail(b.line, f"two key-moments at the same time ({a.time_s:.4g} s, lines {a.line} and {b.line}); "
                                    "move one, or delete one")
            out.append(Track(tr["node"], m, tuple(keys), line0, node_line, mode_line))
        return out

    def behaviours(self, items: Any) -> list[Behaviour]:
        out = []
        for i, b in enumerate(self._array(items, "behaviour", "[[behaviour]] tables")):
            span = self.loc.element("behaviour", i)
            line0 = self.loc.line(span[0]) if span else 0
            if not isinstance(b, Mapping):
                raise self.fail(line0, f'behaviour {i + 1} must be a table with type, a time and intensity')
            if "type" not in b:
                raise self.fail(line0, f'[[behaviour]] has no type; add type = "blink" (one of {", ".join(BEHAVIOURS)})')
            kind_name = b["type"]
            tline = self.key_line("type", span, line0)
            if kind_name not in BEHAVIOURS:
                hint = _did_you_mean(str(kind_name), BEHAVIOURS)
                raise self.fail(tline, f"unknown behaviour {kind_name!r}{hint}; write one of {', '.join(BEHAVIOURS)}")
            kind = BEHAVIOURS[kind_name]
            allowed = ["type", "frame", "time", "intensity"]
            if kind.sides:
                allowed.append("side")
            for d in ("onset", kind.hold_key, "offset"):
                allowed += [d, d + "_s"]
            for k in b:
                if k not in allowed:
                    if k == "side" and kind_name == "blink":
                        msg = 'a blink closes both eyes; for one eye write type = "wink" with side = "left" or "right"'
                    elif k == "side":
                        msg = f"{kind_name} has no side; delete the side key"
                    elif k.removesuffix("_s") in ("hold", "apex"):
                        msg = f"{kind_name} calls its held part {kind.hold_key!r}; write {kind.hold_key} = ..."
                    else:
                        msg = f"unknown key {k!r} in a {kind_name} behaviour{_did_you_mean(k, allowed)}; allowed: {', '.join(allowed)}"
                    raise self.fail(self.key_line(k, span, line0), msg)
            start = self.moment(b, f"behaviour {kind_name!r}", span or (0, 0))
            if "intensity" not in b:
                raise self.fail(line0, f"{kind_name} has no intensity; add intensity = 3.0 "
                                f"(its peak, in s.d. of the {_ROLE_WORDS[kind.role]} mode)")
            iline = self.key_line("intensity", span, line0)
            inten = self.number(b["intensity"], "intensity", iline, "intensity = 3.0")
            if inten < 0:
                opposite = {"brow_raise": "brow_lower", "brow_lower": "brow_raise",
                            "eyes_widen": "eyes_narrow", "eyes_narrow": "eyes_widen"}.get(kind_name)
                extra = f', or type = "{opposite}" for the opposite direction' if opposite else ""
                raise self.fail(iline, f"intensity must be >= 0 (s.d.), got {inten:g}; write intensity = {-inten:g}{extra}")
            side: str | None = kind.default_side
            if kind.sides:
                if "side" in b:
                    side = b["side"]
                    if side not in kind.sides:
                        raise self.fail(self.key_line("side", span, line0),
                                        f"side {side!r} is not one of {', '.join(kind.sides)} for {kind_name}; "
                                        f'write side = "{kind.sides[0]}" (the speaker\'s own left/right)')
                elif kind.default_side is None:
                    raise self.fail(line0, f'{kind_name} needs a side; add side = "left" or side = "right" (the speaker\'s own)')
            out.append(Behaviour(
                kind=kind_name, start_s=float(start), intensity=inten, side=side,
                onset_s=self.duration(b, "onset", kind.onset, span),
                hold_s=self.duration(b, kind.hold_key, kind.hold, span),
                offset_s=self.duration(b, "offset", kind.offset, span),
                line=line0,
            ))
        return out

    def limits(self, data: Any) -> list[Limit]:
        lim_off = self.loc.key("limits") or next((p for p, _, h in self.loc._headers if h.split(".")[0] == "limits"), 0)
        if not isinstance(data, Mapping):
            raise self.fail(self.loc.line(lim_off), "limits must be a table: [limits.left_eye] then 1 = [0.0, 3.0]")
        out = []
        for node, per_mode in data.items():
            span = self.loc.table(f"limits.{node}")
            if span is None:
                off = self.loc.key(node, (lim_off, len(self.text)))
                span = (off, len(self.text)) if off is not None else (lim_off, len(self.text))
            nline = self.loc.line(span[0])
            if not isinstance(per_mode, Mapping):
                raise self.fail(nline, f"limits for {node!r} must be a table of mode = [low, high], e.g. {node} = {{ 1 = [0.0, 3.0] }}")
            for mode_key, rng in per_mode.items():
                line = self.key_line(str(mode_key), span, nline)
                if not re.fullmatch(r"\d+", str(mode_key)):
                    raise self.fail(line, f"limits for {node!r}: {mode_key!r} is not a mode index; write e.g. 1 = [0.0, 3.0]")
                if (not isinstance(rng, list) or len(rng) != 2
                        or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in rng)):
                    raise self.fail(line, f"limit of {node!r} mode {mode_key} must be [low, high] in s.d., e.g. {mode_key} = [-3.0, 3.0]")
                lo, hi = float(rng[0]), float(rng[1])
                if lo > hi:
                    raise self.fail(line, f"limit of {node!r} mode {mode_key}: low {lo:g} is above high {hi:g}; write {mode_key} = [{hi:g}, {lo:g}]")
                out.append(Limit(str(node), int(mode_key), lo, hi, line))
        return out


def _decode(text: str, source: str) -> dict:
    is_json = source.lower().endswith(".json") or (not source.lower().endswith(".toml") and text.lstrip().startswith("{"))
    if is_json:
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise SpecError(f"{source}, line {exc.lineno}: not valid JSON ({exc.msg} at column {exc.colno})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"at line (\d+)", msg)
        line = int(m.group(1)) if m else text.count("\n") + 1
        raise SpecError(
            f"{source}, line {line}: not valid TOML ({msg}); check quotes around names (node = \"left_eye\"), "
            "'=' between key and value, and closed [ ] and { }"
        ) from None


def parse_keyframes(text: str, *, source: str = "<string>") -> KeyframeScript:
    """Parse keyframe-file text (TOML, or JSON when ``source`` ends in ``.json`` or it starts with ``{``).

    Parameters
    ----------
    text : str
    source : str
        Name used in error messages (normally the file path).

    Raises
    ------
    SpecError
        With the file, the line and what to write instead.
    """
    data = _decode(text, source)
    return _Parser(text, source).parse(data)


def load_keyframes(path: str | os.PathLike) -> KeyframeScript:
    """Read and parse a keyframe file (``.toml`` or ``.json``).

    Raises
    ------
    InputFileError
        The file cannot be read.
    SpecError
        The file is not a valid keyframe file (message names file and line).
    """
    p = Path(path)
    text = read_text(p, what="keyframe file", hint="check the path")
    return parse_keyframes(text, source=str(p))
