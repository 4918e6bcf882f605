"""GMM (5.1)-(5.2), strict Mahalanobis assignment (5.3) and the k search (5.2.2)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from hierface.errors import HierfaceError, ModelFileError
from hierface.models.gaussian import EnergyPCA, mahalanobis_assign, mahalanobis_sq
from hierface.synthesis.gmm import GMM
from hierface.synthesis.selectk import find_plateau, plot_select_k, select_k


def blobs(seed=0, n=150):
    rng = np.random.default_rng(seed)
    centres = np.array([[0.0, 0.0], [6.0, 0.0], [0.0, 6.0]])
    X = np.concatenate([c + rng.normal(scale=0.5, size=(n, 2)) for c in centres])
    return X, centres


def test_mahalanobis_hand_example():
    means = np.array([[0.0, 0.0], [4.0, 0.0]])
    covs = np.array([np.eye(2), np.diag([16.0, 1.0])])
    X = np.array([[2.0, 0.0], [0.0, 1.5]])
    D = mahalanobis_sq(X, means, covs)
    # [2,0]: 4 to the unit Gaussian, (2^2)/16 = 0.25 to the wide one
    # [0,1.5]: 2.25, and 16/16 + 2.25 = 3.25
    assert_allclose(D, [[4.0, 0.25], [2.25, 3.25]])
    # Euclidean-equidistant [2,0] goes to the wide cluster
    assert_array_equal(mahalanobis_assign(X, means, covs), [1, 0])


def test_mahalanobis_full_covariance_hand_value():
    cov = np.array([[2.0, 1.0], [1.0, 2.0]])  # inverse = [[2,-1],[-1,2]]/3
    D = mahalanobis_sq(np.array([[1.0, 0.0], [1.0, 1.0]]), np.zeros((1, 2)), cov[None])
    assert_allclose(D[:, 0], [2.0 / 3.0, 2.0 / 3.0])


def test_energy_pca_counts_axes():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(2000, 3)) * np.array([3.0, 1.0, 0.3])  # variances 9, 1, 0.09
    assert EnergyPCA(energy=0.65).fit(X).n_components == 1
    assert EnergyPCA(energy=0.95).fit(X).n_components == 2
    p = EnergyPCA(energy=1.0).fit(X)
    assert p.n_components == 3
    assert_allclose(p.components_ @ p.components_.T, np.eye(3), atol=1e-10)


def test_gmm_recovers_blobs_and_is_deterministic():
    X, centres = blobs()
    g1 = GMM(3, random_state=3).fit(X)
    g2 = GMM(3, random_state=3).fit(X)
    assert_array_equal(g1.means_, g2.means_)
    assert_array_equal(g1.covariances_, g2.covariances_)
    order = np.argsort(g1.means_[:, 0] + 10 * g1.means_[:, 1])
    assert_allclose(g1.means_[order], centres[[0, 1, 2]], atol=0.2)
    assert_allclose(g1.weights_, 1 / 3, atol=0.02)
    assert_allclose(g1.nll_, g1.nll(X), rtol=1e-6)
    labels = g1.assign(X)
    assert len(np.unique(labels)) == 3


def test_gmm_too_many_clusters_is_user_error():
    with pytest.raises(HierfaceError):
        GMM(10).fit(np.zeros((5, 2)))


def test_gmm_round_trip_and_bad_shapes():
    X, _ = blobs()
    g = GMM(3, random_state=0).fit(X)
    arrs = g.to_arrays()
    h = GMM.from_arrays(arrs)
    assert_array_equal(h.assign(X), g.assign(X))
    bad = dict(arrs)
    bad["covariances"] = bad["covariances"][:, :1]
    with pytest.raises(ModelFileError, match="covariances"):
        GMM.from_arrays(bad, source="m.npz")
    del bad["weights"]
    with pytest.raises(ModelFileError, match="weights"):
        GMM.from_arrays(bad)


def test_select_k_table_and_plot(tmp_path):
    X, _ = blobs(n=60)
    obs = [X[:90], X[90:]]
    table = select_k(obs, ks=(1, 2, 3, 4), energies=(1.0, 0.6), trials=2, random_state=0)
    assert len(table) == 8
    full = sorted((r for r in table if r["energy"] == 1.0), key=lambda r: r["k"])
    assert [r["k"] for r in full] == [1, 2, 3, 4]
    assert all(r["trials_done"] == 2 and r["nll"] == min(r["all_nll"]) for r in table)
    nll = [r["nll"] for r in full]
    assert nll[0] > nll[1] > nll[2]  # 3 real blobs
    assert full[0]["plateau_k"] == 3
    assert {r["n_dims"] for r in table if r["energy"] == 0.6} == {1}
    png = tmp_path / "k.png"
    plot_select_k(table, str(png))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_select_k_time_budget_gives_partial_table():
    X, _ = blobs(n=30)
    table = select_k([X], ks=(1, 2, 3), energies=(1.0,), trials=3, time_budget_s=0.0)
    assert table == []


def test_select_k_hmm_mode_runs():
    X, _ = blobs(n=40)
    table = select_k([X[:60], X[60:]], ks=(2, 3), energies=(1.0,), trials=1, model="hmm", max_iter=5)
    assert len(table) == 2 and all(np.isfinite(r["nll"]) for r in table)


def test_find_plateau_hand_table():
    rows = [{"energy": 0.65, "k": k, "nll": v} for k, v in [(10, 100.0), (20, 60.0), (40, 42.0), (60, 40.0), (80, 39.5)]]
    # total drop 60.5; steps 40, 18, 2, 0.5 -> fractions .66 .30 .033 .008 -> plateau at k=40 (tol .05)
    assert find_plateau(rows, rel_tol=0.05) == {0.65: 40}
    assert find_plateau(rows, rel_tol=0.01) == {0.65: 60}
    assert find_plateau(rows[:2]) == {0.65: None}


def test_floor_covs_makes_indefinite_matrices_usable():
    from hierface.models.gaussian import floor_covs

    bad = np.array([[[1.0, 2.0], [2.0, 1.0]]])  # eigenvalues 3, -1
    fixed = floor_covs(bad, 0.1)
    assert_allclose(np.linalg.eigvalsh(fixed[0]), [0.1, 3.0])
    good = np.array([[[2.0, 0.5], [0.5, 1.0]]])
    assert_allclose(floor_covs(good, 1e-6), good)
