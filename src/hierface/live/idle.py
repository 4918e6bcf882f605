"""Idle life: blinks at the speaker's own rate and keyframed behaviours on demand, frame by frame.

:class:`IdleLife` gives, for each output frame in turn, the parameter offsets of every
keyframe-driven node (eyes, brows; the face node of a model without eye nodes). Blinks come at
random with the speaker's own mean interval (``hierface analyse blinks``: blinks per minute of
the training video) and the speaker's median onset, offset and magnitude (thesis Ch. 10);
behaviours asked for by a user (blink, wink, brow raise, smile) and a ``--keyframes`` file are
rendered through the keyframe machinery (:mod:`hierface.synthesis.keyframes`) and added in.
Everything is kept in a short buffer of future frames, so memory stays bounded however long
a session runs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from hierface.errors import HierfaceError

log = logging.getLogger(__name__)

#: behaviours a live client may trigger
BEHAVIOUR_NAMES = ("blink", "wink_left", "wink_right", "brow_raise", "smile")

_BEHAVIOUR_TOML = {
    "blink": 'type = "blink"', "wink_left": 'type = "wink"\nside = "left"', "wink_right": 'type = "wink"\nside = "right"',
    "brow_raise": 'type = "brow_raise"', "smile": 'type = "smile"',
}


@dataclass(frozen=True)
class BlinkHabit:
    """A speaker's blinking: mean interval (s), onset and offset (frames at 25 fps), magnitude (s.d.)."""

    interval_s: float = 4.0
    onset: float = 3.0
    offset: float = 7.0
    magnitude: float = 3.0

    @classmethod
    def from_summary(cls, summary: dict, *, fps: float) -> "BlinkHabit":
        """From one eye's ``summarise_blinks`` summary of a corpus at ``fps`` (missing figures keep
        the thesis defaults)."""
        d = cls()
        per_min = summary.get("per_minute")
        scale = 25.0 / float(fps)

        def pick(key: str, default: float, factor: float = 1.0) -> float:
            v = summary.get(key)
            return float(v) * factor if v is not None and np.isfinite(v) and v > 0 else default

        return cls(interval_s=60.0 / per_min if per_min else d.interval_s,
                   onset=pick("median_onset", d.onset, scale), offset=pick("median_offset", d.offset, scale),
                   magnitude=pick("median_magnitude", d.magnitude))


class IdleLife:
    """Per-frame offsets of the keyframe-driven nodes: random blinks plus requested behaviours.

    Parameters
    ----------
    sds : {node: (k,) s.d. of its appearance modes} for every node of the model
    mode_map : the model's semantic modes (:func:`hierface.synthesis.animate.load_mode_map`)
    limits : data limits per mode (:func:`hierface.synthesis.animate.data_limits`)
    habit : the speaker's blinking (None: no automatic blinks)
    fps : output frame rate
    seed : seed of the blink times
    keyframes : a :class:`~hierface.synthesis.keyframes.KeyframeScript` played from frame 0
    exclude : nodes left alone (the speech-driven node)
    """

    def __init__(self, sds: dict[str, np.ndarray], mode_map, *, limits=(), habit: BlinkHabit | None = None,
                 fps: float = 25.0, seed: int = 0, keyframes=None, exclude: tuple[str, ...] = ()) -> None:
        self.sds = {n: np.asarray(v, np.float64) for n, v in sds.items()}
        self.exclude = set(exclude)
        self.mode_map = mode_map
        self.limits = list(limits)
        self.habit = habit
        self.fps = float(fps)
        self.rng = np.random.default_rng(seed)
        self.frame = 0  # next frame to hand out
        self._buf: dict[str, np.ndarray] = {n: np.zeros((0, len(v))) for n, v in self.sds.items()
                                            if n not in self.exclude}
        self._next_blink = self._draw_blink(0) if habit is not None else None
        if keyframes is not None:
            self._add_script(keyframes, at=0)

    def _draw_blink(self, after: int) -> int:
        gap_s = self.rng.exponential(self.habit.interval_s)
        return after + max(int(round(gap_s * self.fps)), int(self.fps * 0.5))

    def _add_script(self, script, *, at: int) -> None:
        from hierface.synthesis.keyframes import sd_to_params

        script.limits.extend(self.limits)
        n = script.n_frames(rate=self.fps)
        if n <= 0:
            return
        sd_tracks = script.render(rate=self.fps, n_frames=n, mode_map=self.mode_map, nodes=self.sds)
        for name, params in sd_to_params(sd_tracks, self.sds).items():
            if name not in self._buf or not np.any(params):
                continue
            off = at - self.frame
            need = off + len(params)
            buf = self._buf[name]
            if len(buf) < need:
                buf = np.vstack([buf, np.zeros((need - len(buf), buf.shape[1]))])
            buf[off: off + len(params)] += params
            self._buf[name] = buf

    def _script(self, body: str, extra: str = ""):
        from hierface.synthesis.keyframes import parse_keyframes

        return parse_keyframes(f"fps = 25\n[[behaviour]]\n{body}\nframe = 0\n{extra}", source="<live behaviour>")

    def trigger(self, name: str) -> None:
        """Start behaviour ``name`` (one of :data:`BEHAVIOUR_NAMES`) at the next frame.

        Raises
        ------
        HierfaceError
            An unknown name, or a behaviour this model has no mode for.
        """
        if name not in _BEHAVIOUR_TOML:
            raise HierfaceError(f"unknown behaviour {name!r}; choose from {', '.join(BEHAVIOUR_NAMES)}")
        extra = "intensity = 3.0"
        if name in ("blink", "wink_left", "wink_right") and self.habit is not None:
            h = self.habit
            extra = f"onset = {h.onset:.3f}\noffset = {h.offset:.3f}\nintensity = {h.magnitude:.3f}"
        try:
            self._add_script(self._script(_BEHAVIOUR_TOML[name], extra), at=self.frame)
        except HierfaceError as exc:
            raise HierfaceError(f"this model cannot {name.replace('_', ' ')}: {exc}") from None

    def next(self) -> dict[str, np.ndarray]:
        """The offsets ``{node: (k,)}`` of the next frame."""
        if self._next_blink is not None and self.frame >= self._next_blink:
            try:
                self.trigger("blink")
            except HierfaceError as exc:
                log.warning("no automatic blinks: %s", exc)
                self.habit = None
            self._next_blink = self._draw_blink(self.frame) if self.habit is not None else None
        out = {}
        for name, buf in self._buf.items():
            if len(buf):
                out[name] = buf[0].copy()
                self._buf[name] = buf[1:]
            else:
                out[name] = np.zeros(buf.shape[1])
        self.frame += 1
        return out
