"""The streaming renderer (Sec. 9.4) and ``hierface reconstruct``."""

from __future__ import annotations

import argparse
import json
import shutil

import av
import numpy as np
import pytest
from scipy.spatial import Delaunay

from hierface.errors import CorpusError, HierfaceError
from hierface.models.warp import PiecewiseAffineWarp
from hierface.render.background import BackgroundSequence, warp_background
from hierface.render.reconstruct import Reconstructor
from hierface.render.renderer import RenderedFrame, Renderer, TriangleRemap, render_frames, render_stream, render_video
from tests.render.test_reconstruct import small_model_dir


@pytest.fixture(scope="session")
def model_dir(grid_clips, tmp_path_factory):
    return small_model_dir(grid_clips, tmp_path_factory.getbasetemp())


@pytest.fixture(scope="session")
def model1(model_dir):
    from hierface.hierarchy.model import HierarchicalModel

    return HierarchicalModel.load(model_dir)


def _tracks(model, n, start=0):
    return {k: model.params(k)["c"][start:start + n] for k in model.node_names if k != model.spec.root.name}


# ------------------------------------------------------------------ the fast warp agrees with the reference ones


def test_triangle_remap_matches_piecewise_affine_render():
    rng = np.random.default_rng(0)
    ref = np.array([[2, 2], [30, 3], [28, 25], [3, 27], [15, 14]], dtype=float)
    warp = PiecewiseAffineWarp(ref, frame_shape=(30, 34))
    yy, xx = np.mgrid[0:30, 0:34]
    img = np.stack([100 + 60 * np.sin(xx / 4.0 + c) * np.cos(yy / 5.0) for c in range(3)], axis=-1).astype(np.float32)
    target = ref * 1.4 + [5, 3] + rng.normal(0, 1.0, ref.shape)
    want, wmask = warp.render(img, target, (50, 60))
    patch, mask, (x0, y0, x1, y1) = TriangleRemap(ref, warp.triangles).warp(img, target, (50, 60))
    got = np.zeros_like(want)
    gmask = np.zeros_like(wmask)
    got[y0:y1, x0:x1][mask] = patch[mask]
    gmask[y0:y1, x0:x1] = mask
    both = wmask & gmask
    assert both.sum() > 0.95 * wmask.sum()
    assert (gmask ^ wmask).sum() < 0.1 * wmask.sum()  # only edge pixels differ in coverage
    # cv2.remap interpolates at 1/32 pixel: the error is at most ~|gradient| / 32 (here < 1 grey level)
    np.testing.assert_allclose(got[both], want[both], atol=1.0)
    assert np.abs(got[both] - want[both]).mean() < 0.2


def test_background_warp_matches_reference(model1):
    from hierface.corpus.store import Corpus

    corpus = Corpus(model1.manifest["corpus"]["path"])
    f = 10
    img, lm = corpus.frame(f), corpus.landmarks[f].astype(np.float64)
    new = lm.copy()
    new[17:27, 1] += 4.0  # lowered eyebrows
    want = warp_background(img, lm, new).astype(float)
    r = Renderer(model1, fps=25)
    got = r._warp_background(img, lm, new, 0).astype(float)
    assert np.abs(got - want).mean() < 0.2
    assert np.abs(got - img).max() > 20  # it did warp
    # a shape equal to the background's own landmarks leaves the frame as it is (and uint8, like a warp)
    same = r._warp_background(img, lm, lm.copy(), 0)
    assert same.dtype == np.uint8
    np.testing.assert_array_equal(same, img)
    # brows raised past the ring's inner half: anchored at the frame edge, on the same frame index
    # (its triangulation and remap are kept apart from the ringed ones), then ringed again
    far = lm.copy()
    far[17:27, 1] -= 30.0
    want_far = warp_background(img, lm, far, margin=None).astype(float)
    assert np.abs(r._warp_background(img, lm, far, 0).astype(float) - want_far).mean() < 0.2
    assert np.abs(r._warp_background(img, lm, new, 0).astype(float) - want).mean() < 0.2
    with pytest.raises(HierfaceError, match="background_margin"):
        Renderer(model1, fps=25, background_margin=0)


