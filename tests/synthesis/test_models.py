"""SAM and HMCM on synthetic audio-visual data with a known hidden state sequence.

The world: a 6-state sticky Markov chain. Appearance (6-D) is a nonlinear
function of a smooth, two-sided low-pass trajectory through state-dependent
targets (a crude coarticulation); speech (4-D) is another state-dependent
mapping plus noise. Predictions on held-out sequences must beat the
training-mean baseline, and the HMCM must do worse on the wrong speech.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from hierface.errors import HierfaceError, ModelFileError
from hierface.io.files import read_npz, write_npz
from hierface.synthesis.hmcm import HMCM
from hierface.synthesis.sam import SAM, LocalLinear
from hierface.synthesis.smoothing import inverse_sd_gaussian, median3


def make_data(n_obs, *, T=150, seed=0, n_states=6, d_s=4, speech_noise=0.6, world_seed=123):
    world = np.random.default_rng(world_seed)
    mu_z = world.normal(size=(n_states, 3)) * 1.5
    mu_s = world.normal(size=(n_states, d_s))
    mix = world.normal(size=(5, 6))
    trans = np.full((n_states, n_states), 0.15 / (n_states - 1))
    np.fill_diagonal(trans, 0.85)
    rng = np.random.default_rng(seed)
    A, S, Q = [], [], []
    for _ in range(n_obs):
        q = np.empty(T, dtype=int)
        q[0] = rng.integers(n_states)
        for t in range(1, T):
            q[t] = rng.choice(n_states, p=trans[q[t - 1]])
        target = mu_z[q]
        z = np.empty_like(target)
        z[0] = target[0]
        for t in range(1, T):
            z[t] = 0.6 * z[t - 1] + 0.4 * target[t]
        zb = np.empty_like(z)
        zb[-1] = z[-1]
        for t in range(T - 2, -1, -1):
            zb[t] = 0.6 * zb[t + 1] + 0.4 * z[t]
        feat = np.column_stack([zb, np.sin(zb[:, 0]), 0.5 * zb[:, 1] * zb[:, 2]])
        A.append(feat @ mix + 0.05 * rng.normal(size=(T, 6)))
        S.append(mu_s[q] + speech_noise * rng.normal(size=(T, d_s)))
        Q.append(q)
    return A, S, Q


@pytest.fixture(scope="module")
def data():
    A, S, _ = make_data(8, seed=1)
    At, St, _ = make_data(3, seed=99)
    return A, S, At, St


def scores(pred, truth, train):
    P, G = np.concatenate(pred), np.concatenate(truth)
    rmse = float(np.sqrt(((P - G) ** 2).mean()))
    base = float(np.sqrt(((G - np.concatenate(train).mean(axis=0)) ** 2).mean()))
    corr = float(np.mean([np.corrcoef(P[:, j], G[:, j])[0, 1] for j in range(G.shape[1])]))
    return rmse, base, corr


@pytest.fixture(scope="module")
def sam(data):
    A, S, _, _ = data
    return SAM(n_clusters=12, random_state=0).fit(A, S)


@pytest.fixture(scope="module")
def hmcm(data):
    A, S, _, _ = data
    return HMCM(n_states=12, random_state=0).fit(A, S)


# -- SAM ---------------------------------------------------------------------
def test_sam_beats_mean_baseline(data, sam):
    A, _, At, St = data
    rmse, base, corr = scores([sam.predict(s) for s in St], At, A)
    assert rmse < 0.75 * base
    assert corr > 0.6


def test_sam_predict_is_median_of_raw(data, sam):
    s = data[3][0]
    raw, r = sam.predict(s, postprocess=False, return_clusters=True)
    assert_allclose(sam.predict(s), median3(raw))
    assert r.shape == (s.shape[0],) and np.all(sam.active_[r])


def test_sam_strict_labels_are_nearest_mahalanobis(sam, data):
    A = np.concatenate(data[0])
    Z = sam.appearance_pca_.transform(A)
    assert_array_equal(sam.gmm_.assign(Z), sam.labels_)
    # every frame sits no farther (Mahalanobis) from its own cluster than from any other
    from hierface.models.gaussian import mahalanobis_sq

    D = mahalanobis_sq(Z, sam.gmm_.means_, sam.gmm_.covariances_)
    assert np.all(D[np.arange(len(Z)), sam.labels_] <= D.min(axis=1) + 1e-12)


def test_sam_determinism_and_round_trip(data, sam, tmp_path):
    A, S, _, St = data
    again = SAM(n_clusters=12, random_state=0).fit(A, S)
    a1, a2 = sam.to_arrays(), again.to_arrays()
    assert a1.keys() == a2.keys()
    for key in a1:
        assert_array_equal(a1[key], a2[key], err_msg=key)
    path = tmp_path / "sam.npz"
    write_npz(path, a1)
    loaded = SAM.from_arrays(read_npz(path), source=str(path))
    assert_array_equal(loaded.predict(St[0]), sam.predict(St[0]))


def test_sam_from_arrays_rejects_damage(sam):
    arrs = sam.to_arrays()
    bad = dict(arrs)
    bad["speech_covs"] = bad["speech_covs"][:, :2, :2]
    with pytest.raises(ModelFileError, match="speech_covs"):
        SAM.from_arrays(bad, source="x.npz")
    bad = dict(arrs)
    bad["format"] = np.asarray("something else")
    with pytest.raises(ModelFileError):
        SAM.from_arrays(bad)


def test_sam_degenerate_clusters_still_predict(data):
    A, S, _, St = data
    small = [a[:40] for a in A[:3]]
    m = SAM(n_clusters=30, appearance_energy=0.99, random_state=0).fit(small, [s[:40] for s in S[:3]])
    assert np.any(m.local_.sizes_ <= 4)  # the test really has tiny clusters
    out = m.predict(St[0])
    assert out.shape == St[0].shape[:1] + (6,) and np.all(np.isfinite(out))
    assert np.all(np.linalg.eigvalsh(m.speech_covs_) > 0)


def test_local_linear_projection_hand_example():
    # exactly linear cluster c = 2 b: principal axis (2, 1)/sqrt(5), A_Q = 2/sqrt5, A_M = 1/sqrt5
    b = np.linspace(-1, 1, 11)[:, None]
    c = 2 * b + 3.0
    labels = np.zeros(11, dtype=np.int64)
    r = np.zeros(1, dtype=np.int64)
    tr = LocalLinear(1, joint_energy=0.9, projection="transpose").fit(c, b, labels)
    assert tr.n_components_[0] == 1
    # (6.4) b_a = A_M (b - 0) ; (6.2) c = 3 + A_Q b_a = 3 + (2/5) b
    assert_allclose(tr.predict(np.array([[0.5]]), r), [[3.0 + 0.4 * 0.5]])
    ls = LocalLinear(1, joint_energy=0.9, projection="lstsq").fit(c, b, labels)
    assert_allclose(ls.predict(np.array([[0.5]]), r), [[4.0]])
    rg = LocalLinear(1, joint_energy=0.9, projection="regression").fit(c, b, labels)
    assert_allclose(rg.predict(np.array([[0.5]]), r), [[4.0]], rtol=1e-6)


def test_bad_inputs_are_user_errors(data, sam):
    A, S, _, _ = data
    with pytest.raises(HierfaceError, match="frames"):
        SAM(n_clusters=3).fit([A[0]], [S[0][:-1]])
    with pytest.raises(HierfaceError, match="parameters per frame"):
        sam.predict(np.zeros((10, 3)))
    with pytest.raises(HierfaceError, match="not fitted"):
        HMCM(n_states=3).predict(np.zeros((10, 4)))


# -- HMCM --------------------------------------------------------------------
def test_hmcm_beats_baseline_and_mismatched_speech(data, hmcm):
    A, _, At, St = data
    rmse, base, corr = scores([hmcm.predict(s) for s in St], At, A)
    assert rmse < 0.75 * base
    assert corr > 0.6
    # speech of another sequence (and time-reversed speech) must do much worse
    wrong = [St[(i + 1) % len(St)][: len(s)] for i, s in enumerate(St)]
    rmse_w, _, corr_w = scores([hmcm.predict(s) for s in wrong], At, A)
    rmse_r, _, corr_r = scores([hmcm.predict(s[::-1]) for s in St], At, A)
    assert rmse_w > 1.5 * rmse and corr_w < corr - 0.4
    assert rmse_r > 1.5 * rmse and corr_r < corr - 0.4


def test_hmcm_structure(data, hmcm):
    A, S, _, St = data
    N = sum(len(a) for a in A)
    k = hmcm.n_states
    assert_allclose(hmcm.transmat_.sum(axis=1), 1.0)
    assert_allclose(hmcm.state_mass_.sum(), N)
    assert all(m.size > 0 for m in hmcm.members_)
    assert sorted(np.concatenate([m for m, j in zip(hmcm.members_, range(k)) if np.any(hmcm.labels_ == j)])) == list(
        range(N)
    )
    out, Q = hmcm.predict(St[0], return_states=True)
    assert Q.shape == (len(St[0]),) and Q.min() >= 0 and Q.max() < k
    Q2, src = hmcm.trellis_path(St[0])
    assert_array_equal(Q, Q2)
    for t in range(len(src)):
        assert src[t] in hmcm.members_[Q[t]]  # every output frame comes from its state's column
    assert_allclose(out, inverse_sd_gaussian(hmcm.train_app_[src]))


def test_hmcm_speech_statistics_follow_7_5_and_7_6(data, hmcm):
    # recompute (7.5) from the HMM posteriors and compare, for well-populated states
    from hmmlearn.hmm import GaussianHMM

    A, S, _, _ = data
    Z = hmcm.train_app_reduced_
    hmm = GaussianHMM(n_components=hmcm.n_states, covariance_type="full", implementation="scaling")
    hmm.startprob_, hmm.transmat_ = hmcm.startprob_, hmcm.transmat_
    hmm.means_, hmm.covars_ = hmcm.app_means_, hmcm.app_covs_
    gamma = hmm.predict_proba(Z, [len(a) for a in A])
    B = np.concatenate(S)
    mu = gamma.T @ B / gamma.sum(axis=0)[:, None]
    big = gamma.sum(axis=0) > 20
    assert big.sum() >= 6
    assert_allclose(hmcm.speech_means_[big], mu[big], atol=1e-6)
    j = int(np.flatnonzero(big)[0])
    d = B - mu[j]
    cov = (gamma[:, j : j + 1] * d).T @ d / gamma[:, j].sum()
    assert_allclose(hmcm.speech_covs_[j], cov, atol=1e-3 * np.trace(cov))


@pytest.mark.parametrize(
    "opts",
    [dict(trellis="viterbi"), dict(pathlet=3), dict(trellis="viterbi", pathlet=4), dict(hybrid=True)],
    ids=["viterbi", "pathlet3", "viterbi-pathlet4", "hybrid"],
)
def test_hmcm_options_beat_baseline(data, hmcm, opts):
    A, S, At, St = data
    m = HMCM.from_arrays(hmcm.to_arrays())
    for key, val in opts.items():
        setattr(m, key, val)
    rmse, base, corr = scores([m.predict(s) for s in St], At, A)
    assert rmse < 0.85 * base
    assert corr > 0.55


def test_hybrid_uses_states_and_median(data, hmcm):
    s = data[3][1]
    m = HMCM.from_arrays(hmcm.to_arrays())
    m.hybrid = True
    raw, Q = m.predict(s, postprocess=False, return_states=True)
    assert_allclose(raw, m.local_.predict(s, Q))
    assert_allclose(m.predict(s), median3(raw))


def test_hmcm_determinism_and_round_trip(data, hmcm, tmp_path):
    A, S, _, St = data
    again = HMCM(n_states=12, random_state=0).fit(A, S)
    a1, a2 = hmcm.to_arrays(), again.to_arrays()
    assert a1.keys() == a2.keys()
    for key in a1:
        assert_array_equal(a1[key], a2[key], err_msg=key)
    path = tmp_path / "hmcm.npz"
    write_npz(path, a1)
    loaded = HMCM.from_arrays(read_npz(path), source=str(path))
    for s in St:
        assert_array_equal(loaded.predict(s), hmcm.predict(s))
    bad = dict(a1)
    bad["member_sizes"] = bad["member_sizes"][:-1]
    with pytest.raises(ModelFileError, match="member_sizes"):
        HMCM.from_arrays(bad, source="h.npz")


def test_hmcm_different_seed_gives_different_model(data, hmcm):
    A, S, _, _ = data
    other = HMCM(n_states=12, random_state=5, n_iter=3).fit(A, S)
    assert not np.array_equal(other.app_means_, hmcm.app_means_)


@pytest.mark.parametrize("kw", [dict(speech_weight="balance"), dict(projection="regression"), dict(joint_energy=0.6)])
def test_sam_options_run_and_beat_baseline(data, kw):
    A, S, At, St = data
    m = SAM(n_clusters=12, random_state=0, **kw).fit(A, S)
    if kw.get("speech_weight") == "balance":
        C, B = np.concatenate(A), np.concatenate(S)
        assert_allclose(m.speech_weight_, np.sqrt(C.var(axis=0).sum() / B.var(axis=0).sum()))
    rmse, base, _ = scores([m.predict(s) for s in St], At, A)
    assert rmse < 0.85 * base
    assert_array_equal(SAM.from_arrays(m.to_arrays()).predict(St[0]), m.predict(St[0]))
