"""What each eye, eyebrow and mouth mode *does*, found from the training landmarks (thesis Sec. 10.1).

The thesis identifies the animation parameters by looking at the modes of
variation (Fig. 10.1, Table 10.1): for its speaker the eyes' second mode
opens/shuts them, their first widens/narrows them, and the eyebrows' first
mode raises/lowers them - with signs that differ between the left and right
nodes "by chance" (Fig. 10.2 caption). A new model has its own modes, so this
module finds the same facts automatically: for every role below, the
appearance mode (among the node's first ``n_candidates``) whose per-frame
parameter ``c_i`` over the training corpus is best correlated (largest
``|Pearson r|``) with a landmark measurement of that behaviour, and the sign
that makes ``+`` mean "more of it".

=============  ============================  ===========================================
role           node                          landmark measure (per frame)
=============  ============================  ===========================================
``eye_open``   the eye node of each side     eyelid aperture: mean of the two upper-lid
                                             to lower-lid distances / eye width (corner
                                             to corner); + = more open
``eye_widen``  the eye node of each side     height of that side's eyebrow (below); the
               (another mode than            thesis finds the eye widen mode follows the
               ``eye_open``)                 brow-raise trajectory almost exactly
                                             (Sec. 10.1, Fig. 10.6); + = wider
``brow_raise`` the eyebrow node of each      mean height of the 5 brow points above the
               side                          eye-corner midpoint, along the face's "up"
                                             (perpendicular to the line joining the eye
                                             centres) / inter-ocular distance; + = raised
``smile``      the lower-face node           mouth-corner spread (48-54) / inter-ocular
                                             distance; + = wider mouth (a smile proxy:
                                             speech also moves the corners)
``mouth_open`` the mouth node                inner-lip opening: mean of 61-67, 62-66, 63-65
                                             distances / inter-ocular distance; + = open
=============  ============================  ===========================================

For ``brow_raise`` and ``eye_widen`` the correlation is a *partial* one,
given the mean eyelid aperture of both eyes (:func:`role_controls`): with
real landmarks the eye corners drop when the lids close, so the brow height
above the corners rises in every blink, and a plain correlation would take
the eyebrow node's blink mode for its brow-raise mode. For the same reason a
mode whose own |r| with the eyelid aperture is 0.7 or more is not a candidate
for these two roles (on GRID s1 the eyebrow node's mode 1 follows the eye's
open/close track with r = -0.95: it is the eye blinking inside the eyebrow
region, and its peaks fall exactly on the blinks). Roles with
``|r| < 0.3`` are kept in the file but flagged ``reliable = False`` and left
out of the keyframe :class:`~hierface.hierarchy.mode_map.ModeMap`.

iBUG points: the speaker's right eye is 36-41 (corners 36 outer, 39 inner;
upper lid 37, 38; lower lid 41, 40), the left eye 42-47 (corners 42 inner,
45 outer; upper 43, 44; lower 47, 46); brows 17-21 (right) and 22-26 (left).

Nodes are chosen from the hierarchy spec by their landmarks, not their names:
the eye node of a side is the smallest non-root node holding all six eye
points, the eyebrow node the smallest holding the five brow points, the mouth
node the smallest holding the inner lips, and the lower-face node the
smallest holding the mouth corners *and* some points outside the mouth (so
model1's ``lower_face``, not its ``mouth``). A role whose node does not exist
(e.g. eyes in model2) is left out. Within one node a mode serves one role
only (``eye_open`` is chosen before ``eye_widen``; ``mouth_open`` before
``smile`` when both fall on the same node).

The result, :class:`ModeSemantics`, is stored beside the model as
``MODEL/semantics.json`` (written by ``hierface train`` and ``hierface analyse
modes`` only: :func:`write_semantics`) and gives the :class:`~hierface.hierarchy.mode_map.ModeMap`
that keyframe animation uses (:meth:`ModeSemantics.mode_map`; note the
keyframe role ``eye_close`` is the *negative* of ``eye_open``). A model
without a current ``semantics.json`` (trained before it was written at
training time, or retrained since) has its semantics discovered when needed
and cached in the user's cache folder (:func:`hierface.io.files.user_cache_dir`),
never in the model directory: a shared or read-only model is not written to.

Mode indices count from 0 (the thesis's "mode 1" is mode 0 here).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import logging
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hierface.errors import CorpusError, HierfaceError, ModelFileError
from hierface.hierarchy.spec import HierarchySpec
from hierface.hierarchy.mode_map import ModeMap, ModeRef
from hierface.io.files import read_json, user_cache_dir, write_json

__all__ = [
    "ROLES",
    "SEMANTICS_FILE",
    "ModeRole",
    "ModeSemantics",
    "eye_aperture",
    "brow_height",
    "interocular_distance",
    "mouth_corner_spread",
    "inner_lip_opening",
    "role_measures",
    "role_controls",
    "role_nodes",
    "pearson_r",
    "discover_modes",
    "find_semantics",
    "load_semantics",
    "ensure_semantics",
    "write_semantics",
    "semantics_cache_path",
    "mode_map_for",
    "describe_modes",
    "model_corpus",
]

log = logging.getLogger(__name__)

SEMANTICS_FILE = "semantics.json"
FORMAT_NAME = "hierface-semantics"
FORMAT_VERSION = 1
DEFAULT_CANDIDATES = 4
#: |r| below which a discovered mode is flagged as unreliable (logged, ``reliable=False``).
MIN_RELIABLE_R = 0.3
#: a mode correlated at least this much with a role's control (eyelid aperture) is not a candidate for it.
CONTROL_R = 0.7

#: role -> (what + does, what - does)
ROLES: dict[str, tuple[str, str]] = {
    "eye_open": ("opens the eye", "closes the eye (blink)"),
    "eye_widen": ("widens the eye", "narrows the eye"),
    "brow_raise": ("raises the eyebrow", "lowers the eyebrow"),
    "smile": ("spreads the mouth corners (smile)", "draws the corners in"),
    "mouth_open": ("opens the lips", "closes the lips"),
}
SIDED = ("eye_open", "eye_widen", "brow_raise")
SIDES = ("left", "right")

# iBUG 68 indices, speaker's own sides
_EYE = {  # (corner_a, corner_b, (upper1, lower1), (upper2, lower2))
    "right": (36, 39, (37, 41), (38, 40)),
    "left": (42, 45, (43, 47), (44, 46)),
}
_EYE_POINTS = {"right": tuple(range(36, 42)), "left": tuple(range(42, 48))}
_BROW_POINTS = {"right": tuple(range(17, 22)), "left": tuple(range(22, 27))}
_INNER_LIPS = ((61, 67), (62, 66), (63, 65))
_MOUTH_CORNERS = (48, 54)
_MOUTH_POINTS = set(range(48, 68))


# ----------------------------------------------------------------------------- landmark measures


def _as_lm(landmarks: np.ndarray) -> np.ndarray:
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.ndim != 3 or lm.shape[1:] != (68, 2):
        raise ValueError(f"landmarks must be (F, 68, 2), got {lm.shape}")
    return lm


def _dist(lm: np.ndarray, i: int, j: int) -> np.ndarray:
    return np.linalg.norm(lm[:, i] - lm[:, j], axis=-1)


def _eye_centres(lm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return lm[:, list(_EYE_POINTS["right"])].mean(axis=1), lm[:, list(_EYE_POINTS["left"])].mean(axis=1)


def interocular_distance(landmarks: np.ndarray) -> np.ndarray:
    """(F,) distance between the two eye centres (mean of each eye's six points), pixels."""
    lm = _as_lm(landmarks)
    r, l = _eye_centres(lm)
    return np.linalg.norm(l - r, axis=-1)


def eye_aperture(landmarks: np.ndarray, side: str) -> np.ndarray:
    """(F,) eyelid aperture of the speaker's ``side`` eye: mean lid distance / eye width (dimensionless).

    The two upper-lid to lower-lid distances (37-41 and 38-40 for the right
    eye, 43-47 and 44-46 for the left) averaged, divided by the corner-to-corner
    width (36-39, 42-45); about 0.3 for an open eye, near 0 when shut.
    """
    lm = _as_lm(landmarks)
    a, b, (u1, l1), (u2, l2) = _EYE[_side(side)]
    return 0.5 * (_dist(lm, u1, l1) + _dist(lm, u2, l2)) / _dist(lm, a, b)


def brow_height(landmarks: np.ndarray, side: str) -> np.ndarray:
    """(F,) height of the speaker's ``side`` eyebrow above its eye corners / inter-ocular distance.

    The mean of the five brow points' displacement from the midpoint of the
    eye's two corners, projected on the face's "up" direction (perpendicular to
    the line from the right eye centre to the left, pointing to smaller image
    y), so head roll does not change it.
    """
    lm = _as_lm(landmarks)
    side = _side(side)
    rc, lc = _eye_centres(lm)
    u = lc - rc
    iod = np.linalg.norm(u, axis=-1)
    u = u / iod[:, None]
    # the speaker's right eye is on the image's left, so u points to +x on an upright face: up = (u_y, -u_x)
    up = np.stack([u[:, 1], -u[:, 0]], axis=-1)
    a, b = _EYE[side][:2]
    mid = 0.5 * (lm[:, a] + lm[:, b])
    brow = lm[:, list(_BROW_POINTS[side])].mean(axis=1)
    return np.sum((brow - mid) * up, axis=-1) / iod


def mouth_corner_spread(landmarks: np.ndarray) -> np.ndarray:
    """(F,) mouth-corner distance (48-54) / inter-ocular distance: a smile proxy."""
    lm = _as_lm(landmarks)
    return _dist(lm, *_MOUTH_CORNERS) / interocular_distance(lm)


def inner_lip_opening(landmarks: np.ndarray) -> np.ndarray:
    """(F,) mean inner-lip gap (61-67, 62-66, 63-65) / inter-ocular distance."""
    lm = _as_lm(landmarks)
    gap = np.mean([_dist(lm, i, j) for i, j in _INNER_LIPS], axis=0)
    return gap / interocular_distance(lm)


def _side(side: str) -> str:
    if side not in SIDES:
        raise ValueError(f"side must be 'left' or 'right' (the speaker's own), got {side!r}")
    return side


def role_measures(landmarks: np.ndarray) -> dict[tuple[str, str | None], np.ndarray]:
    """Every role's landmark measure: ``{(role, side): (F,) array}`` (side None for unsided roles)."""
    lm = _as_lm(landmarks)
    with np.errstate(invalid="ignore", divide="ignore"):
        out: dict[tuple[str, str | None], np.ndarray] = {}
        for s in SIDES:
            out[("eye_open", s)] = eye_aperture(lm, s)
            out[("brow_raise", s)] = brow_height(lm, s)
            out[("eye_widen", s)] = out[("brow_raise", s)]
        out[("smile", None)] = mouth_corner_spread(lm)
        out[("mouth_open", None)] = inner_lip_opening(lm)
    return out


def role_controls(landmarks: np.ndarray) -> dict[tuple[str, str | None], np.ndarray]:
    """What is partialled out of each role's correlation: ``{(role, side): (F,) array}``.

    ``brow_raise`` and ``eye_widen`` are correlated with the brow height *after
    removing the part of it (and of the mode) linearly explained by the mean
    eyelid aperture of both eyes*: on real landmarks (dlib, GRID s1) the eye
    corners drop when the lids close, so brow-above-corners rises in every
    blink (r about -0.8 with aperture), and without this the blink mode of the
    eyebrow node would be taken for a brow raise.
    """
    lm = _as_lm(landmarks)
    with np.errstate(invalid="ignore", divide="ignore"):
        both = 0.5 * (eye_aperture(lm, "left") + eye_aperture(lm, "right"))
    return {(role, s): both for role in ("brow_raise", "eye_widen") for s in SIDES}


MEASURE_NAMES = {
    "eye_open": "eyelid aperture / eye width",
    "eye_widen": "brow height above eye corners / inter-ocular",
    "brow_raise": "brow height above eye corners / inter-ocular",
    "smile": "mouth-corner spread / inter-ocular",
    "mouth_open": "inner-lip opening / inter-ocular",
}


# ----------------------------------------------------------------------------- which node holds a role


def _smallest(spec: HierarchySpec, need: set[int], *, extra: bool = False) -> str | None:
    best: tuple[int, str] | None = None
    for n in spec.nodes:
        if n.parent is None:
            continue
        lms = set(n.landmarks)
        if not need <= lms:
            continue
        if extra and not (lms - _MOUTH_POINTS):
            continue
        key = (len(lms), n.name)
        if best is None or key < best:
            best = key
    return None if best is None else best[1]


def role_nodes(spec: HierarchySpec) -> dict[tuple[str, str | None], str]:
    """The node that carries each role in ``spec`` (roles without a suitable node are absent)."""
    out: dict[tuple[str, str | None], str] = {}
    for s in SIDES:
        eye = _smallest(spec, set(_EYE_POINTS[s]))
        brow = _smallest(spec, set(_BROW_POINTS[s]))
        if eye is not None:
            out[("eye_open", s)] = eye
            out[("eye_widen", s)] = eye
        if brow is not None:
            out[("brow_raise", s)] = brow
    mouth = _smallest(spec, {i for pair in _INNER_LIPS for i in pair})
    if mouth is not None:
        out[("mouth_open", None)] = mouth
    lower = _smallest(spec, set(_MOUTH_CORNERS), extra=True) or _smallest(spec, set(_MOUTH_CORNERS))
    if lower is not None:
        out[("smile", None)] = lower
    return out


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class ModeRole:
    """One discovered role: ``sign * c[mode]`` increases with the role's landmark measure.

    Attributes
    ----------
    role : one of :data:`ROLES`
    side : "left"/"right" (the speaker's own) or None
    node : node name
    mode : appearance mode index (from 0)
    sign : +1 or -1; ``sign * c[mode]`` grows with the measure (+ = open / raised / wider)
    r : signed Pearson correlation of ``c[mode]`` with the measure over the training frames
    sd : the mode's standard deviation (sqrt of its eigenvalue), parameter units
    candidate_r : signed r of every candidate mode 0..n-1 (NaN for a mode taken by another role of
        the node, or one that follows the control - the eyelid aperture - with ``|r| >= 0.7``)
    n_frames : training frames the correlation used
    measure : what was measured
    reliable : ``|r| >= 0.3``
    """

    role: str
    side: str | None
    node: str
    mode: int
    sign: float
    r: float
    sd: float
    candidate_r: tuple[float, ...] = ()
    n_frames: int = 0
    measure: str = ""
    reliable: bool = True

    @property
    def key(self) -> str:
        return self.role if self.side is None else f"{self.role}.{self.side}"

    @property
    def ref(self) -> "ModeRef":
        """The (node, mode, sign) for the role's positive direction."""

        return ModeRef(self.node, self.mode, self.sign)

    def to_dict(self) -> dict[str, Any]:
        return {"role": self.role, "side": self.side, "node": self.node, "mode": self.mode, "sign": self.sign,
                "r": _num(self.r), "sd": _num(self.sd), "candidate_r": [_num(v) for v in self.candidate_r],
                "n_frames": self.n_frames, "measure": self.measure, "reliable": self.reliable}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModeRole":
        return cls(role=str(d["role"]), side=d.get("side"), node=str(d["node"]), mode=int(d["mode"]),
                   sign=float(d["sign"]), r=_unnum(d["r"]), sd=_unnum(d["sd"]),
                   candidate_r=tuple(_unnum(v) for v in d.get("candidate_r", ())),
                   n_frames=int(d.get("n_frames", 0)), measure=str(d.get("measure", "")),
                   reliable=bool(d.get("reliable", True)))


def _num(v: float) -> float | None:
    v = float(v)
    return None if not math.isfinite(v) else round(v, 6)


def _unnum(v: Any) -> float:
    return float("nan") if v is None else float(v)


@dataclass(frozen=True)
class ModeSemantics:
    """The discovered roles of a model (see the module docstring).

    Attributes
    ----------
    roles : {key: ModeRole}, keys ``"eye_open.left"``, ``"brow_raise.right"``, ``"smile"`` ...
    n_candidates : how many leading modes of each node were searched
    model_created : the model manifest's ``created`` stamp (to notice a retrained model)
    corpus : the corpus directory the landmarks came from
    """

    roles: Mapping[str, ModeRole] = field(default_factory=dict)
    n_candidates: int = DEFAULT_CANDIDATES
    model_created: str | None = None
    corpus: str | None = None

    def get(self, role: str, side: str | None = None) -> ModeRole | None:
        """The :class:`ModeRole` of ``role`` (and ``side``), or None when the model has none."""
        return self.roles.get(role if side is None else f"{role}.{side}")

    def mode_map(self, *, include_weak: bool = False) -> ModeMap:
        """The :class:`~hierface.hierarchy.mode_map.ModeMap` for keyframe animation.

        ``eye_close`` is ``eye_open`` with the sign flipped. Roles found with
        ``|r| < 0.3`` are left out unless ``include_weak`` (so a keyframe file
        using them fails with a clear error instead of moving an unrelated mode).
        """

        def pick(role: str, side: str | None = None) -> ModeRole | None:
            r = self.get(role, side)
            return r if r is not None and (r.reliable or include_weak) else None

        close, widen, brow = {}, {}, {}
        for s in SIDES:
            if (r := pick("eye_open", s)) is not None:
                close[s] = ModeRef(r.node, r.mode, -r.sign)
            if (r := pick("eye_widen", s)) is not None:
                widen[s] = r.ref
            if (r := pick("brow_raise", s)) is not None:
                brow[s] = r.ref
        smile = pick("smile")
        return ModeMap(eye_close=close, eye_widen=widen, brow_raise=brow, smile=None if smile is None else smile.ref)

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "n_candidates": self.n_candidates,
                "model_created": self.model_created, "corpus": self.corpus,
                "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "roles": {k: v.to_dict() for k, v in self.roles.items()},
                "mode_map": self.mode_map().to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, source: str = "<semantics>") -> "ModeSemantics":
        if not isinstance(d, Mapping) or d.get("format") != FORMAT_NAME:
            raise ModelFileError(f"{source}: not a hierface semantics file; rebuild it with `hierface analyse modes MODEL`")
        if d.get("version") != FORMAT_VERSION:
            raise ModelFileError(f"{source}: semantics version {d.get('version')} is not supported; "
                                 "rebuild it with `hierface analyse modes MODEL --refresh`")
        try:
            roles = {str(k): ModeRole.from_dict(v) for k, v in d.get("roles", {}).items()}
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{source}: damaged role entry ({exc}); rebuild it with "
                                 "`hierface analyse modes MODEL --refresh`") from None
        return cls(roles=roles, n_candidates=int(d.get("n_candidates", DEFAULT_CANDIDATES)),
                   model_created=d.get("model_created"), corpus=d.get("corpus"))

    def save(self, model_dir: str | os.PathLike) -> Path:
        """Write ``MODEL/semantics.json`` atomically; returns its path."""
        path = Path(model_dir) / SEMANTICS_FILE
        write_json(path, self.to_dict())
        return path


