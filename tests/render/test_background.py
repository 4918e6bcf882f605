"""Background addition (Sec. 9.4): alignment, background warp, pasting, background sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal
from scipy.spatial import Delaunay

from hierface.errors import InputFileError
from hierface.models.warp import PiecewiseAffineWarp
from hierface.models.pdm import rotation_matrix
from hierface.render.background import (
    BackgroundSequence,
    align_to_background,
    anchor_points,
    anchors_hold,
    apply_rigid,
    blend_weights,
    border_points,
    insert_face,
    paste,
    sequence_index,
    warp_background,
)

# a crude "face": two brows, two eyes, nose, mouth (x, y) in a 60 x 80 frame
FACE = np.array(
    [
        [25, 20], [30, 18], [35, 20],  # right brow (image left)
        [45, 20], [50, 18], [55, 20],  # left brow
        [27, 28], [33, 28],  # eye corners
        [47, 28], [53, 28],
        [40, 36],  # nose
        [32, 46], [40, 48], [48, 46],  # mouth
    ],
    dtype=np.float64,
)
BROWS = np.arange(6)


def striped_frame(h=60, w=80):
    """Horizontal stripes of distinct grey levels, 4 rows each, so vertical motion is visible."""
    rows = (np.arange(h) // 4 * 17 % 256).astype(np.uint8)
    img = np.repeat(rows[:, None], w, axis=1)
    return np.stack([img, img, img], axis=-1)


# ------------------------------------------------------------------ alignment


@settings(max_examples=40, deadline=None)
@given(
    theta=st.floats(-math.pi + 0.01, math.pi - 0.01),
    tx=st.floats(-100, 100),
    ty=st.floats(-100, 100),
)
def test_alignment_recovers_rotation_and_translation(theta, tx, ty):
    R0 = rotation_matrix(theta)
    t0 = np.array([tx, ty])
    bg = FACE @ R0.T + t0
    R, t = align_to_background(FACE, bg)
    assert_allclose(R, R0, atol=1e-9)
    assert_allclose(t, t0, atol=1e-7)
    assert_allclose(apply_rigid(FACE, R, t), bg, atol=1e-7)


def test_alignment_has_no_scale_and_uses_chosen_points():
    bg = FACE * 2.0
    R, t = align_to_background(FACE, bg)
    assert_allclose(R @ R.T, np.eye(2), atol=1e-12)  # a pure rotation
    # only the eye corners and nose: a moved mouth must not change the fit
    moved = FACE.copy()
    moved[11:] += [0, 15]
    R2, t2 = align_to_background(moved, FACE + [3, -4], points=[6, 7, 8, 9, 10])
    assert_allclose(R2, np.eye(2), atol=1e-12)
    assert_allclose(t2, [3, -4], atol=1e-9)


# ------------------------------------------------------------------ background warp


def test_border_points_cover_frame_corners():
    b = border_points(60, 80, per_side=4)
    assert len(b) == 16
    for corner in ([0, 0], [79, 0], [79, 59], [0, 59]):
        assert any(np.allclose(p, corner) for p in b)
    assert b[:, 0].min() == 0 and b[:, 0].max() == 79 and b[:, 1].max() == 59


def test_warp_background_identity():
    img = (np.random.default_rng(1).random((60, 80, 3)) * 255).astype(np.uint8)
    assert_array_equal(warp_background(img, FACE, FACE), img)
    # also through the warp itself: a shape that differs by a hair
    tiny = FACE.copy()
    tiny[:, 0] += 1e-6
    assert_array_equal(warp_background(img, FACE, tiny), img)


@pytest.mark.parametrize("margin", [0.35, None])
def test_warp_background_equals_a_warp_over_the_whole_triangulation(margin):
    # only the triangles that move are rendered; the rest must be the identity
    img = np.random.default_rng(3).random((60, 80)).astype(np.float64)
    new = FACE.copy()
    new[BROWS, 1] -= 3
    anchors = anchor_points(FACE, 60, 80, margin=margin)
    ref = np.vstack([FACE, anchors])
    tgt = np.vstack([new, anchors])
    full = PiecewiseAffineWarp(ref, frame_shape=(60, 80), triangles=Delaunay(ref).simplices)
    expected, mask = full.render(img, tgt, (60, 80), dtype=np.float64)
    assert mask.all()
    assert_allclose(warp_background(img, FACE, new, margin=margin), expected, atol=1e-9)


def test_anchor_points_ring_the_face_inside_the_frame():
    a = anchor_points(FACE, 60, 80)
    border = border_points(60, 80)
    ring = a[: len(a) - len(border)]
    assert_array_equal(a[len(ring):], border)  # the frame border is always anchored
    assert np.all(ring >= 0) and np.all(ring[:, 0] <= 79) and np.all(ring[:, 1] <= 59)
    lo, hi = FACE.min(axis=0), FACE.max(axis=0)  # (25, 18), (55, 48): the ring sits 0.35 x 30 = 10.5 px out
    assert_allclose(ring.min(axis=0), lo - 10.5)
    assert_allclose(ring.max(axis=0), hi + 10.5)
    # on the box's edges, at most half the margin apart: no landmark triangle reaches past the ring
    on_edge = np.isclose(ring[:, 0], lo[0] - 10.5) | np.isclose(ring[:, 0], hi[0] + 10.5) \
        | np.isclose(ring[:, 1], lo[1] - 10.5) | np.isclose(ring[:, 1], hi[1] + 10.5)
    assert on_edge.all()
    ref = np.vstack([FACE, a])
    tri = Delaunay(ref).simplices
    corners = ref[tri[(tri < len(FACE)).any(axis=1)]].reshape(-1, 2)
    assert np.all(corners >= lo - 10.5 - 1e-9) and np.all(corners <= hi + 10.5 + 1e-9)
    # a face near the frame edge: the ring is kept inside the frame, no point twice
    near = anchor_points(FACE - [20, 15], 60, 80)
    assert near.min() >= 0
    assert len(np.unique(np.round(near, 6), axis=0)) == len(near)
    assert_array_equal(anchor_points(FACE, 60, 80, margin=None), border)
    for bad in (0, -0.1, np.nan):
        with pytest.raises(ValueError, match="margin"):
            anchor_points(FACE, 60, 80, margin=bad)


def test_ring_keeps_the_background_still_outside_it():
    img = (np.random.default_rng(4).random((60, 80, 3)) * 255).astype(np.uint8)
    new = FACE + [1.5, 2.0]  # every landmark moves
    ringed = warp_background(img, FACE, new)
    lo, hi = np.floor(FACE.min(axis=0) - 10.5).astype(int), np.ceil(FACE.max(axis=0) + 10.5).astype(int)
    outside = np.ones((60, 80), dtype=bool)
    outside[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1] = False
    assert_array_equal(ringed[outside], img[outside])
    inside = ~outside
    assert np.abs(ringed[inside].astype(int) - img[inside]).max() > 20  # it did warp near the face
    # anchored at the frame edge only, the whole frame moves a little
    edge = warp_background(img, FACE, new, margin=None)
    assert (edge[outside] != img[outside]).any()


def test_anchors_fall_back_to_the_frame_edge_when_the_face_leaves_the_ring():
    img = np.random.default_rng(5).random((60, 80)).astype(np.float64)
    far = FACE.copy()
    far[BROWS, 1] -= 6  # brows 6 px up: past half the margin (0.5 x 10.5) above the landmarks' box
    assert not anchors_hold(FACE, far)
    assert anchors_hold(FACE, FACE + [2.0, -3.0])
    assert anchors_hold(FACE, far, None)
    assert_allclose(warp_background(img, FACE, far), warp_background(img, FACE, far, margin=None))


def test_raising_brows_moves_brow_pixels_up_and_leaves_edges():
    img = striped_frame()
    img[17:21, 24:57] = 255  # a white brow band at rows 17-20
    new = FACE.copy()
    new[BROWS, 1] -= 5  # brows 5 px up
    out = warp_background(img, FACE, new)
    col = out[:, 30, 0]
    assert col[12:16].mean() > 200  # the brow is now at rows ~12-15 ...
    assert col[19:21].max() < 255  # ... and gone from where it was
    # border rows/columns are untouched (the warp fades to identity at the edge)
    assert_array_equal(out[0], img[0])
    assert_array_equal(out[-1], img[-1])
    assert_array_equal(out[:, 0], img[:, 0])
    assert_array_equal(out[:, -1], img[:, -1])
    # the lower face, far from the brows, hardly moves
    assert_array_equal(out[52:58, 35:45], img[52:58, 35:45])


def test_lowering_brows_pulls_brow_down_over_the_old_position():
    img = striped_frame()
    img[17:21, 24:57] = 255
    new = FACE.copy()
    new[BROWS, 1] += 4
    out = warp_background(img, FACE, new)
    assert out[21:24, 30, 0].mean() > 200  # rows 17-20 squeezed to ~21-23 (the eyes below stay)
    assert out[14:17, 30, 0].max() < 255


def test_warp_background_float_and_grey():
    img = np.random.default_rng(2).random((60, 80)).astype(np.float32)
    new = FACE + [1.5, -0.5]
    out = warp_background(img, FACE, new)
    assert out.dtype == np.float32 and out.shape == img.shape
    assert np.all(np.isfinite(out))


# ------------------------------------------------------------------ paste


def test_blend_weights_band():
    mask = np.zeros((50, 50), dtype=bool)
    mask[5:45, 5:45] = True
    w = blend_weights(mask, band=10)
    assert w[~mask].max() == 0.0
    # the outermost mask pixels have weight 0
    assert w[5, 20] == 0.0 and w[44, 20] == 0.0 and w[20, 5] == 0.0
    # k pixels in: k / 10
    for k in range(11):
        assert w[5 + k, 25] == pytest.approx(min(k / 10, 1.0))
    # 1 from 10 px in onwards
    assert np.all(w[15:35, 15:35] == 1.0)
    # monotone along a line into the mask
    line = w[25, 5:26]
    assert np.all(np.diff(line) >= 0)


@settings(max_examples=25, deadline=None)
@given(
    y0=st.integers(0, 20), x0=st.integers(0, 20), hh=st.integers(1, 30), ww=st.integers(1, 30),
    band=st.integers(1, 12),
)
def test_blend_weights_properties(y0, x0, hh, ww, band):
    mask = np.zeros((40, 40), dtype=bool)
    mask[y0:y0 + hh, x0:x0 + ww] = True
    w = blend_weights(mask, band=band)
    assert w.min() >= 0 and w.max() <= 1
    assert np.all(w[~mask] == 0)
    # grows by at most 1/band per pixel step (linear ramp, distance transform is 1-Lipschitz)
    assert np.abs(np.diff(w, axis=0)).max() <= 1.0 / band + 1e-6
    assert np.abs(np.diff(w, axis=1)).max() <= 1.0 / band + 1e-6


def test_paste_blends_across_band():
    bg = np.zeros((40, 40, 3), dtype=np.uint8)
    face = np.full((40, 40, 3), 200, dtype=np.uint8)
    mask = np.zeros((40, 40), dtype=bool)
    mask[5:35, 5:35] = True
    out = paste(face, mask, bg, band=10)
    assert out.dtype == np.uint8
    assert out[0, 0, 0] == 0 and out[5, 20, 0] == 0  # outside and at the border: background
    assert out[10, 20, 0] == 100  # half-way into the band
    assert out[20, 20, 0] == 200  # beyond the band: the face
    assert np.all(np.diff(out[5:21, 20, 0].astype(int)) >= 0)


def test_paste_full_mask_and_band_zero():
    bg = np.zeros((6, 6), dtype=np.float32)
    face = np.ones((6, 6), dtype=np.float32)
    assert_array_equal(paste(face, np.ones((6, 6), bool), bg), face)
    m = np.zeros((6, 6), bool)
    m[2:4, 2:4] = True
    assert_array_equal(paste(face, m, bg, band=0), m.astype(np.float32))


# ------------------------------------------------------------------ sequences


def test_pingpong_index_sequence():
    got = [sequence_index(i, 4, mode="pingpong") for i in range(12)]
    assert got == [0, 1, 2, 3, 2, 1, 0, 1, 2, 3, 2, 1]
    assert [sequence_index(i, 1, mode="pingpong") for i in range(3)] == [0, 0, 0]
    assert [sequence_index(i, 2, mode="pingpong") for i in range(5)] == [0, 1, 0, 1, 0]


def test_loop_index_sequence():
    assert [sequence_index(i, 3, mode="loop") for i in range(7)] == [0, 1, 2, 0, 1, 2, 0]


def _source(n):
    return [(np.full((4, 5, 3), k, dtype=np.uint8), FACE[:3] + k) for k in range(n)]


def test_looped_sequence_from_list():
    seq = BackgroundSequence(_source(3), mode="loop")
    frames = list(seq.frames(7))
    assert [f.index for f in frames] == [0, 1, 2, 0, 1, 2, 0]
    assert [int(f.image[0, 0, 0]) for f in frames] == [0, 1, 2, 0, 1, 2, 0]
    assert_allclose(frames[4].landmarks, FACE[:3] + 1)


def test_pingpong_sequence_from_iterator_reads_once():
    reads = []

    def gen():
        for k, item in enumerate(_source(3)):
            reads.append(k)
            yield item

    seq = BackgroundSequence(gen(), mode="pingpong")
    idx = [f.index for f in seq.frames(8)]
    assert idx == [0, 1, 2, 1, 0, 1, 2, 1]
    assert reads == [0, 1, 2]


def test_once_sequence_fails_clearly_when_too_short():
    seq = BackgroundSequence(iter(_source(2)), mode="once")
    assert seq[1].index == 1
    with pytest.raises(InputFileError, match="only 2"):
        seq[2]
    with pytest.raises(InputFileError):
        BackgroundSequence([], mode="loop")


def test_none_mode_plain_colour():
    seq = BackgroundSequence.plain(size=(4, 6), colour=(10, 20, 30))
    f = seq[17]
    assert f.landmarks is None and f.image.shape == (4, 6, 3) and f.image.dtype == np.uint8
    assert_array_equal(f.image[2, 3], [10, 20, 30])
    with pytest.raises(ValueError):
        BackgroundSequence(None, mode="none")


def test_sequence_rejects_mismatched_frames():
    src = _source(2)
    src[1] = (np.zeros((5, 5, 3), np.uint8), FACE[:3])
    seq = BackgroundSequence(src)
    seq[0]
    with pytest.raises(ValueError, match="first was"):
        seq[1]


# ------------------------------------------------------------------ together


def test_insert_face_places_face_on_rotated_background():
    h, w = 60, 80
    theta = 0.1
    R0 = rotation_matrix(theta)
    centre = FACE.mean(axis=0)
    bg_lm = (FACE - centre) @ R0.T + centre + [3, 2]
    bg = striped_frame(h, w)

    seen = {}

    def render_face(shape, hw):
        seen["shape"] = shape
        img = np.zeros(hw + (3,), np.uint8)
        mask = np.zeros(hw, bool)
        x0, y0 = np.floor(shape.min(axis=0)).astype(int)
        x1, y1 = np.ceil(shape.max(axis=0)).astype(int)
        img[y0:y1, x0:x1] = 250
        mask[y0:y1, x0:x1] = True
        return img, mask

    out = insert_face(render_face, FACE, (bg, bg_lm), band=3)
    assert_allclose(seen["shape"], bg_lm, atol=1e-9)  # the face went where the background face is
    cx, cy = bg_lm.mean(axis=0).round().astype(int)
    assert out[cy, cx, 0] == 250
    assert_array_equal(out[0], bg[0])
    plain = insert_face(render_face, FACE, (np.zeros((h, w, 3), np.uint8), None), band=3)
    assert_allclose(seen["shape"], FACE)
    assert plain[36, 40, 0] == 250


def test_blend_weights_follow_the_scipy_distance_transform_on_random_masks():
    """The chamfer distance used for speed is within 2 % of scipy's exact EDT (image border not an edge)."""
    from scipy.ndimage import binary_opening, distance_transform_edt

    rng = np.random.default_rng(0)
    for _ in range(10):
        mask = binary_opening(rng.random((60, 70)) < 0.8, iterations=2)
        mask[:, :3] = True  # touching the image border
        d = distance_transform_edt(mask)
        want = np.clip((d - 1.0) / 10.0, 0.0, 1.0) * mask
        got = blend_weights(mask, band=10)
        # the weight is off by at most 2 % of the distance over the band
        assert np.all(np.abs(got - want) <= 0.02 * np.minimum(d, 11.0) / 10.0 + 1e-6)
        np.testing.assert_array_equal(got == 0, want == 0)  # the same pixels outside / at the edge
        np.testing.assert_array_equal(got[d >= 12] == 1, True)  # full weight past the band
