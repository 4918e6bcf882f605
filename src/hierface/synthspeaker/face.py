"""An animatable face photograph: visemes, coarticulation, blinks, brow raises, warping.

The face is ``skimage.data.astronaut()`` (shipped inside scikit-image), cropped
and scaled to a GRID-like 360x288 frame; its 68 iBUG landmarks are found once
with dlib's pretrained predictor from ``face-recognition-models``.

Animation works on a small set of articulatory parameters per frame
(:data:`MOUTH_PARAMS`): jaw drop, lip seal, upper-lip raise, lower-lip tuck
(for f/v), lip width and rounding. Each espeak phoneme maps to a viseme target
(:data:`VISEMES`); targets are blended with Cohen-Massaro style dominance
functions so neighbouring phonemes overlap (coarticulation). A rig
(:class:`FaceRig`) turns parameters into landmarks, and :class:`FaceRenderer`
piecewise-affine warps the photo from its rest landmarks to them, painting a
mouth interior (the photo's own upper teeth, a dark cavity, lower teeth and a
tongue hint) where the lips part, and eyelid skin where the eyes close.
"""

from __future__ import annotations

import functools
import importlib.util
import logging
import os
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from scipy.spatial import Delaunay

from hierface.errors import LandmarkError

log = logging.getLogger(__name__)

__all__ = [
    "MOUTH_PARAMS",
    "VISEMES",
    "FacePhoto",
    "load_face",
    "predictor_path",
    "detect_landmarks",
    "phoneme_viseme",
    "viseme_segments",
    "mouth_track",
    "blink_track",
    "brow_track",
    "sample_blinks",
    "sample_brow_raises",
    "FaceRig",
    "FaceRenderer",
]

#: Names of the mouth parameters, in column order of a mouth track.
MOUTH_PARAMS = ("jaw", "seal", "upper", "tuck", "width", "round")

# viseme name -> (jaw, seal, upper, tuck, width, round)
#: Viseme targets: jaw drop 0..1, lip seal 0..1 (1 = lips pressed shut),
#: upper-lip raise 0..1, lower-lip tuck under the upper teeth 0..1,
#: lip width -1 (narrow) .. 1 (spread), rounding/protrusion 0..1.
VISEMES: dict[str, tuple[float, float, float, float, float, float]] = {
    "rest": (0.00, 0.00, 0.00, 0.00, 0.00, 0.00),
    "bilabial": (0.08, 1.00, 0.00, 0.00, 0.00, 0.00),  # p b m
    "labiodental": (0.10, 0.00, 0.80, 1.00, 0.00, 0.00),  # f v
    "dental": (0.22, 0.00, 0.50, 0.00, 0.10, 0.00),  # th
    "alveolar": (0.22, 0.00, 0.40, 0.00, 0.15, 0.00),  # t d n l s z
    "postalveolar": (0.20, 0.00, 0.50, 0.00, -0.50, 0.60),  # sh zh ch j
    "velar": (0.30, 0.00, 0.35, 0.00, 0.00, 0.00),  # k g ng h
    "r": (0.18, 0.00, 0.25, 0.00, -0.45, 0.50),
    "w": (0.12, 0.00, 0.10, 0.00, -0.90, 1.00),
    "y": (0.15, 0.00, 0.35, 0.00, 0.40, 0.00),
    "open": (0.95, 0.00, 0.60, 0.00, 0.10, 0.00),  # a A: V
    "mid": (0.55, 0.00, 0.50, 0.00, 0.35, 0.00),  # E e a#
    "spread": (0.28, 0.00, 0.45, 0.00, 0.65, 0.00),  # i: I
    "schwa": (0.40, 0.00, 0.40, 0.00, 0.10, 0.00),  # @ 3:
    "round_open": (0.55, 0.00, 0.30, 0.00, -0.60, 0.80),  # O: 0 o
    "round_close": (0.25, 0.00, 0.20, 0.00, -0.90, 1.00),  # u: U
}

# dominance strength per viseme (how strongly it imposes itself on its neighbours)
_DOMINANCE = {
    "rest": 0.7, "bilabial": 6.0, "labiodental": 4.0, "dental": 1.5, "alveolar": 0.8,
    "postalveolar": 2.0, "velar": 0.5, "r": 1.5, "w": 3.0, "y": 1.0,
    "open": 1.5, "mid": 1.2, "spread": 1.2, "schwa": 0.8, "round_open": 1.5, "round_close": 2.0,
}