# ----------------------------------------------------------------------------- discovery


def pearson_r(x: np.ndarray, y: np.ndarray, control: np.ndarray | None = None) -> float:
    """Pearson correlation of two 1-D arrays over the entries where both are finite (NaN if undefined).

    With ``control``, the *partial* correlation: ``x`` and ``y`` are first
    replaced by their residuals from a least-squares line in ``control``.
    """
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    if control is not None:
        z = np.asarray(control, dtype=np.float64)
        ok &= np.isfinite(z)
    if ok.sum() < 3 + (control is not None):
        return float("nan")
    x, y = x[ok] - x[ok].mean(), y[ok] - y[ok].mean()
    if control is not None:
        z = z[ok] - z[ok].mean()
        zz = float(z @ z)
        if zz > 0:
            x = x - (x @ z) / zz * z
            y = y - (y @ z) / zz * z
    den = math.sqrt(float(x @ x) * float(y @ y))
    return float(x @ y / den) if den > 0 else float("nan")


_ORDER = ("eye_open", "brow_raise", "mouth_open", "eye_widen", "smile")


def discover_modes(
    params: Mapping[str, np.ndarray],
    sds: Mapping[str, np.ndarray],
    measures: Mapping[tuple[str, str | None], np.ndarray],
    nodes: Mapping[tuple[str, str | None], str],
    *,
    n_candidates: int = DEFAULT_CANDIDATES,
    controls: Mapping[tuple[str, str | None], np.ndarray] | None = None,
) -> dict[str, ModeRole]:
    """Pick, per role, the mode whose parameter is best correlated with the role's measure.

    Parameters
    ----------
    params : {node: (F, k) appearance parameters ``c``} (NaN rows = frame not used)
    sds : {node: (k,) per-mode standard deviations}
    measures : {(role, side): (F,) landmark measure} (NaN = no face)
    nodes : {(role, side): node name}
    n_candidates : int
        Only the node's first ``n_candidates`` modes are considered.
    controls : {(role, side): (F,) array}, optional
        Partialled out of that role's correlations (see :func:`role_controls`).

    Returns
    -------
    {key: ModeRole}
        Keys ``"role.side"`` or ``"role"``; roles whose node or measure is
        missing, or with no usable frames, are left out.
    """
    if n_candidates < 1:
        raise ValueError(f"n_candidates must be >= 1, got {n_candidates}")
    taken: dict[str, set[int]] = {}
    out: dict[str, ModeRole] = {}
    keys = sorted((k for k in nodes if k in measures), key=lambda k: (_ORDER.index(k[0]), str(k[1])))
    for role, side in keys:
        node = nodes[(role, side)]
        if node not in params:
            continue
        c = np.asarray(params[node], dtype=np.float64)
        y = np.asarray(measures[(role, side)], dtype=np.float64)
        if c.ndim != 2 or c.shape[0] != y.shape[0]:
            raise ValueError(f"node {node!r}: parameters {c.shape} do not match the measure's {y.shape} frames")
        n = min(n_candidates, c.shape[1])
        z = None if controls is None else controls.get((role, side))
        ok = np.isfinite(y) & np.all(np.isfinite(c[:, :n]), axis=1)
        if z is not None:
            z = np.asarray(z, dtype=np.float64)
            ok &= np.isfinite(z)
            z = z[ok]
        skip = set(taken.get(node, set()))
        if z is not None:
            # a mode that *is* the control (e.g. the eye blinking inside the eyebrow region) is not this role
            eaten = [i for i in range(n) if i not in skip and abs(pearson_r(c[ok, i], z)) >= CONTROL_R]
            if eaten:
                log.info("role %s%s: mode(s) %s of %r follow the eyelid aperture (|r| >= %.1f); not considered",
                         role, "" if side is None else f" ({side})", eaten, node, CONTROL_R)
            skip |= set(eaten)
        rs = [pearson_r(c[ok, i], y[ok], z) if i not in skip else float("nan") for i in range(n)]
        finite = [i for i in range(n) if math.isfinite(rs[i])]
        if not finite:
            log.warning("role %s%s: no usable mode of node %r (constant measure or too few frames)", role,
                        "" if side is None else f" ({side})", node)
            continue
        best = max(finite, key=lambda i: abs(rs[i]))
        r = rs[best]
        taken.setdefault(node, set()).add(best)
        reliable = abs(r) >= MIN_RELIABLE_R
        if not reliable:
            log.warning("role %s%s: best mode %d of node %r has |r| = %.2f only; its meaning is uncertain", role,
                        "" if side is None else f" ({side})", best, node, abs(r))
        mr = ModeRole(role=role, side=side, node=node, mode=int(best), sign=1.0 if r >= 0 else -1.0, r=float(r),
                      sd=float(np.asarray(sds[node])[best]), candidate_r=tuple(float(v) for v in rs),
                      n_frames=int(ok.sum()),
                      measure=MEASURE_NAMES[role] + ("" if z is None else " (partial r, given eyelid aperture)"),
                      reliable=reliable)
        out[mr.key] = mr
    return out


