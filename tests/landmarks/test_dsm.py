"""Tests of the modified DSM tracker (thesis Sec. 4.3) and the facial regions (Table 4.1).

Everything runs on a small SYNTHETIC face sequence drawn here with OpenCV whose
68 landmarks are known exactly (see ``render_face``).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from hierface.errors import LandmarkError, ModelFileError
from hierface.landmarks.dsm import (
    DSMTracker,
    patch_offsets,
    profile_error,
    sample_patches,
    to_gray,
)
from hierface.landmarks.regions import (
    TABLE_4_1,
    Region,
    check_regions,
    combine_regions,
    default_regions,
    with_params,
)

# ============================================================================ synthetic face
# Drawn at 4x resolution and area-downsampled, so landmark positions are sub-pixel
# exact: a hi-res pixel centre X maps to low-res (X + 0.5) / 4 - 0.5. A bright face
# ellipse on a dark background (jaw points on its lower contour), dark brow bars, a
# nose bridge and base, dark eyes (corners and lids), and mid-grey lips around a dark
# inner mouth with opening ``mouth`` in [0, 1], width factor and smile.
SS = 4  # supersampling factor
SIZE = (112, 112)  # (H, W)


def face_landmarks(*, tx: float = 0.0, ty: float = 0.0, mouth: float = 0.5, eye: float = 1.0, width: float = 1.0, smile: float = 0.0) -> np.ndarray:
    """The 68 landmarks (0-based pixel x, y) of the synthetic face."""
    cx, cy = 56.0 + tx, 52.0 + ty
    pts = np.zeros((68, 2))
    # jaw: lower half of the face ellipse, 0 at the left (image) end
    ax, ay = 36.0, 44.0
    t = np.pi - np.arange(17) * np.pi / 16
    pts[0:17] = np.stack([cx + ax * np.cos(t), cy + ay * np.sin(t)], 1)
    # brows: slightly arched bars
    u = np.linspace(-1, 1, 5)
    pts[17:22] = np.stack([cx - 18 + 9 * u, cy - 16 - 2.5 * (1 - u**2)], 1)
    pts[22:27] = np.stack([cx + 18 + 9 * u, cy - 16 - 2.5 * (1 - u**2)], 1)
    # nose: bridge 27-30, base 31-35
    pts[27:31] = np.stack([np.full(4, cx), cy - 8 + np.arange(4) * 5.0], 1)
    v = np.linspace(-1, 1, 5)
    pts[31:36] = np.stack([cx + 7 * v, cy + 12 + 2.0 * (1 - v**2)], 1)
    # eyes: 36 outer corner, 37-38 upper lid, 39 inner corner, 40-41 lower lid
    hw, hh = 7.0, 1.0 + 3.0 * eye
    for base, ex in ((36, cx - 18), (42, cx + 18)):
        ey = cy - 6
        xs = np.array([-1.0, -0.4, 0.4, 1.0, 0.4, -0.4])
        sgn = np.array([0, -1, -1, 0, 1, 1])
        ys = sgn * hh * np.sqrt(np.clip(1 - xs**2, 0, 1))
        if base == 42:  # mirror so 42 is the inner corner on the right eye
            xs = -xs
        pts[base : base + 6] = np.stack([ex + hw * xs, ey + ys], 1)
    # mouth
    pts[48:68] = _mouth(cx, cy, mouth, width, smile)
    return pts


def _mouth_curve(cx, cy, o, w, c, part, u):
    """Points of a mouth contour at positions ``u`` in [-1, 1] (corner to corner).

    part: 'uo' upper outer, 'lo' lower outer, 'ui' upper inner, 'li' lower inner.
    ``o`` opening, ``w`` width factor, ``c`` smile (corners raised by 3c px).
    """
    my = cy + 24
    u = np.asarray(u, dtype=np.float64)
    half = {"uo": 15.0, "lo": 15.0, "ui": 11.0, "li": 11.0}[part] * w
    h = {"uo": -(4.0 + 1.0 * o), "lo": 4.0 + 7.0 * o, "ui": -1.5 * o, "li": 6.0 * o}[part]
    x = cx + half * u
    y = my + h * np.sqrt(np.clip(1 - u**2, 0, 1)) - 3.0 * c * u**2
    return np.stack([x, y], 1)


def _mouth(cx, cy, o, w, c):
    out = np.zeros((20, 2))
    out[0:7] = _mouth_curve(cx, cy, o, w, c, "uo", [-1, -2 / 3, -1 / 3, 0, 1 / 3, 2 / 3, 1])
    out[7:12] = _mouth_curve(cx, cy, o, w, c, "lo", [2 / 3, 1 / 3, 0, -1 / 3, -2 / 3])
    out[12:17] = _mouth_curve(cx, cy, o, w, c, "ui", [-1, -0.5, 0, 0.5, 1])
    out[17:20] = _mouth_curve(cx, cy, o, w, c, "li", [0.5, 0, -0.5])
    return out


def _hi(p: np.ndarray) -> np.ndarray:
    return np.round(((np.asarray(p) + 0.5) * SS - 0.5) * 16).astype(np.int32)  # shift=4 fixed point


def _ellipse_poly(cx, cy, ax, ay, n=180):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + ax * np.cos(t), cy + ay * np.sin(t)], 1)


def _lid(a, b, c, hh, sign, n=40):
    """Dense curve y = ey + sign*hh*sqrt(1-u^2) between corners a and b (x) at ey=c."""
    u = np.linspace(-1, 1, n)
    return np.stack([(a + b) / 2 + (b - a) / 2 * u, c + sign * hh * np.sqrt(1 - u**2)], 1)


def render_face(
    *, tx: float = 0.0, ty: float = 0.0, mouth: float = 0.5, eye: float = 1.0, width: float = 1.0, smile: float = 0.0,
    noise: float = 0.0, seed: int = 0,
) -> np.ndarray:
    """Render the synthetic face as ``(H, W, 3)`` uint8 RGB."""
    H, W = SIZE
    img = np.full((H * SS, W * SS), 50, np.uint8)
    cx, cy = 56.0 + tx, 52.0 + ty
    fill = lambda poly, val: cv2.fillPoly(img, [_hi(poly)], int(val), lineType=cv2.LINE_8, shift=4)  # noqa: E731
    fill(_ellipse_poly(cx, cy, 36.0, 44.0), 200)
    lm = face_landmarks(tx=tx, ty=ty, mouth=mouth, eye=eye, width=width, smile=smile)
    # brows as thick polylines
    for sl in (slice(17, 22), slice(22, 27)):
        top = lm[sl] + [0, -1.5]
        bot = lm[sl][::-1] + [0, 1.5]
        fill(np.vstack([top, bot]), 70)
    # nose bridge (thin dark strip) and base
    b = lm[27:31]
    fill(np.array([b[0] + [-1, 0], b[0] + [1, 0], b[-1] + [1, 0], b[-1] + [-1, 0]]), 150)
    base = lm[31:36]
    fill(np.vstack([base + [0, -1.0], base[::-1] + [0, 1.5]]), 90)
    # eyes: dark almond between the lids
    hh = 1.0 + 3.0 * eye
    for s, e in ((36, 39), (45, 42)):
        xa, xb, ey = lm[s, 0], lm[e, 0], lm[s, 1]
        poly = np.vstack([_lid(xa, xb, ey, hh, -1), _lid(xa, xb, ey, hh, 1)[::-1]])
        fill(poly, 30)
    # lips and inner mouth
    u = np.linspace(-1, 1, 60)
    mc = lambda part: _mouth_curve(cx, cy, mouth, width, smile, part, u)  # noqa: E731
    fill(np.vstack([mc("uo"), mc("lo")[::-1]]), 120)
    if mouth > 0.01:
        fill(np.vstack([mc("ui"), mc("li")[::-1]]), 15)
    line = mc("ui")
    fill(np.vstack([line + [0, -0.4], line[::-1] + [0, 0.4]]), 60)
    small = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA).astype(np.float32)
    small = cv2.GaussianBlur(small, (0, 0), 0.8)
    if noise > 0:
        small += np.random.default_rng(seed).normal(0, noise, small.shape).astype(np.float32)
    g = np.clip(np.round(small), 0, 255).astype(np.uint8)
    return np.repeat(g[:, :, None], 3, axis=2)


def sequence(n: int, *, seed: int = 0, noise: float = 2.0) -> tuple[list[np.ndarray], np.ndarray]:
    """``n`` frames: the face drifts a few pixels and the mouth opens and closes."""
    frames, lms = [], []
    for t in range(n):
        p = dict(
            tx=3.0 * np.sin(2 * np.pi * t / 17),
            ty=2.0 * np.cos(2 * np.pi * t / 13),
            mouth=0.5 + 0.5 * np.sin(2 * np.pi * t / 9),
            eye=0.75 + 0.25 * np.cos(2 * np.pi * t / 11),
        )
        frames.append(render_face(**p, noise=noise, seed=seed + t))
        lms.append(face_landmarks(**{k: p[k] for k in ("tx", "ty", "mouth", "eye")}))
    return frames, np.asarray(lms, dtype=np.float32)


MOUTH = list(range(48, 68))


def small_tracker(**kw) -> DSMTracker:
    """Default six regions with small patches, for speed."""
    kw.setdefault("r", 7)
    kw.setdefault("k", 2)
    return DSMTracker(**kw)


@pytest.fixture(scope="module")
def seq():
    return sequence(24)


@pytest.fixture(scope="module")
def trained(seq):
    frames, lms = seq
    train = list(range(0, 24, 3))
    return small_tracker().fit([frames[i] for i in train], lms[train]), train


# ============================================================================ E (eq. 4.16)


def test_profile_error_hand_computed():
    # P_p = first axis, p_bar = (1, 1, 1); p - p_bar = (1, 2, 3):
    # (p - p_bar)^T (p - p_bar) = 14, b = P_p^T (p - p_bar) = 1  ->  E = 14 - 1 = 13
    assert profile_error(np.array([2.0, 3.0, 4.0]), np.ones(3), np.array([[1.0, 0.0, 0.0]])) == pytest.approx(13.0)
    # a rotated orthonormal 2-D basis: E is the squared distance from the plane
    c = np.array([[1.0, 1.0, 0.0], [1.0, -1.0, 0.0]]) / np.sqrt(2)
    assert profile_error(np.array([5.0, -2.0, 3.0]), np.zeros(3), c) == pytest.approx(9.0)
    # a vector inside the model subspace has E = 0
    assert profile_error(np.array([4.0, 2.0, 0.0]), np.zeros(3), c) == pytest.approx(0.0, abs=1e-12)


def test_patch_offsets_raster_order():
    off = patch_offsets(3)
    assert_array_equal(off, [[-1, -1], [0, -1], [1, -1], [-1, 0], [0, 0], [1, 0], [-1, 1], [0, 1], [1, 1]])
    assert_array_equal(np.unique(patch_offsets(5, 2)[:, 0]), [-2, 0, 2])
    assert patch_offsets(31, 2).shape == (16 * 16, 2)
    assert_array_equal(np.unique(patch_offsets(4)[:, 1]), [-1.5, -0.5, 0.5, 1.5])


def test_sample_patches_bilinear():
    rng = np.random.default_rng(1)
    img = rng.random((20, 30)).astype(np.float32)
    off = patch_offsets(3)
    # integer positions: exact pixel values, raster-scanned per landmark
    pts = np.array([[5.0, 4.0], [10.0, 12.0]])
    got = sample_patches(img, pts, off)
    want = np.concatenate([img[y - 1 : y + 2, x - 1 : x + 2].ravel() for x, y in pts.astype(int)])
    assert_allclose(got, want, rtol=0, atol=1e-6)
    # a 90-degree rotation turns the patch: sample (i, j) moves to (x - oy, y + ox)
    R = np.array([[0.0, -1.0], [1.0, 0.0]])
    got_r = sample_patches(img, pts[:1], off, R)
    want_r = [img[4 + ox, 5 - oy] for ox, oy in off.astype(int)]
    assert_allclose(got_r, want_r, atol=1e-6)
    # fractional positions: bilinear (OpenCV's 1/32-px weights -> small tolerance)
    smooth = np.add.outer(np.arange(20.0), 2 * np.arange(30.0)).astype(np.float32)  # y + 2x, linear
    q = np.array([[7.3, 8.6]])
    got_f = sample_patches(smooth, q, off)
    want_f = (q[0, 1] + off[:, 1]) + 2 * (q[0, 0] + off[:, 0])
    assert_allclose(got_f, want_f, atol=0.1)


def test_error_of_tracker_matches_hand_computation(trained, seq):
    tracker, _ = trained
    frames, lms = seq
    rm = tracker.models_["mouth"]
    gray = to_gray(frames[5])
    z = rm.z_from_shape(lms[5, MOUTH].astype(np.float64), tracker.k_sd)
    pts, A = rm.points(z, tracker.k_sd)
    # by hand: bilinear sampling of every patch pixel, raster order, then (4.16)/(4.17)
    off = patch_offsets(7) @ A.T
    p = []
    for q in pts:
        for o in off:
            x, y = q + o
            x0, y0 = int(np.floor(x)), int(np.floor(y))
            fx, fy = x - x0, y - y0
            p.append(
                (1 - fy) * ((1 - fx) * gray[y0, x0] + fx * gray[y0, x0 + 1])
                + fy * ((1 - fx) * gray[y0 + 1, x0] + fx * gray[y0 + 1, x0 + 1])
            )
    d = np.array(p) - rm.profile.mean_
    b_im = rm.profile.components_ @ d
    e_hand = d @ d - b_im @ b_im
    e = rm.error(gray, z, tracker.k_sd, tracker.normalize)
    assert e >= 0
    assert e == pytest.approx(e_hand, rel=0.05, abs=1e-3)
    # a badly placed model (4 px off) must cost more than the true position
    z_off = z.copy()
    z_off[rm.nb] += 4.0
    assert rm.error(gray, z_off, tracker.k_sd, tracker.normalize) > 3 * e


# ============================================================================ tracking


def test_tracks_synthetic_sequence(trained, seq):
    tracker, train = trained
    frames, lms = seq
    out = [lm for lm, _ in tracker.track(frames[1:14], init=lms[0])]
    out = np.array(out)
    assert out.shape == (13, 68, 2) and out.dtype == np.float32
    err = np.linalg.norm(out - lms[1:14], axis=-1)  # (13, 68)
    held_out = [i - 1 for i in range(1, 14) if i not in train]
    assert err[held_out].mean() < 0.5
    assert err[held_out].mean(axis=1).max() < 1.5
    # the errors reported per region are E values (non-negative, one per region)
    _, errs = tracker.track_frame(frames[4], previous=lms[3])
    assert set(errs) == {r.name for r in default_regions()}
    assert all(e >= 0 for e in errs.values())


def _varied_mouths(n: int, seed: int):
    rng = np.random.default_rng(seed)
    params = [
        dict(mouth=rng.uniform(0, 1), width=rng.uniform(0.75, 1.15), smile=rng.uniform(-1, 1),
             tx=rng.uniform(-2, 2), ty=rng.uniform(-2, 2))
        for _ in range(n)
    ]
    frames = [render_face(**p, noise=2.0, seed=i) for i, p in enumerate(params)]
    return frames, np.array([face_landmarks(**p) for p in params])


def test_multi_start_beats_single_start_on_large_jump():
    """Thesis Figs 4.9/4.10: a wide open mouth in one frame, a closed one in the next."""
    frames, lms = _varied_mouths(12, seed=0)
    tracker = DSMTracker(r=5, k=4).fit(frames, lms)
    assert tracker.models_["mouth"].nb >= 3  # opening, width and smile are all modelled
    jumps = [
        ((1.0, 0.75, -1.0), (0.0, 1.15, 1.0)),
        ((1.0, 1.15, 1.0), (0.0, 0.75, -1.0)),
        ((0.0, 0.75, -1.0), (1.0, 1.15, 1.0)),
        ((0.0, 1.15, 1.0), (1.0, 0.75, -1.0)),
    ]
    single, multi = [], []
    for a, b in jumps:
        prev = face_landmarks(mouth=a[0], width=a[1], smile=a[2])[MOUTH]
        img = render_face(mouth=b[0], width=b[1], smile=b[2], noise=2.0, seed=9)
        true = face_landmarks(mouth=b[0], width=b[1], smile=b[2])[MOUTH]
        p1, e1 = tracker.track_region("mouth", img, previous=prev, multi_start=False)
        p2, e2 = tracker.track_region("mouth", img, previous=prev, multi_start=True)
        assert e2 <= e1 + 1e-12  # the previous-frame start is one of the multi-starts
        single.append(np.linalg.norm(p1 - true, axis=1).mean())
        multi.append(np.linalg.norm(p2 - true, axis=1).mean())
    assert max(multi) < 0.5
    assert max(single) > 3.0  # single-start DSM gets stuck on at least one jump
    assert np.mean(single) > 2 * np.mean(multi)


def test_hint_rescues_a_lost_track(trained, seq):
    tracker, _ = trained
    frames, lms = seq
    far = lms[10] + np.array([12.0, -9.0], dtype=np.float32)  # previous solution far off
    lost, _ = tracker.track_frame(frames[10], previous=far)
    found, _ = tracker.track_frame(frames[10], previous=far, hint=lms[10] + 0.8)
    err_lost = np.linalg.norm(lost - lms[10], axis=1).mean()
    err_found = np.linalg.norm(found - lms[10], axis=1).mean()
    assert err_found < 0.5
    assert err_lost > 3.0


def test_bootstrap_from_few_seed_frames():
    frames, lms = sequence(16, seed=3)
    seeds = {0: lms[0], 5: lms[5], 11: lms[11]}
    calls = []
    tracker = small_tracker()
    out = tracker.bootstrap(frames, seeds, batch_size=4, growth=2.0, progress=lambda d, n: calls.append((d, n)))
    assert out.shape == (16, 68, 2) and out.dtype == np.float32
    for f, lm in seeds.items():
        assert_allclose(out[f], lm)
    err = np.linalg.norm(out - lms, axis=-1).mean(axis=1)
    assert err.mean() < 0.5 and err.max() < 1.5
    assert calls[-1] == (16, 16) and len(calls) == 13
    assert tracker.n_train_ == 16  # left fitted on everything
    with pytest.raises(LandmarkError, match="at least 2"):
        small_tracker().bootstrap(frames, {0: lms[0]})
    with pytest.raises(LandmarkError, match="outside"):
        small_tracker().bootstrap(frames, {0: lms[0], 40: lms[1]})


def test_bootstrap_batch_order():
    labelled = np.zeros(10, dtype=bool)
    labelled[[2, 7]] = True
    t = DSMTracker()
    # nearest-in-time first, earlier frame first on ties
    assert t._next_batch(labelled, 4) == [1, 3, 6, 8]
    assert t._next_batch(labelled, 100) == [1, 3, 6, 8, 0, 4, 5, 9]
    assert t._nearest_labelled(labelled, 5) == 7 and t._nearest_labelled(labelled, 4) == 2


def test_k_means_starts_are_training_shapes_and_seeded(seq):
    frames, lms = seq
    a = small_tracker(k=3, seed=4).fit(frames[:10], lms[:10])
    b = small_tracker(k=3, seed=4).fit(frames[:10], lms[:10])
    rm = a.models_["mouth"]
    assert rm.starts.shape == (3, rm.nb)
    assert_array_equal(rm.starts, b.models_["mouth"].starts)
    bs, _ = rm.pdm.encode_many(lms[:10, MOUTH].astype(np.float64))
    z = bs / rm.shape_sd
    for s in rm.starts:  # every start is one of the training shapes
        assert np.min(np.abs(z - s).max(axis=1)) < 1e-9


def test_save_load_roundtrip(trained, seq, tmp_path):
    tracker, _ = trained
    frames, lms = seq
    tracker.save(tmp_path / "dsm")
    loaded = DSMTracker.load(tmp_path / "dsm")
    again = DSMTracker.from_arrays(tracker.to_arrays())
    a, ea = tracker.track_frame(frames[7], previous=lms[6])
    b, eb = loaded.track_frame(frames[7], previous=lms[6])
    c, _ = again.track_frame(frames[7], previous=lms[6])
    assert_array_equal(a, b)
    assert_array_equal(a, c)
    assert ea == eb
    assert [r.r for r in loaded.regions_] == [7] * 6
    arrays = tracker.to_arrays()
    assert all(v.dtype != object for v in arrays.values())
    del arrays["mouth.starts"]
    with pytest.raises(ModelFileError, match="mouth.starts"):
        DSMTracker.from_arrays(arrays)
    with pytest.raises(ModelFileError):
        DSMTracker.load(tmp_path / "nothing")


def test_user_errors(seq):
    frames, lms = seq
    with pytest.raises(LandmarkError, match="not trained"):
        DSMTracker().track_frame(frames[0], previous=lms[0])
    with pytest.raises(LandmarkError, match="at least 2"):
        small_tracker().fit(frames[:1], lms[:1])
    with pytest.raises(LandmarkError, match="2 training images but 3"):
        small_tracker().fit(frames[:2], lms[:3])
    with pytest.raises(LandmarkError, match="shape"):
        small_tracker().fit(frames[:3], lms[:3, :60])
    bad = lms[:3].copy()
    bad[1, 5, 0] = np.nan
    with pytest.raises(LandmarkError, match="NaN"):
        small_tracker().fit(frames[:3], bad)
    with pytest.raises(LandmarkError, match="image has shape"):
        to_gray(np.zeros((4, 4, 4), np.uint8))


def test_to_gray():
    rgb = np.zeros((2, 2, 3), np.uint8)
    rgb[0, 0] = (255, 255, 255)
    rgb[1, 1] = (255, 0, 0)
    g = to_gray(rgb)
    assert g.dtype == np.float32 and g.shape == (2, 2)
    assert_allclose(g, [[1.0, 0.0], [0.0, 0.299]], atol=0.005)
    assert_allclose(to_gray(np.full((2, 2), 51, np.uint8)), 0.2)


# ============================================================================ regions


def test_default_regions_cover_all_points_with_table_4_1_m2():
    regs = default_regions()
    check_regions(regs)
    by = {r.name: r for r in regs}
    assert list(by) == ["mouth", "eyes", "nose", "jaw", "left_eye", "right_eye"]
    assert (by["mouth"].r, by["mouth"].k) == (31, 4)
    assert (by["nose"].r, by["nose"].k) == (21, 1)
    assert {(r.r, r.k) for r in default_regions("M1")} == set(TABLE_4_1["M1"].values())
    covered = sorted(set().union(*(r.indices for r in regs)))
    assert covered == list(range(68))
    # the ear-side jaw points are shared between the jaw and the eye-corner region
    assert {0, 16} <= set(by["jaw"].indices) & set(by["eyes"].indices)
    assert not any(r.scale for r in regs)


def test_with_params_overrides():
    regs = with_params(default_regions(), r={"mouth": 11}, k=2)
    by = {r.name: r for r in regs}
    assert by["mouth"].r == 11 and by["jaw"].r == 21
    assert all(r.k == 2 for r in regs)
    with pytest.raises(ValueError, match="unknown region"):
        with_params(default_regions(), r={"chin": 5})


def test_check_regions_rejects_gaps_and_duplicates():
    with pytest.raises(ValueError, match="belong to no region"):
        check_regions([Region("a", tuple(range(60)), 5, 1)])
    with pytest.raises(ValueError, match="unique"):
        check_regions([Region("a", tuple(range(68)), 5, 1), Region("a", (0, 1, 2), 5, 1)])
    with pytest.raises(ValueError):
        Region("bad", (0, 1, 70), 5, 1)


def test_combine_regions_mean_and_precedence():
    regs = [Region("a", (0, 1, 2), 3, 1), Region("b", (2, 3, 4), 3, 1)]
    est = {"a": np.array([[0.0, 0], [1, 1], [2, 2]]), "b": np.array([[4.0, 6], [3, 3], [4, 4]])}
    m = combine_regions(est, regs, n_points=5)
    assert_allclose(m, [[0, 0], [1, 1], [3, 4], [3, 3], [4, 4]])
    p = combine_regions(est, regs, mode="precedence", n_points=5)
    assert_allclose(p[2], [2, 2])
    q = combine_regions(est, regs[::-1], mode="precedence", n_points=5)
    assert_allclose(q[2], [4, 6])
    assert np.isnan(combine_regions(est, regs, n_points=6)[5]).all()
