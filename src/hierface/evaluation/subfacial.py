"""Sub-facial variation analysis: blinks in the eye parameters of the training corpus (thesis Sec. 10.1).

The thesis reads blink timing and magnitude off the trajectories of the eye
nodes' open/close appearance parameter (Fig. 10.2): onset (closing) about 3
frames, offset (reopening) about 7, a whole blink about 10 frames (0.4 s) at
25 fps, magnitudes of about 3 s.d. These numbers set the defaults of keyframed
blinks (:mod:`hierface.synthesis.keyframes`). This module measures them on
any trained model.

Track
    For each eye, the ``eye_open`` mode found by
    :mod:`hierface.hierarchy.semantics`, as ``o(t) = sign * c_mode(t) / sd``:
    standard deviations of that mode, signed so that **+ is more open** for
    both eyes (the thesis's plots mirror the two eyes; ours do not). Frames
    the model did not train on are NaN.

Rule (:class:`BlinkRule`), applied to each observation (sentence) separately
    1. *Open level* ``L(t)``: running median of ``o`` over ``open_window_s``
       (3 s; reflected at the ends of an observation). A blink lasts about
       0.4 s, so it fills about a tenth of the window and leaves the median at
       the open level; closures up to about half the window (1.5 s) are still
       seen; slow changes (a narrowing of the eyes, a downward gaze) move the
       level with them and are not taken for blinks.
    2. *Drop* ``d(t) = L(t) - o(t)``. A blink is a run of frames with
       ``d > threshold_sd`` (1.5 s.d.). The mode's s.d. is taken over the whole
       corpus; the blinks the thesis shows move the open/close mode by 3-4 s.d.
       (-0.65 to 3.25 s.d.), so half of that separates blinks from the
       frame-to-frame jitter of an open eye, which stays well under 1 s.d.
       (measured; see ``docs/analysis.md``). Runs between which the eye does
       not reopen (``d`` never falls to ``reopen_frac`` of the larger drop)
       are one event.
    3. *Magnitude* ``= max d`` at the apex frame ``m`` (s.d.).
       *Apex*: the frames around ``m`` with ``d >= (1 - apex_frac) * magnitude``
       (held within 20 % of the deepest closure). *Onset start* ``s``: the
       last frame before the apex with ``d <= reopen_frac * magnitude`` (still
       at the open level, within 15 % of the drop); *reopened* ``e``: the first
       such frame after it.
    4. Durations in frames: ``onset = a0 - s``, ``apex = a1 - a0 + 1``,
       ``offset = e - a1`` (``a0``, ``a1`` the first and last apex frames), so
       ``onset + apex + offset - 1 = e - s`` and the thesis's blink (open at
       frame 4, peak at 7, reopened by 14) has onset 3, apex 1, offset 7.
       An event whose ``s`` or ``e`` would lie outside its observation is
       *incomplete* (``complete = False``; left out of the medians); one longer
       than ``max_duration_s`` (1 s) is a ``"closure"``, not a ``"blink"``.

Both eyes: blinks of the two eyes whose apexes are within ``pair_frames``
(3) of each other are one bilateral blink; the rest are one-eyed (winks or a
miss in the other eye).
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.ndimage import median_filter

from hierface.errors import CorpusError, HierfaceError, SpecError

__all__ = [
    "Blink",
    "BlinkRule",
    "BlinkAnalysis",
    "detect_blinks",
    "pair_blinks",
    "summarise_blinks",
    "open_level",
    "finite_segments",
    "openness_track",
    "analyse_blinks",
    "plot_blinks",
    "plot_trajectory",
    "blink_table",
    "EYES",
]

log = logging.getLogger(__name__)

EYES = ("left", "right")


@dataclass(frozen=True)
class BlinkRule:
    """Parameters of blink detection (see the module docstring for the rule).

    Attributes
    ----------
    threshold_sd : a blink drops more than this many s.d. below the open level (1.5)
    open_window_s : running-median window of the open level, seconds (3.0)
    reopen_frac : "at the open level" = drop within this fraction of the magnitude (0.15)
    apex_frac : "at the apex" = drop within this fraction of the magnitude from the deepest (0.2)
    max_duration_s : longer events (onset start to reopened) are closures, not blinks (1.0)
    pair_frames : left/right apexes this close (frames) are one bilateral blink (3)
    """

    threshold_sd: float = 1.5
    open_window_s: float = 3.0
    reopen_frac: float = 0.15
    apex_frac: float = 0.2
    max_duration_s: float = 1.0
    pair_frames: int = 3

    def check(self) -> None:
        if not self.threshold_sd > 0:
            raise SpecError(f"blink threshold must be > 0 s.d., got {self.threshold_sd}")
        if not self.open_window_s > 0:
            raise SpecError(f"open-level window must be > 0 s, got {self.open_window_s}")
        if not 0 <= self.reopen_frac < 1 or not 0 <= self.apex_frac < 1:
            raise SpecError("reopen_frac and apex_frac must be in [0, 1)")
        if self.reopen_frac >= 1 - self.apex_frac:
            raise SpecError("reopen_frac must be below 1 - apex_frac (the open level must lie above the apex)")
        if not self.max_duration_s > 0 or self.pair_frames < 0:
            raise SpecError("max_duration_s must be > 0 and pair_frames >= 0")


@dataclass(frozen=True)
class Blink:
    """One detected eye closure. Frames are indices into the analysed track (corpus frames for a model).

    Attributes
    ----------
    start : last frame at the open level before the closure (onset begins after it)
    apex_start, apex_stop : first and last frame held near the minimum (inclusive)
    end : first frame reopened
    onset, apex, offset : durations in frames (``apex_start - start``, ``apex_stop - apex_start + 1``,
        ``end - apex_stop``)
    magnitude : drop below the open level at the deepest frame, s.d.
    open_level, apex_value : the track's open level and value at the deepest frame, s.d.
    deepest : frame of the deepest closure
    complete : both the open frame before and the reopened frame after lie inside the observation
    kind : ``"blink"`` or ``"closure"`` (longer than ``max_duration_s``)
    eye : "left"/"right" (the speaker's own) or ""
    observation : name of the observation it lies in, or ""
    """

    start: int
    apex_start: int
    apex_stop: int
    end: int
    magnitude: float
    open_level: float
    apex_value: float
    deepest: int
    complete: bool = True
    kind: str = "blink"
    eye: str = ""
    observation: str = ""

    @property
    def onset(self) -> int:
        return self.apex_start - self.start

    @property
    def apex(self) -> int:
        return self.apex_stop - self.apex_start + 1

    @property
    def offset(self) -> int:
        return self.end - self.apex_stop

    @property
    def duration(self) -> int:
        """Frames from the last open frame to the first reopened one (``end - start``)."""
        return self.end - self.start

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.update(onset=self.onset, apex=self.apex, offset=self.offset, duration=self.duration)
        for k in ("magnitude", "open_level", "apex_value"):
            d[k] = round(float(d[k]), 4)
        return d


# ----------------------------------------------------------------------------- detection on a track


def finite_segments(track: np.ndarray, bounds: Sequence[tuple[int, int]] | None = None) -> list[tuple[int, int]]:
    """Half-open ``(start, stop)`` runs of finite values, split at every ``bounds`` range's edges.

    ``bounds`` (e.g. observations' frame ranges) limit the runs to lie inside one range each.
    """
    x = np.asarray(track, dtype=np.float64)
    ranges = [(0, x.size)] if bounds is None else [(max(0, int(a)), min(x.size, int(b))) for a, b in bounds]
    out = []
    for a, b in ranges:
        if b <= a:
            continue
        ok = np.concatenate([[False], np.isfinite(x[a:b]), [False]])
        edges = np.flatnonzero(np.diff(ok.astype(np.int8)))
        out += [(a + int(s), a + int(e)) for s, e in zip(edges[::2], edges[1::2])]
    return out


def open_level(x: np.ndarray, *, fps: float, window_s: float = 3.0) -> np.ndarray:
    """Running median of a finite 1-D track over ``window_s`` seconds (odd window, reflected at the ends)."""
    x = np.asarray(x, dtype=np.float64)
    w = max(1, int(round(window_s * fps)))
    w += 1 - w % 2
    if x.size < w:
        w = x.size if x.size % 2 else max(1, x.size - 1)
    return median_filter(x, size=w, mode="reflect")


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], mask, [False]])
    e = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(e[::2], e[1::2])]


def detect_blinks(track: np.ndarray, *, fps: float, rule: BlinkRule | None = None,
                  segments: Sequence[tuple[int, int]] | None = None, eye: str = "",
                  names: Sequence[str] | None = None) -> list[Blink]:
    """Blinks in an openness track (s.d. units, + = open).

    Parameters
    ----------
    track : (T,) float
        Openness, NaN where unknown.
    fps : float
        Frame rate of the track (sets the open-level window and the closure limit).
    rule : BlinkRule, optional
    segments : [(start, stop)], optional
        Ranges analysed separately (observations); default: the finite runs of
        ``track``. NaN frames inside a segment split it further.
    eye : str
        Label stored on each blink.
    names : sequence of str, optional
        A name per segment (stored as ``Blink.observation``).

    Returns
    -------
    list of Blink, in time order
    """
    rule = rule or BlinkRule()
    rule.check()
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    x_all = np.asarray(track, dtype=np.float64)
    if x_all.ndim != 1:
        raise ValueError(f"track must be 1-D, got shape {x_all.shape}")
    if segments is None:
        segments = [(0, x_all.size)]
        names = None
    out: list[Blink] = []
    for si, (sa, sb) in enumerate(segments):
        label = names[si] if names is not None else ""
        for a, b in finite_segments(x_all, [(sa, sb)]):
            out += _detect_segment(x_all[a:b], a, fps, rule, eye, label)
    return out


def _detect_segment(x: np.ndarray, offset: int, fps: float, rule: BlinkRule, eye: str, label: str) -> list[Blink]:
    n = x.size
    if n < 3:
        return []
    L = open_level(x, fps=fps, window_s=rule.open_window_s)
    d = L - x
    runs = _runs(d > rule.threshold_sd)
    # merge runs between which the eye never reopens
    merged: list[list[int]] = []
    for a, b in runs:
        if merged:
            pa, pb = merged[-1]
            mag = max(d[pa:pb].max(), d[a:b].max())
            if d[pb:a].min() > rule.reopen_frac * mag:
                merged[-1][1] = b
                continue
        merged.append([a, b])
    out = []
    max_frames = rule.max_duration_s * fps
    for a, b in merged:
        m = a + int(np.argmax(d[a:b]))
        mag = float(d[m])
        lo, hi = rule.reopen_frac * mag, (1.0 - rule.apex_frac) * mag
        a0 = m
        while a0 - 1 >= 0 and d[a0 - 1] >= hi:
            a0 -= 1
        a1 = m
        while a1 + 1 < n and d[a1 + 1] >= hi:
            a1 += 1
        s = a0 - 1
        while s >= 0 and d[s] > lo:
            s -= 1
        e = a1 + 1
        while e < n and d[e] > lo:
            e += 1
        complete = s >= 0 and e < n
        s, e = max(s, 0), min(e, n - 1)
        kind = "closure" if (e - s) > max_frames else "blink"
        out.append(Blink(start=offset + s, apex_start=offset + a0, apex_stop=offset + a1, end=offset + e,
                         magnitude=mag, open_level=float(L[m]), apex_value=float(x[m]), deepest=offset + m,
                         complete=bool(complete), kind=kind, eye=eye, observation=label))
    return out


def pair_blinks(left: Sequence[Blink], right: Sequence[Blink], *,
                pair_frames: int = 3) -> list[tuple[Blink | None, Blink | None]]:
    """Match left- and right-eye blinks whose deepest frames are within ``pair_frames``; time-ordered pairs.

    Greedy by closeness; an unmatched blink is paired with None (a wink, or a miss in the other eye).
    """
    cands = sorted(((abs(l.deepest - r.deepest), i, j) for i, l in enumerate(left) for j, r in enumerate(right)
                    if abs(l.deepest - r.deepest) <= pair_frames))
    used_l, used_r, pairs = set(), set(), []
    for _, i, j in cands:
        if i in used_l or j in used_r:
            continue
        used_l.add(i)
        used_r.add(j)
        pairs.append((left[i], right[j]))
    pairs += [(l, None) for i, l in enumerate(left) if i not in used_l]
    pairs += [(None, r) for j, r in enumerate(right) if j not in used_r]
    return sorted(pairs, key=lambda p: min(b.deepest for b in p if b is not None))


def _median(v: Sequence[float]) -> float | None:
    return None if len(v) == 0 else float(np.median(np.asarray(v, dtype=np.float64)))


def summarise_blinks(blinks: Sequence[Blink], *, n_frames: int, fps: float) -> dict[str, Any]:
    """Count, blinks per minute and median durations / magnitude of ``kind == "blink"`` events.

    Parameters
    ----------
    blinks : the events of one eye
    n_frames : frames analysed (finite track frames), for the rate
    fps : frame rate

    Returns
    -------
    dict
        ``count`` (blinks), ``complete`` (with both ends observed), ``closures``,
        ``minutes``, ``per_minute``, ``median_onset`` / ``median_apex`` /
        ``median_offset`` / ``median_duration`` (frames, complete blinks),
        ``median_duration_s``, ``median_magnitude`` (s.d.).
    """
    real = [b for b in blinks if b.kind == "blink"]
    full = [b for b in real if b.complete]
    minutes = n_frames / fps / 60.0
    dur = _median([b.duration for b in full])
    return {
        "count": len(real), "complete": len(full), "closures": sum(b.kind == "closure" for b in blinks),
        "minutes": round(minutes, 3), "per_minute": round(len(real) / minutes, 3) if minutes > 0 else None,
        "median_onset": _median([b.onset for b in full]), "median_apex": _median([b.apex for b in full]),
        "median_offset": _median([b.offset for b in full]), "median_duration": dur,
        "median_duration_s": None if dur is None else round(dur / fps, 4),
        "median_magnitude": _median([b.magnitude for b in real]),
    }


# ----------------------------------------------------------------------------- on a model


@dataclass
class BlinkAnalysis:
    """Blinks of one or both eyes of a trained model over its training corpus.

    Attributes
    ----------
    fps : corpus frame rate
    tracks : {eye: (F,) openness in s.d. (+ = open), NaN for frames not trained on}
    blinks : {eye: [Blink]}
    modes : {eye: {"node", "mode", "sign", "sd", "r"}} the eye_open mode used
    summary : {eye: summarise_blinks(...)} plus "both": bilateral / one-eyed counts when both eyes were analysed
    observations : [(name, frame_start, frame_stop, transcript)] of the corpus
    rule : BlinkRule
    """

    fps: float
    tracks: dict[str, np.ndarray]
    blinks: dict[str, list[Blink]]
    modes: dict[str, dict[str, Any]]
    summary: dict[str, dict[str, Any]]
    observations: list[tuple[str, int, int, str]] = field(default_factory=list)
    rule: BlinkRule = field(default_factory=BlinkRule)

    def to_dict(self) -> dict[str, Any]:
        return {"fps": self.fps, "rule": asdict(self.rule), "modes": self.modes, "summary": self.summary,
                "blinks": {e: [b.to_dict() for b in bl] for e, bl in self.blinks.items()}}


def openness_track(model, semantics, eye: str) -> tuple[np.ndarray, dict[str, Any]]:
    """(F,) openness of ``eye`` in s.d. (+ = open) from its ``eye_open`` mode, and that mode's description."""
    role = semantics.get("eye_open", eye)
    if role is None:
        raise SpecError(f"model {model.spec.name} has no {eye}-eye open/close mode (no eye node of that side?); "
                        "see `hierface analyse modes MODEL`")
    c = np.asarray(model.params(role.node)["c"], dtype=np.float64)[:, role.mode]
    sd = float(role.sd) if role.sd > 0 else float(model.node_model(role.node).appearance.std_[role.mode])
    return role.sign * c / sd, {"node": role.node, "mode": role.mode, "sign": role.sign, "sd": sd, "r": role.r}


def analyse_blinks(model, *, eyes: Sequence[str] = EYES, rule: BlinkRule | None = None, semantics=None,
                   corpus: str | os.PathLike | None = None) -> BlinkAnalysis:
    """Detect blinks of ``eyes`` over a model's training corpus, each observation separately.

    Parameters
    ----------
    model : HierarchicalModel
    eyes : "left" and/or "right" (the speaker's own)
    rule : BlinkRule, optional
    semantics : ModeSemantics, optional
        Default: :func:`hierface.hierarchy.semantics.ensure_semantics` (computed and saved if missing).
    corpus : path, optional
        The training corpus if it has moved (for observation ranges and names).
    """
    from hierface.hierarchy.semantics import ensure_semantics, model_corpus

    rule = rule or BlinkRule()
    rule.check()
    for e in eyes:
        if e not in EYES:
            raise SpecError(f"eye must be 'left' or 'right' (the speaker's own), got {e!r}")
    sem = semantics if semantics is not None else ensure_semantics(model, corpus=corpus)
    fps = float(model.manifest.get("corpus", {}).get("fps", 0) or 0)
    try:
        crp = model_corpus(model, corpus)
        fps = crp.fps
        obs = [(o.name, o.frame_start, o.frame_stop, o.transcript) for o in crp.observations]
    except CorpusError as exc:
        if fps <= 0:
            raise
        log.warning("%s; analysing runs of trained frames without observation names", exc)
        obs = []
    bounds = [(a, b) for _, a, b, _ in obs] or None
    names = [n for n, _, _, _ in obs] or None
    tracks, blinks, modes, summary = {}, {}, {}, {}
    for e in eyes:
        track, info = openness_track(model, sem, e)
        segs = bounds if bounds is not None else finite_segments(track)
        bl = detect_blinks(track, fps=fps, rule=rule, segments=segs, eye=e, names=names)
        tracks[e], blinks[e], modes[e] = track, bl, info
        summary[e] = summarise_blinks(bl, n_frames=int(np.isfinite(track).sum()), fps=fps)
    if len(eyes) == 2:
        pairs = pair_blinks([b for b in blinks["left"] if b.kind == "blink"],
                            [b for b in blinks["right"] if b.kind == "blink"], pair_frames=rule.pair_frames)
        both = [(l, r) for l, r in pairs if l is not None and r is not None]
        n = int(np.sum(np.isfinite(tracks["left"]) & np.isfinite(tracks["right"])))
        minutes = n / fps / 60.0
        summary["both"] = {"bilateral": len(both), "left_only": sum(r is None for _, r in pairs),
                           "right_only": sum(l is None for l, _ in pairs),
                           "bilateral_per_minute": round(len(both) / minutes, 3) if minutes > 0 else None,
                           "median_apex_lag_frames": _median([l.deepest - r.deepest for l, r in both])}
    return BlinkAnalysis(fps=fps, tracks=tracks, blinks=blinks, modes=modes, summary=summary, observations=obs,
                         rule=rule)


def blink_table(analysis: BlinkAnalysis, *, limit: int | None = None) -> str:
    """The blinks as a text table, then the per-eye summary."""
    head = ("eye", "frame", "time_s", "observation", "onset", "apex", "offset", "mag_sd", "kind")
    rows = []
    for e in analysis.blinks:
        for b in analysis.blinks[e]:
            kind = b.kind + ("" if b.complete else " (cut)")
            rows.append((e, str(b.deepest), f"{b.deepest / analysis.fps:.2f}", b.observation or "-", str(b.onset),
                         str(b.apex), str(b.offset), f"{b.magnitude:.2f}", kind))
    rows.sort(key=lambda r: (int(r[1]), r[0]))
    shown = rows if limit is None else rows[:limit]
    lines = []
    if shown:
        widths = [max(len(h), *(len(r[i]) for r in shown)) for i, h in enumerate(head)]
        lines.append("  ".join(h.ljust(w) for h, w in zip(head, widths)))
        lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in shown]
        if len(shown) < len(rows):
            lines.append(f"... {len(rows) - len(shown)} more (all in blinks.json)")
    elif not rows:
        lines.append("no blinks found")
    if rows and not shown:
        lines.append(f"{len(rows)} events (all in blinks.json)")
    lines.append("")
    for e, s in analysis.summary.items():
        if e == "both":
            lines.append(f"both eyes: {s['bilateral']} bilateral blinks ({s['bilateral_per_minute']}/min), "
                         f"{s['left_only']} left-only, {s['right_only']} right-only")
            continue
        m = analysis.modes[e]

        def f(v):
            return "-" if v is None else f"{v:g}"

        lines.append(f"{e} eye ({m['node']} mode {m['mode']}, r {m['r']:+.2f}): {s['count']} blinks in "
                     f"{s['minutes']:.2f} min = {f(s['per_minute'])}/min; median onset {f(s['median_onset'])}, "
                     f"apex {f(s['median_apex'])}, offset {f(s['median_offset'])} frames "
                     f"(whole {f(s['median_duration_s'])} s), magnitude {f(s['median_magnitude'] and round(s['median_magnitude'], 2))} s.d.; "
                     f"{s['closures']} longer closures")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- plots


_COLOURS = {"left": "tab:blue", "right": "tab:red"}


def _best_window(blinks: Sequence[Blink], n_total: int, width: int) -> int:
    """Start of the ``width``-frame window holding the most blinks (earliest on ties)."""
    if not blinks or n_total <= width:
        return 0
    apex = np.sort([b.deepest for b in blinks])
    best, best_n = 0, -1
    for a in apex:
        s = int(max(0, min(a - width // 5, n_total - width)))
        k = int(np.sum((apex >= s) & (apex < s + width)))
        if k > best_n:
            best, best_n = s, k
    return best


def plot_blinks(analysis: BlinkAnalysis, out_png: str | os.PathLike, *, start: int | None = None,
                width: int = 250) -> tuple[int, int]:
    """Fig. 10.2-style plot: both eyes' openness over a stretch of the corpus with blinks marked, and
    every complete blink aligned at its apex.

    Parameters
    ----------
    analysis : BlinkAnalysis
    out_png : output path (written atomically)
    start : first corpus frame of the stretch; default: the ``width``-frame window with the most blinks
    width : frames in the stretch (default 250 = 10 s at 25 fps)

    Returns
    -------
    (start, stop) of the stretch drawn
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hierface.io.files import atomic_path

    eyes = list(analysis.tracks)
    n_total = len(next(iter(analysis.tracks.values())))
    allb = [b for e in eyes for b in analysis.blinks[e] if b.kind == "blink"]
    if start is None:
        start = _best_window(allb, n_total, width)
    stop = min(n_total, start + width)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(11, 7.5), gridspec_kw={"height_ratios": [1.25, 1]})
    t = np.arange(start, stop)
    for e in eyes:
        col = _COLOURS.get(e, "k")
        m = analysis.modes[e]
        ax.plot(t, analysis.tracks[e][start:stop], color=col, lw=1.4,
                label=f"{e} eye ({m['node']} mode {m['mode']}, x{m['sign']:+g})")
        for b in analysis.blinks[e]:
            if b.end < start or b.start >= stop:
                continue
            ax.axvspan(b.start, b.apex_start, color=col, alpha=0.10, lw=0)
            ax.axvspan(b.apex_start - 0.5, b.apex_stop + 0.5, color=col, alpha=0.30, lw=0)
            ax.axvspan(b.apex_stop, b.end, color=col, alpha=0.18, lw=0)
            ax.plot([b.deepest], [b.apex_value], "v", color=col, ms=7, mec="k", mew=0.5)
            ax.annotate(f"{b.onset}/{b.apex}/{b.offset}", (b.deepest, b.apex_value), textcoords="offset points",
                        xytext=(0, -16 if e == eyes[0] else -28), ha="center", fontsize=7, color=col)
    for name, a, b, _ in analysis.observations:
        if start < a < stop:
            ax.axvline(a, color="0.6", lw=0.6, ls=":")
    ax.axhline(0, color="0.8", lw=0.6)
    ax.axhline(-analysis.rule.threshold_sd, color="0.5", lw=0.6, ls="--")
    ax.set_xlim(start, stop - 1)
    y0, y1 = ax.get_ylim()
    ax.set_ylim(y0 - 0.12 * (y1 - y0), y1)  # room for the duration labels under the apexes
    ax.set_xlabel(f"corpus frame ({analysis.fps:g} fps); dotted lines: observation boundaries")
    ax.set_ylabel("eye openness (s.d. of the mode; + = open)")
    ax.set_title(f"Eye open/close parameters, frames {start}-{stop - 1}: blinks shaded "
                 "(light = onset, dark = apex, mid = offset; labels onset/apex/offset frames)", fontsize=9)
    ax.legend(fontsize=8, loc="upper right")
    # aligned profiles
    pre, post = 8, 16
    lags = np.arange(-pre, post + 1)
    n_prof = sum(b.kind == "blink" and b.complete for e in eyes for b in analysis.blinks[e])
    thin = max(0.02, min(0.25, 15.0 / max(n_prof, 1)))
    for e in eyes:
        col = _COLOURS.get(e, "k")
        prof = []
        for b in analysis.blinks[e]:
            if b.kind != "blink" or not b.complete:
                continue
            idx = b.apex_start + lags
            seg = np.full(lags.size, np.nan)
            ok = (idx >= 0) & (idx < n_total)
            seg[ok] = analysis.tracks[e][idx[ok]] - b.open_level
            # only this blink's observation
            if b.observation and analysis.observations:
                for name, a, z, _ in analysis.observations:
                    if name == b.observation:
                        seg[(idx < a) | (idx >= z)] = np.nan
                        break
            prof.append(seg)
            ax2.plot(lags, seg, color=col, lw=0.4, alpha=thin)
        if prof:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns at observation edges
                stack = np.vstack(prof)
                med = np.nanmedian(stack, axis=0)
                q1, q3 = np.nanpercentile(stack, [25, 75], axis=0)
            s = analysis.summary[e]
            ax2.fill_between(lags, q1, q3, color=col, alpha=0.15, lw=0)
            ax2.plot(lags, med, color=col, lw=2.5, ls="-" if e == eyes[0] else "--",
                     label=f"{e}: median of {len(prof)} blinks; onset {s['median_onset']:g}, apex "
                           f"{s['median_apex']:g}, offset {s['median_offset']:g} frames")
    ax2.axvline(0, color="0.5", lw=0.6)
    ax2.axhline(0, color="0.8", lw=0.6)
    ax2.set_xlabel("frames from the first apex frame")
    ax2.set_ylabel("openness - open level (s.d.)")
    ax2.set_title("Every complete blink aligned at its first apex frame (thin), median (thick) and "
                  "interquartile band", fontsize=9)
    if any(ax2.get_legend_handles_labels()[0]):
        ax2.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    with atomic_path(out_png, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return int(start), int(stop)


def plot_trajectory(model, observation: str, node: str, mode: int, out_png: str | os.PathLike, *,
                    corpus: str | os.PathLike | None = None, semantics=None) -> np.ndarray:
    """Plot one appearance parameter of ``node`` over one observation, in s.d. of the mode.

    The title is the observation's name and transcript; its words (if aligned)
    are marked along the bottom. When the mode carries a known role (from the
    model's semantics, if present) the y label says which direction is which.

    Returns
    -------
    (n,) the plotted values (s.d.; NaN for frames the model did not train on)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hierface.hierarchy.semantics import ROLES, load_semantics, model_corpus
    from hierface.io.files import atomic_path

    if node not in model.node_names:
        raise SpecError(f"no node {node!r} in model {model.spec.name}; nodes are {', '.join(model.node_names)}")
    app = model.node_model(node).appearance
    if isinstance(mode, bool) or not 0 <= int(mode) < app.n_components:
        raise SpecError(f"node {node!r} has {app.n_components} appearance modes (0-{app.n_components - 1}); "
                        f"mode {mode} does not exist")
    mode = int(mode)
    crp = model_corpus(model, corpus)
    obs = crp.observation(observation)
    sd = float(app.std_[mode])
    y = np.asarray(model.params(node)["c"][obs.frame_start:obs.frame_stop, mode], dtype=np.float64) / sd
    role_txt = ""
    if semantics is None and model.root is not None:
        try:
            semantics = load_semantics(model.root)
        except HierfaceError:
            semantics = None
    if semantics is not None:
        for r in semantics.roles.values():
            if r.node == node and r.mode == mode:
                plus, minus = ROLES[r.role]
                role_txt = f"; + {plus if r.sign > 0 else minus}"
    fps = crp.fps
    fig, ax = plt.subplots(figsize=(10, 4))
    x = np.arange(y.size)
    ax.plot(x, y, color="tab:blue", lw=1.5, marker=".", ms=3)
    ax.axhline(0, color="0.8", lw=0.6)
    for k in (-3, 3):
        ax.axhline(k, color="0.85", lw=0.6, ls="--")
    for i, w in enumerate(obs.words):
        a, b = w.start_s * fps, w.end_s * fps
        ax.axvspan(a, b, color="0.5", alpha=0.08 if i % 2 else 0.16, lw=0)
        ax.text(0.5 * (a + b), 0.02, w.word, transform=ax.get_xaxis_transform(), ha="center", va="bottom",
                fontsize=8, color="0.3")
    ax.set_xlim(0, max(1, y.size - 1))
    ax.set_xlabel(f"frame in observation (0 = corpus frame {obs.frame_start}; {fps:g} fps)")
    ax.set_ylabel(f"{node} mode {mode} (s.d.{role_txt})", fontsize=9)
    title = obs.transcript or "(no transcript)"
    ax.set_title(f"{obs.name}: \u201c{title}\u201d", fontsize=10)
    sec = ax.secondary_xaxis("top", functions=(lambda f: f / fps, lambda s: s * fps))
    sec.set_xlabel("seconds", fontsize=8)
    fig.tight_layout()
    with atomic_path(out_png, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return y