def model_corpus(model, corpus: str | os.PathLike | None = None):
    """The :class:`~hierface.corpus.store.Corpus` a model was trained on (or ``corpus`` if given).

    Raises
    ------
    CorpusError
        The recorded corpus directory is gone / holds a different number of frames.
    """
    from hierface.corpus.store import Corpus

    info = model.manifest.get("corpus", {})
    path = corpus if corpus is not None else info.get("path")
    if path is None:
        raise CorpusError("the model manifest does not say which corpus it was trained on; pass the corpus "
                          "directory explicitly (--corpus)")
    if not Path(path).is_dir():
        raise CorpusError(f"the model was trained on the corpus at {path}, which no longer exists; move it back "
                          "or pass its new location (--corpus DIR)")
    c = Corpus(path)
    if c.n_frames != model.n_frames:
        raise CorpusError(f"{path}: the corpus has {c.n_frames} frames but the model was trained on one with "
                          f"{model.n_frames}; pass the model's own corpus (--corpus DIR)")
    return c


def find_semantics(model, *, corpus: str | os.PathLike | None = None,
                   n_candidates: int = DEFAULT_CANDIDATES) -> ModeSemantics:
    """Discover the roles of a trained :class:`~hierface.hierarchy.model.HierarchicalModel`.

    Parameters
    ----------
    model : HierarchicalModel
    corpus : path, optional
        The training corpus; default: the one recorded in the model manifest.
    n_candidates : int
        Leading modes of each node to search (default 4, as the thesis inspects
        the first four modes of each sub-facial model, Sec. 10.1).

    Returns
    -------
    ModeSemantics
    """
    crp = model_corpus(model, corpus)
    lm = np.asarray(crp.landmarks, dtype=np.float64)
    used = model.used
    lm = np.where(used[:, None, None], lm, np.nan)
    measures = role_measures(lm)
    nodes = role_nodes(model.spec)
    names = sorted(set(nodes.values()))
    params = {n: model.params(n)["c"] for n in names}
    sds = {n: np.asarray(model.node_model(n).appearance.std_) for n in names}
    roles = discover_modes(params, sds, measures, nodes, n_candidates=n_candidates, controls=role_controls(lm))
    if not roles:
        log.warning("no eye, eyebrow or mouth roles found in model %s", model.spec.name)
    return ModeSemantics(roles=roles, n_candidates=int(n_candidates), model_created=model.manifest.get("created"),
                         corpus=str(crp.root))