# ------------------------------------------------------------------ blending


def test_border_blend_is_used(model1):
    rec = Reconstructor(model1, unsharp=False)
    r = rec.frame({})
    plain = np.zeros((288, 360, 3), np.uint8)
    plain[:] = (255, 0, 255)
    hard = Renderer(model1, reconstructor=rec, band=0, fps=25).composite(r, plain, None)
    soft = Renderer(model1, reconstructor=rec, band=10, fps=25).composite(r, plain, None)
    from scipy.ndimage import distance_transform_edt

    d = distance_transform_edt(hard.mask)
    edge = hard.mask & (d <= 1.0)
    deep = hard.mask & (d > 11.5)  # (the band distance is a chamfer, within 2 % of d)
    band = hard.mask & (d > 3) & (d < 8)
    np.testing.assert_array_equal(soft.image[edge], plain[edge])  # weight 0 at the mask edge
    np.testing.assert_array_equal(soft.image[deep], hard.image[deep])  # untouched 10 px in
    diff = np.abs(soft.image[band].astype(int) - hard.image[band].astype(int)).sum(axis=1)
    assert np.mean(diff > 0) > 0.9  # blended in between
    np.testing.assert_array_equal(soft.image[~hard.mask], plain[~hard.mask])


# ------------------------------------------------------------------ frames, rates, video


@pytest.mark.parametrize("fps", [25, 50])
def test_render_frames_count_and_size(model1, fps):
    frames = list(render_frames(model1, _tracks(model1, 12), rate=25, fps=fps, background="corpus"))
    assert len(frames) == 12 * fps // 25
    assert all(f.shape == (288, 360, 3) and f.dtype == np.uint8 for f in frames)
    none = list(render_frames(model1, _tracks(model1, 6), rate=25, fps=fps, background="none"))
    assert len(none) == 6 * fps // 25 and none[0].shape == (288, 360, 3)
    assert (none[0][0, 0] == 0).all()  # plain background


def test_render_frames_is_lazy_and_loops_the_background(model1):
    from hierface.corpus.store import Corpus

    corpus = Corpus(model1.manifest["corpus"]["path"])
    short = [(corpus.frame(i), corpus.landmarks[i]) for i in range(3)]
    seq = BackgroundSequence(short, mode="pingpong")
    gen = render_stream(model1, _tracks(model1, 8), rate=25, fps=25, background=seq)
    first = next(gen)
    assert first.background_index == 0
    rest = [f.background_index for f in gen]
    assert rest == [1, 2, 1, 0, 1, 2, 1]
    # stopping early stops the thread that reads ahead (the reconstruction)
    import threading
    import time

    gen = render_stream(model1, _tracks(model1, 40), rate=25, fps=25, background=seq)
    next(gen)
    gen.close()
    deadline = time.monotonic() + 5.0
    while any(t.name.startswith("hierface-") for t in threading.enumerate()) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not [t.name for t in threading.enumerate() if t.name.startswith("hierface-")]


def test_render_video_writes_playable_mp4_with_audio(model1, tmp_path):
    from hierface.corpus.store import Corpus

    corpus = Corpus(model1.manifest["corpus"]["path"])
    n = 20
    audio = corpus.audio[: int(n / 25 * corpus.audio_sample_rate)]
    out = tmp_path / "anim.mp4"
    info = render_video(model1, _tracks(model1, n), out, rate=25, fps=50, audio=audio,
                        audio_rate=corpus.audio_sample_rate, progress=False)
    assert info["n_frames"] == 40 and info["size"] == (360, 288)
    with av.open(str(out)) as c:
        kinds = sorted(s.type for s in c.streams)
        assert kinds == ["audio", "video"]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 40 and frames[0].shape == (288, 360, 3)


