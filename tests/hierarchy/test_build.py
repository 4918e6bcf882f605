"""Building every node of a hierarchy: unit steps on hand-made data, the whole build on real GRID clips."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from hierface.errors import CorpusError, HierfaceError, ModelFileError, SpecError
from hierface.hierarchy.build import StreamingPCA, TrainSettings, chunk_pca, select_frames, train_hierarchy
from hierface.hierarchy.model import HierarchicalModel
from hierface.hierarchy.node import TextureSampler, frame_to_float
from hierface.hierarchy.spec import load_spec
from hierface.io.files import read_npz, write_npz
from hierface.models.colour import rgb_to_yiq
from hierface.models.pca import PCAModel
from hierface.models.scatter import EXACT_MAX_DIM
from hierface.models.warp import PiecewiseAffineWarp
from tests.model_checks import assert_same_model

SMALL = TrainSettings(chunk_size=100, subsample=80, merge_energy=0.999)
_CACHE: dict[str, Path] = {}


def small_corpus(clips: list[Path], base: Path) -> Path:
    """A 3-clip real corpus, built once per session."""
    if "corpus" not in _CACHE:
        from hierface.corpus.build import build_corpus

        out = base / "hier_corpus"
        build_corpus([str(c) for c in clips], out, align_dir=str(clips[0].parent), jobs=2, progress=False)
        _CACHE["corpus"] = out
    return _CACHE["corpus"]


def small_model(clips: list[Path], base: Path, spec: str = "model1") -> Path:
    """A model trained on :func:`small_corpus`, once per session and spec."""
    if spec not in _CACHE:
        out = base / f"hier_{spec}"
        train_hierarchy(small_corpus(clips, base), load_spec(spec), out, settings=SMALL, jobs=1)
        _CACHE[spec] = out
    return _CACHE[spec]


@pytest.fixture(scope="session")
def model1_dir(grid_clips, tmp_path_factory) -> Path:
    return small_model(grid_clips, tmp_path_factory.getbasetemp())


@pytest.fixture(scope="session")
def corpus_dir(grid_clips, tmp_path_factory) -> Path:
    return small_corpus(grid_clips, tmp_path_factory.getbasetemp())


# ------------------------------------------------------------------ unit steps, hand-made data


def _principal_angles(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    s = np.linalg.svd(A @ B.T, compute_uv=False)
    return np.degrees(np.arccos(np.clip(s, -1, 1)))


def test_chunk_pca_equals_batch_pca_both_regimes():
    rng = np.random.default_rng(1)
    for n, d in ((40, 300), (200, 12)):  # Gram (D >= n) and covariance (D < n)
        X = rng.standard_normal((n, 5)) @ rng.standard_normal((5, d)) * 3 + rng.standard_normal((n, d)) * 0.1
        a, b = chunk_pca(X), PCAModel.fit(X)
        np.testing.assert_allclose(a.eigenvalues_, b.eigenvalues_[: a.n_components], rtol=1e-8)
        np.testing.assert_allclose(np.abs(np.sum(a.components_[:5] * b.components_[:5], axis=1)), 1, atol=1e-8)
        np.testing.assert_allclose(a.components_ @ a.components_.T, np.eye(a.n_components), atol=1e-8)
        assert a.total_variance_ == pytest.approx(b.total_variance_)


def test_chunk_pca_truncates_before_forming_components():
    rng = np.random.default_rng(2)
    X = rng.standard_normal((50, 80)) * np.linspace(3, 0.01, 80)
    m = chunk_pca(X, keep_energy=0.9)
    assert m.explained_energy >= 0.9 > PCAModel.fit(X, n_components=m.n_components - 1).explained_energy
    assert chunk_pca(X, max_components=4).n_components == 4


def test_streaming_pca_without_truncation_is_batch_pca():
    rng = np.random.default_rng(3)
    X = rng.standard_normal((230, 6)) @ rng.standard_normal((6, 40)) + rng.standard_normal(40) * 5
    s = StreamingPCA(merge_energy=None, max_components=None)
    for i in range(0, 230, 50):
        s.add(X[i:i + 50])
    a, b = s.result(1.0), PCAModel.fit(X)
    np.testing.assert_allclose(a.mean_, b.mean_, atol=1e-10)
    np.testing.assert_allclose(a.eigenvalues_[:6], b.eigenvalues_[:6], rtol=1e-8)
    assert _principal_angles(a.components_[:6], b.components_[:6]).max() < 1e-4


def test_texture_sampler_matches_warp_sample():
    rng = np.random.default_rng(4)
    img = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    ref = np.array([[0, 0], [20, 0], [20, 15], [0, 15], [10, 7]], float)
    w = PiecewiseAffineWarp.from_shape(ref, margin=2)
    shape = ref * 1.3 + [5.2, 3.7]
    want = w.sample(rgb_to_yiq(img.astype(np.float32) / 255), shape)
    got = TextureSampler(w).sample(frame_to_float(img), shape)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_texture_sampler_on_uint8_frames_equals_the_float_frame_exactly():
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    ref = np.array([[0, 0], [20, 0], [20, 15], [0, 15], [10, 7]], float)
    s = TextureSampler(PiecewiseAffineWarp.from_shape(ref, margin=2))
    for shape in (ref * 1.3 + [5.2, 3.7], ref * 2.5 + [-3.0, 1.0]):  # the second runs off the frame (clamped)
        want = s.sample(frame_to_float(img), shape)
        np.testing.assert_array_equal(s.sample(img, shape), want)
        np.testing.assert_array_equal(s.sample(img[:, :, ::-1][:, :, ::-1], shape), want)  # a strided view
    assert s.sample(img, ref).dtype == np.float32


def _chunk_fixture(n_frames=23):
    rng = np.random.default_rng(6)
    frames = rng.integers(0, 256, (n_frames, 40, 50, 3), dtype=np.uint8)
    ref = np.array([[0, 0], [20, 0], [20, 15], [0, 15], [10, 7]], float)
    w = PiecewiseAffineWarp.from_shape(ref, margin=2)
    pts = np.array([ref * 1.2 + [4 + 0.1 * i, 3.0] for i in range(n_frames)], dtype=np.float32)
    used = np.array([i for i in range(n_frames) if i % 5 != 3])  # a few frames unused
    st = SimpleNamespace(warp=w, sampler=TextureSampler(w), points=lambda rows: pts[used][rows])
    corpus = SimpleNamespace(iter_frames=lambda a, b: iter(frames[a:b]))
    return corpus, {"n": st}, used, frames, pts


def _synthetic_landmarks(n: int, seed: int = 0) -> np.ndarray:
    """(n, 68, 2) float32 landmarks of a drawn face moving, opening its mouth and blinking."""
    from tests.landmarks.test_dsm import face_landmarks

    rng = np.random.default_rng(seed)
    return np.array([face_landmarks(tx=rng.normal(0, 3), ty=rng.normal(0, 3), mouth=rng.uniform(0, 1),
                                    eye=rng.uniform(0.1, 1), width=rng.uniform(0.9, 1.1), smile=rng.uniform(0, 0.5))
                     + rng.normal(0, 0.3, (68, 2)) for _ in range(n)], dtype=np.float32) * 2 + 60


def _held_by_shape_pass(n: int) -> tuple[int, dict]:
    """Bytes still allocated after the shape pass on ``n`` synthetic frames (the states kept alive)."""
    import gc
    import tracemalloc

    from hierface.hierarchy.build import shape_pass

    lm = _synthetic_landmarks(n)
    used = np.flatnonzero(np.arange(n) % 7 != 3)
    spec = load_spec("model1")
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        states = shape_pass(spec, lm, used, TrainSettings())
        gc.collect()
        held = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    return held, states


def test_the_shape_pass_holds_nothing_per_frame():
    """No whole-corpus per-frame array (node points, b_x, poses) is kept after pass 1: what the states
    hold grows by less than 16 bytes per frame from N to 4N frames (per-frame node points alone are 1.6 KB
    a frame in model1, their float64 shape parameters another 1.6 KB)."""
    n = 400
    small, _ = _held_by_shape_pass(n)
    large, _ = _held_by_shape_pass(4 * n)
    assert (large - small) / (3 * n) < 16, f"{(large - small) / (3 * n):.0f} bytes per frame held after pass 1"


def test_points_and_shape_parameters_are_computed_block_by_block_as_from_all_frames():
    from hierface.hierarchy.build import _PointBlocks

    _, states = _held_by_shape_pass(60)
    lm, used = states["face"].shapes.landmarks, states["face"].shapes.used_idx
    for name, st in states.items():
        node = load_spec("model1").node(name)
        pts = node.points(lm[used].astype(np.float64))
        np.testing.assert_array_equal(st.points(slice(5, 17)), pts[5:17].astype(np.float32))
        np.testing.assert_array_equal(st.points(np.array([0, 9, 30])), pts[[0, 9, 30]].astype(np.float32))
        b_x, pose = st.pdm.encode_many(pts)
        got_b, got_pose = st.shape_params(slice(10, 40))
        np.testing.assert_allclose(got_b, b_x[10:40], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got_pose, pose[10:40], rtol=1e-12, atol=1e-12)
    blocks = _PointBlocks(states, 7)
    for row in (0, 3, 6, 7, 20, 2, used.size - 1):  # forwards, then back: each row's points whatever came before
        for name, p in blocks.at(row).items():
            np.testing.assert_array_equal(p, states[name].points(slice(row, row + 1))[0])


def test_texture_chunks_are_the_sequential_samples_decoded_one_chunk_ahead():
    from hierface.hierarchy.build import _texture_chunks

    corpus, states, used, frames, pts = _chunk_fixture()
    got, firsts = [], []
    for bufs, n_rows, first in _texture_chunks(corpus, used, states, 4, desc="t", progress=False):
        got.append(bufs["n"][:n_rows].copy())
        firsts.append(first)
    got = np.concatenate(got)
    want = np.array([states["n"].sampler.sample(frame_to_float(frames[i]), pts[i]) for i in used])
    np.testing.assert_array_equal(got, want)
    assert firsts == list(range(0, used.size, 4))


def test_frame_blocks_are_the_used_frames_decoded_one_block_ahead():
    from hierface.hierarchy.build import _frame_blocks

    corpus, _states, used, frames, _ = _chunk_fixture()
    got, firsts = [], []
    for block, n_rows, first in _frame_blocks(corpus, used, 5, desc="t", progress=False):
        assert block.shape == (5, 40, 50, 3) and block.dtype == np.uint8
        got.append(block[:n_rows].copy())
        firsts.append(first)
    np.testing.assert_array_equal(np.concatenate(got), frames[used])
    assert firsts == list(range(0, used.size, 5))


def test_subsample_decoded_in_parts_is_the_sequential_sample():
    from hierface.hierarchy.build import _sample_subset

    corpus, states, used, frames, pts = _chunk_fixture()
    rows = np.array([0, 2, 3, 7, 11, 12, 16])
    want = np.array([states["n"].sampler.sample(frame_to_float(frames[used[r]]), pts[used[r]]) for r in rows])
    for parts in (1, 3, 20):
        got = _sample_subset(corpus, states, used, rows, parts=parts, progress=False)
        np.testing.assert_array_equal(got["n"], want)


def test_texture_chunks_stop_their_decoder_when_the_consumer_fails():
    import threading

    from hierface.hierarchy.build import _texture_chunks

    corpus, states, used, _, _ = _chunk_fixture()
    before = threading.active_count()
    with pytest.raises(RuntimeError, match="consumer"):
        for _bufs, _n, first in _texture_chunks(corpus, used, states, 3, desc="t", progress=False):
            if first == 3:
                raise RuntimeError("consumer failed")
    assert threading.active_count() == before
    bad = SimpleNamespace(iter_frames=lambda a, b: (_ for _ in ()).throw(OSError("decoder failed")))
    with pytest.raises(OSError, match="decoder"):
        list(_texture_chunks(bad, used, states, 3, desc="t", progress=False))


def test_select_frames_skips_no_face_and_limits_observations():
    lm = np.zeros((10, 68, 2), np.float32)
    lm[3] = np.nan
    obs = [SimpleNamespace(frame_start=0, frame_stop=6), SimpleNamespace(frame_start=6, frame_stop=10)]
    no_face = np.zeros(10, bool)
    no_face[1] = True
    unusable = no_face.astype(np.int8)
    unusable[8] = 2  # turned away: flagged at corpus build, left out of training
    corpus = SimpleNamespace(landmarks=lm, no_face=no_face, unusable=unusable, observations=obs, root="c")
    assert np.flatnonzero(select_frames(corpus)).tolist() == [0, 2, 4, 5, 6, 7, 9]
    assert np.flatnonzero(select_frames(corpus, observations=1)).tolist() == [0, 2, 4, 5]
    with pytest.raises(CorpusError, match="only 2"):
        select_frames(corpus, observations=3)


def test_settings_are_checked():
    with pytest.raises(SpecError, match="chunk size"):
        TrainSettings(chunk_size=5000).check()
    with pytest.raises(SpecError, match="energy"):
        TrainSettings(energy=1.5).check()


# ------------------------------------------------------------------ the whole build on real clips


def test_model1_build_has_six_models_per_node(model1_dir):
    m = HierarchicalModel.load(model1_dir)
    spec = load_spec("model1")
    assert m.node_names == spec.names
    used = m.used
    assert used.sum() == m.manifest["n_used"] > 100
    for n in spec.nodes:
        node = m.node_model(n.name)
        info = m.node_info(n.name)
        assert node.pdm.n_points == n.n_points
        assert node.pdm.scale == n.scale_alignment
        for pca in (node.pdm.pca_, node.glm.pca_, node.luminance, node.hue, node.saturation):
            assert pca.explained_energy >= 0.98 - 1e-9
        assert node.appearance.n_components >= 1
        assert node.warp.n_pixels == node.luminance.n_features == node.hue.n_features
        assert info["lut"] == (n.parent is not None)
        p = m.params(n.name)
        assert np.isfinite(p["c"][used]).all() and np.isnan(p["c"][~used]).all()
        assert p["c"].shape == (m.n_frames, node.appearance.n_components)
        # shape-free frame at video resolution: about as many pixels as the mean shape's hull area
        ref = node.warp.reference
        area = 0.5 * abs(np.sum(ref[:-1, 0] * ref[1:, 1] - ref[1:, 0] * ref[:-1, 1]))
        assert node.warp.n_pixels > 50 and area > 0


def test_model2_build(grid_clips, tmp_path_factory):
    m = HierarchicalModel.load(small_model(grid_clips, tmp_path_factory.getbasetemp(), "model2"))
    assert m.node_names == ["face", "mouth"]
    assert m.node_info("mouth")["n_pixels"] > m.node_info("face")["n_pixels"] / 10
    assert m.lut("mouth").n_rows == m.manifest["n_used"]


def test_reencoding_a_training_frame_reproduces_its_params(model1_dir, corpus_dir):
    from hierface.corpus.store import Corpus

    m, corpus = HierarchicalModel.load(model1_dir), Corpus(corpus_dir)
    i = int(np.flatnonzero(m.used)[37])
    enc = m.encode(corpus.frame(i), corpus.landmarks[i])
    for name in m.node_names:
        stored = m.params(name)
        for kind in ("c", "b_x", "b_g", "b_l", "b_h", "b_s", "pose", "alpha", "beta"):
            np.testing.assert_allclose(enc[name][kind], stored[kind][i], rtol=1e-4, atol=1e-5, err_msg=f"{name}.{kind}")


def test_training_frame_reconstruction_has_small_luminance_rms(model1_dir, corpus_dir):
    from hierface.corpus.store import Corpus

    m, corpus = HierarchicalModel.load(model1_dir), Corpus(corpus_dir)
    frames = np.flatnonzero(m.used)[::40]
    for name in m.node_names:
        node, p = m.node_model(name), m.params(name)
        errs, spread = [], []
        for i in frames:
            y = node.sample(corpus.frame(int(i)), corpus.landmarks[i])[:, 0]
            _, lum = node.decode(p["c"][i], alpha=p["alpha"][i], beta=p["beta"][i])
            errs.append(np.mean((lum - y) ** 2))
            spread.append(np.mean((node.glm.decode(np.zeros(1), p["alpha"][i], p["beta"][i]) - y) ** 2))
        rms = 255 * np.sqrt(np.mean(errs))
        assert rms < 8.0, f"{name}: luminance RMS {rms:.2f} grey levels"
        assert np.mean(errs) < np.mean(spread)  # better than the mean texture alone


def test_root_frame_points_place_children_on_the_root_mean(model1_dir):
    m = HierarchicalModel.load(model1_dir)
    root = m.node_model("face")
    np.testing.assert_allclose(m.root_frame_points("face"), root.warp.reference, atol=1e-9)
    for name in ("mouth", "right_eye", "lower_face"):
        pts = m.root_frame_points(name)
        assert pts.shape == (m.spec.node(name).n_points, 2)
        pose = m.model_to_root(name)
        fit = pose.apply(m.mean_shape(name))
        # a child's mean shape matches its place on the root's mean up to a similarity (within ~1 px)
        assert np.sqrt(np.mean(np.sum((fit - pts) ** 2, axis=1))) < 1.5
        assert 0.9 < pose.scale < 1.1


def test_save_load_round_trip_is_identical(model1_dir, tmp_path):
    a = HierarchicalModel.load(model1_dir)
    a.save(tmp_path / "copy")
    b = HierarchicalModel.load(tmp_path / "copy")
    for name in a.node_names:
        xa, xb = a.node_model(name).to_arrays(), b.node_model(name).to_arrays()
        assert xa.keys() == xb.keys()
        for k in xa:
            np.testing.assert_array_equal(xa[k], xb[k], err_msg=k)
        for k, v in a.params(name).items():
            np.testing.assert_array_equal(v, b.params(name)[k])
        if a.node_info(name)["lut"]:
            np.testing.assert_array_equal(np.asarray(a.lut(name).values), np.asarray(b.lut(name).values))
            np.testing.assert_array_equal(a.lut(name).keys, b.lut(name).keys)
    assert a.manifest["nodes"] == b.manifest["nodes"]


def test_parameters_are_float32_files_read_lazily(model1_dir):
    m = HierarchicalModel.load(model1_dir)
    assert m.manifest["version"] == 2
    c = m.params("mouth")["c"]
    assert c.dtype == np.float32 and isinstance(c, np.memmap) and not c.flags.writeable
    assert (model1_dir / "params" / "mouth.c.npy").is_file() and not (model1_dir / "params.npz").exists()
    assert not (model1_dir / ".stream").exists()  # the merge tree's spill folder is cleaned up


def test_version_1_model_still_loads_and_converts(model1_dir, tmp_path):
    """A model in the old layout (float64 parameters in one params.npz, version 1) loads and re-saves as version 2."""
    d = _copy(model1_dir, tmp_path / "v1")
    new = HierarchicalModel.load(model1_dir)
    arrays = {p.stem: np.load(p).astype(np.float64 if p.stem != "used" else bool) for p in (d / "params").iterdir()}
    shutil.rmtree(d / "params")
    write_npz(d / "params.npz", arrays)
    man = json.loads((d / "manifest.json").read_text())
    man["version"] = 1
    (d / "manifest.json").write_text(json.dumps(man))
    old = HierarchicalModel.load(d)
    assert old.params("mouth")["c"].dtype == np.float64
    np.testing.assert_array_equal(old.params("mouth")["c"], new.params("mouth")["c"])
    np.testing.assert_array_equal(old.used, new.used)
    old.save(tmp_path / "v2")
    again = HierarchicalModel.load(tmp_path / "v2")
    assert again.manifest["version"] == 2
    np.testing.assert_array_equal(again.params("face")["b_g"], new.params("face")["b_g"])


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_mismatched_array_names_the_array(model1_dir, tmp_path):
    d = _copy(model1_dir, tmp_path / "bad")
    arrays = read_npz(d / "nodes" / "mouth.npz")
    arrays["lum.components"] = arrays["lum.components"][:-1]
    write_npz(d / "nodes" / "mouth.npz", arrays, compress=False)
    with pytest.raises(ModelFileError, match=r"mouth\.npz: array 'lum\.components' has shape"):
        HierarchicalModel.load(d)


def test_corrupt_and_missing_files_give_model_file_errors(model1_dir, tmp_path):
    d = _copy(model1_dir, tmp_path / "bad")
    (d / "params" / "mouth.c.npy").write_bytes(b"not an array file")
    with pytest.raises(ModelFileError, match=r"params/mouth\.c\.npy: not a readable"):
        HierarchicalModel.load(d)
    d2 = _copy(model1_dir, tmp_path / "bad2")
    (d2 / "lut" / "mouth.values.npy").unlink()
    with pytest.raises(ModelFileError, match="mouth.values.npy"):
        HierarchicalModel.load(d2)
    d3 = _copy(model1_dir, tmp_path / "bad3")
    man = json.loads((d3 / "manifest.json").read_text())
    man["version"] = 99
    (d3 / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelFileError, match="version 99"):
        HierarchicalModel.load(d3)
    d4 = _copy(model1_dir, tmp_path / "bad4")
    np.save(d4 / "params" / "face.c.npy", np.load(d4 / "params" / "face.c.npy")[:, :-1])
    with pytest.raises(ModelFileError, match="array 'face.c' has shape"):
        HierarchicalModel.load(d4)
    d5 = _copy(model1_dir, tmp_path / "bad5")
    (d5 / "params" / "face.pose.npy").unlink()
    with pytest.raises(ModelFileError, match=r"face\.pose\.npy: file is missing"):
        HierarchicalModel.load(d5)
    with pytest.raises(ModelFileError, match="no such model"):
        HierarchicalModel.load(tmp_path / "nothing")


def test_chunked_merged_texture_pca_matches_batch_on_real_data(corpus_dir, model1_dir):
    from hierface.corpus.store import Corpus

    m, corpus = HierarchicalModel.load(model1_dir), Corpus(corpus_dir)
    node = m.node_model("mouth")
    used = np.flatnonzero(m.used)
    Y = np.array([node.sample(f, corpus.landmarks[i])[:, 0]
                  for i, f in enumerate(corpus.iter_frames()) if m.used[i]], dtype=np.float64)
    assert Y.shape[0] == used.size
    batch = PCAModel.fit(Y)
    s = StreamingPCA(merge_energy=0.999, max_components=None)
    for i in range(0, Y.shape[0], 100):
        s.add(Y[i:i + 100])
    stream = s.result(1.0)
    k = 10
    np.testing.assert_allclose(stream.eigenvalues_[:k], batch.eigenvalues_[:k], rtol=0.02)
    assert _principal_angles(stream.components_[:k], batch.components_[:k]).max() < 5.0
    assert stream.explained_energy > 0.99
    # the model's own luminance PCA: the mouth (748 pixels) is reduced exactly by scatter sums, so it is
    # the batch PCA truncated at 98 %
    assert node.luminance.n_features <= EXACT_MAX_DIM
    # (to 1e-4: training samples float32 textures from the uint8 frames, this test float64 ones)
    np.testing.assert_allclose(node.luminance.eigenvalues_, batch.truncate(energy=0.98).eigenvalues_, rtol=1e-4)
    assert _principal_angles(node.luminance.components_[:k], batch.components_[:k]).max() < 1e-3
    assert m.node_info("mouth")["streaming_peak_components"]["lum"] >= node.luminance.n_components


# ------------------------------------------------------------------ command line


def _run(argv: list[str]) -> int:
    from hierface.commands import modes_cmd, train_cmd

    parser = argparse.ArgumentParser(prog="hierface")
    parser.add_argument("-q", "--quiet", action="store_true")
    sub = parser.add_subparsers(dest="command")
    train_cmd.register(sub)
    modes_cmd.register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)  # HierfaceError propagates to the test


def test_two_threads_without_a_barrier_between_chunks_give_the_same_model(model1_dir, corpus_dir, tmp_path):
    out = tmp_path / "m1_jobs2"
    train_hierarchy(corpus_dir, load_spec("model1"), out, settings=SMALL, jobs=2)
    assert_same_model(model1_dir, out, rtol=1e-9)
    assert not (out / ".stream").exists()


def test_raw_block_rows_divide_the_run_and_fit_the_budget():
    from hierface.hierarchy.build import raw_block_rows

    assert raw_block_rows(1920 * 1080 * 3, 250, budget=64 << 20) == 10  # 1080p: 10 frames, not 250
    assert raw_block_rows(360 * 288 * 3, 250, budget=64 << 20) == 125
    assert raw_block_rows(100, 250, budget=10 ** 9) == 250  # never more than one run
    assert raw_block_rows(10 ** 9, 250, budget=64) == 1  # a frame bigger than the budget: one at a time
    assert raw_block_rows(300, 7, budget=1000) == 1  # 3 fit, but only 1 and 7 divide 7


def test_small_raw_blocks_and_several_encoding_runs_give_the_same_model(model1_dir, corpus_dir, tmp_path,
                                                                        monkeypatch):
    """The encoding pass decodes raw frames a few at a time (bounded bytes: an HD corpus must not hold
    hundreds of decoded frames) into each node's run buffer; runs that span many blocks, and a short last
    run, encode to the model built from whole-run blocks."""
    import hierface.hierarchy.build as build

    monkeypatch.setattr(build, "RAW_BLOCK_BYTES", 1)  # one raw frame per block
    monkeypatch.setattr(build, "_ENCODE_ROWS", 100)  # 225 frames: runs of 100, 100 and 25
    seen = []
    real = build._frame_blocks

    def spy(corpus, used_idx, block, **kw):
        seen.append(block)
        yield from real(corpus, used_idx, block, **kw)

    monkeypatch.setattr(build, "_frame_blocks", spy)
    out = tmp_path / "m1_small_blocks"
    train_hierarchy(corpus_dir, load_spec("model1"), out, settings=SMALL, jobs=2)
    assert seen == [1]
    assert_same_model(model1_dir, out)


def test_a_failing_chunk_model_stops_the_threaded_pass(corpus_dir, tmp_path, monkeypatch):
    import hierface.hierarchy.build as build

    calls = {"n": 0}
    real = build.leaf_model

    def flaky(X, **kw):
        calls["n"] += 1
        if calls["n"] == 30:  # in the second chunk
            raise MemoryError("planted")
        return real(X, **kw)

    monkeypatch.setattr(build, "leaf_model", flaky)
    with pytest.raises(MemoryError, match="planted"):
        train_hierarchy(corpus_dir, load_spec("model1"), tmp_path / "m", settings=SMALL, jobs=2)
    assert calls["n"] < 3 * 7 * 4  # it stopped instead of modelling every chunk


def test_cli_train_summary_up_to_date_and_refusals(corpus_dir, tmp_path, capsys):
    out = tmp_path / "m"
    argv = ["-q", "train", str(corpus_dir), "--hierarchy", "model2", "--out", str(out), "--chunk-size", "200",
            "--subsample", "50", "--energy", "0.9", "--jobs", "2"]
    assert _run(argv) == 0
    text = capsys.readouterr().out
    assert "trained model2" in text and "mouth" in text
    assert HierarchicalModel.load(out).node_info("mouth")["energy"] == 0.9
    assert _run(argv) == 0
    assert "up to date" in capsys.readouterr().out
    with pytest.raises(ModelFileError, match="different model"):
        _run(argv[:-4] + ["--energy", "0.8"])
    with pytest.raises(HierfaceError, match="no such corpus"):
        _run(["-q", "train", str(tmp_path / "nope"), "--out", str(tmp_path / "x")])
    with pytest.raises(SpecError, match="no such hierarchy"):
        _run(["-q", "train", str(corpus_dir), "--hierarchy", str(tmp_path / "x.toml"), "--out", str(tmp_path / "x")])
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ModelFileError, match="not a hierface model"):
        _run(["-q", "train", str(corpus_dir), "--out", str(tmp_path / "other")])


def test_reference_scale_caps_the_face_width():
    from hierface.hierarchy.build import reference_scale

    spec = load_spec("model1")
    rng = np.random.default_rng(0)
    face = rng.uniform(0, 100, size=(68, 2))
    face[:, 0] = np.linspace(0, 100, 68)  # 100 px wide
    lm = np.stack([face + rng.normal(scale=0.5, size=face.shape) for _ in range(10)])
    assert reference_scale(spec, lm, max_face_px=128) == 1.0
    assert reference_scale(spec, lm * 4, max_face_px=128) == pytest.approx(128 / 400, rel=0.02)
    assert reference_scale(spec, lm * 4, max_face_px=None) == 1.0
    with pytest.raises(SpecError, match="max_face_px"):
        TrainSettings(max_face_px=0).check()


def test_capped_reference_frames_still_render_the_face_in_place(model1_dir, corpus_dir, tmp_path):
    """A model whose reference frames are shrunk (as for an HD face) renders its training frames as well as the
    uncapped one, at the source size and position."""
    from hierface.corpus.store import Corpus
    from hierface.render.renderer import render_frames

    corpus = Corpus(corpus_dir)
    capped = train_hierarchy(corpus, load_spec("model1"), tmp_path / "capped",
                             settings=TrainSettings(chunk_size=100, subsample=80, merge_energy=0.999, max_face_px=60),
                             jobs=1, progress=False)
    full = HierarchicalModel.load(model1_dir)
    root = full.spec.root.name
    assert capped.node_model(root).pdm.frame_scale < 0.7
    assert capped.node_model(root).n_pixels < 0.55 * full.node_model(root).n_pixels
    obs = corpus.observations[0]
    lm = corpus.landmarks[obs.frame_start:obs.frame_stop]
    x0, y0 = np.nanmin(lm, axis=(0, 1)).astype(int)
    x1, y1 = np.nanmax(lm, axis=(0, 1)).astype(int)
    errors = {}
    for name, model in (("full", full), ("capped", capped)):
        tracks = {n: np.asarray(model.params(n)["c"][obs.frame_start:obs.frame_stop]) for n in model.node_names}
        frames = list(render_frames(model, tracks, rate=corpus.fps, fps=corpus.fps, background="corpus",
                                    background_observation=obs.name, n_frames=20))
        assert frames[0].shape == (corpus.frame_size[1], corpus.frame_size[0], 3)
        real = [corpus.frame(obs.frame_start + i) for i in range(20)]
        errors[name] = np.mean([np.abs(f[y0:y1, x0:x1].astype(float) - r[y0:y1, x0:x1]).mean()
                                for f, r in zip(frames, real)])
    assert errors["capped"] < 1.5 * errors["full"] + 1.0, errors