def load_semantics(model_dir: str | os.PathLike) -> ModeSemantics:
    """Read ``MODEL/semantics.json``.

    Raises
    ------
    ModelFileError
        Missing (run ``hierface analyse modes MODEL``) or damaged.
    """
    path = Path(model_dir) / SEMANTICS_FILE
    if not path.exists():
        raise ModelFileError(f"{path}: no mode semantics yet; run `hierface analyse modes {model_dir}`")
    try:
        data = read_json(path)
    except HierfaceError as exc:
        raise ModelFileError(f"{exc}; rebuild it with `hierface analyse modes {model_dir} --refresh`") from None
    return ModeSemantics.from_dict(data, source=str(path))


def semantics_cache_path(model) -> Path | None:
    """Where :func:`ensure_semantics` caches the semantics of a model without a current ``semantics.json``.

    ``CACHE/semantics/KEY.json`` in :func:`hierface.io.files.user_cache_dir`, the key
    made from the model directory's absolute path and its training stamp (None for
    a model without a directory).
    """
    root = getattr(model, "root", None)
    if root is None:
        return None
    key = f"{Path(root).resolve()}\n{model.manifest.get('created')}"
    return user_cache_dir() / "semantics" / f"{hashlib.sha1(key.encode('utf-8')).hexdigest()[:24]}.json"


