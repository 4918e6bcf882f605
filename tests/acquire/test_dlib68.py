"""The pretrained 68-point landmarker on real GRID frames."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.io import media
from hierface.landmarks.dlib68 import DlibLandmarker


@pytest.fixture(scope="module")
def frames(grid_clips):
    return list(media.iter_frames(grid_clips[0]))


@pytest.fixture(scope="module")
def landmarker():
    return DlibLandmarker()


def test_landmarks_are_plausible_on_real_frames(frames, landmarker):
    landmarker.reset()
    results = [landmarker(f) for f in frames]
    assert all(r.has_face for r in results)
    pts = np.stack([r.points for r in results])
    assert pts.shape == (len(frames), 68, 2)
    for p in pts[::10]:
        eyes_y = p[36:48, 1].mean()
        nose_tip_y = p[33, 1]
        mouth_y = p[48:68, 1].mean()
        chin_y = p[8, 1]
        assert eyes_y < nose_tip_y < mouth_y < chin_y  # top to bottom
        assert p[36:42, 0].mean() < p[42:48, 0].mean()  # image-left eye first
        eye_dist = np.linalg.norm(p[36:42].mean(0) - p[42:48].mean(0))
        assert 25 < eye_dist < 90  # GRID faces are ~120 px wide in a 360x288 frame
        assert (p[:, 0] > 0).all() and (p[:, 0] < 360).all() and (p[:, 1] > 0).all() and (p[:, 1] < 288).all()
    assert np.mean([r.confidence for r in results]) > 0.6


def test_tracking_agrees_with_detecting_every_frame(frames, landmarker):
    landmarker.reset()
    tracked = [landmarker(f) for f in frames]
    assert sum(r.detected for r in tracked) < len(frames) / 5  # it really tracks
    detected = [landmarker.detect(f) for f in frames]
    err = [np.linalg.norm(a.points - b.points, axis=1).mean() for a, b in zip(tracked, detected)]
    assert np.mean(err) < 1.0


def test_no_face_and_several_faces(frames, landmarker):
    blank = np.full_like(frames[0], 128)
    landmarker.reset()
    r = landmarker(blank)
    assert not r.has_face and r.confidence == 0.0 and r.n_faces == 0
    # two copies of the face side by side, the right one larger
    small = frames[0][40:250, 60:300]
    big = np.repeat(np.repeat(small, 2, axis=0), 2, axis=1)[60:400]
    canvas = np.zeros((420, 240 + big.shape[1] + 20, 3), np.uint8)
    canvas[100:100 + small.shape[0], :240] = small
    canvas[10:10 + big.shape[0], 260:260 + big.shape[1]] = big
    r = landmarker.detect(canvas)
    assert r.n_faces == 2
    assert r.points[:, 0].min() > 250  # the larger face was landmarked