_SINGLE = {
    "p": "bilabial", "b": "bilabial", "m": "bilabial",
    "f": "labiodental", "v": "labiodental",
    "T": "dental", "D": "dental",
    "t": "alveolar", "d": "alveolar", "n": "alveolar", "l": "alveolar", "s": "alveolar", "z": "alveolar",
    "t#": "alveolar", "d#": "alveolar", "n-": "alveolar", "l/": "alveolar", "l#": "alveolar", "t2": "alveolar",
    "S": "postalveolar", "Z": "postalveolar", "tS": "postalveolar", "dZ": "postalveolar",
    "k": "velar", "g": "velar", "N": "velar", "h": "velar", "x": "velar", "?": "velar",
    "r": "r", "r-": "r", "w": "w", "j": "y",
    "a": "open", "A:": "open", "A": "open", "V": "open", "aa": "open", "A@": "open",
    "E": "mid", "e": "mid", "a#": "mid", "&": "mid", "E2": "mid", "e@": "mid",
    "i": "spread", "i:": "spread", "I": "spread", "I2": "spread", "I#": "spread", "i@": "spread",
    "@": "schwa", "3:": "schwa", "@L": "schwa", "@2": "schwa", "@5": "schwa", "3": "schwa", "@r": "schwa",
    "O:": "round_open", "O": "round_open", "0": "round_open", "o": "round_open", "O@": "round_open",
    "o@": "round_open", "0@": "round_open",
    "u:": "round_close", "U": "round_close", "u": "round_close", "U@": "round_close",
}
# diphthongs: two targets, the first held for 55 % of the segment
_DIPHTHONGS = {
    "aI": ("open", "spread"), "aU": ("open", "round_close"), "eI": ("mid", "spread"),
    "oU": ("round_open", "round_close"), "OI": ("round_open", "spread"), "I@": ("spread", "schwa"),
    "e@": ("mid", "schwa"), "U@": ("round_close", "schwa"), "aI@": ("open", "schwa"),
    "aU@": ("open", "schwa"), "i@3": ("spread", "schwa"),
}

# 68-point index groups
_JAW = np.arange(0, 17)
_UPPER_OUT = np.array([49, 50, 51, 52, 53])
_LOWER_OUT = np.array([59, 58, 57, 56, 55])  # left to right under 49..53
_UPPER_IN = np.array([61, 62, 63])
_LOWER_IN = np.array([67, 66, 65])  # under 61, 62, 63
_LEFT_EYE = np.array([36, 37, 38, 39, 40, 41])
_RIGHT_EYE = np.array([42, 43, 44, 45, 46, 47])


# ---------------------------------------------------------------------- the photo
def predictor_path() -> str:
    """Path of dlib's 68-point shape predictor shipped by ``face-recognition-models``."""
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise LandmarkError("face-recognition-models is not installed; run `pip install face-recognition-models`")
    path = os.path.join(list(spec.submodule_search_locations)[0], "models", "shape_predictor_68_face_landmarks.dat")
    if not os.path.exists(path):
        raise LandmarkError(f"dlib landmark model missing at {path}; reinstall face-recognition-models")
    return path


@functools.lru_cache(maxsize=1)
def _dlib_models():
    import dlib

    return dlib.get_frontal_face_detector(), dlib.shape_predictor(predictor_path())