def _current(path: Path | None, model) -> ModeSemantics | None:
    """The semantics stored at ``path`` if it exists, is readable and was made for this training of ``model``."""
    if path is None or not path.exists():
        return None
    try:
        sem = ModeSemantics.from_dict(read_json(path), source=str(path))
    except HierfaceError as exc:
        log.warning("%s; recomputing", exc)
        return None
    if sem.model_created != model.manifest.get("created"):
        log.info("%s was made for an earlier training of this model; recomputing", path)
        return None
    return sem


def ensure_semantics(model, *, refresh: bool = False, save: bool = True,
                     corpus: str | os.PathLike | None = None) -> ModeSemantics:
    """The model's semantics: ``MODEL/semantics.json`` or the user cache when current, else discovered.

    A stored file is passed over when ``refresh`` is set, when it is damaged, or
    when it was made for another training of the model (its ``model_created``
    stamp differs). Newly discovered semantics are cached (with ``save``) in
    :func:`semantics_cache_path`, never in the model directory, so a shared or
    read-only model is not written to; :func:`write_semantics` writes the model's own file.
    """
    root = getattr(model, "root", None)
    cache = semantics_cache_path(model)
    if not refresh:
        for path in (None if root is None else Path(root) / SEMANTICS_FILE, cache):
            sem = _current(path, model)
            if sem is not None:
                return sem
    sem = find_semantics(model, corpus=corpus)
    if save and cache is not None:
        try:
            write_json(cache, sem.to_dict())
        except OSError as exc:  # no writable cache: use the result without keeping it
            log.warning("could not cache the mode semantics in %s (%s); they will be recomputed next time",
                        cache.parent, exc)
        else:
            log.info("cached the mode semantics of %s in %s", root, cache)
    return sem


