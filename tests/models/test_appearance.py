"""Combined appearance model."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hierface.errors import ModelFileError
from hierface.models.appearance import AppearanceModel, shape_weight
from hierface.models.pca import PCAModel


def _correlated_training_set(seed=0, n=60):
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, 3))  # 3 latent causes drive both shape and texture
    shapes = z @ rng.normal(size=(3, 10)) * 2 + rng.normal(size=10) * 30
    textures = z @ rng.normal(size=(3, 50)) * 20 + rng.uniform(50, 200, size=50)
    sp = PCAModel.fit(shapes, energy=1.0)
    tp = PCAModel.fit(textures, energy=1.0)
    return shapes, textures, sp, tp


def test_r_formula():
    # the text's rule: r b_x gets the same total variance as b_g
    assert_allclose(shape_weight([3.0, 1.0], [10.0, 6.0]), 2.0)
    assert_allclose(shape_weight([3.0, 1.0], [10.0, 6.0], weighting="thesis_printed"), 0.5)  # (4.9) as printed
    shapes, textures, sp, tp = _correlated_training_set()
    am = AppearanceModel.fit(sp.project(shapes), tp.project(textures), shape_pca=sp, texture_pca=tp)
    assert_allclose(am.r_, np.sqrt(tp.eigenvalues_.sum() / sp.eigenvalues_.sum()))


def test_round_trip_within_span():
    shapes, textures, sp, tp = _correlated_training_set()
    bx, bg = sp.project(shapes), tp.project(textures)
    am = AppearanceModel.fit(bx, bg, shape_pca=sp, texture_pca=tp, energy=1.0)
    assert am.n_components == 3  # the joint data has 3 degrees of freedom
    assert_allclose(am.Q_.T @ am.Q_, np.eye(3), atol=1e-12)
    c = am.encode(bx, bg)
    bx2, bg2 = am.decode(c)
    assert_allclose(bx2, bx, atol=1e-8)
    assert_allclose(bg2, bg, atol=1e-8)
    # the full chain (4.12, 4.13)
    assert_allclose(am.decode_shape(c), shapes, atol=1e-8)
    assert_allclose(am.decode_texture(c), textures, atol=1e-6)
    assert_allclose(am.encode_vectors(shapes[0], textures[0]), c[0], atol=1e-9)
    # explicit formula x = x_bar + P_x W^-1 Q_x c
    x = sp.mean_ + sp.components_.T @ (am.Q_x @ c[5]) / am.r_
    assert_allclose(x, shapes[5], atol=1e-8)
    # c has zero mean and the stated variances
    assert_allclose(c.mean(0), 0.0, atol=1e-8)
    assert_allclose(c.var(0, ddof=1), am.eigenvalues_, rtol=1e-8)


def test_energy_truncation_and_clamp():
    shapes, textures, sp, tp = _correlated_training_set(1)
    bx, bg = sp.project(shapes), tp.project(textures)
    am = AppearanceModel.fit(bx, bg, shape_pca=sp, texture_pca=tp, energy=0.8)
    assert 1 <= am.n_components <= 3
    assert am.eigenvalues_.sum() >= 0.8 * am.total_variance_
    c = np.array([1e6] * am.n_components)
    assert_allclose(am.clamp(c, k_sd=2), 2 * am.std_)


def test_serialisation():
    shapes, textures, sp, tp = _correlated_training_set(2)
    bx, bg = sp.project(shapes), tp.project(textures)
    am = AppearanceModel.fit(bx, bg, shape_pca=sp, texture_pca=tp)
    arrays = am.to_arrays("face.app.")
    back = AppearanceModel.from_arrays(arrays, "face.app.", source="h.npz")
    c = am.encode(bx[:3], bg[:3])
    assert_allclose(back.decode_shape(c), am.decode_shape(c))
    lean = am.to_arrays("a.", include_submodels=False)
    back2 = AppearanceModel.from_arrays(lean, "a.", source="h.npz", shape_pca=sp, texture_pca=tp)
    assert_allclose(back2.decode_texture(c), am.decode_texture(c))
    bad = dict(arrays, **{"face.app.Q": arrays["face.app.Q"][:, :-1]})
    t = am.n_components
    kk = am.Q_.shape[0]
    with pytest.raises(ModelFileError) as err:
        AppearanceModel.from_arrays(bad, "face.app.", source="h.npz")
    assert str(err.value) == f"h.npz: array 'face.app.Q' has shape ({kk}, {t - 1}), expected (*, {t})"


def test_input_checks():
    shapes, textures, sp, tp = _correlated_training_set(3)
    with pytest.raises(ValueError, match="same N"):
        AppearanceModel.fit(sp.project(shapes)[:5], tp.project(textures), shape_pca=sp, texture_pca=tp)
    am = AppearanceModel.fit(sp.project(shapes), tp.project(textures), shape_pca=sp, texture_pca=tp)
    with pytest.raises(ValueError, match="appearance parameters"):
        am.decode(np.zeros(am.n_components + 1))


def test_from_scatter_equals_fit_on_the_same_rows():
    """The streamed build accumulates B^T B chunk by chunk; the model equals fitting the rows at once."""
    rng = np.random.default_rng(11)
    X = rng.standard_normal((120, 8)) @ rng.standard_normal((8, 8)) * 5
    G = rng.standard_normal((120, 30)) * np.linspace(1, 0.05, 30) * 0.1
    spca, tpca = PCAModel.fit(X), PCAModel.fit(G, n_components=12)
    bx, bg = spca.project(X), tpca.project(G)
    ref = AppearanceModel.fit(bx, bg, shape_pca=spca, texture_pca=tpca, energy=0.95)
    r = shape_weight(spca.eigenvalues_, tpca.eigenvalues_)
    S = np.zeros((bx.shape[1] + bg.shape[1],) * 2)
    for i in range(0, 120, 50):  # in chunks, as training does
        B = np.hstack([r * bx[i:i + 50], bg[i:i + 50]])
        S += B.T @ B
    got = AppearanceModel.from_scatter(S, 120, shape_weight_r=r, shape_pca=spca, texture_pca=tpca, energy=0.95)
    assert got.n_components == ref.n_components
    np.testing.assert_allclose(got.eigenvalues_, ref.eigenvalues_, rtol=1e-9)
    np.testing.assert_allclose(got.Q_, ref.Q_, atol=1e-8)
    np.testing.assert_allclose(got.encode(bx, bg), ref.encode(bx, bg), atol=1e-8)
    with pytest.raises(ValueError, match="expected"):
        AppearanceModel.from_scatter(S[:-1, :-1], 120, shape_weight_r=r, shape_pca=spca, texture_pca=tpca)
