"""Photometric normalisation and the grey-level model."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hierface.errors import ModelFileError
from hierface.models.texture import GreyLevelModel, denormalise_texture, normalise_texture, normalise_textures


def test_gain_and_offset_are_removed():
    base = np.array([1.0, 3.0, 2.0, 6.0])
    G = np.array([base, 2 * base + 5, 0.5 * base - 1, 3 * base])
    norm, mean, alpha, beta = normalise_textures(G)
    # all four are the same texture up to gain/offset: identical after normalisation
    assert_allclose(norm, np.tile(norm[0], (4, 1)), atol=1e-12)
    # the mean is standardised: zero mean, unit norm; and equals base standardised
    assert_allclose(mean.sum(), 0.0, atol=1e-12)
    assert_allclose(np.linalg.norm(mean), 1.0)
    std = (base - base.mean()) / np.linalg.norm(base - base.mean())
    assert_allclose(mean, std, atol=1e-12)
    assert_allclose(norm[0], std, atol=1e-12)
    # the formulae: beta = (g . 1) / n, alpha = g . g_bar
    assert_allclose(beta, G.mean(axis=1))
    assert_allclose(alpha, G @ mean)
    assert_allclose(alpha / alpha[0], [1.0, 2.0, 0.5, 3.0])
    # denormalisation gives back the textures
    assert_allclose(denormalise_texture(norm, alpha, beta), G, atol=1e-12)


def test_tiny_hand_computed():
    mean = np.array([-1.0, 1.0]) / np.sqrt(2)
    g = np.array([2.0, 6.0])
    norm, alpha, beta = normalise_texture(g, mean)
    assert beta == 4.0
    assert_allclose(alpha, 4 / np.sqrt(2))  # (2, 6) . (-1, 1)/sqrt2
    assert_allclose(norm, (g - 4.0) / (4 / np.sqrt(2)))
    assert_allclose(denormalise_texture(norm, alpha, beta), g)


def test_iteration_converges_on_noisy_textures():
    rng = np.random.default_rng(0)
    base = rng.uniform(0, 255, size=50)
    G = np.array([rng.uniform(0.5, 2) * (base + rng.normal(size=50) * 5) + rng.uniform(-20, 20) for _ in range(30)])
    norm, mean, alpha, beta = normalise_textures(G)
    # fixed point: the standardised mean of the normalised textures is the mean used
    m = norm.mean(0) - norm.mean()
    assert_allclose(m / np.linalg.norm(m), mean, atol=1e-9)
    assert_allclose(norm.mean(axis=1), 0.0, atol=1e-12)


def test_grey_level_model_round_trip_and_files():
    rng = np.random.default_rng(1)
    modes = rng.normal(size=(3, 40))
    base = rng.uniform(50, 200, size=40)
    G = np.array([(base + rng.normal(size=3) @ modes * 10) * rng.uniform(0.8, 1.2) + rng.uniform(-5, 5) for _ in range(25)])
    glm = GreyLevelModel(energy=1.0).fit(G)
    assert glm.n_components <= 4  # 3 modes (+ the non-linear gain/mode interaction is tiny)
    b, a, c = glm.encode(G[3])
    assert_allclose(glm.decode(b, a, c), G[3], atol=1e-6 * np.abs(G).max())
    glm98 = GreyLevelModel().fit(G)
    assert glm98.pca_.explained_energy >= 0.98
    arrays = glm98.to_arrays("mouth.glm.")
    back = GreyLevelModel.from_arrays(arrays, "mouth.glm.", source="m.npz")
    b, a, c = glm98.encode(G[:4])
    assert_allclose(back.decode(b, a, c), glm98.decode(b, a, c))
    bad = dict(arrays, **{"mouth.glm.mean_texture": np.zeros(39)})
    with pytest.raises(ModelFileError, match=r"'mouth.glm.mean_texture' has shape \(39,\), expected \(40,\)"):
        GreyLevelModel.from_arrays(bad, "mouth.glm.", source="m.npz")


def test_without_normalisation_is_plain_pca():
    rng = np.random.default_rng(2)
    H = rng.normal(size=(20, 6))
    glm = GreyLevelModel(normalise=False, energy=1.0).fit(H)
    b, a, c = glm.encode(H)
    assert_allclose(glm.decode(b, a, c), H, atol=1e-10)
    assert_allclose(glm.pca_.mean_, H.mean(0))


def test_flat_texture_is_rejected():
    with pytest.raises(ValueError, match="flat"):
        normalise_textures(np.ones((3, 5)))