def write_semantics(model, *, refresh: bool = False, corpus: str | os.PathLike | None = None,
                    n_candidates: int = DEFAULT_CANDIDATES) -> tuple[ModeSemantics, Path]:
    """Discover (or reuse when current) the model's semantics and write ``MODEL/semantics.json``.

    For ``hierface train`` (so that animation never has to) and ``hierface analyse
    modes``. A current file is left as it is unless ``refresh``. Returns the
    semantics and the file's path.

    Raises
    ------
    ModelFileError
        The model directory cannot be written (read-only or shared: the semantics are
        then still available through :func:`ensure_semantics`' cache).
    """
    if model.root is None:
        raise ModelFileError("save the model before writing its mode semantics")
    own = Path(model.root) / SEMANTICS_FILE
    if not refresh and n_candidates == DEFAULT_CANDIDATES:
        sem = _current(own, model)
        if sem is not None:  # already there and current: nothing to write
            return sem, own
    if n_candidates != DEFAULT_CANDIDATES:
        sem = find_semantics(model, corpus=corpus, n_candidates=n_candidates)
    else:
        sem = ensure_semantics(model, refresh=refresh, save=False, corpus=corpus)
    try:
        path = sem.save(model.root)
    except OSError as exc:
        raise ModelFileError(f"cannot write {Path(model.root) / SEMANTICS_FILE} ({exc.strerror or exc}); the model "
                             "directory is read-only - `hierface animate` and the other commands work without "
                             "the file") from None
    return sem, path


