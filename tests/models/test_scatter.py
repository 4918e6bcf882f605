"""Exact PCA by summed scatter matrices (hierface.models.scatter)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.linalg import subspace_angles

from hierface.errors import ModelFileError
from hierface.models.pca import PCAModel
from hierface.models.scatter import ScatterSum


def _data(n: int, d: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return 3.0 + (rng.standard_normal((n, 12)) * np.geomspace(5, 0.1, 12)) @ rng.standard_normal((12, d)) \
        + 0.05 * rng.standard_normal((n, d))


def test_one_chunk_matches_numpy_covariance():
    X = np.array([[1.0, 2.0, 0.0], [2.0, 0.0, 1.0], [4.0, 1.0, 1.0], [1.0, 1.0, 5.0]])
    s = ScatterSum.from_rows(X)
    assert s.n == 4
    assert_allclose(s.mean, X.mean(axis=0))
    assert_allclose(s.scatter / 3, np.cov(X, rowvar=False))


def test_merged_sums_equal_the_sum_of_all_rows():
    X = _data(157, 9, 0)
    parts = [ScatterSum.from_rows(X[i:i + 40]) for i in range(0, 157, 40)]  # uneven last chunk
    total = parts[0]
    for p in parts[1:]:
        total = total.merge(p)
    ref = ScatterSum.from_rows(X)
    assert total.n == 157
    assert_allclose(total.mean, ref.mean, atol=1e-12)
    assert_allclose(total.scatter, ref.scatter, rtol=1e-10, atol=1e-9)
    # the inputs of a merge are left as they were
    assert parts[0].n == 40


def test_to_pca_is_the_batch_pca_with_the_same_truncation():
    X = _data(300, 25, 1)
    s = ScatterSum.from_rows(X[:120]).merge(ScatterSum.from_rows(X[120:]))
    full, ref = s.to_pca(), PCAModel.fit(X, method="svd")
    assert full.n_components == ref.n_components
    assert_allclose(full.eigenvalues_, ref.eigenvalues_, rtol=1e-8, atol=1e-10 * ref.eigenvalues_[0])
    assert full.total_variance_ == pytest.approx(ref.total_variance_, rel=1e-12)
    assert_allclose(full.components_ @ full.components_.T, np.eye(full.n_components), atol=1e-10)
    assert np.max(subspace_angles(full.components_[:10].T, ref.components_[:10].T)) < 1e-6
    # the same sign convention as the other PCAs: largest-magnitude entry positive
    assert np.all(full.components_[np.arange(full.n_components), np.argmax(np.abs(full.components_), axis=1)] > 0)
    for kw in ({"energy": 0.9}, {"n_components": 4}, {"energy": 0.999, "n_components": 7}):
        cut = s.to_pca(**kw)
        assert cut.n_components == ref.truncate(**kw).n_components
        assert cut.total_variance_ == pytest.approx(full.total_variance_)


def test_rank_deficient_rows_drop_round_off_components():
    rng = np.random.default_rng(2)
    X = rng.standard_normal((50, 3)) @ rng.standard_normal((3, 20))  # rank 3 in 20 dimensions
    m = ScatterSum.from_rows(X).to_pca()
    assert m.n_components == 3
    one = ScatterSum.from_rows(X[:1]).to_pca()
    assert one.n_components == 0 and one.n_samples_ == 1


def test_file_round_trip_and_corrupt_arrays():
    s = ScatterSum.from_rows(_data(30, 5, 3))
    back = ScatterSum.from_arrays(s.to_arrays())
    assert back.n == s.n
    assert_allclose(back.scatter, s.scatter)
    bad = s.to_arrays()
    bad["scatter"] = bad["scatter"][:4]
    with pytest.raises(ModelFileError):
        ScatterSum.from_arrays(bad, source="x.npz")
    bad = s.to_arrays()
    bad["n_samples"] = np.asarray(0)
    with pytest.raises(ModelFileError):
        ScatterSum.from_arrays(bad, source="x.npz")


def test_mismatched_dimensions_are_refused():
    with pytest.raises(ValueError):
        ScatterSum.from_rows(np.ones((3, 4))).merge(ScatterSum.from_rows(np.ones((3, 5))))
    with pytest.raises(ValueError):
        ScatterSum.from_rows(np.ones((0, 4)))
