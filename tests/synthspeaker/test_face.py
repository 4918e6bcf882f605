"""Tests of the face rig, coarticulation and renderer."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hierface.synthspeaker import face as F


@pytest.fixture(scope="module")
def rig_and_renderer():
    photo = F.load_face()
    rig = F.FaceRig(photo.landmarks)
    return photo, rig, F.FaceRenderer(photo, rig=rig, noise=0.0)


def _gap(lm):
    return float(np.mean(lm[[67, 66, 65], 1] - lm[[61, 62, 63], 1]))


def test_photo_is_grid_sized_front_on():
    photo = F.load_face()
    assert photo.image.shape == (288, 360, 3) and photo.image.dtype == np.uint8
    lm = photo.landmarks
    assert lm.shape == (68, 2) and lm.dtype == np.float32
    # the face sits in the middle and is front-on (eyes level, nose between them)
    assert 120 < lm[:, 0].mean() < 240 and 90 < lm[:, 1].mean() < 200
    eye_l, eye_r = lm[36:42].mean(0), lm[42:48].mean(0)
    assert abs(eye_l[1] - eye_r[1]) < 4
    assert eye_l[0] < lm[30, 0] < eye_r[0]
    assert 120 < lm[16, 0] - lm[0, 0] < 170


@pytest.mark.parametrize(
    "ph,vis",
    [("p", ("bilabial",)), ("b", ("bilabial",)), ("m", ("bilabial",)), ("f", ("labiodental",)),
     ("v", ("labiodental",)), ("'A:", ("open",)), ("u:", ("round_close",)), ("_:", ("rest",)),
     ("aI", ("open", "spread")), ("zz9", ("alveolar",))],
)
def test_phoneme_viseme(ph, vis):
    assert F.phoneme_viseme(ph) == vis


def test_coarticulated_track_seals_and_opens():
    # rest, "a", "m", "a", rest
    phon = [("_", 0.0, 0.3), ("a", 0.3, 0.5), ("m", 0.5, 0.6), ("a", 0.6, 0.8), ("_", 0.8, 1.2)]
    segs = F.viseme_segments(phon)
    m = F.mouth_track(segs, n_frames=30, fps=25)
    assert m.shape == (30, 6)
    jaw, seal = m[:, 0], m[:, 1]
    t = np.arange(30) / 25
    assert seal[np.argmin(np.abs(t - 0.55))] == pytest.approx(1.0)
    assert jaw[np.argmin(np.abs(t - 0.4))] > 0.6
    assert jaw[np.argmin(np.abs(t - 0.7))] > 0.6
    assert jaw[-1] < 0.1 and seal[np.argmin(np.abs(t - 0.4))] < 0.1
    # smooth: no frame-to-frame jump of the jaw bigger than half its range
    assert np.abs(np.diff(jaw)).max() < 0.5


def test_rig_gap_opens_and_closes(rig_and_renderer):
    _, rig, _ = rig_and_renderer
    gap = {v: _gap(rig.shape(np.array(t))) for v, t in F.VISEMES.items()}
    assert gap["rest"] == pytest.approx(0.0, abs=1e-4)
    assert gap["bilabial"] == pytest.approx(0.0, abs=1e-4)
    assert gap["open"] > 8.0
    assert gap["open"] > gap["mid"] > gap["spread"] > gap["bilabial"]
    # rounding narrows the mouth, spreading widens it
    width = {v: float(np.ptp(rig.shape(np.array(F.VISEMES[v]))[[48, 54], 0])) for v in ("rest", "spread", "round_close")}
    assert width["round_close"] < width["rest"] - 5 < width["spread"] - 5


def test_blink_and_brow_move_only_their_points(rig_and_renderer):
    _, rig, _ = rig_and_renderer
    rest = np.array(F.VISEMES["rest"])
    base = rig.shape(rest)
    closed = rig.shape(rest, blink=1.0)
    moved = np.where(np.abs(closed - base).max(1) > 1e-3)[0]
    assert set(moved) <= set(range(36, 48))
    lid = closed[[37, 38, 43, 44], 1] - closed[[41, 40, 47, 46], 1]
    assert np.all(np.abs(lid) < 1.5)
    raised = rig.shape(rest, brow=1.0)
    assert np.all(raised[17:27, 1] < base[17:27, 1] - 3)


def test_no_folded_triangles_over_the_parameter_range(rig_and_renderer):
    _, rig, rend = rig_and_renderer
    for vis, b, r in itertools.product(F.VISEMES, (0.0, 1.0), (0.0, 1.0)):
        assert rend.triangles_ok(rig.shape(np.array(F.VISEMES[vis]), blink=b, brow=r)), (vis, b, r)


def test_render_open_mouth_is_dark_inside_and_blink_covers_eye(rig_and_renderer):
    photo, rig, rend = rig_and_renderer
    closed_lm = rig.shape(np.array(F.VISEMES["rest"]))
    open_lm = rig.shape(np.array(F.VISEMES["open"]))
    a = rend.render(closed_lm).astype(float)
    b = rend.render(open_lm).astype(float)
    assert a.shape == (288, 360, 3)
    # lower part of the opening: cavity / tongue in the open frame, lip in the closed one
    x = int(open_lm[66, 0])
    y = int(round(open_lm[66, 1] - 2))
    assert b[y, x].mean() < a[y, x].mean() - 40
    # the background far from the face does not move
    np.testing.assert_allclose(a[:20, :40], photo.image[:20, :40], atol=1.0)
    blink = rend.render(rig.shape(np.array(F.VISEMES["rest"]), blink=1.0)).astype(float)
    eye = photo.landmarks[36:42].mean(0).astype(int)
    assert np.abs(blink[eye[1] - 1: eye[1] + 2, eye[0] - 2: eye[0] + 3] - a[eye[1] - 1: eye[1] + 2, eye[0] - 2: eye[0] + 3]).mean() > 15


def test_noise_is_seeded(rig_and_renderer):
    photo, rig, _ = rig_and_renderer
    lm = rig.shape(np.array(F.VISEMES["mid"]))
    f1 = F.FaceRenderer(photo, rig=rig, noise=2.0, seed=7).render(lm)
    f2 = F.FaceRenderer(photo, rig=rig, noise=2.0, seed=7).render(lm)
    f3 = F.FaceRenderer(photo, rig=rig, noise=2.0, seed=8).render(lm)
    np.testing.assert_array_equal(f1, f2)
    assert np.any(f1 != f3)


def test_blink_track_shape():
    tr = F.blink_track(np.array([1.0]), n_frames=60, fps=25)
    assert tr.min() >= 0 and tr.max() == pytest.approx(1.0)
    k = int(np.argmax(tr))
    assert 25 + 2 <= k <= 25 + 4  # ~3 frames to close
    assert tr[25 + 12] == 0  # open again ~7 frames later
    starts = F.sample_blinks(60.0, seed=1)
    gaps = np.diff(starts)
    assert np.all((gaps >= 2.0) & (gaps <= 6.0))
    np.testing.assert_array_equal(starts, F.sample_blinks(60.0, seed=1))


def test_dlib_recovers_rendered_landmarks(rig_and_renderer):
    _, rig, rend = rig_and_renderer
    errs = []
    for vis, b in (("open", 0.0), ("bilabial", 0.0), ("round_open", 0.0), ("mid", 0.7)):
        lm = rig.shape(np.array(F.VISEMES[vis]), blink=b)
        det = F.detect_landmarks(rend.render(lm))
        errs.append(np.linalg.norm(det - lm, axis=1).mean())
    assert np.mean(errs) < 2.5, errs