def mode_map_for(model, *, include_weak: bool = False, corpus: str | os.PathLike | None = None) -> ModeMap:
    """The keyframe :class:`~hierface.hierarchy.mode_map.ModeMap` of a model.

    From ``MODEL/semantics.json`` (or the user cache) when it is current, else
    discovered from the training corpus and cached (:func:`ensure_semantics`). Weak roles
    (``|r| < 0.3``) are left out unless ``include_weak``.
    """
    return ensure_semantics(model, corpus=corpus).mode_map(include_weak=include_weak)


def describe_modes(model, *, semantics: ModeSemantics | None = None) -> str:
    """A table of the model's animation modes: node, mode, what + / - do, r, s.d., and the other candidates.

    Uses ``semantics`` if given, else :func:`ensure_semantics` (without writing).
    """
    sem = semantics if semantics is not None else ensure_semantics(model, save=False)
    head = ("node", "mode", "role", "+ direction of c", "r", "s.d.", "candidates r (modes 0..)")
    rows = []
    for key in sorted(sem.roles, key=lambda k: (sem.roles[k].node, sem.roles[k].mode)):
        r = sem.roles[key]
        plus, minus = ROLES[r.role]
        what = plus if r.sign > 0 else minus
        cands = " ".join("  -  " if not math.isfinite(v) else f"{v:+.2f}" for v in r.candidate_r)
        flag = "" if r.reliable else " (weak)"
        rows.append((r.node, str(r.mode), r.key, what + flag, f"{r.r:+.2f}", f"{r.sd:.4g}", cands))
    if not rows:
        return f"{model.spec.name}: no eye, eyebrow or mouth modes found"
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in rows]
    lines.append("")
    lines.append(f"r = Pearson correlation of the mode's parameter c with the landmark measure (partial, given "
                 f"eyelid aperture, for brow_raise and eye_widen) over "
                 f"{next(iter(sem.roles.values())).n_frames} training frames; s.d. in parameter units. "
                 f"The '+ direction' is what increasing c does (sign of r). Modes count from 0.")
    mm = sem.mode_map()
    for role in mm.SIDED_ROLES:
        refs = getattr(mm, role)
        if refs:
            parts = ", ".join(f"{s}: {ref.node}[{ref.mode}] x {ref.sign:+g}" for s, ref in sorted(refs.items()))
            lines.append(f"keyframe {role}: {parts}")
    if mm.smile is not None:
        lines.append(f"keyframe smile: {mm.smile.node}[{mm.smile.mode}] x {mm.smile.sign:+g}")
    return "\n".join(lines)
