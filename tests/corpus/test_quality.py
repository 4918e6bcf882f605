"""Flagging frames the face model cannot learn from (hierface.corpus.quality)."""

from __future__ import annotations

import numpy as np

from hierface.corpus.quality import REASONS, count_reasons, frame_quality


def _face() -> np.ndarray:
    """A rough front-on 68-point face, 100 px wide: jaw 0-16 from x=0 to 100, nose tip (30) in the middle."""
    rng = np.random.default_rng(0)
    pts = rng.uniform([20, 20], [80, 90], size=(68, 2))
    pts[:17, 0] = np.linspace(0, 100, 17)
    pts[:17, 1] = 40 + 50 * np.sin(np.linspace(0, np.pi, 17))
    pts[30] = [52, 60]
    return pts


def test_turned_off_model_and_missing_frames_are_flagged():
    rng = np.random.default_rng(1)
    base = _face()
    theta = rng.uniform(-0.2, 0.2, 40)
    frames = []
    for t in theta:  # small in-plane rotations, shifts and scale changes are fine
        R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        frames.append(rng.uniform(0.8, 1.2) * base @ R.T + rng.uniform(0, 200, 2) + rng.normal(0, 0.5, base.shape))
    lm = np.array(frames)
    no_face = np.zeros(len(lm), bool)
    lm[5] = np.nan
    no_face[5] = True
    lm[9, 30, 0] = lm[9, 0, 0] + 5  # nose at the jaw's edge: a profile
    lm[14] = lm[14, 0] + rng.uniform(-60, 60, size=(68, 2))  # points scattered: not a face shape
    codes = frame_quality(lm, no_face)
    assert codes[5] == 1 and codes[9] == 2 and codes[14] == 3
    assert (np.delete(codes, [5, 9, 14]) == 0).all()
    assert count_reasons(codes) == {REASONS[1]: 1, REASONS[2]: 1, REASONS[3]: 1}


def test_real_front_on_footage_is_usable(grid_clips, tmp_path):
    from hierface.corpus.build import build_corpus

    c = build_corpus(grid_clips[:2], tmp_path / "c", progress=False).corpus
    assert (c.unusable == 0).all() and c.info()["n_frames_unusable"] == 0
    lm = c.landmarks.copy()
    lm[10, 36:48] += 25  # the eyes dragged 25 px down (a fit pulled off by an occlusion)
    assert frame_quality(lm, c.no_face)[10] == 3