def test_track_errors(model1):
    with pytest.raises(HierfaceError, match="different lengths"):
        list(render_frames(model1, {"mouth": model1.params("mouth")["c"][:5],
                                    "left_eye": model1.params("left_eye")["c"][:6]}, rate=25, fps=25))
    with pytest.raises(HierfaceError, match="must be"):
        list(render_frames(model1, {"mouth": np.zeros((5, 3))}, rate=25, fps=25))


# ------------------------------------------------------------------ the command


def _parse(argv):
    from hierface.commands import reconstruct_cmd

    p = argparse.ArgumentParser()
    p.add_argument("-q", "--quiet", action="store_true")
    reconstruct_cmd.register(p.add_subparsers())
    return p.parse_args(argv)


def test_reconstruct_command(model_dir, model1, tmp_path, capsys):
    from hierface.corpus.store import Corpus

    name = Corpus(model1.manifest["corpus"]["path"]).observations[0].name
    out = tmp_path / "rec.mp4"
    args = _parse(["-q", "reconstruct", str(model_dir), "--observation", name, "--out", str(out), "--compare",
                   "--json"])
    assert args.func(args) == 0
    res = json.loads(capsys.readouterr().out)
    assert 20 < res["psnr_db"] < 60
    assert res["luminance_rms"] < 12.0
    with av.open(str(out)) as c:
        assert c.streams.video[0].codec_context.width == 720
        assert len(c.streams.audio) == 1
    with pytest.raises(CorpusError, match="no observation"):
        a = _parse(["-q", "reconstruct", str(model_dir), "--observation", "nope", "--out", str(out)])
        a.func(a)


def test_reconstruct_command_without_corpus(model_dir, tmp_path):
    moved = tmp_path / "model"
    shutil.copytree(model_dir, moved)
    m = json.loads((moved / "manifest.json").read_text())
    m["corpus"]["path"] = str(tmp_path / "gone")
    (moved / "manifest.json").write_text(json.dumps(m))
    a = _parse(["-q", "reconstruct", str(moved), "--observation", "x", "--out", str(tmp_path / "o.mp4")])
    with pytest.raises(CorpusError, match="not there any more"):
        a.func(a)


def test_coarse_background_maps_are_exact_for_an_affine_warp(model1):
    """cv2.resize's half-pixel grid is accounted for: an affine warp is interpolated exactly, edges included."""
    rng = np.random.default_rng(7)
    h, w = 288, 360
    src = np.vstack([[[-40, -40], [w + 40, -40], [w + 40, h + 40], [-40, h + 40]], rng.uniform([20, 20], [w - 20, h - 20], (15, 2))])
    A = np.array([[1.01, 0.02], [-0.015, 0.99]])
    tgt = src @ A.T + [1.5, -2.25]
    remap = TriangleRemap(src, Delaunay(src).simplices)
    full, inside, _ = remap.maps(tgt, (h, w), bbox=(0, 0, w, h), identity_outside=True)
    assert inside.all()
    for step in (2, 3, 4):
        coarse, bbox = Renderer(model1, fps=25, background_step=step)._coarse_maps(remap, tgt, (h, w))
        assert bbox == (0, 0, w, h)
        np.testing.assert_allclose(coarse, full, atol=2e-3, err_msg=f"step {step}")


def test_coarse_background_maps_match_full_resolution(model1):
    from hierface.corpus.store import Corpus

    corpus = Corpus(model1.manifest["corpus"]["path"])
    img, lm = corpus.frame(30), corpus.landmarks[30].astype(np.float64)
    new = lm.copy()
    new[17:27, 1] += 3.0
    new[48:68] += [1.0, 2.0]
    full = Renderer(model1, fps=25, background_step=1)._warp_background(img, lm, new, 0).astype(float)
    coarse = Renderer(model1, fps=25, background_step=2)._warp_background(img, lm, new, 0).astype(float)
    assert np.abs(full - img).max() > 10
    assert np.abs(coarse - full).mean() < 0.3
    assert np.percentile(np.abs(coarse - full), 99) < 8


