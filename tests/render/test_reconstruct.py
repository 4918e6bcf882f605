"""Reconstruction (Sec. 9.1-9.2): shape combination, merge order, parent approximation, LUT flicker filter."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hierface.errors import HierfaceError
from hierface.hierarchy.spec import load_spec, parse_spec
from hierface.models.pca import PCAModel
from hierface.render.reconstruct import (
    ChromaGrid,
    NodeOutput,
    Reconstructor,
    StreamingInverseSD,
    combine_shapes,
    parent_approximation,
    shape_owners,
)
from hierface.synthesis.smoothing import inverse_sd_gaussian, local_sd

_CACHE: dict[str, Path] = {}


def small_model_dir(clips, base: Path, spec: str = "model1") -> Path:
    """A model trained on 3 real GRID clips, once per session and spec."""
    if spec not in _CACHE:
        from hierface.corpus.build import build_corpus
        from hierface.hierarchy.build import TrainSettings, train_hierarchy

        corpus = base / "render_corpus"
        if "corpus" not in _CACHE:
            build_corpus([str(c) for c in clips], corpus, align_dir=str(clips[0].parent), jobs=2, progress=False)
            _CACHE["corpus"] = corpus
        out = base / f"render_{spec}"
        train_hierarchy(corpus, load_spec(spec), out,
                        settings=TrainSettings(chunk_size=100, subsample=80, merge_energy=0.999), jobs=1)
        _CACHE[spec] = out
    return _CACHE[spec]


@pytest.fixture(scope="session")
def model1(grid_clips, tmp_path_factory):
    from hierface.hierarchy.model import HierarchicalModel

    return HierarchicalModel.load(small_model_dir(grid_clips, tmp_path_factory.getbasetemp()))


# ------------------------------------------------------------------ shapes (hand-made spec)

TINY = {
    "hierarchy": {"name": "tiny"},
    "node": [
        {"name": "root", "landmarks": ["0-67"]},
        {"name": "a", "parent": "root", "landmarks": ["0-5"], "precedence": 1},
        {"name": "b", "parent": "root", "landmarks": ["3-8"], "precedence": 2, "anchors": [8]},
        {"name": "c", "parent": "a", "landmarks": ["0-2"], "precedence": 1, "anchors": [1]},
    ],
}


def test_owners_follow_precedence_then_depth():
    spec = parse_spec(TINY, source="tiny")
    own = shape_owners(spec)
    assert [own[i] for i in range(9)] == ["c", "c", "c", "b", "b", "b", "b", "b", "b"]
    assert 9 not in own  # held by the root only
    m1 = load_spec("model1")
    own1 = shape_owners(m1)
    assert all(own1[i] == "mouth" for i in range(48, 68))  # mouth over the lower face's mouth points
    # model1 gives the eye node its own landmarks (a deliberate change from 9.1.1; docs/hierarchy.md)
    assert all(own1[i] == "right_eye" for i in range(36, 42))
    assert all(own1[i] == "left_eye" for i in range(42, 48))
    assert all(own1[i] == "right_eyebrow" for i in range(17, 22))
    assert own1[30] == "lower_face"


def test_combine_shapes_by_hand():
    spec = parse_spec(TINY, source="tiny")
    mean = np.arange(136, dtype=float).reshape(68, 2)
    offsets = {"a": np.full((6, 2), 10.0), "b": np.full((6, 2), 20.0), "c": np.full((3, 2), 30.0)}
    out = combine_shapes(spec, mean, offsets)
    d = out - mean
    np.testing.assert_array_equal(d[0], [30, 30])  # c (deeper, same precedence as a)
    np.testing.assert_array_equal(d[1], [0, 0])  # anchor of c: mean face
    np.testing.assert_array_equal(d[2], [30, 30])
    np.testing.assert_array_equal(d[3:8], np.full((5, 2), 20.0))  # b beats a on 3-5
    np.testing.assert_array_equal(d[8], [0, 0])  # anchor of b
    np.testing.assert_array_equal(d[9:], 0)
    # a node that is left out contributes nothing, even where it would win
    out2 = combine_shapes(spec, mean, {"a": np.full((6, 2), 10.0)})
    np.testing.assert_array_equal((out2 - mean)[:3], 0)  # owned by c, which is absent
    np.testing.assert_array_equal((out2 - mean)[3:6], 0)  # owned by b
    with pytest.raises(ValueError):
        combine_shapes(spec, mean, {"a": np.zeros((5, 2))})


# ------------------------------------------------------------------ parent approximation (hand-made PCA)


def test_parent_approximation_clamps_to_2sd():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((60, 4)) @ rng.standard_normal((4, 30)) + 0.5
    pcas = [PCAModel.fit(X + k) for k in range(3)]
    far = np.column_stack([p.mean_ + 100.0 * p.components_[0] - 80.0 * p.components_[1] for p in pcas])
    tex, params = parent_approximation(far, pcas, clamp_sd=2.0)
    for p, b in zip(pcas, params):
        assert np.all(np.abs(b) <= 2.0 * p.std_ + 1e-9)
        assert abs(b[0]) == pytest.approx(2.0 * p.std_[0])
    # inside the limits and inside the span: reproduced exactly
    near = np.column_stack([p.reconstruct(0.5 * p.std_) for p in pcas])
    tex2, _ = parent_approximation(near, pcas, clamp_sd=2.0)
    np.testing.assert_allclose(tex2, near, atol=1e-9)


# ------------------------------------------------------------------ temporal filter


def test_streaming_filter_equals_batch_with_global_normalisation():
    rng = np.random.default_rng(1)
    x = np.cumsum(rng.standard_normal((40, 5)), axis=0)
    batch = inverse_sd_gaussian(x)
    sd = local_sd(x)
    f = StreamingInverseSD(normalisation=(sd.min(axis=0), sd.max(axis=0) - sd.min(axis=0)))
    out = [y for y in (f.push(v) for v in x) if y is not None] + [f.flush()]
    np.testing.assert_allclose(np.array(out), batch, atol=1e-12)


def test_streaming_filter_reduces_flicker():
    rng = np.random.default_rng(2)
    # small frame-to-frame jitter (near-duplicate LUT rows) on a slow change, with one real jump
    t = np.arange(100)[:, None]
    flicker = np.sin(t / 15.0) + 0.05 * rng.standard_normal((100, 50)) + (t >= 60)
    f = StreamingInverseSD()
    out = [y for y in (f.push(v) for v in flicker) if y is not None] + [f.flush()]
    out = np.array(out)
    assert out.shape == flicker.shape
    assert np.abs(np.diff(out, axis=0)).mean() < 0.8 * np.abs(np.diff(flicker, axis=0)).mean()
    g = StreamingInverseSD()
    assert g.push(np.ones(3)) is None
    np.testing.assert_array_equal(g.flush(), np.ones(3))


def test_streaming_filter_batches_equal_frame_by_frame():
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.standard_normal((50, 7)), axis=0)
    x[10:20, :3] = x[10, :3]  # elements held still for a while (s.d. 0, passed through)
    x[30:34] = x[30]  # a whole frame held
    for norm in (None, (np.full(7, 0.1), np.full(7, 2.0))):
        one = StreamingInverseSD(normalisation=norm)
        want = [y for y in (one.push(v) for v in x) if y is not None] + [one.flush()]
        many = StreamingInverseSD(normalisation=norm)
        got = [many.push_batch(x[a:b]) for a, b in ((0, 1), (1, 9), (9, 10), (10, 41), (41, 50))]
        got = np.concatenate(got + [many.flush()[None]])
        np.testing.assert_array_equal(got, np.array(want))
        held = got[11:19, :3] == x[11:19, :3]
        assert held.all()  # a constant window comes out exactly
    # by hand, one full window with the running normalisation after a truncated first window
    f = StreamingInverseSD()
    f.push(np.array([0.0]))
    first = f.push(np.array([1.0]))  # window (0, 1): s.d. 0.5, lo = hi = 0.5: sigma 1
    w = np.exp(-0.5)
    np.testing.assert_allclose(first, (0.0 + w * 1.0) / (1.0 + w))
    second = f.push(np.array([3.0]))  # window (0, 1, 3): s.d. 1.247 = the new max, sigma 0: no smoothing
    np.testing.assert_allclose(second, [1.0])


def test_merge_kernel_equals_the_sparse_product(model1):
    rec = Reconstructor(model1, parent_approximation=False)
    rng = np.random.default_rng(4)
    textures = {n: rng.random((3, rec.nodes[n].n_pixels, 3)) for n in rec.order}
    got = rec._merge_batch(textures, 3)
    assert got.dtype == np.float32
    want = np.broadcast_to(rec.root_mean_texture, got.shape).astype(np.float64)
    for n in rec.order:
        for b in range(3):
            rec.merge_ops[n].apply(want[b], textures[n][b])  # the operator's plain sparse product
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    with pytest.raises(Exception, match="texture must be"):
        rec._merge_batch({rec.order[0]: np.zeros((3, 5, 3))}, 3)


# ------------------------------------------------------------------ real small model


def test_mean_frame_is_the_mean_face(model1):
    rec = Reconstructor(model1, parent_approximation=False)
    r = rec.frame({})
    np.testing.assert_allclose(r.shape, rec.root.warp.reference, atol=1e-9)
    zeros = {n: np.zeros(model1.node_model(n).appearance.n_components) for n in model1.node_names}
    r0 = rec.frame(zeros)
    np.testing.assert_allclose(r0.merged, r.merged)
    assert all(v == -1 for v in r0.lut_rows.values())


def test_merge_order_child_over_parent_grandchildren_last(model1):
    rec = Reconstructor(model1, parent_approximation=False)
    value = {n: 0.1 * (k + 1) for k, n in enumerate(rec.order)}
    outs = {n: NodeOutput(rec.nodes[n].mean_shape, np.full((rec.nodes[n].n_pixels, 3), value[n]))
            for n in rec.order}
    merged = rec.merge(outs)[:, 0]
    rows = {n: set(rec.merge_ops[n].rows.tolist()) for n in rec.order}
    assert rows["mouth"] <= rows["lower_face"] | rows["mouth"]
    mouth = np.array(sorted(rows["mouth"]))
    np.testing.assert_allclose(merged[mouth], value["mouth"])  # grandchild over its parent
    lower_only = np.array(sorted(rows["lower_face"] - rows["mouth"] - rows["right_eye"] - rows["left_eye"]))
    assert lower_only.size > 100
    np.testing.assert_allclose(merged[lower_only], value["lower_face"])
    for side in ("right", "left"):
        eye = np.array(sorted(rows[f"{side}_eye"]))
        np.testing.assert_allclose(merged[eye], value[f"{side}_eye"])  # eye over eyebrow
        brow_only = np.array(sorted(rows[f"{side}_eyebrow"] - rows[f"{side}_eye"] - rows["lower_face"]))
        np.testing.assert_allclose(merged[brow_only], value[f"{side}_eyebrow"])
    untouched = np.setdiff1d(np.arange(rec.root.n_pixels), np.array(sorted(set().union(*rows.values()))))
    np.testing.assert_allclose(merged[untouched], rec.root_mean_texture[untouched, 0])


def test_combined_shape_on_real_model_keeps_anchors(model1):
    rec = Reconstructor(model1)
    p = model1.params("right_eyebrow")["c"]
    f = int(np.flatnonzero(np.all(np.isfinite(p), axis=1))[5])
    cs = {n: model1.params(n)["c"][f] for n in model1.node_names}
    r = rec.frame(cs)
    for a in (0, 1, 27, 28, 15, 16):
        np.testing.assert_allclose(r.landmarks[a], rec.mean_landmarks[a])
    moved = np.linalg.norm(r.landmarks - rec.mean_landmarks, axis=1)
    assert moved[48:68].max() > 0.1  # the mouth moved
    # the eye landmarks follow the eye node (model1's precedence), and nothing else moves
    eye_only = rec.frame({"right_eye": cs["right_eye"]})
    assert np.abs(eye_only.landmarks[36:42] - rec.mean_landmarks[36:42]).max() > 0.01
    np.testing.assert_allclose(np.delete(eye_only.landmarks, range(36, 42), axis=0),
                               np.delete(rec.mean_landmarks, range(36, 42), axis=0))


def test_parent_approximation_on_real_model_clamps(model1):
    rec = Reconstructor(model1, clamp_sd=2.0)
    outs = rec.node_outputs({})
    outs["mouth"].texture[:] = 5.0  # far outside anything seen
    outs["mouth"].luminance = None  # changed by hand: the approximation must read the texture
    r = rec.assemble(outs)
    for pca, b in zip(rec.root_pcas, r.approx_params):
        assert np.all(np.abs(b) <= 2.0 * pca.std_ * (1 + 1e-5) + 1e-7)
    assert np.abs(r.merged - r.texture).max() > 1.0
    assert r.texture[:, 0].max() < 2.0


def test_stream_yields_every_frame_and_smooths_colour(model1):
    obs = slice(0, 40)
    cs = {n: model1.params(n)["c"][obs] for n in model1.node_names}
    frames = [{n: cs[n][i] for n in cs} for i in range(40)]
    raw = list(Reconstructor(model1, lut_smoothing=False, parent_approximation=False).stream(iter(frames)))
    smooth = list(Reconstructor(model1, lut_smoothing=True, parent_approximation=False).stream(iter(frames)))
    assert len(raw) == len(smooth) == 40
    d_raw = np.mean([np.abs(raw[i + 1].merged[:, 1] - raw[i].merged[:, 1]).mean() for i in range(39)])
    d_s = np.mean([np.abs(smooth[i + 1].merged[:, 1] - smooth[i].merged[:, 1]).mean() for i in range(39)])
    assert d_s < d_raw
    np.testing.assert_allclose(smooth[7].landmarks, raw[7].landmarks)  # shapes are not filtered


def test_stream_batches_do_not_change_the_frames(model1):
    cs = {n: model1.params(n)["c"][:30] for n in model1.node_names}
    frames = [{n: cs[n][i] for n in cs} for i in range(30)]
    want = list(Reconstructor(model1).stream(iter(frames), batch=30))
    for kw in ({"batch": 8}, {"batch": 7}, {"batch": 1}, {"batch": 16, "first_batch": 3}, {"batch": 4, "first_batch": 9}):
        got = list(Reconstructor(model1).stream(iter(frames), **kw))
        assert len(got) == 30
        for a, b in zip(got, want):
            np.testing.assert_allclose(a.texture, b.texture, atol=2e-5)
            np.testing.assert_allclose(a.shape, b.shape, atol=1e-9)  # (BLAS blocks by batch size)
            assert a.lut_rows == b.lut_rows
    with pytest.raises(ValueError, match="batch"):
        next(Reconstructor(model1).stream(iter(frames), batch=0))
    with pytest.raises(ValueError, match="first_batch"):
        next(Reconstructor(model1).stream(iter(frames), first_batch=0))


def test_steps_of_any_batching_give_the_stream(model1):
    """ReconstructionSteps with batches of changing size (the live worker's) = Reconstructor.stream."""
    cs = {n: model1.params(n)["c"][:20] for n in model1.node_names}
    frames = [{n: cs[n][i] for n in cs} for i in range(20)]
    for smoothing in (True, False):
        want = list(Reconstructor(model1, lut_smoothing=smoothing).stream(iter(frames), batch=1))
        steps = Reconstructor(model1, lut_smoothing=smoothing).steps()
        got, at = [], 0
        for size in (3, 1, 2, 4, 1, 3, 6):
            got += steps.push(frames[at:at + size])
            at += size
        assert steps.push([]) == []
        got += steps.flush()
        assert len(got) == 20
        for a, b in zip(got, want):
            np.testing.assert_allclose(a.texture, b.texture, atol=2e-5)
            np.testing.assert_allclose(a.shape, b.shape, atol=1e-9)
            assert a.lut_rows == b.lut_rows


def test_reconstructed_training_frame_is_close(model1):
    from hierface.corpus.store import Corpus
    from hierface.models.colour import rgb_to_yiq
    from hierface.render.renderer import Renderer

    corpus = Corpus(model1.manifest["corpus"]["path"])
    f = int(np.flatnonzero(model1.used)[20])
    rec = Reconstructor(model1, unsharp=False)
    r = rec.frame({n: model1.params(n)["c"][f] for n in model1.node_names})
    out = Renderer(model1, reconstructor=rec, fps=25).composite(r, corpus.frame(f), corpus.landmarks[f])
    y_syn = rgb_to_yiq(out.image[out.mask].astype(np.float64))[:, 0]
    y_org = rgb_to_yiq(corpus.frame(f)[out.mask].astype(np.float64))[:, 0]
    rms = float(np.sqrt(np.mean((y_syn - y_org) ** 2)))
    assert out.mask.sum() > 5000
    assert rms < 12.0, rms


def test_lut_rows_match_the_tables_own_lookup(model1):
    rec = Reconstructor(model1)
    used = np.flatnonzero(model1.used)[::7][:10]
    for n in ("mouth", "lower_face", "left_eye"):
        for f in used:
            c = model1.params(n)["c"][f]
            _, lum = rec.nodes[n].decode(c)
            assert rec.node_output(n, c).lut_row == model1.lut(n).lookup(lum)[2]


def test_batched_decode_equals_node_decode(model1):
    rec = Reconstructor(model1)
    f = np.flatnonzero(model1.used)[[3, 30, 60]]
    for n in rec.order:
        C = model1.params(n)["c"][f]
        outs = rec.node_outputs_batch([{n: c} for c in C], photometric=[{n: (1.1, 0.02)}, None, None])
        for i, c in enumerate(C):
            kw = {"alpha": 1.1, "beta": 0.02} if i == 0 else {}
            shape, lum = rec.nodes[n].decode(c, **kw)
            np.testing.assert_allclose(outs[i][n].shape, shape, atol=1e-8)
            np.testing.assert_allclose(outs[i][n].texture[:, 0], lum, atol=1e-8)


def test_batched_cached_parent_approximation_equals_the_plain_one(model1):
    """Region sums with reused terms (nodes held still), and the luminance folded through the nodes'
    parameters (per-frame photometric values included) = eqs 9.1-9.6 by one product per channel."""
    rec = Reconstructor(model1)
    rng = np.random.default_rng(3)
    k = {n: model1.node_model(n).appearance.n_components for n in rec.order}
    frames = []
    for t in range(20):
        f = {"mouth": rng.normal(size=k["mouth"]) * (0 if t in (4, 5, 6) else 1)}  # mouth still for 3 frames
        if t >= 10:
            f["right_eye"] = np.full(k["right_eye"], 0.5)  # held still once it moves
        frames.append(f)
    frames += [frames[-1]] * 5  # a face held completely still: the reconstruction itself is reused
    photometric = [{"mouth": (1.05, -0.01)} if t % 3 == 0 else None for t in range(len(frames))]
    got = [r for r in rec.stream(iter(frames), batch=4, photometric=iter(photometric))]
    plain = Reconstructor(model1)
    for t, r in enumerate(got):
        want, params = parent_approximation(r.merged, plain.root_pcas, clamp_sd=2.0)
        np.testing.assert_allclose(r.texture, want, atol=2e-4, err_msg=f"frame {t}")
        for b, w in zip(r.approx_params, params):
            np.testing.assert_allclose(b, w, atol=2e-3 * max(1.0, np.abs(w).max()), err_msg=f"frame {t}")


def test_lut_files_store_the_colour_outlier_scores(model1):
    """Training writes each table row's colour z-score; the renderer's outlier rows come from it."""
    from hierface.hierarchy.lut import colour_outlier_scores

    for n in Reconstructor(model1).order:
        lut, node, p = model1.lut(n), model1.node_model(n), model1.params(n)
        assert lut.colour_z is not None and lut.colour_z.shape == (lut.n_rows,)
        want = colour_outlier_scores(p["b_h"][lut.frames], p["b_s"][lut.frames], node.hue.std_,
                                     node.saturation.std_)
        np.testing.assert_allclose(lut.colour_z, want, rtol=1e-5)
        assert want.max() > 1.0  # real rows, not zeros


def test_node_params_are_read_lazily(model1):
    from hierface.hierarchy.model import HierarchicalModel

    fresh = HierarchicalModel.load(model1.root)
    p = fresh.params("mouth")
    assert set(p) == {"c", "b_x", "b_g", "b_l", "b_h", "b_s", "pose", "alpha", "beta"}
    c = p["c"]
    assert c.shape[0] == fresh.n_frames
    assert set(fresh._params) == {"mouth.c"}  # the big b_h / b_s arrays were not decompressed
    with pytest.raises(KeyError):
        p["nope"]


def test_hand_made_outputs_use_their_texture(model1):
    """Without NodeOutput.luminance the approximation projects the merged texture as it is."""
    rec = Reconstructor(model1)
    c = model1.params("mouth")["c"][int(np.flatnonzero(model1.used)[5])]
    outs = rec.node_outputs({"mouth": c})
    folded = rec.assemble(outs)
    assert outs["mouth"].luminance is not None
    plain = {n: NodeOutput(o.shape, o.texture.copy(), o.lut_row, o.at_mean) for n, o in outs.items()}
    plain["mouth"].texture[:, 0] += 0.05
    brighter = Reconstructor(model1).assemble(plain)
    want, _ = parent_approximation(brighter.merged, rec.root_pcas)
    np.testing.assert_allclose(brighter.texture, want, atol=2e-4)
    rows = rec.merge_ops["mouth"].rows
    assert brighter.texture[rows, 0].mean() > folded.texture[rows, 0].mean() + 0.02


def test_bad_parameters_get_a_clear_error(model1):
    from hierface.errors import HierfaceError

    rec = Reconstructor(model1)
    t = rec._lin["mouth"].n_params
    good = np.zeros(t)
    good[0] = 1.0
    for frames, match in (
        ([{"mouth": good}, {"mouth": np.zeros(t + 1)}], rf"takes {t} appearance parameters, got shape \({t + 1},\)"),
        ([{"mouth": good}, {"mouth": np.zeros((1, t))}], rf"got shape \(1, {t}\)"),
        ([{"mouth": good}, {"mouth": 3.0}], r"got shape \(\)"),
        ([{"mouth": np.r_[np.nan, good[1:]]}], "NaN or infinite"),
        ([{"mouth": ["a"] * t}], "not numbers"),
        ([{"nose": good}], "nose"),
    ):
        with pytest.raises((HierfaceError, KeyError, ValueError), match=match):
            list(rec.stream(iter(frames)))
    # frames that leave a node out, give it None or zeros keep its mean; the others are decoded
    frames = [{"mouth": good}, {"mouth": None}, {}, {"mouth": np.zeros(t)}, {"mouth": good}]
    out = list(Reconstructor(model1, lut_smoothing=False).stream(iter(frames)))
    mean = Reconstructor(model1, lut_smoothing=False).frame({})
    for i in (1, 2, 3):
        np.testing.assert_allclose(out[i].texture, mean.texture, atol=1e-5)
    assert np.abs(out[0].texture - mean.texture).max() > 1e-3
    np.testing.assert_array_equal(out[0].texture, out[4].texture)


# ------------------------------------------------------------------ chroma on a coarse grid


def _square_warp(size: float = 10.0, frame: int = 14):
    from hierface.models.warp import PiecewiseAffineWarp

    pts = np.array([[1, 1], [1 + size, 1], [1, 1 + size], [1 + size, 1 + size]], dtype=float)
    return PiecewiseAffineWarp(pts, frame_shape=(frame, frame))


@pytest.mark.parametrize("step", [2, 3])
def test_chroma_grid_reproduces_affine_values_and_keeps_grid_elements(step):
    """Bilinear spreading is exact for a texture affine in (x, y) where every tap lies in the mask,
    and an element on the grid keeps its own value; the weights sum to 1."""
    warp = _square_warp()
    grid = ChromaGrid(warp, step)
    xy = warp.pixel_xy
    values = 0.3 + 0.02 * xy[:, 0] - 0.05 * xy[:, 1]
    np.testing.assert_allclose(grid.weights.sum(axis=1), 1.0, atol=1e-6)
    assert grid.n_elements < warp.n_pixels
    out = np.empty((2, warp.n_pixels), dtype=np.float32)
    sub = np.stack([values[grid.elements], 2 * values[grid.elements]]).astype(np.float32)
    grid.spread(sub, out)
    x, y = xy[:, 0], xy[:, 1]
    # the element's four grid pixels inside the square: the bilinear interpolation of an affine function
    inside = (x - x % step + step <= 11) & (y - y % step + step <= 11) & (x - x % step >= 1) & (y - y % step >= 1)
    assert inside.sum() > 20
    np.testing.assert_allclose(out[0, inside], values[inside], atol=1e-5)
    np.testing.assert_allclose(out[1, inside], 2 * values[inside], atol=1e-5)
    on_grid = (x % step == 0) & (y % step == 0)
    np.testing.assert_array_equal(out[0, on_grid], values[on_grid].astype(np.float32))
    # away from the square's inside, values come from the nearest mask element (never past the edge)
    assert np.all(out[0] >= values.min() - 1e-5) and np.all(out[0] <= values.max() + 1e-5)


def test_chroma_grid_rejects_bad_steps_and_arrays():
    warp = _square_warp()
    with pytest.raises(Exception, match="step"):
        ChromaGrid(warp, 1)
    grid = ChromaGrid(warp, 2)
    with pytest.raises(ValueError, match="spread"):
        grid.spread(np.zeros((1, grid.n_elements + 1), np.float32), np.empty((1, warp.n_pixels), np.float32))


def test_coarse_chroma_changes_only_hue_and_saturation(model1):
    """chroma_step=2 on a real model: the luminance and the clamped weights are the full
    reconstruction's, the hue and saturation are its values on the grid spread to the other
    elements, and close to the full ones (I/Q within 0.1 at the sharpest chroma edges, 0.002 on average)."""
    k = {n: model1.node_model(n).appearance.n_components for n in ("mouth", "left_eye")}
    rng = np.random.default_rng(5)
    frames = [{"mouth": rng.normal(size=k["mouth"]), "left_eye": rng.normal(size=k["left_eye"]) * (t > 6)}
              for t in range(24)]
    frames += [frames[-1]] * 4  # repeated frames take the reuse path
    with pytest.raises(HierfaceError, match="chroma_step"):
        Reconstructor(model1, chroma_step=0)
    full = list(Reconstructor(model1).stream(iter(frames), batch=8))
    coarse_rec = Reconstructor(model1, chroma_step=2)
    coarse = list(coarse_rec.stream(iter(frames), batch=8))
    grid = coarse_rec.chroma_grid
    assert grid is not None and grid.n_elements < 0.35 * model1.node_model(coarse_rec.root_name).n_pixels
    worst, mean = 0.0, []
    for t, (a, b) in enumerate(zip(full, coarse)):
        np.testing.assert_array_equal(a.texture[:, 0], b.texture[:, 0], err_msg=f"frame {t}")
        for pa, pb in zip(a.approx_params, b.approx_params):
            np.testing.assert_array_equal(pa, pb)
        for ch in (1, 2):
            want = np.empty((1, grid.taps.shape[0]), np.float32)
            grid.spread(a.texture[grid.elements, ch][None], want)
            np.testing.assert_allclose(b.texture[:, ch], want[0], atol=2e-6, err_msg=f"frame {t}")
            d = np.abs(b.texture[:, ch] - a.texture[:, ch])
            worst = max(worst, float(d.max()))
            mean.append(float(d.mean()))
    assert worst < 0.1 and np.mean(mean) < 0.002, (worst, np.mean(mean))
