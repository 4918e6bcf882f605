"""PCA: batch SVD, snapshot, eigenspace addition, energy rule, clamping, files."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.linalg import subspace_angles

from hierface.errors import ModelFileError
from hierface.io.files import read_npz, write_npz
from hierface.models.pca import PCAModel, n_components_for_energy

from tests.conftest import SHARED_DATA as DATA  # noqa: E402  (the one place that knows where the data is)


def _assert_same_model(a: PCAModel, b: PCAModel, *, rtol: float = 1e-8, k: int | None = None) -> None:
    k = min(a.n_components, b.n_components) if k is None else k
    assert a.n_samples_ == b.n_samples_
    assert_allclose(a.mean_, b.mean_, rtol=1e-12, atol=1e-10 * (1 + np.abs(a.mean_).max()))
    assert_allclose(a.eigenvalues_[:k], b.eigenvalues_[:k], rtol=rtol)
    assert_allclose(a.total_variance_, b.total_variance_, rtol=1e-10)
    if k:
        angles = subspace_angles(a.components_[:k].T, b.components_[:k].T)
        assert np.max(angles) < 1e-6
        # and individually (non-degenerate spectra): same vectors, same signs
        assert_allclose(np.abs(np.sum(a.components_[:k] * b.components_[:k], axis=1)), 1.0, atol=1e-6)


def test_tiny_hand_made():
    # points on a line y = 2x through (1, 1): one component along (1, 2)/sqrt(5)
    X = np.array([[0.0, -1.0], [1.0, 1.0], [2.0, 3.0]])
    m = PCAModel.fit(X)
    assert_allclose(m.mean_, [1.0, 1.0])
    assert m.n_components == 1
    assert_allclose(m.components_[0], np.array([1.0, 2.0]) / np.sqrt(5))
    # variance with divisor N - 1: deviations are -sqrt5, 0, sqrt5 -> 10 / 2
    assert_allclose(m.eigenvalues_, [5.0])
    assert_allclose(m.project(X), [[-np.sqrt(5)], [0.0], [np.sqrt(5)]], atol=1e-12)
    assert_allclose(m.reconstruct(m.project(X)), X, atol=1e-12)
    assert_allclose(m.std_, [np.sqrt(5)])


def test_eigenvalues_match_covariance():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(60, 5)) @ rng.normal(size=(5, 5))
    m = PCAModel.fit(X)
    ref = np.sort(np.linalg.eigvalsh(np.cov(X, rowvar=False)))[::-1]
    assert_allclose(m.eigenvalues_, ref, rtol=1e-10)
    assert_allclose(m.components_ @ m.components_.T, np.eye(5), atol=1e-12)
    assert_allclose(m.total_variance_, np.trace(np.cov(X, rowvar=False)), rtol=1e-12)


def test_snapshot_equals_svd_when_d_much_larger_than_n():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(40, 3000)) * np.linspace(0.5, 3.0, 3000)
    svd = PCAModel.fit(X, method="svd")
    snap = PCAModel.fit(X, method="snapshot")
    auto = PCAModel.fit(X)
    assert snap.n_components == svd.n_components == 39  # N - 1 centred directions
    _assert_same_model(svd, snap, rtol=1e-10)
    _assert_same_model(svd, auto, rtol=1e-10)
    assert_allclose(snap.components_ @ snap.components_.T, np.eye(39), atol=1e-10)


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(4, 60),
    d=st.integers(2, 30),
    chunk=st.integers(1, 25),
    seed=st.integers(0, 2**31 - 1),
    method=st.sampled_from(["auto", "svd", "snapshot"]),
)
def test_merge_equals_batch_random(n, d, chunk, seed, method):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(d, d)) * rng.uniform(0.2, 3.0, size=d)
    X = rng.normal(size=(n, d)) @ A + rng.normal(size=d) * 10
    batch = PCAModel.fit(X, method="svd")
    merged = PCAModel.fit(X, chunk_size=chunk, method=method)
    assert merged.n_components == batch.n_components
    # well-separated leading spectrum: compare eigenvalues; whole subspace by angles
    assert_allclose(merged.eigenvalues_, batch.eigenvalues_, rtol=1e-7, atol=1e-9 * batch.eigenvalues_[0])
    assert_allclose(merged.mean_, batch.mean_, atol=1e-9 * (1 + np.abs(X).max()))
    assert np.max(subspace_angles(merged.components_.T, batch.components_.T)) < 1e-6
    assert_allclose(merged.total_variance_, batch.total_variance_, rtol=1e-10)


def test_merge_two_models_includes_mean_difference():
    # two clusters with no spread inside each one: all variance is the mean difference
    X = np.array([[0.0, 0.0, 0.0]] * 5)
    Y = np.array([[3.0, 4.0, 0.0]] * 7)
    m = PCAModel.fit(X).merge(PCAModel.fit(Y))
    batch = PCAModel.fit(np.vstack([X, Y]))
    assert m.n_components == 1
    assert_allclose(np.abs(m.components_[0]), [0.6, 0.8, 0.0], atol=1e-12)
    # scatter = 5*7/12 * 25 ; variance = scatter / 11
    assert_allclose(m.eigenvalues_, [5 * 7 / 12 * 25 / 11], rtol=1e-12)
    _assert_same_model(batch, m, rtol=1e-12)
    assert_allclose(m.mean_, (5 * np.zeros(3) + 7 * np.array([3.0, 4.0, 0.0])) / 12)


def test_merge_low_rank_data():
    rng = np.random.default_rng(5)
    basis = np.linalg.qr(rng.normal(size=(200, 6)))[0].T  # 6 directions in 200-D
    X = (rng.normal(size=(300, 6)) * [10, 6, 4, 2, 1, 0.5]) @ basis + 7.0
    batch = PCAModel.fit(X, method="svd")
    assert batch.n_components == 6
    for method in ("svd", "snapshot"):
        merged = PCAModel.fit(X, chunk_size=50, method=method)
        assert merged.n_components == 6
        _assert_same_model(batch, merged, rtol=1e-9)


@pytest.mark.parametrize("energy", [None, 0.97])
def test_merge_in_the_scatter_space_equals_the_gram_merge(monkeypatch, energy):
    # D = 40 pixels, two 30-component models: m = 61 > D, so the merge decomposes the 40 x 40 scatter
    import hierface.models.pca as pca

    rng = np.random.default_rng(11)
    X = rng.normal(size=(140, 40)) * np.geomspace(5, 0.05, 40) + 3.0
    a, b = PCAModel.fit(X[:60]).truncate(n_components=30), PCAModel.fit(X[60:]).truncate(n_components=30)
    calls = []
    eigh = np.linalg.eigh
    monkeypatch.setattr(pca.np.linalg, "eigh", lambda M: calls.append(M.shape[0]) or eigh(M))
    in_scatter = a.merge(b, energy=energy)
    monkeypatch.setattr(pca, "_SCATTER_BELOW", 0.0)
    in_gram = a.merge(b, energy=energy)
    assert calls == [40, 61]
    assert in_scatter.n_components == in_gram.n_components
    _assert_same_model(in_gram, in_scatter, rtol=1e-9)
    assert_allclose(in_scatter.components_ @ in_scatter.components_.T, np.eye(in_scatter.n_components), atol=1e-12)


def test_fit_chunks_streaming_generator_and_truncation():
    rng = np.random.default_rng(6)
    X = rng.normal(size=(250, 12)) * np.arange(12, 0, -1)
    gen = (X[i : i + 40] for i in range(0, 250, 40))
    m = PCAModel.fit_chunks(gen, energy=0.9)
    full = PCAModel.fit(X)
    assert m.n_components == full.n_components_for_energy(0.9)
    _assert_same_model(full.truncate(energy=0.9), m, rtol=1e-9)
    with pytest.raises(ValueError, match="at least one chunk"):
        PCAModel.fit_chunks([])


def test_merge_energy_bounds_running_model():
    rng = np.random.default_rng(7)
    X = rng.normal(size=(400, 50)) * np.geomspace(10, 0.01, 50)
    m = PCAModel.fit_chunks((X[i : i + 100] for i in range(0, 400, 100)), merge_energy=0.999)
    full = PCAModel.fit(X)
    assert m.n_components < full.n_components
    assert m.explained_energy >= 0.998
    # leading structure is unaffected by discarding 0.1 % per merge
    assert_allclose(m.eigenvalues_[:5], full.eigenvalues_[:5], rtol=1e-3)


def test_energy_rule():
    lam = np.array([5.0, 3.0, 1.5, 0.5])  # total 10
    assert n_components_for_energy(lam, 0.5) == 1
    assert n_components_for_energy(lam, 0.51) == 2
    assert n_components_for_energy(lam, 0.8) == 2
    assert n_components_for_energy(lam, 0.95) == 3
    assert n_components_for_energy(lam, 0.96) == 4
    assert n_components_for_energy(lam, 1.0) == 4
    with pytest.raises(ValueError):
        n_components_for_energy(lam, 0.0)
    rng = np.random.default_rng(8)
    X = rng.normal(size=(100, 8)) * np.array([8, 4, 2, 1, 0.5, 0.25, 0.1, 0.05])
    m = PCAModel.fit(X, energy=0.98)
    cum = np.cumsum(PCAModel.fit(X).eigenvalues_) / m.total_variance_
    t = m.n_components
    assert cum[t - 1] >= 0.98 and (t == 1 or cum[t - 2] < 0.98)
    assert PCAModel.fit(X, energy=0.98, n_components=2).n_components == 2


def test_clamp():
    m = PCAModel(np.zeros(3), np.eye(3), np.array([4.0, 1.0, 0.25]), 10)
    b = np.array([[10.0, -10.0, 0.1], [-1.0, 0.5, -2.0]])
    assert_allclose(m.clamp(b, k_sd=2.0), [[4.0, -2.0, 0.1], [-1.0, 0.5, -1.0]])
    assert_allclose(m.clamp(b[0]), [6.0, -3.0, 0.1])


def test_serialisation_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(9)
    m = PCAModel.fit(rng.normal(size=(20, 6)), energy=0.9)
    path = tmp_path / "m.npz"
    write_npz(path, m.to_arrays("mouth.pca."))
    m2 = PCAModel.from_arrays(read_npz(path), "mouth.pca.", source=str(path))
    _assert_same_model(m, m2, rtol=0)
    arrays = m.to_arrays("p.")
    bad = dict(arrays, **{"p.components": arrays["p.components"][:, :5]})
    k = m.n_components
    with pytest.raises(ModelFileError) as err:
        PCAModel.from_arrays(bad, "p.", source="f.npz")
    assert str(err.value) == f"f.npz: array 'p.components' has shape ({k}, 5), expected ({k}, 6)"
    missing = {key: v for key, v in arrays.items() if key != "p.eigenvalues"}
    with pytest.raises(ModelFileError, match="'p.eigenvalues' is missing"):
        PCAModel.from_arrays(missing, "p.", source="f.npz")
    with pytest.raises(ModelFileError, match=r"'p.mean' has shape \(6, 1\), expected \(\*,\)"):
        PCAModel.from_arrays(dict(arrays, **{"p.mean": arrays["p.mean"][:, None]}), "p.", source="f.npz")


def test_input_validation():
    m = PCAModel.fit(np.random.default_rng(0).normal(size=(10, 4)))
    with pytest.raises(ValueError, match="dimension 4"):
        m.project(np.zeros(5))
    with pytest.raises(ValueError):
        PCAModel.fit(np.zeros((3, 2)), method="qr")
    with pytest.raises(ValueError, match="NaN"):
        PCAModel.fit(np.array([[0.0, np.nan], [1.0, 2.0]]))
    assert PCAModel.fit(np.ones((1, 3))).n_components == 0


# ------------------------------------------------------------------ real data


def _grid_mouth_vectors(n_min: int = 500) -> np.ndarray:
    av = pytest.importorskip("av")
    train = DATA / "grid_s1" / "train"
    if not train.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"real data missing at {train}")
        pytest.skip(f"real data missing at {train}")
    vecs = []
    for clip in sorted(train.glob("*.mpg")):
        with av.open(str(clip)) as container:
            for frame in container.decode(video=0):
                rgb = frame.to_ndarray(format="rgb24")[180:250, 140:230].astype(np.float64)
                vecs.append((rgb @ np.array([0.299, 0.587, 0.114])).reshape(-1))  # luminance
        if len(vecs) >= n_min:
            break
    return np.array(vecs[:n_min])


@pytest.fixture(scope="module")
def mouth_textures():
    return _grid_mouth_vectors(520)


@pytest.mark.realdata
def test_merge_equals_batch_on_grid_mouth_textures(mouth_textures):
    X = mouth_textures  # (520, 6300)
    assert X.shape == (520, 70 * 90)
    batch = PCAModel.fit(X, method="svd")
    merged = PCAModel.fit(X, chunk_size=100)  # snapshot per chunk, 6 merges
    assert merged.n_components == batch.n_components
    # every eigenvalue to 1e-8 (measured: 2.5e-13) and the whole subspace
    _assert_same_model(batch, merged, rtol=1e-8)
    assert np.max(subspace_angles(merged.components_.T, batch.components_.T)) < 1e-8
    m98 = merged.truncate(energy=0.98)
    b98 = batch.truncate(energy=0.98)
    assert m98.n_components == b98.n_components
    rec = m98.reconstruct(m98.project(X))
    assert np.mean((rec - X) ** 2) <= 0.021 * np.mean((X - X.mean(0)) ** 2)