def test_face_is_painted_into_its_box_as_the_reference_warp(model1):
    rec = Reconstructor(model1)
    r = Renderer(model1, reconstructor=rec, fps=25)
    frame = rec.frame({})
    shape = frame.shape + np.array([30.0, 20.0])  # somewhere in a 288 x 360 frame
    want, want_mask = rec.root.warp.render(rec.reference_image(frame.texture), shape, (288, 360))
    x0, y0, x1, y1 = r.face_warp.bbox(shape, (288, 360))
    box = np.full((y1 - y0 + 6, x1 - x0 + 6, 3), -7.0, dtype=np.float32)  # 3 px of margin around the face
    covered = np.zeros(box.shape[:2], dtype=np.uint8)
    r._paint_face(frame.texture, shape, x0 - 3, y0 - 3, box, covered)
    sl = (slice(y0 - 3, y1 + 3), slice(x0 - 3, x1 + 3))
    np.testing.assert_array_equal(covered.view(bool), want_mask[sl])
    m = covered.view(bool)
    np.testing.assert_allclose(box[m], want[sl][m], atol=1e-3)
    assert np.all(box[~m] == -7.0)  # the rest of the box is left alone
    with pytest.raises(Exception, match="texture must be"):
        r._paint_face(frame.texture[:10], shape, x0, y0, box, covered)
    with pytest.raises(Exception, match="C-contiguous"):
        r._paint_face(frame.texture, shape, x0, y0, box[:, ::2], covered[:, ::2])


# ------------------------------------------------------------------ the compositing's fast paths = the checked ones


def _rigid_case(rng, n_lm, n_extra):
    """Background landmarks and a synthetic shape (landmarks + extra points) that is a noisy rigid move of them."""
    lm = rng.uniform([80, 60], [280, 230], (n_lm, 2))
    theta = rng.uniform(-0.3, 0.3)
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    shape = np.vstack([lm, rng.uniform([80, 60], [280, 230], (n_extra, 2))]) @ R.T + rng.uniform(-20, 20, 2)
    return lm, shape + rng.normal(0, 1.5, shape.shape)


@pytest.mark.parametrize("points", [None, [36, 39, 42, 45, 30, 33]])
def test_fast_alignment_equals_align_to_background(model1, points):
    from hierface.render.background import align_to_background, apply_rigid

    rng = np.random.default_rng(21)
    r = Renderer(model1, fps=25, align_points=points)
    n_lm = r.n_lm
    for k in range(20):
        lm, shape = _rigid_case(rng, n_lm, 4)
        data = r._frame_data(k, np.ascontiguousarray(lm), (288, 360))
        want = apply_rigid(shape, *align_to_background(shape[:n_lm], lm, points=points))
        np.testing.assert_array_equal(r._aligned(shape, data), want)  # bit for bit
    # what the checked path rejects still goes there (and raises as before)
    bad = shape.copy()
    bad[n_lm + 1, 0] = np.nan
    assert r._aligned(bad, data) is None

    class Rec:
        shape = bad

    with pytest.raises(ValueError, match="NaN"):
        r._face_shape(Rec, lm, data=data)
    assert r._aligned(shape.astype(np.float32), data) is None
    with pytest.raises(ValueError, match="at least two"):
        Renderer(model1, fps=25, align_points=[3]).composite(Rec, np.zeros((288, 360, 3), np.uint8), lm)


