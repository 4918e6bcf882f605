"""Which frames the face model can learn from: no face, a turned head, a fit far from a face shape.

The hierarchy models a front-on face whose pose changes by rotation in the
image plane, translation and scale (the background re-insertion follows
these). Frames beyond that are flagged at corpus build and left out of
training (:func:`hierface.hierarchy.build.select_frames`); they still keep
their place in the video and the audio. Codes (:data:`REASONS`):

- ``1`` **no face**: the detector found none (also a face hidden by a hand,
  when the detector gives up);
- ``2`` **turned away**: the nose tip lies in the outer fifth of the jaw's
  width (about 45 degrees of yaw or more: a profile view). Front-on GRID
  footage stays within 0.48-0.64 of the width;
- ``3`` **off the face shape**: after a similarity alignment to the corpus's
  median shape, the landmarks are on average more than
  :data:`MAX_RESIDUAL` of the face size away from it (a fit pulled by an
  occlusion, a second face, a failed track). GRID s1 stays below 0.09.
"""

from __future__ import annotations

import numpy as np

__all__ = ["REASONS", "MAX_RESIDUAL", "YAW_LIMITS", "frame_quality", "count_reasons"]

REASONS = {0: "usable", 1: "no face", 2: "turned away (profile)", 3: "landmarks far from the face shape"}
#: mean landmark distance from the aligned median shape, as a fraction of the face size, beyond which a fit is off
MAX_RESIDUAL = 0.15
#: nose-tip position across the jaw (0 = landmark 0, 1 = landmark 16) that counts as front-on enough
YAW_LIMITS = (0.2, 0.8)


def _align(shapes: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Similarity-align every (68, 2) shape onto ``ref`` (centred): least squares, no reflection."""
    X = shapes - shapes.mean(axis=1, keepdims=True)
    r = ref - ref.mean(axis=0)
    out = np.empty_like(X)
    for i, x in enumerate(X):
        u, s, vt = np.linalg.svd(x.T @ r)
        d = np.sign(np.linalg.det(u @ vt)) or 1.0
        s[-1] *= d
        u[:, -1] *= d
        scale = s.sum() / max(float((x ** 2).sum()), 1e-12)
        out[i] = scale * x @ (u @ vt)
    return out


def frame_quality(landmarks: np.ndarray, no_face: np.ndarray) -> np.ndarray:
    """Per-frame codes of :data:`REASONS` for (F, 68, 2) landmarks (NaN rows: no face).

    Returns
    -------
    (F,) int8
    """
    lm = np.asarray(landmarks, dtype=np.float64)
    codes = np.zeros(len(lm), np.int8)
    missing = np.asarray(no_face, dtype=bool) | ~np.isfinite(lm).all(axis=(1, 2))
    codes[missing] = 1
    ok = np.flatnonzero(~missing)
    if ok.size == 0:
        return codes
    pts = lm[ok]
    jaw = pts[:, 16, 0] - pts[:, 0, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        yaw = (pts[:, 30, 0] - pts[:, 0, 0]) / jaw
    turned = ~np.isfinite(yaw) | (yaw < YAW_LIMITS[0]) | (yaw > YAW_LIMITS[1])
    codes[ok[turned]] = 2
    rest = ok[~turned]
    if rest.size >= 3:
        shapes = lm[rest]
        ref = np.median(shapes - shapes.mean(axis=1, keepdims=True), axis=0)
        for _ in range(2):
            ref = np.median(_align(shapes, ref), axis=0)
        aligned = _align(shapes, ref)
        size = float(np.sqrt(((ref - ref.mean(axis=0)) ** 2).sum(axis=1).mean()))
        residual = np.sqrt(((aligned - ref) ** 2).sum(axis=2).mean(axis=1)) / max(size, 1e-9)
        codes[rest[residual > MAX_RESIDUAL]] = 3
    return codes


def count_reasons(codes: np.ndarray) -> dict[str, int]:
    """``{reason: frames}`` for the unusable codes present (usable frames left out)."""
    c = np.asarray(codes)
    return {REASONS[k]: int((c == k).sum()) for k in sorted(REASONS) if k and (c == k).any()}
