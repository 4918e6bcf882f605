"""The fixed merge tree, and streamed eigenspace merging along it against batch PCA."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.linalg import subspace_angles

from hierface.cluster.tree import TreeReducer, merge_plan
from hierface.hierarchy.build import StreamingPCA, load_pca
from hierface.models.pca import PCAModel


def _planned(n: int) -> str:
    items = {i: str(i) for i in range(n)}
    for m in merge_plan(n):
        items[m.out] = f"({items.pop(m.left)}+{items.pop(m.right)})"
    (root,) = items.values()
    return root


def test_plan_of_five_leaves_by_hand():
    assert [(m.left, m.right, m.out, m.level) for m in merge_plan(5)] == [
        (0, 1, 5, 1), (2, 3, 6, 1), (5, 6, 7, 2), (7, 4, 8, 3)]
    assert _planned(5) == "(((0+1)+(2+3))+4)"
    assert merge_plan(1) == []
    with pytest.raises(ValueError, match="at least one leaf"):
        merge_plan(0)


@pytest.mark.parametrize("n", [1, 2, 3, 6, 7, 11, 14, 64, 65, 257])
def test_streaming_reducer_performs_the_planned_merges(n):
    r = TreeReducer(lambda a, b: f"({a}+{b})")
    held = 0
    for i in range(n):
        r.add(str(i))
        held = max(held, r.pending)
    assert r.result() == _planned(n)
    assert held <= int(np.ceil(np.log2(n))) + 1
    assert len(merge_plan(n)) == n - 1


def test_reducer_spills_and_releases_everything_below_the_top():
    log: list[str] = []
    r = TreeReducer(lambda a, b: a + b, release=lambda x: log.append(f"release {x}"),
                    spill=lambda x: x.upper())
    for leaf in "abcde":
        r.add(leaf)
    assert r.result() == "ABCDe"
    # "ab" was spilled (upper-cased) while "c", "d" arrived; every merged operand is released
    assert log == ["release a", "release b", "release c", "release d", "release AB", "release cd", "release ABCD",
                   "release e"]
    with pytest.raises(ValueError, match="no leaves"):
        TreeReducer(lambda a, b: a).result()


def test_reducer_can_spill_the_top_too():
    r = TreeReducer(lambda a, b: a + b, spill=lambda x: x.upper(), spill_top=True)
    for leaf in "abc":
        r.add(leaf)
        assert all(x.isupper() for _, x in r._stack)  # nothing held unspilled between leaves
    assert r.result() == "ABC"
    assert r.pending == 0  # the root is handed over, not kept


def test_streaming_pca_keeps_no_model_after_its_result(tmp_path):
    import gc
    import weakref

    rng = np.random.default_rng(3)
    s = StreamingPCA(merge_energy=None, max_components=None, spill_dir=tmp_path)
    for _ in range(3):
        s.add(rng.normal(size=(20, 8)))
    gc.disable()  # the stream's own reference cycles must not be what keeps a model alive
    try:
        root = s._tree._stack  # the models still held: after result() none
        model = s.result(1.0)
        assert root == [] and s._tree.pending == 0
        ref = weakref.ref(model)
        del model
        assert ref() is None
    finally:
        gc.enable()


def _spectrum_data(n: int, d: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.standard_normal((d, 40)))[0].T
    return 5.0 + (rng.standard_normal((n, 40)) * np.geomspace(10, 0.05, 40)) @ basis \
        + 0.01 * rng.standard_normal((n, d))


def test_streamed_tree_without_truncation_equals_batch_pca(tmp_path):
    X = _spectrum_data(530, 120, 0)  # 11 chunks of 50 (the last shorter): an uneven tree
    s = StreamingPCA(merge_energy=None, max_components=None, spill_dir=tmp_path)
    for i in range(0, X.shape[0], 50):
        s.add(X[i:i + 50])
    a, b = s.result(1.0), PCAModel.fit(X, method="svd")
    assert a.n_components == b.n_components
    assert_allclose(a.mean_, b.mean_, atol=1e-10)
    assert_allclose(a.eigenvalues_, b.eigenvalues_, rtol=1e-7, atol=1e-10 * b.eigenvalues_[0])
    assert np.max(subspace_angles(a.components_.T, b.components_.T)) < 1e-6
    assert_allclose(a.components_ @ a.components_.T, np.eye(a.n_components), atol=1e-9)
    assert list(tmp_path.iterdir()) == []  # every spilled partial model was deleted once merged


def test_streamed_tree_with_truncation_is_close_to_batch_pca(tmp_path):
    X = _spectrum_data(1200, 300, 1)
    s = StreamingPCA(merge_energy=0.99, max_components=30, spill_dir=tmp_path)
    for i in range(0, X.shape[0], 100):
        s.add(X[i:i + 100])
    a, b = s.result(0.98), PCAModel.fit(X).truncate(energy=0.98)
    assert s.peak_components <= 30
    k = 10
    assert_allclose(a.eigenvalues_[:k], b.eigenvalues_[:k], rtol=0.02)
    assert np.degrees(np.max(subspace_angles(a.components_[:k].T, b.components_[:k].T))) < 5.0
    # reconstruction RMS of the data within 2 % of batch PCA at the same number of modes
    m = min(a.n_components, b.n_components)
    rms = lambda p: np.sqrt(np.mean((p.reconstruct(p.project(X)[:, :m]) - X) ** 2))  # noqa: E731
    assert rms(a) <= 1.02 * rms(b)
    assert a.total_variance_ == pytest.approx(b.total_variance_, rel=1e-10)


def test_merge_truncates_before_forming_components():
    X = _spectrum_data(200, 60, 2)
    a, b = PCAModel.fit(X[:90]), PCAModel.fit(X[90:])
    full = a.merge(b)
    for kw in ({"energy": 0.95}, {"n_components": 7}, {"energy": 0.999, "n_components": 12}):
        cut = a.merge(b, **kw)
        ref = full.truncate(**kw)
        assert cut.n_components == ref.n_components
        assert_allclose(cut.eigenvalues_, ref.eigenvalues_, rtol=1e-10)
        assert_allclose(np.abs(np.sum(cut.components_ * ref.components_, axis=1)), 1.0, atol=1e-8)
        assert cut.total_variance_ == pytest.approx(full.total_variance_)


def test_spilled_model_round_trip(tmp_path):
    from hierface.hierarchy.build import save_pca

    m = PCAModel.fit(_spectrum_data(50, 45, 3))
    back = load_pca(save_pca(tmp_path / "m.npz", m))
    assert_allclose(back.components_, m.components_)
    assert back.n_samples_ == 50 and back.total_variance_ == m.total_variance_


def test_exact_stream_is_the_batch_pca_and_spills_scatter_sums(tmp_path):
    X = _spectrum_data(530, 120, 4)
    s = StreamingPCA(merge_energy=0.99, max_components=30, spill_dir=tmp_path, exact=True)
    seen = []
    for i in range(0, X.shape[0], 50):
        s.add(X[i:i + 50])
        seen += [p.name for p in tmp_path.iterdir()]
    assert seen  # partial sums were held on disk between chunks
    a = s.result(1.0)
    b = PCAModel.fit(X, method="svd").truncate(energy=0.99, n_components=30)  # a merged model's truncation
    assert a.n_components == b.n_components
    assert_allclose(a.eigenvalues_, b.eigenvalues_, rtol=1e-8)
    assert np.max(subspace_angles(a.components_.T, b.components_.T)) < 1e-6
    assert a.total_variance_ == pytest.approx(b.total_variance_, rel=1e-10)
    assert s.peak_components == a.n_components
    assert list(tmp_path.iterdir()) == []