def test_lazy_mask_is_the_face_coverage(model1):
    import copy
    import dataclasses
    import pickle

    from hierface.corpus.store import Corpus

    corpus = Corpus(model1.manifest["corpus"]["path"])
    rec = Reconstructor(model1)
    r = Renderer(model1, reconstructor=rec, fps=25)
    frame = r.composite(rec.frame({}), corpus.frame(5), corpus.landmarks[5], index=5)
    h, w = frame.image.shape[:2]
    # the face's pixels by the warp's own rule (the paint kernel's), in the full frame
    _, inside, (x0, y0, x1, y1) = r.face_warp.maps(frame.shape, (h, w))
    want = np.zeros((h, w), dtype=bool)
    want[y0:y1, x0:x1] = inside
    assert want.sum() > 5000
    clone = copy.copy(frame)
    unpickled = pickle.loads(pickle.dumps(frame))
    assert "mask" not in vars(frame)  # not built yet
    np.testing.assert_array_equal(frame.mask, want)
    assert frame.mask is frame.mask and frame.mask.dtype == bool
    np.testing.assert_array_equal(clone.mask, want)
    np.testing.assert_array_equal(unpickled.mask, want)
    np.testing.assert_array_equal(dataclasses.replace(frame, background_index=3).mask, want)
    assert "mask=" in repr(frame)
    assert not hasattr(frame, "no_such_attribute")
    plain = RenderedFrame(frame.image, want, frame.shape, frame.reconstruction, 5)  # the public constructor
    assert plain.mask is want


def test_background_warp_fast_path_equals_the_generic_maps(model1):
    """The kept anchor box, grid points and identity grid give the maps of the plain computation, bit for bit."""
    import cv2

    from hierface.corpus.store import Corpus

    corpus = Corpus(model1.manifest["corpus"]["path"])
    rng = np.random.default_rng(22)
    for step in (1, 2, 3):
        r = Renderer(model1, fps=25, background_step=step)
        for f in (3, 40):
            img, lm = corpus.frame(f), corpus.landmarks[f].astype(np.float64)
            for shift in (2.0, 40.0):  # inside the ring, and out of it (anchored at the frame edge)
                new = lm + rng.normal(0, 1.0, lm.shape) + [shift, 0.0]
                got = r._warp_background(img, lm, new, f)
                data = r._frame_data(f, lm, img.shape[:2])
                warp = data.warps[shift < 10]
                tgt = np.vstack([new, warp.anchors])
                if step > 1:
                    maps, (x0, y0, x1, y1) = r._coarse_maps(warp.remap, tgt, img.shape[:2])
                else:
                    maps, _, (x0, y0, x1, y1) = warp.remap.maps(tgt, img.shape[:2], identity_outside=True)
                want = img.copy()
                want[y0:y1, x0:x1] = cv2.remap(img, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                np.testing.assert_array_equal(got, want)
    with pytest.raises(HierfaceError, match="new landmarks"):
        r._warp_background(img, lm, new[:10], 3)


def test_kept_background_frame_data_follows_new_landmarks(model1):
    """A frame index whose landmarks change (another sequence) is warped as by a fresh renderer."""
    from hierface.corpus.store import Corpus

    corpus = Corpus(model1.manifest["corpus"]["path"])
    r = Renderer(model1, fps=25)
    img, lm = corpus.frame(8), corpus.landmarks[8].astype(np.float64)
    img2, lm2 = corpus.frame(30), corpus.landmarks[30].astype(np.float64)
    new = lm + [1.5, -1.0]
    new2 = lm2 + [-1.0, 2.0]
    r._warp_background(img, lm, new, 0)
    got = r._warp_background(img2, lm2, new2, 0)  # same index, other landmarks
    np.testing.assert_array_equal(got, Renderer(model1, fps=25)._warp_background(img2, lm2, new2, 0))
    np.testing.assert_array_equal(r._frame_data(0, lm2, img2.shape[:2]).landmarks, lm2)


def test_triangle_remap_bbox_fast_path_equals_numpy():
    rng = np.random.default_rng(23)
    src = rng.uniform(0, 100, (30, 2))
    remap = TriangleRemap(src, Delaunay(src).simplices)
    assert remap._every_point
    for _ in range(20):
        tgt = src * rng.uniform(0.5, 4.0) + rng.uniform(-60, 60, 2)
        used = tgt[np.unique(remap.triangles)]
        lo, hi = np.floor(used.min(axis=0)).astype(int), np.ceil(used.max(axis=0)).astype(int) + 1
        want = (max(lo[0], 0), max(lo[1], 0), min(hi[0], 200), min(hi[1], 150))
        assert remap.bbox(tgt, (150, 200)) == want
        assert remap.bbox(tgt, (150, 200), triangles=remap.triangles) == want  # (the numpy path)
    part = TriangleRemap(src, Delaunay(src).simplices[:3])  # not every point a corner: the numpy path
    assert not part._every_point
    tgt = src + 5.0
    used = tgt[np.unique(part.triangles)]
    assert part.bbox(tgt, (150, 200))[:2] == tuple(np.floor(used.min(axis=0)).astype(int))


def test_warm_up_and_reuse_leave_the_frames_unchanged(model1):
    """A renderer warmed up, or used before, renders what a new one does (real GRID frames and model1)."""
    from hierface.render.renderer import make_renderer

    tracks = _tracks(model1, 20, start=30)

    def render(renderer):
        return np.stack(list(render_frames(model1, tracks, rate=25, fps=25, renderer=renderer)))

    fresh = render(make_renderer(model1, fps=25, background="corpus", background_mode="pingpong"))
    warmed = make_renderer(model1, fps=25, background="corpus", background_mode="pingpong")
    warmed.warm_up()
    assert warmed._frames  # the warm-up composited onto the first background frame
    np.testing.assert_array_equal(render(warmed), fresh)
    np.testing.assert_array_equal(render(warmed), fresh)  # and a second video on the same renderer
    assert np.abs(np.diff(fresh.astype(int), axis=0)).mean() > 0.1  # the frames move


def _decoded(path, fmt="rgb24"):
    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format=fmt) for f in c.decode(video=0)])