def detect_landmarks(image: np.ndarray, *, upsample: int = 1, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Find the 68 landmarks of the largest face in an RGB image with dlib.

    Parameters
    ----------
    image
        ``(H, W, 3)`` uint8 RGB.
    upsample
        Detector up-sampling passes (1 finds faces down to ~40 px).
    box
        Optional face box ``(left, top, right, bottom)``; skips the detector.

    Returns
    -------
    numpy.ndarray
        ``(68, 2)`` float32 pixel (x, y).

    Raises
    ------
    LandmarkError
        If no face is found.
    """
    import dlib

    detector, predictor = _dlib_models()
    img = np.ascontiguousarray(image)
    if box is None:
        rects = detector(img, upsample)
        if len(rects) == 0:
            raise LandmarkError("no face found in the image; use a front-on, well-lit face photo")
        rect = max(rects, key=lambda r: r.width() * r.height())
    else:
        rect = dlib.rectangle(*[int(v) for v in box])
    shape = predictor(img, rect)
    return np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float32)


@dataclass(frozen=True)
class FacePhoto:
    """A face photograph with its rest landmarks.

    Attributes
    ----------
    image
        ``(H, W, 3)`` uint8 RGB.
    landmarks
        ``(68, 2)`` float32 rest landmarks found by dlib on ``image``.
    """

    image: np.ndarray
    landmarks: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)``."""
        return (self.image.shape[1], self.image.shape[0])


@functools.lru_cache(maxsize=4)
def load_face(*, size: tuple[int, int] = (360, 288), scale: float = 1.5) -> FacePhoto:
    """The astronaut photo cropped around the face to ``size`` = (W, H), with landmarks.

    ``scale`` magnifies the 512x512 original (1.5 gives a ~140 px wide face in
    a 360x288 frame, close to GRID's framing).
    """
    import skimage.data

    src = skimage.data.astronaut()
    lm0 = detect_landmarks(src)
    w, h = size
    cx = float(lm0[:, 0].mean())
    cy = float((lm0[:, 1].min() + lm0[:, 1].max()) / 2) - 0.02 * h / scale
    m = np.array([[scale, 0, w / 2 - scale * cx], [0, scale, h / 2 - scale * cy]], dtype=np.float64)
    img = cv2.warpAffine(src, m, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    guess = lm0 * scale + m[:, 2]
    box = (guess[:, 0].min() - 10, guess[:, 1].min() - 25, guess[:, 0].max() + 10, guess[:, 1].max() + 5)
    try:
        lm = detect_landmarks(img)
    except LandmarkError:
        lm = detect_landmarks(img, box=tuple(int(round(v)) for v in box))
    img.setflags(write=False)
    lm.setflags(write=False)
    return FacePhoto(image=img, landmarks=lm)


# ---------------------------------------------------------------------- phonemes -> tracks
def phoneme_viseme(phoneme: str) -> tuple[str, ...]:
    """Viseme name(s) of an espeak phoneme mnemonic (two for a diphthong).

    Pauses (``_``, ``_:``, ``_!``...) map to ``"rest"``. Unknown symbols fall
    back on their first character, then on ``"alveolar"`` (a neutral consonant).
    """
    ph = phoneme.replace("'", "").replace(",", "").strip()
    if not ph or ph.startswith("_"):
        return ("rest",)
    if ph in _DIPHTHONGS:
        return _DIPHTHONGS[ph]
    if ph in _SINGLE:
        return (_SINGLE[ph],)
    base = ph.rstrip(":#-/2345")
    if base in _DIPHTHONGS:
        return _DIPHTHONGS[base]
    if base in _SINGLE:
        return (_SINGLE[base],)
    if ph[0] in _SINGLE:
        return (_SINGLE[ph[0]],)
    return ("alveolar",)


def viseme_segments(phonemes: Sequence[tuple[str, float, float]]) -> list[tuple[str, float, float]]:
    """Split ``(phoneme, start, end)`` segments into ``(viseme, start, end)`` segments."""
    out: list[tuple[str, float, float]] = []
    for ph, s, e in phonemes:
        vis = phoneme_viseme(ph)
        if len(vis) == 1:
            out.append((vis[0], s, e))
        else:
            mid = s + 0.55 * (e - s)
            out.append((vis[0], s, mid))
            out.append((vis[1], mid, e))
    return out


def mouth_track(
    segments: Sequence[tuple[str, float, float]],
    *,
    n_frames: int,
    fps: float,
    t0: float = 0.0,
) -> np.ndarray:
    """Blend viseme targets into a per-frame mouth parameter track.

    Each viseme segment contributes a dominance function
    ``a * exp(-(|t - c| / tau) ** 1.4)`` centred on the segment, with ``tau``
    growing with the segment length, so adjacent targets overlap and
    strong visemes (lip closures, rounding) pull on their neighbours.

    Parameters
    ----------
    segments
        ``(viseme, start, end)`` in seconds (see :func:`viseme_segments`).
    n_frames, fps
        Output length and frame rate; frame ``k`` is sampled at ``t0 + k / fps``.
    t0
        Time of frame 0 in the segments' clock.

    Returns
    -------
    numpy.ndarray
        ``(n_frames, 6)`` float32, columns :data:`MOUTH_PARAMS`.
    """
    t = t0 + np.arange(n_frames, dtype=np.float64) / float(fps)
    targets = np.array([VISEMES[v] for v, _, _ in segments] + [VISEMES["rest"]], dtype=np.float64)
    num = np.zeros((n_frames, 6))
    den = np.zeros((n_frames, 1))
    # a weak, always-present rest target keeps silent stretches neutral
    rest_w = 0.02
    num += rest_w * targets[-1]
    den += rest_w
    for k, (vis, s, e) in enumerate(segments):
        dur = max(e - s, 1e-3)
        c = 0.5 * (s + e)
        tau = float(np.clip(0.55 * dur, 0.035, 0.12)) if vis != "rest" else float(np.clip(0.5 * dur, 0.05, 0.4))
        a = _DOMINANCE[vis]
        near = np.abs(t - c) < 6 * tau + dur
        if not near.any():
            continue
        d = a * np.exp(-((np.maximum(np.abs(t[near] - c) - 0.3 * dur, 0.0) / tau) ** 1.4))
        num[near] += d[:, None] * targets[k]
        den[near, 0] += d
    out = num / den
    # lips either seal or they do not: sharpen the seal and tuck channels
    out[:, 1] = np.clip((out[:, 1] - 0.15) / 0.55, 0.0, 1.0)
    out[:, 3] = np.clip((out[:, 3] - 0.15) / 0.55, 0.0, 1.0)
    return out.astype(np.float32)


def sample_blinks(duration: float, *, seed: int | np.random.Generator, mean_interval: float = 4.0) -> np.ndarray:
    """Blink start times in seconds over ``[0, duration)``: intervals of 2-6 s (around ``mean_interval``)."""
    rng = np.random.default_rng(seed)
    times = []
    t = float(rng.uniform(0.5, 2.5))
    while t < duration:
        times.append(t)
        t += float(np.clip(rng.gamma(6.0, mean_interval / 6.0), 2.0, 6.0))
    return np.array(times, dtype=np.float64)


def sample_brow_raises(duration: float, *, seed: int | np.random.Generator) -> np.ndarray:
    """Brow-raise events ``(K, 3)``: start s, length s, amplitude 0..1; one every ~5-12 s."""
    rng = np.random.default_rng(seed)
    rows = []
    t = float(rng.uniform(1.0, 5.0))
    while t < duration:
        rows.append((t, float(rng.uniform(0.6, 1.2)), float(rng.uniform(0.5, 1.0))))
        t += float(rng.uniform(5.0, 12.0))
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


def blink_track(starts: np.ndarray, *, n_frames: int, fps: float, t0: float = 0.0,
                close_s: float = 0.12, open_s: float = 0.28) -> np.ndarray:
    """Eyelid closure 0..1 per frame from blink start times (fast close, slower open)."""
    t = t0 + np.arange(n_frames) / float(fps)
    out = np.zeros(n_frames)
    for s in np.asarray(starts, dtype=np.float64):
        u = t - s
        closing = (u >= 0) & (u < close_s)
        opening = (u >= close_s) & (u < close_s + open_s)
        v = np.zeros(n_frames)
        v[closing] = np.sin(0.5 * np.pi * u[closing] / close_s) ** 2
        v[opening] = np.cos(0.5 * np.pi * (u[opening] - close_s) / open_s) ** 2
        v[(u >= close_s) & (u < close_s + 1.0 / fps * 0.5)] = 1.0
        out = np.maximum(out, v)
    return out.astype(np.float32)


def brow_track(events: np.ndarray, *, n_frames: int, fps: float, t0: float = 0.0) -> np.ndarray:
    """Brow raise 0..1 per frame from ``(start, length, amplitude)`` events (smooth bumps)."""
    t = t0 + np.arange(n_frames) / float(fps)
    out = np.zeros(n_frames)
    for s, length, amp in np.asarray(events, dtype=np.float64).reshape(-1, 3):
        u = (t - s) / length
        inside = (u >= 0) & (u <= 1)
        v = np.zeros(n_frames)
        # rise over 25 %, hold, fall over the last 35 %
        ramp = np.minimum(np.clip(u / 0.25, 0, 1), np.clip((1 - u) / 0.35, 0, 1))
        v[inside] = amp * (0.5 - 0.5 * np.cos(np.pi * ramp[inside]))
        out = np.maximum(out, v)
    return out.astype(np.float32)


# ---------------------------------------------------------------------- rig
class FaceRig:
    """Turns mouth/blink/brow parameters into 68 landmarks for one face photo.

    The rig first derives a *neutral* shape from the photo's rest landmarks
    (the photo smiles with parted lips; neutral closes them), then moves the
    lip, jaw, eyelid and brow points from there.
    """

    def __init__(self, rest: np.ndarray) -> None:
        rest = np.asarray(rest, dtype=np.float64)
        if rest.shape != (68, 2):
            raise ValueError(f"rest landmarks must be (68, 2), got {rest.shape}")
        self.rest = rest
        self.unit = float(np.linalg.norm(rest[8] - rest[33]))  # nose tip to chin
        self.mouth_w = float(np.linalg.norm(rest[54] - rest[48]))
        gap = np.maximum(rest[_LOWER_IN, 1] - rest[_UPPER_IN, 1], 0.0)
        self.rest_gap = float(gap.mean())
        neutral = rest.copy()
        neutral[_UPPER_IN, 1] += 0.3 * gap
        neutral[_LOWER_IN, 1] -= 0.7 * gap
        g = self.rest_gap
        neutral[_UPPER_OUT, 1] += 0.3 * g * np.array([0.3, 0.6, 0.7, 0.6, 0.3])
        neutral[_LOWER_OUT, 1] -= 0.7 * g * np.array([0.5, 0.85, 0.95, 0.85, 0.5])
        self._jaw_w = np.array([0, 0, 0.03, 0.12, 0.28, 0.5, 0.75, 0.93, 1.0, 0.93, 0.75, 0.5, 0.28, 0.12, 0.03, 0, 0])
        neutral[_JAW, 1] -= 0.45 * g * self._jaw_w
        self.neutral = neutral
        self.jaw_px = 0.22 * self.unit
        self.eye_h = float(np.mean(rest[[41, 40, 47, 46], 1] - rest[[37, 38, 43, 44], 1]))

    def shape(self, mouth: np.ndarray, blink: float = 0.0, brow: float = 0.0) -> np.ndarray:
        """Landmarks ``(68, 2)`` float32 for one frame's parameters."""
        return self.shapes(np.asarray(mouth)[None], np.array([blink]), np.array([brow]))[0]

    def shapes(self, mouth: np.ndarray, blink: np.ndarray | None = None, brow: np.ndarray | None = None) -> np.ndarray:
        """Landmarks ``(F, 68, 2)`` float32 for parameter tracks ``mouth (F, 6)``, ``blink (F,)``, ``brow (F,)``."""
        mouth = np.asarray(mouth, dtype=np.float64).reshape(-1, 6)
        n = len(mouth)
        blink = np.zeros(n) if blink is None else np.asarray(blink, dtype=np.float64).reshape(n)
        brow = np.zeros(n) if brow is None else np.asarray(brow, dtype=np.float64).reshape(n)
        jaw, seal, upper, tuck, width, rnd = (mouth[:, i][:, None] for i in range(6))
        P = np.repeat(self.neutral[None], n, axis=0)
        N = self.neutral
        g = self.rest_gap
        # jaw: the chin and lower jaw line drop, drawing slightly inwards
        jd = jaw * self.jaw_px  # (n, 1)
        P[:, _JAW, 1] += jd * self._jaw_w
        cx = N[_JAW, 0].mean()
        P[:, _JAW, 0] -= 0.06 * jd * self._jaw_w * np.sign(N[_JAW, 0] - cx)
        # lower lip follows the jaw unless the lips seal; tuck lifts it to the upper teeth
        dl = jd * 0.8 * (1.0 - seal) - tuck * 0.25 * g
        du = upper * 0.3 * g  # upper lip rise (back towards the photo's smile)
        P[:, _LOWER_IN, 1] += dl * np.array([0.85, 1.0, 0.85])
        P[:, _LOWER_OUT, 1] += dl * np.array([0.45, 0.85, 0.95, 0.85, 0.45]) + tuck * 0.12 * g
        P[:, _UPPER_IN, 1] -= du * np.array([0.85, 1.0, 0.85])
        P[:, _UPPER_OUT, 1] -= du * np.array([0.4, 0.6, 0.7, 0.6, 0.4])
        # pressed lips for closures: the lower lip bulges up slightly
        P[:, _LOWER_OUT, 1] -= seal * 0.08 * g * np.array([0.4, 0.8, 1.0, 0.8, 0.4])
        # corners move down a little with the jaw
        P[:, [48, 54, 60, 64], 1] += 0.22 * dl
        # rounding pouts the lips
        P[:, _UPPER_OUT, 1] -= rnd * 0.03 * self.unit * np.array([0.4, 0.8, 1.0, 0.8, 0.4])
        P[:, _LOWER_OUT, 1] += rnd * 0.03 * self.unit * np.array([0.4, 0.8, 1.0, 0.8, 0.4])
        # width: scale lip points horizontally about the mouth centre
        mcx = 0.5 * (N[48, 0] + N[54, 0])
        hw = 0.5 * self.mouth_w
        spread = np.where(width >= 0, 0.08, 0.22) * width  # relative change of half-width
        lips = np.arange(48, 68)
        rel = (N[lips, 0] - mcx) / hw  # -1 .. 1
        P[:, lips, 0] += spread * hw * rel
        # rounding draws the inner corners further in, making the opening rounder
        open_amt = np.clip(dl / (0.8 * self.jaw_px), 0, 1)
        P[:, [60], 0] += rnd * open_amt * 0.12 * hw
        P[:, [64], 0] -= rnd * open_amt * 0.12 * hw
        # never let the lower inner lip cross the upper one
        P[:, _LOWER_IN, 1] = np.maximum(P[:, _LOWER_IN, 1], P[:, _UPPER_IN, 1])
        # eyelids: upper lid points travel down to the lower lid, which rises a little
        b = blink[:, None]
        for up, low in (([37, 38], [41, 40]), ([43, 44], [47, 46])):
            target = N[low, 1] - 0.6
            P[:, up, 1] = N[up, 1] + b * (target - N[up, 1])
            P[:, low, 1] -= b * 0.08 * self.eye_h
        # brow raise: inner brows rise a bit more than outer
        r = brow[:, None]
        brow_w = np.array([0.7, 0.85, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.85, 0.7])
        P[:, 17:27, 1] -= r * 0.09 * self.unit * brow_w
        P[:, [37, 38, 43, 44], 1] -= r * (1 - b) * 0.06 * self.eye_h
        return P.astype(np.float32)


# ---------------------------------------------------------------------- renderer
def _ring_edges(idx: Sequence[int]) -> list[tuple[int, int]]:
    return [(int(idx[i]), int(idx[(i + 1) % len(idx)])) for i in range(len(idx))]


# edges that must be in the triangulation so that lips and lids fold cleanly
_CONTOUR_EDGES = (
    _ring_edges(range(60, 68)) + _ring_edges(range(48, 60)) + _ring_edges(_LEFT_EYE) + _ring_edges(_RIGHT_EYE)
)


def _force_edges(tri: np.ndarray, edges: Sequence[tuple[int, int]], *, max_rounds: int = 10) -> np.ndarray:
    """Flip triangulation edges until every edge in ``edges`` is present.

    Each wanted edge ``(i, j)`` missing from the triangulation is produced by
    flipping the shared edge of two adjacent triangles whose opposite vertices
    are ``i`` and ``j``. Enough for the few crossings a landmark Delaunay has.
    """
    tri = [tuple(int(v) for v in t) for t in tri]
    for _ in range(max_rounds):
        have = {frozenset(e) for t in tri for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
        missing = [e for e in edges if frozenset(e) not in have]
        if not missing:
            return np.array(tri, dtype=np.int64)
        for i, j in missing:
            ti = [k for k, t in enumerate(tri) if i in t]
            tj = [k for k, t in enumerate(tri) if j in t]
            done = False
            for a in ti:
                for b in tj:
                    shared = set(tri[a]) & set(tri[b])
                    if len(shared) == 2 and j not in tri[a] and i not in tri[b]:
                        u, v = shared
                        tri[a] = (i, j, u)
                        tri[b] = (i, j, v)
                        done = True
                        break
                if done:
                    break
    raise RuntimeError(f"could not force contour edges into the face triangulation: {missing}")


def _catmull_rom(points: np.ndarray, n: int = 6) -> np.ndarray:
    """Smooth open curve through ``points`` (K, 2), ``n`` samples per span."""
    p = np.vstack([points[:1], points, points[-1:]])
    u = np.linspace(0, 1, n, endpoint=False)[:, None]
    out = []
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        out.append(0.5 * ((2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * u**3))
    out.append(points[-1:])
    return np.vstack(out)


def _inner_mouth_outline(lm: np.ndarray) -> np.ndarray:
    upper = _catmull_rom(lm[[60, 61, 62, 63, 64]])
    lower = _catmull_rom(lm[[64, 65, 66, 67, 60]])
    return np.vstack([upper, lower[1:-1]])


def _poly_mask(shape: tuple[int, int], poly: np.ndarray) -> np.ndarray:
    """Anti-aliased polygon mask, float32 0..1."""
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 255, lineType=cv2.LINE_AA, shift=4)
    return m.astype(np.float32) / 255.0


class FaceRenderer:
    """Piecewise-affine warp of a face photo to animated landmarks, plus mouth and eyelid painting.

    The triangulation (Delaunay) covers the 68 landmarks, a fixed ring of
    anchor points around the face and the frame border, so everything outside
    the face stays put. Per frame the work is: 2x3 affine per triangle,
    a triangle-label raster (OpenCV), one gather, one ``cv2.remap``.

    Parameters
    ----------
    photo
        The face photograph and its rest landmarks.
    rig
        The rig that made the landmarks (for the neutral shape and jaw size);
        built from ``photo`` when omitted.
    noise
        Standard deviation of Gaussian camera noise in grey levels (0 = none).
    seed
        Seed of the camera noise.
    """

    def __init__(self, photo: FacePhoto, *, rig: FaceRig | None = None, noise: float = 0.0, seed: int = 0) -> None:
        self.photo = photo
        self.rig = rig or FaceRig(photo.landmarks)
        self.noise = float(noise)
        self._rng = np.random.default_rng(seed)
        img = photo.image
        self.h, self.w = img.shape[:2]
        rest = np.asarray(photo.landmarks, dtype=np.float64)
        self.teeth_src = img.astype(np.float32)  # the photo, teeth and all
        self.src = self._lips_only(img, rest).astype(np.float32)  # teeth painted out, for the warp
        self.anchors = self._anchor_points(rest)
        self.src_pts = np.vstack([rest, self.anchors])
        # topology from a shape with the mouth opened a little more than at rest, so the
        # inner-lip polygon is triangulated on its own
        ref = self.src_pts.copy()
        ref[_LOWER_IN, 1] += 3.0
        tri = Delaunay(ref).simplices
        tri = _force_edges(tri, _CONTOUR_EDGES)
        self.tri = self._orient(tri, self.src_pts)
        # source side of every triangle, for the affine solve
        self._src_tri = self.src_pts[self.tri]  # (T, 3, 2)
        ys, xs = np.mgrid[0 : self.h, 0 : self.w]
        self._xs = xs.astype(np.float32)
        self._ys = ys.astype(np.float32)
        # mouth-interior material
        self._teeth_colour = self._sample_teeth_colour(rest)
        rim = self._lip_rim_mask(rest)
        self._rest_inner = rim
        self._skin = img[int(rest[29, 1]), int(rest[29, 0])].astype(np.float32)

    # -- setup helpers
    def _anchor_points(self, rest: np.ndarray) -> np.ndarray:
        c = rest.mean(axis=0)
        outline = np.vstack([rest[_JAW], rest[26:16:-1] - [0, 0.35 * np.linalg.norm(rest[8] - rest[33])]])
        ring = c + 1.45 * (outline - c)
        ring = ring[::2]
        w, h = self.w, self.h
        ring[:, 0] = np.clip(ring[:, 0], 2, w - 3)
        ring[:, 1] = np.clip(ring[:, 1], 2, h - 3)
        bx = np.linspace(0, w - 1, 7)
        by = np.linspace(0, h - 1, 6)[1:-1]
        border = np.vstack([
            np.c_[bx, np.zeros_like(bx)], np.c_[bx, np.full_like(bx, h - 1)],
            np.c_[np.zeros_like(by), by], np.c_[np.full_like(by, w - 1), by],
        ])
        return np.vstack([ring, border])

    @staticmethod
    def _orient(tri: np.ndarray, pts: np.ndarray) -> np.ndarray:
        a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
        cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        tri = tri.copy()
        flip = cross < 0
        tri[flip] = tri[flip][:, [0, 2, 1]]
        return tri

    def _lips_only(self, img: np.ndarray, rest: np.ndarray) -> np.ndarray:
        """The photo with its visible teeth in-painted by lip colour.

        The smiling photo shows teeth partly inside the landmarks' lip band; left
        alone, closing the lips would squeeze a line of teeth between them.
        """
        inner = np.zeros((self.h, self.w), np.uint8)
        cv2.fillPoly(inner, [np.round(_inner_mouth_outline(rest) * 16).astype(np.int32)], 255, cv2.LINE_8, 4)
        near = cv2.dilate(inner, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
        teeth = (hsv[..., 1] < 90) & (hsv[..., 2] > 120)
        dark = hsv[..., 2] < 90
        mask = ((near > 0) & (teeth | dark)) | (inner > 0)
        mask = cv2.dilate(mask.astype(np.uint8) * 255, np.ones((3, 3), np.uint8))
        return cv2.inpaint(img, mask, 4, cv2.INPAINT_TELEA)

    def _sample_teeth_colour(self, rest: np.ndarray) -> np.ndarray:
        mask = _poly_mask((self.h, self.w), _inner_mouth_outline(rest)) > 0.9
        px = self.photo.image[mask].astype(np.float32)
        if len(px) < 5:
            return np.array([225, 220, 205], np.float32)
        lum = px.mean(axis=1)
        return px[lum >= np.percentile(lum, 70)].mean(axis=0)

    def _lip_rim_mask(self, rest: np.ndarray) -> np.ndarray:
        """Where the photo shows upper teeth: its inner-mouth area minus a band above the lower lip."""
        poly = _inner_mouth_outline(rest)
        m = _poly_mask((self.h, self.w), poly)
        # fade the teeth out towards the lower lip (the photo's lower edge is lip, not teeth)
        low = np.interp(self._xs[0], rest[[60, 67, 66, 65, 64], 0], rest[[60, 67, 66, 65, 64], 1])
        up = np.interp(self._xs[0], rest[[60, 61, 62, 63, 64], 0], rest[[60, 61, 62, 63, 64], 1])
        cut = up + 0.8 * (low - up)
        fade = np.clip((cut[None, :] - self._ys) / 1.5 + 0.5, 0, 1)
        return (m * fade).astype(np.float32)

    def triangles_ok(self, landmarks: np.ndarray, *, tol: float = -0.5) -> bool:
        """True when no warp triangle is folded over (signed area below ``tol`` px^2)."""
        p = np.vstack([np.asarray(landmarks, np.float64), self.anchors])[self.tri]
        a = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0])
        return bool(np.all(0.5 * a >= tol))

    # -- per frame
    def warp(self, landmarks: np.ndarray) -> np.ndarray:
        """Piecewise-affine warp of the photo from its rest landmarks to ``landmarks``; float32 image."""
        dst = np.vstack([np.asarray(landmarks, np.float64), self.anchors])
        d = dst[self.tri]  # (T, 3, 2)
        area = 0.5 * ((d[:, 1, 0] - d[:, 0, 0]) * (d[:, 2, 1] - d[:, 0, 1])
                      - (d[:, 1, 1] - d[:, 0, 1]) * (d[:, 2, 0] - d[:, 0, 0]))
        D = np.concatenate([d, np.ones((len(d), 3, 1))], axis=2)  # (T, 3, 3)
        ok = np.abs(area) > 0.25
        M = np.zeros((len(d), 3, 2))
        M[ok] = np.linalg.solve(D[ok], self._src_tri[ok])
        # label raster: draw the biggest triangles first so small/thin ones win shared edges
        labels = np.full((self.h, self.w), -1, np.int32)
        order = np.argsort(-np.abs(area))
        pts16 = np.round(d * 16).astype(np.int32)
        for t in order:
            if ok[t]:
                cv2.fillConvexPoly(labels, pts16[t], int(t), lineType=8, shift=4)
        lab = labels.ravel()
        x = self._xs.ravel()
        y = self._ys.ravel()
        mx = x.copy()
        my = y.copy()
        sel = lab >= 0
        L = lab[sel]
        xs, ys = x[sel], y[sel]
        Mf = M.astype(np.float32)
        mx[sel] = Mf[L, 0, 0] * xs + Mf[L, 1, 0] * ys + Mf[L, 2, 0]
        my[sel] = Mf[L, 0, 1] * xs + Mf[L, 1, 1] * ys + Mf[L, 2, 1]
        return cv2.remap(self.src, mx.reshape(self.h, self.w), my.reshape(self.h, self.w),
                         interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    def render(self, landmarks: np.ndarray) -> np.ndarray:
        """One video frame ``(H, W, 3)`` uint8 RGB showing the face at ``landmarks`` (68, 2)."""
        lm = np.asarray(landmarks, dtype=np.float64)
        out = self.warp(lm)
        self._paint_mouth(out, lm)
        self._paint_eyes(out, lm)
        if self.noise > 0:
            out += self.noise * self._rng.standard_normal(size=out.shape, dtype=np.float32)
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)

    def _paint_mouth(self, out: np.ndarray, lm: np.ndarray) -> None:
        poly = _inner_mouth_outline(lm)
        x0, y0 = np.floor(poly.min(axis=0)).astype(int) - 3
        x1, y1 = np.ceil(poly.max(axis=0)).astype(int) + 4
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.w), min(y1, self.h)
        if x1 <= x0 or y1 <= y0:
            return
        sub = poly - [x0, y0]
        hh, ww = y1 - y0, x1 - x0
        mask = _poly_mask((hh, ww), sub)
        # a thin dark line where the lips meet (always there, also when closed)
        line = np.zeros((hh, ww), np.uint8)
        up = _catmull_rom(lm[[60, 61, 62, 63, 64]]) - [x0, y0]
        cv2.polylines(line, [np.round(up * 16).astype(np.int32)], False, 255, 1, cv2.LINE_AA, 4)
        lipline = line.astype(np.float32) / 255.0 * 0.45
        opening = float(np.max(lm[_LOWER_IN, 1] - lm[_UPPER_IN, 1]))
        if opening < 0.75:  # lips together: only the line where they meet
            region = out[y0:y1, x0:x1]
            region *= 1.0 - lipline[..., None] * 0.5
            return
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        rig = self.rig
        N = rig.neutral
        jaw_drop = float(lm[8, 1] - N[8, 1])
        # cavity: dark red-brown, darker in the middle of the opening
        cx = 0.5 * (lm[60, 0] + lm[64, 0])
        cy = 0.5 * (lm[62, 1] + lm[66, 1])
        hw = max(0.5 * (lm[64, 0] - lm[60, 0]), 1.0)
        hv = max(0.5 * (lm[66, 1] - lm[62, 1]), 1.0)
        r2 = ((xs - cx) / hw) ** 2 + ((ys - cy) / (hv + 2.0)) ** 2
        depth = np.clip(1.0 - r2, 0, 1)[..., None]
        cav = np.array([92, 42, 45], np.float32) * (1 - 0.55 * depth)
        img = np.broadcast_to(cav, (hh, ww, 3)).copy()
        # tongue hint: a soft reddish blob low in the mouth
        tongue_y = lm[66, 1] - 0.25 * (lm[66, 1] - lm[62, 1])
        tr2 = ((xs - cx) / (0.6 * hw)) ** 2 + ((ys - tongue_y - 0.4 * hv) / (0.6 * hv + 1.0)) ** 2
        tw = (np.clip(1.0 - tr2, 0, 1) ** 0.7)[..., None] * min(1.0, hv / 5.0)
        img = img * (1 - tw * 0.8) + np.array([150, 70, 72], np.float32) * tw * 0.8
        # lower teeth ride on the jaw; visible as a band just inside the lower lip
        lt_top = np.interp(xs[0], N[[60, 67, 66, 65, 64], 0], N[[60, 67, 66, 65, 64], 1]) + 0.95 * jaw_drop - 0.2 * rig.rest_gap
        lt = np.clip((ys - lt_top[None, :]) / 1.2 + 0.5, 0, 1)
        side = np.clip(1.0 - np.abs((xs - cx) / (0.9 * hw)) ** 3, 0, 1)
        lt = (lt * side)[..., None] * 0.85
        img = img * (1 - lt) + self._teeth_colour * 0.86 * lt
        # upper teeth: the photo's own teeth, fixed to the skull
        tm = self._rest_inner[y0:y1, x0:x1][..., None]
        img = img * (1 - tm) + self.teeth_src[y0:y1, x0:x1] * tm
        m = mask[..., None]
        region = out[y0:y1, x0:x1]
        region[...] = region * (1 - m) + img * m
        region *= 1.0 - lipline[..., None] * 0.35

    def _paint_eyes(self, out: np.ndarray, lm: np.ndarray) -> None:
        rest = self.photo.landmarks
        for eye in (_LEFT_EYE, _RIGHT_EYE):
            closed = float(np.mean(lm[eye[[1, 2]], 1] - rest[eye[[1, 2]], 1]))
            if abs(closed) < 0.05 and abs(float(np.mean(lm[eye, 0] - rest[eye, 0]))) < 0.05:
                continue
            poly = lm[eye]
            x0, y0 = np.floor(poly.min(axis=0)).astype(int) - 3
            x1, y1 = np.ceil(poly.max(axis=0)).astype(int) + 4
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, self.w), min(y1, self.h)
            sub = poly - [x0, y0]
            outline = np.vstack([_catmull_rom(sub[[0, 1, 2, 3]], 4), _catmull_rom(sub[[3, 4, 5, 0]], 4)[1:-1]])
            mask = _poly_mask((y1 - y0, x1 - x0), outline)
            m = mask[..., None]
            region = out[y0:y1, x0:x1]
            # the eyeball does not move: show the photo's own eye inside the (smaller) opening
            region[...] = region * (1 - m) + self.src[y0:y1, x0:x1] * m
            # lashes: a dark line along the moving upper lid, stronger as the lid closes
            amount = min(1.0, max(closed, 0.0) / max(self.rig.eye_h, 1.0))
            if amount > 0.1:
                line = np.zeros(mask.shape, np.uint8)
                lid = _catmull_rom(sub[[0, 1, 2, 3]], 4)
                cv2.polylines(line, [np.round(lid * 16).astype(np.int32)], False, 255, 1, cv2.LINE_AA, 4)
                a = (line.astype(np.float32) / 255.0 * 0.5 * amount)[..., None]
                region[...] = region * (1 - a) + np.array([60, 40, 35], np.float32) * a