def _psnr(a, b):
    return 10 * np.log10(255.0 ** 2 / np.mean((a.astype(np.float64) - b) ** 2))


def test_video_chroma_grid_costs_nothing_the_encoder_keeps(model1, tmp_path):
    """render_video reconstructs hue and saturation on the 2-px grid (VIDEO_CHROMA_STEP) by default.
    Tolerance: decoded against the full-chroma rendered frames, the video is within 0.15 dB PSNR of
    the full-chroma video (x264 veryfast crf 18, yuv420p: ~38 dB both), and the two videos' decoded
    chroma planes agree to >= 45 dB."""
    from hierface.render.renderer import VIDEO_CHROMA_STEP, make_renderer

    assert VIDEO_CHROMA_STEP == 2
    tracks = _tracks(model1, 30, start=40)
    ref = np.stack(list(render_frames(model1, tracks, rate=25, fps=50,
                                      renderer=make_renderer(model1, fps=50, chroma_step=1))))
    paths = {}
    for name, opts in (("full", {"chroma_step": 1}), ("default", {}), ("grid", {"chroma_step": 2})):
        paths[name] = tmp_path / f"{name}.mp4"
        render_video(model1, tracks, paths[name], rate=25, fps=50, progress=False, **opts)
    full, grid, default = (_decoded(paths[k]) for k in ("full", "grid", "default"))
    np.testing.assert_array_equal(default, grid)  # the default is the grid
    assert not np.array_equal(grid, full)
    p_full, p_grid = _psnr(full, ref), _psnr(grid, ref)
    assert p_full > 30 and p_grid >= p_full - 0.15, (p_full, p_grid)
    h = ref.shape[1]
    uv_full, uv_grid = (_decoded(paths[k], "yuv420p")[:, h:] for k in ("full", "grid"))
    assert _psnr(uv_grid, uv_full) >= 45
